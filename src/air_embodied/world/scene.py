"""MuJoCo model of the tabletop: table, lights, UR5e + Robotiq 2F-85, wrist camera, object.

Models come from ``mujoco-menagerie``; offline, set ``MENAGERIE_ROOT`` to a local copy
(the project's CI points it at ``../shared/menagerie``). With internet nothing needs setting.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import mujoco
import numpy as np

from .camera import CameraConfig
from .objects import TexturedMesh

ARM_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
HOME_Q = np.array([-1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])  # menagerie "home", facing +x
GRIPPER_PREFIX = "gripper/"
MAX_TEXTURE = 1024  # px: larger scan textures are downsampled (render speed, memory)


@dataclass(frozen=True)
class SceneConfig:
    """Layout (world frame: z up, table top at z = 0, robot base at the origin)."""

    object_xy: tuple[float, float] = (0.45, 0.0)  # default object position on the table, m
    table_size: tuple[float, float] = (1.4, 1.2)  # m
    camera_offset: tuple[float, float, float] = (0.0, -0.085, 0.02)  # wrist camera in the flange frame, m
    gravity_compensation: bool = False  # True: servos hold the commanded pose exactly
    timestep: float = 0.002  # s
    friction: float = 0.8
    # the time constant of every contact with the table, s (MuJoCo's solref; the table has
    # priority, so its value is used whole). MuJoCo's default, 0.02, is soft enough that an
    # object resting on a narrow patch of its hull creeps: at rest, with nothing touching it,
    # the scanned screwdriver turned 2.9 deg and moved 1.6 mm a minute (0.005: 0.01 deg)
    table_timeconst: float = 0.005
    # "world": the room's two directional lights besides the camera's headlight; "headlight":
    # the headlight alone (lighting that turns with the camera, not the world: a probe of how
    # much a manipulation's loss is shading, or a camera-mounted ring light)
    lights: str = "world"

    def __post_init__(self) -> None:
        if self.lights not in ("world", "headlight"):
            raise ValueError(f"SceneConfig.lights must be 'world' or 'headlight', got {self.lights!r}")
        if not self.table_timeconst >= 2 * self.timestep:
            raise ValueError(
                f"SceneConfig.table_timeconst must be at least twice the timestep ({2 * self.timestep} s), "
                f"got {self.table_timeconst}: MuJoCo would clamp a stiffer contact"
            )


class MenagerieError(RuntimeError):
    pass


def _menagerie_spec(name: str, entry: str) -> mujoco.MjSpec:
    try:
        import mujoco_menagerie as mm

        return mm.get(name).spec(entry)
    except Exception as e:
        root = os.environ.get("MENAGERIE_ROOT")
        hint = (
            f"MENAGERIE_ROOT={root!r} does not hold {name}/"
            if root
            else "without internet, set MENAGERIE_ROOT to a local copy of mujoco_menagerie"
        )
        raise MenagerieError(
            f"cannot load the {name} model from mujoco-menagerie ({type(e).__name__}: {e}); {hint}"
        ) from e


def _texture_bytes(img: np.ndarray) -> tuple[bytes, int, int]:
    """Downsample to MAX_TEXTURE and return raw RGB bytes, width, height."""
    h, w = img.shape[:2]
    if max(h, w) > MAX_TEXTURE:
        from PIL import Image

        s = MAX_TEXTURE / max(h, w)
        img = np.asarray(Image.fromarray(img).resize((max(1, int(w * s)), max(1, int(h * s))), Image.BILINEAR))
    img = np.ascontiguousarray(img[..., :3], dtype=np.uint8)
    return img.tobytes(), img.shape[1], img.shape[0]


def add_object(
    spec: mujoco.MjSpec,
    obj: TexturedMesh,
    *,
    name: str = "object",
    free: bool = True,
    mocap: bool = False,
    friction: float = 0.8,
) -> mujoco.MjsBody:
    """Add ``obj`` as a body with one textured mesh geom (its convex hull collides)."""
    data, w, h = _texture_bytes(obj.texture)
    tex = spec.add_texture(name=f"{name}_tex", type=mujoco.mjtTexture.mjTEXTURE_2D, width=w, height=h, nchannel=3)
    tex.data = data
    mat = spec.add_material(name=f"{name}_mat", specular=0.1, shininess=0.1)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"{name}_tex"
    mesh = spec.add_mesh(name=f"{name}_mesh")
    mesh.uservert = obj.vertices.astype(np.float32).ravel()
    uv = obj.uv.copy()
    uv[:, 1] = 1.0 - uv[:, 1]  # MuJoCo's texture rows start at v = 0
    mesh.usertexcoord = uv.astype(np.float32).ravel()
    mesh.userface = obj.faces.astype(np.int32).ravel()
    mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX
    body = spec.worldbody.add_body(name=name, mocap=mocap)
    if free and not mocap:
        body.add_freejoint(name=f"{name}_joint")
    body.add_geom(
        name=f"{name}_geom",
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname=f"{name}_mesh",
        material=f"{name}_mat",
        mass=obj.mass,
        friction=[friction, 0.005, 0.0001],
        condim=4,
        contype=1 if not mocap else 0,
        conaffinity=1 if not mocap else 0,
    )
    return body


def _common_visual(spec: mujoco.MjSpec) -> None:
    spec.visual.quality.offsamples = 0  # no MSAA: fast CPU capture, exact masks
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.45, 0.45, 0.45]
    spec.visual.headlight.specular = [0.05, 0.05, 0.05]
    spec.stat.extent = 1.0
    spec.stat.center = [0.4, 0.0, 0.2]


def _add_lights(spec: mujoco.MjSpec, lights: str = "world") -> None:
    """The world's two directional lights (world frame, no shadows), besides the headlight.

    The capture world and the ground-truth scene share them, so a test view shows the
    object as a camera at that pose in the robot's world would see it (with lights of its
    own, the faces a knock-over exposes would be scored against a lighting no capture can
    reproduce). ``lights="headlight"``: none (``SceneConfig.lights``)."""
    if lights == "headlight":
        return
    directional = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    spec.worldbody.add_light(
        name="key",
        pos=[0.8, -0.6, 1.5],
        dir=[-0.4, 0.3, -1],
        type=directional,
        diffuse=[0.5, 0.5, 0.5],
        castshadow=False,
    )
    spec.worldbody.add_light(
        name="fill",
        pos=[-0.2, 0.8, 1.2],
        dir=[0.3, -0.5, -1],
        type=directional,
        diffuse=[0.25, 0.25, 0.25],
        castshadow=False,
    )


def add_free_camera(spec: mujoco.MjSpec, cam: CameraConfig, name: str = "free_cam") -> None:
    """A mocap body carrying a camera, for renders from arbitrary poses."""
    body = spec.worldbody.add_body(name=f"{name}_body", mocap=True)
    body.add_camera(name=name, fovy=cam.fovy_deg, xyaxes=[1, 0, 0, 0, -1, 0])  # looks along body +z (OpenCV)


def build_scene(obj: TexturedMesh, cam: CameraConfig, cfg: SceneConfig) -> mujoco.MjSpec:
    """The full world: table, lights, robot with gripper and wrist camera, free object."""
    spec = _menagerie_spec("universal_robots_ur5e", "ur5e")
    spec.option.timestep = cfg.timestep
    _common_visual(spec)
    spec.visual.map.znear = cam.znear / spec.stat.extent
    spec.visual.map.zfar = cam.zfar / spec.stat.extent
    gripper = _menagerie_spec("robotiq_2f85", "2f85")
    spec.option.impratio = gripper.option.impratio  # the gripper's contact settings win
    spec.option.cone = gripper.option.cone
    site = spec.site("attachment_site")
    # wrist camera, fixed to the flange: optical axis = tool z, offset to the side of the gripper
    flange = spec.body("wrist_3_link")
    sq = np.asarray(site.quat, dtype=np.float64)
    sq /= np.linalg.norm(sq)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, sq)
    R = R.reshape(3, 3)
    pos = np.asarray(site.pos) + R @ np.asarray(cfg.camera_offset)
    cam_quat = np.zeros(4)
    # MuJoCo cameras look along their -z with y up; OpenCV = that frame @ diag(1,-1,-1)
    mujoco.mju_mat2Quat(cam_quat, (R @ np.diag([1.0, -1.0, -1.0])).ravel())
    flange.add_camera(name="wrist_cam", pos=pos, quat=cam_quat, fovy=cam.fovy_deg)
    spec.attach(gripper, site=site, prefix=GRIPPER_PREFIX)
    if cfg.gravity_compensation:
        for b in spec.bodies:
            if b.name and b.name != "world":
                b.gravcomp = 1.0
    # table: top at z = 0, robot base at the origin near one edge
    tx, ty = cfg.table_size
    table = spec.worldbody.add_body(name="table", pos=[tx / 2 - 0.15, 0, -0.025])
    table.add_geom(
        name="table_top",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[tx / 2, ty / 2, 0.025],
        rgba=[0.55, 0.45, 0.35, 1],
        friction=[cfg.friction, 0.005, 0.0001],
        condim=4,  # as the object's: with priority the table's settings are the contact's
        priority=1,
        solref=[cfg.table_timeconst, 1.0],
    )
    _add_lights(spec, cfg.lights)
    add_object(spec, obj, friction=cfg.friction)
    add_free_camera(spec, cam)
    return spec


def build_object_scene(obj: TexturedMesh, cam: CameraConfig, lights: str = "world") -> mujoco.MjSpec:
    """The object alone (a mocap body) and a free camera: for ground-truth test renders,
    under the world's ``lights`` (``SceneConfig.lights``)."""
    spec = mujoco.MjSpec()
    _common_visual(spec)
    spec.visual.map.znear = cam.znear / spec.stat.extent
    spec.visual.map.zfar = cam.zfar / spec.stat.extent
    _add_lights(spec, lights)
    add_object(spec, obj, mocap=True)
    add_free_camera(spec, cam)
    return spec


def compile_spec(spec: mujoco.MjSpec) -> mujoco.MjModel:
    try:
        return spec.compile()
    except ValueError as e:
        raise RuntimeError(f"MuJoCo could not compile the scene: {e}") from e

"""``SimWorld``: the ``World`` interface on MuJoCo (UR5e, Robotiq 2F-85, wrist RGB-D camera).

Pose error: by default the arm's position servos hold their targets against gravity
without compensation, so the achieved camera pose sags by millimetres, as on a real arm;
``pose_error="exact"`` turns gravity compensation on and snaps joints to their targets.

Hand-eye calibration error: ``hand_eye_error=(t, deg)`` gives the robot a wrong belief of
where the camera sits on the flange, off by ``t`` m and ``deg`` degrees (a fixed, hidden
offset, as every arm-mounted camera has after calibration). The robot plans with its
belief and reports poses by it; the images come from where the camera truly is.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import mujoco
import numpy as np

from ..geometry import check_rigid
from .base import Failure, ManipulationResult, MotionCost, Observation
from .camera import CameraConfig
from .ik import IKConfig, SiteIK
from .objects import TexturedMesh, get_object
from .scene import ARM_JOINTS, GRIPPER_PREFIX, HOME_Q, SceneConfig, build_object_scene, build_scene, compile_spec
from .trajectory import JointLimits, linear_profile, linear_steps, smooth_profile

TCP_OFFSET = 0.16  # m from the flange to between the closed fingertips, along tool z
GRIP_OPEN, GRIP_CLOSED = 0.0, 255.0  # the 2F-85 actuator's command range
GRIP_EMPTY = 0.75  # rad: a driver angle beyond this means the fingers closed on nothing
GRASP_TIMEOUT = 1.5  # s the fingers may take to close on the object
DESCENT_SPEED = 0.1  # rad/s (fastest joint) of the slow descent that puts an object down
REACH = 0.95  # m from the shoulder: beyond it no pose is reachable
STANDOFF_BRANCHES = 4  # a manipulation's stand-off configurations tried, nearest the arm first
MAX_WAYPOINT_STEP = 2.0  # rad a joint may turn between a manipulation's waypoints (a few cm, 30 deg apart)


def tcp_position(d: mujoco.MjData, site: int) -> np.ndarray:
    """[3] world position of the tool centre point, ``TCP_OFFSET`` along the flange
    site's z axis, in the kinematics of ``d``."""
    return d.site_xpos[site] + d.site_xmat[site].reshape(3, 3)[:, 2] * TCP_OFFSET


@dataclass(frozen=True)
class WorldConfig:
    camera: CameraConfig = field(default_factory=CameraConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    ik: IKConfig = field(default_factory=IKConfig)
    pose_error: Literal["realistic", "exact"] = "realistic"
    joint_speed: float = 1.5  # rad/s, fastest joint during a move
    # how a manipulation's joint path is timed (world/trajectory.py): "smooth" (jerk-limited,
    # ruckig) within joint_limits, or "linear" (constant speed, a wait after each segment)
    manipulation_profile: Literal["smooth", "linear"] = "smooth"
    joint_limits: JointLimits = field(default_factory=JointLimits)
    settle_time: float = 0.3  # s of simulation after a move before capturing
    path_step: float = 0.05  # rad between collision-checked configurations along a path
    object_clearance: float = 0.02  # m the robot keeps from the object when moving the camera
    # (servos lag the planned joint path by millimetres to centimetres)
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)  # for object-only renders
    # after a manipulation: wait until the object moves slower than these (m/s, rad/s) for
    # settle_hold s, at most settle_timeout s
    settle_speed: float = 0.005
    settle_angular: float = 0.05
    settle_hold: float = 0.2
    settle_timeout: float = 3.0
    # hidden hand-eye calibration error (m, degrees); its axes are drawn from hand_eye_seed
    hand_eye_error: tuple[float, float] = (0.0, 0.0)
    hand_eye_seed: int = 0

    def __post_init__(self) -> None:
        if self.manipulation_profile not in ("smooth", "linear"):
            raise ValueError(f"manipulation_profile must be 'smooth' or 'linear', got {self.manipulation_profile!r}")
        if self.pose_error not in ("realistic", "exact"):
            raise ValueError(f"pose_error must be 'realistic' or 'exact', got {self.pose_error!r}")
        t, deg = self.hand_eye_error
        if not (0.0 <= t <= 0.1 and 0.0 <= deg <= 20.0):
            raise ValueError(f"hand_eye_error must be (0..0.1 m, 0..20 deg), got {self.hand_eye_error}")


def hand_eye_offset(error: tuple[float, float], seed: int) -> np.ndarray:
    """The believed-from-true camera offset [4,4] in the camera frame: a rotation of
    ``error[1]`` degrees about a random axis and a translation of ``error[0]`` m in a
    random direction (both drawn from ``seed``)."""
    from ..geometry import axis_angle, make_pose

    rng = np.random.default_rng(seed)
    ax, tr = rng.normal(size=3), rng.normal(size=3)
    return make_pose(axis_angle(ax / np.linalg.norm(ax), np.radians(error[1])), error[0] * tr / np.linalg.norm(tr))


def _pose(pos: np.ndarray, mat: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(mat).reshape(3, 3)
    T[:3, 3] = pos
    return T


def _renderer(m: mujoco.MjModel, cam: CameraConfig) -> mujoco.Renderer:
    try:
        return mujoco.Renderer(m, cam.height, cam.width)
    except Exception as e:  # MuJoCo raises FatalError / RuntimeError without a GL context
        import os

        raise RuntimeError(
            f"offscreen rendering is unavailable with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} ({e}). "
            "On Debian/Ubuntu install libegl1 libegl-mesa0 libgl1-mesa-dri (EGL), or libosmesa6 and set "
            "MUJOCO_GL=osmesa"
        ) from e


def _request_rng(*arrays: np.ndarray) -> np.random.Generator:
    """A generator seeded by the request itself (poses, joints; rounded to 1e-6), so that
    the same query draws the same IK restarts wherever and whenever it is asked."""
    flat = np.concatenate([np.asarray(a, dtype=np.float64).ravel() for a in arrays])
    return np.random.default_rng(np.frombuffer(np.round(flat, 6).tobytes(), dtype=np.uint32))


class SimWorld:
    """A MuJoCo tabletop with a UR5e and a wrist RGB-D camera (see module docstring)."""

    table_z = 0.0  # the table top is the world's z = 0

    def __init__(self, config: WorldConfig | None = None) -> None:
        self.cfg = config or WorldConfig()
        self.m: mujoco.MjModel | None = None
        self.obj: TexturedMesh | None = None

    # ------------------------------------------------------------------ setup
    def reset(self, obj: str | TexturedMesh = "tall_box", pose: np.ndarray | None = None, seed: int = 0) -> None:
        """Build the scene around ``obj`` (a built-in name, a path or a mesh), put the arm
        at home and the object at ``pose`` (4x4 world; default: on the table at
        ``scene.object_xy``), and let it settle. ``seed`` is accepted for the ``World``
        interface; the simulation draws nothing from it (IK restarts are seeded by each
        request, so the same scene always behaves the same)."""
        c = self.cfg
        if self.m is not None:
            self.close()  # a previous scene's renderers hold GL contexts
        self.obj = get_object(obj) if isinstance(obj, str) else obj
        scene_cfg = c.scene
        if c.pose_error == "exact" and not scene_cfg.gravity_compensation:
            from dataclasses import replace

            scene_cfg = replace(scene_cfg, gravity_compensation=True)
        self.m = compile_spec(build_scene(self.obj, c.camera, scene_cfg))
        self.d = mujoco.MjData(self.m)
        self.dc = mujoco.MjData(self.m)  # scratch data for collision queries
        m = self.m
        self.arm_q = np.array([m.joint(j).qposadr[0] for j in ARM_JOINTS])
        self.arm_act = np.array([m.actuator(j).id for j in ARM_JOINTS])
        self.grip_act = m.actuator(GRIPPER_PREFIX + "fingers_actuator").id
        self.obj_body = m.body("object").id
        self.obj_geom = m.geom("object_geom").id
        self.obj_qadr = m.joint("object_joint").qposadr[0]
        self.cam_id = m.camera("wrist_cam").id
        self.free_cam = m.camera("free_cam").id
        self.free_mocap = m.body_mocapid[m.body("free_cam_body").id]
        self.ik = SiteIK(m, "attachment_site", ARM_JOINTS, c.ik)
        root = m.body("base").id
        self.robot_bodies = {b for b in range(m.nbody) if m.body_rootid[b] == root}
        self.gripper_bodies = {b for b in self.robot_bodies if m.body(b).name.startswith(GRIPPER_PREFIX)}
        self.table_body = m.body("table").id
        self.table_geom = m.geom("table_top").id
        self.grip_q = m.joint(GRIPPER_PREFIX + "right_driver_joint").qposadr[0]
        self.grip_dof = m.joint(GRIPPER_PREFIX + "right_driver_joint").dofadr[0]
        pads = lambda side: {
            gi
            for gi in range(m.ngeom)
            if m.body(m.geom_bodyid[gi]).name.startswith(f"{GRIPPER_PREFIX}{side}_")
            and "pad" in m.body(m.geom_bodyid[gi]).name
        }
        self.left_pads, self.right_pads = pads("left"), pads("right")
        self.gripper_geoms = {gi for gi in range(m.ngeom) if m.geom_bodyid[gi] in self.gripper_bodies}
        self._robot_geom = np.array([m.geom_bodyid[gi] in self.robot_bodies for gi in range(m.ngeom)], bool)
        self._robot_colliders = [
            gi for gi in range(m.ngeom) if self._robot_geom[gi] and (m.geom_contype[gi] or m.geom_conaffinity[gi])
        ]
        self._fromto = np.zeros(6)
        self.d.qpos[self.arm_q] = HOME_Q
        self.d.ctrl[self.arm_act] = HOME_Q
        if pose is None:
            pose = np.eye(4)
            pose[:2, 3] = scene_cfg.object_xy
        err = check_rigid(pose, "object pose")
        if err:
            raise ValueError(err)
        self._set_object_pose(pose, lift=0.002)
        mujoco.mj_forward(m, self.d)
        # the fixed wrist-camera offset relative to the flange site: as it truly is, and as
        # the robot believes it is (they differ by the hand-eye calibration error)
        self.T_site_cam_true = np.linalg.inv(self._site_pose(self.d)) @ self._cam_pose(self.d)
        self.T_site_cam = self.T_site_cam_true
        if any(c.hand_eye_error):
            self.T_site_cam = self.T_site_cam_true @ hand_eye_offset(c.hand_eye_error, c.hand_eye_seed)
        self._step(0.5)  # the object drops onto the table, the arm holds home
        self._settle()  # and rests (a long object can rock for a second)
        self._renderer = _renderer(m, c.camera)
        self._obj_scene = None
        self._via = None
        self._last_plan = None  # (pose and state, answer) of the last motion query

    def _require(self) -> None:
        if self.m is None:
            raise RuntimeError("SimWorld: call reset(object) first")

    def _set_object_pose(self, T: np.ndarray, lift: float = 0.0) -> None:
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, np.asarray(T[:3, :3], dtype=np.float64).ravel())
        a = self.obj_qadr
        self.d.qpos[a : a + 3] = T[:3, 3] + np.array([0, 0, lift])
        self.d.qpos[a + 3 : a + 7] = q
        self.d.qvel[self.m.joint("object_joint").dofadr[0] : self.m.joint("object_joint").dofadr[0] + 6] = 0

    def _site_pose(self, d: mujoco.MjData) -> np.ndarray:
        s = self.ik.site
        return _pose(d.site_xpos[s], d.site_xmat[s])

    def _cam_pose(self, d: mujoco.MjData) -> np.ndarray:
        T = _pose(d.cam_xpos[self.cam_id], d.cam_xmat[self.cam_id])
        T[:3, :3] = T[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # MuJoCo camera -> OpenCV
        return T

    def _step(self, seconds: float) -> None:
        n = max(1, int(round(seconds / self.m.opt.timestep)))
        mujoco.mj_step(self.m, self.d, nstep=n)

    # ------------------------------------------------------------------ kinematics
    def _object_pose(self) -> np.ndarray:
        return _pose(self.d.xpos[self.obj_body], self.d.xmat[self.obj_body])

    def object_pose(self) -> np.ndarray:
        """Ground truth: 4x4 world pose of the object frame (bottom centre of its bounding
        box at rest). For evaluation and tests; the world's own motion code uses it
        privately, planners never."""
        self._require()
        return self._object_pose()

    def joints(self) -> np.ndarray:
        self._require()
        return self.d.qpos[self.arm_q].copy()

    def camera_pose(self) -> np.ndarray:
        """Achieved camera pose as the robot knows it: forward kinematics of the measured
        joints and its (possibly wrong) hand-eye calibration."""
        self._require()
        d = self.ik.d
        d.qpos[:] = self.d.qpos
        mujoco.mj_kinematics(self.m, d)
        if self.T_site_cam is not self.T_site_cam_true:
            return self._site_pose(d) @ self.T_site_cam
        mujoco.mj_comPos(self.m, d)
        mujoco.mj_camlight(self.m, d)  # camera poses are not part of mj_kinematics
        return self._cam_pose(d)

    def true_camera_pose(self) -> np.ndarray:
        """Ground truth: where the camera really is (evaluation and tests only)."""
        self._require()
        mujoco.mj_forward(self.m, self.d)
        return self._cam_pose(self.d)

    def _collides(self, q: np.ndarray, ignore_object: bool = False, clearance: float | None = None) -> str | None:
        """None if configuration q is free, else a description of the first contact.
        ``clearance`` (m) overrides ``object_clearance`` (a path leaving it, below)."""
        dc = self._place(q)
        m = self.m
        for i in range(dc.ncon):
            con = dc.contact[i]
            b1, b2 = m.geom_bodyid[con.geom1], m.geom_bodyid[con.geom2]
            r1, r2 = b1 in self.robot_bodies, b2 in self.robot_bodies
            if not (r1 or r2):
                continue  # object on table
            if r1 and r2:
                if b1 in self.gripper_bodies and b2 in self.gripper_bodies:
                    continue  # the gripper's own linkage
                return f"self-collision {m.body(b1).name} / {m.body(b2).name}"
            other = b2 if r1 else b1
            if ignore_object and other == self.obj_body:
                continue
            return f"robot touches {m.body(other).name}"
        c = self.cfg.object_clearance if clearance is None else clearance
        if not ignore_object and c > 0:
            dist, gi = self._nearest_to_object(c)
            if dist < c:
                return f"robot within {c * 100:.1f} cm of the object ({m.body(m.geom_bodyid[gi]).name})"
        return None

    def _place(self, q: np.ndarray) -> mujoco.MjData:
        """The collision-checking data ``self.dc`` with the arm at configuration q and
        everything else as now, positions computed."""
        self.dc.qpos[:] = self.d.qpos
        self.dc.qpos[self.arm_q] = q
        mujoco.mj_fwdPosition(self.m, self.dc)
        return self.dc

    def _nearest_to_object(self, upto: float) -> tuple[float, int]:
        """(distance m, geom) of the robot geom nearest the object in ``self.dc`` as last
        positioned, distances capped at ``upto``."""
        best, best_gi = upto, -1
        for gi in self._robot_colliders:
            d = mujoco.mj_geomDistance(self.m, self.dc, gi, self.obj_geom, upto, self._fromto)
            if d < best:
                best, best_gi = d, gi
        return best, best_gi

    def _object_distance(self, q: np.ndarray, upto: float) -> float:
        """Smallest distance (m) from the robot at configuration q to the object, capped at ``upto``."""
        self._place(q)
        return self._nearest_to_object(upto)[0]

    def _path_collision(self, q0: np.ndarray, q1: np.ndarray, ignore_object: bool = False) -> str | None:
        """None if the straight joint path q0 → q1 is free (checked every ``path_step``).

        A start already inside the object's clearance (the object settled toward the
        arm, or the arm sagged toward it) may leave it: along the path the robot must
        not come closer to the object than it starts, less 1 mm for the discretisation;
        without this every path from there "collides" and the arm is stuck."""
        clearance = None
        c = self.cfg.object_clearance
        if not ignore_object and c > 0:
            d0 = self._object_distance(q0, c)
            if d0 < c:
                clearance = max(d0 - 0.001, 0.0)
        n = max(1, int(np.ceil(np.abs(q1 - q0).max() / self.cfg.path_step)))
        for t in np.linspace(0, 1, n + 1)[1:]:
            hit = self._collides(q0 + t * (q1 - q0), ignore_object, clearance)
            if hit:
                return hit
        return None

    def _solutions(
        self,
        T_site: np.ndarray,
        q_from: np.ndarray,
        restarts: int | None = None,
        ignore_object: bool = False,
        rng: np.random.Generator | None = None,
        seed_current: bool = True,
        nearest: bool = False,
    ) -> tuple[list[np.ndarray], Failure | None, str]:
        """Collision-free IK solutions for a flange pose (closest to ``q_from`` first), or
        why there are none. The restarts are seeded by the pose (``rng`` overrides): a
        query with fewer restarts and without the descent from the current joints
        (``seed_current=False``, as ``reachable`` asks) tries a subset of the starts a
        full query tries, so what ``reachable`` finds, ``move_camera`` finds too, from
        wherever the arm is then (with the closed form both see every solution).
        ``nearest``: only the collision-free solution nearest ``q_from`` (L2), checking
        the candidates nearest first and stopping at the first free one."""
        shoulder = self.d.xpos[self.m.body("shoulder_link").id]
        if np.linalg.norm(T_site[:3, 3] - shoulder) > REACH:
            return (
                [],
                Failure.UNREACHABLE,
                f"{np.linalg.norm(T_site[:3, 3] - shoulder):.3f} m from the shoulder (reach {REACH} m)",
            )
        if rng is None:
            rng = _request_rng(T_site)
        # a planning query (not from the current joints) keeps to the branches of the arm's
        # joints and of home, as descents from those starts do: a configuration on another
        # branch is often free while every path to it, through the table, is not
        branches_of = None if seed_current else [q_from, HOME_Q]
        sols, ep, er = self.ik.solve_all(
            T_site,
            q_from,
            self.d.qpos,
            rng,
            extra_seeds=[HOME_Q],
            restarts=restarts,
            seed_current=seed_current,
            branches_of=branches_of,
        )
        if not sols:
            return [], Failure.IK_FAILED, f"no IK solution (best error {ep * 1000:.2f} mm, {np.degrees(er):.2f} deg)"
        if nearest:
            sols = sorted(sols, key=lambda q: float(np.linalg.norm(q - q_from)))
        free, hit = [], None
        for q in sols:
            h = self._collides(q, ignore_object)
            if h is None:
                free.append(q)
                if nearest:
                    break
            hit = hit or h
        if not free:
            return [], Failure.COLLISION, f"target configuration collides: {hit}"
        return free, None, ""

    def _solve(
        self,
        T_site: np.ndarray,
        q_from: np.ndarray,
        restarts: int | None = None,
        ignore_object: bool = False,
        rng: np.random.Generator | None = None,
    ) -> tuple[np.ndarray | None, Failure | None, str]:
        sols, fail, detail = self._solutions(T_site, q_from, restarts, ignore_object, rng)
        return (sols[0] if sols else None), fail, detail

    def reachable(self, poses: np.ndarray, restarts: int = 2) -> np.ndarray:
        """[N] bool: is each camera pose [N,4,4] reachable without collision (no motion,
        no rendering; cheaper IK than ``move_camera``, whose starts include these, so a
        pose found here has a collision-free configuration there too; its path is checked
        only when the pose is asked for)."""
        return np.isfinite(self.joint_distance(poses, restarts))

    def joint_distance(self, poses: np.ndarray, restarts: int = 2) -> np.ndarray:
        """[N] joint-space distance (rad, L2) from the current joints to the nearest
        collision-free IK solution of each camera pose [N,4,4]; inf where ``reachable``
        would say no (same solutions)."""
        self._require()
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        out = np.full(len(poses), np.inf)
        inv = np.linalg.inv(self.T_site_cam)
        q_now = self.joints()
        for i, c2w in enumerate(poses):
            if check_rigid(c2w) is None and c2w[2, 3] > 0.02:
                sols, _, _ = self._solutions(c2w @ inv, q_now, restarts=restarts, seed_current=False, nearest=True)
                if sols:
                    out[i] = float(np.linalg.norm(sols[0] - q_now))
        return out

    # ------------------------------------------------------------------ motion
    def _drive(
        self,
        q_target: np.ndarray,
        grip: float | None = None,
        profile: str = "linear",
        settle: bool = True,
        speed: float | None = None,
        until: Callable[[], bool] | None = None,
    ) -> MotionCost:
        """Servo the arm along a straight joint-space line to q_target with the given
        time profile (``trajectory``; ``speed`` rad/s overrides ``joint_speed`` for the
        linear one), then settle for ``settle_time`` if ``settle``. ``until``: checked
        every 10 ms; when it holds, the arm stops where it is commanded then (a guarded
        move: only for slow motions, the stop is not jerk-limited)."""
        q0 = self.d.ctrl[self.arm_act].copy()
        dt = self.m.opt.timestep
        if profile == "smooth":
            targets = smooth_profile(q0, q_target, self.cfg.joint_limits, dt)
        else:
            targets = linear_profile(q0, q_target, speed or self.cfg.joint_speed, dt)
        every = max(1, int(round(0.01 / dt)))
        if grip is not None:
            self.d.ctrl[self.grip_act] = grip
        mujoco.mj_forward(self.m, self.d)  # positions of this state, also right after set_state
        q_prev, p_prev = self.joints(), self._tcp_position()
        joint, tool = 0.0, 0.0
        n = 0
        for target in targets:
            self.d.ctrl[self.arm_act] = target
            mujoco.mj_step(self.m, self.d)
            n += 1
            q, p = self.d.qpos[self.arm_q], self._tcp_position()
            joint += float(np.linalg.norm(q - q_prev))
            tool += float(np.linalg.norm(p - p_prev))
            q_prev, p_prev = q.copy(), p
            if until is not None and n % every == 0 and until():
                break
        wait = self.cfg.settle_time if settle else dt  # _step runs at least one step
        self._step(wait)
        if self.cfg.pose_error == "exact" and n == len(targets):
            self.d.qpos[self.arm_q] = q_target
            self.d.qvel[:] = 0
            mujoco.mj_forward(self.m, self.d)
        return MotionCost(joint, tool, n * dt + wait)

    def _tcp_position(self) -> np.ndarray:
        return tcp_position(self.d, self.ik.site)

    def _via_points(self) -> list[np.ndarray]:
        """Intermediate configurations for detours: home, and the camera 0.4 m above the object."""
        if getattr(self, "_via", None) is None:
            from .camera import look_at

            c = self._object_pose()[:3, 3]
            above = look_at(c + [0.0, 0.0, 0.4], c, up=(1.0, 0.0, 0.0))
            q, _, _ = self._solve(above @ np.linalg.inv(self.T_site_cam), HOME_Q)
            self._via = [HOME_Q] + ([q] if q is not None else [])
        return self._via

    def _free_path(self, q_now: np.ndarray, sols: list[np.ndarray]) -> tuple[list[np.ndarray] | None, str | None]:
        """Configurations to drive through to the first solution reachable from ``q_now``
        by a collision-free joint path: directly, else through home or a pose high above
        the object. (None, the first collision) when every one collides.

        When the arm as measured is itself in contact (a sagging arm can come to rest on
        the table at a low view), paths are checked from the configuration the servos
        hold instead: that is where the next motion's reference starts, and it was
        checked free when it was planned. Otherwise every path would start in collision
        and the arm could never leave."""
        if self._collides(q_now) is not None:
            q_held = self.d.ctrl[self.arm_act].copy()
            if self._collides(q_held) is None:
                q_now = q_held
        first_hit = None
        for q in sols:
            hit = self._path_collision(q_now, q)
            if hit is None:
                return [q], None
            first_hit = first_hit or hit
            for w in self._via_points():
                if not self._path_collision(q_now, w) and not self._path_collision(w, q):
                    return [w, q], None
        return None, first_hit

    def _camera_path(self, c2w: np.ndarray) -> tuple[list[np.ndarray] | None, Failure | None, str]:
        """The configurations ``move_camera`` would drive through to reach ``c2w`` from the
        current joints, or (None, why not, detail). The last answer is kept for the same
        pose and state (``plan_camera`` then ``move_camera`` solve once)."""
        key = (c2w.tobytes(), self.d.qpos.tobytes())
        if self._last_plan is not None and self._last_plan[0] == key:
            return self._last_plan[1]
        ans = self._plan_path(c2w)
        self._last_plan = (key, ans)
        return ans

    def _plan_path(
        self, c2w: np.ndarray, q_now: np.ndarray | None = None
    ) -> tuple[list[np.ndarray] | None, Failure | None, str]:
        """The configurations to drive through from ``q_now`` (default: the joints) to
        reach ``c2w``, or (None, why not, detail)."""
        err = check_rigid(c2w, "camera pose")
        if err:
            return None, Failure.INVALID, err
        if c2w[2, 3] < 0.02:
            return None, Failure.UNREACHABLE, f"camera height {c2w[2, 3]:.3f} m is at or below the table"
        q_now = self.joints() if q_now is None else q_now
        sols, fail, detail = self._solutions(c2w @ np.linalg.inv(self.T_site_cam), q_now)
        if not sols:
            return None, fail, detail
        path, hit = self._free_path(q_now, sols)
        if path is None:
            return None, Failure.COLLISION, f"every path collides ({hit})"
        return path, None, ""

    def motion_time(self, poses: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
        """[N] s: how long ``move_camera`` would take to reach each camera pose [N,4,4]
        (world, OpenCV): its IK and collision-free path, a detour through home or above
        the object included, each segment at ``joint_speed`` and followed by the
        ``settle_time`` wait. From the current joints, or with ``start`` [4,4] from where a
        move to that pose would leave the arm (the next view of a planned batch). inf
        where no path is found. Moves nothing: the motion planner's own estimate, as a
        real robot's planner would give it."""
        self._require()
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        out = np.full(len(poses), np.inf)
        q0, q_held = self.joints(), self.d.ctrl[self.arm_act].copy()  # the servos' profile starts where they hold
        if start is not None:
            path, _, _ = self._plan_path(np.asarray(start, dtype=np.float64))
            if path is None:
                return out
            q0 = q_held = path[-1]
        for i, c2w in enumerate(poses):
            path, _, _ = self._plan_path(c2w, q0)
            if path is not None:
                out[i] = self._path_time(q_held, path)
        return out

    def _path_time(self, q0: np.ndarray, path: list[np.ndarray]) -> float:
        """Seconds ``_drive`` takes along ``path`` from ``q0`` (the linear profile, as camera moves use)."""
        dt, t = self.m.opt.timestep, 0.0
        for q in path:
            t += linear_steps(q0, q, self.cfg.joint_speed, dt) * dt + self.cfg.settle_time
            q0 = q
        return t

    def plan_camera(self, c2w: np.ndarray) -> tuple[Failure | None, str]:
        """Would ``move_camera(c2w)`` find a collision-free motion from where the arm is
        now? (None, "") if so, else (why not, detail). Moves nothing: the motion
        planner's query a real robot makes before it moves (same IK starts and path
        checks as ``move_camera``, so the answer is the one execution would give)."""
        self._require()
        _, fail, detail = self._camera_path(np.asarray(c2w, dtype=np.float64))
        return fail, detail

    def move_camera(self, c2w: np.ndarray) -> Observation:
        """Move the wrist camera to ``c2w`` (OpenCV camera-to-world) and capture.

        IK with restarts, a collision-checked joint-space path (via home if the direct
        path collides), servoing, then an RGB-D capture. On failure nothing moves and the
        observation says why.
        """
        self._require()
        t0 = time.perf_counter()
        c2w = np.asarray(c2w, dtype=np.float64)
        path, fail, detail = self._camera_path(c2w)
        if path is None:
            return Observation(success=False, c2w_commanded=c2w, failure=fail, detail=detail)
        t_ik = time.perf_counter()
        obj_before = self._object_pose()
        cost = MotionCost()
        for w in path:
            cost = cost + self._drive(w)
        t_move = time.perf_counter()
        obs = self.capture(commanded=c2w)
        obs.cost = cost
        moved = float(np.linalg.norm(self._object_pose()[:3, 3] - obj_before[:3, 3]))
        if moved > 0.005:
            obs.object_moved = moved
            obs.detail = f"the object moved {moved * 1000:.0f} mm during the motion"
        obs.timings.update(ik_s=t_ik - t0, motion_s=t_move - t_ik, total_s=time.perf_counter() - t0)
        return obs

    def _tcp_configs(self, waypoints: np.ndarray) -> tuple[list[np.ndarray], int, Failure | None, str]:
        """Joint configurations for TCP waypoints [M,4,4], stopping at the first that fails.

        The arm reaches the first waypoint (the stand-off) keeping clear of the object, by
        a detour if need be, as when moving the camera; from there on contact with the
        object is allowed (that is the manipulation) but not with the table or itself, and
        each waypoint takes the configuration nearest the previous one. The stand-off's
        configurations are tried nearest the arm's first, at most ``STANDOFF_BRANCHES`` of
        them, until the whole sequence works from one: from an arm left with its wrist
        turned by the views before, the nearest one can reach the grasp and not the turn.
        A waypoint whose configuration is more than ``MAX_WAYPOINT_STEP`` from the previous
        one fails the sequence: at a joint's limit the nearest solution turns the wrist
        the other way round, and the object with it. Returns (configurations to drive
        through, how many of them are a detour, failure, detail); the first
        configuration's failure when none works."""
        tcp = np.eye(4)
        tcp[2, 3] = TCP_OFFSET
        inv_tcp = np.linalg.inv(tcp)
        q_now = self.joints()
        wps = np.asarray(waypoints, dtype=np.float64).reshape(-1, 4, 4)
        rng = _request_rng(wps, q_now)  # the check and the execution agree
        err = check_rigid(wps[0], "waypoint 0")
        if err:
            return [], 0, Failure.INVALID, err
        sols, fail, detail = self._solutions(wps[0] @ inv_tcp, q_now, ignore_object=False, rng=rng)
        if not sols:
            return [], 0, fail, f"waypoint 0: {detail}"
        first = None
        for q0 in sols[:STANDOFF_BRANCHES]:
            path, hit = self._free_path(q_now, [q0])
            if path is None:
                out = [], 0, Failure.COLLISION, f"waypoint 0: {hit}"
            else:
                out = self._tcp_chain(list(path), len(path) - 1, q0, wps, inv_tcp, rng)
            if out[2] is None:
                return out
            first = first or out
        return first

    def _tcp_chain(
        self,
        qs: list[np.ndarray],
        detour: int,
        q_prev: np.ndarray,
        wps: np.ndarray,
        inv_tcp: np.ndarray,
        rng: np.random.Generator,
    ) -> tuple[list[np.ndarray], int, Failure | None, str]:
        """``_tcp_configs`` after the stand-off (``qs``: the path to it, ending at ``q_prev``):
        the configurations of waypoints 1.. of ``wps``, each nearest the previous one and
        joined to it by a path free of the table and the robot."""
        for i, T in enumerate(wps[1:], 1):
            err = check_rigid(T, f"waypoint {i}")
            if err:
                return qs, detour, Failure.INVALID, err
            q, fail, detail = self._solve(T @ inv_tcp, q_prev, ignore_object=True, rng=rng)
            if q is None:
                return qs, detour, fail, f"waypoint {i}: {detail}"
            k = int(np.argmax(np.abs(q - q_prev)))
            if abs(q[k] - q_prev[k]) > MAX_WAYPOINT_STEP:
                return (
                    qs,
                    detour,
                    Failure.IK_FAILED,
                    f"waypoint {i}: joint {k + 1} would swing {abs(q[k] - q_prev[k]):.1f} rad from the previous "
                    "waypoint (at its limit the nearest solution is a turn the other way round)",
                )
            hit = self._path_collision(q_prev, q, ignore_object=True)
            if hit:
                return qs, detour, Failure.COLLISION, f"waypoint {i}: {hit}"
            qs.append(q)
            q_prev = q
        return qs, detour, None, ""

    def tcp_reachable(self, waypoints: np.ndarray, gripper_closed: bool = True) -> bool:
        """Whether every TCP waypoint [M,4,4] has an IK solution joined to the previous one
        (the first to the arm's configuration now) by a path free of the table and of the
        robot itself, with the fingers closed (a push) or open (a grasp). Nothing moves;
        the object is assumed not in the way."""
        self._require()
        saved = self.get_state()
        self._close_gripper(GRIP_CLOSED if gripper_closed else GRIP_OPEN)  # as execution does before it plans
        _, _, fail, _ = self._tcp_configs(waypoints)
        self.set_state(saved)
        return fail is None

    def _close_gripper(self, grip: float) -> MotionCost:
        self.d.ctrl[self.grip_act] = grip
        self._step(0.3)
        return MotionCost(time_s=0.3)

    def gripper_opening(self) -> float:
        """The fingers' driver angle as the gripper reports it, rad (0 open, about 0.8 closed
        on nothing): the robot's own reading of whether something is between the fingers."""
        self._require()
        return float(self.d.qpos[self.grip_q])

    def _touching(self, geoms: set[int], other: int | set[int]) -> bool:
        """Whether any geom in ``geoms`` is in contact with ``other`` (a geom or a set of them) now."""
        others = other if isinstance(other, set) else {other}
        for i in range(self.d.ncon):
            c = self.d.contact[i]
            if (c.geom1 in geoms and c.geom2 in others) or (c.geom2 in geoms and c.geom1 in others):
                return True
        return False

    def _fingers_hold(self) -> bool:
        """Both fingers' pads touch the object and the fingers have stopped closing (the
        gripper's object detection: contact and force)."""
        return (
            self._touching(self.left_pads, self.obj_geom)
            and self._touching(self.right_pads, self.obj_geom)
            and abs(float(self.d.qvel[self.grip_dof])) < 0.05
        )

    def _grasp(self, watch: Callable[[], object] = lambda: None) -> tuple[bool, MotionCost]:
        """Close the fingers with the actuator until they hold the object (at most
        ``GRASP_TIMEOUT`` s), then let the force build for a moment. (held, cost);
        ``watch()`` is called every 20 ms."""
        self.d.ctrl[self.grip_act] = GRIP_CLOSED
        dt = self.m.opt.timestep
        chunk = max(1, int(round(0.02 / dt)))
        t = 0.0
        while t < GRASP_TIMEOUT:
            mujoco.mj_step(self.m, self.d, nstep=chunk)
            t += chunk * dt
            watch()
            if t > 0.1 and self._fingers_hold():
                self._step(0.15)
                watch()
                return True, MotionCost(time_s=t + 0.15)
        return False, MotionCost(time_s=t)

    def _holding(self) -> bool:
        """What the gripper reports: the fingers stopped short of closing on nothing."""
        return self.gripper_opening() < GRIP_EMPTY

    def _penetration(self) -> float:
        """Deepest interpenetration (m, >= 0) of the gripper into the object now (ground truth, for tests)."""
        deepest = 0.0
        for i in range(self.d.ncon):
            c = self.d.contact[i]
            if self.obj_geom in (c.geom1, c.geom2) and ({c.geom1, c.geom2} & self.gripper_geoms):
                deepest = max(deepest, -float(c.dist))
        return deepest

    def execute_reorientation(self, waypoints: np.ndarray, phases: tuple[str, ...]) -> ManipulationResult:
        """Pick the object up, turn it and put it down: TCP ``waypoints`` [M,4,4] (world)
        with one phase name each (``grasps.Reorientation``). The object moves only through
        contact with the fingers and the table.

        Open the fingers; reach the stand-off keeping clear of the object; come down to
        the grasp; close until the fingers hold (``_grasp``); lift, and if the gripper then
        closes on nothing the grasp failed (open, back up to the stand-off); turn, and if
        it lets go on the way the object was dropped (open where it is); come down to
        ``place``, then slowly towards ``descend`` until the object touches the table (a
        wrist force sensor's event); open; retreat; close the fingers again for the views.
        Every segment jerk-limited like a knock-over's. ``grip`` in the result: "held",
        "grasp_failed" or "dropped"."""
        self._require()
        if len(phases) != len(waypoints):
            raise ValueError(f"execute_reorientation: {len(waypoints)} waypoints but {len(phases)} phases")
        before = self._object_pose()
        saved = self.get_state()
        cost = self._close_gripper(GRIP_OPEN)
        qs, detour, fail, detail = self._tcp_configs(waypoints)
        if fail is not None:  # planned before anything moves: nothing is executed
            self.set_state(saved)
            return ManipulationResult(False, before, self._object_pose(), fail, detail, 0, cost=MotionCost())
        profile = self.cfg.manipulation_profile
        events: list[str] = []
        grip, done = "held", 0
        deepest = [0.0]

        def watch() -> bool:  # every 10 ms of motion: how deep the gripper is in the object (ground truth)
            deepest[0] = max(deepest[0], self._penetration())
            return False

        for i, q in enumerate(qs):
            phase = phases[max(0, i - detour)]
            if phase == "descend":
                touched = lambda: watch() or self._object_on_table()
                cost = cost + self._drive(q, profile="linear", speed=DESCENT_SPEED, until=touched)
                events.append("touched the table" if self._object_on_table() else "released above the table")
            else:
                cost = cost + self._drive(q, profile=profile, settle=profile != "smooth", until=watch)
            watch()
            done = max(done, i - detour + 1)
            if phase == "grasp":
                held, c = self._grasp(watch)
                cost = cost + c
                events.append("fingers hold" if held else "fingers closed without a hold")
            elif phase == "lift" and not self._holding():
                grip = "grasp_failed"
                events.append("nothing in the fingers after the lift")
                cost = cost + self._close_gripper(GRIP_OPEN) + self._drive(qs[detour], profile=profile)
                break
            elif phase == "turn" and not self._holding():
                grip = "dropped"
                events.append("the object left the fingers during the turn")
                cost = cost + self._close_gripper(GRIP_OPEN)
                break
            elif phase == "descend":
                cost = cost + self._close_gripper(GRIP_OPEN)
        cost = cost + self._close_gripper(GRIP_CLOSED)
        settled, settle_s = self._settle()
        cost = cost + MotionCost(time_s=settle_s)
        self._via = None
        # back home: a turn can leave the arm on a branch from which views find its own wrist in the way
        home, _ = self._free_path(self.joints(), [HOME_Q])
        for q in home or []:
            cost = cost + self._drive(q, profile=profile)
        return ManipulationResult(
            True,
            before,
            self._object_pose(),
            None,
            "; ".join(events),
            done,
            settled,
            settle_s,
            cost,
            grip,
            events,
            deepest[0],
        )

    def _object_on_table(self) -> bool:
        return self._touching({self.obj_geom}, self.table_geom)

    def execute_trajectory(self, waypoints: np.ndarray, gripper_closed: bool = True) -> ManipulationResult:
        """Move the tool centre point (between the fingertips; tool z = approach axis)
        through ``waypoints`` [M,4,4] world poses, contact with the object allowed, then
        wait until the object has settled (``settle_*`` in the config)."""
        self._require()
        before = self._object_pose()
        saved = self.get_state()
        cost = self._close_gripper(GRIP_CLOSED if gripper_closed else GRIP_OPEN)
        qs, detour, fail, detail = self._tcp_configs(waypoints)
        if fail is not None and len(qs) - detour < 2:  # reaching the stand-off alone touches nothing: do not move
            self.set_state(saved)
            return ManipulationResult(False, before, self._object_pose(), fail, detail, 0, cost=MotionCost())
        smooth = self.cfg.manipulation_profile == "smooth"
        for i, q in enumerate(qs):  # the smooth profile comes to rest by itself: no wait between segments
            cost = cost + self._drive(q, profile=self.cfg.manipulation_profile, settle=not smooth or i == len(qs) - 1)
        settled, settle_s = self._settle()
        cost = cost + MotionCost(time_s=settle_s)
        self._via = None  # the detour above the object follows the object
        return ManipulationResult(
            fail is None, before, self._object_pose(), fail, detail, len(qs) - detour, settled, settle_s, cost
        )

    def _settle(self) -> tuple[bool, float]:
        """Step until the object is slower than the thresholds for ``settle_hold`` s."""
        c = self.cfg
        dof = self.m.joint("object_joint").dofadr[0]
        dt = self.m.opt.timestep
        still, t = 0.0, 0.0
        chunk = max(1, int(round(0.02 / dt)))
        while t < c.settle_timeout:
            mujoco.mj_step(self.m, self.d, nstep=chunk)
            t += chunk * dt
            v = self.d.qvel[dof : dof + 6]
            if np.linalg.norm(v[:3]) < c.settle_speed and np.linalg.norm(v[3:]) < c.settle_angular:
                still += chunk * dt
                if still >= c.settle_hold:
                    return True, t
            else:
                still = 0.0
        return False, t

    def get_state(self) -> dict:
        """Everything needed to continue the simulation bit for bit (for resumable runs)."""
        self._require()
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        st = np.zeros(mujoco.mj_stateSize(self.m, spec))
        mujoco.mj_getState(self.m, self.d, st, spec)
        return {"mj_state": st, "via": None if self._via is None else [q.copy() for q in self._via]}

    def set_state(self, state: dict) -> None:
        self._require()
        mujoco.mj_setState(
            self.m, self.d, np.asarray(state["mj_state"], dtype=np.float64), mujoco.mjtState.mjSTATE_INTEGRATION
        )
        mujoco.mj_forward(self.m, self.d)
        self._via = None if state.get("via") is None else [np.array(q) for q in state["via"]]

    def step_physics(self, seconds: float) -> None:
        """Advance the simulation (the arm holds its targets)."""
        self._require()
        self._step(seconds)

    # ------------------------------------------------------------------ rendering
    def _render(self, renderer: mujoco.Renderer, d: mujoco.MjData, cam: int, geom: int):
        out = []
        for mode in ("rgb", "depth", "seg"):
            if mode == "depth":
                renderer.enable_depth_rendering()
            elif mode == "seg":
                renderer.disable_depth_rendering()
                renderer.enable_segmentation_rendering()
            renderer.update_scene(d, camera=cam)
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            out.append(renderer.render().copy())
        renderer.disable_segmentation_rendering()
        rgb = out[0].astype(np.float32) / 255.0
        depth = out[1].astype(np.float32)
        depth[depth >= self.cfg.camera.zfar * 0.999] = 0.0
        seg = out[2]
        is_geom = seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
        mask = is_geom & (seg[..., 0] == geom)
        return rgb, depth, mask, np.where(is_geom, seg[..., 0], -1)

    def capture(self, commanded: np.ndarray | None = None) -> Observation:
        """RGB-D + mask from the wrist camera where it is now."""
        self._require()
        t0 = time.perf_counter()
        mujoco.mj_forward(self.m, self.d)
        rgb, depth, mask, geom_ids = self._render(self._renderer, self.d, self.cam_id, self.obj_geom)
        robot_mask = (geom_ids >= 0) & self._robot_geom[np.clip(geom_ids, 0, None)]
        c2w = self.camera_pose()
        return Observation(
            success=True,
            c2w_commanded=c2w if commanded is None else commanded,
            c2w=c2w,
            K=self.cfg.camera.K,
            rgb=rgb,
            depth=depth,
            mask=mask,
            joints=self.joints(),
            robot_mask=robot_mask,
            timings={"render_s": time.perf_counter() - t0},
        )

    def _place_free_camera(self, d: mujoco.MjData, mocap: int, c2w: np.ndarray) -> None:
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(c2w[:3, :3]).ravel())
        d.mocap_pos[mocap] = c2w[:3, 3]
        d.mocap_quat[mocap] = q

    def render_from(self, c2w: np.ndarray):
        """(rgb, depth, mask) of the whole scene from any pose, without moving the robot."""
        self._require()
        self._place_free_camera(self.d, self.free_mocap, np.asarray(c2w, dtype=np.float64))
        mujoco.mj_forward(self.m, self.d)
        return self._render(self._renderer, self.d, self.free_cam, self.obj_geom)[:3]

    # ------------------------------------------------------------------ ground truth
    def object_mesh_world(self):
        """Ground-truth mesh (trimesh) at the object's current pose, world frame, m."""
        self._require()
        mesh = self.obj.trimesh()
        mesh.apply_transform(self._object_pose())
        return mesh

    def object_record(self, folder) -> dict:
        """object.json contents: mesh path, scale, offset and 4x4 world pose, so anyone can
        check captured depth against the mesh. Procedural meshes are written to
        ``folder/object/``."""
        from pathlib import Path

        from .objects import save_obj

        self._require()
        obj = self.obj
        if obj.source.startswith("procedural:"):
            mesh_path = save_obj(obj, Path(folder) / "object", stem=obj.name)
            note = "procedural object, mesh written in its object frame"
        else:
            mesh_path = Path(obj.source)
            note = "object frame = file vertices x scale + offset (bottom centre of the bounding box at the origin)"
        return {
            "name": obj.name,
            "mesh_path": str(mesh_path),
            "scale": obj.scale,
            "offset": obj.meta.get("offset", [0.0, 0.0, 0.0]),
            "pose": self._object_pose().tolist(),
            "units": "m",
            "note": note,
        }

    def render_object_only(self, poses: np.ndarray, background: tuple[float, float, float] | None = None):
        """Renders of the object alone (no table, no robot) at its current pose, against a
        fixed background: a list of (rgb, depth, mask), one per camera pose [N,4,4]."""
        self._require()
        if self._obj_scene is None:
            m = compile_spec(build_object_scene(self.obj, self.cfg.camera, self.cfg.scene.lights))
            d = mujoco.MjData(m)
            r = _renderer(m, self.cfg.camera)
            self._obj_scene = (
                m,
                d,
                r,
                m.body_mocapid[m.body("object").id],
                m.body_mocapid[m.body("free_cam_body").id],
                m.camera("free_cam").id,
                m.geom("object_geom").id,
            )
        m, d, r, obj_mocap, cam_mocap, cam, geom = self._obj_scene
        bg = np.asarray(background if background is not None else self.cfg.background, dtype=np.float32)
        T = self._object_pose()
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, T[:3, :3].ravel())
        d.mocap_pos[obj_mocap] = T[:3, 3]
        d.mocap_quat[obj_mocap] = q
        out = []
        for c2w in np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4):
            self._place_free_camera(d, cam_mocap, c2w)
            mujoco.mj_forward(m, d)
            rgb, depth, mask, _ = self._render(r, d, cam, geom)
            rgb = np.where(mask[..., None], rgb, bg)
            depth = np.where(mask, depth, 0.0).astype(np.float32)
            out.append((rgb.astype(np.float32), depth, mask))
        return out

    def close(self) -> None:
        """Release the offscreen renderers (GL contexts)."""
        for r in (getattr(self, "_renderer", None), self._obj_scene[2] if getattr(self, "_obj_scene", None) else None):
            if r is not None:
                r.close()
        self._renderer = None
        self._obj_scene = None

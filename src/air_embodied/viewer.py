"""Watch an episode in the browser (viser): a replay of a run directory, or live while it runs.

    air-embodied view RUN_DIR [--port 8080]
    air-embodied run ... --viewer [--port 8080]

Everything is read from the run directory (``checkpoints/``, ``capture/transforms.json``,
``steps.jsonl``, ``agent/``), so the viewer never slows the episode's own computation: a
watcher thread polls the files once a second. The scene is in the world frame:

- the model of the chosen step as Gaussian splats, placed by the step's T_world_object;
- every captured view as a camera frustum with its thumbnail, coloured by step (blue →
  yellow); the commanded pose as a small grey frustum joined to the achieved one by a
  line, the error in the step's text; failed attempts as red frustums at their commanded
  poses;
- the robot (UR5e and gripper, the menagerie model) at the joints of the step's view;
- the planner: a scoring baseline's candidates (points at the candidate camera centres,
  coloured by score, dark blue → red; grey: not scored) at the step's last pick; every
  manipulation's TCP path (orange), and for a reorientation the grasp (green, between
  the pads) and the tool's frame along the turn; for the agent: the voxel map of the last decision as
  points coloured by φ_Ω, its target regions as labelled magenta rays from the object's
  centre, and the decision's line;
- the final TSDF mesh in place of the splats (a toggle, once the run has finished);
- a step slider and the PSNR-vs-views curve.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class RunState:
    """What a run directory holds now (world frame unless named otherwise)."""

    frames: list[dict] = field(default_factory=list)
    camera: dict = field(default_factory=dict)  # transforms.json's intrinsics: fl_y, w, h
    steps: list[dict] = field(default_factory=list)
    checkpoints: list[Path] = field(default_factory=list)
    decisions: list[dict] = field(default_factory=list)
    maps: list[Path] = field(default_factory=list)
    candidates: np.ndarray | None = None  # [M,4,4] candidate camera poses, object frame

    @classmethod
    def read(cls, run: Path) -> RunState:
        def jsonl(p: Path) -> list[dict]:
            return [json.loads(x) for x in p.read_text().splitlines() if x.strip()] if p.exists() else []

        tf = run / "capture" / "transforms.json"
        data = json.loads(tf.read_text()) if tf.exists() else {"frames": []}
        camera = {k: data[k] for k in ("fl_y", "w", "h") if k in data}
        log = jsonl(run / "agent" / "log.jsonl")
        cand = run / "candidates.json"
        candidates = np.asarray(json.loads(cand.read_text())["c2w"]) if cand.exists() else None
        return cls(
            data["frames"],
            camera,
            jsonl(run / "steps.jsonl"),
            sorted((run / "checkpoints").glob("model_*.pt")),
            [r for r in log if r.get("event") == "decision"],
            sorted((run / "agent").glob("map_*.npz")),
            candidates,
        )

    @property
    def units(self) -> list[dict]:
        """The steps that trained the model (one per checkpoint), with their n_views."""
        return [s for s in self.steps if "n_views" in s and "psnr" in s]

    def steps_until(self, n_views: int) -> list[dict]:
        """The steps (views, failed attempts, manipulations) up to the one that brought the
        run to ``n_views`` views."""
        out = []
        for s in self.steps:
            out.append(s)
            if s.get("n_views", 0) >= n_views:
                break
        return out


def splat_arrays(params: dict) -> dict:
    """viser splat inputs from trainer parameters: centres [N,3], covariances [N,3,3]
    (R diag(s^2) R^T), rgbs [N,3] from the SH DC term, opacities [N,1]."""
    import torch

    from .splat.projection import quat_to_rotmat
    from .splat.sh import C0

    R = quat_to_rotmat(params["quats"].double()).numpy()
    s = torch.exp(params["scales"].double()).numpy()
    cov = np.einsum("nij,nj,nkj->nik", R, s**2, R)
    rgb = np.clip(0.5 + C0 * params["sh0"][:, 0].double().numpy(), 0, 1)
    op = torch.sigmoid(params["opacities"].double()).numpy()
    return {
        "centers": params["means"].double().numpy().astype(np.float32),
        "covariances": cov.astype(np.float32),
        "rgbs": rgb.astype(np.float32),
        "opacities": op[:, None].astype(np.float32),
    }


def _wxyz(R: np.ndarray) -> np.ndarray:
    """A 3x3 rotation as viser's (w, x, y, z) quaternion."""
    import torch

    from .splat.gaussians import rotmat_to_quat

    return rotmat_to_quat(torch.as_tensor(np.asarray(R, np.float64))[None])[0].numpy()


_GL = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL <-> OpenCV camera axes


def _step_colour(i: int, n: int) -> tuple[int, int, int]:
    t = i / max(n - 1, 1)
    return (int(40 + 215 * t), int(80 + 150 * t), int(220 - 190 * t))


class Robot:
    """The UR5e + gripper meshes of the run's scene, posed by joint readings (MuJoCo FK)."""

    def __init__(self, obj: str) -> None:
        import mujoco

        from .world import SimWorld

        self.w = SimWorld()
        self.w.reset(obj)
        m = self.w.m
        self.geoms = [
            g
            for g in range(m.ngeom)
            if m.geom_bodyid[g] in self.w.robot_bodies
            and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
            and m.geom_rgba[g, 3] > 0
            and m.geom_group[g] < 3
        ]
        self.meshes = []
        for g in self.geoms:
            k = m.geom_dataid[g]
            v = m.mesh_vert[m.mesh_vertadr[k] : m.mesh_vertadr[k] + m.mesh_vertnum[k]].copy()
            f = m.mesh_face[m.mesh_faceadr[k] : m.mesh_faceadr[k] + m.mesh_facenum[k]].copy()
            self.meshes.append((v, f, tuple(int(255 * c) for c in m.geom_rgba[g, :3])))

    def poses(self, joints) -> list[tuple[np.ndarray, np.ndarray]]:
        import mujoco

        d = self.w.dc
        d.qpos[:] = self.w.d.qpos
        d.qpos[self.w.arm_q] = joints
        mujoco.mj_kinematics(self.w.m, d)
        return [(d.geom_xpos[g].copy(), d.geom_xmat[g].reshape(3, 3).copy()) for g in self.geoms]

    def close(self) -> None:
        self.w.close()


class Viewer:
    """A viser server showing ``run`` (see module docstring). ``live``: keep polling;
    ``cfg``: the episode's config (default: the run's config.json)."""

    def __init__(
        self,
        run: str | Path,
        port: int = 8080,
        host: str = "127.0.0.1",
        live: bool = False,
        robot: bool = True,
        cfg: dict | None = None,
    ) -> None:
        try:
            import viser
        except ImportError as e:
            raise RuntimeError("the viewer needs viser: pip install -e '.[viewer]'") from e
        self.run = Path(run)
        if cfg is None and not (self.run / "config.json").exists():
            raise ValueError(f"{self.run}: not a run directory (no config.json); give the --out of `air-embodied run`")
        self.cfg = cfg if cfg is not None else json.loads((self.run / "config.json").read_text())
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.scene.set_up_direction("+z")
        ws = np.array([*self.cfg.get("workspace_xy", (0.45, 0.0)), 0.05])
        self.server.initial_camera.position = tuple(ws + [0.45, -0.55, 0.40])
        self.server.initial_camera.look_at = tuple(ws)
        self.state = RunState()
        self.frustums: dict[int, object] = {}
        self.robot = Robot(self.cfg["object"]) if robot else None
        self.robot_nodes: list = []
        self.layers: dict[str, list] = {}  # scene handles redrawn per step, by layer
        self._lock = threading.Lock()
        self._shown_step = -1
        g = self.server.gui
        self.slider = g.add_slider("step", min=0, max=1, step=1, initial_value=0)
        self.follow = g.add_checkbox("follow the latest step", initial_value=True)
        self.show_map = g.add_checkbox("voxel map (phi_Omega > 0.5)", initial_value=False)
        self.show_mesh = g.add_checkbox("final TSDF mesh instead of splats", initial_value=False)
        self.text = g.add_markdown("")
        self.curve = g.add_markdown("")
        self.slider.on_update(lambda _: self.show(int(self.slider.value)))
        self.show_map.on_update(lambda _: self.show(int(self.slider.value), force=True))
        self.show_mesh.on_update(lambda _: self.show(int(self.slider.value), force=True))
        self.refresh()
        self._stop = threading.Event()
        if live:
            threading.Thread(target=self._watch, daemon=True).start()

    @property
    def port(self) -> int:
        return self.server.get_port()

    # ------------------------------------------------------------------ data
    def refresh(self) -> None:
        """Re-read the run directory; add new frustums; move to the latest step if following."""
        st = RunState.read(self.run)
        with self._lock:
            self.state = st
            n = len(st.checkpoints)
            self.slider.max = max(n - 1, 1)
            for i, fr in enumerate(st.frames):
                if i not in self.frustums:
                    self.frustums[i] = self._frustum(i, fr, len(st.frames), st.camera)
            self.curve.content = "**PSNR vs views**  \n" + "  \n".join(
                f"{u['n_views']} views: {u['psnr']:.2f} dB" for u in st.units
            )
        if n and (self.follow.value or self._shown_step < 0):
            self.slider.value = n - 1
            self.show(n - 1)

    def _watch(self) -> None:
        last = None
        while not self._stop.is_set():
            try:
                sig = tuple(
                    p.stat().st_mtime_ns
                    for p in (self.run / "steps.jsonl", self.run / "capture" / "transforms.json")
                    if p.exists()
                )
                if sig != last:
                    last = sig
                    self.refresh()
            except (OSError, ValueError):  # a file being replaced: read it next time
                pass
            self._stop.wait(1.0)

    def _fov_aspect(self, camera: dict) -> tuple[float, float]:
        return float(2 * np.arctan(camera["h"] / 2 / camera["fl_y"])), camera["w"] / camera["h"]

    def _frustum(self, i: int, fr: dict, n: int, camera: dict):
        from PIL import Image

        c2w = np.asarray(fr.get("world_transform_matrix", fr["transform_matrix"])) @ _GL  # OpenCV, world
        img = None
        try:
            img = np.asarray(Image.open(self.run / "capture" / fr["file_path"]).convert("RGB").resize((64, 64)))
        except OSError:
            pass
        fov, aspect = self._fov_aspect(camera)
        return self.server.scene.add_camera_frustum(
            f"/views/{i:03d}",
            fov=fov,
            aspect=aspect,
            scale=0.04,
            thickness=0.004,
            color=_step_colour(i, n),
            image=img,
            wxyz=_wxyz(c2w[:3, :3]),
            position=c2w[:3, 3],
        )

    # ------------------------------------------------------------------ one step
    def show(self, k: int, force: bool = False) -> None:
        """Show integration unit ``k``: its model, the views up to it, the robot there."""
        import torch

        with self._lock:
            st = self.state
            if not st.checkpoints or (k == self._shown_step and not force):
                return
            k = min(max(k, 0), len(st.checkpoints) - 1)
            params = torch.load(st.checkpoints[k], weights_only=False)["params"]
            units = st.units
            n_views = units[k]["n_views"] if k < len(units) else len(st.frames)
            T_wo = (
                np.asarray(st.frames[n_views - 1].get("extra", {}).get("T_world_object", np.eye(4)))
                if st.frames
                else np.eye(4)
            )
            self.server.scene.add_gaussian_splats(
                "/model", **splat_arrays(params), wxyz=_wxyz(T_wo[:3, :3]), position=T_wo[:3, 3]
            )
            self._show_mesh(st)
            steps = st.steps_until(n_views)
            self._show_commands(steps, st.camera)
            self._show_candidates(steps, st.candidates, T_wo)
            self._show_paths(steps)
            for i, h in self.frustums.items():
                h.visible = i < n_views
            if self.robot is not None and st.frames:
                joints = st.frames[n_views - 1].get("extra", {}).get("joints")
                if joints is not None:
                    self._pose_robot(np.asarray(joints))
            dec = [d for d in st.decisions if d["n_views"] <= n_views]
            maps = [m for m in st.maps if int(m.stem.split("_")[1]) < len(dec)]
            self.server.scene.remove_by_name("/agent/map")
            targets = self._layer("targets")
            if dec and maps:
                z = np.load(maps[-1])
                pts = z["centers"] @ T_wo[:3, :3].T + T_wo[:3, 3]
                if self.show_map.value:
                    om = z["attr_omega"].reshape(-1)
                    keep = om > 0.5
                    col = np.stack([om, 0.2 * np.ones_like(om), 1 - om], 1)[keep]
                    self.server.scene.add_point_cloud(
                        "/agent/map",
                        points=pts[keep].astype(np.float32),
                        colors=(col * 255).astype(np.uint8),
                        point_size=0.006,
                    )
                # the reasoner's target regions: magenta rays from the map's centre (the
                # object's) along each target direction (object frame), labelled
                c = pts.mean(0)
                tg = dec[-1]["understanding"]["targets"]
                if tg:
                    ends = np.array([c + 0.12 * (T_wo[:3, :3] @ np.asarray(t["direction"], float)) for t in tg])
                    targets.append(
                        self.server.scene.add_line_segments(
                            "/agent/targets",
                            points=np.stack([np.repeat(c[None], len(tg), 0), ends], 1).astype(np.float32),
                            colors=(220, 0, 220),
                            thickness=0.004,
                        )
                    )
                    for j, (t, e) in enumerate(zip(tg, ends)):
                        targets.append(
                            self.server.scene.add_label(
                                f"/agent/target_{j}", f"{t['region']} ({t['omega']:.2f})", position=e
                            )
                        )
            u = units[k] if k < len(units) else {}
            line = f"**step {k}**: {n_views} views, PSNR {u.get('psnr', float('nan')):.2f} dB"
            last = next((s for s in reversed(steps) if s.get("kind") == "view" and "achieved" in s), None)
            if last is not None and "pose_error_m" in last:
                line += (
                    f"  \nlast view: achieved {last['pose_error_m'] * 1000:.1f} mm / "
                    f"{np.degrees(last['pose_error_rad']):.2f} deg from the commanded pose"
                )
            n_failed = sum(1 for s in steps if s.get("kind") == "view" and not s.get("success", True))
            if n_failed:
                line += f"  \n{n_failed} failed attempt(s) (red)"
            if dec:
                d = dec[-1]["understanding"]
                line += f"  \n**agent**: {d['decision']}: {d['reason']}  \ntargets: " + ", ".join(
                    t["region"] for t in d["targets"]
                )
            self.text.content = line
            self._shown_step = k

    def _layer(self, name: str) -> list:
        """The handles of layer ``name``, after removing what it showed before."""
        for h in self.layers.pop(name, []):
            h.remove()
        return self.layers.setdefault(name, [])

    def _show_mesh(self, st: RunState) -> None:
        """The final TSDF mesh (object frame, placed by the last T_world_object) instead of
        the splats, when the toggle is on and the run has finished."""
        layer = self._layer("mesh")
        mesh_path = self.run / "mesh.ply"
        on = self.show_mesh.value and mesh_path.exists() and bool(st.frames)
        self.server.scene.get_handle_by_name("/model").visible = not on
        if on:
            import trimesh

            mesh = trimesh.load(mesh_path, process=False)
            T = np.asarray(st.frames[-1].get("extra", {}).get("T_world_object", np.eye(4)))
            layer.append(
                self.server.scene.add_mesh_simple(
                    "/mesh",
                    vertices=np.asarray(mesh.vertices, np.float32),
                    faces=np.asarray(mesh.faces, np.uint32),
                    color=(200, 200, 210),
                    wxyz=_wxyz(T[:3, :3]),
                    position=T[:3, 3],
                )
            )

    def _show_commands(self, steps: list[dict], camera: dict) -> None:
        """Commanded poses (grey frustums, a line to the achieved camera) of the views so
        far, and failed attempts (red frustums at their commanded poses); world frame."""
        layer = self._layer("commands")
        fov, aspect = self._fov_aspect(camera) if camera else (1.0, 1.0)
        segs = []
        for j, s in enumerate(steps):
            if s.get("kind") != "view" or "requested" not in s:
                continue
            req = np.asarray(s["requested"])
            if not s.get("success", True):
                layer.append(
                    self.server.scene.add_camera_frustum(
                        f"/failed/{j:03d}",
                        fov=fov,
                        aspect=aspect,
                        scale=0.03,
                        thickness=0.004,
                        color=(230, 30, 30),
                        wxyz=_wxyz(req[:3, :3]),
                        position=req[:3, 3],
                    )
                )
            elif "achieved" in s:
                layer.append(
                    self.server.scene.add_camera_frustum(
                        f"/commanded/{j:03d}",
                        fov=fov,
                        aspect=aspect,
                        scale=0.02,
                        thickness=0.002,
                        color=(150, 150, 150),
                        wxyz=_wxyz(req[:3, :3]),
                        position=req[:3, 3],
                    )
                )
                segs.append([req[:3, 3], np.asarray(s["achieved"])[:3, 3]])
        if segs:
            layer.append(
                self.server.scene.add_line_segments(
                    "/commanded/error", points=np.asarray(segs, np.float32), colors=(150, 150, 150), thickness=0.002
                )
            )

    def _show_candidates(self, steps: list[dict], candidates: np.ndarray | None, T_wo: np.ndarray) -> None:
        """A scoring planner's candidates at its last pick so far: camera centres (world),
        coloured by normalised score; grey where not scored (used, unreachable)."""
        layer = self._layer("candidates")
        pick = next((s for s in reversed(steps) if "candidate_scores" in s), None)
        if pick is None or candidates is None or len(candidates) != len(pick["candidate_scores"]):
            return
        sc = np.array([np.nan if x is None else x for x in pick["candidate_scores"]], np.float64)
        pts = candidates[:, :3, 3] @ T_wo[:3, :3].T + T_wo[:3, 3]
        col = np.full((len(sc), 3), 110.0)
        ok = np.isfinite(sc)
        if ok.any():
            t = (sc[ok] - sc[ok].min()) / max(np.ptp(sc[ok]), 1e-12)
            col[ok] = np.stack([40 + 215 * t, 40 + 40 * t, 200 - 170 * t], 1)
        layer.append(
            self.server.scene.add_point_cloud(
                "/planner/candidates", points=pts.astype(np.float32), colors=col.astype(np.uint8), point_size=0.008
            )
        )

    def _show_paths(self, steps: list[dict]) -> None:
        """Every manipulation's TCP waypoints so far as an orange polyline (world); for a
        reorientation also the grasp (a green bar between the pads, across the object)
        and the tool's frame at each step of the turn."""
        layer = self._layer("paths")
        scene = self.server.scene
        for j, s in enumerate(steps):
            if s.get("kind") != "manipulation" or not s.get("waypoints"):
                continue
            wps = np.asarray(s["waypoints"])
            p = wps[:, :3, 3]
            if len(p) >= 2:
                layer.append(
                    scene.add_line_segments(
                        f"/manipulation/{j:03d}",
                        points=np.stack([p[:-1], p[1:]], 1).astype(np.float32),
                        colors=(255, 140, 0),
                        thickness=0.004,
                    )
                )
            g = s.get("grasp")
            if g:
                c, ax, half = np.asarray(g["center"]), np.asarray(g["axis"]), g["width_m"] / 2
                layer.append(
                    scene.add_line_segments(
                        f"/manipulation/{j:03d}_grasp",
                        points=np.array([[c - ax * half, c + ax * half]], dtype=np.float32),
                        colors=(40, 200, 60),
                        thickness=0.008,
                    )
                )
            for k, phase in enumerate(s.get("phases") or []):
                if phase == "turn" and k < len(wps):
                    layer.append(
                        scene.add_frame(
                            f"/manipulation/{j:03d}_turn/{k:02d}",
                            wxyz=_wxyz(wps[k, :3, :3]),
                            position=wps[k, :3, 3],
                            axes_length=0.03,
                            axes_radius=0.0015,
                        )
                    )

    def _pose_robot(self, joints: np.ndarray) -> None:
        poses = self.robot.poses(joints)
        if not self.robot_nodes:
            for i, ((v, f, rgb), (p, R)) in enumerate(zip(self.robot.meshes, poses)):
                self.robot_nodes.append(
                    self.server.scene.add_mesh_simple(
                        f"/robot/{i:02d}",
                        vertices=v.astype(np.float32),
                        faces=f.astype(np.uint32),
                        color=rgb,
                        wxyz=_wxyz(R),
                        position=p,
                    )
                )
        else:
            for h, (p, R) in zip(self.robot_nodes, poses):
                h.wxyz, h.position = _wxyz(R), p

    def close(self) -> None:
        self._stop.set()
        self.server.stop()
        if self.robot is not None:
            self.robot.close()


def serve_forever(viewer: Viewer) -> None:
    """Block until Ctrl-C, then stop the server."""
    print(
        f"viewer on http://127.0.0.1:{viewer.port} (over SSH: ssh -L {viewer.port}:127.0.0.1:{viewer.port} HOST); "
        "Ctrl-C to stop",
        flush=True,
    )
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()

"""Command line: ``air-embodied <command>`` (``--help`` on each for options)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import asdict
from pathlib import Path

from .environment import setup_env


def cmd_capture(args: argparse.Namespace) -> int:
    import numpy as np

    from . import progress
    from .dataset import DatasetWriter
    from .world import CameraConfig, SimWorld, WorldConfig
    from .world.viewpoints import spread_views

    out = Path(args.out)
    world = SimWorld(WorldConfig(camera=CameraConfig(args.resolution, args.resolution), pose_error=args.pose_error))
    world.reset(args.object, seed=args.seed)
    poses = spread_views(world, args.views, seed=args.seed)
    writer = DatasetWriter(
        out,
        world.cfg.camera.K,
        args.resolution,
        args.resolution,
        meta={"object": world.obj.name, "generator": "air-embodied capture"},
    )
    (out / "object.json").write_text(json.dumps(world.object_record(out), indent=1))
    failed = 0
    errs = []
    for c2w in progress.track(poses, len(poses), "capture", "view"):
        obs = world.move_camera(c2w)
        if not obs.success:
            failed += 1
            progress.write(f"  view skipped: {obs.failure.value}: {obs.detail}")
            continue
        errs.append(obs.pose_error)
        writer.add(obs.rgb, obs.depth, obs.mask, obs.c2w, obs.c2w_commanded, extra={"joints": obs.joints.tolist()})
    e = np.array(errs) if errs else np.zeros((0, 2))
    print(f"wrote {len(writer)} views to {out / 'transforms.json'} ({failed} failed)")
    if len(e):
        print(
            f"pose error commanded vs achieved: median {np.median(e[:, 0]) * 1000:.1f} mm, "
            f"{np.degrees(np.median(e[:, 1])):.2f} deg"
        )
    return 0 if len(writer) else 1


CALIBRATION_ERROR = (0.005, 1.0)  # m, deg: the hidden hand-eye error of --calibration-error


def _set_threads() -> None:
    """numba's pool on this process's cores, torch's on one (``parallel.set_threads``)."""
    from . import parallel

    parallel.set_threads(parallel.cores())


def _compile_first() -> None:
    """On a first run (numba's disk cache holds no compiled kernel), compile the CPU
    kernels before the work, in parallel processes (``precompile``), with a line per part
    compiled. Nothing when the cache is warm."""
    from . import precompile

    if not precompile.cache_is_cold():
        return
    n = precompile.default_processes()
    print(
        f"first run: compiling the CPU kernels ({len(precompile.PARTS)} parts) in {n} process{'es' if n > 1 else ''}, "
        f"half a minute to a minute and a half on 2 cores; cached in {precompile.cache_dir()} for later runs",
        flush=True,
    )
    seconds = precompile.precompile(n, log=_warn, progress=_say)
    print(f"compiled in {seconds:.0f} s", flush=True)


def _warn(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _say(message: str) -> None:
    print(message, flush=True)


def cmd_compile(args: argparse.Namespace) -> int:
    from . import precompile

    n = args.processes or precompile.default_processes()
    if n < 1:
        raise ValueError(f"--processes must be at least 1, got {n}")
    seconds = precompile.precompile(n, log=_warn, progress=_say)
    print(
        f"the CPU kernels are compiled and cached in {precompile.cache_dir()} ({seconds:.1f} s, {n} "
        f"process{'es' if n > 1 else ''})"
    )
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from .episode import EpisodeConfig, planner_class, run_episode

    if args.api_key:
        # the client reads it there; it is never written to the run directory
        os.environ["OPENAI_API_KEY"] = args.api_key
    if (args.reasoner != "rule" or args.model or args.base_url or args.vision) and not planner_class(
        args.planner
    ).takes_reasoner:
        raise ValueError(
            f"--reasoner, --model, --base-url and --vision configure the agent; planner {args.planner!r} does not use "
            "a reasoner (use --planner air)"
        )
    if args.reasoner == "openai" and not args.model and not args.replay:
        raise ValueError("--reasoner openai needs --model: the name of the model the endpoint serves")
    if args.replay:
        src = Path(args.replay) / "config.json"
        if not src.exists():
            raise ValueError(
                f"--replay {args.replay}: no config.json there; give the directory of a finished or running air episode"
            )
        old = json.loads(src.read_text())
        cfg = EpisodeConfig(**{**old, "reasoner": "replay", "llm": {"replay": str(args.replay)}})
    else:
        llm = {k: v for k, v in {"model": args.model, "base_url": args.base_url, "vision": args.vision}.items() if v}
        cfg = EpisodeConfig(
            object=args.object,
            planner=args.planner,
            views=args.views,
            seed=args.seed,
            profile=args.profile,
            pose_error=args.pose_error,
            manipulations=args.manipulations,
            hand_eye_error=CALIBRATION_ERROR if args.calibration_error else (0.0, 0.0),
            reasoner=args.reasoner,
            llm=llm,
            shading_degree=args.shading,
            register_later=not args.stop_at_refusal,
            lighting=args.lighting,
        )
    _set_threads()
    _compile_first()
    viewer = None
    if args.viewer:
        from .viewer import Viewer

        viewer = Viewer(args.out, port=args.port, live=True, cfg=json.loads(json.dumps(asdict(cfg))))
        print(
            f"viewer on http://127.0.0.1:{viewer.port} (over SSH: ssh -L {viewer.port}:127.0.0.1:{viewer.port} HOST)",
            flush=True,
        )
    try:
        m = run_episode(cfg, args.out, progress=not args.quiet)
    finally:
        if viewer is not None:
            viewer.refresh()
    for line in summary_lines(m, cfg):
        print(line)
    print(
        f"results in {args.out}: metrics.json, steps.jsonl, estimates.jsonl, gaussians.ply, mesh.ply, curve.png, "
        "renders.png"
    )
    return 0


def summary_lines(m: dict, cfg) -> list[str]:
    """What ``run`` prints at the end of an episode, from its ``metrics.json`` and config:
    the scores with the test views they are over, the manipulations, the view from below,
    the reasoner's fallbacks and an early stop."""
    from .episode.config import PROFILES

    p = PROFILES[cfg.profile]
    lp = "n/a" if m["lpips"] is None else f"{m['lpips']:.3f}"
    lines = [
        f"{m['planner']} on {m['object']} ({m['n_views']} views, {m['wall_s']:.0f} s): PSNR {m['psnr']:.2f} dB, SSIM "
        f"{m['ssim']:.3f}, LPIPS {lp} over the {p.n_test_views} test views (random on a sphere of "
        f"{cfg.test_radius:.2f} m around the object, none of them a training view; the progress bar's PSNR is over "
        f"{p.curve_views} of them); Chamfer {m['chamfer'] * 1000:.2f} mm, F-score@{m['fscore_tau'] * 1000:.0f}mm "
        f"{m['fscore']:.3f}; ACR {m['acr']:.2f}% (average contribution rate: the mean relative PSNR gain of an added "
        "view)"
    ]
    for mv in m["manipulations"]:
        err = (
            ""
            if mv.get("registration_error_mm") is None
            else f", registration error {mv['registration_error_mm']:.1f} mm / {mv['registration_error_deg']:.2f} deg"
        )
        lines.append(f"{mv['kind']} after {mv['at_view']} views: {mv['outcome']}{err}")
    if m["psnr_below"] is not None:
        bottom = f", from under it {m['psnr_bottom']:.2f} dB" if m.get("psnr_bottom") is not None else ""
        lines.append(
            f"from below the object's centre ({m['n_test_below']} test views): PSNR {m['psnr_below']:.2f} dB{bottom}; "
            f"Completeness of the bottom faces {m['completeness_bottom'] * 1000:.2f} mm; motion "
            f"{m['motion_cost']['time_s']:.0f} s of robot time"
        )
    fallbacks = m.get("reasoner_fallbacks") or {}
    if fallbacks:
        kinds = ", ".join(f"{k}: {n}" for k, n in sorted(fallbacks.items()))
        lines.append(
            f"the {m['reasoner']} reasoner fell back to the rules in {sum(fallbacks.values())} of "
            f"{m['reasoner_decisions']} decisions ({kinds}; the reasons are in metrics.json and agent/log.jsonl)"
        )
    if m["stop_reason"]:
        lines.append(f"stopped early: {m['stop_reason']}")
    return lines


def cmd_view(args: argparse.Namespace) -> int:
    from .viewer import Viewer, serve_forever

    serve_forever(Viewer(args.run_dir, port=args.port, live=True))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from .bench import BenchConfig, run_bench

    if args.ray and (args.workers != 1 or args.threads):
        raise ValueError("--ray runs every episode as a Ray task: give --cpus-per-episode, not --workers or --threads")
    if args.cpus_per_episode != 1 and not args.ray:
        raise ValueError("--cpus-per-episode is for --ray; local episodes take --workers and --threads")
    if not args.ray:  # a Ray node compiles into its own cache
        _compile_first()
    run_bench(
        BenchConfig(
            objects=args.objects,
            planners=args.planners,
            seeds=args.seeds,
            views=args.views,
            profile=args.profile,
            workers=args.workers,
            threads=args.threads,
            manipulations=args.manipulations,
            hand_eye_error=CALIBRATION_ERROR if args.calibration_error else (0.0, 0.0),
            shading_degree=args.shading,
            register_later=not args.stop_at_refusal,
            reuse_other_code=args.reuse_other_code,
            ray=args.ray,
            cpus_per_episode=args.cpus_per_episode,
        ),
        args.out,
    )
    return 0


def cmd_rescore(args: argparse.Namespace) -> int:
    from .episode.rescore import RescoreError, episode_dirs, rescore

    _set_threads()
    _compile_first()
    runs = episode_dirs(args.paths)
    print(f"rescore: {len(runs)} finished episode(s); the metrics as run are kept in metrics_asrun.json")
    failed = []
    for i, run in enumerate(runs, 1):
        try:
            old = json.loads((run / "metrics.json").read_text())
            m = rescore(run, log=lambda *a: None)
        except RescoreError as e:  # the others are still worth rescoring
            failed.append(str(e))
            print(f"[{i}/{len(runs)}] skipped: {e}", file=sys.stderr)
            continue
        print(
            f"[{i}/{len(runs)}] {run}: PSNR {old['psnr']:.2f} -> {m['psnr']:.2f} dB, below "
            f"{_db(old.get('psnr_below'))} -> {_db(m.get('psnr_below'))}"
        )
    if len(failed) < len(runs):
        print("run the bench command again (same --out) to rewrite its tables from the rescored metrics")
    if failed:
        print(f"error: {len(failed)} of {len(runs)} episode(s) not rescored:\n" + "\n".join(failed), file=sys.stderr)
        return 2
    return 0


def _db(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.2f}"


def cmd_objects(args: argparse.Namespace) -> int:
    from .world.objects import PROCEDURAL_OBJECTS

    for name, (kind, size, _, mass) in PROCEDURAL_OBJECTS.items():
        print(f"{name:10s} {kind:10s} {size} m, {mass} kg")
    return 0


def _pose_error_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--pose-error",
        choices=["realistic", "exact"],
        default="realistic",
        help="the arm's achieved camera pose: servo sag as a real arm's (realistic) or exactly the commanded one",
    )


def _refusal_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--stop-at-refusal",
        action="store_true",
        help="end an episode when a registration after a manipulation is refused, instead of trying again with each "
        "later view (docs/perception.md)",
    )


def _shading_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--shading",
        type=int,
        choices=[0, 1, 2],
        default=1,
        help="the model's world shading, so that colours stay right after the object turns under the room's lights: 0 "
        "off, 1 or 2 the degree of the lighting model (docs/splat.md)",
    )


def _profile_arg(p: argparse.ArgumentParser, default: str) -> None:
    p.add_argument(
        "--profile",
        choices=["smoke", "default"],
        default=default,
        help="image size and training effort: smoke (fast, 64 px) or default (the benchmarks', 128 px)",
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="air-embodied", description="Active 3D Gaussian Splatting reconstruction with a simulated UR5e."
    )
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser(
        "capture",
        help="capture N reachable RGB-D views around an object into a nerfstudio-style dataset",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    c.add_argument(
        "--object",
        default="tall_box",
        help="built-in object name (see `air-embodied objects`) or path to a textured mesh / dataset folder",
    )
    c.add_argument("--views", type=int, default=12, help="views to capture, spread around the object")
    c.add_argument("--resolution", type=int, default=256, help="image side in pixels (64-640)")
    c.add_argument("--out", required=True, help="output directory (an existing capture is continued)")
    _pose_error_arg(c)
    c.add_argument("--seed", type=int, default=0, help="the object's placement and the views' spread")
    c.set_defaults(func=cmd_capture)
    r = sub.add_parser(
        "run",
        help="one active-reconstruction episode: initial views, planner-chosen views, training, evaluation",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    r.add_argument(
        "--object", default="tall_box", help="built-in object name or path to a textured mesh / dataset folder"
    )
    r.add_argument(
        "--planner",
        default="air",
        help="air (the agent) | air-no-manip | air-no-loop | llm-only | random | uniform | uniform-knock | "
        "uniform-reorient | uncertainty | uncertainty-footprint | fisherrf; ablations: air-no-manip-voxels, "
        "air-no-manip-fisher, air-no-manip-coverage, air-no-manip-sphere, air-no-manip-fmap, air-joints, "
        "air-no-manip-joints (docs/episode.md)",
    )
    r.add_argument(
        "--views", type=int, default=12, help="total view budget including the 4 initial views and re-perception views"
    )
    r.add_argument("--manipulations", type=int, default=2, help="manipulation budget (separate from the views)")
    r.add_argument("--out", default="runs/demo", help="run directory (an interrupted run here is resumed)")
    _profile_arg(r, "smoke")
    r.add_argument("--seed", type=int, default=0, help="the object's placement, the candidates and every random choice")
    _pose_error_arg(r)
    r.add_argument(
        "--calibration-error",
        action="store_true",
        help="a hidden hand-eye calibration error of 5 mm / 1 deg in the world",
    )
    _shading_arg(r)
    _refusal_arg(r)
    r.add_argument(
        "--lighting",
        choices=["world", "headlight"],
        default="world",
        help="the world's lights: the room's, or only a light on the camera (a probe, docs/world.md)",
    )
    r.add_argument(
        "--reasoner",
        choices=["rule", "openai"],
        default="rule",
        help="the agent's reasoner: rule (offline) or an OpenAI-compatible endpoint (needs --model)",
    )
    r.add_argument("--model", default="", help="model name on the endpoint (required with --reasoner openai)")
    r.add_argument("--base-url", default="", help="endpoint, e.g. http://127.0.0.1:8080/v1 (default: OPENAI_BASE_URL)")
    r.add_argument(
        "--api-key", default="", help="API key (default: OPENAI_API_KEY; never written to the run directory)"
    )
    r.add_argument("--vision", action="store_true", help="send renders of the model as images")
    r.add_argument(
        "--replay",
        default="",
        metavar="RUN_DIR",
        help="rerun an air episode from its agent/log.jsonl, without a server",
    )
    r.add_argument(
        "--viewer", action="store_true", help="watch the episode live in the browser (pip install -e '.[viewer]')"
    )
    r.add_argument("--port", type=int, default=8080, help="the viewer's port")
    r.add_argument("--quiet", action="store_true", help="no progress bar (the decisions and the summary are printed)")
    r.set_defaults(func=cmd_run)
    b = sub.add_parser(
        "bench",
        help="episodes over objects x planners x seeds; a results table and curves",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    b.add_argument(
        "--objects", nargs="+", default=["tall_box", "cup"], help="built-in object names or paths to meshes / datasets"
    )
    b.add_argument(
        "--planners",
        nargs="+",
        default=["random", "uniform", "uncertainty", "fisherrf"],
        help="planner names (as run --planner)",
    )
    b.add_argument("--seeds", nargs="+", type=int, default=[0], help="seeds >= 0; every planner runs every seed")
    b.add_argument("--views", type=int, default=20, help="each episode's view budget (as run --views)")
    b.add_argument("--manipulations", type=int, default=2, help="each episode's manipulation budget")
    _profile_arg(b, "default")
    _shading_arg(b)
    _refusal_arg(b)
    b.add_argument(
        "--workers",
        type=int,
        default=1,
        help="episodes at a time: this process runs them too, beside workers - 1 spawned ones",
    )
    b.add_argument(
        "--threads",
        type=int,
        default=0,
        help="numba's threads per local episode (default: cores / workers); torch's ops run on one (docs/sweeps.md)",
    )
    b.add_argument(
        "--ray",
        default="",
        metavar="ADDRESS",
        help="run every episode as a task on this Ray cluster (host:port, or auto); the --out must be shared by all "
        "nodes (docs/sweeps.md)",
    )
    b.add_argument("--cpus-per-episode", type=int, default=1, help="CPUs (and threads) of each Ray task")
    b.add_argument(
        "--calibration-error",
        action="store_true",
        help="a hidden hand-eye calibration error of 5 mm / 1 deg, for every planner alike",
    )
    b.add_argument("--out", required=True, help="the bench's directory (an interrupted bench here is resumed)")
    b.add_argument(
        "--reuse-other-code",
        action="store_true",
        help="read back the finished episodes in --out that other code ran (by default that is an error: their "
        "config does not say what the code did); bench.json lists them",
    )
    b.set_defaults(func=cmd_bench)
    v = sub.add_parser("view", help="replay a finished or running episode in the browser (viser)")
    v.add_argument("run_dir", help="the --out of `air-embodied run`")
    v.add_argument("--port", type=int, default=8080)
    v.set_defaults(func=cmd_view)
    s = sub.add_parser(
        "rescore", help="evaluate finished episodes again with this version's evaluation, from their checkpoints"
    )
    s.add_argument("paths", nargs="+", help="episode directories, or a bench's --out (every finished episode below it)")
    s.set_defaults(func=cmd_rescore)
    k = sub.add_parser(
        "compile",
        help="compile the CPU kernels into numba's disk cache now, in parallel processes (a first run does it by "
        "itself)",
    )
    k.add_argument(
        "--processes",
        type=int,
        default=0,
        help="processes compiling side by side (default: cores, at most one per part)",
    )
    k.set_defaults(func=cmd_compile)
    o = sub.add_parser("objects", help="list the built-in procedural objects")
    o.set_defaults(func=cmd_objects)
    return p


def main(argv: list[str] | None = None) -> int:
    setup_env()
    args = build_parser().parse_args(argv)
    from .dataset import DatasetError
    from .episode import EpisodeError, JournalError
    from .world.objects import ObjectError
    from .world.scene import MenagerieError

    if getattr(args, "resolution", 64) is not None and not 64 <= getattr(args, "resolution", 64) <= 640:
        print(f"error: --resolution must be 64..640, got {args.resolution}", file=sys.stderr)
        return 2
    if getattr(args, "views", 1) is not None and getattr(args, "views", 1) < 1:
        print("error: --views must be at least 1", file=sys.stderr)
        return 2
    if getattr(args, "planner", None) is not None:
        from .episode.planners import PLANNERS

        if args.planner not in PLANNERS:
            print(f"error: unknown planner {args.planner!r}; available: {', '.join(PLANNERS)}", file=sys.stderr)
            return 2
    try:
        return int(args.func(args) or 0)
    except (ObjectError, DatasetError, MenagerieError, EpisodeError, JournalError, RuntimeError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: everything written so far is kept", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

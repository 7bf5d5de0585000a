"""Re-evaluate finished episodes with this version's evaluation, without running them again.

An episode's checkpoints (one per integration unit) hold the model as it was after each
unit, so the curve and the final metrics can be computed again against newly rendered
ground truth: after a change to the evaluation, old runs stay comparable with new ones.
The metrics as the episode wrote them are kept in ``metrics_asrun.json`` (written once,
never overwritten); ``metrics.json`` gets the new values and a ``rescored`` record of what
changed. Everything else of the run (steps.jsonl, the capture, the agent's log) is left as
it was: steps.jsonl's per-step ``psnr`` is the curve as measured during the run.
"""

from __future__ import annotations

import json
import time
from dataclasses import fields
from pathlib import Path

from .. import __version__
from ..eval.images import average_contribution_rate
from ..fileio import atomic_write
from ..world.objects import ObjectError
from .config import PROFILES, EpisodeConfig
from .evaluation import Evaluation, quality_at
from .loop import episode_world
from .model import load_checkpoint, render_model

ASRUN = "metrics_asrun.json"
# and the curve
RESCORED_KEYS = (
    "psnr",
    "ssim",
    "lpips",
    "psnr_below",
    "ssim_below",
    "n_test_below",
    "psnr_bottom",
    "n_test_bottom",
    "accuracy",
    "completeness",
    "chamfer",
    "fscore",
    "fscore_tau",
    "completeness_bottom",
    "acr",
    "fscore_2mm",
    "fscore_5mm",
    "fscore_10mm",
    "psnr_at_5",
    "psnr_at_10",
    "psnr_at_20",
    "ssim_at_5",
    "ssim_at_10",
    "ssim_at_20",
)


class RescoreError(ValueError):
    """A directory that is not a finished episode, or whose checkpoints do not match its steps."""


def episode_dirs(paths: list[str | Path]) -> list[Path]:
    """The finished episodes in ``paths``: episode directories, or folders (a bench's --out)
    searched for them; in sorted order."""
    found: list[Path] = []
    for p in map(Path, paths):
        if not p.is_dir():
            raise RescoreError(f"{p}: not a directory; give episode directories or a bench's --out")
        hits = [p] if (p / "metrics.json").exists() else sorted(m.parent for m in p.rglob("metrics.json"))
        if not hits:
            raise RescoreError(f"{p}: holds no finished episode (no metrics.json in it or below it)")
        found += hits
    return found


def _differs(a, b) -> bool:
    """Beyond float noise: the kernels' summation order moves a PSNR by ~1e-7 dB."""
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return abs(a - b) > 1e-6 * max(1.0, abs(a))
    return a != b


def rescore(run: str | Path, log=print) -> dict:
    """Evaluate the finished episode in ``run`` again; returns the new metrics (also written
    to ``run/metrics.json``, plots included)."""
    run = Path(run)
    try:
        raw = json.loads((run / "config.json").read_text())
        metrics = json.loads((run / "metrics.json").read_text())
        steps = [json.loads(line) for line in (run / "steps.jsonl").read_text().splitlines() if line.strip()]
    except (OSError, json.JSONDecodeError) as e:
        raise RescoreError(
            f"{run}: not a readable finished episode ({e}); it needs config.json, metrics.json and steps.jsonl"
        ) from e
    known = {f.name for f in fields(EpisodeConfig)}
    cfg = EpisodeConfig(**{k: v for k, v in raw.items() if k in known})  # a field a later version dropped is ignored
    curve_steps = [s for s in steps if "psnr" in s]
    ckpts = sorted((run / "checkpoints").glob("model_*.pt"))
    if len(ckpts) != len(curve_steps):
        raise RescoreError(
            f"{run}: {len(ckpts)} checkpoints but {len(curve_steps)} trained steps in steps.jsonl; the run is "
            "incomplete or was changed by hand"
        )
    profile = PROFILES[cfg.profile]
    world = episode_world(cfg)
    try:
        try:
            world.reset(cfg.object, seed=cfg.seed)
        except ObjectError as e:
            raise RescoreError(f"{run}: its object cannot be loaded here ({e})") from e
        ev = Evaluation(world, cfg, profile)
        K = world.cfg.camera.K
        renderer = lambda tr: lambda c2w: render_model(tr, c2w, K, profile.resolution, ev.background)
        curve = []
        for ck in ckpts:  # one model in memory at a time
            trainer = load_checkpoint(ck)
            curve.append(ev.curve_quality(renderer(trainer)))
        m, renders, _ = ev.final(renderer(trainer), K, log)
    finally:
        world.close()
    new = {
        **m,
        "acr": average_contribution_rate([c["psnr"] for c in curve]),
        "curve": [{"n_views": s["n_views"], **c} for s, c in zip(curve_steps, curve)],
    }
    new.update(quality_at(new["curve"], cfg.views))
    if not (run / ASRUN).exists():
        atomic_write(run / ASRUN, json.dumps(metrics, indent=1).encode())
    changed = {k: [metrics.get(k), new.get(k)] for k in RESCORED_KEYS if _differs(metrics.get(k), new.get(k))}
    out = {
        **metrics,
        **new,
        "rescored": {
            "at": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "version": __version__,
            "as_run": ASRUN,
            "changed": changed,
        },
    }
    atomic_write(run / "metrics.json", json.dumps(out, indent=1).encode())
    ev.plots(renders, out, run)
    return out

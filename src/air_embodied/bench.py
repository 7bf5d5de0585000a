"""Benchmark: many episodes (objects x planners x seeds), a Table-I-style summary.

Writes ``results.md`` and ``results.csv`` (mean ± std over seeds per object and planner,
plus an all-objects row per planner), ``curves.png`` (quality vs views per planner) and
one run directory per episode (``<object>/<planner>/seed<k>``) and ``bench.json`` (the
config, how the episodes ran: workers and threads or the Ray cluster, and any failures).
Episodes already finished by the same code are read back (others only with
``reuse_other_code``), unfinished ones resume. Episodes run in this
process, in local worker processes or as tasks on a Ray cluster (``parallel``).
"""

from __future__ import annotations

import csv
import json
import os
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Metric:
    """A column of the results tables: key in an episode's metrics, header, the factor
    from the stored unit to the shown one (1000: m -> mm), the decimals shown and whether
    it belongs to the main table (the others are in the diagnostics table and the CSV)."""

    key: str
    header: str
    scale: float = 1.0
    digits: int = 2
    main: bool = False


METRICS = (
    Metric("psnr", "PSNR↑", main=True),
    Metric("ssim", "SSIM↑", digits=3, main=True),
    Metric("lpips", "LPIPS↓", digits=3),
    Metric("psnr_below", "PSNR below↑"),
    Metric("psnr_bottom", "PSNR bottom↑", main=True),
    Metric("psnr_at_5", "PSNR@5↑", main=True),
    Metric("psnr_at_10", "PSNR@10↑", main=True),
    Metric("psnr_at_20", "PSNR@20↑", main=True),
    Metric("ssim_at_5", "SSIM@5↑", digits=3),
    Metric("ssim_at_10", "SSIM@10↑", digits=3),
    Metric("ssim_at_20", "SSIM@20↑", digits=3),
    Metric("accuracy", "Acc↓ (mm)", 1000.0),
    Metric("completeness", "Comp↓ (mm)", 1000.0),
    Metric("chamfer", "Chamfer↓ (mm)", 1000.0, main=True),
    Metric("fscore", "F-score↑", digits=3),
    Metric("fscore_2mm", "F@2mm↑", digits=3, main=True),
    Metric("fscore_5mm", "F@5mm↑", digits=3, main=True),
    Metric("fscore_10mm", "F@10mm↑", digits=3, main=True),
    Metric("completeness_bottom", "Comp bottom↓ (mm)", 1000.0, main=True),
    Metric("registration_error_mm", "reg. err (mm)"),
    Metric("acr", "ACR↑ (%)"),
    Metric("motion_time_s", "robot time (s)", main=True),
    Metric("tcp_path_m", "TCP path (m)", main=True),
    Metric("failed_views", "failed views"),
    Metric("rejected_picks", "turned-down picks"),
    Metric("n_views", "views"),
    Metric("wall_s", "wall (s)"),
    Metric("select_s_mean", "decision (s/step)"),
    Metric("select_s_median", "decision median (s)", main=True),
    Metric("corrective_moves", "corrective moves"),
    Metric("camera_error_mm_mean", "camera err (mm)"),
    Metric("train_pose_error_mm_mean", "trained-pose err (mm)"),
)
METRIC = {m.key: m for m in METRICS}


@dataclass
class BenchConfig:
    objects: list[str] = field(default_factory=lambda: ["tall_box"])
    planners: list[str] = field(default_factory=lambda: ["random", "uniform", "uncertainty", "fisherrf"])
    seeds: list[int] = field(default_factory=lambda: [0])
    views: int = 20
    profile: str = "default"
    workers: int = 1  # local episodes in parallel processes
    threads: int = 0  # numba's threads per local episode (torch's: parallel.TORCH_THREADS); 0 = cores / workers
    manipulations: int = 2
    hand_eye_error: tuple[float, float] = (0.0, 0.0)  # m, deg: hidden camera calibration error, for every planner alike
    shading_degree: int = 1  # the model's world shading (EpisodeConfig.shading_degree), for every planner alike
    register_later: bool = True  # EpisodeConfig.register_later, for every planner alike
    reuse_other_code: bool = False  # read back finished episodes run by other code (``other_code``)
    ray: str = ""  # a Ray cluster's address (or "auto"): every episode a task there instead of local processes
    cpus_per_episode: int = 1  # a Ray task's CPUs, and its threads

    def __post_init__(self) -> None:
        bad = [s for s in self.seeds if s < 0]
        if bad:
            raise ValueError(f"--seeds must be >= 0 (they seed numpy's generators), got {bad}")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"--seeds lists a seed twice: {self.seeds}")
        if self.workers < 1 or self.threads < 0 or self.cpus_per_episode < 1:
            raise ValueError(
                f"--workers and --cpus-per-episode must be >= 1 and --threads >= 0, got {self.workers}, "
                f"{self.cpus_per_episode}, {self.threads}"
            )


class BenchError(RuntimeError):
    """Some episodes of a bench failed; the others' results were written."""


GENERIC = {
    "textured",
    "model",
    "models",
    "scan",
    "scene",
    "mesh",
    "meshes",
    "google_16k",
    "google_64k",
    "poisson",
    "tsdf",
    "untitled",
}


def object_name(spec: str) -> tuple[str, str]:
    """(name, object) of an ``--objects`` entry: ``NAME=PATH``; a built-in name; or a path,
    named by its file (or folder) unless that name is generic (``textured``, ``model``,
    ``Scan``, ``google_16k``, ...), in which case by the nearest folder above that is not."""
    if "=" in spec:
        name, obj = spec.split("=", 1)
        if not name or "/" in name or os.sep in name:
            raise ValueError(f"--objects {spec!r}: NAME=PATH needs a plain name before '='")
        return name, obj
    if os.sep not in spec and "/" not in spec:
        return spec, spec
    p = Path(spec)
    for part in [p.stem if p.suffix else p.name] + [q.name for q in p.parents]:
        if part and part.lower() not in GENERIC:
            return part, spec
    raise ValueError(f"--objects {spec!r}: no folder in the path names the object; give it as NAME={spec}")


def resolve_objects(specs: list[str]) -> list[tuple[str, str]]:
    """Names for every object; two objects with the same name are refused (their results
    would share one run directory and one table row)."""
    out = [object_name(s) for s in specs]
    seen: dict[str, str] = {}
    for name, obj in out:
        if name in seen:
            raise ValueError(
                f"--objects: {seen[name]!r} and {obj!r} would both be named {name!r}; name them as NAME=PATH"
            )
        seen[name] = obj
    return out


def _slug(obj: str) -> str:
    return object_name(obj)[0]


def _check_reuse(out: Path, cfg) -> None:
    """A finished episode is reused only if its recorded config is the ``EpisodeConfig``
    asked for (a setting it does not record had its default: ``config_differences``)."""
    from .episode.config import config_differences

    path = out / "config.json"
    if not path.exists():
        raise ValueError(
            f"{out}: has metrics.json but no config.json; it is not an episode of this bench, use another --out"
        )
    diff = config_differences(json.loads(path.read_text()), cfg)
    if diff:
        raise ValueError(
            f"{out}: holds a different episode "
            f"({', '.join(f'{k}: {a!r} there, {b!r} asked' for k, (a, b) in diff.items())}); use another --out"
        )


@dataclass(frozen=True)
class EpisodeJob:
    """One episode of a bench: its config (``EpisodeConfig`` fields) and run directory."""

    name: str  # the object's name in the tables
    config: dict
    out: str
    bench_root: str = ""  # the bench's --out; a worker that cannot see it is on a node without the shared directory


def _one(job: EpisodeJob) -> dict:
    """Run (or resume, or read back) one episode; its metrics."""
    from .episode import EpisodeConfig

    if job.bench_root and not (Path(job.bench_root) / "bench.json").exists():
        raise RuntimeError(
            f"{job.bench_root}/bench.json is not visible on {platform.node()}: the bench's --out must be a directory "
            "shared by every node (NFS or similar), at the same path"
        )
    cfg = EpisodeConfig(**job.config)
    metrics_path = Path(job.out) / "metrics.json"
    if metrics_path.exists():
        _check_reuse(Path(job.out), cfg)
        return json.loads(metrics_path.read_text())
    from .episode import run_episode

    return run_episode(cfg, job.out, progress=False)


def _fmt(vals: list, metric: Metric) -> str:
    v = [x for x in vals if x is not None]
    if not v:
        return "n/a"
    nd = metric.digits
    m, s = float(np.mean(v)) * metric.scale, float(np.std(v)) * metric.scale
    return f"{m:.{nd}f} ± {s:.{nd}f}" if len(v) > 1 else f"{m:.{nd}f}"


def table_rows(results: list[dict]) -> list[dict]:
    """Episode metrics as the tables read them: ``object`` the short name, and the motion
    cost's robot time and TCP path as columns (older runs lack the flat keys)."""
    out = []
    for r in results:
        mc = r.get("motion_cost") or {}
        out.append(
            dict(
                r,
                object=r.get("object_name") or _slug(r["object"]),
                motion_time_s=mc.get("time_s"),
                tcp_path_m=mc.get("tool_m"),
            )
        )
    return out


def manipulation_outcomes(results: list[dict]) -> str:
    """The manipulations of some episodes by kind and outcome, e.g. "knock_over: toppled 3"
    ("none" without any); a refused registration is counted as "refused", one trusted only
    after more views ("registered late") under its outcome with " late"."""
    counts: dict[str, int] = {}
    for r in results:
        for m in r.get("manipulations") or []:
            k = f"{m.get('kind', '?')}: {manipulation_outcome(m)}"
            counts[k] = counts.get(k, 0) + 1
    return ", ".join(f"{k} {n}" for k, n in sorted(counts.items())) or "none"


def manipulation_outcome(m: dict) -> str:
    """One manipulation's entry in the tables: "refused" where its registration was
    refused, else its outcome (with " late" where it was registered only after more views)."""
    if m.get("registration_refused"):
        return "refused"
    return m.get("outcome", "?") + (" late" if m.get("registered_after_views") else "")


def _markdown_table(rows: list[tuple[str, str, list[dict]]], metrics: list[Metric], outcomes: bool) -> str:
    head = (
        "| object | planner | " + " | ".join(m.header for m in metrics) + (" | manipulations |" if outcomes else " |")
    )
    lines = [head, "|" + "---|" * (2 + len(metrics) + outcomes)]
    for obj, pl, rs in rows:
        cells = [_fmt([r.get(m.key) for r in rs], m) for m in metrics] + (
            [manipulation_outcomes(rs)] if outcomes else []
        )
        lines.append(f"| {obj} | {pl} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def summarise(results: list[dict], out: Path, execution: dict | None = None, against=("uniform", "fisherrf")) -> str:
    """Markdown tables + CSV; distances in mm, ACR in %. The main table (``Metric.main``
    columns and the manipulations' outcomes), the paired differences from each planner in
    ``against`` that ran, then the diagnostics table (every other column); results.csv has
    every column. ``execution``: how the episodes ran (workers, threads), stated in results.md."""
    results = table_rows(results)
    objects = sorted({r["object"] for r in results})
    planners = list(dict.fromkeys(r["planner"] for r in results))
    rows = []
    for obj in objects + ["all"]:
        for pl in planners:
            rs = [r for r in results if r["planner"] == pl and (obj == "all" or r["object"] == obj)]
            if rs:
                rows.append((obj, pl, rs))
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            ["object", "planner", "n"]
            + [f"{m.key}_mean" for m in METRICS]
            + [f"{m.key}_std" for m in METRICS]
            + ["manipulations"]
        )
        for obj, pl, rs in rows:
            vals = [[r[m.key] for r in rs if r.get(m.key) is not None] for m in METRICS]
            w.writerow(
                [obj, pl, len(rs)]
                + [float(np.mean(v)) if v else "" for v in vals]
                + [float(np.std(v)) if v else "" for v in vals]
                + [manipulation_outcomes(rs)]
            )
    table = _markdown_table(rows, [m for m in METRICS if m.main], outcomes=True)
    diagnostics = _markdown_table(rows, [m for m in METRICS if not m.main], outcomes=False)
    paired = "\n\n".join(t for t in (paired_table(results, b) for b in against) if t)
    (out / "results.md").write_text(
        f"# Benchmark\n\nF-score at τ = {results[0]['fscore_tau'] * 1000:.0f} mm (F-score) and at 2, 5 and 10 mm; "
        "PSNR@k: PSNR on the curve test views once k views were taken (the final model where an episode stopped "
        "short of k); ACR over PSNR on the curve test views; PSNR below: test views below the object's centre; "
        "PSNR bottom: test views below its lowest point; "
        "Comp bottom: Completeness over the faces that point down at the initial pose; reg. err: worst registration "
        "error after a manipulation; robot time and TCP path: the arm's motion, manipulations included; "
        "failed views: picks whose execution failed (they cost no budget); turned-down picks: picks the motion planner "
        "found no path to from where the arm was, set aside before moving; views: views captured (the budget unless an "
        "episode stopped short); decision: planner time per pick; "
        "camera err: true camera position against the commanded pose, trained-pose err: the pose a view is trained "
        "with against the truth (ground truth, mean over the planner's views). "
        "Per-object rows: mean ± std over seeds; 'all' rows: mean ± std over every episode of the planner (objects x "
        "seeds).\n\n"
        + (f"Ran as: {', '.join(f'{k} {v}' for k, v in execution.items())}.\n\n" if execution else "")
        + f"{table}\n\n{paired}\n\n## Diagnostics\n\n{diagnostics}\n"
    )
    return table + "\n\n" + paired


PAIRED = ("psnr", "psnr_at_10", "psnr_bottom", "chamfer", "fscore_5mm", "completeness_bottom", "motion_time_s")


def bootstrap_interval(d, n_boot: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap 95% interval of the mean of ``d`` [n] (n >= 1; the values
    resampled ``n_boot`` times, fixed seed): (low, high)."""
    d = np.asarray(d, dtype=np.float64)
    boot = d[np.random.default_rng(seed).integers(0, len(d), (n_boot, len(d)))].mean(1)
    return float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))


def paired_differences(
    results: list[dict], planner: str, key: str, baseline: str = "uniform", n_boot: int = 10_000, seed: int = 0
) -> tuple[float, float, float, int] | None:
    """Mean over (object, seed) pairs of ``planner`` minus ``baseline`` on ``key``, with a
    percentile-bootstrap 95% interval (pairs resampled, ``bootstrap_interval``):
    (mean, low, high, n pairs), or None without pairs."""
    base = {(r["object"], r["seed"]): r.get(key) for r in results if r["planner"] == baseline}
    d = np.array(
        [
            r[key] - base[(r["object"], r["seed"])]
            for r in results
            if r["planner"] == planner and r.get(key) is not None and base.get((r["object"], r["seed"])) is not None
        ],
        dtype=np.float64,
    )
    if len(d) == 0:
        return None
    return float(d.mean()), *bootstrap_interval(d, n_boot, seed), len(d)


def difference_cell(r: tuple[float, float, float, int] | None, scale: float = 1.0, digits: int = 2) -> str:
    """A ``paired_differences`` result as a table cell, "mean [low, high]" times ``scale``,
    * where the interval excludes 0; "n/a" without pairs, no interval with one."""
    if r is None:
        return "n/a"
    m, lo, hi, n = r
    if n < 2:  # one pair has no spread to resample: no interval, no verdict
        return f"{m * scale:+.{digits}f} [n/a]"
    star = "*" if lo > 0 or hi < 0 else ""
    return f"{m * scale:+.{digits}f} [{lo * scale:+.{digits}f}, {hi * scale:+.{digits}f}]{star}"


def paired_table(results: list[dict], baseline: str = "uniform") -> str:
    """Markdown: every planner's mean paired difference from ``baseline`` (same object and
    seed) with its bootstrap 95% interval (n/a with a single pair); * where the interval
    excludes 0."""
    planners = [p for p in dict.fromkeys(r["planner"] for r in results) if p != baseline]
    if not planners or not any(r["planner"] == baseline for r in results):
        return ""
    lines = [
        f"Paired differences from `{baseline}` (same object and seed): mean [bootstrap 95% interval], * = the interval "
        "excludes 0; distances in mm.",
        "",
        "| planner | pairs | " + " | ".join(f"Δ {METRIC[k].header}" for k in PAIRED) + " |",
        "|" + "---|" * (2 + len(PAIRED)),
    ]
    for pl in planners:
        cells, n = [], 0
        for k in PAIRED:
            r = paired_differences(results, pl, k, baseline)
            n = r[3] if r is not None else n
            cells.append(difference_cell(r, METRIC[k].scale, METRIC[k].digits))
        lines.append(f"| {pl} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_curves(results: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=110)
    for pl in dict.fromkeys(r["planner"] for r in results):
        curves = [r["curve"] for r in results if r["planner"] == pl]
        n = min(len(c) for c in curves)
        x = [e["n_views"] for e in curves[0][:n]]
        y = np.mean([[e["psnr"] for e in c[:n]] for c in curves], axis=0)
        ax.plot(x, y, marker=".", label=pl)
    ax.set_xlabel("views")
    ax.set_ylabel("PSNR (dB), mean over runs")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "curves.png")
    plt.close(fig)


def jobs_of(cfg: BenchConfig, out: Path) -> list[EpisodeJob]:
    """Every episode of the bench, objects x planners x seeds, in table order."""
    from .episode import EpisodeConfig

    return [
        EpisodeJob(
            n,
            asdict(
                EpisodeConfig(
                    object=o,
                    planner=p,
                    views=cfg.views,
                    seed=s,
                    profile=cfg.profile,
                    manipulations=cfg.manipulations,
                    hand_eye_error=tuple(cfg.hand_eye_error),
                    shading_degree=cfg.shading_degree,
                    register_later=cfg.register_later,
                )
            ),
            str(out / n / p / f"seed{s}"),
            str(out) if cfg.ray else "",
        )
        for n, o in resolve_objects(cfg.objects)
        for p in cfg.planners
        for s in cfg.seeds
    ]


def other_code(jobs: list[EpisodeJob]) -> dict[str, str]:
    """{run directory: the source digest that ran it, or "unrecorded"} of the finished
    episodes among ``jobs`` that other code ran (``provenance``)."""
    from .provenance import same_code

    out = {}
    for job in jobs:
        path = Path(job.out) / "metrics.json"
        if path.exists():
            code = json.loads(path.read_text()).get("code")
            if not same_code(code):
                out[job.out] = (code or {}).get("source", "unrecorded")
    return out


def _execution(cfg: BenchConfig) -> dict:
    """How the episodes run, for bench.json and results.md."""
    from . import parallel

    if cfg.ray:
        return {
            "runner": "ray",
            "address": cfg.ray,
            "cpus_per_episode": cfg.cpus_per_episode,
            "threads_per_episode": cfg.cpus_per_episode,
            "torch_threads": parallel.TORCH_THREADS,
            "retries": parallel.RAY_RETRIES,
        }
    n = parallel.threads_per_job(cfg.workers, cfg.threads)
    return {
        "runner": "local",
        "workers": cfg.workers,
        "threads_per_episode": n,
        "torch_threads": min(parallel.TORCH_THREADS, n),
        "cores": parallel.cores(),
        "numba_threading_layer": parallel.threading_layer(),
        **parallel.thread_env(n),
        "host": platform.node(),
    }


def run_bench(cfg: BenchConfig, out: str | Path) -> list[dict]:
    """Run every episode (resuming unfinished ones), then write the tables and curves.
    Raises BenchError after writing them if some episodes failed."""
    from . import parallel, progress

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = jobs_of(cfg, out)
    stale = other_code(jobs)
    if stale and not cfg.reuse_other_code:
        from .provenance import code_version

        raise ValueError(
            f"{out}: {len(stale)} of the {len(jobs)} episodes asked for were finished by other code than this "
            f"(source {code_version()['source']}), e.g. {next(iter(stale))} (source {next(iter(stale.values()))}); "
            "their config.json does not say what the code did with it, so they are not read back. Use another --out, "
            "or --reuse-other-code where you know the change leaves them as they are (bench.json lists them)"
        )
    execution = _execution(cfg)
    record = {
        "config": asdict(cfg),
        "execution": execution,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "failed": {},
        **({"reused_other_code": stale} if stale else {}),
    }
    (out / "bench.json").write_text(json.dumps(record, indent=1))
    if cfg.ray:
        env = {k: os.environ[k] for k in ("MENAGERIE_ROOT", "MUJOCO_GL") if k in os.environ}
        runs = parallel.run_ray(_one, jobs, cfg.ray, cfg.cpus_per_episode, env)
        print(f"bench: {len(jobs)} episodes as Ray tasks on {cfg.ray}, {cfg.cpus_per_episode} CPU(s) each")
    else:
        runs = parallel.run_local(_one, jobs, cfg.workers, cfg.threads)
        print(
            f"bench: {len(jobs)} episodes, {cfg.workers} at a time, {execution['threads_per_episode']} thread(s) each"
        )
    results: dict[int, dict] = {}
    for i, ok, payload in progress.track(runs, len(jobs), "bench", "episode"):
        if ok:
            results[i] = dict(payload, object_name=jobs[i].name)
        else:
            record["failed"][jobs[i].out] = payload
            progress.write(f"episode {jobs[i].out} failed:\n{payload}")
    record["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    (out / "bench.json").write_text(json.dumps(record, indent=1))
    done = [results[i] for i in sorted(results)]
    if done:
        print(summarise(done, out, execution))
        plot_curves(done, out)
        print(f"wrote {out / 'results.md'}, {out / 'results.csv'}, {out / 'curves.png'}, {out / 'bench.json'}")
    if record["failed"]:
        raise BenchError(
            f"{len(record['failed'])} of {len(jobs)} episodes failed (tracebacks in {out / 'bench.json'}): "
            f"{', '.join(record['failed'])}; run the same command again to retry them"
        )
    return done

"""What the live viewer costs the episode: wall time of ``air-embodied run`` without the
viewer, with it, and with a headless Chromium showing it on the same machine.

    python benchmarks/viewer.py [--runs 3] [--modes off on browser browser-nice] [--json FILE]

Each run is ``air-embodied run --quiet`` (the default smoke ``air`` episode of tall_box) in
a fresh directory; modes alternate within each round, and the episode's own ``wall_s``
(metrics.json) is reported, median per mode and its ratio to ``off``. ``browser``: Debian's
Chromium (software WebGL, as the browser tests run it) opens the page as soon as the viewer
listens and stays on it until the episode ends; ``browser-nice``: the same Chromium at
``nice 19``, so that it gets only what the episode leaves (a stand-in for a browser on
another machine, which this benchmark cannot reach).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time

ARGS = ["--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _browse(port: int, stop: threading.Event, nice: bool, chromium: str, seen: dict) -> None:
    from playwright.sync_api import sync_playwright

    exe = chromium
    if nice:  # playwright launches an executable: wrap Chromium in `nice`
        exe = os.path.join(tempfile.mkdtemp(), "chromium-nice")
        with open(exe, "w") as f:
            f.write(f'#!/bin/sh\nexec nice -n 19 {chromium} "$@"\n')
        os.chmod(exe, 0o755)
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=ARGS)
        page = b.new_page(viewport={"width": 800, "height": 600})
        page.goto(f"http://127.0.0.1:{port}")
        page.wait_for_selector("canvas", timeout=120_000)
        seen["canvas_at"] = time.perf_counter()
        while not stop.is_set():
            page.wait_for_timeout(500)
        b.close()


def run_once(mode: str, chromium: str | None) -> float:
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "air_embodied.cli", "run", "--quiet", "--out", os.path.join(out, "run")]
        port = _free_port()
        if mode != "off":
            cmd += ["--viewer", "--port", str(port)]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        stop, seen, th = threading.Event(), {}, None
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if mode.startswith("browser") and th is None and re.search(r"viewer on http://", line):
                th = threading.Thread(
                    target=_browse, args=(port, stop, mode == "browser-nice", chromium, seen), daemon=True
                )
                th.start()
        proc.wait()
        stop.set()
        if th is not None:
            th.join(timeout=60)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{''.join(lines[-20:])}")
        if mode.startswith("browser") and "canvas_at" not in seen:
            raise RuntimeError("the browser never showed the viewer's canvas before the episode ended")
        with open(os.path.join(out, "run", "metrics.json")) as f:
            return float(json.load(f)["wall_s"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument(
        "--modes",
        nargs="+",
        default=["off", "on", "browser", "browser-nice"],
        choices=["off", "on", "browser", "browser-nice"],
    )
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if any(m.startswith("browser") for m in args.modes) and chromium is None:
        sys.exit(
            "the browser modes need Chromium (Debian: apt-get install chromium) and playwright (pip install -e "
            "'.[viewer]')"
        )
    os.environ.setdefault("MUJOCO_GL", "egl")
    walls: dict[str, list[float]] = {m: [] for m in args.modes}
    for r in range(args.runs):
        for m in args.modes:
            walls[m].append(run_once(m, chromium))
            print(f"round {r + 1}, {m}: {walls[m][-1]:.1f} s", flush=True)
    base = statistics.median(walls["off"]) if "off" in walls else None
    print(f"\n{'mode':14s} {'wall_s per run':28s} {'median':>8s} {'vs off':>8s}")
    for m, w in walls.items():
        med = statistics.median(w)
        rel = f"{(med / base - 1) * 100:+.1f}%" if base else ""
        print(f"{m:14s} {', '.join(f'{x:.1f}' for x in w):28s} {med:8.1f} {rel:>8s}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(walls, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The process environment air-embodied needs (set before MuJoCo and torch are imported)."""

from __future__ import annotations

import os
from pathlib import Path


def setup_env() -> None:
    """Set what a process running episodes needs before MuJoCo and torch are imported:
    MUJOCO_GL (EGL offscreen unless chosen), OMP_WAIT_POLICY, and MENAGERIE_ROOT when a
    ``shared/menagerie`` folder sits beside the checkout (offline use). Values already
    set are kept."""
    # Offscreen rendering on CPU unless the user chose a backend; a checkout next to the
    # shared models works offline.
    os.environ.setdefault("MUJOCO_GL", "egl")
    # before torch is imported (OpenMP reads it once): idle OpenMP threads sleep instead of
    # spinning, so that a process competing for a core does not stall them (docs/sweeps.md)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if "MENAGERIE_ROOT" not in os.environ:
        for cand in (Path.cwd() / "../shared/menagerie", Path(__file__).resolve().parents[3] / "shared" / "menagerie"):
            if (cand / "universal_robots_ur5e").is_dir():
                os.environ["MENAGERIE_ROOT"] = str(cand.resolve())
                break

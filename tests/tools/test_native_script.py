"""tools/perf/native.py: its C++ port of the compositing kernels computes what the numba
kernels compute, so that the ratio it prints compares the same walk (a change to
splat/kernel.py that the port does not follow fails here). In a process of its own: the
script loads foreign machine code."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

CXX = os.environ.get("CXX", "g++")
ROOT = Path(__file__).parents[2]


@pytest.mark.skipif(
    shutil.which(CXX) is None, reason=f"tools/perf/native.py needs a C++ compiler ({CXX} is not on PATH)"
)
@pytest.mark.slow
def test_the_cpp_port_gives_the_numba_kernels_outputs():
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    done = subprocess.run(
        [
            sys.executable,
            str(ROOT / "tools/perf/native.py"),
            "--scene",
            "sphere",
            "--rounds",
            "0",
            "--cxx",
            CXX,
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "forward the same bits" in done.stdout, done.stdout

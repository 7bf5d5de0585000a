import os

# Two cores: keep thread pools small and explicit (two busy processes with two threads each collapse).
os.environ.setdefault("NUMBA_NUM_THREADS", "2")
os.environ.setdefault("OMP_NUM_THREADS", "2")
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

torch.set_num_threads(2)

from air_embodied.cli import _setup_env  # noqa: E402

_setup_env()  # MUJOCO_GL and, next to a checkout, MENAGERIE_ROOT=../shared/menagerie

"""Which code produced a result: the package version and a digest of its source files.

An episode records ``code_version()`` in its ``metrics.json`` (``code``); the bench reads a
finished episode back only when it was run by the same source (``bench``), because a
configuration does not say what the code did with it: an agent constant, a registration
prior or a bug fix changes an episode without changing its ``config.json``.
"""

from __future__ import annotations

import hashlib
import platform
from functools import cache
from importlib import metadata
from pathlib import Path

from . import __version__

_PACKAGE = Path(__file__).resolve().parent
_SOURCE_SUFFIXES = (".py", ".md", ".json", ".txt", ".xml")  # code, prompts and bundled data
_DEPENDENCIES = ("numpy", "torch", "mujoco", "scipy", "numba")


@cache
def source_digest(root: Path = _PACKAGE) -> str:
    """The first 16 hex digits of SHA-256 over every source file below ``root`` (its
    relative path and bytes, in sorted order; caches excluded)."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.suffix in _SOURCE_SUFFIXES and "__pycache__" not in p.parts:
            h.update(p.relative_to(root).as_posix().encode() + b"\0")
            h.update(p.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _installed(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


@cache
def code_version() -> dict:
    """{"package": the version, "source": ``source_digest()``, "python" and the main
    dependencies' versions}. Only ``package`` and ``source`` decide whether two results
    came from the same code (``same_code``); the rest is for the reader."""
    return {
        "package": __version__,
        "source": source_digest(),
        "python": platform.python_version(),
        **{name: _installed(name) for name in _DEPENDENCIES},
    }


def same_code(recorded: dict | None) -> bool:
    """Whether a recorded ``code_version()`` (None: a result from before it was recorded)
    is this code's."""
    now = code_version()
    return bool(recorded) and all(recorded.get(k) == now[k] for k in ("package", "source"))

"""Crash-safe writes: a file is replaced whole or not at all.

Every run artefact that a kill must not leave half-written (datasets, journals,
checkpoints, logs, models) goes through here.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Callable, Iterable
from pathlib import Path


def atomic_write(path: str | Path, data: bytes | Callable[[io.BufferedIOBase], None]) -> Path:
    """Write ``data`` (bytes, or a function that writes to a binary stream, such as
    ``torch.save`` or ``PlyData.write``) to ``path`` through a temporary file and a rename."""
    path = Path(path)
    if callable(data):
        buf = io.BytesIO()
        data(buf)
        data = buf.getvalue()
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return path


def write_jsonl(path: str | Path, records: Iterable[dict]) -> Path:
    """Rewrite a JSON-lines file with ``records``, atomically."""
    return atomic_write(path, "".join(json.dumps(r) + "\n" for r in records).encode())

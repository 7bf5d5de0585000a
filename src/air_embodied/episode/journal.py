"""The episode's journal: an ordered, crash-safe record of everything that is not a pure
function of what came before, so that a killed run resumes exactly.

Entries are world actions (the observation or manipulation result), planner decisions
(the actions chosen), registrations and step records. Each entry also carries the
simulator, planner and random states right after it. An entry is written atomically
before its result is used, so a run killed at any point loses nothing it captured. A
resumed episode runs its own code again from the start; every call that reaches the
journal while entries remain gets the recorded result (and the states after it) instead
of acting, and the run continues live after the last entry.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

from ..fileio import atomic_write


class JournalError(RuntimeError):
    """The run directory's journal does not match what this code and config do."""


class Journal:
    """Entries ``NNNNN_<kind>.pkl`` in ``folder``, read once at start."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        for tmp in self.folder.glob("*.pkl.tmp"):  # a write that a kill interrupted
            tmp.unlink()
        files = sorted(self.folder.glob("*.pkl"))
        for i, f in enumerate(files):
            if not f.name.startswith(f"{i:05d}_"):
                raise JournalError(
                    f"{self.folder}: entry {i} is missing (found {f.name}); the run directory is damaged, start it in "
                    "a new --out"
                )
        self.entries: list[tuple[str, dict]] = [(f.stem.split("_", 1)[1], pickle.loads(f.read_bytes())) for f in files]
        self.cursor = 0

    @property
    def replaying(self) -> bool:
        return self.cursor < len(self.entries)

    def next(self, kind: str) -> dict | None:
        """The next recorded entry if one remains (it must be of ``kind``), else None."""
        if not self.replaying:
            return None
        k, payload = self.entries[self.cursor]
        if k != kind:
            raise JournalError(
                f"{self.folder}: entry {self.cursor} is a {k!r}, but the run now asks for a {kind!r}; the code or "
                "config changed since the run started, start it in a new --out"
            )
        self.cursor += 1
        return payload

    def append(self, kind: str, payload: dict[str, Any]) -> None:
        if self.replaying:
            raise JournalError("appending to the journal while entries remain to be replayed")
        atomic_write(self.folder / f"{len(self.entries):05d}_{kind}.pkl", pickle.dumps(payload))
        self.entries.append((kind, payload))
        self.cursor += 1

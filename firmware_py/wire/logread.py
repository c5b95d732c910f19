"""Reading a CAN log for ``duav decode`` and ``duav metrics``: python-can's readers, one bad line never the whole log.

candump ``-L`` logs (``.log``) are read a line at a time with python-can's own ``CanutilsLogReader``; a line it
cannot parse is skipped, counted and reported with its line number, and reading goes on. Other formats (``.asc``,
``.blf``, ``.csv``, ``.trc``, ...) go through ``can.LogReader`` whole; one that cannot be read at all is a
``ValueError`` naming the file and why, and one that breaks off part way keeps the frames before the break.
Frames are yielded as they are read, so a long log costs no more memory than a short one.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import can

MAX_REPORTED = 5  # skipped lines named one by one in a report; the rest are counted


@dataclass
class CanLog:
    """The frames of one log file (iterate once) and what could not be read (filled while iterating)."""

    path: Path
    skipped: list[tuple[int, str]] = field(default_factory=list)  # (line number, why), candump logs
    broken_off: str | None = None  # why reading stopped early (formats read whole)
    frames_read: int = 0  # frames yielded so far

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        if not self.path.exists():
            raise ValueError(f"log file {self.path} does not exist")
        if self.path.is_dir():
            raise ValueError(f"log file {self.path} is a directory")

    def __iter__(self) -> Iterator[can.Message]:
        if self.path.suffix.lower() == ".log":
            yield from self._candump()
            return
        try:
            reader = can.LogReader(str(self.path))
        except Exception as exc:  # python-can raises its own parse errors, ValueError, OSError, ...
            raise ValueError(f"cannot read {self.path}: {type(exc).__name__}: {exc}") from None
        count = 0
        try:
            with reader:
                for frame in reader:
                    count += 1
                    self.frames_read += 1
                    yield frame
        except Exception as exc:
            self.broken_off = f"after {count} frames: {type(exc).__name__}: {exc}"

    def _candump(self) -> Iterator[can.Message]:
        with self.path.open("rb") as fh:
            for number, raw in enumerate(fh, start=1):
                try:
                    line = raw.decode("ascii")
                except UnicodeDecodeError:
                    self.skipped.append((number, "not text"))
                    continue
                if not line.strip():
                    continue
                try:
                    for frame in can.CanutilsLogReader(io.StringIO(line)):
                        self.frames_read += 1
                        yield frame
                except Exception as exc:
                    self.skipped.append((number, f"{type(exc).__name__}: {exc}"))

    def nothing_read(self) -> str | None:
        """After iterating: why not one frame could be read (naming the file and the first unreadable line), or
        None when there was at least one. A report of no frames is no report."""
        if self.frames_read:
            return None
        if self.skipped:
            number, why = self.skipped[0]
            return f"{self.path}: no readable CAN frame (line {number}: {why})"
        if self.broken_off:
            return f"{self.path}: no readable CAN frame (reading stopped {self.broken_off})"
        return f"{self.path}: no CAN frame in it (the file is empty)"

    def problems(self) -> str:
        """One line on what was skipped, or '' when everything was read."""
        parts = []
        if self.skipped:
            named = "; ".join(f"line {n}: {why}" for n, why in self.skipped[:MAX_REPORTED])
            more = f"; and {len(self.skipped) - MAX_REPORTED} more" if len(self.skipped) > MAX_REPORTED else ""
            parts.append(f"{len(self.skipped)} unreadable line(s) of {self.path} skipped ({named}{more})")
        if self.broken_off:
            parts.append(f"reading {self.path} stopped {self.broken_off}")
        return "; ".join(parts)

"""Progress of a long run on a stream: a live bar on a terminal, a few plain lines in a log."""

from __future__ import annotations

from typing import TextIO


class Progress:
    """``progress.part(i, label)`` gives the callback for part i of ``parts`` (each called with 0..1)."""

    def __init__(self, stream: TextIO | None, what: str, parts: int) -> None:
        self.stream, self.what, self.parts = stream, what, max(1, parts)
        self._logged = -1

    def part(self, index: int, label: str):  # type: ignore[no-untyped-def]
        def show(frac: float) -> None:
            stream = self.stream
            if stream is None:
                return
            done = (index + frac) / self.parts
            if stream.isatty():
                stream.write(f"\r{self.what} {label:16s} [{'#' * int(30 * done):30s}] {100 * done:5.1f} %")
                if done >= 1.0:
                    stream.write("\n")
            elif (quarter := int(4 * done)) > self._logged:  # not a terminal: a line a quarter
                self._logged = quarter
                stream.write(f"{self.what}: {25 * quarter} % ({label})\n")
            stream.flush()

        return show

"""A minimal progress bar for the terminal: quiet when stderr is not a TTY."""

from __future__ import annotations

import sys
import time


class Progress:
    """``Progress(total, label)``; call :meth:`advance` per item, :meth:`close` at the end.

    Draws ``label [#####-----] 3/16 frame 3`` on stderr, redrawn in place, only
    when ``enabled`` (default: stderr is a terminal).
    """

    def __init__(self, total: int, label: str, enabled: bool | None = None, stream=None):
        self.stream = stream or sys.stderr
        self.enabled = (self.stream.isatty() if hasattr(self.stream, "isatty") else False) if enabled is None else enabled
        self.total = max(1, total)
        self.label = label
        self.done = 0
        self.t0 = time.perf_counter()

    def advance(self, note: str = "") -> None:
        self.done += 1
        if not self.enabled:
            return
        width = 24
        filled = int(width * self.done / self.total)
        elapsed = time.perf_counter() - self.t0
        self.stream.write(f"\r{self.label} [{'#' * filled}{'-' * (width - filled)}] {self.done}/{self.total} "
                          f"{elapsed:5.1f}s {note[:30]:<30}")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()

"""A dependency-free progress bar for long jobs (stderr; quiet when not a terminal unless forced)."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """`with Progress(total, "tuning") as bar: bar.update(1, "loss 1e-3")`.

    On a terminal the bar redraws in place; otherwise (CI, pipes) it prints one line
    every `every` updates and at the end, so logs stay readable.
    """

    def __init__(self, total: int, label: str = "", stream: TextIO | None = None, width: int = 24, every: int = 1):
        self.total, self.label, self.width, self.every = max(total, 1), label, width, max(every, 1)
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.count = 0
        self.t0 = time.perf_counter()

    def update(self, n: int = 1, note: str = "") -> None:
        self.count = min(self.count + n, self.total)
        done = self.count == self.total
        if not (self.tty or done or self.count % self.every == 0):
            return
        frac = self.count / self.total
        fill = int(round(frac * self.width))
        elapsed = time.perf_counter() - self.t0
        eta = elapsed / self.count * (self.total - self.count) if self.count else 0.0
        line = f"{self.label} [{'#' * fill}{'.' * (self.width - fill)}] {self.count}/{self.total} {elapsed:.0f}s<{eta:.0f}s {note}"
        if self.tty:
            self.stream.write("\r\x1b[2K" + line + ("\n" if done else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.tty and self.count < self.total:
            self.stream.write("\n")
            self.stream.flush()

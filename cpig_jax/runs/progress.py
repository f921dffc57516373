"""A plain-text progress bar on stderr: env steps, steps/s, ETA and the latest eval return.

On a terminal the line is redrawn in place; into a file or pipe (CI logs) it prints a full line at most
every `log_every` seconds and at the end, so logs stay short.
"""

from __future__ import annotations

import math
import sys
import time
from typing import TextIO


def format_duration(seconds: float) -> str:
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    return f"{hours}:{rest // 60:02d}:{rest % 60:02d}"


def format_line(step: int, total: int, rate: float | None, eval_text: str, width: int = 24) -> str:
    """`[#####.....]  3000/20000 env steps  15%  812 steps/s  ETA 0:00:21  eval 12.3`."""
    fraction = min(max(step / total, 0.0), 1.0) if total else 1.0
    filled = int(round(fraction * width))
    bar = "#" * filled + "." * (width - filled)
    speed = f"{rate:,.0f} steps/s" if rate else "compiling"
    eta = format_duration((total - step) / rate) if rate else "?"
    counts = f"{step:>{len(str(total))}}/{total} env steps {fraction:4.0%}"
    return f"[{bar}] {counts}  {speed}  ETA {eta}  {eval_text}".rstrip()


class Progress:
    """Steps/s is measured from the end of the last chunk that compiled, so compile time does not skew it."""

    def __init__(self, total: int, stream: TextIO | None = None, log_every: float = 10.0):
        self.total, self.stream, self.log_every = total, stream or sys.stderr, log_every
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.origin: tuple[float, int] | None = None  # (time, step) of the first finished chunk
        self.last_print = -math.inf
        self.last_line = ""
        self.printed = False  # whether last_line is already in a (non-terminal) log

    def update(self, step: int, eval_text: str, force: bool = False, compiled: bool = False) -> None:
        """`compiled`: this chunk included a compilation, so the rate is measured from its end."""
        now = time.monotonic()
        if self.origin is None or compiled:
            self.origin = (now, step)
            rate = None
        else:
            elapsed = now - self.origin[0]
            rate = (step - self.origin[1]) / elapsed if elapsed > 0 else None
        self.last_line, self.printed = format_line(step, self.total, rate, eval_text), False
        if self.tty:
            self.stream.write("\r" + self.last_line + "\x1b[K")
            self.stream.flush()
        elif force or now - self.last_print >= self.log_every:
            self.stream.write(self.last_line + "\n")
            self.stream.flush()
            self.last_print, self.printed = now, True

    def close(self) -> None:
        """End the bar's line (a terminal) or print the last state (a log) once."""
        if self.tty and self.last_line:
            self.stream.write("\n")
        elif self.last_line and not self.printed:
            self.stream.write(self.last_line + "\n")
        self.stream.flush()

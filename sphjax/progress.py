"""A one-line progress display for long runs: done/total, rate and ETA, on stderr.

``Progress`` is called as ``progress(done, total)``, the callback that :func:`sphjax.run`,
:func:`sphjax.sweep.run_sweep` and the commands take. It draws only on a terminal (or when
``enabled=True``), so that logs and pipes get no carriage returns. The rate and the ETA are
measured from the first call, which comes after the first chunk: compile time does not
distort them.
"""

from __future__ import annotations

import sys
import time

__all__ = ["Progress", "format_seconds"]


def format_seconds(s: float) -> str:
    """3 s, 4 min 05 s, 2 h 03 min."""
    s = max(0.0, float(s))
    if s < 60:
        return f"{s:.0f} s"
    if s < 3600:
        return f"{int(s // 60)} min {int(s % 60):02d} s"
    return f"{int(s // 3600)} h {int(s % 3600 // 60):02d} min"


def _rate(r: float) -> str:
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if r >= scale:
            return f"{r / scale:.3g}{suffix}"
    return f"{r:.3g}"


class Progress:
    """``Progress(label)(done, total)`` draws ``label: [####----] done/total unit, rate,
    elapsed, ETA`` over itself on ``stream`` (stderr). ``enabled``: None (the default) draws
    only when ``stream`` is a terminal; False never draws. The line ends with a newline when
    ``done`` reaches ``total``, or at :meth:`close` (call it when a run stops early)."""

    def __init__(
        self,
        label: str = "",
        *,
        unit: str = "steps",
        stream=None,
        enabled: bool | None = None,
        width: int = 30,
    ):
        self.label, self.unit, self.width = label, unit, width
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            isatty = getattr(self.stream, "isatty", None)
            enabled = bool(isatty and isatty())
        self.enabled = enabled
        self.t0 = time.perf_counter()
        self.first: tuple[float, int] | None = None
        self.open = False  # a line has been drawn and not ended

    def rate(self, done: int, now: float | None = None) -> float | None:
        """Units per second since the first call (None before a second point)."""
        if self.first is None:
            return None
        now = time.perf_counter() if now is None else now
        t1, d1 = self.first
        return (done - d1) / (now - t1) if now > t1 and done > d1 else None

    def line(self, done: int, total: int, now: float | None = None) -> str:
        """The text drawn for (done, total), without the carriage return."""
        now = time.perf_counter() if now is None else now
        rate = self.rate(done, now)
        eta = format_seconds((total - done) / rate) if rate else "?"
        fill = int(self.width * done / total) if total > 0 else self.width
        bar = "#" * fill + "-" * (self.width - fill)
        speed = f"{_rate(rate)} {self.unit}/s" if rate else f"? {self.unit}/s"
        head = f"{self.label}: " if self.label else ""
        return (
            f"  {head}[{bar}] {done}/{total} {self.unit}, {speed}, "
            f"{format_seconds(now - self.t0)}, ETA {eta}"
        )

    def __call__(self, done: int, total: int) -> None:
        now = time.perf_counter()
        if self.first is None:
            self.first = (now, done)
        if not self.enabled:
            return
        text = self.line(done, total, now)
        end = "\n" if done >= total else ""
        # pad over a longer previous line
        print(f"\r{text}\033[K", end=end, file=self.stream, flush=True)
        self.open = not end

    def close(self) -> None:
        """End a line left open (a run stopped before its last step)."""
        if self.enabled and self.open:
            print(file=self.stream, flush=True)
        self.open = False

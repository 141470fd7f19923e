"""Progress on stderr for long commands: a tqdm bar on a terminal, plain lines in a log.

A bar redraws itself with carriage returns, which fill a redirected log (`make demo > log 2>&1`)
with one unreadable line. So when the stream is not a terminal, `Progress` writes a plain line
such as `build: 12/40 frames (30 %), 2.1 frame/s, 5.7 s` at most every `interval_s` seconds
(default 10 s, or RADARLABEL_PROGRESS_S), and one last line when it closes. Every long-running
command's bar goes through this one class (docs/cli.md, "Progress output").

The total may be unknown at first and grow as work is planned (`add_total`), as in `build`,
where each drive's frame count is known only once its plan comes back. A command that fails
gets no last progress line: its error message stays the last line of the log.
"""
from __future__ import annotations

import os
import sys
import time
from typing import IO, Any

from tqdm import tqdm

__all__ = ["Progress", "DEFAULT_INTERVAL_S"]

DEFAULT_INTERVAL_S = 10.0


def _interval_from_env() -> float:
    raw = os.environ.get("RADARLABEL_PROGRESS_S", "")
    try:
        value = float(raw)
    except ValueError:
        return DEFAULT_INTERVAL_S
    return value if value >= 0 else DEFAULT_INTERVAL_S


class Progress:
    """A progress display of `total` units (None: not known yet) named `desc`.

    enabled=False shows nothing. On a terminal it is a tqdm bar; elsewhere plain periodic lines.
    Usable as a context manager; `close` is idempotent.
    """

    def __init__(self, desc: str, unit: str = "item", total: int | None = None, *, initial: int = 0,
                 enabled: bool = True, file: IO[str] | None = None, interval_s: float | None = None) -> None:
        self.desc, self.unit = desc, unit
        self.n = int(initial)
        self._total = None if total is None else int(total)
        self.enabled = enabled
        self.file = file if file is not None else sys.stderr
        self.interval_s = _interval_from_env() if interval_s is None else float(interval_s)
        self._t0 = time.monotonic()
        self._last = self._t0
        self._closed = False
        self._postfix = ""
        self._printed: int | None = None   # the count of the last plain line
        isatty = getattr(self.file, "isatty", None)
        self._bar: Any = None
        if enabled and isatty is not None and isatty():
            self._bar = tqdm(total=self._total, initial=self.n, desc=desc, unit=unit, file=self.file,
                             dynamic_ncols=True)

    @property
    def total(self) -> int | None:
        return self._total

    @total.setter
    def total(self, value: int | None) -> None:
        self._total = None if value is None else int(value)
        if self._bar is not None:
            self._bar.total = self._total
            self._bar.refresh()

    def add_total(self, k: int) -> None:
        """Grow the total by k units (work planned after the display started)."""
        self.total = (self._total or 0) + int(k)

    def update(self, k: int = 1) -> None:
        """k more units done."""
        self.n += int(k)
        if self._bar is not None:
            self._bar.update(k)
            return
        now = time.monotonic()
        if self.enabled and not self._closed and now - self._last >= self.interval_s:
            self._last = now
            self._line(now)

    def set_done(self, n: int, total: int | None = None) -> None:
        """Set the count done (and the total, when given) from a callback that reports absolute numbers."""
        if total is not None and total != self._total:
            self.total = total
        if n != self.n:
            self.update(n - self.n)

    def set_postfix(self, **values: object) -> None:
        """Extra figures shown beside the count (a loss, say): on the bar, or in the next line."""
        if self._bar is not None:
            self._bar.set_postfix(**values)
        self._postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def _line(self, now: float) -> None:
        dt = now - self._t0
        units = self.unit if self.unit.endswith("s") else self.unit + "s"
        done = f"{self.n}/{self._total}" if self._total is not None else f"{self.n}"
        pct = f" ({100.0 * self.n / self._total:.0f} %)" if self._total else ""
        rate = f", {self.n / dt:.1f} {self.unit}/s" if dt > 0 and self.n else ""
        extra = f", {self._postfix}" if self._postfix else ""
        self.file.write(f"{self.desc}: {done} {units}{pct}{rate}, {dt:.1f} s{extra}\n")
        self.file.flush()
        self._printed = self.n

    def close(self, final_line: bool | None = None) -> None:
        """End the display: close the bar, or write the last plain line. Not after a failure, where
        the error is the command's last line: final_line=None means "unless an exception is on
        its way", as in the `finally:` of a failing command."""
        if self._closed:
            return
        self._closed = True
        if final_line is None:
            final_line = sys.exc_info()[0] is None
        if self._bar is not None:
            self._bar.close()
        elif self.enabled and final_line and self._printed != self.n:   # not the same line twice
            self._line(time.monotonic())

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(final_line=exc_type is None)

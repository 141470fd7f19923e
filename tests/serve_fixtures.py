"""`radarlabel serve` in a subprocess for the tests that talk to a real server: start it, read
the URL it prints on stdout, and stop it with SIGINT (the user's Ctrl-C) however the test ends.

stderr goes to a file, never a pipe: a full pipe would stall the server.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

RADARLABEL = str(Path(sys.executable).with_name("radarlabel"))


@dataclass
class Served:
    """A running `serve`: the process, the URL it printed, its first stdout line and its stderr file."""

    proc: subprocess.Popen
    url: str
    line: str
    err: Path

    def stderr(self) -> str:
        return self.err.read_text()


@contextmanager
def served(db: str | Path, tmp: Path, *args: str, annotator: str = "ana",
           env: dict[str, str] | None = None) -> Iterator[Served]:
    """`radarlabel serve --db DB --annotator NAME ARGS...`; yields once the URL is printed."""
    err = tmp / f"serve-{time.monotonic_ns()}.err"
    with open(err, "w") as errf:
        proc = subprocess.Popen([RADARLABEL, "serve", "--db", str(db), "--annotator", annotator, *args],
                                stdout=subprocess.PIPE, stderr=errf, text=True,
                                env=dict(os.environ, OMP_NUM_THREADS="1", **(env or {})))
    try:
        line = proc.stdout.readline() if proc.stdout else ""
        m = re.search(r"(http://\S+)", line)
        assert m, (line, err.read_text())
        yield Served(proc, m.group(1), line, err)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)

"""Atomic file replacement, the one implementation every writer of ours uses.

A writer writes a temporary file in the target's folder, then `os.replace` moves it onto the
target, so a reader (or a process killed mid-write) never sees a partial file. Here because
`radar` depends on no other package of ours and everything may import it.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_replace"]


@contextlib.contextmanager
def atomic_replace(tmp: str | Path, path: str | Path) -> Iterator[None]:
    """Wrap the writing of the temporary file `tmp`, then move it onto `path` (os.replace). On
    failure `tmp` is removed and an OSError (a full disk, a read-only folder) names `path`:
    write(2) errors name no file. The one place this is done; other atomic writers use it."""
    try:
        yield
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.errno is not None:
            raise OSError(exc.errno, exc.strerror, str(path)) from None
        raise

"""One line of an exception for a user's message: libraries (numpy's .npy header check, zipfile)
raise multi-line texts, and every problem line this project prints is exactly one line."""
from __future__ import annotations


def exception_line(exc: BaseException, limit: int = 200) -> str:
    """`Type: first line of the message`, the message cut to `limit` characters."""
    text = str(exc).strip()
    first = text.splitlines()[0] if text else ""
    return f"{type(exc).__name__}: {first[:limit]}" if first else type(exc).__name__

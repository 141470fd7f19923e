"""Output conventions: `--json` prints exactly one JSON object on stdout; everything else
(progress bars, logs, human tables) goes to stderr or, for human output, stdout without --json."""
from __future__ import annotations

import json
import math
import sys
from typing import Any

import numpy as np


def _default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(o: Any) -> Any:
    """Replace non-finite floats by None: JSON has no NaN."""
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o


def emit_json(obj: dict) -> None:
    """Write one JSON object and a newline to stdout. A failed write (stdout on a full disk, or
    /dev/full) raises an OSError that names stdout."""
    text = json.dumps(_clean(obj), default=_default, sort_keys=False) + "\n"
    try:
        sys.stdout.write(text)
        sys.stdout.flush()
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror, "<stdout>") from None


def log(msg: str) -> None:
    """A human-readable log line; always stderr so stdout stays machine-readable."""
    print(msg, file=sys.stderr, flush=True)


def emit_report(rep: Any, as_json: bool) -> bool:
    """Log a report's warnings on stderr and, with --json, print its as_dict(); True when printed
    (the command is then done)."""
    for w in rep.warnings:
        log(f"warning: {w}")
    if as_json:
        emit_json(rep.as_dict())
    return as_json

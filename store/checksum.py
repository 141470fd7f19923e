"""The checksum policy: sha256, hex digest, files read in 1 MiB chunks. The one implementation
that the data folder, the frame loaders, checkpoints and the drive fingerprints use."""
from __future__ import annotations

import hashlib
import os

__all__ = ["sha256_bytes", "sha256_file", "sha256_file_or_none"]

_CHUNK = 1 << 20


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of bytes held in memory."""
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes; raises OSError when it cannot be read."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(_CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def sha256_file_or_none(path: str | os.PathLike) -> str | None:
    """sha256_file, or None for a file that is missing or unreadable (a build's 'rebuild it')."""
    try:
        return sha256_file(path)
    except OSError:
        return None

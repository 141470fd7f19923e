"""The drive writer (docs/drive-format.md): what a recorder, the simulator or an importer writes.

Every file is written to a temporary name in its own folder and moved into place with
os.replace, so a killed writer leaves at most a `*.tmp` file, which the reader never opens and
the validator reports; drive.json is written last and marks the recording complete.
"""
from __future__ import annotations

import json
import os
import shutil
import zipfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from numpy.typing import ArrayLike

from radar.profile import RadarProfile
from store.atomic import atomic_replace
from store.drive_layout import (
    DRIVE_JSON,
    FORMAT_NAME,
    FORMAT_VERSION,
    LIDAR_DIR,
    NO_CALIBRATION,
    PARTS,
    RADAR_DIR,
    SEQUENCES,
    TMP_SUFFIX,
    TRUTH_DIR,
)
from store.radar_chunks import frame_shape

__all__ = ["DriveWriter", "write_npz", "write_json", "check_radar_chunk", "write_radar_chunk_file"]

_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def write_npz(path: str | Path, arrays: Mapping[str, ArrayLike], compress: bool = False) -> int:
    """Atomically write an .npz (readable by np.load) with fixed zip timestamps, so the same
    arrays give byte-identical files. Returns the file size in bytes."""
    path = Path(path)
    tmp = path.with_name(path.name + TMP_SUFFIX)
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with atomic_replace(tmp, path):
        with open(tmp, "wb") as fh:
            with zipfile.ZipFile(fh, mode="w", compression=method, allowZip64=True) as zf:
                for name, arr in arrays.items():
                    info = zipfile.ZipInfo(name + ".npy", date_time=_ZIP_DATE)
                    info.compress_type = method
                    info.external_attr = 0o644 << 16
                    with zf.open(info, "w", force_zip64=True) as out:
                        np.lib.format.write_array(out, np.asanyarray(arr), allow_pickle=False)
            fh.flush()
    return path.stat().st_size


def write_json(path: str | Path, obj: Any, fsync: bool = False) -> None:
    """Atomically write a JSON file (sorted keys, so it is deterministic)."""
    path = Path(path)
    tmp = path.with_name(path.name + TMP_SUFFIX)
    with atomic_replace(tmp, path):
        with open(tmp, "w") as fh:
            json.dump(obj, fh, indent=1, sort_keys=True, allow_nan=False)
            fh.write("\n")
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())


def check_radar_chunk(counts: np.ndarray, t: np.ndarray,
                      profile: RadarProfile | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The arrays of one radar chunk, checked: counts (F, loops, slots, rx, samples, 2) int16
    (the profile's frame shape when one is given), t (F,) float64 radar-clock timestamps."""
    counts = np.ascontiguousarray(counts, dtype=np.int16)
    t = np.ascontiguousarray(t, dtype=np.float64)
    want = ("(F, loops, slots, rx, samples, 2)" if profile is None
            else f"(F, {', '.join(map(str, frame_shape(profile)))})")
    if counts.ndim != 6 or counts.shape[-1] != 2 or counts.shape[0] != t.shape[0] or t.ndim != 1 \
            or (profile is not None and counts.shape[1:] != frame_shape(profile)):
        raise ValueError(f"radar chunk must be {want} int16 with F timestamps, got {counts.shape} / {t.shape}")
    return counts, t


def write_radar_chunk_file(folder: Path, index: int, counts: np.ndarray, t: np.ndarray,
                           profile: RadarProfile | None = None) -> tuple[Path, int]:
    """Write radar/chunk_NNNNNN.npz atomically; returns (path, bytes)."""
    counts, t = check_radar_chunk(counts, t, profile)
    f = folder / f"chunk_{index:06d}.npz"
    return f, write_npz(f, {"adc": counts, "t": t})


class DriveWriter:
    """Streams a recording into a drive folder. Call `finish(meta)` last: it writes drive.json.

    An existing drive is only replaced with overwrite=True; drive.json is removed first, so an
    interrupted overwrite never leaves a folder that reads as complete.
    """

    def __init__(self, path: str | Path, overwrite: bool = False):
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise ValueError(f"{self.path} exists and is not a folder")
        if self.path.is_dir() and any(self.path.iterdir()):
            if not overwrite:
                raise ValueError(f"{self.path} is not empty; pass --overwrite to replace the drive in it")
            known = {DRIVE_JSON, RADAR_DIR, LIDAR_DIR, TRUTH_DIR, SEQUENCES["calibration"]}
            other = [p.name for p in self.path.iterdir() if p.name not in known
                     and not p.name.endswith(TMP_SUFFIX)]
            if other:
                raise ValueError(f"{self.path} holds files that are not part of a drive "
                                 f"({', '.join(sorted(other)[:3])}); refusing to overwrite")
            (self.path / DRIVE_JSON).unlink(missing_ok=True)
            for p in self.path.iterdir():
                if p.is_dir():
                    shutil.rmtree(p)
                else:
                    p.unlink()
        self.path.mkdir(parents=True, exist_ok=True)
        self.files: dict[str, int] = {}
        self.frame_shape: tuple[int, ...] | None = None
        self.counts: dict[str, dict[str, Any]] = {seq: {"radar_frames": 0, "radar_chunks": 0, "lidar_sweeps": 0,
                             "radar_t": [None, None], "lidar_t": [None, None]} for seq in SEQUENCES}

    def _dir(self, seq: str, kind: str) -> Path:
        base = self.path / SEQUENCES[seq] if SEQUENCES[seq] else self.path
        d = base / kind
        d.mkdir(parents=True, exist_ok=True)
        return d

    def write_radar_chunk(self, seq: str, index: int, counts: np.ndarray, t: np.ndarray) -> None:
        """counts: (F, loops, slots, rx, samples, 2) int16 I/Q in the frame shape of the profile
        given to `finish`; t: (F,) float64 radar-clock timestamps."""
        f, size = write_radar_chunk_file(self._dir(seq, RADAR_DIR), index, counts, t)
        self.files[str(f.relative_to(self.path))] = size
        shape = tuple(int(v) for v in np.shape(counts)[1:])
        if self.frame_shape is not None and shape != self.frame_shape:
            raise ValueError(f"radar chunk frames are {shape}, earlier chunks were {self.frame_shape}")
        self.frame_shape = shape
        t = np.asarray(t, dtype=np.float64)
        c = self.counts[seq]
        c["radar_frames"] += int(t.size)
        c["radar_chunks"] += 1
        c.setdefault("radar_chunk_frames", int(t.size))
        c["radar_t"] = [c["radar_t"][0] if c["radar_t"][0] is not None else float(t[0]), float(t[-1])]

    def write_lidar_sweep(self, seq: str, index: int, points: np.ndarray, t: np.ndarray,
                          ring: np.ndarray, column: np.ndarray, t_start: float) -> None:
        """One sweep: points (P, 4) float32 x, y, z, intensity (LiDAR frame); t (P,) float64
        LiDAR-clock firing time per point; ring uint8; column int32; t_start the sweep start."""
        arrays: dict[str, ArrayLike] = {"points": np.ascontiguousarray(points, dtype=np.float32),
                  "t": np.ascontiguousarray(t, dtype=np.float64),
                  "ring": np.ascontiguousarray(ring, dtype=np.uint8),
                  "column": np.ascontiguousarray(column, dtype=np.int32),
                  "t_start": np.float64(t_start)}
        f = self._dir(seq, LIDAR_DIR) / f"sweep_{index:06d}.npz"
        self.files[str(f.relative_to(self.path))] = write_npz(f, arrays)
        c = self.counts[seq]
        c["lidar_sweeps"] += 1
        c["lidar_t"] = [c["lidar_t"][0] if c["lidar_t"][0] is not None else float(t_start), float(t_start)]

    def write_truth(self, relpath: str, arrays: dict | None = None, obj: dict | None = None) -> None:
        """A file under truth/ (npz for arrays, json for obj); truth is compressed."""
        f = self.path / TRUTH_DIR / relpath
        f.parent.mkdir(parents=True, exist_ok=True)
        if arrays is not None:
            write_npz(f, arrays, compress=True)
        else:
            write_json(f, obj)

    def finish(self, meta: dict) -> dict:
        """Write drive.json (metadata + counts + file manifest): the recording is complete.

        meta["radar"]["profile"] is the radar profile's as_dict(), and the chunks' frames must
        have its shape; every part (radar, LiDAR, rig, truth when written) is listed."""
        out = dict(meta)
        prof = RadarProfile.from_dict(out.get("radar", {}).get("profile", {}))
        if self.frame_shape is not None and self.frame_shape != frame_shape(prof):
            raise ValueError(f"radar frames are {self.frame_shape}, the profile {prof.name!r} wants "
                             f"{frame_shape(prof)}")
        out["format"] = FORMAT_NAME
        out["version"] = FORMAT_VERSION
        written = {"radar": self.frame_shape is not None, "lidar": any(c["lidar_sweeps"] for c in self.counts.values()),
                   "rig": "mounts" in out}
        out["parts"] = {p: {"source": out.get("source", {}).get("kind", "recorder")} for p in PARTS if written[p]}
        if (self.path / TRUTH_DIR).is_dir():
            out["parts"]["truth"] = {"source": "sim"}
        out["sequences"] = {seq: {"radar_frames": c["radar_frames"], "radar_chunks": c["radar_chunks"],
                                  "radar_chunk_frames": c.get("radar_chunk_frames", 0),
                                  "lidar_sweeps": c["lidar_sweeps"], "radar_time": c["radar_t"],
                                  "lidar_time": c["lidar_t"], "path": SEQUENCES[seq] or "."}
                            for seq, c in self.counts.items()
                            if seq == "drive" or out.get("calibration") != NO_CALIBRATION}
        out["files"] = {k: {"bytes": v} for k, v in sorted(self.files.items())}
        write_json(self.path / DRIVE_JSON, out, fsync=True)
        return out


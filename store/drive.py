"""The on-disk drive format: writer, reader and validator (docs/drive-format.md).

A drive folder holds what a recorder writes: raw radar ADC chunks (50 Hz, radar clock), LiDAR
sweeps (10 Hz, LiDAR clock), a calibration sequence in calib/ with the same layout, and
drive.json, which is written last and marks the recording complete. The simulator also writes
truth/ (read only through sim.truth). The pipeline reads a drive through `open_drive` and checks
one with `validate_drive`; this module imports nothing from the simulator, so a real rig's
converter can use it as well.

Every file is written to a temporary name in its own folder and moved into place with
os.replace, so a killed writer leaves at most a `*.tmp` file, which the reader never opens and
the validator reports.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from store.atomic import atomic_replace  # noqa: F401 - re-exported for older imports

FORMAT_NAME = "radarlabel-drive"
FORMAT_VERSION = 1
DRIVE_JSON = "drive.json"
SEQUENCES = {"drive": "", "calibration": "calib"}
RADAR_DIR, LIDAR_DIR, TRUTH_DIR = "radar", "lidar", "truth"
CHUNK_RE = re.compile(r"^chunk_(\d{6})\.npz$")
SWEEP_RE = re.compile(r"^sweep_(\d{6})\.npz$")
TMP_SUFFIX = ".tmp"
ADC_SHAPE = (1024, 32)
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


# ---------------------------------------------------------------------- writing

def write_npz(path: str | Path, arrays: dict[str, np.ndarray], compress: bool = False) -> int:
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


def write_json(path: str | Path, obj: dict, fsync: bool = False) -> None:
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
                raise ValueError(f"{self.path} holds files that are not part of a drive ({', '.join(sorted(other)[:3])}); "
                                 "refusing to overwrite")
            (self.path / DRIVE_JSON).unlink(missing_ok=True)
            for p in self.path.iterdir():
                if p.is_dir():
                    shutil.rmtree(p)
                else:
                    p.unlink()
        self.path.mkdir(parents=True, exist_ok=True)
        self.files: dict[str, int] = {}
        self.counts = {seq: {"radar_frames": 0, "radar_chunks": 0, "lidar_sweeps": 0,
                             "radar_t": [None, None], "lidar_t": [None, None]} for seq in SEQUENCES}

    def _dir(self, seq: str, kind: str) -> Path:
        base = self.path / SEQUENCES[seq] if SEQUENCES[seq] else self.path
        d = base / kind
        d.mkdir(parents=True, exist_ok=True)
        return d

    def write_radar_chunk(self, seq: str, index: int, counts: np.ndarray, t: np.ndarray) -> None:
        """counts: (F, 1024, 32, 2) int16 I/Q; t: (F,) float64 radar-clock timestamps."""
        counts = np.ascontiguousarray(counts, dtype=np.int16)
        t = np.ascontiguousarray(t, dtype=np.float64)
        if counts.ndim != 4 or counts.shape[1:] != ADC_SHAPE + (2,) or counts.shape[0] != t.shape[0]:
            raise ValueError(f"radar chunk must be (F, 1024, 32, 2) int16 with F timestamps, got {counts.shape} / {t.shape}")
        f = self._dir(seq, RADAR_DIR) / f"chunk_{index:06d}.npz"
        self.files[str(f.relative_to(self.path))] = write_npz(f, {"adc": counts, "t": t})
        c = self.counts[seq]
        c["radar_frames"] += int(t.size)
        c["radar_chunks"] += 1
        c.setdefault("radar_chunk_frames", int(t.size))
        c["radar_t"] = [c["radar_t"][0] if c["radar_t"][0] is not None else float(t[0]), float(t[-1])]

    def write_lidar_sweep(self, seq: str, index: int, points: np.ndarray, t: np.ndarray,
                          ring: np.ndarray, column: np.ndarray, t_start: float) -> None:
        """One sweep: points (P, 4) float32 x, y, z, intensity (LiDAR frame); t (P,) float64
        LiDAR-clock firing time per point; ring uint8; column int32; t_start the sweep start."""
        arrays = {"points": np.ascontiguousarray(points, dtype=np.float32),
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
        """Write drive.json (metadata + counts + file manifest): the recording is complete."""
        out = dict(meta)
        out["format"] = FORMAT_NAME
        out["version"] = FORMAT_VERSION
        out["sequences"] = {seq: {"radar_frames": c["radar_frames"], "radar_chunks": c["radar_chunks"],
                                  "radar_chunk_frames": c.get("radar_chunk_frames", 0),
                                  "lidar_sweeps": c["lidar_sweeps"], "radar_time": c["radar_t"],
                                  "lidar_time": c["lidar_t"], "path": SEQUENCES[seq] or "."}
                            for seq, c in self.counts.items()}
        out["files"] = {k: {"bytes": v} for k, v in sorted(self.files.items())}
        write_json(self.path / DRIVE_JSON, out, fsync=True)
        return out


# ---------------------------------------------------------------------- reading

@contextlib.contextmanager
def _reading(path: Path) -> Iterator[None]:
    """Any failure while reading a drive file becomes one ValueError that names the file: a
    truncated or damaged .npz raises zipfile / numpy / EOF errors that name nothing."""
    try:
        yield
    except Exception as exc:  # noqa: BLE001 - whatever a damaged file raises, the file is the problem
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise ValueError(f"{path} cannot be read ({type(exc).__name__}: {first[:200]}); "
                         "`radarlabel validate` lists the drive's problems") from None


@dataclass
class LidarSweep:
    """One recorded sweep (LiDAR frame, LiDAR clock)."""

    index: int
    t_start: float
    points: np.ndarray   # (P, 4) float32 x, y, z, intensity
    t: np.ndarray        # (P,) float64 per-point firing time
    ring: np.ndarray     # (P,) uint8
    column: np.ndarray   # (P,) int32

    def __len__(self) -> int:
        return int(self.points.shape[0])


class LidarSweeps(Sequence):
    """Lazy, indexable list of a sequence's sweeps: a sweep is read when it is accessed."""

    def __init__(self, files: list[Path]):
        self._files = files
        self._t_start: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self._files)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        with _reading(self._files[i]), np.load(self._files[i], allow_pickle=False) as z:
            return LidarSweep(int(i), float(z["t_start"]), z["points"], z["t"], z["ring"], z["column"])

    @property
    def t_start(self) -> np.ndarray:
        """Start time of every sweep (LiDAR clock); reads only that field of each file."""
        if self._t_start is None:
            out = np.empty(len(self._files))
            for i, f in enumerate(self._files):
                with _reading(f), np.load(f, allow_pickle=False) as z:
                    out[i] = float(z["t_start"])
            self._t_start = out
        return self._t_start


def _numbered(folder: Path, pattern: re.Pattern) -> list[Path]:
    if not folder.is_dir():
        return []
    items = [(int(m.group(1)), p) for p in folder.iterdir() if (m := pattern.match(p.name))]
    return [p for _, p in sorted(items)]


class Recording:
    """One recorded sequence (the drive, or its calibration sequence)."""

    def __init__(self, root: Path, meta: dict, name: str):
        self.root = root
        self.meta = meta
        self.name = name
        self._chunks = _numbered(root / RADAR_DIR, CHUNK_RE)
        self._index: list[tuple[int, int]] | None = None   # per chunk (first frame, count)
        self._t: np.ndarray | None = None
        self._cache: tuple[int, np.ndarray] | None = None
        adc = meta.get("radar", {}).get("adc", {})
        self.volts_per_lsb = float(adc.get("volts_per_lsb", 1.0))

    def _build_index(self) -> None:
        if self._index is not None:
            return
        ts, idx, first = [], [], 0
        for f in self._chunks:
            with _reading(f), np.load(f, allow_pickle=False) as z:
                t = np.asarray(z["t"], dtype=np.float64)
            idx.append((first, t.size))
            ts.append(t)
            first += t.size
        self._index = idx
        self._t = np.concatenate(ts) if ts else np.zeros(0)

    def radar_timestamps(self) -> np.ndarray:
        """(F,) float64 radar-clock timestamps of every frame."""
        self._build_index()
        return self._t.copy()

    @property
    def n_radar_frames(self) -> int:
        self._build_index()
        return int(self._t.size)

    def _locate(self, i: int) -> tuple[int, int]:
        self._build_index()
        n = self._t.size
        if not -n <= i < n:
            raise IndexError(f"radar frame {i} out of range (0..{n - 1})")
        if i < 0:
            i += n
        starts = np.array([a for a, _ in self._index])
        c = int(np.searchsorted(starts, i, side="right") - 1)
        return c, i - self._index[c][0]

    def read_radar_counts(self, i: int) -> np.ndarray:
        """Raw ADC codes of frame i: (1024, 32, 2) int16, I then Q."""
        c, j = self._locate(i)
        if self._cache is None or self._cache[0] != c:
            with _reading(self._chunks[c]), np.load(self._chunks[c], allow_pickle=False) as z:
                self._cache = (c, z["adc"])
        return self._cache[1][j]

    def read_radar(self, i: int) -> np.ndarray:
        """Frame i as complex64 (1024, 32) in volts at the ADC input (codes x volts_per_lsb),
        in the ADC convention of radar/params.py."""
        x = self.read_radar_counts(i)
        out = x[..., 0].astype(np.float32) + np.complex64(1j) * x[..., 1].astype(np.float32)
        return (out * np.float32(self.volts_per_lsb)).astype(np.complex64)

    def iter_radar(self) -> Iterator[tuple[float, np.ndarray]]:
        """(timestamp, complex64 frame) for every frame in order, one chunk in memory at a time."""
        t = self.radar_timestamps()
        for i in range(t.size):
            yield float(t[i]), self.read_radar(i)

    def lidar_sweeps(self) -> LidarSweeps:
        return LidarSweeps(_numbered(self.root / LIDAR_DIR, SWEEP_RE))


class Drive(Recording):
    """A complete drive folder: metadata, the drive's own sequence and its calibration."""

    def __init__(self, path: Path, meta: dict):
        super().__init__(path, meta, "drive")
        self.path = path

    @property
    def rig_id(self) -> str:
        return str(self.meta.get("rig_id", ""))

    def calibration(self) -> Recording:
        return Recording(self.path / SEQUENCES["calibration"], self.meta, "calibration")


def open_drive(path: str | Path) -> Drive:
    """Open a complete drive folder (one with drive.json). Nothing is read beyond the metadata."""
    p = Path(path)
    if not p.is_dir():
        raise FileNotFoundError(f"drive folder {p} does not exist")
    j = p / DRIVE_JSON
    if not j.is_file():
        raise FileNotFoundError(f"{p} has no {DRIVE_JSON}: the recording is incomplete or not a drive "
                                "(drive.json is written last)")
    try:
        meta = json.loads(j.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{j} is not valid JSON: {exc}") from None
    if meta.get("format") != FORMAT_NAME:
        raise ValueError(f"{j} is not a {FORMAT_NAME} file (format={meta.get('format')!r})")
    if int(meta.get("version", -1)) > FORMAT_VERSION:
        raise ValueError(f"{j} has format version {meta.get('version')}, newer than this reader ({FORMAT_VERSION})")
    return Drive(p, meta)


# ---------------------------------------------------------------------- validation

@dataclass
class Problem:
    """One thing wrong with a drive folder.

    code: missing_metadata, bad_metadata, missing_folder, missing_file, temp_file, corrupt_file,
    truncated_file, bad_shape, bad_dtype, bad_values, non_monotonic, radar_gap, lidar_gap,
    count_mismatch. fatal: the whole sequence is unusable; otherwise only the listed radar frames
    / LiDAR sweeps are (None when no frame can be named).
    """

    code: str
    path: str
    message: str
    sequence: str | None = None
    fatal: bool = False
    radar_frames: list[int] | None = None
    lidar_sweeps: list[int] | None = None

    def as_dict(self) -> dict:
        return asdict(self)

    def __str__(self) -> str:
        where = f"{self.sequence}: " if self.sequence else ""
        return f"[{self.code}] {where}{self.path}: {self.message}"


def _load_checked(f: Path, rel: str, seq: str, expected_bytes: int | None, problems: list,
                  frames=None, sweeps=None) -> dict | None:
    """Read every member of an npz (which checks each member's CRC). None if unreadable; a
    readable file whose size differs from the manifest is reported and still checked."""
    size = f.stat().st_size
    try:
        with np.load(f, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:  # noqa: BLE001 - a mangled .npy header raises SyntaxError / TokenError too
        short = (expected_bytes is not None and size < expected_bytes) or isinstance(exc, EOFError) \
            or "truncat" in str(exc).lower()
        extra = f"; {size} of {expected_bytes} bytes" if expected_bytes is not None and size != expected_bytes else ""
        problems.append(Problem("truncated_file" if short else "corrupt_file", rel,
                                f"cannot be read ({type(exc).__name__}: {exc}{extra})", seq,
                                radar_frames=frames, lidar_sweeps=sweeps))
        return None
    if expected_bytes is not None and size != expected_bytes:
        problems.append(Problem("corrupt_file", rel, f"{size} bytes, drive.json says {expected_bytes} "
                                "(changed after recording)", seq, radar_frames=frames, lidar_sweeps=sweeps))
    return arrays


def _check_radar(root: Path, base: Path, seq: str, meta: dict, files: dict, problems: list) -> tuple[int, list]:
    folder = base / RADAR_DIR
    rel_folder = str(folder.relative_to(root))
    if not folder.is_dir():
        problems.append(Problem("missing_folder", rel_folder, "radar folder is missing", seq, fatal=True))
        return 0, []
    for p in folder.iterdir():
        if p.name.endswith(TMP_SUFFIX):
            problems.append(Problem("temp_file", str(p.relative_to(root)),
                                    "leftover temporary file of an interrupted write (ignored by the reader)", seq))
    items = sorted((int(m.group(1)), p) for p in folder.iterdir() if (m := CHUNK_RE.match(p.name)))
    if not items:
        problems.append(Problem("missing_file", rel_folder, "no radar chunks", seq, fatal=True))
        return 0, []
    period = 1.0 / float(meta.get("radar", {}).get("frame_rate_hz", 50.0))
    ns = meta.get("radar", {}).get("n_samples", ADC_SHAPE[0])
    nk = meta.get("radar", {}).get("n_channels", ADC_SHAPE[1])
    chunk_len = int(meta.get("sequences", {}).get(seq, {}).get("radar_chunk_frames", 0)) or None
    expected_numbers = set(range(items[-1][0] + 1))
    for missing in sorted(expected_numbers - {i for i, _ in items}):
        problems.append(Problem("missing_file", f"{rel_folder}/chunk_{missing:06d}.npz",
                                "radar chunk missing from the numbered sequence", seq))
    frame0 = 0
    last_t = None
    all_t = []
    for num, f in items:
        rel = str(f.relative_to(root))
        guess = list(range(frame0, frame0 + chunk_len)) if chunk_len else None
        z = _load_checked(f, rel, seq, files.get(rel, {}).get("bytes"), problems, frames=guess)
        if z is None:
            frame0 += chunk_len or 0
            continue
        adc, t = z.get("adc"), z.get("t")
        if adc is None or t is None:
            problems.append(Problem("bad_shape", rel, "needs arrays 'adc' and 't'", seq))
            continue
        n = int(t.shape[0]) if t.ndim == 1 else 0
        frames = list(range(frame0, frame0 + n))
        if adc.dtype != np.int16:
            problems.append(Problem("bad_dtype", rel, f"adc dtype {adc.dtype}, expected int16", seq, radar_frames=frames))
        if adc.ndim != 4 or adc.shape[1:] != (ns, nk, 2):
            problems.append(Problem("bad_shape", rel, f"adc shape {adc.shape}, expected (F, {ns}, {nk}, 2)", seq,
                                    radar_frames=frames))
        if t.dtype != np.float64 or t.ndim != 1:
            problems.append(Problem("bad_dtype", rel, f"t must be float64 (F,), got {t.dtype} {t.shape}", seq,
                                    radar_frames=frames))
        elif adc.ndim >= 1 and adc.shape[0] != t.shape[0]:
            problems.append(Problem("bad_shape", rel, f"{adc.shape[0]} frames but {t.shape[0]} timestamps", seq,
                                    radar_frames=frames))
        if t.ndim == 1 and t.size:
            if not np.all(np.isfinite(t)):
                problems.append(Problem("bad_values", rel, "non-finite timestamps", seq, radar_frames=frames))
            tt = t if last_t is None else np.concatenate([[last_t], t])
            d = np.diff(tt)
            off = 0 if last_t is None else 1
            bad = np.flatnonzero(~(d > 0))
            if bad.size:
                problems.append(Problem("non_monotonic", rel,
                                        f"timestamps not strictly increasing at {bad.size} place(s), first at frame "
                                        f"{frame0 + bad[0] + 1 - off}", seq,
                                        radar_frames=[frame0 + int(b) + 1 - off for b in bad]))
            gaps = np.flatnonzero(d > 1.5 * period)
            if gaps.size:
                problems.append(Problem("radar_gap", rel, f"{gaps.size} gap(s) longer than 1.5 frame periods, "
                                        f"largest {d.max():.3f} s", seq,
                                        radar_frames=[frame0 + int(g) + 1 - off for g in gaps]))
            last_t = float(t[-1])
            all_t.append(t)
        chunk_len = n if chunk_len is None else chunk_len
        frame0 += n
    return frame0, all_t


def _check_lidar(root: Path, base: Path, seq: str, meta: dict, files: dict, problems: list) -> int:
    folder = base / LIDAR_DIR
    rel_folder = str(folder.relative_to(root))
    if not folder.is_dir():
        problems.append(Problem("missing_folder", rel_folder, "lidar folder is missing", seq, fatal=True))
        return 0
    for p in folder.iterdir():
        if p.name.endswith(TMP_SUFFIX):
            problems.append(Problem("temp_file", str(p.relative_to(root)),
                                    "leftover temporary file of an interrupted write (ignored by the reader)", seq))
    items = sorted((int(m.group(1)), p) for p in folder.iterdir() if (m := SWEEP_RE.match(p.name)))
    if not items:
        problems.append(Problem("missing_file", rel_folder, "no lidar sweeps", seq, fatal=True))
        return 0
    lid = meta.get("lidar", {})
    period = 1.0 / float(lid.get("rate_hz", 10.0))
    n_beams = int(lid.get("n_beams", 64))
    present = {i for i, _ in items}
    for missing in sorted(set(range(items[-1][0] + 1)) - present):
        problems.append(Problem("missing_file", f"{rel_folder}/sweep_{missing:06d}.npz",
                                "lidar sweep missing from the numbered sequence", seq, lidar_sweeps=[missing]))
    prev = None
    for num, f in items:
        rel = str(f.relative_to(root))
        z = _load_checked(f, rel, seq, files.get(rel, {}).get("bytes"), problems, sweeps=[num])
        if z is None:
            prev = None
            continue
        need = {"points": (np.float32, 2), "t": (np.float64, 1), "ring": (np.uint8, 1), "column": (np.int32, 1)}
        ok = True
        for k, (dt, nd) in need.items():
            a = z.get(k)
            if a is None:
                problems.append(Problem("bad_shape", rel, f"array '{k}' missing", seq, lidar_sweeps=[num]))
                ok = False
            elif a.dtype != dt or a.ndim != nd:
                problems.append(Problem("bad_dtype", rel, f"'{k}' is {a.dtype} {a.shape}, expected {np.dtype(dt)} {nd}-D",
                                        seq, lidar_sweeps=[num]))
                ok = False
        if "t_start" not in z:
            problems.append(Problem("bad_shape", rel, "scalar 't_start' missing", seq, lidar_sweeps=[num]))
            ok = False
        if not ok:
            prev = None
            continue
        pts, t = z["points"], z["t"]
        if pts.shape[1:] != (4,) or not (t.shape[0] == pts.shape[0] == z["ring"].shape[0] == z["column"].shape[0]):
            problems.append(Problem("bad_shape", rel, f"points {pts.shape}, t {t.shape}, ring {z['ring'].shape}, "
                                    f"column {z['column'].shape} are inconsistent", seq, lidar_sweeps=[num]))
            prev = None
            continue
        if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(t))):
            problems.append(Problem("bad_values", rel, "non-finite points or times", seq, lidar_sweeps=[num]))
        if z["ring"].size and int(z["ring"].max()) >= n_beams:
            problems.append(Problem("bad_values", rel, f"ring index >= {n_beams}", seq, lidar_sweeps=[num]))
        if t.size > 1 and np.any(np.diff(t) < 0):
            problems.append(Problem("non_monotonic", rel, "point times decrease within the sweep", seq,
                                    lidar_sweeps=[num]))
        ts = float(z["t_start"])
        if t.size and (t.min() < ts - 1e-6 or t.max() > ts + 1.5 * period):
            problems.append(Problem("bad_values", rel, "point times outside the sweep's time span", seq,
                                    lidar_sweeps=[num]))
        if prev is not None:
            pn, pt = prev
            dt_ = ts - pt
            if not dt_ > 0:
                problems.append(Problem("non_monotonic", rel, f"sweep starts at {ts:.6f}, not after sweep {pn} "
                                        f"({pt:.6f})", seq, lidar_sweeps=[num]))
            elif dt_ > 1.5 * period * (num - pn):
                problems.append(Problem("lidar_gap", rel, f"{dt_:.3f} s since sweep {pn} "
                                        f"(expected {period * (num - pn):.3f} s)", seq, lidar_sweeps=[num]))
        if prev is not None and num - prev[0] > 1:
            problems.append(Problem("lidar_gap", rel, f"sweeps {prev[0] + 1}..{num - 1} are missing", seq,
                                    lidar_sweeps=list(range(prev[0] + 1, num))))
        prev = (num, ts)
    return len(items)


def validate_drive(path: str | Path) -> list[Problem]:
    """Every problem of a drive folder, checked against the documented format. Reads every
    file once (checking zip CRCs), builds nothing, never raises for bad data."""
    root = Path(path)
    problems: list[Problem] = []
    if not root.is_dir():
        return [Problem("missing_folder", str(root), "drive folder does not exist", fatal=True)]
    meta: dict = {}
    j = root / DRIVE_JSON
    if (root / (DRIVE_JSON + TMP_SUFFIX)).exists():
        problems.append(Problem("temp_file", DRIVE_JSON + TMP_SUFFIX, "leftover temporary metadata file"))
    if not j.is_file():
        problems.append(Problem("missing_metadata", DRIVE_JSON, "missing: the recording is incomplete "
                                "(drive.json is written last)", fatal=True))
    else:
        try:
            meta = json.loads(j.read_text())
            if not isinstance(meta, dict):
                raise ValueError("top level is not an object")
        except (OSError, ValueError) as exc:
            problems.append(Problem("bad_metadata", DRIVE_JSON, f"not valid JSON ({exc})", fatal=True))
            meta = {}
        if meta:
            if meta.get("format") != FORMAT_NAME:
                problems.append(Problem("bad_metadata", DRIVE_JSON, f"format is {meta.get('format')!r}, "
                                        f"expected {FORMAT_NAME!r}", fatal=True))
            for key in ("radar", "lidar", "mounts", "sequences"):
                if key not in meta:
                    problems.append(Problem("bad_metadata", DRIVE_JSON, f"key '{key}' missing"))
            adc = meta.get("radar", {}).get("adc", {})
            if "volts_per_lsb" not in adc:
                problems.append(Problem("bad_metadata", DRIVE_JSON, "radar.adc.volts_per_lsb missing"))
    files = meta.get("files", {}) if isinstance(meta.get("files", {}), dict) else {}
    for rel in files:
        if not (root / rel).is_file():
            seq = "calibration" if rel.startswith(SEQUENCES["calibration"] + "/") else "drive"
            m = SWEEP_RE.match(Path(rel).name)
            problems.append(Problem("missing_file", rel, "listed in drive.json but missing", seq,
                                    lidar_sweeps=[int(m.group(1))] if m else None))
    for seq, sub in SEQUENCES.items():
        base = root / sub if sub else root
        if sub and not base.is_dir():
            problems.append(Problem("missing_folder", sub, "calibration sequence is missing", seq, fatal=True))
            continue
        n_frames, _ = _check_radar(root, base, seq, meta, files, problems)
        n_sweeps = _check_lidar(root, base, seq, meta, files, problems)
        want = meta.get("sequences", {}).get(seq, {})
        if want:
            if "radar_frames" in want and n_frames != int(want["radar_frames"]):
                problems.append(Problem("count_mismatch", sub or ".", f"{n_frames} radar frames on disk, "
                                        f"drive.json says {want['radar_frames']}", seq))
            if "lidar_sweeps" in want and n_sweeps != int(want["lidar_sweeps"]):
                problems.append(Problem("count_mismatch", sub or ".", f"{n_sweeps} lidar sweeps on disk, "
                                        f"drive.json says {want['lidar_sweeps']}", seq))
    # Missing files are reported once: drop duplicates (listed-in-manifest and numbering gap).
    seen, out = set(), []
    for p in problems:
        key = (p.code, p.path)
        if key in seen:
            continue
        seen.add(key)
        out.append(p)
    return out


__all__ = ["open_drive", "validate_drive", "Drive", "Recording", "LidarSweep", "LidarSweeps",
           "Problem", "DriveWriter", "write_npz", "write_json", "atomic_replace", "FORMAT_NAME",
           "FORMAT_VERSION"]

"""The drive validator (docs/drive-format.md): every problem of a drive folder, as data.

It reads every file once (checking zip CRCs), builds nothing and never raises for bad data, so
`radarlabel validate` and the build can list what is wrong and what is still usable.
"""
from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from radar.profile import ProfileError, RadarProfile
from store.drive_layout import (
    CHUNK_RE,
    DRIVE_JSON,
    FORMAT_NAME,
    FORMAT_VERSION,
    LIDAR_DIR,
    NO_CALIBRATION,
    PARTS,
    RADAR_DIR,
    SEQUENCES,
    SWEEP_RE,
    TMP_SUFFIX,
    V1_ADC_SHAPE,
)
from store.messages import exception_line
from store.radar_chunks import drive_version, frame_shape, radar_profile_of, v1_to_v2

__all__ = ["Problem", "validate_drive", "drive_parts"]



@dataclass
class Problem:
    """One thing wrong with a drive folder.

    code: missing_metadata, bad_metadata, missing_part, missing_folder, missing_file, temp_file, corrupt_file,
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
                  frames: list[int] | None = None, sweeps: list[int] | None = None) -> dict | None:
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
                                f"cannot be read ({exception_line(exc)}{extra})", seq,
                                radar_frames=frames, lidar_sweeps=sweeps))
        return None
    if expected_bytes is not None and size != expected_bytes:
        problems.append(Problem("corrupt_file", rel, f"{size} bytes, drive.json says {expected_bytes} "
                                "(changed after recording)", seq, radar_frames=frames, lidar_sweeps=sweeps))
    return arrays


def _numbered_items(root: Path, folder: Path, pattern: re.Pattern, seq: str, what: str,
                    problems: list[Problem]) -> list[tuple[int, Path]]:
    """The numbered files of a sequence's radar or lidar folder, in order; a missing folder or
    an empty one is a fatal problem, leftover temporary files are reported."""
    rel_folder = str(folder.relative_to(root))
    if not folder.is_dir():
        problems.append(Problem("missing_folder", rel_folder, f"{what} folder is missing", seq, fatal=True))
        return []
    for p in folder.iterdir():
        if p.name.endswith(TMP_SUFFIX):
            problems.append(Problem("temp_file", str(p.relative_to(root)),
                                    "leftover temporary file of an interrupted write (ignored by the reader)", seq))
    items = sorted((int(m.group(1)), p) for p in folder.iterdir() if (m := pattern.match(p.name)))
    if not items:
        noun = "chunks" if what == "radar" else "sweeps"
        problems.append(Problem("missing_file", rel_folder, f"no {what} {noun}", seq, fatal=True))
    return items


def _check_radar(root: Path, base: Path, seq: str, meta: dict, files: dict, problems: list,
                 profile: RadarProfile | None) -> tuple[int, list]:
    folder = base / RADAR_DIR
    rel_folder = str(folder.relative_to(root))
    items = _numbered_items(root, folder, CHUNK_RE, seq, "radar", problems)
    if not items:
        return 0, []
    period = profile.frame_period_s if profile is not None else 0.02
    version = drive_version(meta)
    want_shape = frame_shape(profile) if profile is not None else None
    chunk_len = int(meta.get("sequences", {}).get(seq, {}).get("radar_chunk_frames", 0)) or None
    expected_numbers = set(range(items[-1][0] + 1))
    for missing in sorted(expected_numbers - {i for i, _ in items}):
        problems.append(Problem("missing_file", f"{rel_folder}/chunk_{missing:06d}.npz",
                                "radar chunk missing from the numbered sequence", seq))
    frame0 = 0
    last_t = None
    all_t = []
    for _num, f in items:
        rel = str(f.relative_to(root))
        guess = list(range(frame0, frame0 + chunk_len)) if chunk_len else None
        z = _load_checked(f, rel, seq, files.get(rel, {}).get("bytes"), problems, frames=guess)
        if z is None:
            frame0 += chunk_len or 0
            continue
        adc, t = z.get("adc"), z.get("t")
        if adc is not None and version < 2 and adc.ndim == 4 and adc.shape[1:] == V1_ADC_SHAPE:
            adc = v1_to_v2(adc)
        if adc is None or t is None:
            problems.append(Problem("bad_shape", rel, "needs arrays 'adc' and 't'", seq))
            continue
        n = int(t.shape[0]) if t.ndim == 1 else 0
        frames = list(range(frame0, frame0 + n))
        if adc.dtype != np.int16:
            problems.append(Problem("bad_dtype", rel, f"adc dtype {adc.dtype}, expected int16", seq,
                                    radar_frames=frames))
        if want_shape is not None and (adc.ndim != 6 or adc.shape[1:] != want_shape):
            problems.append(Problem("bad_shape", rel, f"adc shape {adc.shape}, the radar profile wants "
                                    f"(F, {', '.join(map(str, want_shape))}) (loops, slots, rx, samples, I/Q)", seq,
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
    items = _numbered_items(root, folder, SWEEP_RE, seq, "lidar", problems)
    if not items:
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
                problems.append(Problem("bad_dtype", rel,
                                        f"'{k}' is {a.dtype} {a.shape}, expected {np.dtype(dt)} {nd}-D",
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


def drive_parts(meta: dict) -> set[str]:
    """The parts drive.json lists (a version 1 drive had them all, as the simulator wrote it)."""
    if drive_version(meta) < 2:
        return {"radar", "lidar", "rig"} | ({"truth"} if meta.get("source", {}).get("kind") == "sim" else set())
    parts = meta.get("parts", {})
    return set(parts) if isinstance(parts, dict) else set()


def _check_parts(meta: dict) -> list[Problem]:
    """A drive builds only with radar, LiDAR and rig: name each one missing and its importer."""
    out = []
    how = {"radar": "radarlabel import radar-dca1000", "lidar": "radarlabel import lidar-bag or lidar-files",
           "rig": "radarlabel import rig"}
    present = drive_parts(meta)
    for part in PARTS:
        if part not in present:
            out.append(Problem("missing_part", DRIVE_JSON, f"the drive has no {part} part yet (add it with "
                               f"`{how[part]}`)", fatal=True))
    if "radar" in present:
        adc = meta.get("radar", {}).get("adc", {})
        if "volts_per_lsb" not in adc:
            out.append(Problem("bad_metadata", DRIVE_JSON, "radar.adc.volts_per_lsb missing"))
    if "rig" in present and "mounts" not in meta:
        out.append(Problem("bad_metadata", DRIVE_JSON, "key 'mounts' missing (the rig part's nominal mounts)"))
    if "sequences" not in meta:
        out.append(Problem("bad_metadata", DRIVE_JSON, "key 'sequences' missing"))
    return out


def _profile(meta: dict, problems: list[Problem]) -> RadarProfile | None:
    if not meta or "radar" not in drive_parts(meta):
        return None
    try:
        return radar_profile_of(meta)
    except ProfileError as exc:
        problems.append(Problem("bad_metadata", DRIVE_JSON, f"radar.profile: {exc}", fatal=True))
        return None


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
    for left in sorted(root.iterdir()):   # store.drive_parts' staging folders (.PART.importing.tmp)
        if left.is_dir() and left.name.endswith(TMP_SUFFIX):
            problems.append(Problem("temp_file", left.name, "leftover folder of an interrupted import (ignored by "
                                    "the reader; the next import of that part removes it)"))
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
            if drive_version(meta) > FORMAT_VERSION:
                problems.append(Problem("bad_metadata", DRIVE_JSON, f"format version {meta.get('version')} is newer "
                                        f"than this reader ({FORMAT_VERSION})", fatal=True))
            problems.extend(_check_parts(meta))
    files = meta.get("files", {}) if isinstance(meta.get("files", {}), dict) else {}
    for rel in files:
        if not (root / rel).is_file():
            seq = "calibration" if rel.startswith(SEQUENCES["calibration"] + "/") else "drive"
            m = SWEEP_RE.match(Path(rel).name)
            problems.append(Problem("missing_file", rel, "listed in drive.json but missing", seq,
                                    lidar_sweeps=[int(m.group(1))] if m else None))
    profile = _profile(meta, problems)
    present = drive_parts(meta) if meta else set(PARTS)
    for seq, sub in SEQUENCES.items():
        base = root / sub if sub else root
        if seq == "calibration" and meta.get("calibration") == NO_CALIBRATION:
            continue   # a real drive without a calibration sequence: the build uses the nominal mounts
        if sub and not base.is_dir():
            problems.append(Problem("missing_folder", sub, "calibration sequence is missing", seq, fatal=True))
            continue
        n_frames = _check_radar(root, base, seq, meta, files, problems, profile)[0] if "radar" in present else 0
        n_sweeps = _check_lidar(root, base, seq, meta, files, problems) if "lidar" in present else 0
        want = meta.get("sequences", {}).get(seq, {})
        if want:
            if "radar_frames" in want and n_frames != int(want["radar_frames"]):
                problems.append(Problem("count_mismatch", sub or ".", f"{n_frames} radar frames on disk, "
                                        f"drive.json says {want['radar_frames']}", seq))
            if "lidar_sweeps" in want and n_sweeps != int(want["lidar_sweeps"]):
                problems.append(Problem("count_mismatch", sub or ".", f"{n_sweeps} lidar sweeps on disk, "
                                        f"drive.json says {want['lidar_sweeps']}", seq))
    # Missing files are reported once: drop duplicates (listed-in-manifest and numbering gap).
    # Each missing part is its own problem (they all point at drive.json).
    seen, out = set(), []
    for p in problems:
        once = (p.code, p.path, p.message if p.code == "missing_part" else "")
        if once in seen:
            continue
        seen.add(once)
        out.append(p)
    return out

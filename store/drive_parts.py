"""How a drive is assembled from parts (docs/drive-format.md, "Assembling a drive from parts").

A real drive is imported one part at a time (`radarlabel import radar-dca1000 | lidar-bag |
lidar-files | rig`). Each import:

1. writes its part into a staging folder inside the drive folder, `.PART.importing.tmp/PART/`,
   every file complete (store.drive_writer's atomic writers, through a DriveWriter rooted at the
   staging folder, so the manifest and the counts are the writer's own);
2. moves the part into place: an existing part (only with overwrite=True) is first moved to
   `.PART.replaced.tmp`, the new one renamed to `PART/`;
3. rewrites drive.json atomically (write_json, fsynced) with the part listed in `parts`, its
   counts and time range in `sequences.drive`, its files in the `files` manifest and its
   metadata section; the rig part has no files, only metadata;
4. deletes the replaced part.

A refused or killed import therefore leaves drive.json as it was (absent for a new folder). The
staging names end in `.tmp`: the reader never looks at them, the validator reports a leftover one
as `temp_file`, and the next import of that part deletes it. Nothing in drive.json depends on the
time or the place of the import, so importing the same files again gives byte-identical files.

The importers read the vendors' files with store.dca1000 / ti_config, store.rosbag_lidar,
store.lidar_files and store.rig_file, and never hold a whole capture in memory: radar frames are
decoded chunk by chunk from the .bin files, LiDAR sweeps are written as they come.
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from radar.profile import ProfileError, RadarProfile
from store.dca1000 import CaptureStream, capture_frames, decode_frames
from store.drive_layout import (
    ADC_LAYOUT,
    DRIVE_JSON,
    FORMAT_NAME,
    FORMAT_VERSION,
    LIDAR_DIR,
    NO_CALIBRATION,
    PARTS,
    RADAR_DIR,
    TMP_SUFFIX,
)
from store.drive_validate import drive_parts
from store.drive_writer import DriveWriter, check_radar_chunk, write_json
from store.lidar_files import cloud_files, read_cloud, read_timestamps
from store.lidar_import import ImportedSweep, lidar_meta, normalise_sweep
from store.radar_chunks import drive_version, frame_shape
from store.rig_file import read_rig, rig_mounts
from store.rosbag_lidar import BagError, bag_clouds
from store.ti_config import ConfigError, read_config

__all__ = ["PartError", "PartImport", "staging_name", "replaced_name", "import_radar_dca1000",
           "import_lidar_bag", "import_lidar_files", "import_rig", "chunk_frames_for", "radar_summary",
           "RadarImport", "LidarImport"]

Progress = Callable[[int, int], None]   # (done, total) in the importer's own unit
_FOLDERS = {"radar": RADAR_DIR, "lidar": LIDAR_DIR, "rig": None}


class PartError(ValueError):
    """An import that is refused before anything is written (the message names the drive)."""


def staging_name(part: str) -> str:
    """The staging folder of an import of `part`, inside the drive folder (ends in .tmp)."""
    return f".{part}.importing{TMP_SUFFIX}"


def replaced_name(part: str) -> str:
    """Where an overwritten part waits while the new one moves in (ends in .tmp)."""
    return f".{part}.replaced{TMP_SUFFIX}"


def _current_meta(drive: Path) -> dict | None:
    """drive.json of the folder, checked to be one an import may add to; None when absent."""
    j = drive / DRIVE_JSON
    if not j.is_file():
        return None
    try:
        meta = json.loads(j.read_text())
    except (OSError, ValueError) as exc:
        raise PartError(f"{j}: not valid JSON ({exc}); fix or remove it before importing") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise PartError(f"{j} is not a {FORMAT_NAME} file; import into an empty folder or a drive folder")
    if drive_version(meta) != FORMAT_VERSION:
        raise PartError(f"{j} is format version {meta.get('version', 1)}; imports add parts to version "
                        f"{FORMAT_VERSION} drives only")
    return meta


def _new_meta() -> dict:
    """drive.json of a drive that is being imported and has no part yet."""
    return {"format": FORMAT_NAME, "version": FORMAT_VERSION, "calibration": NO_CALIBRATION,
            "source": {"kind": "import"}, "parts": {},
            "clocks": {"radar": "seconds, the radar's clock (from the import's start time)",
                       "lidar": "seconds, the LiDAR's own clock (the message or file stamps): an unknown offset "
                                "to the radar clock, found by `radarlabel build`'s clock sync"},
            "sequences": {"drive": {"radar_frames": 0, "radar_chunks": 0, "radar_chunk_frames": 0,
                                    "lidar_sweeps": 0, "radar_time": [None, None], "lidar_time": [None, None],
                                    "path": "."}},
            "files": {}}


class PartImport:
    """One import of one part into a drive folder (module docstring). Write the part's files with
    `writer` (a DriveWriter rooted at the staging folder, sequence "drive"), then `commit(...)`;
    leaving the `with` block without committing deletes the staging folder."""

    def __init__(self, drive: str | Path, part: str, overwrite: bool = False):
        if part not in PARTS:
            raise ValueError(f"unknown drive part {part!r} (parts: {', '.join(PARTS)})")
        self.drive = Path(drive)
        self.part = part
        if self.drive.exists() and not self.drive.is_dir():
            raise PartError(f"{self.drive} exists and is not a folder")
        self.meta = _current_meta(self.drive) if self.drive.is_dir() else None
        folder = _FOLDERS[part]
        self.replaces = part in (drive_parts(self.meta) if self.meta else set()) \
            or (folder is not None and (self.drive / folder).exists())
        if self.replaces and not overwrite:
            raise PartError(f"{self.drive} already has a {part} part; pass --overwrite to replace it")
        self.staging = self.drive / staging_name(part)
        self.writer: DriveWriter | None = None

    def __enter__(self) -> PartImport:
        self.drive.mkdir(parents=True, exist_ok=True)
        self._recover()
        if _FOLDERS[self.part] is not None:
            self.writer = DriveWriter(self.staging)
        return self

    def __exit__(self, *exc: object) -> None:
        shutil.rmtree(self.staging, ignore_errors=True)

    def _recover(self) -> None:
        """Clean up after an import of this part that was killed: its staging folder is deleted;
        a replaced part is moved back if the new one never arrived, deleted otherwise."""
        shutil.rmtree(self.staging, ignore_errors=True)
        old = self.drive / replaced_name(self.part)
        folder = _FOLDERS[self.part]
        if old.exists() and folder is not None and not (self.drive / folder).exists():
            os.replace(old, self.drive / folder)
        shutil.rmtree(old, ignore_errors=True)

    def commit(self, section: dict[str, Any], source: str, top: dict[str, Any] | None = None) -> dict:
        """Move the part into place and rewrite drive.json: `section` becomes drive.json[part]
        (for the rig part: `top` only), `top` sets other top-level keys. Returns the new drive.json."""
        meta = json.loads(json.dumps(self.meta)) if self.meta else _new_meta()
        folder = _FOLDERS[self.part]
        if folder is not None:
            assert self.writer is not None
            self._move_in(folder)
            meta["files"] = {k: v for k, v in meta.get("files", {}).items() if not k.startswith(folder + "/")}
            meta["files"].update({k: {"bytes": v} for k, v in self.writer.files.items()})
            meta["files"] = dict(sorted(meta["files"].items()))
            meta.setdefault("sequences", _new_meta()["sequences"]).setdefault("drive", {})
            meta["sequences"]["drive"].update(self._sequence())
            meta[self.part] = section
        meta.update(top or {})
        meta.setdefault("parts", {})[self.part] = {"source": source}
        try:
            write_json(self.drive / DRIVE_JSON, meta, fsync=True)
        except BaseException:
            if folder is not None:       # drive.json is unchanged: put the parts back as it lists them
                self._move_out(folder)
            raise
        shutil.rmtree(self.drive / replaced_name(self.part), ignore_errors=True)
        self.meta = meta
        return meta

    def _move_in(self, folder: str) -> None:
        new = self.staging / folder
        new.mkdir(exist_ok=True)
        final, old = self.drive / folder, self.drive / replaced_name(self.part)
        if final.exists():
            os.replace(final, old)
        os.replace(new, final)

    def _move_out(self, folder: str) -> None:
        final, old = self.drive / folder, self.drive / replaced_name(self.part)
        os.replace(final, self.staging / folder)
        if old.exists():
            os.replace(old, final)

    def _sequence(self) -> dict[str, Any]:
        assert self.writer is not None
        c = self.writer.counts["drive"]
        if self.part == "radar":
            return {"radar_frames": c["radar_frames"], "radar_chunks": c["radar_chunks"],
                    "radar_chunk_frames": c.get("radar_chunk_frames", 0), "radar_time": c["radar_t"]}
        return {"lidar_sweeps": c["lidar_sweeps"], "lidar_time": c["lidar_t"]}


# ----------------------------------------------------------------------------------- radar

def chunk_frames_for(frame_period_s: float) -> int:
    """Frames per radar chunk: about one second of frames (50 at the paper radar's 50 Hz)."""
    return max(1, int(round(1.0 / frame_period_s)))


@dataclass
class RadarImport:
    """What `import_radar_dca1000` did (the command prints it)."""

    meta: dict
    frames: int
    chunks: int
    chunk_frames: int
    overwrote: bool
    warnings: list[str] = field(default_factory=list)


def import_radar_dca1000(drive: str | Path, bins: Sequence[str | Path], config: str | Path, board: str | Path,
                         start_time: float, lanes: int = 2, overwrite: bool = False,
                         progress: Progress | None = None) -> RadarImport:
    """A DCA1000 raw capture (one or more .bin files, in order) as the drive's radar part: the
    chunks hold every chirp, (F, loops, slots, rx, samples, 2), frame k at start_time + k x the
    frame period (radar clock). Raises ValueError naming the file for any bad input."""
    paths = [Path(b) for b in bins]
    cap = read_config(config)
    cap.check_decodable()
    try:
        profile = cap.profile(board)
    except ProfileError as exc:
        raise ConfigError(f"--board {board}: {exc}") from None
    if tuple(profile.tx_order) != tuple(cap.chirp_tx):   # the DCA1000's chirps of a loop are the slots
        raise ConfigError(f"{cap.source}: the profile's TX order {profile.tx_order} is not the chirps' {cap.chirp_tx}")
    if not np.isfinite(start_time):
        raise ValueError(f"--start-time must be a finite number of seconds, got {start_time}")
    job = PartImport(drive, "radar", overwrite)
    stream = CaptureStream(paths)
    where = ", ".join(str(p) for p in paths)
    n_frames = capture_frames(stream.n_words, cap, where)
    per_chunk = chunk_frames_for(cap.frame_period_s)
    per_frame = cap.words_per_frame
    with job:
        assert job.writer is not None
        for i, f0 in enumerate(range(0, n_frames, per_chunk)):
            k = min(per_chunk, n_frames - f0)
            counts = decode_frames(stream.take(f0 * per_frame, k * per_frame), cap, lanes)
            t = start_time + (f0 + np.arange(k)) * cap.frame_period_s
            counts, t = check_radar_chunk(counts, t, profile)
            job.writer.write_radar_chunk("drive", i, counts, t)
            if progress is not None:
                progress(f0 + k, n_frames)
        section = {"profile": profile.as_dict(), "clock": "radar",
                   "adc": {"dtype": "int16", "layout": ADC_LAYOUT, "volts_per_lsb": 1.0,
                           "volts_note": "1.0: the codes themselves; a DCA1000 capture does not record the "
                                         "ADC's volts per code, and the images are scale-free"},
                   "source": {"files": [{"name": p.name, "bytes": p.stat().st_size} for p in paths],
                              "config": Path(config).name, "board": str(board) if not Path(board).suffix
                              else Path(board).name, "lanes": int(lanes), "start_time_s": float(start_time)}}
        meta = job.commit(section, "radar-dca1000")
    warnings = _rig_mismatch(meta, board=str(board))
    return RadarImport(meta, n_frames, -(-n_frames // per_chunk), per_chunk, job.replaces, warnings)


# ----------------------------------------------------------------------------------- lidar

@dataclass
class LidarImport:
    """What a LiDAR import did (the command prints it)."""

    meta: dict
    sweeps: int = 0
    points: int = 0
    time_fields: dict[str, int] = field(default_factory=dict)
    dropped_nan: int = 0
    dropped_zero: int = 0
    period_s: float = 0.1
    overwrote: bool = False
    warnings: list[str] = field(default_factory=list)

    @property
    def time_field(self) -> str:
        """The per-point time field ('azimuth' when derived from it; 'a+b' when sweeps differ)."""
        return "+".join(sorted(self.time_fields)) or "none"


def _summary(s: ImportedSweep) -> ImportedSweep:
    """What lidar_meta reads of a sweep that is not the middle one: its ring count and column
    estimate (so a long recording is not held in memory)."""
    return ImportedSweep(s.points[:0], s.t[:0], s.ring[s.ring.argmax():][:1], s.column[:0], s.t_start,
                         s.time_field, stats=dict(s.stats))


def _write_sweeps(job: PartImport, clouds: Iterable[tuple[np.ndarray, float, str]], period: float, n: int | None,
                  rep: LidarImport, progress: Progress | None) -> list[ImportedSweep]:
    """Normalise and write every (cloud, stamp, where) as a sweep; stamps must increase."""
    assert job.writer is not None
    kept: list[ImportedSweep] = []
    last: tuple[float, str] | None = None
    for j, (cloud, stamp, where) in enumerate(clouds):
        if last is not None and not stamp > last[0]:
            raise ValueError(f"{where}: stamp {stamp:.6f} s is not after the previous cloud's {last[0]:.6f} s "
                             "(stamps must increase)")
        last = (stamp, where)
        sw = normalise_sweep(cloud, stamp, period, where)
        job.writer.write_lidar_sweep("drive", j, sw.points, sw.t, sw.ring, sw.column, sw.t_start)
        rep.sweeps += 1
        rep.points += len(sw.points)
        rep.dropped_nan += sw.dropped_nan
        rep.dropped_zero += sw.dropped_zero
        rep.time_fields[sw.time_field] = rep.time_fields.get(sw.time_field, 0) + 1
        kept.append(_summary(sw))
        if progress is not None:
            progress(j + 1, n or 0)
    if not kept:
        raise ValueError("no clouds to import")
    mid = len(kept) // 2
    with np.load(job.staging / LIDAR_DIR / f"sweep_{mid:06d}.npz", allow_pickle=False) as z:
        kept[mid] = ImportedSweep(z["points"], z["t"], z["ring"], z["column"], float(z["t_start"]),
                                  kept[mid].time_field, stats=kept[mid].stats)
    return kept


def _commit_lidar(job: PartImport, kept: list[ImportedSweep], rep: LidarImport, model: str | None,
                  source: dict[str, Any], how: str) -> LidarImport:
    # --model's name, or "unknown": never the rig file's, so the result does not depend on the order
    # of the imports (the rig file's model is drive.json's rig.lidar.model).
    section = lidar_meta(kept, model or "unknown", rep.period_s)
    section["source"] = {**source, "time_field": rep.time_field, "dropped_nan": rep.dropped_nan,
                         "dropped_zero": rep.dropped_zero}
    rep.meta = job.commit(section, how)
    rep.overwrote = job.replaces
    if "azimuth" in rep.time_fields:
        rep.warnings.append(f"{rep.time_fields['azimuth']} sweep(s) carry no per-point time: it was derived from "
                            f"the azimuth over one sweep period ({rep.period_s:.4f} s)")
    rep.warnings += _rig_mismatch(rep.meta, model=section["model"])
    return rep


def _period(stamps: Sequence[float], rate_hz: float | None, rep: LidarImport) -> float:
    if rate_hz is not None:
        if not (np.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"--rate-hz must be a positive number, got {rate_hz}")
        return 1.0 / rate_hz
    d = np.diff(np.asarray(stamps, dtype=np.float64))
    d = d[d > 0]
    if not d.size:
        rep.warnings.append("one cloud only: the sweep period is taken as 0.1 s (10 Hz); pass --rate-hz")
        return 0.1
    return float(np.median(d))


def import_lidar_bag(drive: str | Path, bag: str | Path, topic: str, model: str | None = None,
                     rate_hz: float | None = None, overwrite: bool = False,
                     progress: Progress | None = None) -> LidarImport:
    """The PointCloud2 messages of `topic` in a ROS 1 / ROS 2 (sqlite3, MCAP) bag as the drive's
    LiDAR part, one sweep per message on the LiDAR clock (header stamps). The sweep period is
    --rate-hz's, or the median interval of the first stamps."""
    job = PartImport(drive, "lidar", overwrite)
    rep = LidarImport(meta={})
    clouds = bag_clouds(bag, topic)
    head = []
    for c in clouds:            # the first stamps give the sweep period before anything is written
        head.append(c)
        if len(head) > 10:
            break
    if not head:
        raise BagError(f"{bag}: topic {topic!r} has no messages")
    rep.period_s = _period([c.stamp for c in head], rate_hz, rep)

    def every() -> Iterator[tuple[np.ndarray, float, str]]:
        for j, c in enumerate(_chain(head, clouds)):
            yield c.points, c.stamp, f"{bag} {topic} message {j}"

    with job:
        kept = _write_sweeps(job, every(), rep.period_s, None, rep, progress)
        return _commit_lidar(job, kept, rep, model, {"bag": Path(bag).name, "topic": topic}, "lidar-bag")


def _chain(head: list, rest: Iterator) -> Iterator:
    yield from head
    yield from rest


def import_lidar_files(drive: str | Path, folder: str | Path, fmt: str, timestamps: str | Path,
                       model: str | None = None, overwrite: bool = False,
                       progress: Progress | None = None) -> LidarImport:
    """A folder of PCD or KITTI .bin clouds (name order) with one timestamp per file as the drive's
    LiDAR part; KITTI clouds get their per-point time from the azimuth."""
    job = PartImport(drive, "lidar", overwrite)
    files = cloud_files(folder, fmt)
    stamps = read_timestamps(timestamps, len(files))
    rep = LidarImport(meta={})
    rep.period_s = _period(stamps.tolist(), None, rep)
    clouds = ((read_cloud(f, fmt), float(t), str(f)) for f, t in zip(files, stamps, strict=True))
    with job:
        kept = _write_sweeps(job, clouds, rep.period_s, len(files), rep, progress)
        return _commit_lidar(job, kept, rep, model, {"folder": Path(folder).name, "format": fmt,
                                                     "timestamps": Path(timestamps).name}, "lidar-files")


# ------------------------------------------------------------------------------------- rig

def import_rig(drive: str | Path, rig_file: str | Path, overwrite: bool = False) -> tuple[dict, list[str]]:
    """The rig file as the drive's rig part: `rig_id`, the nominal `mounts` and the `rig` section.
    Returns (drive.json, warnings)."""
    job = PartImport(drive, "rig", overwrite)
    rig = read_rig(rig_file)
    with job:
        meta = job.commit({}, "rig", top={"rig_id": rig["rig_id"], "rig": {**rig, "source": Path(rig_file).name},
                                          "mounts": {"note": "nominal (CAD) mounts in the ego frame, from the rig "
                                                     "file", **rig_mounts(rig)}})
    return meta, _rig_mismatch(meta)


def _rig_mismatch(meta: dict, board: str | None = None, model: str | None = None) -> list[str]:
    """Warnings where the rig file names another radar board or LiDAR model than the imports."""
    rig = meta.get("rig")
    if not isinstance(rig, dict):
        return []
    out = []
    board = board or meta.get("radar", {}).get("source", {}).get("board")
    model = model or meta.get("lidar", {}).get("model")
    if board and rig["radar"]["board"] != board and Path(board).stem != rig["radar"]["board"]:
        out.append(f"the rig file names radar board {rig['radar']['board']!r}, the radar was imported with {board!r}")
    if model and model != "unknown" and rig["lidar"]["model"] != model:
        out.append(f"the rig file names LiDAR model {rig['lidar']['model']!r}, the LiDAR part says {model!r}")
    return out


def radar_summary(meta: dict) -> dict[str, Any]:
    """The radar profile's derived numbers, for the import's report."""
    p = RadarProfile.from_dict(meta["radar"]["profile"])
    return {"profile": p.name, "frame_shape": list(frame_shape(p)), "range_resolution_m": p.range_resolution_m,
            "max_range_m": p.max_range_m, "n_azimuth": p.n_azimuth,
            "azimuth_resolution_deg": float(np.degrees(p.azimuth_resolution_rad)),
            "frame_period_s": p.frame_period_s}

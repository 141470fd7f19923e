"""`radarlabel export`: the verified labels on disk, as JSON lines or KITTI-style BEV label files
(formats in docs/export.md).

Only verified frames are written, each with its final labels (live boxes accepted, corrected or
added; db.queries.training_set(labels="verified")). Frames are streamed page by page, so the
export of a paper-size DB never holds more than one page in memory. Every file is written to a
temporary name in its folder and moved into place (os.replace), so a killed export leaves no
half-written label file under its final name.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from datetime import datetime
from pathlib import Path
from types import TracebackType
from typing import Any, Iterator

from sqlalchemy import and_, or_, select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from db import queries as q
from db.engine import describe, session_scope
from db.models import Annotator, Box, Drive, Frame, utcnow
from geometry.angles import wrap_half_pi
from geometry.boxes import box_corners
from radar.grid import BEVGrid
from store.atomic import atomic_replace

FORMATS = ("json", "kitti-bev")
EXPORT_VERSION = 1
KITTI_TYPE = "Car"
DEFAULT_Z_BOTTOM = -0.5   # radar frame: the ground under a radar mounted 0.5 m high (conventions)
DEFAULT_HEIGHT = 1.5


class _AtomicText:
    """A text file written to a temporary name and moved into place on close (a killed writer
    leaves no partial file under the final name; fsync=False skips the flush to disk for the
    many small per-frame files)."""

    def __init__(self, path: Path, fsync: bool = True) -> None:
        self.path, self.fsync = path, fsync
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, self.tmp = tempfile.mkstemp(prefix=".tmp-", dir=path.parent)
        self.f = os.fdopen(fd, "w", encoding="utf-8", newline="\n")

    def write(self, s: str) -> None:
        try:
            self.f.write(s)
        except OSError as exc:   # a full disk: name the file (write(2) errors name none)
            raise OSError(exc.errno, exc.strerror, str(self.path)) from None

    def close(self) -> None:
        with atomic_replace(self.tmp, self.path):   # on failure: no temporary file left, path named
            try:
                self.f.flush()
                if self.fsync:
                    os.fsync(self.f.fileno())
            finally:
                self.f.close()

    def __enter__(self) -> "_AtomicText":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        """Closing moves the file into place; an exception inside the block removes it instead."""
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def abort(self) -> None:
        with contextlib.suppress(OSError):   # closing flushes, which fails again on a full disk
            self.f.close()
        with contextlib.suppress(OSError):
            os.unlink(self.tmp)


def _iso(t: datetime | None) -> str | None:
    return t.isoformat() if t is not None else None


def _pages(engine: Engine, drive: str | None) -> Iterator[tuple[list[tuple[Frame, list[Box]]], dict, dict, dict]]:
    """(page of (frame, final boxes), drive names, annotator names, auto boxes the page's
    corrections replaced) per page of verified frames."""
    with session_scope(engine) as s:
        names = dict(s.execute(select(Drive.id, Drive.name)).all())
        people = dict(s.execute(select(Annotator.id, Annotator.name)).all())
        drive_id = None
        if drive is not None:
            drive_id = q.get_drive(s, drive).id
        page: list[tuple[Frame, list[Box]]] = []
        for frame, boxes in q.training_set(s, labels="verified", split=None, drive_id=drive_id, batch_size=500):
            page.append((frame, boxes))
            if len(page) >= 500:
                yield page, names, people, _originals(s, page)
                page = []
        if page:
            yield page, names, people, _originals(s, page)


def _originals(s: Session, page: list[tuple[Frame, list[Box]]]) -> dict[int, Box]:
    ids = [b.corrects_box_id for _, bs in page for b in bs if b.corrects_box_id is not None]
    out: dict[int, Box] = {}
    for st in range(0, len(ids), 900):
        for b in s.scalars(select(Box).where(Box.id.in_(ids[st:st + 900]))):
            out[b.id] = b
    return out


def _box_json(b: Box, originals: dict[int, Box]) -> dict[str, Any]:
    d: dict[str, Any] = {"id": b.id, "cx": b.cx, "cy": b.cy, "length": b.length, "width": b.width, "yaw": b.yaw,
                         "z": b.z, "height": b.height, "source": b.source, "review": b.review}
    orig = originals.get(b.corrects_box_id) if b.corrects_box_id is not None else None
    d["auto_box"] = ({"id": orig.id, "cx": orig.cx, "cy": orig.cy, "length": orig.length, "width": orig.width,
                      "yaw": orig.yaw, "score": orig.score, "auc": orig.auc} if orig is not None else None)
    if b.source == "auto":
        d["score"], d["auc"] = b.score, b.auc
    return d


def export_json(engine: Engine, out: str | os.PathLike, *, drive: str | None = None) -> dict[str, Any]:
    """OUT/labels.jsonl (one verified frame per line) and OUT/manifest.json."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n_frames = n_boxes = 0
    with _AtomicText(out / "labels.jsonl") as writer:
        for page, names, people, originals in _pages(engine, drive):
            for f, boxes in page:
                row = {"drive": names.get(f.drive_id), "frame_index": f.index, "frame_id": f.id,
                       "radar_t": f.radar_t, "scene": f.scene, "split": f.split,
                       "verified_by": people.get(f.verified_by_id), "verified_at": _iso(f.verified_at),
                       "img_music_path": f.img_music_path, "img_fft_path": f.img_fft_path,
                       "sweep_path": f.sweep_path,
                       "boxes": [_box_json(b, originals) for b in boxes]}
                writer.write(json.dumps(row, allow_nan=False) + "\n")
                n_frames += 1
                n_boxes += len(boxes)
    manifest = _manifest(engine, "json", n_frames, n_boxes)
    _write_json(out / "manifest.json", manifest)
    return manifest


def kitti_line(cx: float, cy: float, length: float, width: float, yaw: float, z: float | None,
               height: float | None, bev_box: tuple[float, float, float, float]) -> str:
    """One KITTI label line for a box in the radar frame (docs/export.md): KITTI's camera axes are
    x right = -y_radar, y down = -z_radar, z forward = x_radar; location is the bottom centre;
    rotation_y = -yaw - pi/2; bbox holds the box's axis-aligned extent in BEV pixels."""
    h = DEFAULT_HEIGHT if height is None else height
    zb = DEFAULT_Z_BOTTOM if z is None else z - 0.5 * h
    ry = math.remainder(-yaw - math.pi / 2, 2 * math.pi)
    x1, y1, x2, y2 = bev_box
    return (f"{KITTI_TYPE} 0.00 0 -10 {x1:.2f} {y1:.2f} {x2:.2f} {y2:.2f} {h:.6f} {width:.6f} {length:.6f} "
            f"{-cy:.6f} {-zb:.6f} {cx:.6f} {ry:.6f}")


def parse_kitti_line(line: str) -> dict[str, float]:
    """Back from a kitti_line to the radar-frame box (canonical: length >= width, yaw in
    [-pi/2, pi/2))."""
    p = line.split()
    if len(p) != 15:
        raise ValueError(f"a KITTI label line has 15 fields, got {len(p)}: {line!r}")
    h, w, length = (float(v) for v in p[8:11])
    xc, yc, zc, ry = (float(v) for v in p[11:15])
    return {"cx": zc, "cy": -xc, "length": length, "width": w, "yaw": float(wrap_half_pi(-ry - math.pi / 2)),
            "z": -yc + 0.5 * h, "height": h}


def _bev_pixels(cx: float, cy: float, length: float, width: float, yaw: float, res: float
                ) -> tuple[float, float, float, float]:
    grid = BEVGrid(res)
    c = box_corners([[cx, cy, length, width, yaw]])[0]
    r, col = grid.xy_to_rc(c[:, 0], c[:, 1])
    return (float(col.min()), float(r.min()), float(col.max()), float(r.max()))


def export_kitti_bev(engine: Engine, out: str | os.PathLike, *, drive: str | None = None,
                     resolution: float = 0.25) -> dict[str, Any]:
    """OUT/<drive>/label_bev/<frame_index:06d>.txt per verified frame, OUT/<drive>/frames.txt
    (index, frame id, radar time, scene) and OUT/manifest.json."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n_frames = n_boxes = 0
    lists: dict[str, _AtomicText] = {}
    try:
        for page, names, _people, _orig in _pages(engine, drive):
            for f, boxes in page:
                dname = _safe(names.get(f.drive_id) or str(f.drive_id))
                w = _AtomicText(out / dname / "label_bev" / f"{f.index:06d}.txt", fsync=False)
                try:
                    for b in boxes:
                        w.write(kitti_line(b.cx, b.cy, b.length, b.width, b.yaw, b.z, b.height,
                                           _bev_pixels(b.cx, b.cy, b.length, b.width, b.yaw, resolution)) + "\n")
                except BaseException:
                    w.abort()
                    raise
                w.close()
                if dname not in lists:
                    lists[dname] = _AtomicText(out / dname / "frames.txt")
                    lists[dname].write("# frame_index frame_id radar_t scene\n")
                lists[dname].write(f"{f.index:06d} {f.id} {f.radar_t:.6f} {f.scene or '-'}\n")
                n_frames += 1
                n_boxes += len(boxes)
    except BaseException:
        for w in lists.values():
            w.abort()
        raise
    for w in lists.values():
        w.close()
    manifest = _manifest(engine, "kitti-bev", n_frames, n_boxes)
    manifest["bev_resolution_m"] = resolution
    _write_json(out / "manifest.json", manifest)
    return manifest


def _safe(name: str) -> str:
    keep = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name)
    return keep.strip(".") or "drive"


def _manifest(engine: Engine, fmt: str, n_frames: int, n_boxes: int) -> dict[str, Any]:
    return {"format": fmt, "version": EXPORT_VERSION, "created": utcnow().isoformat(), "db": describe(engine),
            "frames": n_frames, "boxes": n_boxes,
            "frame": "radar (x boresight, y left, z up), metres, radians; box yaw in [-pi/2, pi/2), length >= width"}


def export_human_work(engine: Engine, out: str | os.PathLike, drive: str) -> dict[str, Any]:
    """OUT/<drive>-human-work.jsonl: every box of the drive that carries human work (human boxes,
    reviewed auto boxes, deleted ones included), verified frame or not, one frame per line.

    What `radarlabel drive remove --force --export DIR` writes before a drive with human labels
    goes; the verified-only exports above would miss work on frames still under review."""
    out = Path(out)
    n_frames = n_boxes = 0
    with _AtomicText(out / f"{_safe(drive)}-human-work.jsonl") as writer, session_scope(engine) as s:
        d = q.get_drive(s, drive)
        people: dict[int | None, str] = dict(s.execute(select(Annotator.id, Annotator.name)).all())
        rows = s.scalars(select(Box).join(Frame, Frame.id == Box.frame_id)
                         .where(Frame.drive_id == d.id,
                                or_(Box.source == "human", and_(Box.source == "auto", Box.review != "pending"),
                                    Box.updated_by_id.is_not(None)))
                         .order_by(Box.frame_id, Box.id))
        by_frame: dict[int, list[Box]] = {}
        for b in rows:
            by_frame.setdefault(b.frame_id, []).append(b)
        ids = list(by_frame)
        frames = {f.id: f for st in range(0, len(ids), 900)
                  for f in s.scalars(select(Frame).where(Frame.id.in_(ids[st:st + 900])))}
        originals = _originals(s, [(frames[fid], boxes) for fid, boxes in by_frame.items()])
        for fid, boxes in by_frame.items():
            f = frames[fid]
            row = {"drive": drive, "frame_index": f.index, "frame_id": f.id, "radar_t": f.radar_t,
                   "verification": f.verification, "scene": f.scene,
                   "boxes": [{**_box_json(b, originals), "deleted": b.deleted_at is not None,
                              "updated_by": people.get(b.updated_by_id)} for b in boxes]}
            writer.write(json.dumps(row, allow_nan=False) + "\n")
            n_frames += 1
            n_boxes += len(boxes)
    return {"path": str(writer.path), "frames": n_frames, "boxes": n_boxes}


def _write_json(path: Path, obj: dict) -> None:
    w = _AtomicText(path)
    w.write(json.dumps(obj, indent=2) + "\n")
    w.close()


def export_labels(engine: Engine, fmt: str, out: str | os.PathLike, **kw: Any) -> dict[str, Any]:
    if fmt == "json":
        return export_json(engine, out, **kw)
    if fmt == "kitti-bev":
        return export_kitti_bev(engine, out, **kw)
    raise ValueError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")

"""Training and prediction data: DB frames -> (input tensor, boxes), with augmentation.

Records. `collect_records` streams db.queries.training_set (labels verified | auto | both) for
one split and keeps, per frame, only what loading needs: the array path of the config's data
format (absolute), its sha256, the frame's radar time, its drive's recording and its label boxes
((N, 5), radar frame). Memory is O(frames x boxes) numbers, never images; arrays are read one
at a time in __getitem__. A frame whose drive holds test frames is refused here with an
AssertionError, whatever the caller asked: no frame of a test drive is ever trained on.

Loading. The stored file (the build's .npy, float16 or float32 dB, docs/data-folder.md; or a
store.radar_images .npz) is hashed and compared with the DB's sha256, its format (.npz) and shape are
checked against the config, and NaN / Inf raise ValueError naming the file.
Inputs are the stored dB values (max 0, floor -120) as float32 (1, H, W); the network's input
BatchNorm normalises them.

Augmentation (training only; seeded per (seed, epoch, frame), so a resumed run draws the same):
- intensity jitter: x' = a x + b + n, a ~ U(0.9, 1.1), b ~ U(-3, 3) dB, n ~ N(0, 1 dB) per pixel,
  then clipped to [-120, 0] dB;
- horizontal flip (p = 0.5): the image's columns are reversed and the boxes mirrored with
  geometry.boxes.mirror_boxes_y (y -> -y, yaw -> -yaw). On the BEV grid column c holds
  y = 40 - (c + 0.5) res, so column W-1-c holds -y exactly; on the polar grid column j holds
  azimuth -pi/2 + (j + 0.5) pi / N and column N-1-j holds its negative: both flips are y -> -y.
- DSP phase offset (paper Sec. 5.4, off by default, p = phase_prob): the frame's raw ADC is read
  from the drive (store.drive, frame found by its radar timestamp), multiplied by
      exp(j 2 pi db n / 1024)   (n = fast-time sample: the range FFT peak moves by db bins,
                                 i.e. 0.15 db metres; db ~ U(-range_shift_bins, +range_shift_bins))
      exp(j pi k du)            (k = channel: sin(azimuth) moves by du ~ U(-max_du, +max_du))
  and the format is recomputed with radar.formats.compute_format. Box centres move with the
  signal: range + 0.15 db, azimuth asin(sin(az) + du), yaw rotated by the azimuth change; sizes
  are kept (the exact map stretches cross-range by (r + dr) / r and cos(az)/cos(az'), under 10 %
  for the default +-1 m / 0.05 beyond 10 m). Boxes pushed past |sin(az)| = 1 are dropped.
  Cost: one chunk read (6.4 MB, cached per worker) plus the DSP (about 13 ms for img-music on
  one core) per augmented sample, against about 1 ms to read a stored image. The recomputation
  uses radar.formats' default MUSIC settings, the ones the build uses.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import torch
from sqlalchemy import select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session
from torch.utils.data import Dataset

from db.engine import normalize_url, session_scope, sqlite_path
from db.models import Box, Drive, Frame
from db.queries import training_set
from detector.config import DetectorConfig
from detector.splits import test_drive_ids
from geometry.boxes import mirror_boxes_y
from radar.formats import compute_format
from radar.profile import RadarProfile
from store.data_folder import KIND_OF_FORMAT
from store.drive import open_drive
from store.frame_files import frame_array_path, read_radar_array
from store.frame_files import resolve_data_dir as store_resolve_data_dir

__all__ = ["FrameRecord", "AugmentConfig", "collect_records", "frame_records", "RadarFrameDataset",
           "collate", "array_kind", "phase_offset_adc", "shift_boxes_polar", "resolve_data_dir",
           "records_boxes", "training_boxes", "check_input", "load_input"]

FLOOR_DB = -120.0


def array_kind(data_format: str) -> str:
    """DB array kind (column prefix) of a radar data format: "img-music" -> "img_music"."""
    if data_format not in KIND_OF_FORMAT:
        raise ValueError(f"the radar detector trains on data-fft, data-music, img-fft or img-music, "
                         f"not {data_format!r} (lidar-bev is the auto-labeller's LiDAR detector)")
    return KIND_OF_FORMAT[data_format]


@dataclass
class FrameRecord:
    """What loading one frame needs; small, so a record list of 100k frames fits in memory."""

    frame_id: int
    drive_id: int
    drive: str
    split: str | None
    index: int
    radar_t: float
    path: str | None          # absolute path of the data-format array
    sha256: str | None
    recording: str | None     # the drive folder (raw ADC) for the phase-offset augmentation
    scene: str | None
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))


@dataclass(frozen=True)
class AugmentConfig:
    jitter: bool = True
    flip: bool = True
    flip_prob: float = 0.5
    gain_range: float = 0.1        # a ~ U(1 - g, 1 + g)
    offset_db: float = 3.0         # b ~ U(-o, o)
    noise_db: float = 1.0          # per-pixel N(0, noise_db)
    phase: bool = False            # DSP phase-offset augmentation (needs the raw ADC)
    phase_prob: float = 0.5
    range_shift_bins: float = 6.67  # +-1 m
    max_du: float = 0.05           # sin(azimuth) shift, +-2.9 deg at boresight

    @classmethod
    def off(cls) -> "AugmentConfig":
        return cls(jitter=False, flip=False, phase=False)

    @property
    def any(self) -> bool:
        return self.jitter or self.flip or self.phase


def resolve_data_dir(data_dir: str | None, db_url: str | None) -> Path | None:
    """A drive's data folder (store.frame_files.resolve_data_dir), relative ones found from the
    SQLite file's folder of db_url."""
    if not data_dir or not db_url or Path(data_dir).expanduser().is_absolute():
        return store_resolve_data_dir(data_dir)
    db_file = sqlite_path(normalize_url(db_url))
    return store_resolve_data_dir(data_dir, db_file.parent if db_file is not None else None)


def _drive_info(session: Session) -> dict[int, tuple[str, str | None, str | None]]:
    return {did: (name, data_dir, src) for did, name, data_dir, src in
            session.execute(select(Drive.id, Drive.name, Drive.data_dir, Drive.source_path))}


def _record(frame: Frame, boxes: np.ndarray, kind: str, drives: dict, db_url: str | None) -> FrameRecord:
    name, data_dir, src = drives[frame.drive_id]
    p = frame_array_path(frame.array_path(kind), resolve_data_dir(data_dir, db_url))
    path = str(p) if p is not None else None
    return FrameRecord(frame_id=frame.id, drive_id=frame.drive_id, drive=name, split=frame.split,
                       index=frame.index, radar_t=float(frame.radar_t), path=path,
                       sha256=frame.array_sha256(kind), recording=src, scene=frame.scene,
                       boxes=np.asarray(boxes, dtype=np.float64).reshape(-1, 5))


def _box_array(boxes: Sequence[Box]) -> np.ndarray:
    return np.array([b.params for b in boxes], dtype=np.float64).reshape(-1, 5)


def collect_records(engine: Engine, data_format: str, labels: str = "verified", split: str | None = "train",
                    *, db_url: str | None = None) -> list[FrameRecord]:
    """Training records of one split with their labels (db.queries.training_set).

    Raises ValueError when the split holds no frames or no frame has a label of the requested
    kind, and AssertionError if a frame of a test drive would be trained on.
    """
    kind = array_kind(data_format)
    with session_scope(engine) as s:
        drives = _drive_info(s)
        forbidden = test_drive_ids(s) if split != "test" else set()
        n_split = s.scalar(select(Frame.id).where(Frame.split == split).limit(1)) if split else \
            s.scalar(select(Frame.id).limit(1))
        if n_split is None:
            raise ValueError(f"the {split or 'whole'} split is empty: no frame is assigned to it "
                             f"(run `radarlabel split --db ...` first)" if split else "the database holds no frames")
        recs = []
        n_labelled = 0
        for frame, boxes in training_set(s, labels=labels, split=split):
            if split == "train":
                assert frame.split == "train", f"frame {frame.id} of split {frame.split} in the training set"
                assert frame.drive_id not in forbidden, (
                    f"frame {frame.id} belongs to drive {drives[frame.drive_id][0]}, which has test frames: "
                    "no frame of a test drive may be trained on")
            if labels != "verified":
                n_labelled += any(b.source == "auto" for b in boxes) or frame.verification == "verified"
            else:
                n_labelled += 1
            recs.append(_record(frame, _box_array(boxes), kind, drives, db_url))
    if not recs or n_labelled == 0:
        what = {"verified": "verified frames (run the label tool or `radarlabel oracle-review`)",
                "auto": "auto labels (run `radarlabel autolabel`)",
                "both": "verified frames or auto labels"}[labels]
        raise ValueError(f"the {split or 'whole'} split holds no {what}: nothing to train on with --labels {labels}")
    missing = [r for r in recs if not r.path]
    if missing:
        raise ValueError(f"{len(missing)} of {len(recs)} frames have no {data_format} array in the DB "
                         f"(first: frame {missing[0].frame_id} of drive {missing[0].drive}); rebuild with that format")
    return recs


def frame_records(engine: Engine, data_format: str, *, split: str | None = None, frame_ids: Iterable[int] | None = None,
                  db_url: str | None = None) -> list[FrameRecord]:
    """Records without labels for prediction: every frame of a split (None: all), in id order."""
    kind = array_kind(data_format)
    out: list[FrameRecord] = []
    with session_scope(engine) as s:
        drives = _drive_info(s)
        q = select(Frame).order_by(Frame.id)
        if split is not None:
            q = q.where(Frame.split == split)
        if frame_ids is not None:
            q = q.where(Frame.id.in_(list(frame_ids)))
        last = 0
        while True:
            page = list(s.scalars(q.where(Frame.id > last).limit(1000)))
            if not page:
                break
            last = page[-1].id
            out.extend(_record(f, np.zeros((0, 5)), kind, drives, db_url) for f in page)
            s.expunge_all()
    return out


def training_boxes(engine: Engine, labels: str = "both", split: str | None = "train") -> np.ndarray:
    """All label boxes (N, 5) of a split (db.queries.training_set), e.g. for the anchors."""
    parts = []
    with session_scope(engine) as s:
        for _frame, boxes in training_set(s, labels=labels, split=split):
            if boxes:
                parts.append(_box_array(boxes))
    return np.concatenate(parts) if parts else np.zeros((0, 5))


def records_boxes(records: Sequence[FrameRecord]) -> np.ndarray:
    return np.concatenate([r.boxes for r in records], axis=0) if records else np.zeros((0, 5))


# ----------------------------------------------------------------------------- loading

def load_input(rec: FrameRecord, cfg: DetectorConfig, verify: bool = True) -> np.ndarray:
    """The frame's stored array as float32 (C, H, W), checked (sha256, format, shape, finite).
    A missing, unreadable or corrupt file raises store.frame_files.FrameDataError (a ValueError)."""
    arr = read_radar_array(Path(rec.path) if rec.path else None, cfg.data_format, rec.sha256,
                           f"frame {rec.frame_id}: {cfg.data_format}", verify=verify)
    if arr.dtype.kind != "f":
        raise ValueError(f"frame {rec.frame_id}: {rec.path} holds {arr.dtype} values, not a dB image")
    return check_input(np.asarray(arr, dtype=np.float32), cfg, f"frame {rec.frame_id} ({rec.path})")


def check_input(arr: np.ndarray, cfg: DetectorConfig, what: str) -> np.ndarray:
    want = cfg.input_shape
    if arr.ndim == 2:
        arr = arr[None]
    if tuple(arr.shape) != want:
        raise ValueError(f"{what}: array of shape {tuple(arr.shape)}, but the {cfg.name} config expects "
                         f"{want} for {cfg.data_format} (another grid resolution?)")
    bad = ~np.isfinite(arr)
    if bad.any():
        n_nan = int(np.isnan(arr).sum())
        raise ValueError(f"{what}: the input holds {n_nan} NaN and {int(bad.sum()) - n_nan} Inf values")
    return np.ascontiguousarray(arr, dtype=np.float32)


# ----------------------------------------------------------------------------- DSP augmentation

def phase_offset_adc(adc: np.ndarray, range_bins: float, du: float,
                     profile: RadarProfile | None = None) -> np.ndarray:
    """Multiply by exp(j 2 pi range_bins n / N) exp(j pi p du): after the range FFT every return
    moves by range_bins bins, and its sin(azimuth) by du (p the element's position in
    half-wavelengths). `adc` is the paper radar's (samples, channels) snapshot, or with `profile`
    the cube (loops, slots, rx, samples) of that radar.

    Each channel's mean over fast time (the DC offset the range FFT removes) is taken off first,
    so the ramp does not turn it into a tone at range_bins."""
    adc = np.asarray(adc)
    if profile is None:
        adc = adc - adc.mean(axis=0, dtype=np.complex128, keepdims=True)
        n = np.arange(adc.shape[0])[:, None]
        k = np.arange(adc.shape[1])[None, :]
        ramp = np.exp(1j * (2 * math.pi * range_bins * n / adc.shape[0] + math.pi * du * k))
        return (adc * ramp).astype(np.complex64)
    adc = adc - adc.mean(axis=-1, dtype=np.complex128, keepdims=True)
    n_samples = adc.shape[-1]
    slot_of = {tx: s for s, tx in enumerate(profile.tx_order)}
    p = np.zeros((len(profile.tx_order), profile.n_rx))
    for e in profile.elements:
        p[slot_of[e.tx], e.rx] = e.p_y
    fast = np.exp(2j * math.pi * range_bins * np.arange(n_samples) / n_samples)
    return (adc * fast * np.exp(1j * math.pi * du * p)[None, :, :, None]).astype(np.complex64)


def shift_boxes_polar(boxes: np.ndarray, dr: float, du: float) -> np.ndarray:
    """Boxes moved like the signal under `phase_offset_adc`: centre range + dr, sin(az) + du, yaw
    turned by the change of azimuth; boxes pushed beyond |sin(az)| >= 1 or to range <= 0 dropped."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 5).copy()
    if len(b) == 0:
        return b
    r = np.hypot(b[:, 0], b[:, 1])
    az = np.arctan2(b[:, 1], b[:, 0])
    u = np.sin(az) + du
    r2 = r + dr
    keep = (np.abs(u) < 1.0) & (r2 > 0.0) & (np.cos(az) > 0)
    az2 = np.arcsin(np.clip(u, -1.0, 1.0))
    b[:, 0], b[:, 1] = r2 * np.cos(az2), r2 * np.sin(az2)
    b[:, 4] = b[:, 4] + (az2 - az)
    return b[keep]


class _RecordingCache:
    """Open drives and their radar timestamps, per worker process."""

    def __init__(self) -> None:
        self.drives: dict[str, Any] = {}

    def adc(self, rec: FrameRecord) -> tuple[np.ndarray, RadarProfile]:
        """The raw frame cube of a record and its drive's radar profile."""

        if not rec.recording:
            raise ValueError(f"frame {rec.frame_id}: drive {rec.drive} has no recording path (source_path); "
                             "the phase-offset augmentation needs the raw ADC")
        if rec.recording not in self.drives:
            d = open_drive(rec.recording)
            self.drives[rec.recording] = (d, d.radar_timestamps())
        d, t = self.drives[rec.recording]
        i = int(np.clip(np.searchsorted(t, rec.radar_t), 0, len(t) - 1))
        if i > 0 and abs(t[i - 1] - rec.radar_t) < abs(t[i] - rec.radar_t):
            i -= 1
        if abs(t[i] - rec.radar_t) > 1e-3:
            raise ValueError(f"frame {rec.frame_id}: no raw radar frame at t = {rec.radar_t:.3f} s in {rec.recording}")
        return d.read_radar(i), d.radar_profile


# ----------------------------------------------------------------------------- dataset

class RadarFrameDataset(Dataset[tuple[torch.Tensor, np.ndarray, int]]):
    """torch Dataset: item i -> (input float32 (C, H, W) tensor, boxes (N, 5) float64, frame id).

    `augment` None or AugmentConfig.off() for evaluation; `seed` and `set_epoch` make the
    augmentation draws a function of (seed, epoch, frame id) only.
    """

    def __init__(self, records: Sequence[FrameRecord], cfg: DetectorConfig, augment: AugmentConfig | None = None,
                 seed: int = 0, verify: bool = True) -> None:
        array_kind(cfg.data_format)
        self.records = list(records)
        self.cfg = cfg
        self.augment = augment or AugmentConfig.off()
        self.seed = int(seed)
        self.epoch = 0
        self.verify = verify
        self._raw = _RecordingCache()

    def __len__(self) -> int:
        return len(self.records)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def rng_for(self, i: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch, self.records[i].frame_id])

    def sample(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(input (C, H, W) float32, boxes (N, 5)) of item i, augmented as configured."""
        rec = self.records[i]
        aug = self.augment
        boxes = rec.boxes.copy()
        rng = self.rng_for(i)
        if aug.phase and rng.uniform() < aug.phase_prob:
            x, boxes = self._phase_sample(rec, boxes, rng)
        else:
            x = load_input(rec, self.cfg, self.verify)
        if aug.jitter:
            a = 1.0 + rng.uniform(-aug.gain_range, aug.gain_range)
            b = rng.uniform(-aug.offset_db, aug.offset_db)
            x = a * x + b + rng.normal(0.0, aug.noise_db, x.shape).astype(np.float32)
            x = np.clip(x, FLOOR_DB, 0.0).astype(np.float32)
        if aug.flip and rng.uniform() < aug.flip_prob:
            x = np.ascontiguousarray(x[..., ::-1])
            boxes = mirror_boxes_y(boxes) if len(boxes) else boxes
        return x, boxes

    def _phase_sample(self, rec: FrameRecord, boxes: np.ndarray,
                      rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        db = rng.uniform(-self.augment.range_shift_bins, self.augment.range_shift_bins)
        du = rng.uniform(-self.augment.max_du, self.augment.max_du)
        cube, profile = self._raw.adc(rec)
        adc = phase_offset_adc(cube, db, du, profile)
        img = compute_format(adc, self.cfg.data_format, self.cfg.bev_resolution, profile=profile)
        x = check_input(np.asarray(img.image, dtype=np.float32), self.cfg, f"frame {rec.frame_id} (phase offset)")
        return x, shift_boxes_polar(boxes, db * profile.range_resolution_m, du)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, np.ndarray, int]:
        x, boxes = self.sample(i)
        return torch.from_numpy(x), boxes, self.records[i].frame_id


def collate(batch: Sequence[tuple[torch.Tensor, np.ndarray, int]]
            ) -> tuple[torch.Tensor, list[np.ndarray], list[int]]:
    """Stack inputs; keep the per-frame box arrays and frame ids as lists."""
    xs, boxes, ids = zip(*batch, strict=True)
    return torch.stack(xs), list(boxes), list(ids)

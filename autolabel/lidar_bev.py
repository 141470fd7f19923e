"""The learned LiDAR BEV detector (issue 4b), in the spirit of ComplexYOLO.

Input: one sweep (P, >=4) x, y, z, intensity in the LiDAR frame (z up, ground near
z = -1.95 m). It is rasterised onto a square BEV grid centred on the LiDAR, 3 channels:
  0 max height: the highest return of the cell, (z - z_lo) / (z_hi - z_lo), 0 for empty cells;
  1 density: min(1, log(1 + n) / log(density_norm)) of the cell's n returns (ComplexYOLO's);
  2 intensity: the strongest return's intensity in [0, 1].
Points outside [z_lo, z_hi] (below the ground, above 4.5 m: trees, bridges) are dropped.
Each channel is quantised to uint8 (training caches and inference see the same values).

Grid: +-50 m around the LiDAR at 0.3125 m/px (320 x 320). The radar's BEV grid in the LiDAR
frame reaches x = 59 m and y = 57 m at its two far corners; +-50 m keeps all but 4.5 % of
its area (only those corners, over 45 m from the radar, left to the geometric detector,
which looks to 70 m), at the cost the CPU budget allows: the 8 TTA variants of a 384 x 384
image at 0.25 m/px cost about 1.45x the compute. A square centred on the sensor makes the
8 TTA transforms exact pixel permutations (np.rot90 / np.flip of the rasterised sweep,
`augment_bev`), so the sweep is rasterised once and the 8 variants go through the network
as one batch (`LidarBEVDetector.detect_tta`); `tests/test_autolabel_run_bev.py` checks that
this equals rasterising each variant's transformed points (exactly, except for points that lie
on a pixel edge to float precision, such as a LiDAR column fired at azimuth 0, y = 0: a half-open
bin cannot be mirror-symmetric there). Inference runs a prediction copy of the network
(detector.net_inference: BatchNorm folded into the convolutions, channels_last weights); its
input norm is pointwise, so it is applied once to the sweep's image before the permutations.

The grid is a radar.grid.BEVGrid(res, x_max=2 H, y_half=H) of the "grid frame", the LiDAR
frame shifted by +H along x (BEVGrid starts at x = 0), so the detector package's anchors,
targets and decoding are used unchanged: boxes go in with x + H and come out with x - H.

Network, anchors, loss and decoding are detector.net / anchors / loss / decode (the radar
detector's), with in_channels 3, a narrow width and two anchors (yaw 0 and -pi/2: a set closed
under the TTA group). Training: autolabel/lidar_bev_train.py; docs/autolabel.md.
"""
from __future__ import annotations

import logging
import math
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from autolabel.point_checks import non_finite_rows
from autolabel.tta import TTA_VARIANTS, augment_points, unaugment_boxes
from detector.config import DetectorConfig
from geometry.boxes import mirror_boxes_y, normalize_boxes, rotate_boxes_90
from radar.grid import BEVGrid
from store.atomic import atomic_replace

__all__ = ["BEVRaster", "LidarBEVConfig", "LidarBEVDetector", "augment_bev", "augment_boxes",
           "lidar_bev_detector_config", "save_checkpoint", "load_checkpoint", "DEFAULT_CHECKPOINT",
           "REPO_ROOT"]

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CHECKPOINT = "checkpoints/lidar-bev.pt"
CHECKPOINT_FORMAT = "radarlabel-lidar-bev"


@dataclass(frozen=True)
class BEVRaster:
    """Geometry and channel scaling of the LiDAR BEV image (stored in the checkpoint)."""

    half_extent: float = 50.0       # m, the square is [-H, H] x [-H, H] around the LiDAR
    resolution: float = 0.3125      # m/px
    z_lo: float = -2.45             # m, LiDAR frame: 0.5 m below the nominal ground (-1.95 m)
    z_hi: float = 2.55              # m: 4.5 m above the nominal ground
    density_norm: float = 64.0      # ComplexYOLO: log(1 + n) / log(64)

    def __post_init__(self) -> None:
        n = 2 * self.half_extent / self.resolution
        if not (self.half_extent > 0 and self.resolution > 0 and abs(n - round(n)) < 1e-9):
            raise ValueError(f"BEV raster: resolution {self.resolution} must divide 2 x {self.half_extent} m")
        if not self.z_hi > self.z_lo:
            raise ValueError("BEV raster: z_hi must be above z_lo")
        if not self.density_norm > 1:
            raise ValueError("BEV raster: density_norm must exceed 1")

    @property
    def size(self) -> int:
        return int(round(2 * self.half_extent / self.resolution))

    @property
    def grid(self) -> BEVGrid:
        """The BEVGrid of the grid frame (LiDAR frame shifted by +half_extent along x)."""
        return BEVGrid(self.resolution, 2 * self.half_extent, self.half_extent)

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        h = self.half_extent
        x, y = np.asarray(x), np.asarray(y)
        return (np.abs(x) < h) & (np.abs(y) < h)

    def rasterize(self, points: np.ndarray) -> np.ndarray:
        """(3, N, N) uint8 BEV image of a sweep (P, >=3; column 3 intensity, else 0).

        Empty, non-finite rows and points outside the square or the height band are dropped;
        an empty sweep gives an all-zero image.
        """
        n = self.size
        out = np.zeros((3, n, n), dtype=np.uint8)
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] < 3 or len(pts) == 0:
            return out
        finite = non_finite_rows(pts, min(4, pts.shape[1]))
        if finite is not None:
            pts = pts[finite]
        h, res = self.half_extent, self.resolution
        # Row/col of each point: the same mapping as BEVGrid.xy_to_rc in the grid frame.
        r = np.floor((h - pts[:, 0]) / res).astype(np.int64)
        c = np.floor((h - pts[:, 1]) / res).astype(np.int64)
        z = pts[:, 2]
        keep = (r >= 0) & (r < n) & (c >= 0) & (c < n) & (z >= self.z_lo) & (z < self.z_hi)
        if not keep.any():
            return out
        idx = r[keep] * n + c[keep]
        zq = np.clip(np.rint((z[keep] - self.z_lo) / (self.z_hi - self.z_lo) * 254.0) + 1, 1, 255).astype(np.uint8)
        inten = pts[keep, 3] if pts.shape[1] > 3 else np.zeros(int(keep.sum()))
        iq = np.clip(np.rint(np.clip(inten, 0.0, 1.0) * 255.0), 0, 255).astype(np.uint8)
        height = np.zeros(n * n, dtype=np.uint8)
        np.maximum.at(height, idx, zq)
        strongest = np.zeros(n * n, dtype=np.uint8)
        np.maximum.at(strongest, idx, iq)
        count = np.bincount(idx, minlength=n * n)
        dens = np.minimum(1.0, np.log1p(count) / math.log(self.density_norm))
        out[0] = height.reshape(n, n)
        out[1] = np.rint(dens * 255.0).astype(np.uint8).reshape(n, n)
        out[2] = strongest.reshape(n, n)
        return out

    def to_grid_frame(self, boxes: np.ndarray) -> np.ndarray:
        b = np.array(boxes, dtype=np.float64, copy=True).reshape(-1, np.shape(boxes)[-1] if np.size(boxes) else 5)
        b[:, 0] += self.half_extent
        return b

    def from_grid_frame(self, boxes: np.ndarray) -> np.ndarray:
        b = np.array(boxes, dtype=np.float64, copy=True).reshape(-1, np.shape(boxes)[-1] if np.size(boxes) else 5)
        b[:, 0] -= self.half_extent
        return b


def augment_bev(image: np.ndarray, variant: tuple[int, bool]) -> np.ndarray:
    """The BEV image (..., N, N) of TTA variant (k, mirrored), from the image of the original sweep.

    On a square centred on the sensor, mirroring y -> -y flips the columns and a quarter turn
    counter-clockwise is np.rot90 over (rows, cols): new[i, j] = old[j, N-1-i], since
    (x, y) -> (-y, x) maps row r = (H - x)/res - 1/2 to column r and column c to row N-1-c.
    Mirror first, then rotate, as autolabel.tta.augment_points does with the points.
    """
    k, mirrored = variant
    img = np.flip(image, axis=-1) if mirrored else image
    return np.ascontiguousarray(np.rot90(img, k=k, axes=(-2, -1)))


def augment_boxes(boxes: np.ndarray, variant: tuple[int, bool]) -> np.ndarray:
    """Boxes (M, >=5) of the original sweep expressed in variant (k, mirrored)'s frame (the
    forward map; autolabel.tta.unaugment_boxes is its inverse)."""
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.size == 0:
        return arr.reshape(0, arr.shape[1] if arr.ndim == 2 else 5)
    k, mirrored = variant
    if mirrored:
        arr = mirror_boxes_y(arr)
    return rotate_boxes_90(arr, k)


@dataclass(frozen=True)
class LidarBEVConfig:
    """Inference settings of the learned detector (section `lidar_bev` of autolabel/config.yaml)."""

    checkpoint: str = DEFAULT_CHECKPOINT   # relative paths are relative to the repository root
    score_threshold: float = 0.3           # keep detections scoring at least this (recall first)
    nms_iou: float = 0.1                   # rotated NMS within one variant's detections
    batch_tta: bool = True                 # rasterise once, 8 pixel-permuted variants in one batch

    def __post_init__(self) -> None:
        if not 0.0 < self.score_threshold < 1.0:
            raise ValueError(f"lidar_bev score_threshold must be in (0, 1), got {self.score_threshold!r}")
        if not 0.0 < self.nms_iou < 1.0:
            raise ValueError(f"lidar_bev nms_iou must be in (0, 1), got {self.nms_iou!r}")

    def checkpoint_path(self) -> Path:
        p = Path(self.checkpoint)
        return p if p.is_absolute() else REPO_ROOT / p


def lidar_bev_detector_config(raster: BEVRaster | None = None, **overrides: Any) -> DetectorConfig:
    """The detector.config.DetectorConfig of the LiDAR BEV network (narrow, 2 anchors)."""
    r = raster or BEVRaster()
    fields: dict[str, Any] = dict(name="lidar-bev", data_format="lidar-bev", in_channels=3, bev_resolution=r.resolution,
                  x_max=2 * r.half_extent, y_half=r.half_extent, base_channels=12, bottleneck_expansion=2,
                  output_stride=4, anchor_length=4.6, anchor_width=1.9, anchor_yaws=(-0.5 * math.pi, 0.0),
                  use_variance=False, w0=1.0, score_threshold=0.3, nms_iou=0.1, pre_nms_top_k=200, lr=1e-3,
                  batch_size=4, iterations=4000, cosine_period=4000)
    fields.update(overrides)
    return DetectorConfig(**fields)


# ----------------------------------------------------------------------------- checkpoints

def save_checkpoint(path: str | os.PathLike, net: Any, cfg: DetectorConfig, raster: BEVRaster, anchors: Any,
                    meta: dict | None = None) -> Path:
    """Write the weights (float32 state dict), the configs and `meta` atomically."""
    # torch loads here, not at the top: autolabel.config imports this module and the review layer
    # reads that config without ever running a network
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
    blob = {"format": CHECKPOINT_FORMAT, "version": 1, "config": cfg.to_dict(), "raster": asdict(raster),
            "anchors": anchors.to_dict(), "state_dict": state, "meta": dict(meta or {})}
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".pt", dir=path.parent)
    with atomic_replace(tmp, path):
        with os.fdopen(fd, "wb") as f:
            torch.save(blob, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)          # mkstemp makes it private; a weight file is shared
    return path


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read a checkpoint written by save_checkpoint; FileNotFoundError / ValueError naming it."""
    # torch loads here, not at the top: autolabel.config imports this module and the review layer
    # reads that config without ever running a network
    import torch

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"LiDAR BEV checkpoint not found: {p} (train one with `radarlabel train-lidar`)")
    try:
        blob = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same problem for the user
        raise ValueError(f"{p} is not a readable LiDAR BEV checkpoint: {exc}") from None
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{p} is not a LiDAR BEV checkpoint (format {CHECKPOINT_FORMAT!r} expected)")
    return blob


# ----------------------------------------------------------------------------- the detector

class LidarBEVDetector:
    """The trained network with its raster and anchors; boxes (M, 6) in the LiDAR frame."""

    def __init__(self, net: Any, cfg: DetectorConfig, raster: BEVRaster, anchors: Any, score_threshold: float = 0.3,
                 nms_iou: float = 0.1, meta: dict | None = None, checkpoint: str | None = None):
        self.net = net.eval()
        self.cfg = cfg
        self.raster = raster
        self.anchors = anchors
        self.score_threshold = float(score_threshold)
        self.nms_iou = float(nms_iou)
        self.meta = dict(meta or {})
        self.checkpoint = checkpoint
        self._fast: tuple[Any, Any] | None = None   # detector.net_inference.inference_network(net), made on first use

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike | None = None, config: LidarBEVConfig | None = None
                        ) -> "LidarBEVDetector":
        # torch loads here, not at the top: autolabel.config imports this module and the review layer
        # reads that config without ever running a network
        from detector.anchors import AnchorSet
        from detector.checkpoint import network_with_weights

        c = config or LidarBEVConfig()
        p = Path(path) if path is not None else c.checkpoint_path()
        blob = load_checkpoint(p)
        net, cfg = network_with_weights(
            blob["config"], blob["state_dict"],
            lambda reason: f"{p}: weights do not fit the network its config describes: {reason}")
        return cls(net, cfg, BEVRaster(**blob["raster"]), AnchorSet.from_dict(blob["anchors"]),
                   c.score_threshold, c.nms_iou, blob.get("meta"), str(p))

    # -- inference
    def _inference_net(self) -> tuple[Any, Any]:
        """(input norm, rest) of the prediction copy of the network (BatchNorm folded,
        channels_last: detector.net_inference), made once; self.net stays as loaded."""
        if self._fast is None:
            from detector.net_inference import inference_network

            self._fast = inference_network(self.net)
        return self._fast

    def _normalised(self, images: np.ndarray) -> np.ndarray:
        """uint8 (B, 3, N, N) -> the network's input norm of images / 255, float32."""
        import torch

        norm, _ = self._inference_net()
        with torch.inference_mode():
            return norm(torch.from_numpy(np.ascontiguousarray(images)).float().mul_(1.0 / 255.0)).numpy()

    def _forward(self, images: np.ndarray) -> list[np.ndarray]:
        """uint8 (B, 3, N, N) -> per image (M, 6) boxes in the LiDAR frame (of that image)."""
        return self._forward_normalised(self._normalised(images))

    def _forward_normalised(self, x_norm: np.ndarray) -> list[np.ndarray]:
        """float32 (B, 3, N, N), the input norm's output -> per image (M, 6) boxes, LiDAR frame."""
        # torch loads here, not at the top: autolabel.config imports this module and the review layer
        # reads that config without ever running a network
        import torch

        from detector.decode import decode_outputs

        _, body = self._inference_net()
        with torch.inference_mode():   # NCHW in: the stem is faster on it, and its output is channels_last
            out = body(torch.from_numpy(np.ascontiguousarray(x_norm)))
        dets = decode_outputs(out, self.cfg, self.anchors, score_threshold=self.score_threshold,
                              nms_iou=self.nms_iou)
        res = []
        for d in dets:
            if len(d) == 0:
                res.append(np.zeros((0, 6)))
                continue
            b = self.raster.from_grid_frame(d.boxes)
            res.append(normalize_boxes(np.c_[b, d.scores]))
        return res

    def detect(self, points: np.ndarray) -> np.ndarray:
        """(M, 6) cx, cy, length, width, yaw, score of one sweep, LiDAR frame."""
        return self._forward(self.raster.rasterize(points)[None])[0]

    __call__ = detect

    def detect_tta(self, points: np.ndarray, batched: bool = True,
                   variants: Sequence[tuple[int, bool]] = TTA_VARIANTS) -> list[np.ndarray]:
        """The detection sets of the TTA variants, each mapped back to the original frame.

        batched: rasterise (and apply the input norm) once, permute pixels per variant (exact,
        `augment_bev`), one forward pass for all; otherwise autolabel.tta.run_tta's path (transform the points,
        rasterise and run each variant alone), the reference the tests compare with.
        """
        if not batched:
            pts = np.asarray(points, dtype=np.float64)
            return [unaugment_boxes(self.detect(augment_points(pts, v)), v) for v in variants]
        # The input norm is pointwise: normalised once, then permuted (the same numbers as
        # normalising each permuted image).
        base = self._normalised(self.raster.rasterize(points)[None])[0]
        found = self._forward_normalised(np.stack([augment_bev(base, v) for v in variants]))
        return [unaugment_boxes(f, v) if len(f) else np.zeros((0, 6)) for f, v in zip(found, variants, strict=True)]

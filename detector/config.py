"""Detector configuration: one frozen dataclass and two presets, serialisable for checkpoints.

`cpu-small` is a narrow network on the default 0.25 m/px BEV grid (160 x 320) that trains on a
2-core CPU; `paper` is the paper's width on the 0.125 m/px grid (320 x 640) with its schedule
(500k iterations, cosine restarts every 100k, batch 4, Adam 5e-4). Both share the loss and
inference settings of the paper (focal alpha 0.25 / gamma 2, w0 = 100, score 0.5, NMS 0.0001).
The same config drives the LiDAR BEV detector (data_format "lidar-bev", in_channels 3).

The radar profile of the training data (radar.profile.RadarProfile) is part of the config: the
polar grid's range bins are that radar's, and a checkpoint is refused on drives of another radar
(detector/radar_match.py). None, as in checkpoints written before profiles existed, means the
paper radar (radar.profile.paper_profile()).

No torch import here: the config travels through checkpoints, CLIs and the DB as a plain dict.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from radar.grid import DEFAULT_N_AZIMUTH, BEVGrid, PolarGrid
from radar.profile import RadarProfile, paper_profile

__all__ = ["DATA_FORMATS", "POLAR_FORMATS", "DetectorConfig", "PRESETS", "preset",
           "DEFAULT_ANCHOR_LENGTH", "DEFAULT_ANCHOR_WIDTH", "PAPER_ANCHOR_ANGLES_DEG",
           "paper_angle_to_yaw"]

# Radar formats of the paper (Sec. 3.1) plus the LiDAR BEV image of the auto-labeller.
DATA_FORMATS = ("data-fft", "data-music", "img-fft", "img-music", "lidar-bev")
# Inputs on the polar range x azimuth grid: the network resamples them to BEV after the backbone.
POLAR_FORMATS = frozenset({"data-fft", "data-music"})

DEFAULT_ANCHOR_LENGTH = 4.6  # m, a mid-size car
DEFAULT_ANCHOR_WIDTH = 1.9   # m
# The paper's k-means anchor orientations (Sec. 4.1), in its azimuth-like convention.
PAPER_ANCHOR_ANGLES_DEG = (30.0, 115.0, 136.0)


def paper_angle_to_yaw(theta_deg: float) -> float:
    """Map a paper orientation (0..180 deg, boresight at 90 deg, like its azimuth) to our yaw.

    The paper measures angles like its azimuth, 90 deg along boresight; our yaw is 0 along
    boresight (+x) and counter-clockwise, so yaw = radians(theta - 90), then wrapped to the
    box period [-pi/2, pi/2). 30 / 115 / 136 deg become -60 / +25 / +46 deg.
    """
    yaw = math.radians(theta_deg - 90.0)
    yaw = (yaw + math.pi / 2) % math.pi - math.pi / 2
    return -math.pi / 2 if yaw >= math.pi / 2 else yaw


_DEFAULT_YAWS = tuple(paper_angle_to_yaw(a) for a in PAPER_ANCHOR_ANGLES_DEG)


@dataclass(frozen=True)
class DetectorConfig:
    """Everything that defines a detector: input, network, anchors, loss, schedule, inference."""

    name: str = "cpu-small"
    # --- input
    data_format: str = "img-music"
    in_channels: int = 1
    bev_resolution: float = 0.25        # m/px of the Cartesian BEV grid (input and head)
    x_max: float = 40.0                 # BEV extent forward, m
    y_half: float = 40.0                # BEV half extent left/right, m
    n_azimuth: int = DEFAULT_N_AZIMUTH  # polar formats: azimuth columns
    n_range: int = 0                    # polar formats: range rows; 0 = PolarGrid.covering(bev)
    radar_profile: RadarProfile | None = None  # the training data's radar; None = the paper radar
    # --- network (detector/net.py)
    base_channels: int = 24             # stage widths base * (1, 2, 4, 8); ResNet-18 has 64
    bottleneck_expansion: int = 2       # bottleneck inner width = stage width / expansion
    neck_channels: int = 0              # 0 = base_channels
    output_stride: int = 4              # head cell = output_stride BEV pixels (2 or 4)
    norm: str = "batch"                 # "batch" or "group"
    # --- anchors (detector/anchors.py); radians, stored boxes' convention
    anchor_length: float = DEFAULT_ANCHOR_LENGTH
    anchor_width: float = DEFAULT_ANCHOR_WIDTH
    anchor_yaws: tuple[float, ...] = _DEFAULT_YAWS
    # --- loss (detector/loss.py, paper Eq. 1-2)
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    w0: float = 100.0
    sl1_beta: float = 1.0 / 9.0         # smooth-L1 transition (Faster R-CNN's value)
    use_variance: bool = True
    nll_weighting: str = "sigma"        # "sigma": beta-NLL gradient scaling; "none": Eq. 1 literally
    log_sigma_min: float = -6.0         # soft bounds of s = log sigma
    log_sigma_max: float = 4.0
    # --- optimisation (used by the trainer)
    iterations: int = 12_000
    cosine_period: int = 3_000          # cosine annealing with warm restarts
    lr: float = 5e-4
    batch_size: int = 4
    weight_decay: float = 0.0
    seed: int = 0
    # --- inference (detector/decode.py)
    score_threshold: float = 0.5
    nms_iou: float = 1e-4
    pre_nms_top_k: int = 300

    def __post_init__(self) -> None:
        if self.data_format not in DATA_FORMATS:
            raise ValueError(f"unknown data format {self.data_format!r}; expected one of {', '.join(DATA_FORMATS)}")
        if self.output_stride not in (1, 2, 4):
            raise ValueError(f"output_stride must be 1, 2 or 4, got {self.output_stride}")
        if self.nll_weighting not in ("sigma", "none"):
            raise ValueError(f"nll_weighting must be 'sigma' or 'none', got {self.nll_weighting!r}")
        if self.norm not in ("batch", "group"):
            raise ValueError(f"norm must be 'batch' or 'group', got {self.norm!r}")
        for name in ("in_channels", "base_channels", "bottleneck_expansion", "n_azimuth",
                     "iterations", "cosine_period", "batch_size", "pre_nms_top_k"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if self.base_channels % self.bottleneck_expansion:
            raise ValueError("base_channels must be divisible by bottleneck_expansion")
        if len(self.anchor_yaws) < 1:
            raise ValueError("need at least one anchor yaw")
        if not (self.anchor_length > 0 and self.anchor_width > 0):
            raise ValueError("anchor sizes must be positive")
        if not self.log_sigma_min < self.log_sigma_max:
            raise ValueError("log_sigma_min must be below log_sigma_max")
        if not (0.0 < self.sl1_beta and 0.0 <= self.focal_alpha <= 1.0 and self.focal_gamma >= 0):
            raise ValueError("sl1_beta must be positive, focal_alpha in [0, 1], focal_gamma >= 0")
        self.head_grid()  # raises if the stride does not divide the grid

    # ------------------------------------------------------------------ geometry
    @property
    def is_polar(self) -> bool:
        return self.data_format in POLAR_FORMATS

    @property
    def num_anchors(self) -> int:
        return len(self.anchor_yaws)

    @property
    def neck_width(self) -> int:
        return self.neck_channels or self.base_channels

    def bev_grid(self) -> BEVGrid:
        """The Cartesian BEV grid of the input (Cartesian formats) and of the labels."""
        return BEVGrid(self.bev_resolution, self.x_max, self.y_half)

    def head_grid(self) -> BEVGrid:
        """The grid of the network's output cells: one anchor set per cell."""
        return BEVGrid(self.bev_resolution * self.output_stride, self.x_max, self.y_half)

    def radar(self) -> RadarProfile:
        """The radar of the training data (the paper radar when none is recorded)."""
        return self.radar_profile if self.radar_profile is not None else paper_profile()

    def polar_grid(self) -> PolarGrid:
        """The polar input grid of data-fft / data-music, in the radar profile's range bins: the
        grid the build's radar.formats.grids gives for this BEV grid and radar."""
        prof = self.radar()
        if self.n_range:
            return PolarGrid(n_range=self.n_range, n_azimuth=self.n_azimuth,
                             range_resolution=prof.range_resolution_m)
        return PolarGrid.covering(self.bev_grid(), self.n_azimuth, range_resolution=prof.range_resolution_m,
                                  max_bins=prof.samples_per_chirp)

    @property
    def input_shape(self) -> tuple[int, int, int]:
        """(channels, rows, cols) the network expects."""
        hw = self.polar_grid().shape if self.is_polar else self.bev_grid().shape
        return (self.in_channels, *hw)

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["anchor_yaws"] = list(self.anchor_yaws)
        d["radar_profile"] = self.radar_profile.as_dict() if self.radar_profile is not None else None
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DetectorConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown detector config keys: {', '.join(unknown)}")
        d = dict(d)
        if "anchor_yaws" in d:
            d["anchor_yaws"] = tuple(float(v) for v in d["anchor_yaws"])
        if d.get("radar_profile") is not None and not isinstance(d["radar_profile"], RadarProfile):
            d["radar_profile"] = RadarProfile.from_dict(d["radar_profile"])
        return cls(**d)

    def replace(self, **changes: Any) -> "DetectorConfig":
        return dataclasses.replace(self, **changes)

    def with_anchors(self, anchors: Any) -> "DetectorConfig":
        """Copy with the anchors of a detector.anchors.AnchorSet."""
        return self.replace(anchor_length=float(anchors.length), anchor_width=float(anchors.width),
                            anchor_yaws=tuple(float(y) for y in anchors.yaws))


PRESETS: dict[str, DetectorConfig] = {
    "cpu-small": DetectorConfig(name="cpu-small"),
    "paper": DetectorConfig(
        name="paper", bev_resolution=0.125, base_channels=64, bottleneck_expansion=4,
        output_stride=4, iterations=500_000, cosine_period=100_000, lr=5e-4, batch_size=4),
}


def preset(name: str, **overrides: Any) -> DetectorConfig:
    """A preset by name, with optional field overrides (e.g. data_format="data-fft")."""
    if name not in PRESETS:
        raise ValueError(f"unknown detector config {name!r}; expected one of {', '.join(PRESETS)}")
    return PRESETS[name].replace(**overrides) if overrides else PRESETS[name]

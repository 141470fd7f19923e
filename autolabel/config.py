"""The auto-labeller's configuration: autolabel/config.yaml -> frozen dataclasses.

One file holds every tunable of the LiDAR auto-labelling (geometric detector, fusion, radar
filter), so the committed filter threshold and the parameters it was chosen with travel
together. Missing keys take the dataclass defaults; unknown keys are an error (a typo must
not silently fall back to a default).
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import yaml

from autolabel.fusion import FusionConfig
from autolabel.lidar_bev import LidarBEVConfig
from autolabel.lidar_geometric import GeometricDetectorConfig
from autolabel.radar_response import RadarFilterConfig

__all__ = ["AutolabelConfig", "PipelineConfig", "DEFAULT_CONFIG_PATH", "load_autolabel_config"]

DEFAULT_CONFIG_PATH = Path(__file__).with_name("config.yaml")
RADAR_IMAGE_FORMATS = ("img-music", "img-fft")


@dataclass(frozen=True)
class PipelineConfig:
    """The per-frame auto-labelling run (autolabel/run.py)."""

    radar_format: str = "img-music"    # BEV radar image the AUC filter reads (img-music or img-fft)
    # Label score of a fused object: 1 - prod_d (1 - w_d s_d), s_d = fusion's per-detector score
    # (FusedDetections.detector_score), w_d these weights; kept when >= min_score (and AUC).
    weight_geometric: float = 1.0
    weight_bev: float = 1.0
    min_score: float = 0.0
    min_sweep_points: int = 100        # fewer finite, distinct returns: a degenerate sweep, no boxes
    write_stages: bool = True          # per-frame stage files for the quality report

    def label_score(self, detector_score: np.ndarray, detectors: Sequence[str]) -> np.ndarray:
        """(K,) noisy-OR of the weighted per-detector scores (K, D) of fused objects."""
        w = {"geometric": self.weight_geometric, "bev": self.weight_bev}
        ds = np.asarray(detector_score, dtype=np.float64).reshape(-1, len(detectors))
        miss = np.ones(len(ds))
        for j, d in enumerate(detectors):
            miss *= 1.0 - np.clip(w.get(d, 1.0) * ds[:, j], 0.0, 1.0)
        return 1.0 - miss

    def __post_init__(self) -> None:
        for name in ("weight_geometric", "weight_bev", "min_score"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"pipeline {name} must be in [0, 1], got {v!r}")
        if self.radar_format not in RADAR_IMAGE_FORMATS:
            raise ValueError(f"pipeline radar_format must be one of {', '.join(RADAR_IMAGE_FORMATS)}, "
                             f"got {self.radar_format!r}")
        if int(self.min_sweep_points) < 1:
            raise ValueError(f"pipeline min_sweep_points must be positive, got {self.min_sweep_points!r}")


@dataclass(frozen=True)
class AutolabelConfig:
    geometric: GeometricDetectorConfig = field(default_factory=GeometricDetectorConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    radar_filter: RadarFilterConfig = field(default_factory=RadarFilterConfig)
    lidar_bev: LidarBEVConfig = field(default_factory=LidarBEVConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


_SECTIONS = {"geometric": GeometricDetectorConfig, "fusion": FusionConfig,
             "radar_filter": RadarFilterConfig, "lidar_bev": LidarBEVConfig, "pipeline": PipelineConfig}


def _section(cls: type, values: Any, where: str) -> Any:
    if values is None:
        return cls()
    if not isinstance(values, dict):
        raise ValueError(f"{where} must be a mapping of keys to values, got {type(values).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ValueError(f"{where} has unknown keys {unknown}; known: {sorted(fields)}")
    kwargs = {}
    for k, v in values.items():
        default = getattr(cls(), k)
        if isinstance(default, tuple):
            v = tuple(v)
        elif isinstance(default, float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        kwargs[k] = v
    return cls(**kwargs)


def load_autolabel_config(path: str | os.PathLike | None = None) -> AutolabelConfig:
    """Read the auto-labelling config (default: the committed autolabel/config.yaml).

    Raises FileNotFoundError for a missing file and ValueError naming the bad key or value.
    """
    p = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    if not p.is_file():
        raise FileNotFoundError(f"auto-label config not found: {p}")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ValueError(f"auto-label config {p} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"auto-label config {p} must be a mapping of sections")
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise ValueError(f"auto-label config {p} has unknown sections {unknown}; known: {sorted(_SECTIONS)}")
    return AutolabelConfig(**{name: _section(cls, data.get(name), f"{p} [{name}]")
                              for name, cls in _SECTIONS.items()})

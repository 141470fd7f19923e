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

from autolabel.fusion import FusionConfig
from autolabel.lidar_geometric import GeometricDetectorConfig
from autolabel.radar_response import RadarFilterConfig

__all__ = ["AutolabelConfig", "DEFAULT_CONFIG_PATH", "load_autolabel_config"]

DEFAULT_CONFIG_PATH = Path(__file__).with_name("config.yaml")


@dataclass(frozen=True)
class AutolabelConfig:
    geometric: GeometricDetectorConfig = field(default_factory=GeometricDetectorConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    radar_filter: RadarFilterConfig = field(default_factory=RadarFilterConfig)


_SECTIONS = {"geometric": GeometricDetectorConfig, "fusion": FusionConfig,
             "radar_filter": RadarFilterConfig}


def _section(cls, values, where: str):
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
    import yaml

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

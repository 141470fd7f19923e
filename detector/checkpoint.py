"""Detector checkpoints: one file that holds everything needed to resume training or to predict.

A checkpoint is a plain dict saved with torch.save (loadable with weights_only=True):

    format       "radarlabel-radar-detector", version 1
    config       DetectorConfig.to_dict() (data format, grid, width, loss, schedule, anchors, and
                 `radar_profile`: the training data's radar, RadarProfile.as_dict(); absent or
                 None in older checkpoints, which are the paper radar's)
    anchors      AnchorSet.to_dict() (the same anchors, kept apart for readers)
    data_format  the input format, repeated so a mismatch is reported without parsing the config
    model        the network's state_dict
    optimizer    Adam's state_dict      (absent in a slim, prediction-only checkpoint)
    scheduler    the LR scheduler's state_dict (idem)
    iteration    iterations done
    train        the training options (labels, augmentation, split drives) and the loss history
    rng          torch RNG state at save time

Writes are atomic (a temp file in the same folder, then os.replace), so a training killed while
saving leaves the previous checkpoint intact.
"""
from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Mapping

import torch

from detector.anchors import AnchorSet
from detector.config import DetectorConfig
from detector.net import DetectorNet, build_network
from store.atomic import atomic_replace

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "save_checkpoint", "load_checkpoint", "slim_checkpoint",
           "check_compatible", "model_from_checkpoint", "network_with_weights"]

CHECKPOINT_FORMAT = "radarlabel-radar-detector"
CHECKPOINT_VERSION = 1


def save_checkpoint(path: str | os.PathLike, ckpt: dict[str, Any]) -> str:
    """Write `ckpt` atomically to `path`; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = {**{k: v for k, v in ckpt.items() if k != "path"}, "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION}
    # Serialised in memory first: a full disk then fails as an OSError naming the file, not as
    # torch's RuntimeError "[enforce fail at inline_container.cc] unexpected pos".
    buf = io.BytesIO()
    torch.save(body, buf)
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".pt", dir=path.parent)
    except OSError as exc:   # a read-only folder: name the checkpoint, not a random temporary name
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    with atomic_replace(tmp, path):
        with os.fdopen(fd, "wb") as f:
            f.write(buf.getbuffer())
            f.flush()
            os.fsync(f.fileno())
    return str(path)


def load_checkpoint(path: str | os.PathLike, map_location: Any = "cpu") -> dict[str, Any]:
    """Read and check a checkpoint; raises FileNotFoundError / ValueError with a one-line reason."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling problem is "not a checkpoint"
        raise ValueError(f"{path} is not a readable detector checkpoint ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a radarlabel radar-detector checkpoint")
    if int(ckpt.get("version", -1)) > CHECKPOINT_VERSION:
        raise ValueError(f"{path} has checkpoint version {ckpt.get('version')}, newer than this code "
                         f"({CHECKPOINT_VERSION}); update radarlabel")
    for key in ("config", "anchors", "data_format", "model"):
        if key not in ckpt:
            raise ValueError(f"{path} lacks '{key}': not a complete detector checkpoint")
    try:
        cfg = DetectorConfig.from_dict(ckpt["config"])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: its detector config is not readable ({exc})") from None
    if cfg.data_format != ckpt["data_format"]:
        raise ValueError(f"{path} is inconsistent: config data format {cfg.data_format}, "
                         f"stored {ckpt['data_format']}")
    ckpt["path"] = str(path)
    return ckpt


def slim_checkpoint(ckpt: dict[str, Any]) -> dict[str, Any]:
    """The prediction-only part (no optimizer / scheduler state, no RNG): a third of the size."""
    keep = ("config", "anchors", "data_format", "model", "iteration", "train", "score_calibration")
    return {k: ckpt[k] for k in keep if k in ckpt}


def _differences(a: DetectorConfig, b: DetectorConfig, ignore: tuple[str, ...]) -> list[str]:
    da, db = a.to_dict(), b.to_dict()
    return [k for k in da if k not in ignore and da[k] != db.get(k)]


# Fields that may change between a checkpoint and a resumed run without invalidating the weights.
RESUMABLE_CHANGES = ("iterations",)


def check_compatible(ckpt: dict[str, Any], *, data_format: str | None = None,
                     config: DetectorConfig | None = None, where: str = "") -> DetectorConfig:
    """Refuse a checkpoint trained on another data format or with another config; returns its config.

    `config` is compared field by field except anchors (learned from data), the radar profile
    (compared with the data's by detector.radar_match) and RESUMABLE_CHANGES.
    """
    cfg = DetectorConfig.from_dict(ckpt["config"])
    name = ckpt.get("path", "the checkpoint")
    ctx = f" {where}" if where else ""
    if data_format is not None and cfg.data_format != data_format:
        raise ValueError(f"{name} was trained on {cfg.data_format} inputs, not {data_format}{ctx}")
    if config is not None:
        diff = _differences(cfg, config, ("anchor_length", "anchor_width", "anchor_yaws", "radar_profile",
                                          *RESUMABLE_CHANGES))
        if diff:
            shown = ", ".join(f"{k}={getattr(cfg, k)!r} (asked {getattr(config, k)!r})" for k in diff[:4])
            raise ValueError(f"{name} has another detector config ({cfg.name}){ctx}: {shown}")
    return cfg


def network_with_weights(config: dict[str, Any], state_dict: Mapping[str, Any],
                         mismatch: Callable[[str], str]) -> tuple[DetectorNet, DetectorConfig]:
    """(network, config) that the stored `config` dict describes, with `state_dict` loaded.

    The one place a stored detector (the radar checkpoint, the auto-labeller's LiDAR BEV
    detector) becomes a network: weights that do not fit raise ValueError(mismatch(reason)),
    reason being the first line of torch's message, so each caller names its own file.
    """
    cfg = DetectorConfig.from_dict(config)
    net = build_network(cfg)
    try:
        net.load_state_dict(state_dict)
    except RuntimeError as exc:
        raise ValueError(mismatch(str(exc).splitlines()[0])) from None
    return net, cfg


def model_from_checkpoint(ckpt: dict[str, Any], device: Any = "cpu") -> tuple[DetectorNet, DetectorConfig, AnchorSet]:
    """(network in eval mode, config, anchors) of a loaded checkpoint."""
    anchors = AnchorSet.from_dict(ckpt["anchors"])
    net, cfg = network_with_weights(
        ckpt["config"], ckpt["model"],
        lambda reason: f"{ckpt.get('path', 'checkpoint')}: weights do not fit its config ({reason})")
    return net.to(device).eval(), cfg, anchors

"""The options and choices the commands share, in one place: `--db`, `--json`, `--cluster`, and the enums of the
values a command offers (splits, scenes, radar formats, label sources, detector presets, view
references, export formats).

The enums' values are the tuples of db.models, radar.formats and review.export. They are written
here rather than imported, because importing those modules pulls in SQLAlchemy and SciPy and would
make `radarlabel --help` take seconds; tests/test_radar_cli.py checks that they stay equal.
"""
from __future__ import annotations

from enum import Enum
from typing import Any

import typer

DB_HELP = "SQLAlchemy URL (sqlite:///x.db, postgresql://...) or a path to a SQLite file."
JSON_HELP = "Print one JSON object."

DB_OPTION: Any = typer.Option(..., "--db", help=DB_HELP)
CLUSTER_HELP = ("Where the work runs: local:N (a Dask LocalCluster of N worker processes), tcp://HOST:PORT (a "
                "running Dask scheduler); default $RADARLABEL_CLUSTER, else this process (docs/cluster.md).")
CLUSTER_OPTION: Any = typer.Option(None, "--cluster", help=CLUSTER_HELP)
WORKERS_HELP = "Worker processes on this machine: 1 is this process, N >= 2 is --cluster local:N."
WORKERS_OPTION: Any = typer.Option(None, "--workers", help=WORKERS_HELP)
JSON_OPTION: Any = typer.Option(False, "--json", help=JSON_HELP)


class Split(str, Enum):
    """db.models.SPLITS."""
    train = "train"
    val = "val"
    test = "test"


class Scene(str, Enum):
    """db.models.SCENES, and `mixed` (simulate: the paper's shares)."""
    highway = "highway"
    local = "local"
    crossing = "crossing"
    parking_lot = "parking-lot"
    other = "other"
    mixed = "mixed"


class Format(str, Enum):
    """radar.formats.FORMATS: the four radar formats."""
    data_fft = "data-fft"
    data_music = "data-music"
    img_fft = "img-fft"
    img_music = "img-music"


class Labels(str, Enum):
    """Which labels train: verified frames' final boxes (db.models source human + accepted auto),
    the other frames' auto labels, or both."""
    verified = "verified"
    auto = "auto"
    both = "both"


class ConfigName(str, Enum):
    """The detector presets of detector.config."""
    cpu_small = "cpu-small"
    paper = "paper"


class Truth(str, Enum):
    """What `view` scores against: auto, the final labels of verified frames, or simulator truth."""
    auto = "auto"
    labels = "labels"
    sim = "sim"


class ExportFormat(str, Enum):
    """review.export.FORMATS."""
    json = "json"
    kitti_bev = "kitti-bev"

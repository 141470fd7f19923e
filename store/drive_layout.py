"""The drive folder's layout (docs/drive-format.md): names, numbering and array shapes that the
writer, the reader and the validator share."""
from __future__ import annotations

import re

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "DRIVE_JSON", "SEQUENCES", "RADAR_DIR", "LIDAR_DIR", "TRUTH_DIR",
           "CHUNK_RE", "SWEEP_RE", "TMP_SUFFIX", "ADC_SHAPE"]

FORMAT_NAME = "radarlabel-drive"
FORMAT_VERSION = 1
DRIVE_JSON = "drive.json"
SEQUENCES = {"drive": "", "calibration": "calib"}   # sequence -> folder under the drive ("" is the drive's own)
RADAR_DIR, LIDAR_DIR, TRUTH_DIR = "radar", "lidar", "truth"
CHUNK_RE = re.compile(r"^chunk_(\d{6})\.npz$")
SWEEP_RE = re.compile(r"^sweep_(\d{6})\.npz$")
TMP_SUFFIX = ".tmp"
ADC_SHAPE = (1024, 32)

"""The drive folder's layout (docs/drive-format.md): names, numbering, parts and array layouts
that the writer, the reader, the validator and the importers share."""
from __future__ import annotations

import re

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "DRIVE_JSON", "SEQUENCES", "RADAR_DIR", "LIDAR_DIR", "TRUTH_DIR",
           "CHUNK_RE", "SWEEP_RE", "TMP_SUFFIX", "PARTS", "ADC_LAYOUT", "V1_ADC_SHAPE", "NO_CALIBRATION"]

FORMAT_NAME = "radarlabel-drive"
FORMAT_VERSION = 2
DRIVE_JSON = "drive.json"
SEQUENCES = {"drive": "", "calibration": "calib"}   # sequence -> folder under the drive ("" is the drive's own)
RADAR_DIR, LIDAR_DIR, TRUTH_DIR = "radar", "lidar", "truth"
CHUNK_RE = re.compile(r"^chunk_(\d{6})\.npz$")
SWEEP_RE = re.compile(r"^sweep_(\d{6})\.npz$")
TMP_SUFFIX = ".tmp"
# The parts a drive needs before it can be built: each importer writes one, and drive.json's
# "parts" lists those present. A simulated drive has all of them (and truth/).
PARTS = ("radar", "lidar", "rig")
# Version 2 stores every chirp: adc[f, loop, slot, rx, sample, iq] int16 (iq 0 = I, 1 = Q).
ADC_LAYOUT = "adc[f, loop, slot, rx, n, c]: loop of the TX order, chirp slot, receive channel, fast-time " \
             "sample, c = 0 in-phase (I), c = 1 quadrature (Q)"
# Version 1 stored the paper radar's one snapshot: adc[f, n, k, c] with 1024 samples and 32 RX.
V1_ADC_SHAPE = (1024, 32, 2)
# drive.json's "calibration" when a real drive has no calibration sequence in calib/.
NO_CALIBRATION = "none"

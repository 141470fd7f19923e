"""The on-disk drive format (docs/drive-format.md): the one entrance to its layout
(store.drive_layout), writer (store.drive_writer), reader (store.drive_reader) and validator
(store.drive_validate).

A drive folder holds what a recorder writes: raw radar ADC chunks (50 Hz, radar clock), LiDAR
sweeps (10 Hz, LiDAR clock), a calibration sequence in calib/ with the same layout, and
drive.json, which is written last and marks the recording complete. The simulator also writes
truth/ (read only through sim.truth). The pipeline reads a drive through `open_drive` and checks
one with `validate_drive`; this package imports nothing from the simulator, so a real rig's
converter can use it as well.
"""
from __future__ import annotations

from store.drive_layout import (
    ADC_LAYOUT,
    CHUNK_RE,
    DRIVE_JSON,
    FORMAT_NAME,
    FORMAT_VERSION,
    LIDAR_DIR,
    NO_CALIBRATION,
    PARTS,
    RADAR_DIR,
    SEQUENCES,
    SWEEP_RE,
    TMP_SUFFIX,
    TRUTH_DIR,
)
from store.drive_reader import Drive, LidarSweep, LidarSweeps, Recording, numbered_files, open_drive
from store.drive_validate import Problem, drive_parts, validate_drive
from store.drive_writer import DriveWriter, check_radar_chunk, write_json, write_npz, write_radar_chunk_file
from store.radar_chunks import frame_shape, radar_profile_of

__all__ = ["open_drive", "validate_drive", "Drive", "Recording", "LidarSweep", "LidarSweeps", "numbered_files",
           "Problem", "DriveWriter", "write_npz", "write_json", "FORMAT_NAME", "FORMAT_VERSION", "DRIVE_JSON",
           "SEQUENCES", "ADC_LAYOUT", "RADAR_DIR", "LIDAR_DIR", "TRUTH_DIR", "CHUNK_RE", "SWEEP_RE", "TMP_SUFFIX",
           "PARTS", "NO_CALIBRATION", "drive_parts", "check_radar_chunk", "write_radar_chunk_file", "frame_shape",
           "radar_profile_of"]

"""Synthetic drives: scenes and traffic, FMCW radar ADC, spinning LiDAR, clocks, calibration
targets, truth, and the on-disk drive format (docs/sim.md, docs/drive-format.md).

Import submodules explicitly; this package imports nothing heavy by itself. The pipeline may
import `sim.driveformat` only; `sim.truth` is for evaluation and oracle code.
"""

"""Synthetic drives: scenes and traffic, FMCW radar ADC, spinning LiDAR, clocks, calibration
targets and truth (docs/sim.md). The simulator writes drives with store.drive, the same writer a
real recording's importer uses. The pipeline never imports sim/; `sim.truth` is for evaluation
and oracle code (tests/test_layers.py keeps the list).
"""

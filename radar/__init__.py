"""Radar signal processing: range/azimuth FFT, MUSIC, polar <-> Cartesian BEV, the BEV grid.
Layer 2: imports geometry only (docs/architecture.md). Radar images on disk are store's.
"""

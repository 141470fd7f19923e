"""Radar signal processing: range/azimuth FFT, MUSIC, polar <-> Cartesian BEV, the BEV grid.

This package depends on no other package of ours (see docs/conventions.md).
"""

"""The paper radar's parameters (Table 1) and its ADC signal contract.

These are the numbers of one radar, the simulator's default; radar.profile.paper_profile() is
built from them. A drive's own radar is its radar profile (radar/profile.py,
docs/radar-profile.md), which the DSP takes wherever a frame is not the paper radar's.
"""
from __future__ import annotations

import math

SPEED_OF_LIGHT = 299_792_458.0  # m/s

N_SAMPLES = 1024          # fast-time ADC samples per chirp
N_CHANNELS = 32           # receive channels, half-wavelength spacing, k grows to the left
RANGE_RESOLUTION = 0.15   # m per range bin: r = RANGE_RESOLUTION * bin
MAX_RANGE = RANGE_RESOLUTION * N_SAMPLES  # 153.6 m
CARRIER_HZ = 77e9
WAVELENGTH = SPEED_OF_LIGHT / CARRIER_HZ  # ~3.89 mm
BANDWIDTH_HZ = SPEED_OF_LIGHT / (2.0 * RANGE_RESOLUTION)  # 1 GHz
FRAME_RATE_HZ = 50.0
AZIMUTH_FOV = (-math.pi / 2.0, math.pi / 2.0)
# Rayleigh resolution of a 32-element half-wavelength array at boresight: 2/N rad = 3.58 deg (paper: 3.7 deg).
AZIMUTH_RESOLUTION_RAD = 2.0 / N_CHANNELS

ADC_SHAPE = (N_SAMPLES, N_CHANNELS)
ADC_DTYPE = "complex64"

"""The one place where a recorded rig's raw frames are mapped onto our ADC contract.

Contract (docs/conventions.md): ``adc[n, k]`` with a point scatterer contributing
``exp(+j 2 pi (r / 0.15) n / 1024) * exp(+j pi k sin(phi))``: the beat frequency is positive
and grows with range, and channel k grows to the left. A rig may differ in two signs; two
flags cover all four cases:

- ``conjugate=True``: both ramps run the other way (I and Q swapped or Q negated, or the
  opposite mixer sign).
- ``reverse_channels=True``: the azimuth ramp alone runs the other way (the rig numbers its
  channels from the left, so k grows to the right).
- both flags: the range ramp alone runs the other way (a negative beat frequency, or fast
  time stored in reverse).

Conjugation flips both phase ramps; reversing the channel order flips the azimuth ramp only
(up to a constant phase, which no image depends on). Together they flip the range ramp alone.
How to tell: with a corner reflector ahead and to the left of the radar, the data-fft peak
must appear at the reflector's true range and at positive azimuth.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from radar.validate import check_adc


def adapt_adc(raw: ArrayLike, reverse_channels: bool = False, conjugate: bool = False) -> np.ndarray:
    """A rig's (1024, 32) complex frame mapped onto the ADC contract; checked like any frame."""
    adc = check_adc(raw)
    if conjugate:
        adc = np.conj(adc)
    if reverse_channels:
        adc = adc[:, ::-1]
    return np.ascontiguousarray(adc)

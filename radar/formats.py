"""The paper's four radar formats (Sec. 3.1) from one raw ADC frame.

| format     | grid                                   | how                                     |
|------------|----------------------------------------|-----------------------------------------|
| data-fft   | polar: range bins x azimuth columns    | range FFT + azimuth DFT (radar.fft)     |
| data-music | polar                                  | range FFT + MUSIC per bin (radar.music) |
| img-fft    | Cartesian BEV grid (radar.grid.BEVGrid)| data-fft resampled (radar.polar)        |
| img-music  | Cartesian BEV grid                     | data-music resampled                    |

Values are 10 log10(power) shifted so each image's maximum is 0 dB, floored at
radar.scale.FLOOR_DB (-120 dB); an all-zero frame gives all-floor images. The MUSIC
pseudo-spectrum of each range bin is scaled so its peak equals that bin's FFT peak power:
MUSIC decides where the power of a range bin lies in azimuth, the FFT how much there is.
`compute_all` shares the range FFT, the azimuth DFT and MUSIC between the formats.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from radar.fft import azimuth_power, range_fft
from radar.grid import DEFAULT_RESOLUTION, BEVGrid, PolarGrid
from radar.music import MusicConfig, MusicResult, music
from radar.polar import to_cartesian
from radar.profile import RadarProfile
from radar.scale import FLOOR_DB, power_to_db
from radar.validate import check_adc
from radar.virtual_array import check_cube, loop_snapshots, virtual_range_spectrum

FORMATS = ("data-fft", "data-music", "img-fft", "img-music")
POLAR_FORMATS = ("data-fft", "data-music")
CARTESIAN_FORMATS = ("img-fft", "img-music")


@dataclass
class RadarImage:
    """One radar image and its axes (polar: range_m per row, azimuth_rad per column;
    Cartesian: x_m per row, y_m per column, all float64 metres / radians)."""

    format: str
    image: np.ndarray                        # float32, dB, max 0 (all FLOOR_DB for no power)
    range_m: np.ndarray | None = None
    azimuth_rad: np.ndarray | None = None
    x_m: np.ndarray | None = None
    y_m: np.ndarray | None = None
    floor_db: float = FLOOR_DB
    meta: dict = field(default_factory=dict)

    @property
    def polar(self) -> bool:
        return self.format in POLAR_FORMATS

    def axes(self) -> dict[str, np.ndarray]:
        names = ("range_m", "azimuth_rad") if self.polar else ("x_m", "y_m")
        return {n: getattr(self, n) for n in names}

    def peak(self) -> dict:
        """The brightest pixel: indices, value and position (degrees only in this summary)."""
        r, c = np.unravel_index(int(np.argmax(self.image)), self.image.shape)
        out = {"row": int(r), "col": int(c), "value_db": float(self.image[r, c])}
        axes = self.axes()   # range_m, azimuth_rad or x_m, y_m: whichever the image has
        if self.polar:
            out["range_m"] = float(axes["range_m"][r])
            out["azimuth_deg"] = math.degrees(float(axes["azimuth_rad"][c]))
        else:
            out["x_m"] = float(axes["x_m"][r])
            out["y_m"] = float(axes["y_m"][c])
        return out


def grids(resolution: float = DEFAULT_RESOLUTION, profile: RadarProfile | None = None) -> tuple[BEVGrid, PolarGrid]:
    """The BEV grid at `resolution` and the polar grid that covers it with `profile`'s range bins
    (the paper radar's without a profile)."""
    bev = BEVGrid(float(resolution))
    if profile is None:
        return bev, PolarGrid.covering(bev)
    return bev, PolarGrid.covering(bev, range_resolution=profile.range_resolution_m,
                                   max_bins=profile.samples_per_chirp)


def _normalised(adc: np.ndarray) -> np.ndarray:
    """Frame divided by its largest magnitude: every output is scale-invariant, and this keeps
    float32 power far from overflow and underflow whatever the rig's ADC units."""
    peak = float(np.abs(adc).max())
    return adc if peak == 0.0 else adc * np.float32(1.0 / peak)


MUSIC_SNAPSHOTS = ("integrated", "loops")


class _Frame:
    """Lazily computed, shared intermediate results of one frame.

    Without a profile the frame is the paper radar's (1024, 32) snapshot (radar/params.py);
    with one it is the cube (loops, slots, rx, samples) of every chirp (radar/virtual_array.py)."""

    def __init__(self, adc: np.ndarray, resolution: float, music_config: MusicConfig | None,
                 azimuth_window: str | None, music_impl: Callable[..., MusicResult],
                 profile: RadarProfile | None = None, music_snapshots: str = "integrated") -> None:
        if music_snapshots not in MUSIC_SNAPSHOTS:
            raise ValueError(f"music_snapshots must be one of {', '.join(MUSIC_SNAPSHOTS)}, got {music_snapshots!r}")
        self.bev, self.polar = grids(resolution, profile)
        self.profile = profile
        if profile is None:
            self.adc = _normalised(check_adc(adc))
            self.positions: tuple[float, ...] | None = None
            n_elements = self.adc.shape[1]
        else:
            self.adc = _normalised(check_cube(adc, profile))
            self.positions = tuple(float(v) for v in profile.azimuth_positions)
            n_elements = profile.n_azimuth
        self.cfg = music_config if music_config is not None else MusicConfig.for_elements(n_elements)
        self.window = azimuth_window
        self.music_impl = music_impl
        self.music_snapshots = music_snapshots
        self._cache: dict[str, object] = {}

    def _get(self, key: str, fn: Callable[[], Any]) -> Any:
        if key not in self._cache:
            self._cache[key] = fn()
        return self._cache[key]

    def range_spec(self) -> np.ndarray:
        prof = self.profile
        if prof is None:
            return self._get("range", lambda: range_fft(self.adc, self.polar.n_range))
        return self._get("range", lambda: virtual_range_spectrum(self.adc, prof, self.polar.n_range))

    def _music_input(self) -> np.ndarray:
        if self.profile is not None and not self.profile.is_uniform_linear:
            raise ValueError(f"radar profile {self.profile.name!r}: MUSIC needs a filled half-wavelength "
                             f"azimuth array, this one has elements at p_y = {list(self.positions or ())}; "
                             "the FFT formats (data-fft, img-fft) work on any array")
        prof = self.profile
        if prof is not None and self.music_snapshots == "loops" and prof.n_loops > 1:
            return self._get("loops", lambda: loop_snapshots(self.adc, prof, self.polar.n_range))
        return self.range_spec()

    def fft_power(self) -> np.ndarray:
        return self._get("fft_power", lambda: azimuth_power(self.range_spec(), self.polar, self.window,
                                                            self.positions))

    def music_power(self) -> np.ndarray:
        def run() -> np.ndarray:
            res = self.music_impl(self._music_input(), self.polar, self.cfg)
            self._cache["music_order"] = res.order
            fft = self.fft_power()
            power = res.pseudo * fft.max(axis=1, keepdims=True)
            # Noise floor: MUSIC has no power of its own outside its peaks, and an order-0 row
            # (no source found) is flat. Both are set to the frame's noise level, the median of
            # the FFT power (most polar pixels hold only noise), so a noise-only bin reads as
            # noise and not as a bright ring at its FFT peak (docs/radar-dsp.md).
            floor = np.float32(np.median(fft))
            power[res.order == 0] = floor
            np.maximum(power, floor, out=power)
            return power
        return self._get("music_power", run)

    def polar_db(self, kind: str) -> np.ndarray:
        src = self.fft_power if kind == "fft" else self.music_power
        return self._get(f"db_{kind}", lambda: power_to_db(src()))

    def image(self, fmt: str) -> RadarImage:
        kind = "fft" if fmt.endswith("fft") else "music"
        meta: dict[str, Any] = {"resolution_m": self.bev.resolution} if fmt in CARTESIAN_FORMATS else {}
        if kind == "music":
            self.music_power()
            meta["music_order"] = self._cache["music_order"]
        if fmt in POLAR_FORMATS:
            return RadarImage(fmt, self.polar_db(kind), range_m=self.polar.range_m,
                              azimuth_rad=self.polar.azimuth_rad, meta=meta)
        img = to_cartesian(self.polar_db(kind), self.bev, self.polar)
        return RadarImage(fmt, img, x_m=self.bev.x_m, y_m=self.bev.y_m, meta=meta)


def _check_format(fmt: str) -> str:
    if fmt not in FORMATS:
        raise ValueError(f"unknown radar format {fmt!r}; choose one of {', '.join(FORMATS)}")
    return fmt


def compute_format(adc: np.ndarray, fmt: str, resolution: float = DEFAULT_RESOLUTION, *,
                   music_config: MusicConfig | None = None,
                   azimuth_window: str | None = None,
                   music_impl: Callable[..., MusicResult] = music,
                   profile: RadarProfile | None = None, music_snapshots: str = "integrated") -> RadarImage:
    """One format of one frame; computes only what that format needs.

    The frame is the paper radar's (1024, 32) complex snapshot, or with `profile` the complex
    cube (loops, slots, rx, samples) of that radar. `music_config` defaults to
    MusicConfig.for_elements of the azimuth row. `music_snapshots="loops"` gives MUSIC one
    snapshot per loop instead of the loops' coherent sum. `azimuth_window`: optional taper of the
    azimuth DFT (a scipy.signal.get_window name). `music_impl`: radar.music.music, or
    music_loop for the benchmark baseline.
    """
    _check_format(fmt)
    return _Frame(adc, resolution, music_config, azimuth_window, music_impl, profile, music_snapshots).image(fmt)


def compute_all(adc: np.ndarray, resolution: float = DEFAULT_RESOLUTION, *,
                music_config: MusicConfig | None = None,
                azimuth_window: str | None = None,
                music_impl: Callable[..., MusicResult] = music,
                profile: RadarProfile | None = None, music_snapshots: str = "integrated") -> dict[str, RadarImage]:
    """All four formats of one frame, sharing the range FFT, the azimuth DFT and MUSIC."""
    frame = _Frame(adc, resolution, music_config, azimuth_window, music_impl, profile, music_snapshots)
    return {fmt: frame.image(fmt) for fmt in FORMATS}

"""The radar profile: what a drive's radar is, instead of module constants (docs/radar-profile.md).

A profile holds the chirp (samples per chirp, complex sample rate, slope, start frequency), the
frame (TX order of the chirps of one loop, loops per frame, chirp period, frame period) and the
virtual array: one element per (TX, RX) pair with its position in half-wavelengths in the radar
frame, p_y growing to the left and p_z up. A target at azimuth phi gives element p the phase
exp(+j*pi*p_y*sin(phi)), and range r adds the beat frequency 2*slope*r/c on every complex sample.

Everything else is derived: the range resolution c*fs/(2*S*N), the maximum range c*fs/(2*S)
(complex sampling), the azimuth row and whether it is a uniform linear array (MUSIC needs one),
and its Rayleigh resolution 2/N_az rad at boresight.

The paper's radar (Table 1) is one profile, `paper_profile()`, the simulator's default; boards
(`awr1843boost`, `iwr1443boost`) ship as YAML files in radar/boards/ and a user may pass their own.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml

from radar.params import CARRIER_HZ, FRAME_RATE_HZ, N_CHANNELS, N_SAMPLES, RANGE_RESOLUTION, SPEED_OF_LIGHT

__all__ = ["VirtualElement", "RadarProfile", "paper_profile", "board_array", "BOARDS_DIR", "ProfileError"]

BOARDS_DIR = Path(__file__).resolve().parent / "boards"


class ProfileError(ValueError):
    """A radar profile or board file that cannot describe a radar (the message says why)."""


@dataclass(frozen=True)
class VirtualElement:
    """One virtual element: the chirp slot's TX and the RX that form it, and where it sits."""

    tx: int
    rx: int
    p_y: float      # half-wavelengths, +y to the left
    p_z: float = 0.0  # half-wavelengths, up

    def as_dict(self) -> dict[str, float | int]:
        return {"tx": self.tx, "rx": self.rx, "p_y": self.p_y, "p_z": self.p_z}


@dataclass(frozen=True)
class RadarProfile:
    """A radar's chirp, frame and virtual array (module docstring)."""

    name: str
    samples_per_chirp: int
    sample_rate_hz: float          # complex samples per second
    slope_hz_per_s: float
    start_freq_hz: float
    frame_period_s: float
    tx_order: tuple[int, ...]      # the TX of each chirp of one loop (TDM-MIMO)
    n_loops: int                   # loops of tx_order per frame
    n_rx: int
    chirp_period_s: float          # start to start of consecutive chirps (idle + ramp)
    elements: tuple[VirtualElement, ...] = field(default=())

    def __post_init__(self) -> None:
        problems = []
        if self.samples_per_chirp < 8:
            problems.append(f"samples_per_chirp {self.samples_per_chirp} < 8")
        for what in ("sample_rate_hz", "slope_hz_per_s", "start_freq_hz", "frame_period_s", "chirp_period_s"):
            v = getattr(self, what)
            if not (math.isfinite(v) and v > 0):
                problems.append(f"{what} must be a positive number, got {v}")
        if not self.tx_order:
            problems.append("tx_order is empty")
        if self.n_loops < 1 or self.n_rx < 1:
            problems.append(f"n_loops ({self.n_loops}) and n_rx ({self.n_rx}) must be >= 1")
        if not self.elements:
            problems.append("the virtual array has no element")
        slots = set(self.tx_order)
        for e in self.elements:
            if e.tx not in slots or not 0 <= e.rx < self.n_rx:
                problems.append(f"element {e.as_dict()} names a TX not in tx_order {list(self.tx_order)} "
                                f"or an RX outside 0..{self.n_rx - 1}")
                break
        pairs = [(e.tx, e.rx) for e in self.elements]
        if len(set(pairs)) != len(pairs):
            problems.append("two elements share one (tx, rx) pair")
        if problems:
            raise ProfileError(f"radar profile {self.name!r}: " + "; ".join(problems))

    # ---- derived numbers
    @property
    def range_resolution_m(self) -> float:
        return SPEED_OF_LIGHT * self.sample_rate_hz / (2.0 * self.slope_hz_per_s * self.samples_per_chirp)

    @property
    def max_range_m(self) -> float:
        """Complex sampling: beat frequencies up to fs are unambiguous."""
        return self.range_resolution_m * self.samples_per_chirp

    @property
    def sampled_bandwidth_hz(self) -> float:
        return self.slope_hz_per_s * self.samples_per_chirp / self.sample_rate_hz

    @property
    def carrier_hz(self) -> float:
        """Centre of the sampled sweep: the frequency the array's phases are taken at."""
        return self.start_freq_hz + 0.5 * self.sampled_bandwidth_hz

    @property
    def wavelength_m(self) -> float:
        return SPEED_OF_LIGHT / self.carrier_hz

    @property
    def n_chirps(self) -> int:
        return len(self.tx_order) * self.n_loops

    @cached_property
    def azimuth_indices(self) -> tuple[int, ...]:
        """Indices into `elements` of the azimuth row (p_z = 0), ordered by p_y, one per p_y."""
        row = sorted((e.p_y, i) for i, e in enumerate(self.elements) if e.p_z == 0.0)
        out, seen = [], set()
        for p, i in row:
            if p not in seen:
                seen.add(p)
                out.append(i)
        return tuple(out)

    @property
    def azimuth_positions(self) -> np.ndarray:
        """p_y of the azimuth row, in half-wavelengths, increasing (to the left)."""
        return np.array([self.elements[i].p_y for i in self.azimuth_indices], dtype=np.float64)

    @property
    def n_azimuth(self) -> int:
        return len(self.azimuth_indices)

    @property
    def is_uniform_linear(self) -> bool:
        """Whether the azimuth row is a filled half-wavelength ULA (what MUSIC's smoothing needs)."""
        p = self.azimuth_positions
        return len(p) >= 2 and bool(np.allclose(np.diff(p), 1.0))

    @property
    def azimuth_resolution_rad(self) -> float:
        """Rayleigh resolution at boresight of the azimuth row: 2 / (aperture in half-wavelengths + 1)."""
        p = self.azimuth_positions
        return 2.0 / (float(p[-1] - p[0]) + 1.0) if len(p) else math.nan

    def chirp_index(self, loop: int, slot: int) -> int:
        """Position of a chirp in the frame's chirp stream."""
        return loop * len(self.tx_order) + slot

    # ---- drive.json
    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "samples_per_chirp": self.samples_per_chirp,
                "sample_rate_hz": self.sample_rate_hz, "slope_hz_per_s": self.slope_hz_per_s,
                "start_freq_hz": self.start_freq_hz, "frame_period_s": self.frame_period_s,
                "tx_order": list(self.tx_order), "n_loops": self.n_loops, "n_rx": self.n_rx,
                "chirp_period_s": self.chirp_period_s,
                "elements": [e.as_dict() for e in self.elements],
                "derived": {"range_resolution_m": self.range_resolution_m, "max_range_m": self.max_range_m,
                            "carrier_hz": self.carrier_hz, "n_azimuth": self.n_azimuth,
                            "azimuth_resolution_deg": math.degrees(self.azimuth_resolution_rad),
                            "uniform_linear": self.is_uniform_linear}}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RadarProfile:
        """The inverse of as_dict (the `derived` part is recomputed, never read)."""
        try:
            elements = tuple(VirtualElement(int(e["tx"]), int(e["rx"]), float(e["p_y"]), float(e.get("p_z", 0.0)))
                             for e in d["elements"])
            return cls(name=str(d["name"]), samples_per_chirp=int(d["samples_per_chirp"]),
                       sample_rate_hz=float(d["sample_rate_hz"]), slope_hz_per_s=float(d["slope_hz_per_s"]),
                       start_freq_hz=float(d["start_freq_hz"]), frame_period_s=float(d["frame_period_s"]),
                       tx_order=tuple(int(t) for t in d["tx_order"]), n_loops=int(d["n_loops"]),
                       n_rx=int(d["n_rx"]), chirp_period_s=float(d["chirp_period_s"]), elements=elements)
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, ProfileError):
                raise
            raise ProfileError(f"radar profile is incomplete or malformed: {type(exc).__name__}: {exc}") from None

    def same_radar(self, other: RadarProfile, rtol: float = 1e-6) -> bool:
        """Whether two profiles give the same DSP (the name may differ)."""
        a, b = self.as_dict(), other.as_dict()
        for d in (a, b):
            d.pop("name")
            d.pop("derived")
        return _close(a, b, rtol)


def _close(a: Any, b: Any, rtol: float) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k], rtol) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y, rtol) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        return math.isclose(float(a), float(b), rel_tol=rtol)
    return bool(a == b)


def paper_profile() -> RadarProfile:
    """The paper's radar (Table 1): 1024 samples, 32 RX at half a wavelength, one TX, 0.15 m bins,
    50 Hz, 77 GHz at the centre of the sweep. The simulator's default profile."""
    fs = 20.0e6
    slope = SPEED_OF_LIGHT * fs / (2.0 * RANGE_RESOLUTION * N_SAMPLES)
    bandwidth = slope * N_SAMPLES / fs
    return RadarProfile(name="paper", samples_per_chirp=N_SAMPLES, sample_rate_hz=fs, slope_hz_per_s=slope,
                        start_freq_hz=CARRIER_HZ - 0.5 * bandwidth, frame_period_s=1.0 / FRAME_RATE_HZ,
                        tx_order=(0,), n_loops=1, n_rx=N_CHANNELS, chirp_period_s=N_SAMPLES / fs,
                        elements=tuple(VirtualElement(0, k, float(k)) for k in range(N_CHANNELS)))


def board_array(board: str | Path) -> dict[str, Any]:
    """The antenna description of a board: a shipped name (radar/boards/NAME.yaml) or a YAML file.

    The YAML holds `name`, `n_rx` and `elements`, a list of {tx, rx, p_y, p_z} in half-wavelengths
    in the radar frame (docs/radar-profile.md)."""
    path = Path(board)
    if not path.suffix:
        path = BOARDS_DIR / f"{board}.yaml"
        if not path.is_file():
            known = ", ".join(sorted(p.stem for p in BOARDS_DIR.glob("*.yaml")))
            raise ProfileError(f"unknown board {board!r} (shipped boards: {known}; or pass a YAML file)")
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ProfileError(f"{path}: cannot read the board file ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("elements"), list) or "n_rx" not in data:
        raise ProfileError(f"{path}: a board file needs `n_rx` and a list of `elements` ({{tx, rx, p_y, p_z}})")
    return data

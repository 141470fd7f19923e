"""A sensor rig: its true (secret) mounts, its radar's fixed artefacts, and per-drive clocks.

Everything here is a pure function of the rig id (mounts, artefacts) or of the drive seed
(clock offset, LiDAR phase), so two drives of one rig share the same leakage pattern and the
same true extrinsics, as one physical vehicle would.

The artefacts are what makes a real corner radar's noise not shift-invariant:
* Tx->Rx leakage: a strong return at the first range bins (< 0.4 m) with a fixed, non-plane-wave
  channel profile (coupling through the radome and the PCB), the same in every frame;
* its phase-noise skirt: noise that falls off with range from the leakage, coherent across
  channels with the leakage's channel profile, new in every frame but with fixed statistics;
* mount clutter: a few fixed weak reflections from the bumper fascia and the bracket
  (0.4..2.5 m, fixed azimuths, fixed phases);
* a per-RX DC offset and per-RX gain/phase errors of the receive chain, and (several TX) per-TX
  gain/phase errors of the transmit chain.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import asdict, dataclass

import numpy as np

from geometry.frames import pose_matrix
from sim.radar_model import RadarConfig
from sim.radar_synthesis import element_grid

NOMINAL_RADAR = {"x": 3.75, "y": 0.85, "z": 0.50, "roll": 0.0, "pitch": 0.0, "yaw": math.radians(45.0)}
NOMINAL_LIDAR = {"x": 1.30, "y": 0.0, "z": 1.95, "roll": 0.0, "pitch": 0.0, "yaw": 0.0}


@dataclass(frozen=True)
class Mount:
    x: float
    y: float
    z: float
    roll: float
    pitch: float
    yaw: float

    def matrix(self) -> np.ndarray:
        """T_ego_sensor: maps sensor-frame points into the ego frame."""
        return pose_matrix(self.x, self.y, self.z, self.roll, self.pitch, self.yaw)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["yaw_deg"] = math.degrees(self.yaw)
        return d


NOMINAL_RADAR_MOUNT = Mount(**NOMINAL_RADAR)
NOMINAL_LIDAR_MOUNT = Mount(**NOMINAL_LIDAR)


def stable_seed(*parts) -> int:
    """A 63-bit seed from strings/ints, stable across Python runs (unlike hash())."""
    h = hashlib.sha256("\x1f".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1


class RigArtefacts:
    """Fixed radar artefacts of one rig, in volts at the ADC input (see module docstring), sized
    from the radar profile of `config`: per RX (receive chain, DC), per TX (transmit chain, the
    TX's own leakage coupling), per virtual element (the fixed pattern), in the drive format's
    frame layout (slots, rx, samples)."""

    LEAK_RANGES_M = (0.05, 0.18, 0.33)

    def __init__(self, seed: int, config: RadarConfig = RadarConfig()):
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0xA27E]))
        self.config = config
        prof = config.profile
        ns, nrx, txs = prof.samples_per_chirp, prof.n_rx, sorted(set(prof.tx_order))
        sig_c2 = config.noise_power_v2          # thermal noise per complex sample (V^2)
        n = np.arange(ns)
        k = np.arange(nrx)
        # Receive chain errors: ~0.25 dB and ~2 deg rms per RX.
        self.rx_gain = ((1.0 + 0.03 * rng.standard_normal(nrx))
                        * np.exp(1j * np.radians(2.0) * rng.standard_normal(nrx)))
        # Leakage channel profile per TX: smooth phase curvature over the RX plus ripple, +-25 %.
        half = max((nrx - 1) / 2.0, 0.5)
        kk = (k - half) / half
        leak = {}
        for tx in txs:
            phase = rng.uniform(-np.pi, np.pi) + rng.uniform(1.0, 3.0) * kk ** 2 + 0.4 * rng.standard_normal(nrx)
            leak[tx] = (1.0 + 0.25 * rng.standard_normal(nrx)) * np.exp(1j * phase)
        self.leak_profile = np.stack([leak[tx] for tx in prof.tx_order])          # (slots, rx)
        # Transmit chain errors (several TX only; their own stream keeps one-TX rigs as they were):
        # ~0.25 dB and ~3 deg rms per TX, what TI's per-TX phase-shifter calibration leaves.
        if len(txs) > 1:
            trng = np.random.default_rng(np.random.SeedSequence([seed, 0xA27E, 1]))
            tx_err = dict(zip(txs, (1.0 + 0.03 * trng.standard_normal(len(txs)))
                              * np.exp(1j * np.radians(3.0) * trng.standard_normal(len(txs))), strict=True))
            self.element_gain = np.stack([tx_err[tx] * self.rx_gain for tx in prof.tx_order])
        else:
            self.element_gain = np.stack([self.rx_gain for _ in prof.tx_order])
        leak_db = 30.0                            # per-sample power over thermal noise
        amps = np.array([1.0, 0.35, 0.15]) * math.sqrt(10 ** (leak_db / 10) * sig_c2)
        dr = prof.range_resolution_m
        fixed = np.zeros((len(prof.tx_order), nrx, ns), dtype=np.complex128)
        for r, a in zip(self.LEAK_RANGES_M, amps, strict=True):
            ph = rng.uniform(0, 2 * np.pi)
            fixed += ((a * np.exp(1j * ph) * np.exp(2j * np.pi * (r / dr) * n / ns))[None, None, :]
                      * self.leak_profile[:, :, None])
        # Mount clutter: 6 fixed reflections, processed SNR 15..35 dB, seen by every element.
        p_y = element_grid(prof)[:, :, 0]
        self.mount_clutter = []
        for _ in range(6):
            r = float(rng.uniform(0.4, 2.5))
            phi = float(rng.uniform(-np.radians(75), np.radians(75)))
            snr = 10 ** (rng.uniform(15.0, 35.0) / 10)
            a = math.sqrt(snr / config.processing_gain * sig_c2) * np.exp(1j * rng.uniform(0, 2 * np.pi))
            fixed += ((a * np.exp(2j * np.pi * (r / dr) * n / ns))[None, None, :]
                      * np.exp(1j * np.pi * p_y * math.sin(phi))[:, :, None] * self.element_gain[:, :, None])
            self.mount_clutter.append((r, phi, 10 * math.log10(snr)))
        # DC offset per RX: 2..8 LSB.
        lsb = config.volts_per_lsb
        self.dc = rng.uniform(2.0, 8.0, nrx) * lsb * np.exp(1j * rng.uniform(0, 2 * np.pi, nrx))
        fixed += self.dc[None, :, None]
        self.fixed_adc = fixed.astype(np.complex64)           # (slots, rx, samples)
        # Phase-noise skirt: per-bin power (after the range FFT) relative to the thermal floor,
        # P(b) = P0 / (1 + (b / b0)^2), two-sided around the leakage at bin 0.
        b = np.arange(ns)
        bb = np.minimum(b, ns - b).astype(np.float64)
        self.skirt_p0 = 3.8
        self.skirt_b0 = 3.0
        rel = self.skirt_p0 / (1.0 + (bb / self.skirt_b0) ** 2)
        self._skirt_amp = np.sqrt(rel * ns * sig_c2)

    def skirt(self, rng: np.random.Generator) -> np.ndarray:
        """One frame of phase-noise skirt (loops, slots, rx, samples) complex64, new in every chirp."""
        prof = self.config.profile
        lo, sl, ns = prof.n_loops, len(prof.tx_order), prof.samples_per_chirp
        y = ((rng.standard_normal((lo * sl, ns)) + 1j * rng.standard_normal((lo * sl, ns)))
             * (self._skirt_amp / math.sqrt(2)))
        x = np.fft.ifft(y, axis=-1).reshape(lo, sl, 1, ns)
        return (x * self.leak_profile[None, :, :, None]).astype(np.complex64)

    def frame_component(self, rng: np.random.Generator) -> np.ndarray:
        """What the rig adds to every frame: the fixed pattern plus a fresh skirt."""
        return self.fixed_adc[None] + self.skirt(rng)


@dataclass
class Rig:
    """One physical sensor rig: id, true mounts and radar artefacts."""

    rig_id: str
    radar_mount: Mount
    lidar_mount: Mount
    artefacts: RigArtefacts

    @classmethod
    def from_id(cls, rig_id: str, config: RadarConfig = RadarConfig()) -> "Rig":
        seed = stable_seed("rig", rig_id)
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x3017]))
        nr, nl = NOMINAL_RADAR, NOMINAL_LIDAR
        radar = Mount(nr["x"] + float(np.clip(rng.normal(0, 0.03), -0.08, 0.08)),
                      nr["y"] + float(np.clip(rng.normal(0, 0.03), -0.08, 0.08)),
                      nr["z"] + float(np.clip(rng.normal(0, 0.01), -0.03, 0.03)),
                      0.0, 0.0, nr["yaw"] + math.radians(float(rng.uniform(-2.0, 2.0))))
        lidar = Mount(nl["x"] + float(np.clip(rng.normal(0, 0.03), -0.08, 0.08)),
                      nl["y"] + float(np.clip(rng.normal(0, 0.03), -0.08, 0.08)),
                      nl["z"] + float(np.clip(rng.normal(0, 0.01), -0.03, 0.03)),
                      0.0, 0.0, nl["yaw"] + math.radians(float(rng.uniform(-1.0, 1.0))))
        return cls(rig_id, radar, lidar, RigArtefacts(seed, config))

    @property
    def T_ego_radar(self) -> np.ndarray:
        return self.radar_mount.matrix()

    @property
    def T_ego_lidar(self) -> np.ndarray:
        return self.lidar_mount.matrix()


@dataclass(frozen=True)
class Clocks:
    """Per-drive clocks. The radar clock is true time; LiDAR clock = true time + offset."""

    lidar_offset_s: float     # LiDAR clock minus radar clock (constant over the drive)
    lidar_phase_s: float      # first sweep start relative to the first radar frame, [0, 0.1)

    @classmethod
    def draw(cls, seed: int) -> "Clocks":
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xC10C]))
        off = float(rng.uniform(0.020, 0.080)) * (1.0 if rng.random() < 0.5 else -1.0)
        return cls(off, float(rng.uniform(0.0, 0.1)))

    def radar_clock(self, t_true: np.ndarray | float) -> np.ndarray:
        """Radar-clock times of true times (the radar clock is true time)."""
        return np.asarray(t_true, dtype=np.float64)

    def lidar_clock(self, t_true: np.ndarray | float) -> np.ndarray:
        """LiDAR-clock times of true times: a constant offset."""
        return np.asarray(t_true, dtype=np.float64) + self.lidar_offset_s

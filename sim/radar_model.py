"""FMCW corner-radar ADC synthesis with a physical link budget (docs/sim.md).

The radar is a radar profile (radar/profile.py, `RadarConfig.profile`; sim/radar_profiles.py
names the ones the simulator ships). A point scatterer at slant range r and array direction
cosine u = y / r (= sin(azimuth) in the horizontal plane) adds, on every chirp of the frame and
every virtual element (p_y, p_z), its beat tone at 2 S r / c, its carrier phase 4 pi r / lambda
and the element phase exp(j pi (p_y u + p_z w)), its range advancing with its radial speed from
chirp to chirp (sim/radar_synthesis.py). For the paper radar (one chirp, 32 RX) that is
    a * exp(j 2 pi (r / 0.15) n / 1024) * exp(j pi k u)
on adc[n, k] (radar/params.py). Each chirp is one matrix product (N x S range phasors) @
(diag(a) (S x elements) element phasors).

Amplitudes come from the radar equation, P_r = P_t G(phi)^2 G_el(eps)^2 lambda^2 sigma /
((4 pi)^3 R^4), in watts at the receiver input of one channel, against thermal noise k T0 B F
over the IF bandwidth B (= the profile's complex sample rate). They are expressed in volts at the ADC
input through a receiver gain chosen so the thermal noise is `noise_std_lsb` LSB per I/Q
component; the frame is then quantised to int16 like a real capture. What a scene contributes:

* vehicles: scattering centres on the visible faces (specular lobe + diffuse part), the visible
  corners and the wheel houses; one Swerling-1 (exponential power) draw per frame and vehicle,
  a uniform random phase per centre;
* barriers and walls: centres every `surface_step` m along the face toward the radar,
  strongest near normal incidence, plus guardrail posts / barrier joints; poles; clutter;
* trihedral reflectors: peak RCS 4 pi a^4 / (3 lambda^2), a wide angular response, no
  fluctuation (their phase is the geometric 4 pi R / lambda);
* occlusion: a centre whose line of sight crosses another object is attenuated by that
  object's power transmission (a car: -20 dB);
* multipath ghosts via barriers and walls: the mirror image of each vehicle centre across the
  reflecting face (double bounce, |Gamma|^4) and the single-bounce path arriving from the
  mirror direction (|Gamma|^2, range half way);
* the rig's fixed artefacts (sim/rig.py): Tx->Rx leakage and its phase-noise skirt at the first
  range bins, fixed mount clutter, per-channel DC and gain/phase errors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from geometry.boxes import box_corners
from geometry.frames import invert
from radar.params import CARRIER_HZ
from radar.profile import RadarProfile, paper_profile
from sim.radar_occlusion import segments_blocked
from sim.radar_scatterers import (
    DIRECT,
    GHOST_DOUBLE,
    GHOST_SINGLE,
    POINT_RCS,
    SURFACES,
    TRANSMISSION,
    VEHICLE_RCS,
    Scatterers,
    Visibility,
    hash_jitter,
    range_rate,
    trihedral_peak_rcs,
    vehicle_visibility,
)
from sim.radar_synthesis import naive_synthesize, quantize, synthesize_adc, synthesize_cube
from sim.world import (
    BARRIER,
    CAR,
    CONCRETE,
    OTHER,
    POLE,
    REFLECTOR,
    VEHICLE,
    WALL,
    WorldSnapshot,
    cuboids_to_frame,
    ego_matrix,
)

BOLTZMANN = 1.380649e-23
T0_K = 290.0


@dataclass(frozen=True)
class RadarConfig:
    """Link-budget and receiver numbers of one simulated radar (docs/sim.md gives the reasons for
    each); the chirp, the frame and the array are `profile`'s (the paper radar by default,
    sim.radar_profiles.radar_config builds the others)."""

    tx_power_dbm: float = 12.0
    element_gain_dbi: float = 8.0         # Tx and each Rx element at boresight
    pattern_exponent: float = 1.2         # one-way G(phi) = G0 cos(phi)^q
    elevation_half_power_deg: float = 12.0  # one-way half-power half-width in elevation
    noise_figure_db: float = 13.0
    system_loss_db: float = 4.0           # two-way bumper fascia/radome 2 dB + feed lines 2 dB
    noise_std_lsb: float = 4.0            # thermal noise per I/Q component, in ADC LSB
    full_scale_v: float = 1.0             # ADC input for code 32767
    max_range_m: float = 150.0            # the IF anti-alias filter ends the useful range
    surface_step_m: float = 0.3           # spacing of centres along barriers and walls
    prune_snr_db: float = -10.0           # centres below this processed SNR are dropped
    visible_snr_db: float = 12.0          # truth flag: processed SNR of a vehicle
    reflector_edge_m: float = 0.10
    reflector_half_power_deg: float = 20.0
    fluctuation: str = "swerling1"        # or "none"
    range_doppler: bool = True            # FMCW range-Doppler coupling: r_apparent = r + rdot f_c / S
    occlusion: bool = True
    ghosts: bool = True
    ghost_max_range_m: float = 40.0
    artefacts: bool = True
    profile: RadarProfile = field(default_factory=paper_profile)

    # ---- derived numbers
    @property
    def sample_rate_hz(self) -> float:
        """Complex baseband sample rate: the IF (noise) bandwidth."""
        return self.profile.sample_rate_hz

    @property
    def wavelength(self) -> float:
        return self.profile.wavelength_m

    @property
    def chirp_sampling_s(self) -> float:
        """Duration of one chirp's samples, i.e. the used part of the ramp."""
        return self.profile.samples_per_chirp / self.sample_rate_hz

    @property
    def slope_hz_per_s(self) -> float:
        return self.profile.slope_hz_per_s

    @property
    def range_doppler_s(self) -> float:
        """f_c / S: a scatterer with range rate rdot (m/s) appears rdot * this further away."""
        return self.profile.carrier_hz / self.slope_hz_per_s

    @property
    def noise_power_w(self) -> float:
        """Thermal noise per complex sample and channel at the receiver input, k T0 B F."""
        return BOLTZMANN * T0_K * self.sample_rate_hz * 10 ** (self.noise_figure_db / 10)

    @property
    def volts_per_lsb(self) -> float:
        return self.full_scale_v / 32768.0

    @property
    def noise_power_v2(self) -> float:
        """Thermal noise power per complex sample at the ADC input (V^2): 2 sigma^2."""
        return 2.0 * (self.noise_std_lsb * self.volts_per_lsb) ** 2

    @property
    def volts_per_sqrt_watt(self) -> float:
        """Receiver chain: ADC-input amplitude (V) of a 1 W received signal."""
        return math.sqrt(self.noise_power_v2 / self.noise_power_w)

    @property
    def processing_gain(self) -> float:
        """Coherent gain of the range FFT (samples), the azimuth beamformer (the azimuth row's
        elements) and the Doppler integration over the loops, no window: 1024 x 32 for the
        paper radar, 256 x 8 x 16 for the awr1843boost profile."""
        p = self.profile
        return float(p.samples_per_chirp * p.n_azimuth * p.n_loops)

    def link_constant(self) -> float:
        """P_t G0^2 lambda^2 / ((4 pi)^3 L) in W m^2: P_r = this * pattern * sigma / R^4."""
        pt = 10 ** ((self.tx_power_dbm - 30.0) / 10)
        g0 = 10 ** (self.element_gain_dbi / 10)
        loss = 10 ** (self.system_loss_db / 10)
        return pt * g0 * g0 * self.wavelength ** 2 / ((4 * math.pi) ** 3 * loss)

    def pattern(self, u_az: np.ndarray) -> np.ndarray:
        """One-way azimuth element pattern (power, 1 at boresight) from cos(azimuth) >= 0."""
        return np.maximum(u_az, 0.0) ** self.pattern_exponent

    def elevation_pattern(self, eps: np.ndarray) -> np.ndarray:
        """One-way elevation pattern (power): Gaussian with the configured half-power width."""
        return np.exp(-math.log(2.0) * (eps / math.radians(self.elevation_half_power_deg)) ** 2)

    def snr_point(self, sigma: float, r: float, azimuth: float = 0.0) -> float:
        """Processed SNR (linear) of an isolated non-fluctuating point target at elevation 0."""
        g = float(self.pattern(np.array(math.cos(azimuth)))) ** 2
        return self.link_constant() * g * sigma / r ** 4 / self.noise_power_w * self.processing_gain


@dataclass
class RadarFrame:
    counts: np.ndarray        # (loops, slots, rx, samples, 2) int16 I/Q, the drive format's frame
    clipped: int              # samples (I or Q) that hit the ADC limits
    scatterers: Scatterers
    visibility: Visibility



class RadarModel:
    """Synthesises raw ADC frames of one rig. Stateless between frames (randomness from rng)."""

    def __init__(self, T_ego_radar: np.ndarray, artefacts: Any = None, config: RadarConfig = RadarConfig()) -> None:
        # artefacts: a sim.rig.RigArtefacts (typed loosely: sim.rig imports this module)
        self.config = config
        self.T_ego_radar = np.asarray(T_ego_radar, dtype=np.float64)
        self.T_radar_ego = invert(self.T_ego_radar)
        self.artefacts = artefacts

    # ------------------------------------------------------------------ geometry
    def to_radar(self, snap: WorldSnapshot) -> np.ndarray:
        """Cuboids of the snapshot in the radar frame (z relative to the phase centre)."""
        T = self.T_radar_ego @ invert(ego_matrix(snap.ego_pose))
        return cuboids_to_frame(snap.cuboids, T)

    # ------------------------------------------------------------------ scatterers
    def scatterers(self, snap: WorldSnapshot, ghosts: bool = True) -> tuple[Scatterers, Visibility]:
        """Expected scattering centres of a snapshot and the vehicles' radar visibility."""
        cfg = self.config
        cub = self.to_radar(snap)
        kinds = np.asarray(snap.kinds)
        ids = np.asarray(snap.ids, dtype=np.int64)
        mat = (np.asarray(snap.material) if snap.material is not None
               else np.where(kinds == VEHICLE, CAR, 0).astype(np.int8))
        rad = 0.5 * np.hypot(cub[:, 2], cub[:, 3])
        dist = np.hypot(cub[:, 0], cub[:, 1])
        near = (dist - rad < cfg.max_range_m) & (cub[:, 0] + rad > 0.0)
        cub, kinds, ids, mat = cub[near], kinds[near], ids[near], mat[near]
        corners = box_corners(cub[:, :5]) if len(cub) else np.zeros((0, 4, 2))
        parts = []
        vmask = kinds == VEHICLE
        veh = self._vehicle_centres(cub[vmask], corners[vmask], ids[vmask], mat[vmask])
        parts.append(veh)
        smask = (kinds == BARRIER) | (kinds == WALL)
        parts.append(self._surface_centres(cub[smask], corners[smask], ids[smask], mat[smask]))
        pmask = (kinds == POLE) | (kinds == OTHER)
        parts.append(self._point_centres(cub[pmask], ids[pmask], mat[pmask], kinds[pmask]))
        rmask = kinds == REFLECTOR
        parts.append(self._reflector_centres(cub[rmask], ids[rmask]))
        sc = Scatterers.concat(parts)
        sc.rdot = range_rate(snap, self.T_ego_radar, sc)
        # Occluders: objects that reach the radar's height (the beam is nearly horizontal).
        occ = (kinds != POLE) & (kinds != REFLECTOR) & (cub[:, 5] < 0.0) & (cub[:, 6] > 0.0)
        occ &= ~((kinds == OTHER) & (np.minimum(cub[:, 2], cub[:, 3]) < 0.25))
        polys, pids = corners[occ], ids[occ]
        trans = np.array([self._transmission(m, k) for m, k in zip(mat[occ], kinds[occ], strict=True)])
        if cfg.occlusion and len(sc) and len(pids):
            # Only centres strong enough to survive pruning need the (costly) shadow test.
            strong = np.flatnonzero((sc.power_w * (cfg.processing_gain / cfg.noise_power_w)
                                     >= 10 ** (cfg.prune_snr_db / 10)) | np.isin(sc.obj, ids[vmask]))
            hit = segments_blocked(np.zeros(strong.size), np.zeros(strong.size), sc.x[strong],
                                    sc.y[strong], polys, pids, sc.obj[strong], from_origin=True)
            tr = np.ones(len(sc))
            if hit.any():
                tr[strong] = np.exp(hit.astype(np.float64) @ np.log(trans))
        else:
            tr = np.ones(len(sc))
        sc.transmission = tr
        unocc = sc.power_w.copy()
        sc.power_w = sc.power_w * tr
        vis = vehicle_visibility(ids[vmask], sc, unocc, cfg.processing_gain / cfg.noise_power_w)
        if cfg.ghosts and ghosts and len(sc):
            g = self._ghosts(sc, ids[vmask], cub[smask], corners[smask], ids[smask], mat[smask],
                             polys, pids, trans)
            sc = Scatterers.concat([sc, g])
        keep = sc.power_w / cfg.noise_power_w * cfg.processing_gain >= 10 ** (cfg.prune_snr_db / 10)
        return sc.select(keep), vis

    def _transmission(self, mat: int, kind: int) -> float:
        if mat in TRANSMISSION:
            return TRANSMISSION[mat]
        return {VEHICLE: 0.01, WALL: 1e-4, BARRIER: 1e-3}.get(int(kind), 0.1)

    def _finish(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, sigma: np.ndarray, obj: np.ndarray, path: int,
                gain2: float, fluct: np.ndarray) -> Scatterers:
        """Radar equation for direct centres: power from RCS, range and antenna patterns."""
        cfg = self.config
        rho = np.hypot(x, y)
        r = np.sqrt(rho * rho + z * z)
        g_az = cfg.pattern(x / np.maximum(rho, 1e-9))
        g_el = cfg.elevation_pattern(np.arctan2(z, rho))
        p = cfg.link_constant() * sigma * (g_az * g_el) ** 2 * gain2 / np.maximum(r, 0.3) ** 4
        p = np.where((x > 0) & (r < cfg.max_range_m) & (r > 0.3), p, 0.0)
        return Scatterers(x, y, z, p, obj.astype(np.int64), np.full(x.size, path, np.int8), r,
                          y / np.maximum(r, 1e-9), fluct.astype(np.int64), np.ones(x.size))

    def _vehicle_centres(self, cub: np.ndarray, corners: np.ndarray, ids: np.ndarray,
                         mat: np.ndarray) -> Scatterers | None:
        n = cub.shape[0]
        if n == 0:
            return None
        rcs = [VEHICLE_RCS.get(int(m), VEHICLE_RCS[CAR]) for m in mat]
        L, W = cub[:, 2], cub[:, 3]
        H = cub[:, 6] - cub[:, 5]
        h_c = np.array([r.height for r in rcs])
        z_c = cub[:, 5] + np.minimum(h_c, 0.6 * H)
        # Faces: e0 right side (c0->c1), e1 front, e2 left side, e3 rear (corners are CCW).
        p0 = corners
        p1 = np.roll(corners, -1, axis=1)
        ev = p1 - p0
        elen = np.linalg.norm(ev, axis=2)
        nrm = np.stack([ev[..., 1], -ev[..., 0]], axis=2) / np.maximum(elen[..., None], 1e-9)
        mid = 0.5 * (p0 + p1)
        to_r = -mid
        cos_inc = (nrm * to_r).sum(axis=2) / np.maximum(np.linalg.norm(to_r, axis=2), 1e-9)
        vis = cos_inc > 0.0
        side = np.array([True, False, True, False])[None, :]
        peak = np.where(side, np.array([r.side_peak_per_m2 for r in rcs])[:, None] * (L * np.minimum(H, 1.6))[:, None],
                        np.array([r.end_peak_per_m2 for r in rcs])[:, None] * (W * np.minimum(H, 1.6))[:, None])
        expo = np.where(side, np.array([r.side_exponent for r in rcs])[:, None],
                        np.array([r.end_exponent for r in rcs])[:, None])
        diff = np.array([r.diffuse_per_m2 for r in rcs])[:, None] * elen * np.minimum(H, 1.6)[:, None]
        c = np.clip(cos_inc, 0.0, 1.0)
        sig_face = np.where(vis, peak * c ** expo + diff * c, 0.0)
        # Spread each visible face over several centres (about every 0.5 m, 3..24).
        cnt = np.where(vis, np.clip(np.ceil(elen / 0.5), 3, 24), 0).astype(np.int64)
        fi = np.repeat(np.arange(n * 4), cnt.reshape(-1))
        first = np.repeat(np.cumsum(cnt.reshape(-1)) - cnt.reshape(-1), cnt.reshape(-1))
        j = np.arange(fi.size) - first
        vi, ei = np.divmod(fi, 4)
        jit = hash_jitter(ids[vi], ei * 64 + j, 17) - 0.5
        frac = (j + 0.5 + 0.6 * jit) / cnt.reshape(-1)[fi]
        px = p0[vi, ei, 0] + frac * ev[vi, ei, 0]
        py = p0[vi, ei, 1] + frac * ev[vi, ei, 1]
        # Within a face the return is not uniform: a fixed per-centre weight (mean 1).
        wgt = 0.4 + 1.2 * hash_jitter(ids[vi], ei * 64 + j, 29)
        sig = sig_face.reshape(-1)[fi] / cnt.reshape(-1)[fi] * wgt
        xs, ys, zs, ss, os_ = [px], [py], [z_c[vi]], [sig], [ids[vi]]
        # Corners: visible when either adjacent face is visible.
        cv = vis | np.roll(vis, 1, axis=1)
        vi_c, ci = np.nonzero(cv)
        xs.append(corners[vi_c, ci, 0])
        ys.append(corners[vi_c, ci, 1])
        zs.append(z_c[vi_c])
        ss.append(np.array([rcs[i].corner for i in vi_c]))
        os_.append(ids[vi_c])
        # Wheel houses on a visible side: at the axles, 0.85 m from each end (trucks: 1.3 m, and
        # a second rear axle 2.6 m from the end).
        vi_w, e_w = np.nonzero(vis[:, [0, 2]])
        if vi_w.size:
            e_w = 2 * e_w
            Lw = L[vi_w]
            truck = Lw >= 7.0
            ax = np.stack([np.where(truck, 1.3, 0.85), np.where(truck, Lw - 2.6, Lw - 0.85),
                           np.where(truck, Lw - 1.3, np.nan)], axis=1) / Lw[:, None]
            ax = np.where(e_w[:, None] == 2, 1.0 - ax, ax)
            ok = np.isfinite(ax)
            wi = np.repeat(np.arange(vi_w.size), ok.sum(axis=1))
            f = ax[ok]
            vv, ee = vi_w[wi], e_w[wi]
            xs.append(p0[vv, ee, 0] + f * ev[vv, ee, 0])
            ys.append(p0[vv, ee, 1] + f * ev[vv, ee, 1])
            zs.append(cub[vv, 5] + 0.4)
            wheel = np.array([r.wheel for r in rcs])
            ss.append(wheel[vv] * np.maximum(c[vv, ee], 0.2))
            os_.append(ids[vv])
        obj = np.concatenate(os_)
        return self._finish(np.concatenate(xs), np.concatenate(ys), np.concatenate(zs),
                            np.concatenate(ss), obj, DIRECT, 1.0, obj * 4 + DIRECT)

    def _surface_centres(self, cub: np.ndarray, corners: np.ndarray, ids: np.ndarray,
                         mat: np.ndarray) -> Scatterers | None:
        """Barriers and walls: centres along the long face that looks at the radar."""
        n = cub.shape[0]
        if n == 0:
            return None
        cfg = self.config
        # Long faces are e0 and e2 when length >= width (the generator builds them that way).
        long_first = cub[:, 2] >= cub[:, 3]
        fa = np.where(long_first, 0, 1)
        fb = fa + 2
        p0 = corners
        p1 = np.roll(corners, -1, axis=1)
        mid = 0.5 * (p0 + p1)
        ar = np.arange(n)
        da = np.hypot(mid[ar, fa, 0], mid[ar, fa, 1])
        db = np.hypot(mid[ar, fb, 0], mid[ar, fb, 1])
        f = np.where(da <= db, fa, fb)
        a = p0[ar, f]
        b = p1[ar, f]
        ev = b - a
        length = np.linalg.norm(ev, axis=1)
        nrm = np.stack([ev[:, 1], -ev[:, 0]], axis=1) / np.maximum(length[:, None], 1e-9)
        par = np.array([SURFACES.get(int(m), SURFACES[CONCRETE]) for m in mat])
        # Spacing: at most `surface_step` in range (two range bins) and 0.02 rad in azimuth
        # (a third of the array's beam), judged at the face's midpoint; 0.3..2 m.
        mid_f = a + 0.5 * ev
        r_mid = np.maximum(np.hypot(mid_f[:, 0], mid_f[:, 1]), 0.5)
        tu = ev / np.maximum(length[:, None], 1e-9)
        along_los = np.abs(tu[:, 0] * mid_f[:, 0] + tu[:, 1] * mid_f[:, 1]) / r_mid
        across_los = np.sqrt(np.maximum(1.0 - along_los ** 2, 0.0))
        step = np.clip(np.minimum(cfg.surface_step_m / np.maximum(along_los, 1e-6),
                                  0.02 * r_mid / np.maximum(across_los, 1e-6)),
                       cfg.surface_step_m, 2.0)
        cnt = np.maximum(np.ceil(length / step), 1).astype(np.int64)
        si = np.repeat(ar, cnt)
        first = np.repeat(np.cumsum(cnt) - cnt, cnt)
        j = np.arange(si.size) - first
        jit = hash_jitter(ids[si], j, 41) - 0.5
        frac = np.clip((j + 0.5 + 0.8 * jit) / cnt[si], 0.0, 1.0)
        px = a[si, 0] + frac * ev[si, 0]
        py = a[si, 1] + frac * ev[si, 1]
        d = np.hypot(px, py)
        cos_inc = np.abs(-(nrm[si, 0] * px + nrm[si, 1] * py)) / np.maximum(d, 1e-9)
        theta = np.degrees(np.arccos(np.clip(cos_inc, 0.0, 1.0)))
        seg_len = length[si] / cnt[si]
        rho = par[si, 0] * np.exp(-(theta / par[si, 1]) ** 2) + par[si, 2] * (0.2 + 0.8 * cos_inc)
        sig = rho * seg_len * (0.3 + 1.4 * hash_jitter(ids[si], j, 43))
        zc = np.clip(np.zeros(si.size), cub[si, 5], cub[si, 6])
        xs, ys, zs, ss, os_ = [px], [py], [zc], [sig], [ids[si]]
        fl = [ids[si] * 4096 + j]
        # Periodic point scatterers (guardrail posts, barrier joints).
        per = par[:, 3]
        has = per > 0
        if has.any():
            # Posts/joints sit at a fixed pitch along the object's own length axis.
            m = np.flatnonzero(has)
            pc = np.maximum(np.floor(length[m] / per[m]), 0).astype(np.int64)
            mi = np.repeat(m, pc)
            first = np.repeat(np.cumsum(pc) - pc, pc)
            jj = np.arange(mi.size) - first
            off = hash_jitter(ids[mi], np.zeros(mi.size, np.int64), 47) * per[mi]
            frac = np.clip((jj * per[mi] + off) / np.maximum(length[mi], 1e-9), 0, 1)
            xs.append(a[mi, 0] + frac * ev[mi, 0])
            ys.append(a[mi, 1] + frac * ev[mi, 1])
            zs.append(np.clip(np.zeros(mi.size), cub[mi, 5], cub[mi, 6]))
            ss.append(par[mi, 4])
            os_.append(ids[mi])
            fl.append(ids[mi] * 4096 + 2048 + jj)
        obj = np.concatenate(os_)
        return self._finish(np.concatenate(xs), np.concatenate(ys), np.concatenate(zs),
                            np.concatenate(ss), obj, DIRECT, 1.0, np.concatenate(fl))

    def _point_centres(self, cub: np.ndarray, ids: np.ndarray, mat: np.ndarray,
                       kinds: np.ndarray) -> Scatterers | None:
        n = cub.shape[0]
        if n == 0:
            return None
        d = np.hypot(cub[:, 0], cub[:, 1])
        rad = 0.25 * (cub[:, 2] + cub[:, 3])
        x = cub[:, 0] * (1 - rad / np.maximum(d, 1e-6))
        y = cub[:, 1] * (1 - rad / np.maximum(d, 1e-6))
        z = np.clip(np.zeros(n), cub[:, 5], cub[:, 6])
        base = np.array([POINT_RCS.get(int(m), 0.5) for m in mat])
        size = np.where(kinds == OTHER, np.clip(cub[:, 2] * cub[:, 3] / 0.25, 0.3, 20.0), 1.0)
        return self._finish(x, y, z, base * size, ids, DIRECT, 1.0, ids * 4 + DIRECT)

    def _reflector_centres(self, cub: np.ndarray, ids: np.ndarray) -> Scatterers | None:
        n = cub.shape[0]
        if n == 0:
            return None
        cfg = self.config
        x, y = cub[:, 0], cub[:, 1]
        z = 0.5 * (cub[:, 5] + cub[:, 6])
        # The reflector's boresight is its yaw; response falls off with the aspect angle.
        to_r = np.arctan2(-y, -x)
        asp = np.abs(np.mod(to_r - cub[:, 4] + np.pi, 2 * np.pi) - np.pi)
        sig = trihedral_peak_rcs(cfg.reflector_edge_m, cfg.wavelength) * np.exp(
            -math.log(2.0) * (asp / math.radians(cfg.reflector_half_power_deg)) ** 2)
        return self._finish(x, y, z, sig, ids, DIRECT, 1.0, np.full(n, -1))

    def _ghosts(self, sc: Scatterers, vids: np.ndarray, cub: np.ndarray, corners: np.ndarray, ids: np.ndarray,
                mat: np.ndarray, polys: np.ndarray, pids: np.ndarray, trans: np.ndarray) -> Scatterers | None:
        """Mirror images of vehicle centres across barrier/wall faces (double and single bounce)."""
        cfg = self.config
        # A ghost carries at most |Gamma|^2 <= 0.5 of its source's power (more only where the
        # mirror direction sees a higher antenna gain): sources 6 dB under the pruning level
        # cannot make a ghost that survives it.
        floor = 10 ** ((cfg.prune_snr_db - 6.0) / 10) * cfg.noise_power_w / cfg.processing_gain
        src = (sc.path == DIRECT) & (sc.rng_m < cfg.ghost_max_range_m)
        src &= sc.power_w / np.maximum(sc.transmission, 1e-12) > floor
        src &= np.isin(sc.obj, vids)
        if not src.any() or cub.shape[0] == 0:
            return None
        refl = np.array([SURFACES.get(int(m), (0, 0, 0, 0, 0, 0.0))[5] for m in mat])
        dface = np.hypot(cub[:, 0], cub[:, 1]) - 0.5 * cub[:, 2]
        use = (refl > 0) & (dface < cfg.ghost_max_range_m)
        if not use.any():
            return None
        s = sc.select(src)
        # Reflecting faces: the long face of each surface that looks at the radar.
        surf = np.flatnonzero(use)
        fa = np.where(cub[surf, 2] >= cub[surf, 3], 0, 1)
        p0 = corners[surf]
        p1 = np.roll(corners[surf], -1, axis=1)
        ar = np.arange(surf.size)
        ma = 0.5 * (p0[ar, fa] + p1[ar, fa])
        mb = 0.5 * (p0[ar, fa + 2] + p1[ar, fa + 2])
        f = np.where(np.hypot(ma[:, 0], ma[:, 1]) <= np.hypot(mb[:, 0], mb[:, 1]), fa, fa + 2)
        a = p0[ar, f]
        ev = p1[ar, f] - a
        ln = np.hypot(ev[:, 0], ev[:, 1])
        t = ev / np.maximum(ln[:, None], 1e-9)
        nrm = np.stack([t[:, 1], -t[:, 0]], axis=1)
        d0 = -(a * nrm).sum(axis=1)
        flip = d0 < 0                      # normal toward the radar's side
        nrm[flip] *= -1.0
        d0 = np.abs(d0)
        good = (ln >= 1.0) & (d0 >= 0.3)
        # All (centre, face) pairs at once.
        dp = (s.x[:, None] - a[None, :, 0]) * nrm[None, :, 0] + (s.y[:, None] - a[None, :, 1]) * nrm[None, :, 1]
        ok = (dp > 0.05) & good[None, :]
        mx = s.x[:, None] - 2 * dp * nrm[None, :, 0]
        my = s.y[:, None] - 2 * dp * nrm[None, :, 1]
        lam = d0[None, :] / (d0[None, :] + np.maximum(dp, 1e-9))
        qx, qy = lam * mx, lam * my
        along = (qx - a[None, :, 0]) * t[None, :, 0] + (qy - a[None, :, 1]) * t[None, :, 1]
        ok &= (along >= 0.0) & (along <= ln[None, :])
        ki, mi = np.nonzero(ok)
        if ki.size == 0:
            return None
        mx, my, qx, qy = mx[ki, mi], my[ki, mi], qx[ki, mi], qy[ki, mi]
        sid = ids[surf][mi]
        # The bounce point must be visible from the radar, and the vehicle from it.
        h1 = segments_blocked(np.zeros(ki.size), np.zeros(ki.size), qx, qy, polys, pids, sid,
                               s.obj[ki], from_origin=True)
        h2 = segments_blocked(qx, qy, s.x[ki], s.y[ki], polys, pids, sid, s.obj[ki])
        lt = np.log(trans) if len(trans) else np.zeros(0)
        tr = np.exp((h1.astype(float) @ lt) + (h2.astype(float) @ lt)) if len(trans) else np.ones(ki.size)
        unocc_p = s.power_w[ki] / np.maximum(s.transmission[ki], 1e-12)
        r_d = np.hypot(s.x[ki], s.y[ki])
        r_m = np.hypot(mx, my)
        gd = cfg.pattern(np.maximum(s.x[ki] / np.maximum(r_d, 1e-9), 0))
        gm = cfg.pattern(np.maximum(mx / np.maximum(r_m, 1e-9), 0))
        g2 = refl[surf][mi]
        ratio = np.where(gd > 0, gm / np.maximum(gd, 1e-12), 0.0)
        # Double bounce: out and back via the face, like a target at the mirror point.
        p_dbl = unocc_p * ratio ** 2 * (r_d / r_m) ** 4 * g2 * g2 * tr
        # Single bounce: out direct, back via the face (arrives from the mirror direction,
        # at half the path length: between the vehicle's range and its mirror's).
        p_sgl = unocc_p * ratio * (r_d / r_m) ** 2 * g2 * tr
        obj, zk = s.obj[ki], s.z[ki]
        u_m = my / np.maximum(r_m, 1e-9)
        f_s = 0.5 * (r_d + r_m) / np.maximum(r_m, 1e-9)
        assert s.rdot is not None   # set in Scatterers.__post_init__
        rd = s.rdot[ki]
        dbl = Scatterers(mx, my, zk, p_dbl, obj, np.full(ki.size, GHOST_DOUBLE, np.int8), r_m, u_m,
                         obj * 4 + GHOST_DOUBLE, tr, rd)
        sgl = Scatterers(mx * f_s, my * f_s, zk, p_sgl, obj, np.full(ki.size, GHOST_SINGLE, np.int8),
                         0.5 * (r_d + r_m), u_m, obj * 4 + GHOST_SINGLE, tr, rd)
        return Scatterers.concat([dbl, sgl])

    # ------------------------------------------------------------------ synthesis
    def amplitudes(self, sc: Scatterers, rng: np.random.Generator) -> np.ndarray:
        """Complex ADC-input amplitude (V) per centre: Swerling 1 per fluctuation group and
        frame, uniform random phase per centre; steady centres keep the geometric phase."""
        cfg = self.config
        amp = np.sqrt(sc.power_w) * cfg.volts_per_sqrt_watt
        n = len(sc)
        steady = sc.fluct < 0
        if cfg.fluctuation == "swerling1":
            groups, inv = np.unique(sc.fluct, return_inverse=True)
            e = rng.exponential(1.0, size=groups.size)
            e = np.where(groups < 0, 1.0, e)
            amp = amp * np.sqrt(e[inv])
        phase = rng.uniform(0.0, 2 * np.pi, size=n)
        geo = 4 * np.pi * sc.rng_m / cfg.wavelength
        phase = np.where(steady, np.mod(geo, 2 * np.pi), phase)
        return amp * np.exp(1j * phase)

    def synthesize(self, rng_m: np.ndarray, u: np.ndarray, a: np.ndarray,
                   dtype: type[np.complexfloating] = np.complex64) -> np.ndarray:
        """The paper radar's noiseless (1024, 32) sum (sim.radar_synthesis.synthesize_adc), for
        tests and the benchmark; `frame` uses synthesize_cube, which gives these numbers bit for
        bit for the paper profile and every chirp of any other profile."""
        if self.config.profile.name != "paper":
            raise ValueError(f"synthesize is the paper radar's one-chirp sum; profile "
                             f"{self.config.profile.name!r} frames come from synthesize_cube")
        return synthesize_adc(rng_m, u, a, dtype)

    def frame(self, snap: WorldSnapshot, rng: np.random.Generator) -> RadarFrame:
        """One raw ADC frame (int16 I/Q counts, every chirp) of the snapshot, with its centres and truth."""
        cfg = self.config
        prof = cfg.profile
        sc, vis = self.scatterers(snap)
        a = self.amplitudes(sc, rng)
        assert sc.rdot is not None   # set in Scatterers.__post_init__
        r_app = sc.rng_m + sc.rdot * cfg.range_doppler_s if cfg.range_doppler else sc.rng_m
        w = sc.z / np.maximum(sc.rng_m, 1e-9)
        adc = synthesize_cube(prof, r_app, sc.rdot, sc.u, w, a)          # (loops, slots, rx, samples)
        art = self.artefacts if self.artefacts is not None and cfg.artefacts else None
        if art is not None:
            adc *= art.element_gain[None, :, :, None]                    # transmit/receive-chain errors
        lo, sl, nrx, n = adc.shape
        # Drawn as (samples, chirps x rx x I/Q): the paper radar's (1024, 64) draw of format version 1.
        noise = rng.standard_normal((n, 2 * lo * sl * nrx), dtype=np.float32) * (cfg.noise_std_lsb * cfg.volts_per_lsb)
        adc.view(np.float64).reshape(lo, sl, nrx, n, 2)[...] += (
            noise.reshape(n, lo * sl, nrx, 2).transpose(1, 2, 0, 3).reshape(lo, sl, nrx, n, 2))
        if art is not None:
            adc += art.frame_component(rng)
        counts, clipped = quantize(adc, cfg.volts_per_lsb)
        return RadarFrame(counts, clipped, sc, vis)

    def visibility(self, snap: WorldSnapshot) -> Visibility:
        """Radar visibility of the snapshot's vehicles (truth), without synthesising a frame."""
        return self.scatterers(snap, ghosts=False)[1]


__all__ = ["RadarConfig", "RadarModel", "RadarFrame", "Scatterers", "Visibility", "quantize",
           "naive_synthesize", "trihedral_peak_rcs", "DIRECT", "GHOST_DOUBLE",
           "GHOST_SINGLE", "CARRIER_HZ"]

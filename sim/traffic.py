"""Traffic on a road: a scripted ego, other vehicles driven by the Intelligent Driver Model.

Why a micro-simulation: vehicles must queue behind one another and at red lights, slow down in
a slower speed zone, and never overlap, and the whole drive must be a pure function of the
seed. The simulation runs once, at construction, on a 0.1 s grid over the whole drive; a
snapshot interpolates positions linearly between grid steps, so the velocity a snapshot
reports is exactly the slope the LiDAR extrapolates with.

Lanes carry their own travel coordinate u (increasing in the direction of travel). Traffic is
simulated inside an outer window of `window + lookahead` metres around the ego: vehicles enter
at its edges (Poisson, rate = density x speed relative to the ego) or at the upstream end of a
lane (a crossing road, the start of a highway's outer lanes), only where that point is at least
`min_spawn_distance` (110 m) from the ego, and leave when they drive out of the outer window or reach
the end of their lane. So a scene stays populated and nothing
appears out of thin air inside the sensors' useful range. Two consequences at scene
boundaries, documented in docs/sim.md: a lane that ends there (the outer lanes of a highway)
loses its vehicles at the lane end even if the ego is near, and a lane that starts near the
ego fills only from its far side, so a highway entered from a slower scene starts sparse. A snapshot holds the objects
within `cull_radius` (160 m) of the ego.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from sim.road import Path
from sim.world import CAR, TRUCK, VAN, VEHICLE, World, WorldSnapshot

DT = 0.1  # simulation step (s)
DYNAMIC_ID0 = 1_000_000  # object ids of moving vehicles start here; statics count from 1


@dataclass
class StopLine:
    """A signal on a lane: vehicles stop before travel coordinate `u` while it is red."""

    u: float
    red: list[tuple[float, float]] = field(default_factory=list)

    def is_red(self, t: float) -> bool:
        return any(a <= t < b for a, b in self.red)


@dataclass
class Lane:
    """A lane: lateral offset `d` on `path`, travelling in +s (direction 1) or -s (-1)."""

    path: Path
    d: float
    direction: int
    u_min: float
    u_max: float
    density: float                      # target vehicles per metre
    speed: tuple[float, float]          # desired speed range (m/s) where no zones apply
    mix: tuple[float, float, float] = (0.78, 0.16, 0.06)   # car, van, truck shares
    zones: tuple[np.ndarray, np.ndarray] | None = None      # (s boundaries (n+1), limits (n))
    parallel: bool = True               # along the main road (window spawning)
    ego_lane: bool = False
    stops: list[StopLine] = field(default_factory=list)
    spawn: bool = True

    def s_of(self, u: np.ndarray | float) -> np.ndarray:
        """Road arc length of lane positions u (a lane runs along or against the road)."""
        return self.direction * np.asarray(u, dtype=np.float64)

    def limit(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Speed limit at u, the next zone's limit in travel direction and the distance to it."""
        u = np.asarray(u, dtype=np.float64)
        if self.zones is None:
            v = np.full(u.shape, self.speed[1])
            return v, v, np.full(u.shape, np.inf)
        sb, lim = self.zones
        s = self.s_of(u)
        i = np.clip(np.searchsorted(sb, s, side="right") - 1, 0, lim.size - 1)
        if self.direction > 0:
            j = np.minimum(i + 1, lim.size - 1)
            dist = np.where(i + 1 < lim.size, sb[np.minimum(i + 1, sb.size - 1)] - s, np.inf)
        else:
            j = np.maximum(i - 1, 0)
            dist = np.where(i > 0, s - sb[i], np.inf)
        return lim[i], lim[j], dist


def draw_vehicle_size(rng: np.random.Generator, cls: int) -> tuple[float, float, float]:
    """(length, width, height) from realistic distributions per class."""
    if cls == CAR:
        return float(rng.uniform(4.2, 5.0)), float(rng.uniform(1.75, 1.95)), float(rng.uniform(1.40, 1.52))
    if cls == VAN:
        return float(rng.uniform(5.0, 5.5)), float(rng.uniform(1.95, 2.05)), float(rng.uniform(1.9, 2.3))
    return float(rng.uniform(8.0, 12.0)), float(rng.uniform(2.45, 2.55)), float(rng.uniform(3.2, 3.8))


def draw_class(rng: np.random.Generator, mix: tuple[float, float, float]) -> int:
    p = np.asarray(mix, dtype=np.float64)
    return (CAR, VAN, TRUCK)[int(rng.choice(3, p=p / p.sum()))]


@dataclass
class EgoPlan:
    """The ego's scripted motion along lane 0: arc length s(t) sampled every `dt` seconds."""

    t0: float
    dt: float
    s: np.ndarray
    length: float = 4.9
    width: float = 1.9
    rear_overhang: float = 1.05   # rear bumper behind the rear axle (ego origin)

    def s_at(self, t: np.ndarray | float) -> np.ndarray:
        x = (np.asarray(t, dtype=np.float64) - self.t0) / self.dt
        k = np.clip(np.floor(x).astype(np.int64), 0, self.s.size - 2)
        f = x - k
        return self.s[k] + f * (self.s[k + 1] - self.s[k])

    def v_at(self, t: np.ndarray | float) -> np.ndarray:
        x = (np.asarray(t, dtype=np.float64) - self.t0) / self.dt
        k = np.clip(np.floor(x).astype(np.int64), 0, self.s.size - 2)
        return (self.s[k + 1] - self.s[k]) / self.dt


class TrafficWorld(World):
    """Road, static objects and simulated traffic; `snapshot(t)` per the sim contract."""

    def __init__(self, road: Path, ego_lane_d: float, ego: EgoPlan, lanes: list[Lane],
                 statics: dict[str, np.ndarray], t_begin: float, t_end: float, seed: int,
                 scene_of_s: Callable[[float], str] | None = None, window: float = 130.0, lookahead: float = 400.0,
                 min_spawn_distance: float = 110.0, cull_radius: float = 160.0):
        self.road = road
        self.ego_d = float(ego_lane_d)
        self.ego = ego
        self.lanes = lanes
        self.cull_radius = float(cull_radius)
        self.window = float(window)
        self.lookahead = float(lookahead)
        self._started = False
        self.min_spawn = float(min_spawn_distance)
        self.scene_of_s = scene_of_s
        self._st_cub = np.asarray(statics["cuboids"], dtype=np.float64).reshape(-1, 7)
        n = self._st_cub.shape[0]
        self._st_kind = np.asarray(statics["kinds"], dtype=np.int8).reshape(n)
        self._st_refl = np.asarray(statics["reflectivity"], dtype=np.float32).reshape(n)
        self._st_mat = np.asarray(statics["material"], dtype=np.int8).reshape(n)
        self._st_ids = np.arange(1, n + 1, dtype=np.int64)
        # Vehicle attribute tables (index = vehicle number; id = DYNAMIC_ID0 + number).
        self._veh: dict[str, list] = {k: [] for k in ("lane", "L", "W", "H", "cls", "refl", "f",
                                                      "a", "b", "T")}
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7A1F]))
        self._simulate(t_begin, t_end)
        self._veh_arr = {k: np.asarray(v) for k, v in self._veh.items()}

    # ------------------------------------------------------------------ vehicles
    def _new_vehicle(self, lane_idx: int, desired: float | None = None) -> int:
        lane = self.lanes[lane_idx]
        rng = self._rng
        cls = draw_class(rng, lane.mix)
        L, W, H = draw_vehicle_size(rng, cls)
        v = self._veh
        v["lane"].append(lane_idx)
        v["L"].append(L)
        v["W"].append(W)
        v["H"].append(H)
        v["cls"].append(cls)
        v["refl"].append(float(rng.uniform(0.08, 0.6)))
        f = float(rng.uniform(0.9, 1.1)) if desired is None else desired
        if cls == TRUCK:
            f *= 0.9
        v["f"].append(f)
        v["a"].append({CAR: 1.5, VAN: 1.2, TRUCK: 0.8}[cls])
        v["b"].append(2.0)
        v["T"].append(float(rng.uniform(1.1, 1.8)))
        return len(v["lane"]) - 1

    def _desired(self, lane: Lane, f: np.ndarray, u: np.ndarray) -> np.ndarray:
        if lane.zones is None:
            lo, hi = lane.speed
            return lo + (hi - lo) * np.clip((f - 0.9) / 0.2, 0.0, 1.0)
        lim, nxt, dist = lane.limit(u)
        v0 = f * lim
        v_next = f * nxt
        return np.minimum(v0, np.sqrt(v_next ** 2 + 2.0 * 1.5 * np.maximum(dist, 0.0)))

    # ------------------------------------------------------------------ simulation
    def _ego_u(self, lane: Lane, t: float) -> float:
        return lane.direction * float(self.ego.s_at(t))

    def _ego_xy(self, t: float) -> tuple[float, float]:
        x, y, _ = self.road.point(self.ego.s_at(t), self.ego_d)
        return float(x), float(y)

    def _lane_xy(self, lane: Lane, u: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        x, y, _ = lane.path.point(lane.s_of(u), lane.d)
        return x, y

    def _rel(self, lane: Lane, u: np.ndarray, ex: float, ey: float, s_e: float) -> np.ndarray:
        """Signed distance from the ego along the lane's travel direction (parallel lanes) or
        the Euclidean distance with the sign of the travel coordinate (crossing lanes)."""
        if lane.parallel:
            return np.asarray(u) - lane.direction * s_e
        x, y = self._lane_xy(lane, u)
        return np.hypot(x - ex, y - ey) * np.sign(np.asarray(u) - 0.5 * (lane.u_min + lane.u_max) + 1e-9)

    def _simulate(self, t_begin: float, t_end: float) -> None:
        n_steps = int(math.ceil((t_end - t_begin) / DT)) + 2
        self.t0 = float(t_begin)
        self.n_steps = n_steps
        outer = self.window + self.lookahead
        vid = np.zeros(0, dtype=np.int64)
        u = np.zeros(0)
        v = np.zeros(0)
        rec_ids, rec_u, offs = [], [], [0]
        populated = [False] * len(self.lanes)
        lane_arr = self._veh["lane"]
        for k in range(n_steps):
            t = t_begin + k * DT
            self._started = k > 0
            ex, ey = self._ego_xy(t)
            s_e = float(self.ego.s_at(t))
            v_e = float(self.ego.v_at(t))
            lanes_of = np.asarray(lane_arr, dtype=np.int64)[vid] if vid.size else np.zeros(0, np.int64)
            new_ids: list[int] = []
            new_u: list[float] = []
            new_v: list[float] = []
            for li, lane in enumerate(self.lanes):
                if not lane.spawn or lane.density <= 0:
                    continue
                if lane.parallel:
                    ue = lane.direction * s_e
                    if ue + outer < lane.u_min or ue - outer > lane.u_max:
                        continue
                else:
                    cx, cy = self._lane_xy(lane, 0.5 * (lane.u_min + lane.u_max))
                    if math.hypot(float(cx) - ex, float(cy) - ey) > outer:
                        continue
                mask = lanes_of == li
                if not populated[li]:
                    populated[li] = True
                    self._populate(li, lane, ex, ey, s_e, np.sort(u[mask]), new_ids, new_u, new_v)
                    continue
                self._spawn(li, lane, ex, ey, s_e, v_e, u, v, mask, new_ids, new_u, new_v)
            if new_ids:
                vid = np.concatenate([vid, np.asarray(new_ids, dtype=np.int64)])
                u = np.concatenate([u, np.asarray(new_u)])
                v = np.concatenate([v, np.asarray(new_v)])
                lanes_of = np.asarray(lane_arr, dtype=np.int64)[vid]
            # Removal: beyond the outer window, leaving the inner window, or past the lane end.
            if vid.size:
                keep = np.ones(vid.size, dtype=bool)
                for li in np.unique(lanes_of):
                    lane = self.lanes[li]
                    m = np.flatnonzero(lanes_of == li)
                    rel = self._rel(lane, u[m], ex, ey, s_e)
                    if lane.parallel:
                        w = v[m] - (v_e if lane.direction > 0 else -v_e)
                    else:
                        w = v[m]
                    # Only beyond the outer window: a lane keeps its density ahead of the ego
                    # even while the ego is slower than the traffic (e.g. before a highway).
                    gone = (np.abs(rel) > outer + 30.0) & (rel * w > 0)
                    gone |= np.abs(rel) > outer + 200.0
                    gone |= (u[m] > lane.u_max) | (u[m] < lane.u_min - 1.0)
                    keep[m[gone]] = False
                vid, u, v = vid[keep], u[keep], v[keep]
            order = np.argsort(vid)
            vid, u, v = vid[order], u[order], v[order]
            rec_ids.append(vid.astype(np.int32))
            rec_u.append(u.copy())
            offs.append(offs[-1] + vid.size)
            if vid.size:
                u, v = self._idm_step(t, vid, u, v, s_e, v_e)
        self._rec_ids = np.concatenate(rec_ids) if rec_ids else np.zeros(0, np.int32)
        self._rec_u = np.concatenate(rec_u) if rec_u else np.zeros(0)
        self._rec_off = np.asarray(offs, dtype=np.int64)

    def _populate(self, li: int, lane: Lane, ex: float, ey: float, s_e: float, occ: np.ndarray, new_ids: list[int],
                  new_u: list[float], new_v: list[float]) -> None:
        """Fill a lane's stretch inside the outer window at its target density, once, when the
        lane first comes within reach (at the drive's start, or far ahead)."""
        rng = self._rng
        outer = self.window + self.lookahead
        if lane.parallel:
            ue = lane.direction * s_e
            lo, hi = max(lane.u_min, ue - outer), min(lane.u_max, ue + outer)
        else:
            lo, hi = lane.u_min, lane.u_max
        if hi <= lo:
            return
        mean_gap = 1.0 / lane.density
        pos = lo + rng.random() * mean_gap
        placed = list(occ)
        while pos < hi - 5.0:
            x, y = self._lane_xy(lane, pos)
            d_ego = math.hypot(float(x) - ex, float(y) - ey)
            ok = True
            if lane.ego_lane:
                ue = lane.direction * s_e
                ok = pos < ue - self.ego.rear_overhang - 15.0   # nobody ahead of the ego in its lane
            if self._started and d_ego < self.min_spawn:
                ok = False
            if ok and all(abs(pos - q) > 14.0 for q in placed):
                n = self._new_vehicle(li)
                new_ids.append(n)
                new_u.append(pos)
                new_v.append(float(self._desired(lane, np.array([self._veh["f"][n]]), np.array([pos]))[0]))
                placed.append(pos)
            pos += 14.0 + rng.exponential(max(mean_gap - 14.0, 1.0))

    def _spawn(self, li: int, lane: Lane, ex: float, ey: float, s_e: float, v_e: float, u: np.ndarray, v: np.ndarray,
               mask: np.ndarray, new_ids: list[int], new_u: list[float], new_v: list[float]) -> None:
        """Poisson entries at the outer window's edges (rate = density x relative speed) and at
        a lane's upstream end (rate = density x speed)."""
        rng = self._rng
        outer = self.window + self.lookahead
        f = float(rng.uniform(0.9, 1.1))
        if lane.parallel:
            ue = lane.direction * s_e
            v_c = float(self._desired(lane, np.array([f]), np.array([ue]))[0])
            w = v_c - (v_e if lane.direction > 0 else -v_e)   # speed relative to the window
            cands = []
            if w > 0:
                cands.append((ue - outer, w, self.min_spawn))
            elif not lane.ego_lane:
                cands.append((ue + outer, -w, self.min_spawn))
            if lane.u_min > ue - outer:
                # A lane that starts here (a highway's outer lanes at a scene boundary): traffic
                # joins at its start, not within min_spawn_distance of the ego.
                cands.append((lane.u_min + 1.0, v_c, self.min_spawn))
        else:
            v_c = float(self._desired(lane, np.array([f]), np.array([lane.u_min]))[0])
            cands = [(lane.u_min + 1.0, v_c, self.min_spawn)]
        occ = u[mask]
        for u_new, rate, dmin in cands:
            if not (lane.u_min <= u_new <= lane.u_max - 60.0):
                continue
            if rng.random() >= lane.density * rate * DT:
                continue
            x, y = self._lane_xy(lane, u_new)
            if math.hypot(float(x) - ex, float(y) - ey) < dmin:
                continue
            need = 8.0 + 1.0 * v_c
            if occ.size and float(np.min(np.abs(occ - u_new))) < need:
                continue
            n = self._new_vehicle(li, desired=f)
            new_ids.append(n)
            new_u.append(u_new)
            new_v.append(v_c)
            occ = np.append(occ, u_new)

    def _idm_step(self, t: float, vid: np.ndarray, u: np.ndarray, v: np.ndarray,
                  s_e: float, v_e: float) -> tuple[np.ndarray, np.ndarray]:
        va = self._veh
        lane_of = np.asarray(va["lane"])[vid]
        L = np.asarray(va["L"])[vid]
        f = np.asarray(va["f"])[vid]
        a_max = np.asarray(va["a"])[vid]
        b = np.asarray(va["b"])[vid]
        T = np.asarray(va["T"])[vid]
        acc = np.zeros(vid.size)
        for li in np.unique(lane_of):
            lane = self.lanes[li]
            m = np.flatnonzero(lane_of == li)
            order = m[np.argsort(u[m])]
            uu, vv, LL = u[order], v[order], L[order]
            # Leader: the next vehicle ahead in the lane.
            gap = np.full(order.size, np.inf)
            dv = np.zeros(order.size)
            if order.size > 1:
                gap[:-1] = (uu[1:] - 0.5 * LL[1:]) - (uu[:-1] + 0.5 * LL[:-1])
                dv[:-1] = vv[:-1] - vv[1:]
            if lane.ego_lane:
                ue = lane.direction * s_e
                ego_rear = ue - self.ego.rear_overhang
                behind = uu < ego_rear
                g_e = ego_rear - (uu + 0.5 * LL)
                use = behind & (g_e < gap)
                gap = np.where(use, g_e, gap)
                dv = np.where(use, vv - v_e, dv)
            for sl in lane.stops:
                if not sl.is_red(t):
                    continue
                g_s = sl.u - (uu + 0.5 * LL)
                can_stop = (g_s > -0.5) & ((vv * vv) / (2.0 * np.maximum(g_s, 0.5)) < 5.0)
                use = can_stop & (g_s < gap)
                gap = np.where(use, np.maximum(g_s, 0.05), gap)
                dv = np.where(use, vv, dv)
            v0 = np.maximum(self._desired(lane, f[order], uu), 0.1)
            s_star = 2.5 + np.maximum(0.0, vv * T[order] + vv * dv / (2.0 * np.sqrt(a_max[order] * b[order])))
            free = 1.0 - (vv / v0) ** 4
            inter = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.05)) ** 2, 0.0)
            a = a_max[order] * (free - inter)
            acc[order] = np.clip(a, -9.0, a_max[order])
        v_new = np.maximum(v + acc * DT, 0.0)
        u_new = u + 0.5 * (v + v_new) * DT
        return u_new, v_new

    # ------------------------------------------------------------------ snapshot
    def _dynamic_at(self, t: float):
        x = (t - self.t0) / DT
        k = int(min(max(math.floor(x), 0), self.n_steps - 2))
        f = x - k
        a0, a1 = self._rec_off[k], self._rec_off[k + 1]
        b0, b1 = self._rec_off[k + 1], self._rec_off[k + 2]
        ids_a, ids_b = self._rec_ids[a0:a1], self._rec_ids[b0:b1]
        common, ia, ib = np.intersect1d(ids_a, ids_b, assume_unique=True, return_indices=True)
        ua = self._rec_u[a0:a1][ia]
        ub = self._rec_u[b0:b1][ib]
        return common.astype(np.int64), ua + f * (ub - ua), (ub - ua) / DT

    def ego_state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """World-frame ego pose (x, y, yaw) and velocity (vx, vy, yaw_rate) at time t."""
        s = float(self.ego.s_at(t))
        sp = float(self.ego.v_at(t))
        x, y, h, kap = (float(q) for q in self.road.frame(s))
        px, py = x - self.ego_d * math.sin(h), y + self.ego_d * math.cos(h)
        scale = 1.0 - kap * self.ego_d
        return (np.array([px, py, h]),
                np.array([sp * scale * math.cos(h), sp * scale * math.sin(h), kap * sp]))

    def snapshot(self, t: float) -> WorldSnapshot:
        t = float(t)
        ego_pose, ego_vel = self.ego_state(t)
        # Statics near the ego.
        d = np.hypot(self._st_cub[:, 0] - ego_pose[0], self._st_cub[:, 1] - ego_pose[1])
        sm = d - 0.5 * self._st_cub[:, 2] < self.cull_radius
        cub = [self._st_cub[sm]]
        vel = [np.zeros((int(sm.sum()), 3))]
        kinds = [self._st_kind[sm]]
        ids = [self._st_ids[sm]]
        refl = [self._st_refl[sm]]
        mat = [self._st_mat[sm]]
        vid, uu, sp = self._dynamic_at(t)
        if vid.size:
            va = self._veh_arr
            lane_of = va["lane"][vid]
            n = vid.size
            dc = np.zeros((n, 7))
            dv = np.zeros((n, 3))
            for li in np.unique(lane_of):
                lane = self.lanes[li]
                m = lane_of == li
                s = lane.s_of(uu[m])
                x, y, h, kap = lane.path.frame(s)
                px, py = x - lane.d * np.sin(h), y + lane.d * np.cos(h)
                yaw = h if lane.direction > 0 else h + np.pi
                ds = lane.direction * sp[m]
                scale = 1.0 - kap * lane.d
                dc[m, 0], dc[m, 1] = px, py
                dc[m, 4] = np.mod(yaw + np.pi, 2 * np.pi) - np.pi
                dv[m, 0] = ds * scale * np.cos(h)
                dv[m, 1] = ds * scale * np.sin(h)
                dv[m, 2] = kap * ds
            dc[:, 2] = va["L"][vid]
            dc[:, 3] = va["W"][vid]
            dc[:, 5] = 0.0
            dc[:, 6] = va["H"][vid]
            near = np.hypot(dc[:, 0] - ego_pose[0], dc[:, 1] - ego_pose[1]) < self.cull_radius
            cub.append(dc[near])
            vel.append(dv[near])
            kinds.append(np.full(int(near.sum()), VEHICLE, dtype=np.int8))
            ids.append(DYNAMIC_ID0 + vid[near])
            refl.append(va["refl"][vid[near]].astype(np.float32))
            mat.append(va["cls"][vid[near]].astype(np.int8))
        return WorldSnapshot(t=t, ego_pose=ego_pose, ego_velocity=ego_vel,
                             cuboids=np.concatenate(cub), velocities=np.concatenate(vel),
                             kinds=np.concatenate(kinds), ids=np.concatenate(ids),
                             reflectivity=np.concatenate(refl), material=np.concatenate(mat))

    def vehicle_class(self, ids: np.ndarray) -> np.ndarray:
        ids = np.asarray(ids, dtype=np.int64)
        out = np.zeros(ids.shape, dtype=np.int8)
        dyn = ids >= DYNAMIC_ID0
        out[dyn] = self._veh_arr["cls"][ids[dyn] - DYNAMIC_ID0]
        st = (~dyn) & (ids >= 1) & (ids <= self._st_ids.size)
        mat = self._st_mat[ids[st] - 1]
        out[st] = np.where(np.isin(mat, (CAR, VAN, TRUCK)), mat, 0)
        return out

    def scene_at(self, t: float) -> str:
        if self.scene_of_s is None:
            return "other"
        return self.scene_of_s(float(self.ego.s_at(t)))

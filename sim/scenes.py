"""Scene types and drive layouts: highway, local, crossing, parking-lot, other, and mixed.

A drive is a sequence of scene segments along one continuous road. The ego drives its lane
(d = -1.9 m, right-hand traffic) on a scripted speed profile (EgoPlan); every segment type
brings its own cross-section (extra lanes, barriers, parked cars, walls, poles, clutter) on its
stretch of road, its own speed zone, and, for `crossing`, intersections with signals and
crossing traffic. The two "through" lanes (ours and the oncoming one, d = -+1.9 m) run through
every segment, so traffic on them passes from one scene into the next.

`mixed` follows the paper's scene shares (Table 2: 22/47/22/7/2 %): segments come in 500 s
blocks that hold the exact shares in random order, and a drive is a window into that sequence
at a random offset (`plan_segments`), so every type's expected time is exactly its share, long
drives hold the shares closely, and a short drive draws its order and content from the seed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from geometry.boxes import rotated_iou
from sim.road import Path
from sim.traffic import EgoPlan, Lane, StopLine, TrafficWorld, draw_class, draw_vehicle_size
from sim.world import (
    BARRIER,
    BUILDING,
    CLUTTER_METAL,
    CLUTTER_SOFT,
    CONCRETE,
    GUARDRAIL,
    METAL_POLE,
    OTHER,
    POLE,
    TREE,
    VEHICLE,
    WALL,
    ObjectTable,
)

SCENES = ("highway", "local", "crossing", "parking-lot", "other")
SCENE_SHARES = {"highway": 0.22, "local": 0.47, "crossing": 0.22, "parking-lot": 0.07, "other": 0.02}
SCENE_CODES = {name: i for i, name in enumerate(SCENES)}
SCENE_CHOICES = SCENES + ("mixed",)
BLOCK_S = 500.0     # mixed drives: every 500 s holds the exact shares
SEGMENT_RANGE_S = {"highway": (25.0, 60.0), "local": (20.0, 60.0), "crossing": (25.0, 40.0),
                   "parking-lot": (12.0, 35.0), "other": (10.0, 10.0)}

EGO_LANE_D = -1.9
LANE_W = 3.8
PRE_ROLL_S = 20.0   # the ego plan (and traffic) start this long before the recording


@dataclass
class Segment:
    scene: str
    t0: float
    t1: float
    limit: float = 0.0           # speed limit of the through lanes in this segment (m/s)
    ego_speed: float = 0.0
    s0: float = 0.0
    s1: float = 0.0
    stops: list = field(default_factory=list)   # crossing: (t_dec, t_stop, t_go)

    @property
    def duration(self) -> float:
        return self.t1 - self.t0


def _rng(seed: int, *stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), *stream]))


def _block(rng: np.random.Generator) -> list[tuple[str, float]]:
    """One BLOCK_S block of segments holding every type's exact share, in random order."""
    pieces: list[tuple[str, float]] = []
    for name in SCENES:
        quota = SCENE_SHARES[name] * BLOCK_S
        lo, hi = SEGMENT_RANGE_S[name]
        n = max(1, int(round(quota / (0.5 * (lo + hi)))))
        n = min(n, max(1, int(quota // lo)))
        extra = rng.dirichlet(np.ones(n)) * (quota - n * lo) if quota > n * lo else np.zeros(n)
        pieces += [(name, float(lo + e)) if quota >= n * lo else (name, quota / n) for e in extra]
    best: tuple[int, list[tuple[str, float]]] | None = None
    for _ in range(50):
        order = [pieces[i] for i in rng.permutation(len(pieces))]
        same = sum(order[i][0] == order[i + 1][0] for i in range(len(order) - 1))
        if best is None or same < best[0]:
            best = (same, order)
        if same == 0:
            break
    assert best is not None   # 50 draws ran
    return best[1]


def plan_segments(scene: str, seconds: float, seed: int) -> list[tuple[str, float]]:
    """(scene type, duration) in drive order. Single-type drives are one segment.

    `mixed`: an endless sequence of blocks, each BLOCK_S long and holding every scene type's
    exact share in random order, seen through a window of `seconds` that starts at a uniformly
    random point of a block. Every type's expected time is share x seconds for any length, and
    a drive of several blocks holds the shares to within the two cut segments at its ends.
    """
    if scene not in SCENE_CHOICES:
        raise ValueError(f"unknown scene {scene!r}; choose one of {', '.join(SCENE_CHOICES)}")
    if not seconds > 0:
        raise ValueError(f"seconds must be positive, got {seconds}")
    if scene != "mixed":
        return [(scene, float(seconds))]
    rng = _rng(seed, 11)
    start = float(rng.uniform(0.0, BLOCK_S))
    seq: list[tuple[str, float]] = []
    t = 0.0
    while t < start + seconds:
        for name, d in _block(rng):
            seq.append((name, d))
            t += d
    out: list[tuple[str, float]] = []
    t = 0.0
    for name, d in seq:
        a, b = max(t, start), min(t + d, start + seconds)
        if b > a:
            if out and out[-1][0] == name:
                out[-1] = (name, out[-1][1] + (b - a))
            else:
                out.append((name, b - a))
        t += d
    return out


# ---------------------------------------------------------------------- ego plan

def _limits(scene: str, rng: np.random.Generator) -> tuple[float, float]:
    """(speed limit for traffic, ego cruise speed) of a segment, m/s."""
    if scene == "highway":
        lim = float(rng.uniform(28.0, 33.0))
        return lim, float(np.clip(lim * rng.uniform(0.9, 1.0), 25.0, 33.0))
    if scene == "local":
        lim = float(rng.uniform(10.0, 14.0))
        return lim, float(np.clip(lim * rng.uniform(0.85, 1.0), 8.0, 14.0))
    if scene == "crossing":
        lim = float(rng.uniform(10.0, 13.0))
        return lim, float(lim * rng.uniform(0.85, 1.0))
    if scene == "parking-lot":
        lim = float(rng.uniform(3.5, 5.0))
        return lim, float(rng.uniform(2.0, min(5.0, lim)))
    lim = float(rng.uniform(15.0, 22.0))
    return lim, float(lim * rng.uniform(0.85, 1.0))


def plan_ego(segments: list[Segment], t_begin: float, t_end: float, rng: np.random.Generator,
             dt: float = 0.01) -> EgoPlan:
    """Integrate the ego's speed profile: track each segment's cruise speed with bounded
    acceleration (1.5 m/s^2 up, 2.0 m/s^2 down); at crossings brake to a stop, wait, go."""
    n = int(math.ceil((t_end - t_begin) / dt)) + 2
    t = t_begin + np.arange(n) * dt
    seg_idx = np.clip(np.searchsorted([s.t0 for s in segments], t, side="right") - 1, 0, len(segments) - 1)
    target = np.array([segments[i].ego_speed for i in seg_idx])
    hold = np.zeros(n, dtype=bool)
    brake_from = np.full(n, np.inf)
    for sg in segments:
        for (t_dec, _t_stop, t_go) in sg.stops:
            brake_from = np.where((t >= t_dec) & (t < t_go), t_dec, brake_from)
            hold |= (t >= t_dec) & (t < t_go)
    v = np.zeros(n)
    s = np.zeros(n)
    v[0] = target[0]
    for i in range(n - 1):
        if hold[i]:
            a = -2.0 if v[i] > 0 else 0.0
        else:
            a = float(np.clip((target[i] - v[i]) / 1.0, -2.0, 1.5))
        v[i + 1] = max(0.0, v[i] + a * dt)
        s[i + 1] = s[i] + 0.5 * (v[i] + v[i + 1]) * dt
    return EgoPlan(t0=float(t_begin), dt=dt, s=s)


# ---------------------------------------------------------------------- static content

def _add_along(tab: ObjectTable, road: Path, s_a: float, s_b: float, d: float, width: float,
               z0: float, z1: float, kind: int, refl: float, mat: int, piece: float = 20.0) -> None:
    """A long object along the road at offset d, as straight chords of <= `piece` metres."""
    for ka, kb in sorted(tab.keep_out):
        if ka < s_b and kb > s_a:      # cut around an intersection
            _add_along(tab, road, s_a, ka, d, width, z0, z1, kind, refl, mat, piece)
            _add_along(tab, road, kb, s_b, d, width, z0, z1, kind, refl, mat, piece)
            return
    if s_b - s_a < 0.5:
        return
    n = max(1, int(math.ceil((s_b - s_a) / piece)))
    ss = np.linspace(s_a, s_b, n + 1)
    x, y, _ = road.point(ss, d)
    for i in range(n):
        tab.add_segmented(float(x[i]), float(y[i]), float(x[i + 1]), float(y[i + 1]), width,
                          z0, z1, kind, refl, mat, max_len=piece + 1.0)


def _add_at(tab: ObjectTable, road: Path, s: float, d: float, length: float, width: float,
            yaw_rel: float, z0: float, z1: float, kind: int, refl: float, mat: int) -> None:
    if not _clear(s, tab.keep_out):
        return
    x, y, h = road.point(s, d)
    tab.add(float(x), float(y), length, width, float(h) + yaw_rel, z0, z1, kind, refl, mat)


def _parked_car(tab: ObjectTable, road: Path, rng: np.random.Generator, s: float, d: float,
                yaw_rel: float, mix: tuple[float, float, float] = (0.8, 0.2, 0.0)) -> bool:
    """Add a parked vehicle unless it would touch one already parked nearby (0.3 m margin)."""
    cls = draw_class(rng, mix)
    L, W, H = draw_vehicle_size(rng, cls)
    if not _clear(s, tab.keep_out):
        return False
    x, y, h = (float(q) for q in road.point(s, d))
    box = np.array([[x, y, L + 0.3, W + 0.3, h + yaw_rel]])
    recent = [i for i in range(max(0, len(tab) - 40), len(tab)) if tab.kinds[i] == VEHICLE]
    if recent:
        other = np.array([tab.cuboids[i][:5] for i in recent])
        other[:, 2:4] += 0.3
        near = np.hypot(other[:, 0] - x, other[:, 1] - y) < 15.0
        if near.any() and rotated_iou(box, other[near]).max() > 0.0:
            return False
    tab.add(x, y, L, W, h + yaw_rel, 0.0, H, VEHICLE, float(rng.uniform(0.08, 0.6)), cls)
    return True


def _clear(s: float, keep_out: list[tuple[float, float]]) -> bool:
    return all(not (a <= s <= b) for a, b in keep_out)


def _roadside_parking(tab: ObjectTable, road: Path, rng: np.random.Generator, s_a: float, s_b: float, d: float,
                      occupancy: float, keep_out: list[tuple[float, float]], facing: float) -> None:
    s = s_a + rng.uniform(0.0, 6.0)
    while s < s_b - 3.0:
        if _clear(s, keep_out) and rng.random() < occupancy:
            _parked_car(tab, road, rng, s + rng.normal(0, 0.3), d + rng.normal(0, 0.1),
                        facing + rng.normal(0, 0.03))
        s += 6.5


def _buildings(tab: ObjectTable, road: Path, rng: np.random.Generator, s_a: float, s_b: float, side: int,
               keep_out: list[tuple[float, float]], d_min: float = 9.0) -> None:
    s = s_a + rng.uniform(0.0, 8.0)
    while s < s_b:
        length = float(rng.uniform(15.0, 45.0))
        e = min(s + length, s_b)
        d = side * (d_min + float(rng.uniform(0.0, 4.0)))
        # Split around keep-out zones (intersections).
        a = s
        for ka, kb in sorted(keep_out):
            if kb < a or ka > e:
                continue
            _add_along(tab, road, a, min(ka, e), d, 0.4, 0.0, float(rng.uniform(6, 20)), WALL,
                       float(rng.uniform(0.2, 0.5)), BUILDING)
            a = max(a, kb)
        if a < e:
            _add_along(tab, road, a, e, d, 0.4, 0.0, float(rng.uniform(6, 20)), WALL,
                       float(rng.uniform(0.2, 0.5)), BUILDING)
        s = e + float(rng.uniform(3.0, 12.0))


def _street_furniture(tab: ObjectTable, road: Path, rng: np.random.Generator, s_a: float, s_b: float,
                      keep_out: list[tuple[float, float]], d_curb: float = 6.3) -> None:
    for side in (-1, 1):
        s = s_a + rng.uniform(0, 30)
        while s < s_b:
            if _clear(s, keep_out):
                _add_at(tab, road, s, side * d_curb, 0.2, 0.2, 0.0, 0.0, 8.0, POLE, 0.4, METAL_POLE)
            s += rng.uniform(25.0, 35.0)
        s = s_a + rng.uniform(0, 10)
        while s < s_b:
            if _clear(s, keep_out) and rng.random() < 0.5:
                dd = side * (d_curb + 0.3)
                _add_at(tab, road, s, dd, 0.35, 0.35, 0.0, 0.0, 3.0, POLE, 0.25, TREE)
                _add_at(tab, road, s, dd, 3.0, 3.0, rng.uniform(0, 1.5), 3.0, 6.5, OTHER, 0.15, CLUTTER_SOFT)
            s += rng.uniform(8.0, 20.0)
        s = s_a + rng.uniform(0, 15)
        while s < s_b:
            if _clear(s, keep_out) and rng.random() < 0.5:
                sz = float(rng.uniform(0.3, 0.8))
                metal = rng.random() < 0.5
                _add_at(tab, road, s, side * rng.uniform(d_curb + 0.2, d_curb + 2.0), sz, sz,
                        rng.uniform(0, np.pi), 0.0, float(rng.uniform(0.5, 1.2)), OTHER,
                        float(rng.uniform(0.1, 0.6)), CLUTTER_METAL if metal else CLUTTER_SOFT)
            s += rng.uniform(10.0, 25.0)


def _statics_highway(tab: ObjectTable, road: Path, rng: np.random.Generator, sg: Segment) -> None:
    a, b = sg.s0, sg.s1
    if rng.random() < 0.5:
        _add_along(tab, road, a, b, 0.0, 0.5, 0.0, 0.81, BARRIER, 0.3, CONCRETE)
    else:
        _add_along(tab, road, a, b, 0.0, 0.35, 0.3, 0.75, BARRIER, 0.5, GUARDRAIL)
    _add_along(tab, road, a, b, -11.7, 0.3, 0.3, 0.75, BARRIER, 0.5, GUARDRAIL)
    _add_along(tab, road, a, b, 11.7, 0.3, 0.3, 0.75, BARRIER, 0.5, GUARDRAIL)
    s = a + rng.uniform(0, 60)
    while s < b:
        _add_at(tab, road, s, 0.0, 0.3, 0.3, 0.0, 0.0, 10.0, POLE, 0.4, METAL_POLE)
        s += rng.uniform(50.0, 70.0)
    s = a + rng.uniform(50, 400)
    while s < b:
        # A sign on two posts beyond the right guardrail.
        _add_at(tab, road, s, -13.0, 0.15, 0.15, 0.0, 0.0, 4.5, POLE, 0.4, METAL_POLE)
        _add_at(tab, road, s, -15.5, 0.15, 0.15, 0.0, 0.0, 4.5, POLE, 0.4, METAL_POLE)
        _add_at(tab, road, s, -14.25, 0.1, 3.0, 0.0, 2.5, 4.5, OTHER, 0.8, CLUTTER_METAL)
        s += rng.uniform(300, 700)


def _statics_local(tab: ObjectTable, road: Path, rng: np.random.Generator, sg: Segment,
                   keep_out: list[tuple[float, float]], occupancy: float = 0.35) -> None:
    a, b = sg.s0, sg.s1
    _roadside_parking(tab, road, rng, a, b, -4.9, occupancy, keep_out, 0.0)
    _roadside_parking(tab, road, rng, a, b, 4.9, occupancy, keep_out, math.pi)
    _buildings(tab, road, rng, a, b, -1, keep_out)
    _buildings(tab, road, rng, a, b, 1, keep_out)
    _street_furniture(tab, road, rng, a, b, keep_out)


def _statics_parking(tab: ObjectTable, road: Path, rng: np.random.Generator, sg: Segment) -> None:
    """Blocks of perpendicular stalls (24 m) on both sides of the aisle, cross aisles between
    them, a sparser back row, light poles at the row ends, maybe a shop facade."""
    a, b = sg.s0, sg.s1
    s = a + rng.uniform(0, 10)
    while s < b:
        e = min(s + 24.0, b)
        for side in (-1, 1):
            for d_row, occ in ((6.4, 0.3), (11.6, 0.08)):
                x = s + 1.3
                while x < e - 1.3:
                    if rng.random() < occ:
                        nose = side * math.pi / 2 + (math.pi if rng.random() < 0.5 else 0.0)
                        _parked_car(tab, road, rng, x + rng.normal(0, 0.15), side * d_row + rng.normal(0, 0.2),
                                    nose + rng.normal(0, 0.04), mix=(0.75, 0.25, 0.0))
                    x += 2.6
            _add_at(tab, road, e + 2.0, side * 9.0, 0.25, 0.25, 0.0, 0.0, 9.0, POLE, 0.4, METAL_POLE)
            if rng.random() < 0.3:
                _add_at(tab, road, e + 5.0, side * 8.0, 3.0, 1.2, 0.0, 0.0, 1.1, OTHER, 0.5, CLUTTER_METAL)
        s = e + 16.0
    if rng.random() < 0.6:
        side = 1 if rng.random() < 0.5 else -1
        _add_along(tab, road, a, b, side * float(rng.uniform(20.0, 30.0)), 0.4, 0.0, 8.0, WALL, 0.4, BUILDING)


def _statics_other(tab: ObjectTable, road: Path, rng: np.random.Generator, sg: Segment) -> None:
    a, b = sg.s0, sg.s1
    for side in (-1, 1):
        s = a + rng.uniform(0, 20)
        while s < b:
            d = side * rng.uniform(6.0, 14.0)
            if rng.random() < 0.6:
                _add_at(tab, road, s, d, 0.4, 0.4, 0.0, 0.0, 4.0, POLE, 0.25, TREE)
                _add_at(tab, road, s, d, 4.0, 4.0, rng.uniform(0, 1.5), 3.0, 7.0, OTHER, 0.15, CLUTTER_SOFT)
            else:
                sz = rng.uniform(0.4, 2.0)
                _add_at(tab, road, s, d, sz, sz * rng.uniform(0.5, 1), rng.uniform(0, np.pi), 0.0,
                        float(rng.uniform(0.4, 1.5)), OTHER, float(rng.uniform(0.1, 0.5)),
                        CLUTTER_METAL if rng.random() < 0.3 else CLUTTER_SOFT)
            s += rng.uniform(10.0, 30.0)
    if rng.random() < 0.5:
        side = 1 if rng.random() < 0.5 else -1
        _add_along(tab, road, a, b, side * 7.5, 0.1, 0.0, 1.2, WALL, 0.3, CLUTTER_SOFT)
    s = a + rng.uniform(0, 80)
    while s < b:   # roadside lots (farm yards, a fuel station): clusters of parked vehicles
        side = 1 if rng.random() < 0.5 else -1
        d0 = side * rng.uniform(9.0, 16.0)
        for i in range(int(rng.integers(3, 8))):
            _parked_car(tab, road, rng, s + 6.0 * i + rng.normal(0, 0.5), d0 + side * rng.uniform(0, 6),
                        rng.uniform(-np.pi, np.pi), mix=(0.6, 0.25, 0.15))
        s += rng.uniform(80.0, 160.0)
    if rng.random() < 0.5:   # a construction zone: drums along the oncoming lane's edge
        s = a + rng.uniform(0.2, 0.6) * (b - a)
        for i in range(int(rng.integers(8, 20))):
            _add_at(tab, road, s + 6.0 * i, 4.0, 0.6, 0.6, 0.0, 0.0, 1.0, OTHER, 0.9, CLUTTER_SOFT)


# ---------------------------------------------------------------------- the drive

@dataclass
class DriveLayout:
    world: TrafficWorld
    segments: list[Segment]
    t_start: float
    t_end: float


def _timed_segments(order: list[tuple[str, float]], t_start: float, t_begin: float, t_end: float,
                    rng_plan: np.random.Generator) -> list[Segment]:
    """The planned scenes back to back from t_start, each with its speed limit and ego speed; the
    first and last reach a second beyond the simulated span."""
    segments: list[Segment] = []
    t = t_start
    for name, dur in order:
        lim, ego_v = _limits(name, rng_plan)
        segments.append(Segment(name, t, t + dur, lim, ego_v))
        t += dur
    segments[0].t0 = t_begin - 1.0
    segments[-1].t1 = t_end + 1.0
    return segments


def _plan_crossing_stops(segments: list[Segment], t_start: float, t_end: float,
                         rng_plan: np.random.Generator) -> None:
    """Crossing stops: the ego comes to rest 30 % into the segment (or shortly after the start
    of a short recording) and waits 6-12 s while the crossing road has green."""
    for j, sg in enumerate(segments):
        if sg.scene != "crossing":
            continue
        n = max(1, int(round((sg.t1 - sg.t0) / 45.0)))
        span = min(sg.t1, t_end) - max(sg.t0, t_start)
        base = max(sg.t0, t_start)
        v_prev = segments[j - 1].ego_speed if j > 0 else sg.ego_speed
        settle = sg.t0 + max(0.0, v_prev - sg.ego_speed) / 2.0 + 1.0 if j > 0 else -np.inf
        for i in range(n):
            t_stop = base + (i + 0.3) * max(span, 2.0) / n
            t_dec = max(t_stop - sg.ego_speed / 2.0 - 0.5, settle)
            t_stop = t_dec + sg.ego_speed / 2.0
            wait = float(rng_plan.uniform(6.0, 12.0))
            sg.stops.append((t_dec, t_stop, t_stop + wait))


def _build_road(segments: list[Segment], rng_plan: np.random.Generator, rng_road: np.random.Generator) -> Path:
    """Road: straight, with gentle arcs on highway and rural segments."""
    road = Path(0.0, 0.0, float(rng_plan.uniform(-np.pi, np.pi)), s_start=segments[0].s0)
    for sg in segments:
        s = sg.s0
        while s < sg.s1 - 1e-6:
            step = min(float(rng_road.uniform(150.0, 400.0)), sg.s1 - s)
            kappa = 0.0
            if sg.scene == "highway" and rng_road.random() < 0.6:
                kappa = float(rng_road.choice([-1, 1]) / rng_road.uniform(1500.0, 5000.0))
            elif sg.scene == "other" and rng_road.random() < 0.6:
                kappa = float(rng_road.choice([-1, 1]) / rng_road.uniform(400.0, 1200.0))
            road.append(step, kappa)
            s += step
    return road


def _add_crossings(tab: ObjectTable, lanes: list[Lane], road: Path, segments: list[Segment], ego: EgoPlan,
                   rng_st: np.random.Generator, rng_lane: np.random.Generator) -> None:
    """Intersections first: nothing else may stand in them, whichever segment's stretch they
    reach. Scene boundaries: lanes of one scene end where the next one's roadside begins; 12 m
    on each side stay clear of static objects so a vehicle at a lane's end never overlaps them."""
    crossings = []
    for sg in segments:
        for (t_dec, _t_stop, t_go) in sg.stops:
            s_int = float(ego.s_at(t_go - 0.05)) + 3.85 + 0.5 + 8.0
            crossings.append((s_int, t_dec, t_go))
    tab.keep_out = [(si - 16.0, si + 16.0) for si, _, _ in crossings]
    tab.keep_out += [(sg.s0 - 12.0, sg.s0 + 12.0) for sg in segments[1:]]
    for s_int, t_dec, t_go in crossings:
        keep, tab.keep_out = tab.keep_out, []
        _add_crossing(tab, lanes, road, rng_st, rng_lane, s_int, t_dec, t_go)
        tab.keep_out = keep
        for ln in lanes[:2]:
            u_stop = ln.direction * (s_int - ln.direction * 8.0)
            ln.stops.append(StopLine(u_stop, [(t_dec - 1.0, t_go)]))


def _add_scene_content(tab: ObjectTable, lanes: list[Lane], road: Path, segments: list[Segment],
                       rng_st: np.random.Generator) -> None:
    """Each segment's static objects, and the highway's extra traffic lanes."""
    for sg in segments:
        a, b = sg.s0, sg.s1
        if sg.scene == "highway":
            _statics_highway(tab, road, rng_st, sg)
            for d, lo, hi, mix in ((-5.7, 25, 31, (0.75, 0.15, 0.10)), (-9.5, 21, 27, (0.55, 0.15, 0.30))):
                lanes.append(Lane(road, d, 1, a, b, 1 / 50.0, (lo, hi), mix=mix))
                lanes.append(Lane(road, -d, -1, -b, -a, 1 / 55.0, (lo, hi), mix=mix))
        elif sg.scene in ("local", "crossing"):
            _statics_local(tab, road, rng_st, sg, tab.keep_out, 0.35 if sg.scene == "local" else 0.2)
        elif sg.scene == "parking-lot":
            _statics_parking(tab, road, rng_st, sg)
        else:
            _statics_other(tab, road, rng_st, sg)


def build_drive(scene: str, seconds: float, seed: int, t_start: float = 100.0) -> DriveLayout:
    """The world of one drive: road, segments, ego plan, static content and traffic."""
    rng_plan = _rng(seed, 12)
    t_begin = t_start - PRE_ROLL_S
    t_end = t_start + seconds + 2.0
    segments = _timed_segments(plan_segments(scene, seconds, seed), t_start, t_begin, t_end, rng_plan)
    _plan_crossing_stops(segments, t_start, t_end, rng_plan)
    ego = plan_ego(segments, t_begin, t_end + 1.0, rng_plan)
    for sg in segments:
        sg.s0 = float(ego.s_at(max(sg.t0, t_begin)))
        sg.s1 = float(ego.s_at(min(sg.t1, t_end + 1.0)))
    segments[0].s0 -= 800.0
    segments[-1].s1 += 800.0
    road = _build_road(segments, rng_plan, _rng(seed, 13))
    bounds = np.array([sg.s0 for sg in segments] + [segments[-1].s1])
    limits = np.array([sg.limit for sg in segments])
    lanes: list[Lane] = [
        Lane(road, EGO_LANE_D, 1, bounds[0], bounds[-1], 1 / 80.0, (0.0, 0.0), zones=(bounds, limits),
             ego_lane=True),
        Lane(road, -EGO_LANE_D, -1, -bounds[-1], -bounds[0], 1 / 70.0, (0.0, 0.0), zones=(bounds, limits)),
    ]
    tab = ObjectTable()
    rng_st = _rng(seed, 14)
    _add_crossings(tab, lanes, road, segments, ego, rng_st, _rng(seed, 15))
    _add_scene_content(tab, lanes, road, segments, rng_st)

    def scene_of_s(s: float) -> str:
        i = int(np.clip(np.searchsorted(bounds, s, side="right") - 1, 0, len(segments) - 1))
        return segments[i].scene

    world = TrafficWorld(road, EGO_LANE_D, ego, lanes, tab.freeze(), t_begin, t_end + 1.0, seed,
                         scene_of_s=scene_of_s)
    return DriveLayout(world, segments, t_start, t_start + seconds)


def _add_crossing(tab: ObjectTable, lanes: list[Lane], road: Path, rng_st: np.random.Generator,
                  rng_lane: np.random.Generator, s_int: float, t_dec: float, t_go: float) -> None:
    """An intersection at s_int: a perpendicular road with two lanes, signals, corner buildings."""
    x, y, h = (float(q) for q in road.point(s_int, 0.0))
    hc = h + math.pi / 2
    cross = Path(x - 200.0 * math.cos(hc), y - 200.0 * math.sin(hc), hc, s_start=-200.0).append(400.0)
    green = (t_dec + 2.0, t_go - 2.5)
    red = [(-1e9, green[0]), (green[1], 1e9)] if green[1] > green[0] else [(-1e9, 1e9)]
    speed = (float(rng_lane.uniform(9.0, 11.0)), float(rng_lane.uniform(11.0, 13.5)))
    for d, direction in ((-1.9, 1), (1.9, -1)):
        lanes.append(Lane(cross, d, direction, -150.0, 150.0, 1 / 45.0, speed,
                          mix=(0.85, 0.12, 0.03), parallel=False, stops=[StopLine(-8.0, red)]))
    # Corner buildings along the crossing road, signal poles at the corners.
    for side in (-1, 1):
        for sgn in (-1, 1):
            a, b = 16.0, 150.0
            d = side * float(rng_st.uniform(9.0, 12.0))
            xs = np.array([sgn * a, sgn * b])
            px, py, _ = cross.point(xs, d)
            tab.add_segmented(float(px[0]), float(py[0]), float(px[1]), float(py[1]), 0.4, 0.0,
                              float(rng_st.uniform(6, 20)), WALL, float(rng_st.uniform(0.2, 0.5)),
                              BUILDING)
            px, py, _ = road.point(s_int + sgn * 7.5, side * 6.5)
            tab.add(float(px), float(py), 0.25, 0.25, 0.0, 0.0, 5.0, POLE, 0.4, METAL_POLE)


def vehicles_near(world: TrafficWorld, t: float, radius: float = 60.0) -> int:
    """Number of vehicles (moving or parked) within `radius` of the ego at time t."""
    snap = world.snapshot(t)
    m = snap.kinds == VEHICLE
    d = np.hypot(snap.cuboids[m, 0] - snap.ego_pose[0], snap.cuboids[m, 1] - snap.ego_pose[1])
    return int((d < radius).sum())


__all__ = ["SCENES", "SCENE_SHARES", "SCENE_CODES", "SCENE_CHOICES", "Segment", "DriveLayout",
           "plan_segments", "plan_ego", "build_drive", "vehicles_near"]

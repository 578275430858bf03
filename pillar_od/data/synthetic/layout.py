"""Procedural street scenes: roads, traffic, parked cars, people and distractors.

The ego vehicle drives along a main road at the origin, heading +x (give or take the road's
small angle); up to ``max_cross_roads`` roads cross it. Along every road side, from the kerb
outwards: kerb stones, trees, poles and street furniture on the pavement, pedestrians, then a
frontage of buildings, walls, hedges, open ground or a parking lot. Vehicles drive in the
lanes and park in parking strips and lots; cyclists ride near the kerb.

Placement proposes candidates with bird's-eye footprints and resolves collisions once
(``footprints.resolve_overlaps``), in priority order: the ego vehicle, infrastructure, moving
vehicles, parked vehicles, cyclists, pedestrians. Labelled objects never overlap each other,
infrastructure or the ego vehicle; infrastructure may overlap infrastructure (a tree in front
of a facade). Every random draw comes from the frame's generator, in a fixed order.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from . import objects
from .config import SceneConfig
from .footprints import resolve_overlaps
from .ground import GroundSurface
from .portable_math import sincos_scalar
from .scene import Road, Scene, SceneBuilder

EGO_SIZE = (5.0, 2.2)  # footprint kept free around the sensor (m)
GROUP_EGO, GROUP_INFRA, GROUP_MOVING, GROUP_PARKED, GROUP_CYCLIST, GROUP_PEDESTRIAN = range(6)
LABELLED_GROUPS = (GROUP_MOVING, GROUP_PARKED, GROUP_CYCLIST, GROUP_PEDESTRIAN)


@dataclass
class _Candidate:
    group: int
    x: float
    y: float
    heading: float
    length: float  # footprint, inflated by the margin
    width: float
    build: Callable[[SceneBuilder, np.random.Generator], object] | None  # adds the object


class _Plan:
    """Candidates to place; :meth:`resolve` keeps a collision-free subset."""

    def __init__(self, half_extent: float):
        self.half_extent = half_extent
        self.items: list[_Candidate] = []
        self.unchecked: list[Callable[[SceneBuilder, np.random.Generator], object]] = []  # kerbs: no checks

    def inside(self, x: float, y: float) -> bool:
        """Labelled objects are kept within ``half_extent`` of the sensor (a disc: the square's
        corners lie beyond any sensor range that the extent is made for)."""
        return x * x + y * y <= self.half_extent * self.half_extent

    def add(self, group: int, x, y, heading, footprint, margin, build) -> None:
        """A candidate at ``(x, y)`` (metres) turned by ``heading`` (radians) whose
        ``footprint`` ``(length, width)`` (metres), inflated by ``margin`` on every side, must
        not overlap another's; ``build(builder, rng)`` adds it once kept (None: keep the space
        free). Labelled objects outside :meth:`inside` are dropped at once."""
        x, y = float(x), float(y)
        if group in LABELLED_GROUPS and not self.inside(x, y):
            return
        length, width = footprint
        self.items.append(_Candidate(group, x, y, float(heading), length + 2 * margin, width + 2 * margin, build))

    def resolve(self) -> list[_Candidate]:
        items = sorted(self.items, key=lambda c: c.group)  # stable: generation order within a group
        center = np.array([[c.x, c.y] for c in items])
        half = np.array([[c.length / 2, c.width / 2] for c in items])
        heading = np.array([c.heading for c in items])
        group = np.array([c.group for c in items])
        labelled = np.isin(group, LABELLED_GROUPS)
        ego = group == GROUP_EGO
        check = labelled[:, None] | labelled[None, :] | ego[:, None] | ego[None, :]
        keep = resolve_overlaps(center, half, heading, check)
        return [c for c, k in zip(items, keep) if k and c.build is not None]


def _kerb_piece(
    x: float, y: float, heading: float, length: float
) -> Callable[[SceneBuilder, np.random.Generator], object]:
    """Adds one kerb segment (bound now, built after the checked objects)."""
    return lambda builder, rng: builder.add_kerb(x, y, heading, length)


def _wall_piece(
    x: float, y: float, heading: float, length: float, height: float
) -> Callable[[SceneBuilder, np.random.Generator], object]:
    """Adds one wall piece ``length`` x 0.3 m, ``height`` m high (bound now, built once kept)."""
    return lambda builder, rng: builder.add_wall(x, y, heading, length, height)


def _bush_piece(
    x: float, y: float, heading: float, length: float
) -> Callable[[SceneBuilder, np.random.Generator], object]:
    """Adds one piece of hedge ``length`` m long (bound now, built once kept)."""
    return lambda builder, rng: builder.add_bush(x, y, heading, length, rng=rng)


def _u(rng, low: float, high: float) -> float:
    return low + (high - low) * float(rng.random())


def _clip_line(base: np.ndarray, direction: np.ndarray, half_extent: float):
    """``(s0, s1)`` where ``base + s * direction`` lies inside the square, or None."""
    s0, s1 = -np.inf, np.inf
    for k in range(2):
        if abs(direction[k]) < 1e-9:
            if abs(base[k]) > half_extent:
                return None
            continue
        a = (-half_extent - base[k]) / direction[k]
        b = (half_extent - base[k]) / direction[k]
        s0, s1 = max(s0, min(a, b)), min(s1, max(a, b))
    return (s0, s1) if s1 > s0 else None


def _free_intervals(road: Road, v: float, roads: list[Road], half_extent: float, clearance: float):
    """Intervals of ``s`` along the line at offset ``v`` of ``road`` inside the scene square and
    outside every other road's full width (pavements included) widened by ``clearance``."""
    base = np.asarray(road.origin) + v * road.normal
    span = _clip_line(base, road.direction, half_extent + 5.0)
    if span is None:
        return []
    intervals = [span]
    for other in roads:
        if other is road:
            continue
        width = max(other.outer(-1), other.outer(1)) + clearance
        # Offset of the line from the other road's centre line, and its rate along s (explicit
        # products: a BLAS dot may fuse them differently on other machines).
        c0 = float((base[0] - other.origin[0]) * other.normal[0] + (base[1] - other.origin[1]) * other.normal[1])
        c1 = float(road.direction[0] * other.normal[0] + road.direction[1] * other.normal[1])
        if abs(c1) < 1e-6:
            if abs(c0) < width:
                return []
            continue
        a, b = sorted(((-width - c0) / c1, (width - c0) / c1))
        cut = []
        for lo, hi in intervals:
            if hi <= a or lo >= b:
                cut.append((lo, hi))
                continue
            if lo < a:
                cut.append((lo, a))
            if hi > b:
                cut.append((b, hi))
        intervals = cut
    return [(lo, hi) for lo, hi in intervals if hi - lo > 1.0]


def _make_roads(config: SceneConfig, rng) -> list[Road]:
    lanes_lo, lanes_hi = config.lanes_per_direction

    def random_road(origin, heading, lanes):
        lane_width = _u(rng, *config.lane_width)
        median = 0.0 if lanes == 1 or rng.random() < 0.6 else _u(rng, 0.5, 3.0)
        parking = (bool(rng.random() < 0.6), bool(rng.random() < 0.6))
        return Road(
            origin=origin,
            heading=heading,
            lanes=lanes,
            lane_width=lane_width,
            median=median,
            parking=parking,
            pavement=_u(rng, 2.0, 5.0),
        )

    lanes = lanes_lo + int(rng.random() * (lanes_hi - lanes_lo + 1))
    heading = _u(rng, -0.06, 0.06)
    main = random_road((0.0, 0.0), heading, lanes)
    # Put the sensor in a forward lane (v < 0), a little off the lane centre.
    lane = int(rng.random() * lanes)
    v_ego = -(main.median / 2 + (lane + 0.5) * main.lane_width) + _u(rng, -0.3, 0.3)
    origin = (-v_ego * main.normal).tolist()
    main = replace(main, origin=tuple(origin))
    roads = [main]
    h = config.half_extent
    count = 0 if rng.random() < 0.35 else 1 + int(rng.random() * config.max_cross_roads)
    count = min(count, config.max_cross_roads)
    crossings: list[float] = []
    for _ in range(count):
        for _attempt in range(4):
            s = _u(rng, -0.75 * h, 0.75 * h)
            if all(abs(s - other) > 45.0 for other in crossings):
                crossings.append(s)
                break
    main_crosswalks = []
    for s in crossings:
        angle = main.heading + math.pi / 2 + _u(rng, -0.25, 0.25)
        lanes = 1 + int(rng.random() * lanes_hi)
        cross = random_road(main.point(s, 0.0), angle, lanes)
        skew = abs(sincos_scalar(angle - main.heading)[0])  # 1 when perpendicular
        main_reach = max(main.outer(-1), main.outer(1)) / max(skew, 0.5)
        cross_reach = max(cross.outer(-1), cross.outer(1)) / max(skew, 0.5)
        cross = replace(cross, crosswalks=(-main_reach - 2.5, main_reach + 2.5))
        main_crosswalks += [s - cross_reach - 2.5, s + cross_reach + 2.5]
        roads.append(cross)
    roads[0] = replace(main, crosswalks=tuple(main_crosswalks))
    return roads


def _vehicle_kind(rng, mix, parked: bool) -> str:
    weights = list(mix)
    if parked:  # fewer trucks and buses park at the kerb
        weights[2] *= 0.3
        weights[3] *= 0.1
    u = float(rng.random()) * sum(weights)
    for kind, weight in zip(objects.VEHICLE_KINDS, weights):
        if u < weight:
            return kind
        u -= weight
    return objects.VEHICLE_KINDS[max(k for k, w in enumerate(weights) if w > 0)]


def _vehicle(plan: _Plan, group: int, kind: str, x: float, y: float, heading: float, size, rng) -> None:
    plan.add(group, x, y, heading, size[:2], 0.15, lambda b, r, a=(x, y, heading, kind, size): b.add_vehicle(*a, rng=r))


def _lane_traffic(plan: _Plan, road: Road, config: SceneConfig, busy: float, rng) -> None:
    density = config.traffic_per_100m * busy / 100.0
    if density <= 0:
        return
    for v, direction in road.lane_offsets():
        span = _clip_line(np.asarray(road.origin) + v * road.normal, road.direction, plan.half_extent + 5)
        if span is None:
            continue
        heading = road.heading + (0.0 if direction > 0 else math.pi)
        s = span[0] + _u(rng, 0.0, 1.0 / density)
        while s < span[1]:
            kind = _vehicle_kind(rng, config.vehicle_mix, parked=False)
            size = objects.sample_vehicle_size(kind, rng)
            s += size[0] / 2
            lateral = min(0.35, max(-0.35, 0.15 * float(rng.standard_normal())))
            x, y = road.point(s, v + lateral)
            _vehicle(plan, GROUP_MOVING, kind, x, y, heading + 0.02 * float(rng.standard_normal()), size, rng)
            s += size[0] / 2 + 2.0 + float(rng.exponential(max(1.0 / density - 6.0, 1.0)))


def _parked(plan: _Plan, road: Road, roads, config: SceneConfig, busy: float, rng) -> None:
    occupancy = min(0.95, config.parked_per_100m * busy * 6.0 / 100.0)
    for side, has_parking in ((-1, road.parking[0]), (1, road.parking[1])):
        if not has_parking:
            continue
        v = side * (road.carriage_half + road.park_width / 2)
        heading = road.heading + (0.0 if side < 0 else math.pi)
        for lo, hi in _free_intervals(road, v, roads, plan.half_extent, 3.0):
            s = lo + _u(rng, 0.0, 3.0)
            while s < hi:
                kind = _vehicle_kind(rng, config.vehicle_mix, parked=True)
                size = objects.sample_vehicle_size(kind, rng)
                if s + size[0] > hi:
                    break
                if rng.random() < occupancy:
                    flip = math.pi if rng.random() < 0.1 else 0.0
                    x, y = road.point(s + size[0] / 2, v + side * _u(rng, -0.2, 0.25))
                    _vehicle(
                        plan, GROUP_PARKED, kind, x, y, heading + flip + 0.03 * float(rng.standard_normal()), size, rng
                    )
                s += size[0] + _u(rng, 0.6, 2.5)


def _parking_lot(plan: _Plan, road: Road, side: int, v0: float, lo: float, hi: float, busy: float, rng) -> None:
    """Rows of cars parked perpendicular to the road behind the pavement."""
    occupancy = min(0.95, max(0.1, _u(rng, 0.3, 0.9) * busy))
    rows = 1 + int(rng.random() * 2)
    spacing = _u(rng, 2.6, 3.0)
    for row in range(rows):
        v = side * (v0 + 3.0 + row * 6.5)
        facing = road.heading + side * math.pi / 2 + (math.pi if row % 2 else 0.0)
        s = lo + spacing / 2
        while s < hi - spacing / 2:
            if rng.random() < occupancy:
                kind = "car" if rng.random() < 0.85 else "van"
                size = objects.sample_vehicle_size(kind, rng)
                flip = math.pi if rng.random() < 0.3 else 0.0
                x, y = road.point(s, v + _u(rng, -0.3, 0.3))
                _vehicle(plan, GROUP_PARKED, kind, x, y, facing + flip + 0.04 * float(rng.standard_normal()), size, rng)
            s += spacing


def _frontage(plan: _Plan, road: Road, roads, config: SceneConfig, busy: float, rng) -> None:
    """Behind each pavement, segment after segment: a building (``building_probability``),
    else a parking lot (``parking_lot_probability`` of the rest), a wall, a hedge or open
    ground."""
    for side in (-1, 1):
        v0 = road.outer(side) + _u(rng, 0.0, 2.5)
        for lo, hi in _free_intervals(road, side * v0, roads, plan.half_extent, 1.0):
            s = lo
            while s < hi - 2.0:
                length = min(hi - s, _u(rng, 8.0, 30.0))
                other = rng.random()  # picks what stands here if it is not a building
                if rng.random() < config.building_probability:
                    _building(plan, road, side, v0, s, length, rng)
                elif other < config.parking_lot_probability:
                    if hi - s > 15:
                        length = min(hi - s, _u(rng, 15.0, 45.0))
                        _parking_lot(plan, road, side, v0, s, s + length, busy, rng)
                else:
                    rest = (other - config.parking_lot_probability) / (1.0 - config.parking_lot_probability)
                    if rest < 0.4:
                        _wall(plan, road, side, v0, s, length, rng)
                    elif rest < 0.7:
                        _hedge(plan, road, side, v0, s, length, rng)
                    # otherwise open ground
                s += length + (_u(rng, 1.0, 6.0) if rng.random() < 0.4 else 0.0)


def _building(plan: _Plan, road: Road, side: int, v0: float, s: float, length: float, rng) -> None:
    depth = _u(rng, 8.0, 20.0)
    u = float(rng.random())
    height = 3.5 + 21.0 * (u * u)  # mostly low, some towers (u * u, not u ** 2: libm pow)
    x, y = road.point(s + length / 2, side * (v0 + depth / 2))
    # The shop front is on the building's +y face: make it face the road.
    heading = road.heading + (0.0 if side < 0 else math.pi)
    plan.add(
        GROUP_INFRA,
        x,
        y,
        heading,
        (length, depth),
        0.0,
        lambda b, r, a=(x, y, heading, length, depth, height): b.add_building(*a, rng=r),
    )


def _wall(plan: _Plan, road: Road, side: int, v0: float, s: float, length: float, rng) -> None:
    height = _u(rng, 0.8, 2.4)
    pieces = max(1, int(math.ceil(length / 8.0)))  # short pieces follow the ground
    piece = length / pieces
    for x, y in _piece_centres(road, s, length, pieces, side * (v0 + 0.15)):
        plan.add(GROUP_INFRA, x, y, road.heading, (piece, 0.3), 0.0, _wall_piece(x, y, road.heading, piece, height))


def _hedge(plan: _Plan, road: Road, side: int, v0: float, s: float, length: float, rng) -> None:
    pieces = max(1, int(length / 4.0))
    piece = length / pieces
    for x, y in _piece_centres(road, s, length, pieces, side * (v0 + 0.6)):
        plan.add(GROUP_INFRA, x, y, road.heading, (piece, 1.2), 0.0, _bush_piece(x, y, road.heading, piece))


def _piece_centres(road: Road, s: float, length: float, pieces: int, v: float) -> list[tuple[float, float]]:
    """``(x, y)`` centres (metres) of ``pieces`` equal pieces of ``[s, s + length]`` along
    ``road`` at the offset ``v`` from its centre line."""
    return [road.point(s + (k + 0.5) * length / pieces, v) for k in range(pieces)]


def _pavement(plan: _Plan, road: Road, roads, config: SceneConfig, busy: float, rng) -> None:
    """Kerbs, trees, poles and furniture along each side; pedestrians on the pavement."""
    h = plan.half_extent
    for side in (-1, 1):
        kerb = road.kerb(side)
        for lo, hi in _free_intervals(road, side * kerb, roads, h, 0.5):
            pieces = max(1, int(math.ceil((hi - lo) / 6.0)))
            step = (hi - lo) / pieces
            for k in range(pieces):
                x, y = road.point(lo + (k + 0.5) * step, side * (kerb + 0.075))
                plan.unchecked.append(_kerb_piece(x, y, road.heading, step))
        for lo, hi in _free_intervals(road, side * (kerb + 0.7), roads, h, 1.0):
            length = hi - lo
            # Trees and poles near the kerb.
            for _ in range(int(rng.poisson(config.trees_per_100m * length / 100.0))):
                s = _u(rng, lo, hi)
                x, y = road.point(s, side * (kerb + _u(rng, 0.5, 1.0)))
                if x * x + y * y < 64.0:  # a crown must not enclose the sensor
                    continue
                plan.add(GROUP_INFRA, x, y, 0.0, (0.45, 0.45), 0.05, lambda b, r, a=(x, y): b.add_tree(*a, rng=r))
            for _ in range(int(rng.poisson(config.poles_per_100m * length / 100.0))):
                s = _u(rng, lo, hi)
                x, y = road.point(s, side * (kerb + _u(rng, 0.3, 0.6)))
                light = rng.random() < 0.6
                height = _u(rng, 6.0, 9.0) if light else _u(rng, 2.6, 4.0)
                arm = road.heading - side * math.pi / 2 if light else None
                sign = (not light) or rng.random() < 0.2
                plan.add(
                    GROUP_INFRA,
                    x,
                    y,
                    0.0,
                    (0.3, 0.3),
                    0.05,
                    lambda b, r, a=(x, y, height, arm, sign): b.add_pole(*a, rng=r),
                )
            for _ in range(int(rng.poisson(config.clutter_per_100m * length / 100.0))):
                s = _u(rng, lo, hi)
                kind, size = objects.sample_clutter(rng)
                x, y = road.point(s, side * (kerb + _u(rng, 0.4, max(0.5, road.pavement - 0.5))))
                heading = road.heading + (math.pi / 2 if rng.random() < 0.2 else 0.0)
                plan.add(
                    GROUP_INFRA,
                    x,
                    y,
                    heading,
                    size[:2],
                    0.05,
                    lambda b, r, a=(kind, x, y, heading, size): b.add_clutter(*a),
                )
        # Pedestrians on the pavement (not on other roads' carriageways).
        for lo, hi in _free_intervals(road, side * (kerb + road.pavement / 2), roads, h, -max(road.pavement, 0.5)):
            count = int(rng.poisson(config.pedestrians_per_100m * busy * (hi - lo) / 100.0))
            for _ in range(count):
                s = _u(rng, lo, hi)
                v = side * (kerb + _u(rng, 0.35, max(0.4, road.pavement - 0.35)))
                group = 1 + (int(rng.random() * 3) if rng.random() < 0.2 else 0)
                heading = (
                    road.heading + (0.0 if rng.random() < 0.5 else math.pi) + 0.15 * float(rng.standard_normal())
                    if rng.random() < 0.7
                    else _u(rng, -math.pi, math.pi)
                )
                for member in range(group):
                    x, y = road.point(s + member * _u(rng, 0.7, 1.2), v + _u(rng, -0.4, 0.4) * (member > 0))
                    _pedestrian(plan, x, y, heading + 0.1 * float(rng.standard_normal()), rng)


def _pedestrian(plan: _Plan, x: float, y: float, heading: float, rng) -> None:
    walking = rng.random() < 0.8
    size = objects.sample_pedestrian_size(rng, walking)
    gait = _u(rng, 0.3, 1.0) * (1.0 if rng.random() < 0.5 else -1.0) if walking else 0.0
    plan.add(
        GROUP_PEDESTRIAN,
        x,
        y,
        heading,
        size[:2],
        0.05,
        lambda b, r, a=(x, y, heading, size, gait): b.add_pedestrian(*a, rng=r),
    )


def _crossings_and_cyclists(plan: _Plan, road: Road, config: SceneConfig, busy: float, rng) -> None:
    for s_c in road.crosswalks:
        for _ in range(int(rng.poisson(1.2 * busy * config.pedestrians_per_100m / 3.0))):
            s = s_c + _u(rng, -1.5, 1.5)
            v = _u(rng, -road.carriage_half, road.carriage_half)
            x, y = road.point(s, v)
            heading = road.heading + (math.pi / 2 if rng.random() < 0.5 else -math.pi / 2)
            _pedestrian(plan, x, y, heading + 0.1 * float(rng.standard_normal()), rng)
    span = _clip_line(np.asarray(road.origin), road.direction, plan.half_extent)
    if span is None:
        return
    length = span[1] - span[0]
    for _ in range(int(rng.poisson(config.cyclists_per_100m * busy * 2 * length / 100.0))):
        side = -1 if rng.random() < 0.5 else 1
        s = _u(rng, *span)
        on_pavement = rng.random() < 0.2
        if on_pavement:
            v = side * (road.kerb(side) + road.pavement / 2)
        else:
            v = side * (road.carriage_half - _u(rng, 0.6, 1.0))
        heading = road.heading + (0.0 if side < 0 else math.pi) + 0.05 * float(rng.standard_normal())
        size = objects.sample_cyclist_size(rng)
        x, y = road.point(s, v)
        plan.add(
            GROUP_CYCLIST, x, y, heading, size[:2], 0.1, lambda b, r, a=(x, y, heading, size): b.add_cyclist(*a, rng=r)
        )


def generate_scene(config: SceneConfig, rng: np.random.Generator) -> Scene:
    """A random street scene drawn from ``rng`` (the same draws give the same scene)."""
    h = config.half_extent
    ground = GroundSurface.random(rng, h, config.ground_slope_max, config.ground_bumps, config.ground_bump_height)
    busy = _u(rng, *config.busyness)
    roads = _make_roads(config, rng)
    builder = SceneBuilder(ground=ground, roads=list(roads), terrain_reflectivity=_u(rng, 0.12, 0.35))
    plan = _Plan(h)
    plan.add(GROUP_EGO, 0.0, 0.0, 0.0, EGO_SIZE, 0.3, None)
    for road in roads:
        _frontage(plan, road, roads, config, busy, rng)
        _pavement(plan, road, roads, config, busy, rng)
    for road in roads:
        _lane_traffic(plan, road, config, busy, rng)
        _parked(plan, road, roads, config, busy, rng)
        _crossings_and_cyclists(plan, road, config, busy, rng)
    # Styles (paint, proportions, gait) are drawn while building, in placement order.
    for candidate in plan.resolve():
        if candidate.build is not None:  # resolve() keeps only those with a build
            candidate.build(builder, rng)
    for build in plan.unchecked:
        build(builder, rng)
    return builder.build()

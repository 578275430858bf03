"""Objects as compositions of primitives: vehicles, pedestrians, cyclists and distractors.

Each ``add_*`` function appends an object's parts to a :class:`PrimitiveBuffer`. Labelled
objects start from their nominal box ``(l, w, h)`` standing on the ground, and every part is
built inside that box, inset by :data:`LABEL_MARGIN` on the sides and the top, so the label box
contains the object tightly. Parts are written in the object's frame (x along the heading,
z up, origin at the box centre) and posed by :func:`_add_parts`.

``rng`` draws the style (proportions, paint, gait); ``None`` gives the nominal style, which
hand-made test scenes use.
"""

from __future__ import annotations

import math

import numpy as np

from .portable_math import sincos_scalar
from .primitives import BOX, ELLIPSOID, GLASS, OPAQUE, RETRO, SPARSE, PrimitiveBuffer

# Parts stay this far (metres) inside the label box's sides and top, so that surface returns,
# moved by range noise, still fall inside the box.
LABEL_MARGIN = 0.05

VEHICLE_KINDS = ("car", "van", "truck", "bus")

# (mean, std, min, max) of length, width, height per vehicle kind, metres.
VEHICLE_SIZES = {
    "car": ((4.5, 0.35, 3.6, 5.3), (1.87, 0.09, 1.65, 2.08), (1.55, 0.13, 1.35, 1.95)),
    "van": ((5.3, 0.35, 4.6, 6.3), (2.02, 0.08, 1.85, 2.2), (2.15, 0.2, 1.8, 2.7)),
    "truck": ((8.5, 1.0, 7.0, 10.5), (2.5, 0.05, 2.35, 2.6), (3.3, 0.3, 2.8, 3.9)),
    "bus": ((12.0, 0.5, 10.5, 13.5), (2.55, 0.04, 2.45, 2.65), (3.2, 0.1, 3.0, 3.5)),
}


def _uniform(rng, low: float, high: float) -> float:
    return (low + high) / 2 if rng is None else low + (high - low) * float(rng.random())


def _clipped_normal(rng, mean, std, low, high) -> float:
    if rng is None:
        return mean
    return min(high, max(low, mean + std * float(rng.standard_normal())))


def sample_vehicle_size(kind: str, rng) -> tuple[float, float, float]:
    """A realistic ``(l, w, h)`` for a vehicle kind (nominal means when ``rng`` is None)."""
    if kind not in VEHICLE_SIZES:
        raise ValueError(f"vehicle kind must be one of {VEHICLE_KINDS}, got {kind!r}")
    length, width, height = (_clipped_normal(rng, *spec) for spec in VEHICLE_SIZES[kind])
    return length, width, height


def sample_pedestrian_size(rng, walking: bool = True) -> tuple[float, float, float]:
    """``(l, w, h)`` of a pedestrian: l 0.55-1.0 (longer when striding), w 0.6-0.9, h 1.5-1.95."""
    length = _uniform(rng, 0.65, 1.0) if walking else _uniform(rng, 0.55, 0.72)
    return length, _uniform(rng, 0.6, 0.9), _clipped_normal(rng, 1.72, 0.09, 1.5, 1.95)


def sample_cyclist_size(rng) -> tuple[float, float, float]:
    """``(l, w, h)`` of a cyclist with the bicycle: about 1.8 x 0.6-0.8 x 1.7 m."""
    return (
        _clipped_normal(rng, 1.8, 0.08, 1.6, 2.0),
        _uniform(rng, 0.6, 0.8),
        _clipped_normal(rng, 1.7, 0.06, 1.55, 1.9),
    )


def _paint(rng) -> float:
    """Car paint reflectivity: dark, mid or bright colours."""
    if rng is None:
        return 0.25
    u = float(rng.random())
    if u < 0.35:
        return _uniform(rng, 0.04, 0.12)
    if u < 0.75:
        return _uniform(rng, 0.15, 0.35)
    return _uniform(rng, 0.4, 0.7)


def _add_parts(
    buffer: PrimitiveBuffer,
    base,
    heading: float,
    centers,
    halves,
    pitch=None,
    *,
    shape: int = BOX,
    material: int = OPAQUE,
    reflectivity=0.3,
    density: float = 1.0,
    owner: int = -1,
    heading_sincos: tuple[float, float] | None = None,
) -> None:
    """Poses parts written in an object frame (origin ``base`` = ``(x, y, z)``, x along
    ``heading``): ``centers`` and ``halves`` are sequences of 3-tuples, ``pitch`` None or a
    ``(sines, cosines)`` pair, ``reflectivity`` a scalar or one value per part;
    ``heading_sincos`` spares recomputing ``sincos_scalar(heading)``."""
    s, c = sincos_scalar(heading) if heading_sincos is None else heading_sincos
    bx, by, bz = base
    per_part = isinstance(reflectivity, (list, tuple))
    for k, ((px, py, pz), half) in enumerate(zip(centers, halves)):
        ps, pc = (0.0, 1.0) if pitch is None else (pitch[0][k], pitch[1][k])
        buffer.add_part(
            shape,
            (bx + c * px - s * py, by + s * px + c * py, bz + pz),
            half,
            heading,
            ps,
            pc,
            material=material,
            reflectivity=reflectivity[k] if per_part else reflectivity,
            density=density,
            owner=owner,
        )


def _label_box(x: float, y: float, ground_z: float, length: float, width: float, height: float, heading: float):
    """``[7]`` float64 label box ``(x, y, ground_z + height / 2, length, width, height,
    heading)`` of an object standing on the ground at ``(x, y, ground_z)``."""
    return np.array([x, y, ground_z + height / 2, length, width, height, heading])


def _slab(x0, x1, y_half, z0, z1, y_center=0.0):
    """Centre and half size of an axis-aligned part spanning [x0, x1] x ±y_half x [z0, z1]."""
    return ((x0 + x1) / 2, y_center, (z0 + z1) / 2), ((x1 - x0) / 2, y_half, (z1 - z0) / 2)


def add_vehicle(
    buffer: PrimitiveBuffer, owner: int, kind: str, x: float, y: float, ground_z: float, heading: float, size, rng=None
) -> np.ndarray:
    """Appends a vehicle standing on the ground at ``(x, y, ground_z)``; returns its label box
    ``[7]`` float64 ``(x, y, ground_z + h/2, l, w, h, heading)``.

    Cars and vans: four wheels, a lower body, a cabin (glass for cars) and number plates;
    trucks: a cab, a cargo box, a chassis and three axles; buses: a body with a glass window
    band and a roof, and two axles.
    """
    if kind not in VEHICLE_SIZES:
        raise ValueError(f"vehicle kind must be one of {VEHICLE_KINDS}, got {kind!r}")
    length, width, height = (float(v) for v in size)
    if min(length, width, height) < 1.0:
        raise ValueError(f"vehicle size must be at least 1 m in each dimension, got {size}")
    m = LABEL_MARGIN
    hl, hw, bottom, top = length / 2 - m, width / 2 - m, -height / 2, height / 2 - m
    base = (x, y, ground_z + height / 2)
    paint = _paint(rng)
    centers, halves, materials, refl = [], [], [], []

    def part(x0, x1, y_half, z0, z1, material=OPAQUE, reflectivity=paint, y_center=0.0):
        c, h = _slab(x0, x1, y_half, z0, z1, y_center)
        centers.append(c)
        halves.append(h)
        materials.append(material)
        refl.append(reflectivity)

    def wheels(x_positions, radius, y_inset=0.03):
        tyre = 0.12 if kind in ("car", "van") else 0.18
        for xw in x_positions:
            for side in (-1.0, 1.0):
                part(
                    xw - radius,
                    xw + radius,
                    tyre,
                    bottom,
                    bottom + 2 * radius,
                    reflectivity=0.05,
                    y_center=side * (hw - tyre - y_inset),
                )

    if kind in ("car", "van"):
        radius = _uniform(rng, 0.29, 0.35) * (1.1 if kind == "van" else 1.0)
        clearance = _uniform(rng, 0.16, 0.24) * (1.1 if kind == "van" else 1.0)
        front_overhang = _uniform(rng, 0.17, 0.21) * length
        rear_overhang = _uniform(rng, 0.17, 0.23) * length
        wheels((hl - front_overhang, -hl + rear_overhang), radius)
        if kind == "car":
            belt = bottom + clearance + (height - clearance) * _uniform(rng, 0.42, 0.52)
            part(-hl, hl, hw, bottom + clearance, belt)
            cabin = length * _uniform(rng, 0.44, 0.58)
            shift = -length * _uniform(rng, 0.0, 0.1)
            part(shift - cabin / 2, shift + cabin / 2, hw - 0.09, belt, top, material=GLASS, reflectivity=0.06)
        else:
            belt = bottom + clearance + (height - clearance) * _uniform(rng, 0.38, 0.46)
            part(-hl, hl, hw, bottom + clearance, belt)
            hood = length * _uniform(rng, 0.1, 0.18)
            part(-hl, hl - hood, hw - 0.04, belt, top)
        plate_z = bottom + clearance + 0.25
        for end in (-1.0, 1.0):
            part(end * hl - 0.02, end * hl + 0.02, 0.26, plate_z, plate_z + 0.12, material=RETRO, reflectivity=0.9)
    elif kind == "truck":
        cab = _uniform(rng, 1.9, 2.5)
        gap = _uniform(rng, 0.15, 0.4)
        cab_top = min(top, bottom + _uniform(rng, 2.6, 3.1))
        cargo_floor = bottom + _uniform(rng, 0.85, 1.15)
        part(hl - cab, hl, hw, bottom + 0.4, cab_top)
        part(-hl, hl - cab - gap, hw, cargo_floor, top, reflectivity=_uniform(rng, 0.2, 0.6))
        part(-hl + 0.3, hl - 0.5, hw - 0.45, bottom + 0.45, cargo_floor, reflectivity=0.08)
        wheels((hl - cab / 2, -hl + 1.9, -hl + 0.85), 0.5)
    else:  # bus
        window_bottom = bottom + _uniform(rng, 1.05, 1.25)
        roof = top - _uniform(rng, 0.3, 0.45)
        part(-hl, hl, hw, bottom + 0.32, window_bottom)
        part(-hl, hl, hw - 0.03, window_bottom, roof, material=GLASS, reflectivity=0.08)
        part(-hl, hl, hw, roof, top)
        wheels((hl - 2.6, -hl + 3.1), 0.5)

    heading_sincos = sincos_scalar(heading)
    for material in sorted(set(materials)):
        sel = [k for k, mat in enumerate(materials) if mat == material]
        _add_parts(
            buffer,
            base,
            heading,
            [centers[k] for k in sel],
            [halves[k] for k in sel],
            material=material,
            reflectivity=[refl[k] for k in sel],
            owner=owner,
            heading_sincos=heading_sincos,
        )
    return _label_box(x, y, ground_z, length, width, height, heading)


def add_pedestrian(
    buffer: PrimitiveBuffer,
    owner: int,
    x: float,
    y: float,
    ground_z: float,
    heading: float,
    size,
    gait: float = 0.0,
    rng=None,
) -> np.ndarray:
    """Appends a pedestrian (head, torso, two legs and two arms as thin boxes) standing at
    ``(x, y, ground_z)``; ``gait`` in [-1, 1] sets the stride (0 standing, +-1 the widest stride
    the box length allows). Returns the label box ``[7]``."""
    length, width, height = (float(v) for v in size)
    if not (0.3 <= length <= 1.5 and 0.3 <= width <= 1.5 and 0.9 <= height <= 2.3):
        raise ValueError(f"pedestrian size must be about 0.3-1.5 x 0.3-1.5 x 0.9-2.3 m, got {size}")
    if not -1.0 <= gait <= 1.0:
        raise ValueError(f"gait must be in [-1, 1], got {gait}")
    m = LABEL_MARGIN
    bottom, top = -height / 2, height / 2 - m
    hip, shoulder = bottom + 0.53 * height, bottom + 0.8 * height
    torso_w = min(0.46, max(0.28, width - 2 * m - 0.22))
    leg_t, arm_t = 0.14, 0.09
    leg_len = hip - bottom - 0.01
    arm_len = 0.36 * height
    # Swing angle (radians) that keeps the legs inside the box: the foot moves leg_len * sin(a)
    # forward and sin(a) <= a, so a = reach / leg_len is safe. Arms swing less, in opposition.
    swing = gait * min(1.0, max(0.0, (length / 2 - m - leg_t) / leg_len))
    base = (x, y, ground_z + height / 2)
    head_h = min(0.24, 0.13 * height)
    cloth = _uniform(rng, 0.1, 0.5)
    centers = [(0.0, 0.0, top - head_h / 2), (0.0, 0.0, (hip - 0.04 + shoulder) / 2)]
    halves = [(0.1, 0.09, head_h / 2), (0.12, torso_w / 2, (shoulder - hip + 0.04) / 2)]
    (s_leg, c_leg), (s_arm, c_arm) = sincos_scalar(swing), sincos_scalar(0.7 * swing)
    # Head, torso, legs and arms in opposition (sin is odd and cos even, exactly).
    sin = (0.0, 0.0, s_leg, -s_leg, s_arm, -s_arm)
    cos = (1.0, 1.0, c_leg, c_leg, c_arm, c_arm)
    for k, side in ((2, 1.0), (3, -1.0)):
        # The leg hangs from the hip along its local -z; pitching by a tips it to -x by sin(a).
        centers.append((-sin[k] * leg_len / 2, side * torso_w / 4, hip - cos[k] * leg_len / 2))
        halves.append((leg_t / 2, 0.075, leg_len / 2))
    for k, side in ((4, 1.0), (5, -1.0)):
        y_arm = side * (torso_w / 2 + arm_t / 2 + 0.01)
        centers.append((-sin[k] * arm_len / 2, y_arm, shoulder - 0.03 - cos[k] * arm_len / 2))
        halves.append((arm_t / 2, arm_t / 2, arm_len / 2))
    pitch = (sin, cos)
    refl = [0.25] + [cloth] * 5
    _add_parts(buffer, base, heading, centers, halves, pitch, material=OPAQUE, reflectivity=refl, owner=owner)
    return _label_box(x, y, ground_z, length, width, height, heading)


def add_cyclist(
    buffer: PrimitiveBuffer, owner: int, x: float, y: float, ground_z: float, heading: float, size, rng=None
) -> np.ndarray:
    """Appends a cyclist: a bicycle (two sparse spoked wheels, a frame, a handlebar) and a rider
    (a forward-leaning torso, head, legs to the pedals, arms to the bar). Returns the label box."""
    length, width, height = (float(v) for v in size)
    if not (1.2 <= length <= 2.5 and 0.4 <= width <= 1.2 and 1.2 <= height <= 2.2):
        raise ValueError(f"cyclist size must be about 1.2-2.5 x 0.4-1.2 x 1.2-2.2 m, got {size}")
    m = LABEL_MARGIN
    bottom, top = -height / 2, height / 2 - m
    hl = length / 2 - m
    radius = min(0.34, (length - 2 * m) / 4.6)
    hub = hl - radius
    base = (x, y, ground_z + height / 2)
    paint, cloth = _uniform(rng, 0.1, 0.5), _uniform(rng, 0.1, 0.5)
    bar_half = min(0.3, width / 2 - m)
    # Spoked wheels: thin sparse discs (a tyre and a few spokes return, most rays pass).
    _add_parts(
        buffer,
        base,
        heading,
        [(hub, 0.0, bottom + radius), (-hub, 0.0, bottom + radius)],
        [(radius, 0.03, radius)] * 2,
        shape=ELLIPSOID,
        material=SPARSE,
        reflectivity=0.1,
        density=0.35,
        owner=owner,
    )
    centers = [(0.0, 0.0, bottom + radius + 0.2), (hub - 0.08, 0.0, bottom + 1.0)]
    halves = [(hub, 0.025, 0.13), (0.03, bar_half, 0.03)]
    pitch_sin, pitch_cos = [0.0] * 2, [1.0] * 2
    refl = [paint, paint]

    def limb(p0, p1, thickness, y_center):
        """A box from point p0 to p1 in the x-z plane of the object frame (pitch about y)."""
        dx, dz = p1[0] - p0[0], p1[1] - p0[1]
        span = math.sqrt(dx * dx + dz * dz)
        # The local +z axis pitched by a is (sin a, 0, cos a): align it with (dx, dz).
        centers.append(((p0[0] + p1[0]) / 2, y_center, (p0[1] + p1[1]) / 2))
        halves.append((thickness / 2, thickness / 2, span / 2))
        pitch_sin.append(dx / span)
        pitch_cos.append(dz / span)
        refl.append(cloth)

    hip = (-0.22, bottom + 1.0)
    head_h = 0.22
    shoulder = (0.05, top - head_h - 0.06)
    limb(hip, shoulder, 0.26, 0.0)  # torso, leaning forward
    centers.append((shoulder[0] + 0.06, 0.0, top - head_h / 2))
    halves.append((0.1, 0.09, head_h / 2))
    pitch_sin.append(0.0)
    pitch_cos.append(1.0)
    refl.append(0.25)
    crank = (-0.05, bottom + 0.33)
    crank_sin, crank_cos = sincos_scalar(_uniform(rng, 0.0, 2 * math.pi))
    for side in (1.0, -1.0):  # pedals on opposite sides of the crank
        pedal = (crank[0] + side * 0.17 * float(crank_cos), crank[1] + side * 0.17 * float(crank_sin))
        limb(hip, pedal, 0.13, side * 0.11)
        limb(shoulder, (hub - 0.1, bottom + 1.0), 0.08, side * min(0.2, bar_half - 0.04))
    _add_parts(
        buffer, base, heading, centers, halves, (pitch_sin, pitch_cos), material=OPAQUE, reflectivity=refl, owner=owner
    )
    return _label_box(x, y, ground_z, length, width, height, heading)


# Distractors: not labelled (owner -1).


def add_block(
    buffer: PrimitiveBuffer,
    x: float,
    y: float,
    z0: float,
    z1: float,
    heading: float,
    length: float,
    width: float,
    reflectivity: float,
    material: int = OPAQUE,
) -> None:
    """A box standing between heights z0 and z1: buildings, walls, kerbs, poles, furniture."""
    _add_parts(
        buffer,
        (x, y, 0.0),
        heading,
        [(0.0, 0.0, (z0 + z1) / 2)],
        [(length / 2, width / 2, (z1 - z0) / 2)],
        material=material,
        reflectivity=reflectivity,
    )


def add_building(
    buffer: PrimitiveBuffer,
    x: float,
    y: float,
    ground_z: float,
    heading: float,
    frontage: float,
    depth: float,
    height: float,
    rng=None,
) -> None:
    """A building block (x along the frontage); sometimes a glass shop front on its +y face
    (the side facing the street) and a setback upper storey."""
    refl = _uniform(rng, 0.15, 0.5)
    add_block(buffer, x, y, ground_z - 1.0, ground_z + height, heading, frontage, depth, refl)
    if rng is not None and rng.random() < 0.5 and frontage > 4:
        # Shop windows: a thin glass layer slightly proud of the facade.
        s, c = sincos_scalar(heading)
        off = depth / 2 + 0.03
        add_block(
            buffer,
            x - s * off,
            y + c * off,
            ground_z + 0.3,
            ground_z + 2.8,
            heading,
            frontage - 1.0,
            0.1,
            0.07,
            material=GLASS,
        )
    if rng is not None and rng.random() < 0.3 and height > 8:
        extra = _uniform(rng, 3.0, 10.0)
        add_block(
            buffer, x, y, ground_z + height, ground_z + height + extra, heading, frontage * 0.7, depth * 0.6, refl
        )


def add_pole(
    buffer: PrimitiveBuffer,
    x: float,
    y: float,
    ground_z: float,
    height: float,
    arm_heading: float | None,
    sign: bool,
    rng=None,
) -> None:
    """A pole (0.15-0.3 m square); a street-light arm towards ``arm_heading`` or a sign panel."""
    t = _uniform(rng, 0.15, 0.3)
    add_block(buffer, x, y, ground_z - 0.2, ground_z + height, 0.0, t, t, _uniform(rng, 0.3, 0.6))
    if arm_heading is not None:
        reach = _uniform(rng, 1.2, 2.5)
        s, c = sincos_scalar(arm_heading)
        add_block(
            buffer,
            x + c * reach / 2,
            y + s * reach / 2,
            ground_z + height - 0.15,
            ground_z + height,
            arm_heading,
            reach,
            0.15,
            0.4,
        )
    if sign:
        heading = 0.0 if arm_heading is None else arm_heading + math.pi / 2
        z = ground_z + min(height - 0.1, _uniform(rng, 2.0, 2.6))
        add_block(buffer, x, y, z - 0.35, z + 0.35, heading, 0.7, 0.04, 0.9, material=RETRO)


def add_tree(buffer: PrimitiveBuffer, x: float, y: float, ground_z: float, rng=None) -> float:
    """A trunk and a sparse, noisy crown (a foliage ellipsoid); returns the crown radius."""
    trunk_h = _uniform(rng, 2.0, 3.8)
    trunk_t = _uniform(rng, 0.25, 0.45)
    add_block(buffer, x, y, ground_z - 0.2, ground_z + trunk_h + 0.5, 0.0, trunk_t, trunk_t, _uniform(rng, 0.2, 0.4))
    radius = _uniform(rng, 1.6, 3.5)
    rz = radius * _uniform(rng, 0.7, 1.1)
    _add_parts(
        buffer,
        (x, y, ground_z + trunk_h + 0.7 * rz),
        _uniform(rng, 0.0, math.pi),
        [(0.0, 0.0, 0.0)],
        [(radius, radius * _uniform(rng, 0.8, 1.0), rz)],
        shape=ELLIPSOID,
        material=SPARSE,
        reflectivity=_uniform(rng, 0.3, 0.6),
        density=_uniform(rng, 0.3, 0.6),
    )
    return radius


def add_bush(
    buffer: PrimitiveBuffer, x: float, y: float, ground_z: float, heading: float, length: float, rng=None
) -> None:
    """A bush or hedge: a low foliage ellipsoid ``length`` m long."""
    width = _uniform(rng, 0.6, 1.4)
    height = _uniform(rng, 0.5, 1.4)
    _add_parts(
        buffer,
        (x, y, ground_z + 0.4 * height),
        heading,
        [(0.0, 0.0, 0.0)],
        [(length / 2, width / 2, height / 2)],
        shape=ELLIPSOID,
        material=SPARSE,
        reflectivity=_uniform(rng, 0.3, 0.6),
        density=_uniform(rng, 0.5, 0.8),
    )


# Street furniture: (length, width, height) ranges; some are shaped like small objects on purpose.
CLUTTER = {
    "bin": ((0.5, 0.7), (0.5, 0.7), (0.9, 1.2)),
    "bollard": ((0.15, 0.25), (0.15, 0.25), (0.7, 1.1)),
    "bench": ((1.5, 2.0), (0.5, 0.7), (0.45, 0.9)),
    "box": ((0.8, 1.5), (0.5, 1.0), (1.0, 1.6)),
}


def add_clutter(buffer: PrimitiveBuffer, kind: str, x: float, y: float, ground_z: float, heading: float, size) -> None:
    """A piece of street furniture (``kind`` in CLUTTER) of ``size`` (l, w, h)."""
    if kind not in CLUTTER:
        raise ValueError(f"clutter kind must be one of {sorted(CLUTTER)}, got {kind!r}")
    length, width, height = size
    add_block(buffer, x, y, ground_z - 0.05, ground_z + height, heading, length, width, 0.35)


def sample_clutter(rng) -> tuple[str, tuple[float, float, float]]:
    kinds = sorted(CLUTTER)
    kind = kinds[int(rng.random() * len(kinds))]
    length, width, height = (_uniform(rng, *r) for r in CLUTTER[kind])
    return kind, (length, width, height)

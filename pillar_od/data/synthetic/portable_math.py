"""Sine and cosine from additions and multiplications only, so that results are bitwise equal
on every machine.

numpy's ``sin`` / ``cos`` dispatch to different SIMD implementations by CPU (AVX-512 builds use
other code than AVX2 ones) and may differ in the last bit. The synthetic dataset promises that
frame ``i`` is the same array everywhere, so every angle that shapes geometry goes through
these functions instead. IEEE-754 addition, multiplication, division and square root are
correctly rounded, hence identical on every conforming machine, and numpy never fuses them.

Accuracy: about 1e-16 absolute for |x| < 1e5 (Cody-Waite reduction by pi/2 with a three-part
constant, Taylor series to degree 21 on [-pi/4, pi/4]).
"""

from __future__ import annotations

import math

import numpy as np

# pi/2 split into three parts whose leading two have 33 significant bits, so that k * part is
# exact for |k| < 2**20 (from the classic fdlibm reduction).
_PIO2_1 = 1.57079632673412561417e00
_PIO2_2 = 6.07710050630396597660e-11
_PIO2_3 = 2.02226624879595063154e-21
_TWO_OVER_PI = 2.0 / math.pi

# Taylor coefficients (-1)^k / (2k+1)! and (-1)^k / (2k)!; Python's int / int is correctly rounded.
_SIN_COEF = [(-1) ** k / math.factorial(2 * k + 1) for k in range(11)]
_COS_COEF = [(-1) ** k / math.factorial(2 * k) for k in range(11)]


def _horner(x2: np.ndarray, coefficients: list[float]) -> np.ndarray:
    acc = np.full_like(x2, coefficients[-1])
    for c in reversed(coefficients[:-1]):
        acc = acc * x2 + c
    return acc


def sincos(angle) -> tuple[np.ndarray, np.ndarray]:
    """``(sin(angle), cos(angle))`` as float64 arrays of the input's shape (radians).

    Raises ValueError for non-finite angles or |angle| >= 1e5, where the reduction would
    lose accuracy (no geometry here needs such angles).
    """
    x = np.asarray(angle, dtype=np.float64)
    if not np.all(np.isfinite(x)):
        raise ValueError("sincos: angle must be finite")
    if x.size and np.max(np.abs(x)) >= 1e5:
        raise ValueError(f"sincos: |angle| must be < 1e5 rad, got {np.max(np.abs(x)):.3g}")
    k = np.rint(x * _TWO_OVER_PI)
    r = ((x - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_3  # r in [-pi/4, pi/4]
    r2 = r * r
    s = r * _horner(r2, _SIN_COEF)
    c = _horner(r2, _COS_COEF)
    quadrant = np.mod(k.astype(np.int64), 4)
    # sin(r + q pi/2): q=0 -> (s, c); 1 -> (c, -s); 2 -> (-s, -c); 3 -> (-c, s)
    sin = np.choose(quadrant, [s, c, -s, -c])
    cos = np.choose(quadrant, [c, -s, -c, s])
    return sin, cos


def sincos_scalar(angle: float) -> tuple[float, float]:
    """:func:`sincos` of one Python float, with Python floats (the same operations in the same
    order, hence the same bits, at a fraction of numpy's per-call cost)."""
    x = float(angle)
    if not math.isfinite(x) or abs(x) >= 1e5:
        raise ValueError(f"sincos: angle must be finite and |angle| < 1e5 rad, got {x}")
    k = float(round(x * _TWO_OVER_PI))
    r = ((x - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_3
    r2 = r * r
    s = _SIN_COEF[-1]
    for c in reversed(_SIN_COEF[:-1]):
        s = s * r2 + c
    s = r * s
    c = _COS_COEF[-1]
    for coef in reversed(_COS_COEF[:-1]):
        c = c * r2 + coef
    quadrant = int(k) % 4
    return ((s, c), (c, -s), (-s, -c), (-c, s))[quadrant]

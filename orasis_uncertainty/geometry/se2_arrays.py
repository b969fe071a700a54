"""SE(2) kernels on raw arrays: poses ``(..., 3) = [x, y, theta]`` (any leading batch shape),
tangents ``(..., 3) = (rho_x, rho_y, omega)``; no validation.

The one implementation of the SE(2) group arithmetic (conventions in :mod:`.se2`, which
re-exports every name here): right perturbations, theta kept in (-pi, pi], Taylor series
below :data:`SERIES_THRESHOLD` instead of cancelling closed forms. The ``*_float`` kernels
are scalar Python for one element (the per-message and per-factor paths); the others are a
fixed number of numpy passes over the batch.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from orasis_uncertainty.geometry import so3

__all__ = [
    "DOF",
    "SERIES_THRESHOLD",
    "ad",
    "adjoint",
    "between",
    "between_entries",
    "compose",
    "cos_sin",
    "exp",
    "from_matrix",
    "half_angle_cot",
    "hat",
    "inverse",
    "inverse_adjoint",
    "inverse_left_jacobian",
    "inverse_right_jacobian",
    "jacobian_coeffs",
    "jacobian_coeffs_float",
    "left_jacobian",
    "log",
    "log_float",
    "log_heading_float",
    "right_jacobian",
    "to_matrix",
    "transform_points",
    "vee",
    "wrap_angle",
]

DOF = 3
_PI = math.pi
_TWO_PI = 2.0 * math.pi
SERIES_THRESHOLD = 0.1  # below this |theta|, series replace cancelling closed forms
_sin = math.sin


def wrap_angle(a: Any) -> Any:
    """Wrap angle(s) to (-pi, pi]. Works on floats and arrays (returns a new array)."""
    if isinstance(a, float):
        return a if -_PI < a <= _PI else _PI - (_PI - a) % _TWO_PI
    out = np.array(a, dtype=np.float64)
    _wrap_inplace(out)
    return out[()] if out.ndim == 0 else out


def _wrap_inplace(th: np.ndarray, scratch: np.ndarray | None = None) -> None:
    """Wrap an array of angles to (-pi, pi] in place (angles already inside are untouched).

    ``th - 2 pi ceil((th - pi) / (2 pi))`` in a temporary, then a fix-up of the rare
    boundary cases that rounding pushes to exactly -pi or just past pi.
    """
    if th.ndim == 0:
        th[()] = wrap_angle(float(th))
        return
    if scratch is None or scratch.shape != th.shape:
        k = th - _PI
    else:  # reuse a free buffer of the caller (saves one allocation in big batches)
        k = np.subtract(th, _PI, out=scratch)
    k *= 1.0 / _TWO_PI
    np.ceil(k, out=k)
    if not k.any():
        return
    k *= _TWO_PI
    th -= k
    low = th <= -_PI
    if low.any():
        th[low] += _TWO_PI
    high = th > _PI
    if high.any():
        th[high] -= _TWO_PI


def cos_sin(theta: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(cos theta, sin theta)`` as two new arrays, from one transcendental call.

    Half-angle form: with ``u = tan(theta/2)`` and ``d = 1 / (1 + u^2)``,
    ``cos = 2 d - 1`` and ``sin = 2 u d`` (valid for every theta; absolute error ~2e-16,
    at theta = +-pi too, where u is ~1e16 but finite). Cost: one ``tan`` per element instead
    of a ``cos`` and a ``sin``, plus five arithmetic passes. Small inputs (fewer than 64
    elements) use ``np.cos`` / ``np.sin``.
    """
    th = np.asarray(theta, dtype=np.float64)
    if th.size < 64:
        return np.cos(th), np.sin(th)
    s = np.multiply(th, 0.5)
    np.tan(s, out=s)
    c = np.multiply(s, s)
    c += 1.0
    np.divide(1.0, c, out=c)  # d
    s *= c
    s *= 2.0
    c *= 2.0
    c -= 1.0
    return c, s


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Composition ``a b`` of poses (..., 3) (broadcasting), theta wrapped to (-pi, pi].

    Written with in-place operations: besides the result, only cos and sin of a's heading
    are allocated.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    at = a[..., 2]
    c, s = cos_sin(at)
    bx, by = b[..., 0], b[..., 1]
    x, y, th = out[..., 0], out[..., 1], out[..., 2]
    np.multiply(c, bx, out=x)
    np.multiply(s, bx, out=y)
    c *= by  # c := cos * by
    s *= by  # s := sin * by
    x -= s
    y += c
    x += a[..., 0]
    y += a[..., 1]
    np.add(at, b[..., 2], out=th)
    _wrap_inplace(th, c)
    return out


def inverse(a: np.ndarray) -> np.ndarray:
    """Inverse of poses (..., 3): ``(-R^T t, -theta)``.

    In components: ``(-x cos th - y sin th, x sin th - y cos th, -th)`` (the paper's plane
    formula has a sign typo in the second component; this is the correct one).
    """
    a = np.asarray(a, dtype=np.float64)
    x, y, t = a[..., 0], a[..., 1], a[..., 2]
    c, s = cos_sin(t)
    out = np.empty(a.shape)
    ox, oy, oth = out[..., 0], out[..., 1], out[..., 2]
    np.multiply(c, x, out=ox)
    np.multiply(s, x, out=oy)
    s *= y
    c *= y
    ox += s
    np.negative(ox, out=ox)
    oy -= c
    np.negative(t, out=oth)
    _wrap_inplace(oth)
    return out


def between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Relative pose ``a^-1 b`` of poses (..., 3)."""
    return compose(inverse(a), b)


def between_entries(a: tuple, b: tuple) -> tuple:
    """``T_a^-1 T_b`` on homogeneous-matrix entries: ``a`` and ``b`` are ``(r00, r01, x, r10,
    r11, y)`` (the top two rows of each matrix), floats or arrays of one shape alike; returns
    the same six entries of the relative pose. Plain arithmetic, so one formula serves the
    scalar per-factor kernels and the stacked ones."""
    a00, a01, ax, a10, a11, ay = a
    b00, b01, bx, b10, b11, by = b
    dx, dy = bx - ax, by - ay
    return (
        a00 * b00 + a10 * b10,
        a00 * b01 + a10 * b11,
        a00 * dx + a10 * dy,
        a01 * b00 + a11 * b10,
        a01 * b01 + a11 * b11,
        a01 * dx + a11 * dy,
    )


def jacobian_coeffs_float(w: float) -> tuple[float, float, float, float]:
    """Scalar :func:`jacobian_coeffs` of one heading ``w`` (rad), in Python floats."""
    w2 = w * w
    if abs(w) < SERIES_THRESHOLD:
        c = so3.series_b(w2)
        return so3.series_a(w2), c * w, c, w * so3.series_c(w2)
    s = _sin(w)
    h = _sin(0.5 * w)
    c = 2.0 * h * h / w2
    return s / w, c * w, c, (w - s) / w2


def jacobian_coeffs(t: Any) -> tuple[Any, Any, Any, Any]:
    """a = sin t/t, b = (1 - cos t)/t, c = (1 - cos t)/t^2, d = (t - sin t)/t^2, series-safe.

    0-d input takes the scalar path (:func:`jacobian_coeffs_float`) and returns numpy
    float64 scalars.
    """
    if np.ndim(t) == 0:
        a, b, c, d = jacobian_coeffs_float(float(t))
        return np.float64(a), np.float64(b), np.float64(c), np.float64(d)
    t2 = t * t
    small = np.abs(t) < SERIES_THRESHOLD
    ts = np.where(small, 1.0, t)
    s = np.sin(ts)
    h = np.sin(0.5 * ts)
    a = np.where(small, so3.series_a(t2), s / ts)
    c = np.where(small, so3.series_b(t2), 2.0 * h * h / (ts * ts))
    d = np.where(small, t * so3.series_c(t2), (ts - s) / (ts * ts))
    return a, c * t, c, d


def exp(xi: np.ndarray) -> np.ndarray:
    """Exponential map, tangent (..., 3) ``(rho_x, rho_y, omega)`` -> poses (..., 3).

    ``t = V(omega) rho`` with ``V = [[a, -b], [b, a]]``, ``a = sin w / w``,
    ``b = (1 - cos w) / w`` (Sola 2018, App. C); theta = omega wrapped to (-pi, pi].
    """
    xi = np.asarray(xi, dtype=np.float64)
    px, py, w = xi[..., 0], xi[..., 1], xi[..., 2]
    a, b, _, _ = jacobian_coeffs(w)
    out = np.empty(xi.shape)
    out[..., 0] = a * px - b * py
    out[..., 1] = b * px + a * py
    out[..., 2] = wrap_angle(w)
    return out


def log(p: np.ndarray) -> np.ndarray:
    """Logarithm, poses (..., 3) -> tangent (..., 3) with omega = theta in (-pi, pi].

    ``rho = V^-1 t``, ``V^-1 = [[al, w/2], [-w/2, al]]``, ``al = (w/2) cot(w/2)``.
    """
    p = np.asarray(p, dtype=np.float64)
    x, y = p[..., 0], p[..., 1]
    w = wrap_angle(p[..., 2])
    half = 0.5 * w
    al = half_angle_cot(w)
    out = np.empty(p.shape)
    out[..., 0] = al * x + half * y
    out[..., 1] = -half * x + al * y
    out[..., 2] = w
    return out


def log_float(c: float, s: float, x: float, y: float) -> tuple[float, float, float]:
    """:func:`log` of one element given by its rotation ``(cos, sin)`` and translation
    ``(x, y)``, in scalar float arithmetic (the per-factor hot path of the pose graph)."""
    w = math.atan2(s, c)
    return log_heading_float(math.pi if w == -math.pi else w, x, y)


def log_heading_float(w: float, x: float, y: float) -> tuple[float, float, float]:
    """:func:`log` of one element given by its heading ``w`` in (-pi, pi] and translation
    ``(x, y)``, in scalar float arithmetic (the kernel of :meth:`SE2.log`)."""
    half = 0.5 * w
    if abs(w) < SERIES_THRESHOLD:
        al = _half_cot_series(w * w)
    else:
        al = half * math.cos(half) / math.sin(half)
    return al * x + half * y, -half * x + al * y, w


def half_angle_cot(w: np.ndarray) -> np.ndarray:
    """``(w/2) cot(w/2)`` of headings ``w`` (rad, in (-pi, pi]), element-wise and series-safe:
    the diagonal of ``V(w)^-1`` in :func:`log`."""
    w = np.asarray(w, dtype=np.float64)
    small = np.abs(w) < SERIES_THRESHOLD
    hs = np.where(small, 1.0, 0.5 * w)
    return np.where(small, _half_cot_series(w * w), hs * np.cos(hs) / np.sin(hs))


def _half_cot_series(w2: Any) -> Any:
    """``(w/2) cot(w/2)`` by its Taylor series in ``w2 = w^2`` (for ``|w| < SERIES_THRESHOLD``;
    floats or arrays)."""
    return 1.0 - w2 / 12.0 * (1.0 + w2 / 60.0 * (1.0 + w2 / 42.0 * (1.0 + w2 / 40.0)))


def adjoint(p: np.ndarray) -> np.ndarray:
    """Adjoint (..., 3, 3) of poses (..., 3): ``[[R, (y, -x)^T], [0, 1]]`` (tangent x, y, theta)."""
    p = np.asarray(p, dtype=np.float64)
    th = p[..., 2]
    out = np.empty((*p.shape[:-1], 3, 3))
    out[..., 0, 0], out[..., 1, 0] = cos_sin(th)
    out[..., 1, 1] = out[..., 0, 0]
    np.negative(out[..., 1, 0], out=out[..., 0, 1])
    out[..., 0, 2] = p[..., 1]
    np.negative(p[..., 0], out=out[..., 1, 2])
    out[..., 2, :2] = 0.0
    out[..., 2, 2] = 1.0
    return out


def inverse_adjoint(p: np.ndarray) -> np.ndarray:
    """``Ad(p^-1) = Ad(p)^-1`` (..., 3, 3) without forming the inverse pose.

    ``[[c, s, s x - c y], [-s, c, c x + s y], [0, 0, 1]]``; this is the right Jacobian
    ``d(X p)/dX`` of a composition (Sola 2018, Sec. IV).
    """
    p = np.asarray(p, dtype=np.float64)
    x, y, th = p[..., 0], p[..., 1], p[..., 2]
    out = np.empty((*p.shape[:-1], 3, 3))
    c, s = cos_sin(th)
    out[..., 0, 0] = c
    out[..., 0, 1] = s
    out[..., 1, 1] = c
    np.negative(s, out=out[..., 1, 0])
    e02 = out[..., 0, 2]
    e12 = out[..., 1, 2]
    np.multiply(s, x, out=e02)
    e02 -= c * y
    np.multiply(c, x, out=e12)
    e12 += s * y
    out[..., 2, :2] = 0.0
    out[..., 2, 2] = 1.0
    return out


def ad(xi: np.ndarray) -> np.ndarray:
    """Curly wedge (..., 3, 3) of tangents (..., 3).

    ``ad(xi) = [[0, -w, rho_y], [w, 0, -rho_x], [0, 0, 0]]``.
    """
    xi = np.asarray(xi, dtype=np.float64)
    out = np.zeros((*xi.shape[:-1], 3, 3))
    out[..., 0, 1] = -xi[..., 2]
    out[..., 1, 0] = xi[..., 2]
    out[..., 0, 2] = xi[..., 1]
    out[..., 1, 2] = -xi[..., 0]
    return out


def hat(xi: np.ndarray) -> np.ndarray:
    """Wedge: tangents (..., 3) -> Lie algebra matrices (..., 3, 3).

    ``hat(xi) = [[0, -w, rho_x], [w, 0, rho_y], [0, 0, 0]]``.
    """
    xi = np.asarray(xi, dtype=np.float64)
    out = np.zeros((*xi.shape[:-1], 3, 3))
    out[..., 0, 1] = -xi[..., 2]
    out[..., 1, 0] = xi[..., 2]
    out[..., 0, 2] = xi[..., 0]
    out[..., 1, 2] = xi[..., 1]
    return out


def vee(X: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat`: (..., 3, 3) -> (..., 3)."""
    X = np.asarray(X, dtype=np.float64)
    return np.stack([X[..., 0, 2], X[..., 1, 2], 0.5 * (X[..., 1, 0] - X[..., 0, 1])], axis=-1)


def right_jacobian(xi: np.ndarray) -> np.ndarray:
    """Right Jacobian of Exp (Sola 2018, App. C), tangents (..., 3) -> (..., 3, 3).

    ``Jr = [[a, b, d rho_x - c rho_y], [-b, a, c rho_x + d rho_y], [0, 0, 1]]`` with
    ``a = sin w/w, b = (1 - cos w)/w, c = (1 - cos w)/w^2, d = (w - sin w)/w^2``.
    """
    xi = np.asarray(xi, dtype=np.float64)
    px, py, w = xi[..., 0], xi[..., 1], xi[..., 2]
    a, b, c, d = jacobian_coeffs(w)
    out = np.zeros((*xi.shape[:-1], 3, 3))
    out[..., 0, 0] = a
    out[..., 0, 1] = b
    out[..., 1, 0] = -b
    out[..., 1, 1] = a
    out[..., 0, 2] = d * px - c * py
    out[..., 1, 2] = c * px + d * py
    out[..., 2, 2] = 1.0
    return out


def left_jacobian(xi: np.ndarray) -> np.ndarray:
    """Left Jacobian of Exp (Sola 2018, App. C), ``Jl(xi) = Jr(-xi)``, (..., 3, 3)."""
    xi = np.asarray(xi, dtype=np.float64)
    px, py, w = xi[..., 0], xi[..., 1], xi[..., 2]
    a, b, c, d = jacobian_coeffs(w)
    out = np.zeros((*xi.shape[:-1], 3, 3))
    out[..., 0, 0] = a
    out[..., 0, 1] = -b
    out[..., 1, 0] = b
    out[..., 1, 1] = a
    out[..., 0, 2] = d * px + c * py
    out[..., 1, 2] = -c * px + d * py
    out[..., 2, 2] = 1.0
    return out


def _inverse_jac(J: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Invert ``[[M, m], [0, 1]]`` with ``M = a I + b J`` (rotation-scaling), in place."""
    a, b = J[..., 0, 0], J[..., 0, 1]
    den = a * a + b * b  # = 2 c > 0 for |w| < 2 pi
    ia, ib = a / den, -b / den
    m0, m1 = J[..., 0, 2].copy(), J[..., 1, 2].copy()
    J[..., 0, 0] = ia
    J[..., 1, 1] = ia
    J[..., 0, 1] = ib
    J[..., 1, 0] = -ib
    J[..., 0, 2] = -(ia * m0 + ib * m1)
    J[..., 1, 2] = -(-ib * m0 + ia * m1)
    return J


def inverse_right_jacobian(xi: np.ndarray) -> np.ndarray:
    """Inverse of :func:`right_jacobian` in closed form, (..., 3, 3), valid for ``|w| < 2 pi``."""
    xi = np.asarray(xi, dtype=np.float64)
    return _inverse_jac(right_jacobian(xi), xi[..., 2])


def inverse_left_jacobian(xi: np.ndarray) -> np.ndarray:
    """Inverse of :func:`left_jacobian` in closed form, (..., 3, 3), valid for ``|w| < 2 pi``."""
    xi = np.asarray(xi, dtype=np.float64)
    return _inverse_jac(left_jacobian(xi), xi[..., 2])


def to_matrix(p: np.ndarray) -> np.ndarray:
    """Poses (..., 3) -> homogeneous matrices (..., 3, 3)."""
    p = np.asarray(p, dtype=np.float64)
    c, s = cos_sin(p[..., 2])
    out = np.zeros((*p.shape[:-1], 3, 3))
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 0, 2] = p[..., 0]
    out[..., 1, 2] = p[..., 1]
    out[..., 2, 2] = 1.0
    return out


def from_matrix(M: np.ndarray) -> np.ndarray:
    """Homogeneous matrices (..., 3, 3) -> poses (..., 3) (no validation; see SE2.from_matrix)."""
    M = np.asarray(M, dtype=np.float64)
    th = np.arctan2(M[..., 1, 0], M[..., 0, 0])
    th = np.where(th == -_PI, _PI, th)  # atan2 can return -pi; keep (-pi, pi]
    return np.stack([M[..., 0, 2], M[..., 1, 2], th], axis=-1)


def transform_points(p: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply poses (..., 3) to points (..., 2): ``R pts + t`` (broadcasting)."""
    p = np.asarray(p, dtype=np.float64)
    pts = np.asarray(pts, dtype=np.float64)
    c, s = cos_sin(p[..., 2])
    px, py = pts[..., 0], pts[..., 1]
    return np.stack([p[..., 0] + c * px - s * py, p[..., 1] + s * px + c * py], axis=-1)

"""SE(2): planar rigid transforms, as single poses (:class:`SE2`), batches (:class:`SE2Batch`)
and vectorized functions on raw arrays (the kernels of :mod:`.se2_arrays`, re-exported
here).

Conventions (docs/conventions.md; Sola, Deray, Atchuthan 2018, "A micro Lie theory for state
estimation in robotics", arXiv:1812.01537, Sec. 4 and App. C):

- A pose is ``(x, y, theta)``: the child frame's origin and heading in the parent frame,
  ``T = [[R(theta), t], [0, 1]]``; ``theta`` is kept in (-pi, pi].
  Raw arrays hold poses as ``(..., 3)`` ``[x, y, theta]`` (any leading batch shape).
- Tangent vectors are ``xi = (x, y, theta)`` = ``(rho_x, rho_y, omega)``, translation first,
  ``Exp(xi) = expm([[omega^, rho], [0, 0]])``.
- Perturbations are on the right: ``T (+) xi = T Exp(xi)`` (``T.plus(xi)``) and
  ``T1 (-) T0 = Log(T0^-1 T1)`` (``T1.minus(T0)``); uncertainty is
  ``T = mean Exp(xi), xi ~ N(0, cov)``. The classes share :class:`~.transform.RigidTransform`.
- Jacobians (right, Sola 2018 Sec. IV and App. C): ``d(X Y)/dX = Ad(Y^-1)``, ``d(X Y)/dY = I``,
  ``d(X^-1)/dX = -Ad(X)``, ``Exp(xi + d) ~= Exp(xi) Exp(Jr(xi) d)``,
  ``Exp(xi + d) ~= Exp(Jl(xi) d) Exp(xi)``.
- ``Ad(T) = [[R, (y, -x)^T], [0, 1]]`` so that ``T Exp(xi) = Exp(Ad(T) xi) T``.
- ``ad(xi)`` (the "curly wedge") ``= [[omega^, (rho_y, -rho_x)^T], [0, 0]]``,
  ``ad(xi1) xi2 = vee([xi1^, xi2^])``.

Small angles use Taylor series (no 0/0).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any, overload

import numpy as np

from orasis_uncertainty.geometry import se2_arrays
from orasis_uncertainty.geometry.se2_arrays import *  # noqa: F403 (the kernels, re-exported)
from orasis_uncertainty.geometry.se2_arrays import (
    DOF,
    adjoint,
    between,
    compose,
    exp,
    from_matrix,
    inverse,
    inverse_adjoint,
    jacobian_coeffs_float,
    log,
    log_heading_float,
    to_matrix,
    transform_points,
    wrap_angle,
)
from orasis_uncertainty.geometry.transform import RigidTransform
from orasis_uncertainty.geometry.validation import (
    ROTATION_TOL,
    check_finite,
    check_rotation,
    check_shape,
)

__all__ = ["SE2", "SE2Batch"]
__all__ += se2_arrays.__all__

_PI = math.pi
_TWO_PI = 2.0 * math.pi
_cos = math.cos
_sin = math.sin
_new = object.__new__


# --------------------------------------------------------------------------------------
# single pose
# --------------------------------------------------------------------------------------


class SE2(RigidTransform):
    """A planar rigid transform ``(x, y, theta)``, theta in (-pi, pi] (see module docstring).

    ``SE2(x, y, theta)`` validates (finite numbers) and wraps theta. Results of operations
    are built with :meth:`unchecked` (no validation), so single-pose arithmetic stays cheap.
    Right perturbation: ``T Exp(xi)``; tangent order (x, y, theta).
    """

    __slots__ = ("_t", "_x", "_y")
    dof = DOF
    group = "SE2"

    def __init__(self, x: float, y: float, theta: float) -> None:
        try:
            xf, yf, tf = float(x), float(y), float(theta)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"SE2: x, y, theta must be real numbers ({exc})") from None
        for name, v in (("x", xf), ("y", yf), ("theta", tf)):
            if not math.isfinite(v):
                raise ValueError(f"SE2: {name} is not finite ({v})")
        self._x = xf
        self._y = yf
        self._t = tf if -_PI < tf <= _PI else _PI - (_PI - tf) % _TWO_PI

    @classmethod
    def unchecked(cls, x: float, y: float, theta: float) -> SE2:
        """Unchecked constructor for internal results (theta must already be in (-pi, pi])."""
        obj = object.__new__(cls)
        obj._x = x
        obj._y = y
        obj._t = theta
        return obj

    # -- constructors -------------------------------------------------------------------
    @classmethod
    def identity(cls) -> SE2:
        """The identity transform."""
        return cls.unchecked(0.0, 0.0, 0.0)

    @classmethod
    def from_matrix(cls, M: Any) -> SE2:
        """From a 3x3 homogeneous matrix; the rotation block must be orthonormal (1e-6)."""
        if type(M) is np.ndarray and M.dtype == np.float64 and M.shape == (3, 3):
            # scalar code for a float64 matrix that passes every check below (the same
            # rules; anything else goes through them and their errors)
            (a, b, x), (c, d, y), (z0, z1, z2) = M.tolist()
            tol = ROTATION_TOL
            if (
                all(math.isfinite(v) for v in (a, b, x, c, d, y, z0, z1, z2))
                and max(abs(a * a + c * c - 1.0), abs(a * b + c * d), abs(b * b + d * d - 1.0))
                <= tol
                and abs(a * d - b * c - 1.0) <= tol
                and abs(z0) <= 1e-9
                and abs(z1) <= 1e-9
                and abs(z2 - 1.0) <= 1e-9
            ):
                th = math.atan2(c, a)
                return cls.unchecked(x, y, _PI if th == -_PI else th)
        M = check_finite("M", check_shape("M", M, (3, 3)))
        check_rotation("M[:2, :2]", M[:2, :2])
        if abs(M[2, 0]) > 1e-9 or abs(M[2, 1]) > 1e-9 or abs(M[2, 2] - 1.0) > 1e-9:
            raise ValueError(f"M: last row must be (0, 0, 1), got {M[2].tolist()}")
        th = math.atan2(M[1, 0], M[0, 0])
        return cls.unchecked(float(M[0, 2]), float(M[1, 2]), _PI if th == -_PI else th)

    @classmethod
    def from_array(cls, p: Any) -> SE2:
        """From a length-3 sequence ``(x, y, theta)`` (validated)."""
        p = check_finite("pose", check_shape("pose", p, (3,)))
        return cls(p[0], p[1], p[2])

    @classmethod
    def exp(cls, xi: Any) -> SE2:
        """``Exp(xi)`` of a tangent ``(x, y, theta)`` (validated: shape (3,), finite)."""
        xi = check_finite("xi", check_shape("xi", xi, (3,)))
        px, py, w = float(xi[0]), float(xi[1]), float(xi[2])
        a, b, _, _ = jacobian_coeffs_float(w)
        return cls.unchecked(a * px - b * py, b * px + a * py, wrap_angle(w))

    # -- properties ---------------------------------------------------------------------
    @property
    def x(self) -> float:
        return self._x

    @property
    def y(self) -> float:
        return self._y

    @property
    def theta(self) -> float:
        return self._t

    @property
    def translation(self) -> np.ndarray:
        """(2,) array ``(x, y)``."""
        return np.array([self._x, self._y])

    @property
    def rotation(self) -> np.ndarray:
        """(2, 2) rotation matrix ``R(theta)``."""
        c, s = math.cos(self._t), math.sin(self._t)
        return np.array([c, -s, s, c]).reshape(2, 2)

    def to_array(self) -> np.ndarray:
        """(3,) array ``(x, y, theta)``."""
        return np.array([self._x, self._y, self._t])

    def matrix(self) -> np.ndarray:
        """3x3 homogeneous matrix."""
        c, s = math.cos(self._t), math.sin(self._t)
        return np.array([c, -s, self._x, s, c, self._y, 0.0, 0.0, 1.0]).reshape(3, 3)

    # -- group operations ---------------------------------------------------------------
    def compose(self, other: SE2) -> SE2:
        """``self other``: the same as ``self @ other`` for an SE2 ``other``."""
        if not isinstance(other, SE2):
            self._check_operand(other, "compose", SE2)
        return self @ other

    def __matmul__(self, other: Any) -> Any:
        """``SE2 @ SE2`` -> SE2; ``SE2 @ SE2Batch`` -> SE2Batch; ``SE2 @ points`` (..., 2)."""
        if isinstance(other, SE2):  # hot path: the pose composition, inline
            t = self._t
            c = _cos(t)
            s = _sin(t)
            ox = other._x
            oy = other._y
            th = t + other._t
            if th > _PI or th <= -_PI:
                th = _PI - (_PI - th) % _TWO_PI
            obj = _new(SE2)
            obj._x = self._x + c * ox - s * oy
            obj._y = self._y + s * ox + c * oy
            obj._t = th
            return obj
        if isinstance(other, SE2Batch):
            return SE2Batch.unchecked(compose(self.to_array(), other._p))
        if isinstance(other, np.ndarray | list | tuple):
            pts = check_finite("point", other)
            if pts.ndim == 0 or pts.shape[-1] != 2:
                raise ValueError(f"point: expected shape (..., 2), got {pts.shape}")
            return transform_points(self.to_array(), pts)
        return NotImplemented

    def inverse(self) -> SE2:
        """``self^-1 = (-R^T t, -theta)``."""
        t = self._t
        c = _cos(t)
        s = _sin(t)
        x = self._x
        y = self._y
        obj = _new(SE2)
        obj._x = -c * x - s * y
        obj._y = s * x - c * y
        obj._t = _PI if t == _PI else -t
        return obj

    def between(self, other: SE2) -> SE2:
        """``self^-1 other``: ``other`` expressed in the frame of ``self``."""
        return self.inverse().compose(other)

    def log(self) -> np.ndarray:
        """Tangent ``(x, y, theta)`` with ``Exp(log(T)) = T``."""
        return np.array(log_heading_float(self._t, self._x, self._y))

    def adjoint(self) -> np.ndarray:
        """3x3 adjoint ``[[R, (y, -x)^T], [0, 1]]`` in tangent order (x, y, theta)."""
        c, s = math.cos(self._t), math.sin(self._t)
        return np.array([c, -s, self._y, s, c, -self._x, 0.0, 0.0, 1.0]).reshape(3, 3)

    def inverse_adjoint(self) -> np.ndarray:
        """``Ad(self^-1)``: the Jacobian ``d(X self)/dX`` of a composition."""
        c, s = _cos(self._t), _sin(self._t)
        x, y = self._x, self._y
        return np.array([c, s, s * x - c * y, -s, c, c * x + s * y, 0.0, 0.0, 1.0]).reshape(3, 3)

    def is_close(self, other: SE2, atol: float = 1e-9) -> bool:
        """Whether translations and headings agree within ``atol`` (heading modulo 2 pi)."""
        dth = abs(_PI - (_PI - (self._t - other._t)) % _TWO_PI)
        return abs(self._x - other._x) <= atol and abs(self._y - other._y) <= atol and dth <= atol

    def __repr__(self) -> str:
        return f"SE2(x={self._x:.6g}, y={self._y:.6g}, theta={self._t:.6g})"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SE2):
            return NotImplemented
        return self._x == other._x and self._y == other._y and self._t == other._t

    def __hash__(self) -> int:
        return hash((self._x, self._y, self._t))

    def __reduce__(self) -> tuple:
        return (SE2, (self._x, self._y, self._t))


# --------------------------------------------------------------------------------------
# batch
# --------------------------------------------------------------------------------------


def _readonly(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.flags.writeable = False
    return v


class SE2Batch(RigidTransform):
    """N planar poses held in one (N, 3) array ``[x, y, theta]``; all operations vectorized.

    Same conventions as :class:`SE2`. ``batch[i]`` gives an :class:`SE2`, ``batch[a:b]`` or
    ``batch[mask]`` an :class:`SE2Batch`. Composition broadcasts an :class:`SE2` against a
    batch.
    """

    __slots__ = ("_p",)
    dof = DOF
    group = "SE2"

    def __init__(self, x: Any, y: Any, theta: Any) -> None:
        x = check_finite("x", x)
        y = check_finite("y", y)
        theta = check_finite("theta", theta)
        if x.ndim != 1 or x.shape != y.shape or x.shape != theta.shape:
            raise ValueError(
                f"SE2Batch: x, y, theta must be 1-D of equal length, got {x.shape}, {y.shape}, "
                f"{theta.shape}"
            )
        p = np.empty((x.shape[0], 3))
        p[:, 0] = x
        p[:, 1] = y
        p[:, 2] = wrap_angle(theta)
        self._p = p

    @classmethod
    def unchecked(cls, p: np.ndarray) -> SE2Batch:
        """Unchecked constructor from an (N, 3) array (theta already wrapped); no copy."""
        obj = object.__new__(cls)
        obj._p = p
        return obj

    @classmethod
    def from_array(cls, p: Any) -> SE2Batch:
        """From an (N, 3) array ``[x, y, theta]`` (validated, copied, theta wrapped)."""
        p = check_finite("poses", check_shape("poses", p, (None, 3))).copy()
        p[:, 2] = wrap_angle(p[:, 2])
        return cls.unchecked(p)

    @classmethod
    def from_list(cls, poses: Iterable[SE2]) -> SE2Batch:
        """Stack single :class:`SE2` poses."""
        rows = []
        for i, p in enumerate(poses):
            if not isinstance(p, SE2):
                raise ValueError(f"poses[{i}]: expected SE2, got {type(p).__name__}")
            rows.append((p._x, p._y, p._t))
        return cls.unchecked(np.array(rows, dtype=np.float64).reshape(-1, 3))

    @classmethod
    def stack(cls, items: Sequence[SE2 | SE2Batch]) -> SE2Batch:
        """Concatenate singles and batches in order."""
        parts = []
        for i, it in enumerate(items):
            if isinstance(it, SE2Batch):
                parts.append(it._p)
            elif isinstance(it, SE2):
                parts.append(it.to_array()[None, :])
            else:
                raise ValueError(f"items[{i}]: expected SE2 or SE2Batch, got {type(it).__name__}")
        if not parts:
            return cls.unchecked(np.empty((0, 3)))
        return cls.unchecked(np.concatenate(parts, axis=0))

    @classmethod
    def identity(cls, n: int) -> SE2Batch:
        """``n`` identity poses."""
        return cls.unchecked(np.zeros((int(n), 3)))

    @classmethod
    def exp(cls, xi: Any) -> SE2Batch:
        """``Exp`` of (N, 3) tangents (validated)."""
        xi = check_finite("xi", check_shape("xi", xi, (None, 3)))
        return cls.unchecked(exp(xi))

    @classmethod
    def from_matrix(cls, M: Any) -> SE2Batch:
        """From (N, 3, 3) homogeneous matrices (rotation blocks validated)."""
        M = check_finite("M", check_shape("M", M, (None, 3, 3)))
        check_rotation("M[:, :2, :2]", M[:, :2, :2])
        return cls.unchecked(from_matrix(M))

    # -- access -------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._p.shape[0]

    @overload
    def __getitem__(self, idx: int | np.integer) -> SE2: ...
    @overload
    def __getitem__(self, idx: slice | np.ndarray | list[int]) -> SE2Batch: ...
    def __getitem__(self, idx: Any) -> SE2 | SE2Batch:
        if isinstance(idx, int | np.integer):
            r = self._p[idx]
            return SE2.unchecked(float(r[0]), float(r[1]), float(r[2]))
        return SE2Batch.unchecked(self._p[idx].reshape(-1, 3))

    def __iter__(self):
        for r in self._p.tolist():
            yield SE2.unchecked(r[0], r[1], r[2])

    @property
    def x(self) -> np.ndarray:
        """(N,) read-only view."""
        return _readonly(self._p[:, 0])

    @property
    def y(self) -> np.ndarray:
        """(N,) read-only view."""
        return _readonly(self._p[:, 1])

    @property
    def theta(self) -> np.ndarray:
        """(N,) read-only view, in (-pi, pi]."""
        return _readonly(self._p[:, 2])

    @property
    def translation(self) -> np.ndarray:
        """(N, 2) read-only view."""
        return _readonly(self._p[:, :2])

    @property
    def rotation(self) -> np.ndarray:
        """(N, 2, 2) rotation matrices."""
        return to_matrix(self._p)[:, :2, :2]

    def to_array(self) -> np.ndarray:
        """(N, 3) array ``[x, y, theta]`` (a read-only view, no copy)."""
        return _readonly(self._p)

    def matrix(self) -> np.ndarray:
        """(N, 3, 3) homogeneous matrices."""
        return to_matrix(self._p)

    # -- operations ---------------------------------------------------------------------
    def compose(self, other: SE2 | SE2Batch) -> SE2Batch:
        """Element-wise ``self[i] other[i]`` (an SE2 ``other`` broadcasts)."""
        self._check_operand(other, "compose", SE2, SE2Batch)
        if isinstance(other, SE2Batch):
            if len(other) != len(self):
                raise ValueError(f"other: batch length {len(other)} != {len(self)}")
            return SE2Batch.unchecked(compose(self._p, other._p))
        return SE2Batch.unchecked(compose(self._p, other.to_array()))

    def __matmul__(self, other: Any) -> Any:
        if isinstance(other, SE2 | SE2Batch):
            return self.compose(other)
        return NotImplemented

    def __rmatmul__(self, other: Any) -> Any:
        if isinstance(other, SE2):
            return SE2Batch.unchecked(compose(other.to_array(), self._p))
        return NotImplemented

    def inverse(self) -> SE2Batch:
        return SE2Batch.unchecked(inverse(self._p))

    def between(self, other: SE2 | SE2Batch) -> SE2Batch:
        """Element-wise ``self[i]^-1 other[i]``."""
        self._check_operand(other, "between", SE2, SE2Batch)
        o = other._p if isinstance(other, SE2Batch) else other.to_array()
        return SE2Batch.unchecked(between(self._p, o))

    def log(self) -> np.ndarray:
        """(N, 3) tangents."""
        return log(self._p)

    def adjoint(self) -> np.ndarray:
        """(N, 3, 3) adjoints."""
        return adjoint(self._p)

    def inverse_adjoint(self) -> np.ndarray:
        """(N, 3, 3) ``Ad(self[i]^-1)``."""
        return inverse_adjoint(self._p)

    def is_close(self, other: SE2Batch, atol: float = 1e-9) -> bool:
        """All poses agree within ``atol`` (heading modulo 2 pi)."""
        if len(other) != len(self):
            return False
        d = self._p - other._p
        d[:, 2] = wrap_angle(d[:, 2])
        return bool(np.all(np.abs(d) <= atol))

    def __repr__(self) -> str:
        return f"SE2Batch(n={len(self)})"

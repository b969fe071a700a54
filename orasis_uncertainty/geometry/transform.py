"""The protocol of the rigid transforms SE2 and SE3 (single poses and batches).

Every rigid transform ``T`` maps child-frame coordinates to parent-frame ones and offers:

- ``T.compose(U)`` (also ``T @ U``): ``T U``; ``T.inverse()``; ``T.between(U) = T^-1 U``;
- ``type(T).exp(xi)``, ``T.log()``: the exponential map and its inverse on tangents
  ``xi`` translation first (SE(2) ``(x, y, theta)``, SE(3) ``(x, y, z, rx, ry, rz)``;
  metres and radians when the translation is in metres);
- ``T.adjoint()``: ``Ad(T)`` with ``T Exp(xi) = Exp(Ad(T) xi) T``;
- ``T.plus(xi) = T (+) xi = T Exp(xi)`` and ``T1.minus(T0) = T1 (-) T0 = Log(T0^-1 T1)``:
  right perturbations, so ``T0.plus(T1.minus(T0)) == T1`` (up to round-off) and ``xi`` is
  expressed in the frame of ``T0``'s child;
- the same argument checks: an operand of the other group raises
  :class:`~orasis_uncertainty.errors.DimensionError`, one that is no transform at all a
  ``ValueError``; tangents of the wrong shape raise ``DimensionError`` (both ValueErrors).

``T @ x`` means "apply T" everywhere: to a pose or a batch of poses it is the composition,
to points ``(..., 2)`` / ``(..., 3)`` it maps them into the parent frame (``R p + t``).

Costs: single poses are scalar Python (no array allocation but the result's); batches are a
fixed number of numpy passes.
"""

from __future__ import annotations

from typing import Any, Self

import numpy as np

from orasis_uncertainty.errors import DimensionError

__all__ = ["RigidTransform"]


class RigidTransform:
    """Base of :class:`~.se2.SE2`, :class:`~.se3.SE3` and their batches (see the module
    docstring). Subclasses implement ``exp``, ``log``, ``compose``, ``inverse``, ``between``
    and ``adjoint``; ``plus``, ``minus`` and the operand check are shared here."""

    __slots__ = ()
    #: Tangent dimension (3 on SE(2), 6 on SE(3)).
    dof: int
    #: The group's name in messages ("SE2", "SE3").
    group: str

    # -- implemented by each group ------------------------------------------------------
    @classmethod
    def exp(cls, xi: Any) -> Self:
        raise NotImplementedError

    def log(self) -> np.ndarray:
        raise NotImplementedError

    def compose(self, other: Any) -> Self:
        raise NotImplementedError

    def inverse(self) -> Self:
        raise NotImplementedError

    def between(self, other: Any) -> Self:
        raise NotImplementedError

    def adjoint(self) -> np.ndarray:
        raise NotImplementedError

    # -- shared -------------------------------------------------------------------------
    def plus(self, xi: Any) -> Self:
        """``self (+) xi = self Exp(xi)`` (right perturbation; ``xi`` validated)."""
        return self.compose(type(self).exp(xi))

    def minus(self, other: Any) -> np.ndarray:
        """``self (-) other = Log(other^-1 self)``: the tangent at ``other`` (in its child
        frame) that ``other.plus`` takes to ``self``."""
        return other.between(self).log()

    def _check_operand(self, other: Any, what: str, *allowed: type) -> None:
        """Raise unless ``other`` is one of ``allowed``: DimensionError for a transform of
        the other group, ValueError for anything else (a batch where a pose is needed)."""
        if isinstance(other, allowed):
            return
        names = " or ".join(t.__name__ for t in allowed)
        message = f"{what}: other must be an {names}, got {type(other).__name__}"
        if isinstance(other, RigidTransform) and other.group != self.group:
            raise DimensionError(message)
        raise ValueError(message)

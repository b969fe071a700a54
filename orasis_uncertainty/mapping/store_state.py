"""The complete state of a dense :class:`~orasis_uncertainty.mapping.store.TransformStore`
as plain values (``TransformStore.state()`` / ``TransformStore.from_state``), and the checks a
state passes before a store is built from it.

A :class:`StoreState` is an exact snapshot of the store's representation: two stores with equal
states answer every query identically, bit for bit. Frames are numbered by ``node`` (the
store's internal frame ids, which the factors refer to); each connected component is a
:class:`ComponentState` (mean poses relative to its anchor, one dense covariance over the
stacked right perturbations, D dims per frame in slot order, and its batch history); the
factors are the relations kept for later batch solves. Hidden keyframes of an open sliding
window are frames whose name starts with ``store_core.KEYFRAME_PREFIX``.

The checks raise ValueError naming the defect (``what`` names the part checked).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "ComponentState",
    "FactorState",
    "FrameState",
    "StoreSettings",
    "StoreState",
    "check_array",
    "check_component_covariance",
    "check_information",
    "check_poses",
]


@dataclass(frozen=True)
class StoreSettings:
    """The constructor's settings (``TransformStore(dim, **the rest)``; ``dim`` is the
    constructor's: None when the first relation fixes the dimension; ``history`` None: the
    constructor's default)."""

    dim: int | None
    gate_probability: float
    auto_solve: bool
    history: bool | None
    window: int
    resolve_every: int
    window_step: int | None
    window_resolve_iterations: int | None
    max_iterations: int
    tolerance: float


@dataclass(frozen=True)
class FrameState:
    """A named frame: its node id, the index of its component in ``StoreState.components``
    and its slot there."""

    name: str
    node: int
    component: int
    slot: int


@dataclass(frozen=True)
class ComponentState:
    """One connected component: ``nodes`` (slot -> node id), ``anchor`` (the gauge's slot),
    mean poses ``T`` (n, d+1, d+1) relative to the anchor, joint covariance ``P`` (n D, n D;
    NaN on the hidden keyframes' mutual blocks a capped window solve leaves unknown), ``point``
    (n,) position-only flags, and the batch history: ``prior_mode`` ("none", "map" or
    "snapshot"), the snapshot prior (``prior_nodes``, ``prior_T``, ``prior_P``: None unless
    "snapshot"), the factor ids kept since (``factors``), ``dirty`` (relations merged since
    the last batch solve) and ``updates`` (filter updates since the last re-orthonormalization)."""

    anchor: int
    prior_mode: str
    dirty: bool
    updates: int
    nodes: list[int]
    T: np.ndarray
    P: np.ndarray
    point: np.ndarray
    prior_nodes: list[int]
    prior_T: np.ndarray | None  # noqa: N815 (the component attribute it mirrors)
    prior_P: np.ndarray | None  # noqa: N815 (the component attribute it mirrors)
    factors: list[int]


@dataclass(frozen=True)
class FactorState:
    """A relation kept for batch solves: measurement ``Z`` (homogeneous) between nodes
    ``parent`` and ``child``, ``kind`` ("full", "partial", "point") and the information of its
    residual (D x D, or d x d for "point")."""

    fid: int
    parent: int
    child: int
    kind: str
    Z: np.ndarray
    info: np.ndarray
    source: str | None
    stamp: float | None


@dataclass(frozen=True)
class StoreState:
    """Everything a dense store holds (see the module docstring): its settings, its dimension
    (None while empty and not fixed), the next node and factor ids, the frames in insertion
    order (hidden keyframes included), the components and the factors."""

    settings: StoreSettings
    dim: int | None
    next_node: int
    next_factor: int
    frames: list[FrameState]
    components: list[ComponentState]
    factors: list[FactorState]


def check_array(
    a: Any,
    what: str,
    shape: tuple[int | None, ...] | None,
    dtype: Any = np.float64,
    finite: bool = True,
) -> np.ndarray:
    """``a`` if it is an array of ``dtype`` and ``shape`` (None: any shape; a None entry: any
    length), finite (float arrays, unless not ``finite``); else ValueError."""
    if not isinstance(a, np.ndarray) or a.dtype != dtype:
        raise ValueError(f"{what}: expected a {dtype.__name__} array")
    if shape is not None and a.ndim != len(shape):
        raise ValueError(f"{what}: expected {len(shape)} dimensions, got shape {a.shape}")
    if shape is not None and any(
        want is not None and got != want for got, want in zip(a.shape, shape, strict=True)
    ):
        raise ValueError(f"{what}: shape {a.shape}, expected {shape}")
    if finite and dtype is np.float64 and not np.isfinite(a).all():
        raise ValueError(f"{what}: not finite")
    return a


def check_poses(T: np.ndarray, what: str) -> None:
    """Homogeneous rigid transforms: last row (0, .., 0, 1), rotation orthonormal, det +1."""
    n = T.shape[-1]
    bottom = np.zeros(n)
    bottom[-1] = 1.0
    if not np.array_equal(T[:, -1, :], np.broadcast_to(bottom, (T.shape[0], n))):
        raise ValueError(f"{what}: not homogeneous transforms")
    R = T[:, :-1, :-1]
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(n - 1)).max(initial=0.0)
    if err > 1e-6 or (T.shape[0] and np.linalg.det(R).min() <= 0.0):
        raise ValueError(f"{what}: rotations are not orthonormal (error {err:.3g})")


def _check_covariance(P: np.ndarray, keep: np.ndarray, what: str) -> None:
    """Symmetric, and positive definite on the dims ``keep`` (zero covariance elsewhere is
    allowed: the gauge frame, the rotation of position-only frames)."""
    scale = float(np.abs(P).max(initial=0.0))
    if float(np.abs(P - P.T).max(initial=0.0)) > 1e-9 * scale + 1e-300:
        raise ValueError(f"{what}: not symmetric")
    sub = P[np.ix_(keep, keep)]
    if sub.size:
        try:
            np.linalg.cholesky(sub)
        except np.linalg.LinAlgError:
            raise ValueError(f"{what}: not positive definite") from None


def check_component_covariance(
    P: np.ndarray, point: np.ndarray, anchor: int, hidden: list[bool], dim: int, what: str
) -> None:
    """The joint covariance ``P`` (n D, n D) of a component of n frames (``point`` their
    position-only flags, ``hidden`` their hidden-keyframe flags, ``dim`` 2 or 3, D = 3 or 6
    dims per frame): finite except
    the unknown (NaN) blocks a window's solve leaves between hidden keyframes (their dims x
    their dims, nothing else), symmetric and positive definite on the known dims (the anchor
    and the rotation of position-only frames excepted)."""
    n, D = point.shape[0], 3 if dim == 2 else 6
    unknown = np.isnan(np.diagonal(P))
    if (unknown & ~np.repeat(hidden, D)).any():
        raise ValueError(f"{what} covariance: not finite")
    nan = np.isnan(P)
    if not np.array_equal(nan, np.outer(unknown, unknown)) or np.isinf(P).any():
        raise ValueError(f"{what} covariance: not finite")
    frozen = np.zeros((n, D), dtype=bool)
    frozen[:, dim:] = point[:, None]
    keep = ~frozen.reshape(-1) & ~unknown
    keep[anchor * D : (anchor + 1) * D] = False
    _check_covariance(np.where(nan, 0.0, P), keep, f"{what} covariance")


def check_information(info: np.ndarray, what: str) -> None:
    """Symmetric positive semi-definite (to 1e-9 of its scale)."""
    scale = float(np.abs(info).max(initial=0.0))
    if float(np.abs(info - info.T).max(initial=0.0)) > 1e-9 * scale + 1e-300:
        raise ValueError(f"{what}: not symmetric")
    if info.size and np.linalg.eigvalsh(0.5 * (info + info.T))[0] < -1e-9 * scale:
        raise ValueError(f"{what}: not positive semi-definite")

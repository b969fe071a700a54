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

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "CalibrationState",
    "ComponentState",
    "FactorState",
    "FrameState",
    "LowRankState",
    "SparseComponentState",
    "SparseFactorizationState",
    "SparsePriorState",
    "SparseStoreState",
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
    residual (D x D, or d x d for "point"). A sparse store's calibrated relations name the
    calibration ids they read (indices into ``SparseStoreState.calibrations``): ``bias`` the
    range bias of a position-only reading, ``gains`` the (yaw-rate, speed) gains of an SE(2)
    odometry step; None for every other relation (and always in a dense store's state)."""

    fid: int
    parent: int
    child: int
    kind: str
    Z: np.ndarray
    info: np.ndarray
    source: str | None
    stamp: float | None
    bias: int | None = None
    gains: tuple[int, int] | None = None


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


@dataclass(frozen=True)
class SparsePriorState:
    """A Gaussian prior a marginalization left (``factors.PriorBlock``): its ``nodes`` (k,)
    int64 node ids, their linearization points ``T0`` (k, d+1, d+1), point flags (k,),
    column ``widths`` (k,) int64 (0: the anchor then), whitening ``W`` (r, sum widths) and
    offset ``y0`` (r,)."""

    nodes: np.ndarray
    T0: np.ndarray
    point: np.ndarray
    widths: np.ndarray
    W: np.ndarray
    y0: np.ndarray


@dataclass(frozen=True)
class SparseFactorizationState:
    """The kept sparse factorization of a component (its last solve or relinearization):
    it covers the first ``frames`` slots and the first ``factors`` factor ids of the
    component, with the component's priors, and was formed at the means ``T`` (frames,
    d+1, d+1). A loaded store forms it again there (the same numbers: the assembly and the
    LDL^T are deterministic). ``params``: the values (P,) of the calibrations it solved
    (``SparseComponentState.factorized_calibrations``, in that order) where it was formed;
    None when it solved none."""

    frames: int
    factors: int
    T: np.ndarray
    params: np.ndarray | None = None


@dataclass(frozen=True)
class LowRankState:
    """The loop closures folded into the factorization since it was formed
    (``incremental.LowRankUpdate``, m rows in all, ``capacity`` at most): the factorized
    frames' prior mean ``mu0`` (graph columns,) (their rows of ``Z = S0 V^T`` follow from the
    loop closures and the factorization); the tree frames that have rows, ``z_slots`` (k,),
    with their rows
    ``tree_rows`` (k, D, m), and those that have a prior mean, ``mu0_slots`` (j,), with it,
    ``tree_mu0`` (j, D); ``C`` (m, m), its inverse ``Cinv``, ``y`` (m,);
    the loop closures' slots ``rows`` (q, 2) int64, ranks (q,) int64 and Jacobians ``H``
    (m, 2 D): ``[Ha | Hb]``, stacked in the order folded."""

    capacity: int
    mu0: np.ndarray
    z_slots: np.ndarray
    tree_rows: np.ndarray
    mu0_slots: np.ndarray
    tree_mu0: np.ndarray
    C: np.ndarray
    Cinv: np.ndarray
    y: np.ndarray
    rows: np.ndarray
    ranks: np.ndarray
    H: np.ndarray


@dataclass(frozen=True)
class SparseComponentState:
    """One component of a ``SparseTransformStore``: ``nodes`` (slot -> node id), the
    ``anchor`` slot, the linearization points ``T`` (n, d+1, d+1), point flags (n,), the
    factor ids in the order added (``factors``), ``dirty`` / ``converged`` (the batch
    flags), the frames added since the factorization (slots ``factorization.frames`` to
    n - 1, a tree: ``tree_parents`` (k,) int64 slots, edge Jacobians ``tree_jacobians`` (k, D, D)
    and noises ``tree_noise`` (k, D, D)), the marginalizations' ``priors``, the kept
    ``factorization`` (None: never solved), the incremental ``low_rank`` part (None:
    nothing folded since), the calibration ids its calibrated relations read, in the order
    they were first read (``calibrations``), and those of them the kept factorization solved
    (``factorized_calibrations``: the first of ``calibrations`` at its solve; the columns of
    its parameters, in that order)."""

    anchor: int
    dirty: bool
    converged: bool
    nodes: list[int]
    T: np.ndarray
    point: np.ndarray
    factors: list[int]
    tree_parents: np.ndarray
    tree_jacobians: np.ndarray
    tree_noise: np.ndarray
    priors: list[SparsePriorState]
    factorization: SparseFactorizationState | None
    low_rank: LowRankState | None
    calibrations: list[int] = field(default_factory=list)
    factorized_calibrations: list[int] = field(default_factory=list)


@dataclass(frozen=True)
class CalibrationState:
    """A calibration parameter of a sparse store (``add_calibration``), numbered by its
    place in ``SparseStoreState.calibrations`` (its id): ``name``, its current ``value`` (the
    last solve's estimate; the prior mean until a solve reads it), its Gaussian prior
    (``prior_mean``, ``prior_sigma`` > 0; units those of its use) and the index of the
    component whose relations read it (None: none yet)."""

    name: str
    value: float
    prior_mean: float
    prior_sigma: float
    component: int | None


@dataclass(frozen=True)
class SparseStoreState:
    """Everything a ``SparseTransformStore`` holds: the settings (``window`` 0 and
    ``history`` True always), ``relinearize_every`` / ``relinearize_threshold``, the
    dimension, the next ids, the frames in insertion order, the components, the factors and
    the calibration parameters in the order added (their ids). Two stores with equal states
    answer every query identically, bit for bit, and go on identically."""

    settings: StoreSettings
    relinearize_every: int
    relinearize_threshold: float
    dim: int | None
    next_node: int
    next_factor: int
    frames: list[FrameState]
    components: list[SparseComponentState]
    factors: list[FactorState]
    calibrations: list[CalibrationState] = field(default_factory=list)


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

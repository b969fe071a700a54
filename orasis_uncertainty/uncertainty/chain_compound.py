"""Compounding chains of uncertain relations (right perturbation, the core's convention):
:func:`compound_chain` (the whole chain) and :func:`compound_prefixes` (every prefix), by
a batched prefix scan or tree reduction on raw arrays, or by the propagation methods on
lists of transforms.

Re-exported by :mod:`.chain`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from orasis_uncertainty.geometry import se2, se3
from orasis_uncertainty.geometry.validation import (
    check_covariance,
    check_finite,
    check_rotation,
    check_shape,
)

if TYPE_CHECKING:
    from orasis_uncertainty.uncertainty.propagation import Method

__all__ = [
    "compound_chain",
    "compound_prefixes",
]


def _hs_scan(elems: tuple[np.ndarray, ...], combine) -> tuple[np.ndarray, ...]:
    """Inclusive Hillis-Steele prefix scan along axis 0: log2(n) batched ``combine`` calls.

    ``combine(earlier, later)`` must be associative; at every level it joins disjoint
    segments of the chain.
    """
    n = elems[0].shape[0]
    d = 1
    while d < n:
        joined = combine(tuple(e[:-d] for e in elems), tuple(e[d:] for e in elems))
        elems = tuple(
            np.concatenate([e[:d], j], axis=0) for e, j in zip(elems, joined, strict=True)
        )
        d *= 2
    return elems


def _identity_like(e: np.ndarray) -> np.ndarray | float:
    """Identity padding: I for (..., d, d) rotation / adjoint blocks, else 0."""
    return np.eye(e.shape[-1]) if e.ndim >= 3 and e.shape[-1] == e.shape[-2] else 0.0


def _blocked_scan(elems: tuple[np.ndarray, ...], combine, identity) -> tuple[np.ndarray, ...]:
    """Inclusive prefix scan along axis 0 in O(n) work: blocks of b ~ sqrt(n) elements.

    Scans all blocks at once position by position (b vectorized steps), scans the block
    totals with :func:`_hs_scan`, then joins each block with the total of the blocks before
    it (one vectorized step). ``identity(e)`` gives the padding value for array ``e``;
    covariance maps use the adjoint's identity (``X -> I X I + 0``).
    """
    n = elems[0].shape[0]
    if n < 64:
        return _hs_scan(elems, combine)
    b = int(np.ceil(np.sqrt(n)))
    nb = -(-n // b)
    pad = nb * b - n
    blocks = []
    for e in elems:
        if pad:
            fill = np.broadcast_to(identity(e), (pad, *e.shape[1:]))
            e = np.concatenate([e, fill], axis=0)
        # (b, nb, ...): position in block first, so each vectorized step is contiguous
        blocks.append(np.ascontiguousarray(np.swapaxes(e.reshape(nb, b, *e.shape[1:]), 0, 1)))
    for i in range(1, b):
        joined = combine(tuple(e[i - 1] for e in blocks), tuple(e[i] for e in blocks))
        for e, j in zip(blocks, joined, strict=True):
            e[i] = j
    totals = _hs_scan(tuple(e[-1] for e in blocks), combine)
    before = tuple(
        np.broadcast_to(t[None, :-1], e[:, 1:].shape) for t, e in zip(totals, blocks, strict=True)
    )
    joined = combine(before, tuple(e[:, 1:] for e in blocks))
    for e, j in zip(blocks, joined, strict=True):
        e[:, 1:] = j
    return tuple(np.swapaxes(e, 0, 1).reshape(nb * b, *e.shape[2:])[:n] for e in blocks)


def _tree_reduce(elems: tuple[np.ndarray, ...], combine) -> tuple[np.ndarray, ...]:
    """Pairwise reduction along axis 0 (depth log2(n), n - 1 combines in all)."""
    while elems[0].shape[0] > 1:
        m = elems[0].shape[0]
        joined = combine(tuple(e[0 : m - 1 : 2] for e in elems), tuple(e[1::2] for e in elems))
        if m % 2:
            joined = tuple(
                np.concatenate([j, e[-1:]], axis=0) for j, e in zip(joined, elems, strict=True)
            )
        elems = joined
    return tuple(e[0] for e in elems)


def _combine_cov_maps(a, b):
    """Compose covariance maps X -> A X A^T + B, ``a`` applied first, then ``b``."""
    A1, B1 = a
    A2, B2 = b
    A2t = np.swapaxes(A2, -1, -2)
    return A2 @ A1, A2 @ B1 @ A2t + B2


def _combine_se3(a, b):
    return se3.compose(a[0], a[1], b[0], b[1])


def _first_order_raw(group: str, means, covs, prefixes: bool):
    """First-order chain on raw arrays with the chain on axis 0 (batch dims after it).

    SE(2): ``means`` (n, ..., 3); SE(3): ``means = (R (n, ..., 3, 3), t (n, ..., 3))``.
    Covariances (n, ..., d, d), canonical right convention. For increment k the map
    ``X -> Ad(M_k^-1) X Ad(M_k^-1)^T + Sigma_k`` takes the right covariance of D_1,k-1 to
    that of D_1k (first order, Sola et al. 2018: d(XY)/dX = Ad(Y^-1), d(XY)/dY = I).
    """
    if group == "SE2":
        # Elementwise SE(2) scan: a segment is (its mean pose, its right covariance), stored
        # as 9 component arrays; Ad(M^-1) = [[c, s, s x - c y], [-s, c, c x + s y], [0, 0, 1]].
        elems = (
            means[..., 0],
            means[..., 1],
            means[..., 2],
            *(covs[..., i, j] for i, j in _UPPER3),
        )
        if prefixes:
            res = _blocked_scan(elems, _combine_se2_segments, lambda e: 0.0)
        else:
            res = _tree_reduce(elems, _combine_se2_segments)
        mean_out = np.stack(res[:3], axis=-1)
        mean_out[..., 2] = se2.wrap_angle(mean_out[..., 2])
        cov_out = np.empty((*res[0].shape, 3, 3))
        for (i, j), b in zip(_UPPER3, res[3:], strict=True):
            cov_out[..., i, j] = cov_out[..., j, i] = b
        return mean_out, cov_out
    R, t = means
    Ad_inv = se3.adjoint(*se3.inverse(R, t))
    if prefixes:
        mean_out = _blocked_scan((R, t), _combine_se3, _identity_like)
        cov_out = _blocked_scan((Ad_inv, covs), _combine_cov_maps, _identity_like)[1]
    else:
        mean_out = _tree_reduce((R, t), _combine_se3)
        cov_out = _tree_reduce((Ad_inv, covs), _combine_cov_maps)[1]
    return mean_out, 0.5 * (cov_out + np.swapaxes(cov_out, -1, -2))


_UPPER3 = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def _combine_se2_segments(a, b):
    """Join SE(2) segments (earlier ``a``, later ``b``), first order, elementwise."""
    x1, y1, t1, *B1 = a
    x2, y2, t2, *B2 = b
    c1, s1 = np.cos(t1), np.sin(t1)
    c, s = np.cos(t2), np.sin(t2)
    A = ((c, s, s * x2 - c * y2), (-s, c, c * x2 + s * y2))  # rows 0, 1 of Ad(M2^-1)
    full = {}
    for (i, j), v in zip(_UPPER3, B1, strict=True):
        full[i, j] = full[j, i] = v
    # AB rows 0, 1 (row 2 of A is (0, 0, 1), so row 2 of AB is row 2 of B1)
    AB = [
        [A[r][0] * full[0, k] + A[r][1] * full[1, k] + A[r][2] * full[2, k] for k in range(3)]
        for r in range(2)
    ]
    AB.append([full[2, 0], full[2, 1], full[2, 2]])
    Arows = (A[0], A[1], (0.0, 0.0, 1.0))
    out = []
    for (i, j), b2 in zip(_UPPER3, B2, strict=True):
        if j == 2:
            v = AB[i][2]
        else:
            v = AB[i][0] * Arows[j][0] + AB[i][1] * Arows[j][1] + AB[i][2] * Arows[j][2]
        out.append(v + b2)
    return (x1 + c1 * x2 - s1 * y2, y1 + s1 * x2 + c1 * y2, t1 + t2, *out)


def _raw_from_relations(relations):
    """Split the accepted inputs into (group, means on axis 0, covs on axis 0, kind).

    kind: "list" (sequence of UncertainTransform), "batch" (UncertainTransformBatch, or
    SE2Batch / SE3Batch with an (n, d, d) array) or "array" (raw arrays with optional
    leading batch dims).
    """
    from orasis_uncertainty.uncertainty.uncertain_transform import (
        UncertainTransform,
        UncertainTransformBatch,
    )

    if isinstance(relations, UncertainTransformBatch):  # validated on construction
        if len(relations) == 0:
            raise ValueError("relations: empty chain")
        mb = relations.means
        if isinstance(mb, se2.SE2Batch):
            return "SE2", mb.to_array(), relations.covs, "batch"
        return "SE3", (mb.rotation, mb.translation), relations.covs, "batch"
    if (
        isinstance(relations, tuple)
        and len(relations) == 2
        and not isinstance(relations[0], UncertainTransform)
    ):
        means, covs = relations
        if isinstance(means, se2.SE2Batch | se3.SE3Batch):
            group = "SE2" if isinstance(means, se2.SE2Batch) else "SE3"
            d = 3 if group == "SE2" else 6
            C = check_covariance("covs", check_shape("covs", covs, (None, d, d)), d)
            if C.shape[0] != len(means):
                raise ValueError(f"covs: {C.shape[0]} covariances for {len(means)} means")
            if len(means) == 0:
                raise ValueError("relations: empty chain")
            m = (
                means.to_array()
                if isinstance(means, se2.SE2Batch)
                else (means.rotation, means.translation)
            )
            return group, m, C, "batch"
        M = check_finite("means", means)
        if M.ndim >= 2 and M.shape[-1] == 3:
            group, d, chain_axis = "SE2", 3, M.ndim - 2
        elif M.ndim >= 3 and M.shape[-2:] == (4, 4):
            group, d, chain_axis = "SE3", 6, M.ndim - 3
        else:
            raise ValueError(
                f"means: expected (..., n, 3) SE(2) poses or (..., n, 4, 4) SE(3) matrices, "
                f"got {M.shape}"
            )
        C = check_covariance("covs", check_shape("covs", covs, (..., d, d)), d)
        if C.shape[:-2] != M.shape[: chain_axis + 1]:
            raise ValueError(
                f"covs: batch shape {C.shape[:-2]} does not match means {M.shape[: chain_axis + 1]}"
            )
        if M.shape[chain_axis] == 0:
            raise ValueError("relations: empty chain")
        C = np.moveaxis(C, -3, 0)
        if group == "SE2":
            return group, np.moveaxis(M, -2, 0), C, "array"
        if np.abs(M[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-9:
            raise ValueError("means: last rows of the SE(3) matrices must be (0, 0, 0, 1)")
        R = check_rotation("means[..., :3, :3]", M[..., :3, :3])
        return group, (np.moveaxis(R, -3, 0), np.moveaxis(M[..., :3, 3], -2, 0)), C, "array"
    rel = list(relations)
    if not rel:
        raise ValueError("relations: empty chain")
    for i, r in enumerate(rel):
        if not isinstance(r, UncertainTransform):
            raise ValueError(f"relations[{i}]: expected UncertainTransform, got {type(r).__name__}")
    kinds = {type(r.mean) for r in rel}
    if len(kinds) != 1:
        raise ValueError("relations: mixes SE(2) and SE(3) relations")
    return ("SE2" if kinds == {se2.SE2} else "SE3"), rel, None, "list"


def _sequential(rel: list, method: Method, options: dict, prefixes: bool):
    out = [rel[0]]
    for r in rel[1:]:
        out.append(out[-1].compound(r, method=method, **options))
    return out if prefixes else out[-1]


def _pairwise(rel: list, method: Method, options: dict):
    """Tree reduction: each compound joins two disjoint (hence independent) sub-chains."""
    while len(rel) > 1:
        nxt = [
            a.compound(b, method=method, **options)
            for a, b in zip(rel[0::2], rel[1::2], strict=False)
        ]
        if len(rel) % 2:
            nxt.append(rel[-1])
        rel = nxt
    return rel[0]


def _to_transforms(group: str, means, covs) -> list:
    """Raw (axis-0) means and covariances of one chain as UncertainTransforms."""
    from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

    if group == "SE2":
        return [
            UncertainTransform.unchecked(se2.SE2(*p), c) for p, c in zip(means, covs, strict=True)
        ]
    return [
        UncertainTransform.unchecked(se3.SE3.from_rotation_translation(R, t), c)
        for R, t, c in zip(means[0], means[1], covs, strict=True)
    ]


def _from_transforms(group: str, rel: list):
    """A list of full-covariance UncertainTransforms as raw (axis-0) means and covariances."""
    if group == "SE2":
        means = np.array([r.mean.to_array() for r in rel])
    else:
        means = (
            np.array([r.mean.rotation for r in rel]),
            np.array([r.mean.translation for r in rel]),
        )
    return means, np.array([r.cov for r in rel])


def _compound(relations, method: Method | None, options: dict, prefixes: bool):
    from orasis_uncertainty.uncertainty import propagation
    from orasis_uncertainty.uncertainty.uncertain_transform import (
        UncertainTransform,
        UncertainTransformBatch,
    )

    group, means, covs, kind = _raw_from_relations(relations)
    if method is None:
        method = propagation.DEFAULT_METHOD
    propagation.check_method(method)
    if kind == "list":
        rel = means
        if method == "first_order" and not any(r.is_partial for r in rel):
            means, covs = _from_transforms(group, rel)
            kind = "batch"
    elif method != "first_order":
        lead = (means[1] if group == "SE3" else means).ndim - 2
        if lead > 0:
            raise ValueError(
                f"method: {method!r} supports one chain at a time; batches of chains are "
                "vectorized with method='first_order'"
            )
        rel = _to_transforms(group, means, covs)

    if kind == "list" or method != "first_order":
        # general path: UncertainTransform.compound (any method, partial relations)
        if prefixes:
            out = _sequential(rel, method, options, True)
            res_m, res_c = [r.mean for r in out], _stack_cov(out)
            if kind == "array":
                return _array_of(res_m, group), res_c
            if res_c is None:
                return out  # partial prefixes have no covariance to stack
            return UncertainTransformBatch.unchecked(_batch_of(res_m, group), res_c)
        if any(r.is_partial for r in rel):
            res = _sequential(rel, method, options, False)
        else:
            res = _pairwise(rel, method, options)
        if kind == "array":
            return _array_of([res.mean], group)[0], np.array(res.cov)
        return res

    mean_out, cov_out = _first_order_raw(group, means, covs, prefixes)
    if kind == "array":
        if group == "SE3":
            mean_out = _homogeneous(*mean_out)
        if prefixes:
            return np.moveaxis(mean_out, 0, -3 if group == "SE3" else -2), np.moveaxis(
                cov_out, 0, -3
            )
        return mean_out, cov_out
    if prefixes:
        if group == "SE2":
            mb = se2.SE2Batch.unchecked(np.ascontiguousarray(mean_out))
        else:
            mb = se3.SE3Batch.unchecked(mean_out[0], mean_out[1])
        return UncertainTransformBatch.unchecked(mb, np.ascontiguousarray(cov_out))
    m = se2.SE2(*mean_out) if group == "SE2" else se3.SE3.from_rotation_translation(*mean_out)
    C = np.array(cov_out)
    C.flags.writeable = False
    return UncertainTransform.unchecked(m, C)


def _homogeneous(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = np.zeros((*R.shape[:-2], 4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def _batch_of(poses: list, group: str):
    return se2.SE2Batch.from_list(poses) if group == "SE2" else se3.SE3Batch.from_list(poses)


def _array_of(poses: list, group: str) -> np.ndarray:
    if group == "SE2":
        return np.array([p.to_array() for p in poses])
    return np.array([_homogeneous(p.rotation, p.translation) for p in poses])


def _stack_cov(rel: list) -> np.ndarray | None:
    if any(r.is_partial for r in rel):
        return None
    return np.array([r.cov for r in rel])


def compound_chain(relations, method: Method | None = None, **options):
    """``D_1n = D_12 o D_23 o ... o D_n,n+1`` of independent relations.

    ``relations``: a sequence of :class:`UncertainTransform` (SE(2) or SE(3)); an
    :class:`UncertainTransformBatch` of the n relations; a pair ``(means, covs)`` with
    ``means`` an SE2Batch / SE3Batch and ``covs`` (n, d, d); or raw arrays ``means``
    (..., n, 3) (SE(2) ``x, y, theta``) or (..., n, 4, 4) (SE(3)) with ``covs``
    (..., n, d, d), leading dims being independent chains. Covariances in the canonical
    right convention. Returns an UncertainTransform, except ``(mean, cov)`` arrays (chain
    axis removed) for raw arrays.

    ``method``: default ``propagation.DEFAULT_METHOD`` (the per-group default of ``a @ b``);
    ``first_order`` is vectorized (a pairwise tree of batched compose and covariance maps,
    no Python loop over n); the other methods compound pairwise in a tree (each step joins
    two disjoint, hence independent, sub-chains) with ``UncertainTransform.compound``.
    Partial relations (unknown axes) are compounded sequentially to first order.
    """
    return _compound(relations, method, options, prefixes=False)


def compound_prefixes(relations, method: Method | None = None, **options):
    """All prefixes ``D_11, D_12, ..., D_1n`` at once (same inputs as :func:`compound_chain`).

    ``first_order``: a prefix scan with O(n) work and log depth (blocks of ~sqrt(n)
    scanned position by position, vectorized across blocks, then a Hillis-Steele scan of
    the block totals), no Python loop over n. Means: batched compose (SE(2) elementwise);
    covariances: the maps ``X -> Ad(M_k^-1) X Ad(M_k^-1)^T + Sigma_k`` composed
    associatively (equivalent to the global cumulative sum
    ``sum_j Ad(M_1j) Sigma_j Ad(M_1j)^T`` brought to the right convention with
    ``Ad(M_1k^-1)``, without that form's cancellation far from the origin). Other methods:
    sequential ``UncertainTransform.compound``. Returns an :class:`UncertainTransformBatch`
    of the n prefixes (a list of UncertainTransforms if some prefix is partial), or
    ``(means, covs)`` arrays with the chain axis kept for raw arrays.
    """
    return _compound(relations, method, options, prefixes=True)

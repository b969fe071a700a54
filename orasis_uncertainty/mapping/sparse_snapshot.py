"""A sparse store's component as plain values and back (``SparseTransformStore.state`` /
``from_state``; the values are ``store_state``'s ``Sparse*State``), with the checks a
component passes before a store is built from it.

What is kept is the component's representation, not a derived covariance: the linearization
points, the tree of frames added since the last factorization, the marginalizations' priors,
the low-rank part of the loop closures folded in since, and where the kept factorization was
formed (its means, frames and factor count, and the values of the calibration parameters it
solved with them). Restoring forms that factorization again from the
same factors at the same means: assembly, AMD ordering and LDL^T are deterministic, so the
restored component answers and goes on bit for bit as the saved one. Nothing dense over the
map is formed (the low-rank rows are m <= ``relinearize_every`` D columns over it, as in
memory).

Checks (ValueError naming the part): the calibration ids (known, not repeated, those the
component's relations read, the factorization's the first of them), array dtypes, shapes and
finiteness, rigid poses, slots and node ids consistent, the tree's edge noise symmetric
positive semi-definite, the information matrix positive definite (every pivot of its LDL^T),
``C`` symmetric positive definite with ``Cinv`` its inverse, and the low-rank rows consistent
with the loop closures they record (``V Z + I = C``, to 1e-6 of its scale; the factorized
frames' rows of Z are formed from the factorization, not read): the posterior covariance
``S0 - Z C^-1 Z^T = (S0^-1 + V^T V)^-1`` is then positive definite.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from orasis_uncertainty.mapping import factors as fg
from orasis_uncertainty.mapping.incremental import LowRankUpdate
from orasis_uncertainty.mapping.sparse_solver import SparseGraph
from orasis_uncertainty.mapping.store_state import (
    LowRankState,
    SparseComponentState,
    SparseFactorizationState,
    SparsePriorState,
    check_array,
    check_information,
    check_poses,
)

__all__ = ["component_state", "restore_component"]

#: Relative tolerance of the low-rank consistency checks (round-off is ~1e-13 of the scale).
_CONSISTENT = 1e-6


def _own(a: np.ndarray, copy: bool) -> np.ndarray:
    return np.array(a) if copy else a


def component_state(comp: Any, copy: bool = True) -> SparseComponentState:
    """The state of a ``sparse_store.SparseComponent`` (``copy=False``: views where the
    component holds whole arrays; valid until it changes). ValueError if the component is
    between the steps of a join (never the case between store calls)."""
    g = comp.g
    D, m = g.dof, g.n
    n = comp.size
    graph = comp.graph
    first = len(graph.dims) if graph is not None else 1
    if comp._tree != list(range(first, n)) or any(p >= 0 for p in comp._tparent[:first]):
        raise ValueError("state: a component is in the middle of a join")
    tree = comp._tree
    fz = None
    if graph is not None:
        assert graph.T_linearized is not None  # a kept graph was factorized
        params = None
        if comp.graph_params:
            assert graph.params_linearized is not None  # formed with its parameters
            params = np.array(graph.params_linearized)
        fz = SparseFactorizationState(
            frames=first,
            factors=int(comp.factorized_count),
            T=_own(graph.T_linearized, copy),
            params=params,
        )
    return SparseComponentState(
        anchor=int(comp.anchor),
        dirty=bool(comp.dirty),
        converged=bool(comp.converged),
        nodes=list(comp.nodes),
        T=np.stack(comp._T) if n else np.zeros((0, m, m)),
        point=np.array(comp._point, dtype=bool),
        factors=list(comp.factors),
        tree_parents=np.array([comp._tparent[s] for s in tree], dtype=np.int64),
        tree_jacobians=np.stack([comp._G[s] for s in tree]) if tree else np.zeros((0, D, D)),
        tree_noise=np.stack([comp._Ne[s] for s in tree]) if tree else np.zeros((0, D, D)),
        priors=[
            SparsePriorState(
                np.array(p.nodes, dtype=np.int64),
                _own(p.T0, copy),
                np.array(p.point, dtype=bool),
                np.array(p.widths, dtype=np.int64),
                _own(p.W, copy),
                _own(p.y0, copy),
            )
            for p in comp.priors
        ],
        factorization=fz,
        low_rank=None if comp.low is None else _low_state(comp.low, D, copy),
        calibrations=list(comp.bias_params),
        factorized_calibrations=list(comp.graph_params) if graph is not None else [],
    )


def _low_state(low: LowRankUpdate, D: int, copy: bool) -> LowRankState:
    m = low.m
    zs = sorted(low.Zt)
    ms = sorted(low.mu0t)
    Hs = [np.hstack([Ha, Hb]) for _sa, _sb, Ha, Hb, _r0 in low.rows]
    return LowRankState(
        capacity=int(low.capacity),
        mu0=_own(low.mu0g, copy),
        z_slots=np.array(zs, dtype=np.int64),
        tree_rows=np.stack([low.Zt[s][:, :m] for s in zs]) if zs else np.zeros((0, D, m)),
        mu0_slots=np.array(ms, dtype=np.int64),
        tree_mu0=np.stack([low.mu0t[s] for s in ms]) if ms else np.zeros((0, D)),
        C=np.array(low.C[:m, :m]),
        Cinv=_own(low.Cinv, copy),
        y=np.array(low.y[:m]),
        rows=np.array([(r[0], r[1]) for r in low.rows], dtype=np.int64).reshape(-1, 2),
        ranks=np.array([r[2].shape[0] for r in low.rows], dtype=np.int64),
        H=np.vstack(Hs) if Hs else np.zeros((0, 2 * D)),
    )


# ---------------------------------------------------------------------- restoring
def _int_array(a: Any, what: str, shape: tuple[int | None, ...]) -> np.ndarray:
    return check_array(a, what, shape, np.int64)


def _check_psd(A: np.ndarray, what: str) -> None:
    for k, B in enumerate(A):
        check_information(B, f"{what} {k}")


def _check_pd(A: np.ndarray, what: str) -> None:
    scale = float(np.abs(A).max(initial=0.0))
    if float(np.abs(A - A.T).max(initial=0.0)) > 1e-9 * scale + 1e-300:
        raise ValueError(f"{what}: not symmetric")
    try:
        np.linalg.cholesky(A)
    except np.linalg.LinAlgError:
        raise ValueError(f"{what}: not positive definite") from None


def restore_component(
    comp: Any,
    cs: SparseComponentState,
    factors: dict[int, Any],
    capacity: int,
    what: str,
    calibration_priors: list[tuple[float, float]] | None = None,
) -> None:
    """Fill the empty ``SparseComponent`` ``comp`` (its group set) from ``cs``, checking it
    (see the module docstring); ``factors``: the store's restored factors by id (each
    already checked, their calibration ids among the store's), ``capacity`` the low-rank
    rows the store's settings give, ``calibration_priors`` the store's calibrations' priors
    (mean, sigma) by id. The component is linked to frames (and calibrations) by the
    caller."""
    priors_of = list(calibration_priors or [])
    g = comp.g
    D, m = g.dof, g.n
    nodes = list(cs.nodes)
    n = len(nodes)
    if n < 2 or len(set(nodes)) != n or not all(type(x) is int and x >= 0 for x in nodes):
        raise ValueError(f"{what}: nodes")
    T = check_array(cs.T, f"{what} poses", (n, m, m))
    check_poses(T, f"{what} poses")
    point = check_array(cs.point, f"{what} point flags", (n,), np.bool_)
    anchor = cs.anchor
    if type(anchor) is not int or not 0 <= anchor < n or point[anchor]:
        raise ValueError(f"{what}: anchor")
    fz = cs.factorization
    first = 1 if fz is None else fz.frames
    if fz is None and anchor != 0:
        raise ValueError(f"{what}: anchor")
    if type(first) is not int or not 1 <= first <= n:
        raise ValueError(f"{what}: factorized frames {first!r}")
    k = n - first
    parents = _int_array(cs.tree_parents, f"{what} tree parents", (k,))
    if k and not ((parents >= 0) & (parents < np.arange(first, n))).all():
        raise ValueError(f"{what}: tree parents")
    Gs = check_array(cs.tree_jacobians, f"{what} tree Jacobians", (k, D, D))
    Nes = check_array(cs.tree_noise, f"{what} tree noise", (k, D, D))
    _check_psd(Nes, f"{what} tree noise")
    slot = {nd: s for s, nd in enumerate(nodes)}
    fids = _checked_factors(cs.factors, factors, slot, point, what)
    pids, graph_pids = _checked_calibrations(cs, fids, factors, len(priors_of), what)
    priors = [_restore_prior(p, slot, point, m, f"{what} prior {i}") for i, p in
              enumerate(cs.priors)]  # fmt: skip

    comp.nodes = nodes
    comp.slot = slot
    comp._T = [np.array(t) for t in T]
    comp._point = [bool(x) for x in point]
    comp._point_arr = np.concatenate([point, np.zeros(max(8, n), dtype=bool)])
    comp.anchor = anchor
    comp.factors = fids
    comp.dirty = bool(cs.dirty)
    comp.converged = bool(cs.converged)
    comp.priors = priors
    comp.bias_params = pids
    comp.graph_params = graph_pids
    comp.graph = None
    comp.factorized_count = 0
    comp._no_tree()
    if fz is not None:
        _restore_graph(comp, fz, factors, first, what, [priors_of[p] for p in graph_pids])
    _restore_tree(comp, first, parents, Gs, Nes)
    if cs.low_rank is not None:
        comp.low = _restore_low(comp, cs.low_rank, capacity, what)


def _checked_factors(
    fids: list[int], factors: dict[int, Any], slot: dict[int, int], point: np.ndarray, what: str
) -> list[int]:
    """The component's factor ids, each known, on two of its frames, of a kind they take."""
    fids = list(fids)
    for fid in fids:
        f = factors.get(fid) if type(fid) is int else None
        if f is None or f.parent not in slot or f.child not in slot or f.parent == f.child:
            raise ValueError(f"{what}: factor {fid!r} is unknown or not on its frames")
        if point[slot[f.parent]] or (point[slot[f.child]] and f.kind != "point"):
            raise ValueError(f"{what}: factor {fid!r} does not fit its frames' kinds")
    if len(set(fids)) != len(fids):
        raise ValueError(f"{what}: factors repeated")
    return fids


def _bound(f: Any) -> list[int]:
    """The calibration ids a restored factor reads."""
    return [f.bias] if f.bias is not None else list(f.gains or ())


def _checked_calibrations(
    cs: SparseComponentState, fids: list[int], factors: dict[int, Any], count: int, what: str
) -> tuple[list[int], list[int]]:
    """The component's calibration ids and those of its factorization: known (``count``
    calibrations in the store), not repeated, every one its factors read among them, the
    factorization's the first of them and covering the factors it solved."""
    lists = []
    for name, ids in (("calibrations", cs.calibrations), ("factorized calibrations",
                      cs.factorized_calibrations)):  # fmt: skip
        ids = list(ids)
        if not all(type(p) is int and 0 <= p < count for p in ids):
            raise ValueError(f"{what}: {name} {ids!r}: unknown calibration id")
        if len(set(ids)) != len(ids):
            raise ValueError(f"{what}: {name} repeated")
        lists.append(ids)
    pids, graph_pids = lists
    read = {p for fid in fids for p in _bound(factors[fid])}
    if set(pids) != read:
        raise ValueError(f"{what}: calibrations {pids!r}, its relations read {sorted(read)!r}")
    fz = cs.factorization
    if graph_pids and (fz is None or pids[: len(graph_pids)] != graph_pids):
        raise ValueError(f"{what}: factorized calibrations {graph_pids!r} do not fit")
    if fz is not None and type(fz.factors) is int and 0 <= fz.factors <= len(fids):
        solved = {p for fid in fids[: fz.factors] for p in _bound(factors[fid])}
        if not solved <= set(graph_pids):
            raise ValueError(
                f"{what}: its factorization solved relations reading calibrations "
                f"{sorted(solved - set(graph_pids))!r} it does not hold"
            )
    return pids, graph_pids


def _restore_tree(
    comp: Any, first: int, parents: np.ndarray, Gs: np.ndarray, Nes: np.ndarray
) -> None:
    """The tree of slots ``first`` on, replayed in insertion order (as ``add_frame``: the
    cumulative noise, depths and ancestors follow from the parents)."""
    for i, s in enumerate(range(first, comp.size)):
        p = int(parents[i])
        G, Ne = np.array(Gs[i]), np.array(Nes[i])
        cum = G @ comp._N[p] @ G.T + Ne
        comp._tparent[s], comp._G[s], comp._Ne[s] = p, G, Ne
        comp._N[s] = 0.5 * (cum + cum.T)
        comp._root[s] = comp._root[p]
        comp._depth[s] = comp._depth[p] + 1
        up = [p]
        while up[-1] >= 0 and len(comp._up[up[-1]]) >= len(up):
            up.append(comp._up[up[-1]][len(up) - 1])
        comp._up[s] = up
    comp._tree = list(range(first, comp.size))


def _restore_prior(
    p: SparsePriorState, slot: dict[int, int], point: np.ndarray, m: int, what: str
) -> fg.PriorBlock:
    nodes = _int_array(p.nodes, f"{what} nodes", (None,))
    k = len(nodes)
    if not all(int(nd) in slot for nd in nodes) or len(set(nodes.tolist())) != k:
        raise ValueError(f"{what}: nodes")
    T0 = check_array(p.T0, f"{what} poses", (k, m, m))
    check_poses(T0, f"{what} poses")
    pt = check_array(p.point, f"{what} point flags", (k,), np.bool_)
    if not np.array_equal(pt, point[[slot[int(nd)] for nd in nodes]]):
        raise ValueError(f"{what}: point flags")
    widths = _int_array(p.widths, f"{what} widths", (k,))
    d = m - 1
    full = np.where(pt, d, 3 if d == 2 else 6)
    if not ((widths == 0) | (widths == full)).all():
        raise ValueError(f"{what}: widths")
    W = check_array(p.W, f"{what} whitening", (None, int(widths.sum())))
    y0 = check_array(p.y0, f"{what} offset", (W.shape[0],))
    return fg.PriorBlock(nodes.copy(), T0.copy(), pt.copy(), widths.copy(), W.copy(), y0.copy())


def _restore_graph(
    comp: Any,
    fz: SparseFactorizationState,
    factors: dict[int, Any],
    first: int,
    what: str,
    param_prior: list[tuple[float, float]],
) -> None:
    """The kept factorization, formed again where it was, with the calibrations
    ``comp.graph_params`` (their priors ``param_prior``) at ``fz.params`` (ValueError if H is
    not positive definite there)."""
    m = comp.g.n
    count = fz.factors
    if type(count) is not int or not 0 <= count <= len(comp.factors):
        raise ValueError(f"{what}: factorized factors {count!r}")
    Tf = check_array(fz.T, f"{what} factorization poses", (first, m, m))
    check_poses(Tf, f"{what} factorization poses")
    kept = [factors[f] for f in comp.factors[:count]]
    for f in kept:
        if comp.slot[f.parent] >= first or comp.slot[f.child] >= first:
            raise ValueError(f"{what}: factor {f.fid} is not on factorized frames")
    for i, p in enumerate(comp.priors):
        if any(comp.slot[int(nd)] >= first for nd in p.nodes):
            raise ValueError(f"{what} prior {i}: not on factorized frames")
    k = len(comp.graph_params)
    extra: dict[str, Any] = {}
    if fz.params is not None and not k:
        raise ValueError(f"{what}: calibration values of a factorization that solved none")
    if k:
        params = check_array(fz.params, f"{what} factorization calibration values", (k,))
        extra = {
            "params": params.copy(),
            "param_prior": np.array(param_prior, dtype=np.float64).reshape(k, 2),
            "bias_blocks": [
                *comp._bias_blocks([f for f in kept if f.bias is not None]),
                *comp._gain_blocks([f for f in kept if f.gains is not None]),
            ],
        }
    plain = [f for f in kept if f.bias is None and f.gains is None]
    graph = SparseGraph(
        Tf, comp.point[:first], comp._blocks(plain), anchor=comp.anchor,
        priors=[p.remap(comp.slot) for p in comp.priors], **extra,
    )  # fmt: skip
    if any(f.gains is not None for f in kept):
        graph.CHORD_BELOW = 0.0  # as the solve that formed it
    try:
        graph.factorize()
        if graph.size:
            graph._factors()  # every pivot positive, else ValueError
    except ValueError:
        raise ValueError(f"{what}: the information matrix is not positive definite") from None
    comp.graph = graph
    comp.factorized_count = count


def _restore_low(comp: Any, ls: LowRankState, capacity: int, what: str) -> LowRankUpdate:
    g = comp.g
    D = g.dof
    what = f"{what} low-rank part"
    if ls.capacity != capacity:
        raise ValueError(f"{what}: capacity {ls.capacity!r}, the settings give {capacity}")
    graph = comp.graph
    size = 0 if graph is None else graph.size
    rows = _int_array(ls.rows, f"{what} rows", (None, 2))
    ranks = _int_array(ls.ranks, f"{what} ranks", (rows.shape[0],))
    m = int(ranks.sum())
    if not 0 < m <= capacity or (ranks <= 0).any() or (ranks > D).any():
        raise ValueError(f"{what}: ranks")
    n = comp.size
    if ((rows < 0) | (rows >= n)).any() or (rows[:, 0] == rows[:, 1]).any():
        raise ValueError(f"{what}: rows")
    H = check_array(ls.H, f"{what} Jacobians", (m, 2 * D))
    mu0 = check_array(ls.mu0, f"{what} prior mean", (size,))
    tree = set(comp._tree)
    zs = _int_array(ls.z_slots, f"{what} tree slots", (None,))
    ms = _int_array(ls.mu0_slots, f"{what} prior-mean slots", (None,))
    for slots, w in ((zs, "tree slots"), (ms, "prior-mean slots")):
        if not set(slots.tolist()) <= tree or len(set(slots.tolist())) != len(slots):
            raise ValueError(f"{what}: {w}")
    tZ = check_array(ls.tree_rows, f"{what} tree rows of Z", (len(zs), D, m))
    tmu = check_array(ls.tree_mu0, f"{what} tree prior means", (len(ms), D))
    C = check_array(ls.C, f"{what} C", (m, m))
    Cinv = check_array(ls.Cinv, f"{what} C inverse", (m, m))
    y = check_array(ls.y, f"{what} residuals", (m,))
    _check_pd(C, f"{what} C")
    _check_pd(Cinv, f"{what} C inverse")
    if float(np.abs(C @ Cinv - np.eye(m)).max()) > _CONSISTENT:
        raise ValueError(f"{what}: C inverse is not the inverse of C")

    low = LowRankUpdate(D, size, capacity, prior_step=mu0.copy())
    low.m = m
    for s, z in zip(zs.tolist(), tZ, strict=True):
        low.Zt[s] = np.zeros((D, capacity))
        low.Zt[s][:, :m] = z
    low.mu0t = {s: np.array(v) for s, v in zip(ms.tolist(), tmu, strict=True)}
    low.C[:m, :m] = C
    low.y[:m] = y
    r0 = 0
    for (sa, sb), r in zip(rows.tolist(), ranks.tolist(), strict=True):
        Ha = np.ascontiguousarray(H[r0 : r0 + r, :D])
        Hb = np.ascontiguousarray(H[r0 : r0 + r, D:])
        low.rows.append((sa, sb, Ha, Hb, r0))
        r0 += r
    low.Cinv = np.array(Cinv)
    low.w = low.Cinv @ low.y[: low.m]
    low.replay_graph_columns(comp.tree_view())
    _check_low_rank(comp, low, what)
    return low


def _check_low_rank(comp: Any, low: LowRankUpdate, what: str) -> None:
    """``V Z + I = C`` over the recorded loop closures (the rows of Z at the frames they
    touch: the kept tree rows, and the factorized frames' from the factorization), to
    ``_CONSISTENT`` of its scale."""
    view = comp.tree_view()
    m = low.m
    VZ = np.zeros((m, m))
    for sa, sb, Ha, Hb, r0 in low.rows:
        r = Ha.shape[0]
        for s, J in ((sa, Ha), (sb, Hb)):
            u = low.u(view, s)
            if u is not None:
                VZ[r0 : r0 + r] += J @ u
    scale = max(1.0, float(np.abs(low.C[:m, :m]).max()))
    if float(np.abs(VZ + np.eye(m) - low.C[:m, :m]).max()) > _CONSISTENT * scale:
        raise ValueError(f"{what}: the rows of Z do not fit C")

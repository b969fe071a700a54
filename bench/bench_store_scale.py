"""The sparse back end at SLAM scale, against GTSAM 4.3 on the same factors.

For each graph, two child processes (so that each one's peak memory is its own) solve the same
factors from the same initial values (chained from the edges in file order) with the same
gauge (pose 0: fixed in ours, a 1e-6 prior in GTSAM):

- ours: ``mapping.sparse_solver.SparseGraph`` (Gauss-Newton to within 1e-9 of the optimum, sparse
  LDL^T), then the first
  joint marginal of a pair (selected columns of H^-1);
- GTSAM: ``GaussNewtonOptimizer`` (relative and absolute error decrease tolerance 1e-14), then
  ``Marginals`` and the first ``jointMarginalCovariance``.

Then ``--queries`` random pairs (seeded, the same in both) are asked of each. The table gives
CPU times (``time.process_time`` of each child; best of ``--repeats`` runs inside each
child), the peak resident memory of each child (``ru_maxrss``) and its growth over the
child's baseline after imports and reading the file, the largest pose difference (m) and
the largest difference of the first pair's joint covariance (relative to its largest entry),
and the ratios ours / GTSAM.

Graphs: ``manhattan`` (manhattanOlson3500, 2D), ``sphere`` (sphere400, 3D), ``grid2d:N`` /
``grid3d:N`` (simulated lattice walks of N poses with loop closures to every earlier visit of a
lattice site, seeded; see ``simulate_grid``), or a path to an iSAM file. The data files are read
from ``$ORASIS_POSEGRAPHS`` or ``../shared/data/posegraphs`` next to the repository.

Run (after ``scripts/bench-setup``): ``OPENBLAS_NUM_THREADS=1 python bench/bench_store_scale.py
[--graphs manhattan sphere grid2d:10000 grid3d:2000] [--queries 100] [--repeats 3]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _common import run_child  # noqa: E402

from orasis_uncertainty.datasets.isam import PoseGraphFile, read_isam  # noqa: E402
from orasis_uncertainty.geometry import se2, se3  # noqa: E402

DATA = Path(os.environ.get("ORASIS_POSEGRAPHS", ROOT / ".." / "shared" / "data" / "posegraphs"))
NAMED = {"manhattan": "manhattanOlson3500.txt", "sphere": "sphere400.txt"}


def simulate_grid(dim: int, poses: int, seed: int = 0) -> PoseGraphFile:
    """A robot on a unit lattice (steps of 1 m, turns of +-90 degrees about z, in 3D also
    steps up or down), odometry with noise sigma 0.02 m / 0.01 rad, and a loop closure from
    each pose to the most recent earlier pose at the same site (if any) with the same noise;
    a lattice of about sqrt(poses) sites a side keeps revisits frequent, as in manhattanOlson."""
    rng = np.random.default_rng(seed)
    D = 3 if dim == 2 else 6
    sig = np.array([0.02] * dim + [0.01] * (D - dim))
    W = np.diag(1.0 / sig)
    side = max(4, round(poses ** (1.0 / dim) * (1.5 if dim == 2 else 1.0)))
    site = np.zeros(dim, dtype=int)
    heading = 0
    truth = [np.eye(dim + 1)]
    seen: dict[tuple, int] = {tuple(site): 0}
    ii, jj, Zs = [], [], []

    def noisy(M: np.ndarray) -> np.ndarray:
        xi = rng.normal(size=D) * sig
        E = se2.to_matrix(se2.exp(xi)) if dim == 2 else se3.to_matrix(*se3.exp(xi))
        return M @ E

    dirs = [(1, 0), (0, 1), (-1, 0), (0, -1)]
    for k in range(1, poses):
        for _ in range(8):
            turn = int(rng.choice([0, 0, 1, -1]))
            h = (heading + turn) % 4
            step = np.zeros(dim, dtype=int)
            step[:2] = dirs[h]
            if dim == 3 and rng.random() < 0.15:
                step = np.array([0, 0, int(rng.choice([-1, 1]))])
            nxt = site + step
            if np.all((nxt >= 0) & (nxt < side)):
                break
        else:
            h, nxt = (heading + 2) % 4, site - np.array(list(dirs[heading]) + [0] * (dim - 2))
        heading, site = h, nxt
        M = np.eye(dim + 1)
        th = heading * np.pi / 2
        M[:2, :2] = [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]
        M[:dim, dim] = site
        truth.append(M)
        prev = seen.get(tuple(site))
        ii.append(k - 1)
        jj.append(k)
        Zs.append(noisy(np.linalg.inv(truth[k - 1]) @ M))
        if prev is not None and prev != k - 1:
            ii.append(prev)
            jj.append(k)
            Zs.append(noisy(np.linalg.inv(truth[prev]) @ M))
        seen[tuple(site)] = k
    Z = np.stack(Zs)
    i, j = np.array(ii), np.array(jj)
    T = np.zeros((poses, dim + 1, dim + 1))
    T[0] = np.eye(dim + 1)
    for k in np.flatnonzero(j == i + 1):
        T[j[k]] = T[i[k]] @ Z[k]
    sq = np.broadcast_to(W, (len(ii), D, D)).copy()
    return PoseGraphFile(dim, i, j, Z, sq, T, j == i + 1)


def load_graph(spec: str) -> PoseGraphFile:
    if spec.startswith(("grid2d:", "grid3d:")):
        return simulate_grid(2 if spec.startswith("grid2d") else 3, int(spec.split(":")[1]))
    name, _, prefix = spec.partition("@")
    path = DATA / NAMED[name] if name in NAMED else Path(name)
    g = read_isam(path)
    return g.prefix(int(prefix)) if prefix else g


def _cpu() -> float:
    """CPU seconds of this process (all its threads): the times of ours, the store and
    GTSAM (single-threaded here: ``OPENBLAS_NUM_THREADS=1``, a GTSAM wheel without TBB),
    which depend less than wall time on the other jobs of a shared machine."""
    return time.process_time()


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _pairs(n: int, count: int) -> np.ndarray:
    rng = np.random.default_rng(12)
    a = rng.integers(1, n, size=count)
    b = (a + rng.integers(1, n - 1, size=count)) % n
    b[b == 0] = 1
    return np.stack([a, b], axis=1)


def run_ours(g: PoseGraphFile, queries: int, repeats: int) -> dict:
    from orasis_uncertainty.mapping.factors import FactorBlock
    from orasis_uncertainty.mapping.sparse_solver import SparseGraph

    n = g.initial.shape[0]
    pairs = _pairs(n, queries + 1)
    base = _maxrss_mb()
    best = None
    for _ in range(repeats):
        t0 = _cpu()
        blk = FactorBlock("between", g.i, g.j, g.Z, g.sqrt_info)
        graph = SparseGraph(g.initial, np.zeros(n, bool), [blk], anchor=0)
        report = graph.solve(tolerance=1e-9)
        t1 = _cpu()
        first = graph.joint_covariance([int(pairs[0, 0]), int(pairs[0, 1])])
        t2 = _cpu()
        if best is None or t2 - t0 < best[0] + best[1]:
            best = (t1 - t0, t2 - t1, graph, first, report)
    solve_s, first_s, graph, first, report = best
    t0 = _cpu()
    for a, b in pairs[1:]:
        graph._columns.clear()  # random pairs: nothing cached
        graph.joint_covariance([int(a), int(b)])
    query_s = (_cpu() - t0) / max(queries, 1)
    return {
        "solve_s": solve_s, "first_s": first_s, "query_s": query_s,
        "iterations": report.iterations, "peak_mb": _maxrss_mb(), "base_mb": base,
        "cost": graph.cost(),
        "poses": graph.T[:, : g.dim, g.dim].tolist(), "first_cov": first.tolist(),
    }  # fmt: skip


def run_store(
    g: PoseGraphFile, queries: int, repeats: int, gate: bool = False, bulk: bool = False
) -> dict:
    """The store itself (``SparseTransformStore``): every edge through ``add_relation``
    (``gate=False``: the same factors as GTSAM; with ``gate``: the default gate, and the
    rejected count; ``bulk``: one ``add_relations`` of all edges, ungated), then the first
    ``relation`` (the batch solve included)."""
    from orasis_uncertainty.mapping.sparse_store import SparseTransformStore
    from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

    n = g.initial.shape[0]
    pairs = _pairs(n, queries + 1)
    mean = se2.SE2.from_matrix if g.dim == 2 else se3.SE3.from_matrix
    rels = []
    for k in range(len(g.i)):
        W = g.sqrt_info[k]
        rels.append(
            (f"x{g.i[k]}", f"x{g.j[k]}", UncertainTransform(mean(g.Z[k]), np.linalg.inv(W.T @ W)))
        )
    base = _maxrss_mb()
    best = None
    for _ in range(repeats):
        t0 = _cpu()
        store = SparseTransformStore(g.dim)
        rejected = 0
        if bulk:
            rejected = sum(not res.accepted for res in store.add_relations(rels, gate=False))
        else:
            for a, b, r in rels:
                rejected += not store.add_relation(a, b, r, gate=None if gate else False).accepted
        t1 = _cpu()
        first = store.relation(f"x{pairs[0, 0]}", f"x{pairs[0, 1]}")
        t2 = _cpu()
        if best is None or t2 - t0 < best[0] + best[1]:
            best = (t1 - t0, t2 - t1, store, first, rejected)
    add_s, first_s, store, first, rejected = best
    t0 = _cpu()
    for a, b in pairs[1:]:
        store.relation(f"x{a}", f"x{b}")
    query_s = (_cpu() - t0) / max(queries, 1)
    poses = [store.relation("x0", f"x{k}").mean.matrix()[: g.dim, g.dim].tolist() for k in range(n)]
    return {
        "solve_s": add_s, "first_s": first_s, "query_s": query_s, "iterations": 0,
        "peak_mb": _maxrss_mb(), "base_mb": base, "cost": float("nan"), "poses": poses,
        "first_cov": None, "rejected": rejected,
    }  # fmt: skip


def run_gtsam(g: PoseGraphFile, queries: int, repeats: int) -> dict:
    import gtsam

    n = g.initial.shape[0]
    pairs = _pairs(n, queries + 1)
    D = 3 if g.dim == 2 else 6
    swap = np.zeros((6, 6))  # GTSAM's Pose3 tangent is (rotation, translation)
    swap[:3, 3:] = np.eye(3)
    swap[3:, :3] = np.eye(3)
    base = _maxrss_mb()

    def pose(M: np.ndarray):
        if g.dim == 2:
            return gtsam.Pose2(M[0, 2], M[1, 2], float(np.arctan2(M[1, 0], M[0, 0])))
        return gtsam.Pose3(M)

    best = None
    for _ in range(repeats):
        t0 = _cpu()
        graph = gtsam.NonlinearFactorGraph()
        init = gtsam.Values()
        for k in range(len(g.i)):
            W = g.sqrt_info[k] if g.dim == 2 else g.sqrt_info[k] @ swap
            noise = gtsam.noiseModel.Gaussian.SqrtInformation(W)
            cls = gtsam.BetweenFactorPose2 if g.dim == 2 else gtsam.BetweenFactorPose3
            graph.add(cls(int(g.i[k]), int(g.j[k]), pose(g.Z[k]), noise))
        for k in range(n):
            init.insert(k, pose(g.initial[k]))
        prior = gtsam.noiseModel.Isotropic.Sigma(D, 1e-6)
        pcls = gtsam.PriorFactorPose2 if g.dim == 2 else gtsam.PriorFactorPose3
        graph.add(pcls(0, pose(np.eye(g.dim + 1)), prior))
        params = gtsam.GaussNewtonParams()
        params.setRelativeErrorTol(1e-14)
        params.setAbsoluteErrorTol(1e-14)
        params.setMaxIterations(100)
        opt = gtsam.GaussNewtonOptimizer(graph, init, params)
        result = opt.optimize()
        t1 = _cpu()
        marginals = gtsam.Marginals(graph, result)
        keys = gtsam.KeyVector()
        keys.append(int(pairs[0, 0]))
        keys.append(int(pairs[0, 1]))
        first = marginals.jointMarginalCovariance(keys).fullMatrix()
        t2 = _cpu()
        if best is None or t2 - t0 < best[0] + best[1]:
            best = (t1 - t0, t2 - t1, result, marginals, first, opt.iterations(), graph)
    solve_s, first_s, result, marginals, first, iterations, result_graph = best
    t0 = _cpu()
    for a, b in pairs[1:]:
        keys = gtsam.KeyVector()
        keys.append(int(a))
        keys.append(int(b))
        marginals.jointMarginalCovariance(keys)
    query_s = (_cpu() - t0) / max(queries, 1)
    # in pose 0's frame (the gauge of ours: GTSAM's prior lets pose 0 move by ~1e-9)
    if g.dim == 2:
        x0 = result.atPose2(0)
        rel = [x0.between(result.atPose2(k)) for k in range(n)]
        poses = [[p.x(), p.y()] for p in rel]
    else:
        x0 = result.atPose3(0)
        poses = [list(x0.between(result.atPose3(k)).translation()) for k in range(n)]
        P = np.kron(np.eye(2), swap)  # back to (translation, rotation) per pose
        first = P @ first @ P.T
    return {
        "solve_s": solve_s, "first_s": first_s, "query_s": query_s, "iterations": iterations,
        "cost": float(result_graph.error(result)),
        "peak_mb": _maxrss_mb(), "base_mb": base, "poses": poses,
        "first_cov": np.asarray(first).tolist(),
    }  # fmt: skip


def run_online(spec: str) -> None:
    """The store used online: every edge through ``add_relation`` (default gate), then
    ``relation(x0, newest)``, which re-solves the batch problem whenever a loop closed (batch
    mode has no incremental update): per-edge times. The estimate after each query is the
    batch optimum of the edges accepted so far, by construction."""
    from orasis_uncertainty.mapping.sparse_store import SparseTransformStore
    from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

    g = load_graph(spec)
    mean = se2.SE2.from_matrix if g.dim == 2 else se3.SE3.from_matrix
    store = SparseTransformStore(g.dim)
    times = []
    newest = 0
    for k in range(len(g.i)):
        W = g.sqrt_info[k]
        rel = UncertainTransform(mean(g.Z[k]), np.linalg.inv(W.T @ W))
        t0 = time.perf_counter()
        store.add_relation(f"x{g.i[k]}", f"x{g.j[k]}", rel)
        newest = max(newest, int(g.i[k]), int(g.j[k]))
        store.relation("x0", f"x{newest}")
        times.append(time.perf_counter() - t0)
    t = np.array(times) * 1e3
    print(
        f"online {spec}: {len(t)} edges, per edge median {np.median(t):.2f} ms, "
        f"p99 {np.percentile(t, 99):.1f} ms, max {t.max():.0f} ms, total {t.sum() / 1e3:.1f} s"
    )


def _child(args: argparse.Namespace) -> None:
    g = load_graph(args.graph)
    if args.child == "store-gated":
        out = run_store(g, args.queries, args.repeats, gate=True)
    elif args.child == "store-bulk":
        out = run_store(g, args.queries, args.repeats, bulk=True)
    else:
        fn = {"ours": run_ours, "store": run_store, "gtsam": run_gtsam}[args.child]
        out = fn(g, args.queries, args.repeats)
    out["poses_n"] = int(g.initial.shape[0])
    out["edges"] = len(g.i)
    Path(args.out).write_text(json.dumps(out))


def _run_child(engine: str, graph: str, queries: int, repeats: int) -> dict:
    return run_child(__file__, ["--child", engine, "--graph", graph,
                                "--queries", str(queries), "--repeats", str(repeats)])  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--graphs", nargs="+", default=["manhattan", "sphere", "grid2d:10000"],
                    help="graphs to run: manhattan, sphere, grid2d:N, grid3d:N, a file path; "
                    "NAME@N takes the first N poses of a file")  # fmt: skip
    ap.add_argument("--queries", type=int, default=100, help="random pairs asked of each")
    ap.add_argument("--repeats", type=int, default=3, help="solves per child (best is kept)")
    ap.add_argument("--store", action="store_true",
                    help="also run the store itself (SparseTransformStore: add_relation of "
                    "every edge, ungated, gated, and by add_relations; then relation)")  # fmt: skip
    ap.add_argument("--online", nargs="*", default=None, metavar="GRAPH",
                    help="instead: feed these graphs edge by edge to the store, one "
                    "relation(x0, newest) after each edge (e.g. manhattan@1000)")  # fmt: skip
    ap.add_argument("--child", choices=["ours", "store", "store-gated", "store-bulk", "gtsam"],
                    help=argparse.SUPPRESS)  # fmt: skip
    ap.add_argument("--graph", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        _child(args)
        return 0
    if args.online is not None:
        for spec in args.online:
            run_online(spec)
        return 0
    rows = []
    store_rows = []
    for spec in args.graphs:
        ours = _run_child("ours", spec, args.queries, args.repeats)
        peer = _run_child("gtsam", spec, args.queries, args.repeats)
        dp = float(np.max(np.linalg.norm(np.subtract(ours["poses"], peer["poses"]), axis=1)))
        Co, Cg = np.array(ours["first_cov"]), np.array(peer["first_cov"])
        dc = float(np.abs(Co - Cg).max() / np.abs(Cg).max())
        rows.append((spec, ours, peer, dp, dc))
        if args.store:
            for kind in ("store", "store-gated", "store-bulk"):
                st = _run_child(kind, spec, args.queries, args.repeats)
                dps = float(np.max(np.linalg.norm(np.subtract(st["poses"], peer["poses"]), axis=1)))
                store_rows.append((spec, kind, st, peer, dps))
    print("Sparse back end (mapping.sparse_solver) vs GTSAM 4.3, same factors, same run")
    head = (f"{'graph':<16}{'poses':>6}{'edges':>7} | {'ours s':>7}{'gtsam s':>8}{'ratio':>6} | "
            f"{'ours MB':>8}{'gtsam MB':>9}{'ratio':>6}{'+ours':>7}{'+gtsam':>7} | "
            f"{'pose m':>8}{'cov rel':>8}{'dcost':>9} | "
            f"{'q ours ms':>9}{'q gtsam ms':>11}{'ratio':>6}")  # fmt: skip
    print(head)
    print("-" * len(head))
    for spec, o, p, dp, dc in rows:
        to, tp = o["solve_s"] + o["first_s"], p["solve_s"] + p["first_s"]
        print(
            f"{spec:<16}{o['poses_n']:>6}{o['edges']:>7} | {to:>7.3f}{tp:>8.3f}{to / tp:>6.2f} | "
            f"{o['peak_mb']:>8.0f}{p['peak_mb']:>9.0f}{o['peak_mb'] / p['peak_mb']:>6.2f}"
            f"{o['peak_mb'] - o['base_mb']:>7.0f}{p['peak_mb'] - p['base_mb']:>7.0f} | "
            f"{dp:>8.1e}{dc:>8.1e}{o['cost'] - p['cost']:>9.1e} | "
            f"{o['query_s'] * 1e3:>9.3f}{p['query_s'] * 1e3:>11.3f}"
            f"{o['query_s'] / p['query_s']:>6.2f}"
        )  # fmt: skip
    print(
        "ours s / gtsam s: batch solve + first joint marginal (GTSAM: Gauss-Newton + Marginals "
        "+ first jointMarginalCovariance); MB: peak RSS of each child, +: growth over its "
        "baseline after imports and reading the graph; pose m: largest position difference; "
        "cov rel: first pair's joint covariance, largest difference / largest entry; dcost: "
        "ours - GTSAM's 0.5 sum |W r|^2 at each optimum (GTSAM's default BetweenFactor Jacobian "
        "leaves out Jr^-1 of the Log, so its Gauss-Newton stops at a nearby point, not the "
        "stationary point of the cost: dcost < 0 means ours is lower); q: one "
        "random pair's joint marginal (ours: no cached columns)."
    )
    if store_rows:
        print()
        print("The store (SparseTransformStore) fed edge by edge, vs the same GTSAM run")
        head = (f"{'graph':<16}{'mode':<12} | {'add s':>7}{'first s':>8}{'total':>7}{'gtsam s':>8}"
                f"{'ratio':>6} | {'MB':>6}{'gtsam':>6}{'ratio':>6} | {'pose m':>8}"
                f"{'rejected':>9} | {'q ms':>7}{'q gtsam':>8}")  # fmt: skip
        print(head)
        print("-" * len(head))
        for spec, kind, st, p, dps in store_rows:
            to, tp = st["solve_s"] + st["first_s"], p["solve_s"] + p["first_s"]
            print(
                f"{spec:<16}{kind:<12} | {st['solve_s']:>7.3f}{st['first_s']:>8.3f}{to:>7.3f}"
                f"{tp:>8.3f}{to / tp:>6.2f} | {st['peak_mb']:>6.0f}{p['peak_mb']:>6.0f}"
                f"{st['peak_mb'] / p['peak_mb']:>6.2f} | {dps:>8.1e}{st['rejected']:>9d} | "
                f"{st['query_s'] * 1e3:>7.3f}{p['query_s'] * 1e3:>8.3f}"
            )  # fmt: skip
        print(
            "add s: every edge through add_relation (store: gate=False, the same factors as "
            "GTSAM; store-gated: the default gate 0.997; store-bulk: one add_relations of "
            "every edge, gate=False); first s: the first relation (the batch solve); pose m: "
            "against GTSAM; q: relation(a, b) of a random pair; times are CPU seconds."
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The sparse store online (incremental mode) against GTSAM 4.3's ISAM2, edge by edge.

Each graph's edges are fed in file order, one at a time, each followed by the query of the
newest pose relative to pose 0, in three child processes (so that each one's memory is its
own):

- ours: ``SparseTransformStore(auto_solve=False)`` (incremental mode): ``add_relation(a, b)``
  (``gate=False``: the same factors as the peer), then ``relation("x0", newest)`` (mean and
  covariance);
- ISAM2: ``ISAM2.update`` with the one new factor (and the new pose's initial value, chained
  from the current estimate of the known one; a prior of sigma 1e-6 on pose 0 as the gauge),
  then ``calculateEstimatePose2/3(newest)`` and ``jointMarginalCovariance([0, newest])``; default
  parameters (relinearize threshold 0.1, relinearize skip 10) unless ``--isam2-skip`` says;
- the batch optimum: ``SparseGraph`` Gauss-Newton to a 1e-9 step over all edges.

The table gives the per-edge time (add + query: median, 99th percentile, maximum, total), the
peak resident memory of each child, and the largest distance of a final pose (after the last
edge, no extra solve) from the batch optimum, with the ratios ours / ISAM2. Graphs as
``bench_store_scale.py`` (``manhattan``, ``sphere``, ``grid2d:N``, ``grid3d:N``, a path;
``NAME@N`` = the first N poses).

``--beacons N`` instead: a robot mowing a field of N position-only beacons
(``beacon_scene``), per observation of a known beacon (answer included), ours (incremental
mode, every pose kept) and ISAM2 (``BearingRangeFactor2D`` of the same observations).

Run (after ``scripts/bench-setup``): ``OPENBLAS_NUM_THREADS=1 python bench/bench_store_online.py
[--graphs manhattan sphere grid2d:10000]`` or ``... --beacons 2000``.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import run_child  # noqa: E402
from bench_store_scale import load_graph  # noqa: E402

from orasis_uncertainty.datasets.isam import PoseGraphFile  # noqa: E402
from orasis_uncertainty.geometry import se2, se3  # noqa: E402


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _summary(times: list[float], cpu: list[float]) -> dict:
    """Wall-clock figures of the per-step times (s), and the median CPU time of the process
    per step (what the machine's load does not inflate)."""
    t = np.array(times) * 1e3
    return {
        "median_ms": float(np.median(t)), "p90_ms": float(np.percentile(t, 90)),
        "p99_ms": float(np.percentile(t, 99)),
        "max_ms": float(t.max()), "total_s": float(t.sum() / 1e3),
        "cpu_median_ms": float(np.median(np.array(cpu) * 1e3)),
    }  # fmt: skip


def run_ours(g: PoseGraphFile, args: argparse.Namespace) -> dict:
    from orasis_uncertainty.mapping.sparse_store import SparseTransformStore
    from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

    mean = se2.SE2.from_matrix if g.dim == 2 else se3.SE3.from_matrix
    rels = []
    for k in range(len(g.i)):
        W = g.sqrt_info[k]
        rels.append(UncertainTransform(mean(g.Z[k]), np.linalg.inv(W.T @ W)))
    base = _maxrss_mb()
    store = SparseTransformStore(
        g.dim, auto_solve=False, relinearize_every=args.relinearize_every,
        relinearize_threshold=args.relinearize_threshold,
    )  # fmt: skip
    times, cpu, newest = [], [], 0
    for k, rel in enumerate(rels):
        a, b = int(g.i[k]), int(g.j[k])
        t0, c0 = time.perf_counter(), time.process_time()
        store.add_relation(f"x{a}", f"x{b}", rel, gate=False)
        newest = max(newest, a, b)
        store.relation("x0", f"x{newest}")
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    poses = store.mean_poses("x0")
    n = g.initial.shape[0]
    final = [poses[f"x{k}"][: g.dim, g.dim].tolist() for k in range(n)]
    return {**_summary(times, cpu), "peak_mb": _maxrss_mb(), "base_mb": base, "poses": final}


def run_isam2(g: PoseGraphFile, args: argparse.Namespace) -> dict:
    import gtsam

    D = 3 if g.dim == 2 else 6
    swap = np.zeros((6, 6))  # GTSAM's Pose3 tangent is (rotation, translation)
    swap[:3, 3:] = np.eye(3)
    swap[3:, :3] = np.eye(3)

    def pose(M: np.ndarray):
        if g.dim == 2:
            return gtsam.Pose2(M[0, 2], M[1, 2], float(np.arctan2(M[1, 0], M[0, 0])))
        return gtsam.Pose3(M)

    between = gtsam.BetweenFactorPose2 if g.dim == 2 else gtsam.BetweenFactorPose3
    at = "atPose2" if g.dim == 2 else "atPose3"
    factors = []
    for k in range(len(g.i)):
        W = g.sqrt_info[k] if g.dim == 2 else g.sqrt_info[k] @ swap
        noise = gtsam.noiseModel.Gaussian.SqrtInformation(W)
        factors.append(between(int(g.i[k]), int(g.j[k]), pose(g.Z[k]), noise))
    base = _maxrss_mb()
    params = gtsam.ISAM2Params()
    if args.isam2_skip is not None:
        params.relinearizeSkip = args.isam2_skip
    isam = gtsam.ISAM2(params)
    estimate = getattr(isam, "calculateEstimatePose2" if g.dim == 2 else "calculateEstimatePose3")
    known: set[int] = set()
    times, cpu, newest = [], [], 0
    for k, f in enumerate(factors):
        a, b = int(g.i[k]), int(g.j[k])
        t0, c0 = time.perf_counter(), time.process_time()
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if not known:
            prior = gtsam.noiseModel.Isotropic.Sigma(D, 1e-6)
            pcls = gtsam.PriorFactorPose2 if g.dim == 2 else gtsam.PriorFactorPose3
            graph.add(pcls(a, pose(np.eye(g.dim + 1)), prior))
            values.insert(a, pose(np.eye(g.dim + 1)))
            values.insert(b, pose(g.Z[k]))
            known.update((a, b))
        elif b not in known:  # chained from the current estimate of the known pose
            values.insert(b, pose(estimate(a).matrix() @ g.Z[k]))
            known.add(b)
        elif a not in known:
            values.insert(a, pose(estimate(b).matrix() @ np.linalg.inv(g.Z[k])))
            known.add(a)
        graph.add(f)
        isam.update(graph, values)
        newest = max(newest, a, b)
        estimate(newest)
        keys = gtsam.KeyVector()
        keys.append(0)
        keys.append(newest)
        isam.jointMarginalCovariance(keys)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    result = isam.calculateEstimate()
    n = g.initial.shape[0]
    x0 = getattr(result, at)(0)
    final = []
    for k in range(n):
        rel = x0.between(getattr(result, at)(k))
        final.append([rel.x(), rel.y()] if g.dim == 2 else list(rel.translation()))
    return {**_summary(times, cpu), "peak_mb": _maxrss_mb(), "base_mb": base, "poses": final}


def run_batch(g: PoseGraphFile, args: argparse.Namespace) -> dict:
    from orasis_uncertainty.mapping.factors import FactorBlock
    from orasis_uncertainty.mapping.sparse_solver import SparseGraph

    n = g.initial.shape[0]
    blk = FactorBlock("between", g.i, g.j, g.Z, g.sqrt_info)
    graph = SparseGraph(g.initial, np.zeros(n, bool), [blk], anchor=0)
    graph.solve(tolerance=1e-9)
    Tinv = np.linalg.inv(graph.T[0])
    return {"poses": [(Tinv @ T)[: g.dim, g.dim].tolist() for T in graph.T]}


def beacon_scene(beacons: int, revisit: int, seed: int = 0):
    """A robot (SE(2)) mowing rows through a field of ``beacons`` position-only beacons (a
    square grid, 2 m apart; rows 2 m apart, steps of 1 m, odometry sigma 0.02 m / 0.005 rad),
    observing every beacon within 1.5 m (position in the robot's frame, sigma 0.05 m); then
    ``revisit`` more steps along the first row, whose observations are all of known beacons.
    Returns (events, timed_from): events ``("odo", k, Z)`` / ``("obs", k, j, p)``."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(beacons)))
    marks = np.array([(2.0 * (j % side), 2.0 * (j // side)) for j in range(beacons)])
    path = []
    for row in range(side):
        xs = np.arange(0.0, 2.0 * side - 1.0)
        for x in xs if row % 2 == 0 else xs[::-1]:
            path.append((x, 2.0 * row + 1.0, 0.0 if row % 2 == 0 else np.pi))
    path += [(x, 1.0, 0.0) for x in np.arange(0.0, float(revisit)) % (2.0 * side - 1.0)]
    events, timed_from = [], None
    prev = None
    for k, (x, y, th) in enumerate(path):
        T = se2.SE2(x, y, th).matrix()
        if k == len(path) - revisit:
            timed_from = len(events)
        if prev is not None:
            xi = rng.normal(size=3) * [0.02, 0.02, 0.005]
            events.append(("odo", k, np.linalg.inv(prev) @ T @ se2.SE2.exp(xi).matrix()))
        near = np.flatnonzero(np.linalg.norm(marks - [x, y], axis=1) < 1.5)
        for j in near:
            p = T[:2, :2].T @ (marks[j] - [x, y]) + rng.normal(size=2) * 0.05
            events.append(("obs", k, int(j), p))
        prev = T
    return events, timed_from


def run_beacons_ours(args: argparse.Namespace) -> dict:
    from orasis_uncertainty.mapping.sparse_store import SparseTransformStore
    from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

    events, timed_from = beacon_scene(args.beacons, args.revisit)
    C = np.diag([0.02**2, 0.02**2, 0.005**2])
    info = np.zeros((3, 3))
    info[:2, :2] = np.eye(2) / 0.05**2
    store = SparseTransformStore(2, auto_solve=False)
    times, cpu = [], []
    for n, ev in enumerate(events):
        t0, c0 = time.perf_counter(), time.process_time()
        if ev[0] == "odo":
            store.add_relation(
                f"x{ev[1] - 1}", f"x{ev[1]}", UncertainTransform(se2.SE2.from_matrix(ev[2]), C)
            )
        else:
            M = np.eye(3)
            M[:2, 2] = ev[3]
            rel = UncertainTransform.from_information(se2.SE2.from_matrix(M), info)
            store.add_relation(f"x{ev[1]}", f"b{ev[2]}", rel, gate=False)
            store.relation(f"x{ev[1]}", f"b{ev[2]}")
            if n >= timed_from:
                times.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
    return {**_summary(times, cpu), "peak_mb": _maxrss_mb(), "observations": len(times)}


def run_beacons_isam2(args: argparse.Namespace) -> dict:
    import gtsam

    events, timed_from = beacon_scene(args.beacons, args.revisit)
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    odo = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.02, 0.02, 0.005]))
    X = lambda k: gtsam.symbol("x", k)  # noqa: E731
    L = lambda j: gtsam.symbol("l", j)  # noqa: E731
    seen: set[int] = set()
    times, cpu = [], []
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(
        gtsam.PriorFactorPose2(X(0), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6))
    )
    values.insert(X(0), gtsam.Pose2())
    isam.update(graph, values)
    for n, ev in enumerate(events):
        t0, c0 = time.perf_counter(), time.process_time()
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if ev[0] == "odo":
            Z = ev[2]
            pz = gtsam.Pose2(Z[0, 2], Z[1, 2], float(np.arctan2(Z[1, 0], Z[0, 0])))
            graph.add(gtsam.BetweenFactorPose2(X(ev[1] - 1), X(ev[1]), pz, odo))
            values.insert(X(ev[1]), isam.calculateEstimatePose2(X(ev[1] - 1)).compose(pz))
            isam.update(graph, values)
            continue
        k, j, p = ev[1], ev[2], ev[3]
        r = float(np.linalg.norm(p))
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05 / r, 0.05]))
        graph.add(
            gtsam.BearingRangeFactor2D(
                X(k), L(j), gtsam.Rot2(float(np.arctan2(p[1], p[0]))), r, noise
            )
        )
        if j not in seen:
            values.insert(L(j), isam.calculateEstimatePose2(X(k)).transformFrom(p))
            seen.add(j)
        isam.update(graph, values)
        isam.calculateEstimatePoint2(L(j))
        keys = gtsam.KeyVector()
        keys.append(X(k))
        keys.append(L(j))
        isam.jointMarginalCovariance(keys)
        if n >= timed_from:
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    return {**_summary(times, cpu), "peak_mb": _maxrss_mb(), "observations": len(times)}


def _child(args: argparse.Namespace) -> None:
    if args.child.startswith("beacons"):
        fn = run_beacons_ours if args.child == "beacons-ours" else run_beacons_isam2
        Path(args.out).write_text(json.dumps(fn(args)))
        return
    g = load_graph(args.graph)
    fn = {"ours": run_ours, "isam2": run_isam2, "batch": run_batch}[args.child]
    out = fn(g, args)
    out["poses_n"], out["edges"] = int(g.initial.shape[0]), len(g.i)
    Path(args.out).write_text(json.dumps(out))


def _run_child(engine: str, args: argparse.Namespace, graph: str) -> dict:
    extra = ["--child", engine, "--graph", graph,
             "--relinearize-every", str(args.relinearize_every),
             "--relinearize-threshold", str(args.relinearize_threshold),
             "--beacons", str(args.beacons), "--revisit", str(args.revisit)]  # fmt: skip
    if args.isam2_skip is not None:
        extra += ["--isam2-skip", str(args.isam2_skip)]
    return run_child(__file__, extra)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--graphs", nargs="+", default=["manhattan", "sphere", "grid2d:10000"],
                    help="graphs: manhattan, sphere, grid2d:N, grid3d:N, a file path; NAME@N "
                    "takes the first N poses")  # fmt: skip
    ap.add_argument("--relinearize-every", type=int, default=64,
                    help="ours: loop closures folded in before a refactorization")  # fmt: skip
    ap.add_argument("--relinearize-threshold", type=float, default=0.1,
                    help="ours: rotation move (rad) of a frame a loop closure touches beyond "
                    "which the map is relinearized")  # fmt: skip
    ap.add_argument(
        "--isam2-skip",
        type=int,
        default=None,
        help="ISAM2's relinearizeSkip (default: GTSAM's, 10)",
    )
    ap.add_argument("--beacons", type=int, default=0,
                    help="instead: a field of this many position-only beacons (beacon_scene); "
                    "per observation of a known beacon (add_relation + relation(pose, "
                    "beacon)), ours and ISAM2")  # fmt: skip
    ap.add_argument("--revisit", type=int, default=100,
                    help="--beacons: steps of the timed revisit")  # fmt: skip
    ap.add_argument("--child", choices=["ours", "isam2", "batch", "beacons-ours",
                    "beacons-isam2"], help=argparse.SUPPRESS)  # fmt: skip
    ap.add_argument("--graph", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        _child(args)
        return 0
    if args.beacons:
        print(f"{args.beacons} position-only beacons: per observation of a known beacon, "
              "answer included (ours: add_relation + relation(pose, beacon); ISAM2: update + "
              "calculateEstimatePoint2 + jointMarginalCovariance)")  # fmt: skip
        got = {}
        for engine in ("beacons-ours", "beacons-isam2"):
            r = got[engine] = _run_child(engine, args, "")
            print(f"{engine[8:]:<6} {r['observations']} observations: median "
                  f"{r['median_ms']:.2f} ms (CPU {r['cpu_median_ms']:.2f} ms), p90 "
                  f"{r['p90_ms']:.2f} ms, p99 "
                  f"{r['p99_ms']:.1f} ms, max {r['max_ms']:.0f} ms, peak {r['peak_mb']:.0f} MB",
                  flush=True)  # fmt: skip
        o, p = got["beacons-ours"], got["beacons-isam2"]
        print(f"ratio  median {o['median_ms'] / p['median_ms']:.2f} (CPU "
              f"{o['cpu_median_ms'] / p['cpu_median_ms']:.2f}), p90 "
              f"{o['p90_ms'] / p['p90_ms']:.2f}, p99 "
              f"{o['p99_ms'] / p['p99_ms']:.2f}, max {o['max_ms'] / p['max_ms']:.2f}, peak "
              f"{o['peak_mb'] / p['peak_mb']:.2f}")  # fmt: skip
        return 0
    print("The sparse store online (incremental mode) vs GTSAM 4.3 ISAM2, same edges, same run")
    head = (f"{'graph':<16}{'poses':>6}{'edges':>7} | {'engine':<6}{'median ms':>10}{'CPU ms':>8}"
            f"{'p99 ms':>8}{'max ms':>8}{'total s':>8}{'MB':>6} | {'final m':>8}")  # fmt: skip
    print(head)
    print("-" * len(head))
    for spec in args.graphs:
        batch = _run_child("batch", args, spec)
        rows = {}
        for engine in ("ours", "isam2"):  # each row as soon as its child is done
            r = rows[engine] = _run_child(engine, args, spec)
            dist = float(np.max(np.linalg.norm(np.subtract(r["poses"], batch["poses"]), axis=1)))
            print(
                f"{spec:<16}{r['poses_n']:>6}{r['edges']:>7} | {engine:<6}{r['median_ms']:>10.2f}"
                f"{r['cpu_median_ms']:>8.2f}{r['p99_ms']:>8.1f}{r['max_ms']:>8.0f}{r['total_s']:>8.1f}{r['peak_mb']:>6.0f}"
                f" | {dist:>8.1e}", flush=True,
            )  # fmt: skip
        o, p = rows["ours"], rows["isam2"]
        print(
            f"{'':<16}{'':>6}{'':>7} | {'ratio':<6}{o['median_ms'] / p['median_ms']:>10.2f}"
            f"{o['cpu_median_ms'] / p['cpu_median_ms']:>8.2f}{o['p99_ms'] / p['p99_ms']:>8.2f}"
            f"{o['max_ms'] / p['max_ms']:>8.2f}"
            f"{o['total_s'] / p['total_s']:>8.2f}{o['peak_mb'] / p['peak_mb']:>6.2f} |"
        )  # fmt: skip
    print(
        "per edge: add_relation + relation(x0, newest) (ISAM2: update + "
        "calculateEstimatePose(newest) + jointMarginalCovariance); CPU ms: median CPU time of "
        "the process per edge (what the machine's load does not inflate); MB: peak RSS of each "
        "child; "
        "final m: largest distance of a final pose from the batch optimum (no solve after the "
        "last edge); ratio: ours / ISAM2."
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark of the relative-transform store.

Prints:
1. relation(a, b) query time in a store of 1,000 frames and 3,000 relations (2D, after the
   batch solve), goal <= 1 ms;
2. odometry update time (``advance``) with 100 beacons tracked, goal <= 2 ms, and a table of
   how advance / a beacon observation / a beacon query scale with the number of beacons
   (10, 30, 100, 300), in 2D and 3D;
3. the same pose graph solved by GTSAM (if ``import gtsam`` works; install with
   ``.venv/bin/pip install gtsam==4.3.0``): the largest difference of relation answers
   (mean and covariance, GTSAM's Pose3 tangent reordered to translation first) and the
   time ratio of the two batch solves.

4. the per-observation cost of the node's filter path with 50 beacons (add_relation of a
   known beacon + relation(base, beacon)), and the cost of the sliding window
   (``window=10``: advance with a keyframe, re-solve each keyframe or every 10), alone
   with ``--observation``.
5. a base standing still: 5,000 observations without motion, then 10 keyframes, with the
   repeated observations fused (now) and kept as separate factors (before): observation
   time, keyframe re-solve time, window size, memory held per observation; alone with
   ``--idle``.
6. (``--long-window``) windows of 10 / 100 / 200 keyframes with 15 beacons, re-solved at each
   keyframe to convergence or by one capped Gauss-Newton step (``window_resolve_iterations=1``).

Run: ``PYTHONPATH=. .venv/bin/python bench/bench_store.py [--frames 1000] [--quick]
[--observation] [--idle] [--long-window]``
Timings are wall-clock on a shared machine; the ratios in one run are what to compare.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from orasis_uncertainty.geometry import se2, se3
from orasis_uncertainty.mapping.pose_graph import Group
from orasis_uncertainty.mapping.store import TransformStore
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

try:  # optional peer
    import gtsam
except ImportError:  # pragma: no cover - depends on the benchmark setup
    gtsam = None


def _ut(dim: int, T: np.ndarray, cov: np.ndarray) -> UncertainTransform:
    mean = se2.SE2.from_matrix(T) if dim == 2 else se3.SE3.from_matrix(T)
    return UncertainTransform(mean, cov)


def _noise_cov(dim: int) -> np.ndarray:
    if dim == 2:
        return np.diag([0.05**2, 0.05**2, 0.02**2])
    return np.diag([0.05**2] * 3 + [0.02**2] * 3)


def random_graph(dim: int, n_frames: int, n_relations: int, seed: int = 1):
    """A trajectory (odometry chain) plus loop closures to frames within 3 m, with exact
    ground truth and noisy measurements Z = D_true Exp(-nu), nu ~ N(0, C)."""
    g = Group(dim)
    rng = np.random.default_rng(seed)
    D = g.dof
    C = _noise_cov(dim)
    Lc = np.linalg.cholesky(C)
    truth = [np.eye(g.n)]
    for _ in range(n_frames - 1):
        step = np.zeros(D)
        step[0] = 0.5
        step[dim:] = rng.normal(0, 0.3, g.rot_dof)
        step[1:dim] = rng.normal(0, 0.1, dim - 1)
        truth.append(truth[-1] @ g.exp(step))
    truth = np.array(truth)
    edges = [(i, i + 1) for i in range(n_frames - 1)]
    pos = truth[:, :dim, dim]
    seen = set(edges)
    tries = 0
    while len(edges) < n_relations and tries < 100 * n_relations:
        tries += 1
        b = int(rng.integers(1, n_frames))
        a = int(rng.integers(0, b))
        if (a, b) in seen or np.linalg.norm(pos[a] - pos[b]) > 3.0:
            continue
        seen.add((a, b))
        edges.append((a, b))
    meas = []
    for a, b in edges:
        nu = Lc @ rng.normal(size=D)
        meas.append(g.inv(truth[a]) @ truth[b] @ g.exp(-nu))
    return truth, edges, meas, C


def build_store(dim, edges, meas, C, auto_solve=True) -> TransformStore:
    store = TransformStore(dim, auto_solve=auto_solve)
    for (a, b), Z in zip(edges, meas, strict=True):
        store.add_relation(f"x{a}", f"x{b}", _ut(dim, Z, C), gate=False)
    return store


def bench_queries(dim: int, n_frames: int, n_relations: int) -> TransformStore:
    truth, edges, meas, C = random_graph(dim, n_frames, n_relations)
    t0 = time.perf_counter()
    store = build_store(dim, edges, meas, C)
    t_build = time.perf_counter() - t0
    t0 = time.perf_counter()
    (rep,) = store.solve()
    t_solve = time.perf_counter() - t0
    rng = np.random.default_rng(7)
    pairs = rng.integers(0, n_frames, size=(2000, 2))
    pairs = [(f"x{a}", f"x{b}") for a, b in pairs if a != b]
    t0 = time.perf_counter()
    for a, b in pairs:
        store.relation(a, b)
    t_q = (time.perf_counter() - t0) / len(pairs)
    print(
        f"SE({dim}) store: {n_frames} frames, {len(edges)} relations: adding them "
        f"{t_build:.2f} s (batch mode: loop closures deferred), batch solve {t_solve:.2f} s "
        f"({rep.iterations} GN iterations, converged {rep.converged}), relation(a, b) "
        f"{t_q * 1e3:.3f} ms per query (goal <= 1 ms)"
    )
    return store, truth, edges, meas, C


def robot_store(dim: int, n_beacons: int, seed: int = 3):
    """odom (anchor) -> base_link, beacons observed once each (2D: position-only)."""
    g = Group(dim)
    rng = np.random.default_rng(seed)
    store = TransformStore(dim, auto_solve=False)
    D = g.dof
    Codo = np.diag([0.01**2] * dim + [0.005**2] * g.rot_dof)
    store.add_relation("odom", "base_link", _ut(dim, np.eye(g.n), Codo))
    for i in range(n_beacons):
        store.add_relation("base_link", f"b{i}", beacon_obs(dim, rng))
    motion = np.zeros(D)
    motion[0] = 0.01
    motion[dim] = 0.002
    return store, _ut(dim, g.exp(motion), Codo), rng


def beacon_obs(dim: int, rng) -> UncertainTransform:
    g = Group(dim)
    T = np.eye(g.n)
    T[:dim, dim] = rng.uniform(-5, 5, dim)
    info = np.zeros((g.dof, g.dof))
    info[:dim, :dim] = np.eye(dim) / 0.1**2
    mean = se2.SE2.from_matrix(T) if dim == 2 else se3.SE3.from_matrix(T)
    return UncertainTransform.from_information(mean, info)


def bench_robot(dim: int, n_beacons: int, reps: int = 300) -> tuple[float, float, float]:
    store, motion, _rng = robot_store(dim, n_beacons)
    for _ in range(20):  # warm-up
        store.advance("base_link", motion)
    t0 = time.perf_counter()
    for _ in range(reps):
        store.advance("base_link", motion)
    t_adv = (time.perf_counter() - t0) / reps
    # re-observations of beacons (EKF update, gated): consistent with the map by construction
    obs = []
    for i in range(reps):
        b = f"b{i % n_beacons}"
        rel = store.relation("base_link", b)
        T = rel.mean.matrix()
        info = np.zeros((Group(dim).dof,) * 2)
        info[:dim, :dim] = np.eye(dim) / 0.1**2
        mean = se2.SE2.from_matrix(T) if dim == 2 else se3.SE3.from_matrix(T)
        obs.append((b, UncertainTransform.from_information(mean, info)))
    t0 = time.perf_counter()
    for b, o in obs:
        store.add_relation("base_link", b, o)
    t_obs = (time.perf_counter() - t0) / reps
    t0 = time.perf_counter()
    for i in range(reps):
        store.relation("base_link", f"b{i % n_beacons}")
    t_q = (time.perf_counter() - t0) / reps
    return t_adv, t_obs, t_q


def bench_observation(
    dim: int, n_beacons: int, full_pose: bool, reps: int = 200, blocks: int = 7
) -> tuple[float, float]:
    """Per-observation cost of the node's filter path (auto_solve=False): one gated
    add_relation(base_link, beacon) of a known beacon, then relation(base_link, beacon).

    The observations are the current estimate perturbed by the observation noise (so the
    iterated EKF iterates as on real data); position-only (information zero on rotation)
    or full pose. Returns the (add_relation, relation) times in ms: the fastest of
    ``blocks`` blocks of ``reps`` calls (the least disturbed by other load).
    """
    g = Group(dim)
    rng = np.random.default_rng(11)
    sig_t, sig_r = 0.1, 0.05
    cov = np.diag([sig_t**2] * dim + [sig_r**2] * g.rot_dof)
    if full_pose:  # beacons with an orientation: full relations
        store = TransformStore(dim, auto_solve=False)
        store.add_relation("odom", "base_link", _ut(dim, np.eye(g.n), cov * 0.01))
        for i in range(n_beacons):
            store.add_relation("base_link", f"f{i}", _ut(dim, g.exp(rng.normal(0, 2, g.dof)), cov))
        motion = np.zeros(g.dof)
        motion[0] = 0.01
        motion = _ut(dim, g.exp(motion), cov * 0.01)
    else:
        store, motion, _ = robot_store(dim, n_beacons)
    for _ in range(20):
        store.advance("base_link", motion)
    name = "f" if full_pose else "b"
    info = np.zeros((g.dof, g.dof))
    info[:dim, :dim] = np.eye(dim) / sig_t**2
    t_add, t_rel = [], []
    for _ in range(blocks):
        obs = []
        for i in range(reps):
            b = f"{name}{i % n_beacons}"
            T = store.relation("base_link", b).mean.matrix()
            noise = np.zeros(g.dof)
            noise[:dim] = rng.normal(0, sig_t, dim)
            if full_pose:
                noise[dim:] = rng.normal(0, sig_r, g.rot_dof)
                obs.append((b, _ut(dim, T @ g.exp(noise), cov)))
            else:
                T[:dim, dim] += noise[:dim]
                mean = se2.SE2.from_matrix(T) if dim == 2 else se3.SE3.from_matrix(T)
                obs.append((b, UncertainTransform.from_information(mean, info)))
        ta = tq = 0.0
        for b, o in obs:
            t0 = time.perf_counter()
            store.add_relation("base_link", b, o)
            t1 = time.perf_counter()
            store.relation("base_link", b)
            tq += time.perf_counter() - t1
            ta += t1 - t0
        t_add.append(ta / reps)
        t_rel.append(tq / reps)
    return min(t_add), min(t_rel)


def print_observation_table(n_beacons: int = 50) -> None:
    print(
        f"Per-observation filter path (auto_solve=False), {n_beacons} beacons tracked: ms per "
        "call, fastest of 7 blocks of 200"
    )
    print(
        "| dim | observation | add_relation (gated iterated EKF) | relation(base, beacon) | sum |"
    )
    print("|---|---|---|---|---|")
    for dim in (2, 3):
        for full in (False, True):
            ta, tq = bench_observation(dim, n_beacons, full)
            kind = "full pose" if full else "position-only"
            print(f"| {dim}D | {kind} | {ta * 1e3:.3f} | {tq * 1e3:.3f} | {(ta + tq) * 1e3:.3f} |")


def bench_window(
    n_beacons: int,
    window: int,
    resolve_every: int,
    steps: int = 60,
    window_resolve_iterations: int | None = None,
):
    """Sliding-window filter (2D): per step one advance of the base (a keyframe, since the
    base observed something) and 3 position-only observations. Returns (median, mean, max)
    of the advance times and the median observation time, in ms."""
    rng = np.random.default_rng(1)
    store = TransformStore(
        2,
        auto_solve=False,
        window=window,
        resolve_every=resolve_every,
        window_resolve_iterations=window_resolve_iterations,
    )
    C = np.diag([1e-4, 1e-4, 2.5e-5])
    store.add_relation("odom", "base_link", _ut(2, np.eye(3), C))
    for i in range(n_beacons):
        store.add_relation("base_link", f"b{i}", beacon_obs(2, rng))
    info = np.zeros((3, 3))
    info[:2, :2] = np.eye(2) / 0.01
    motion = _ut(2, Group(2).exp(np.array([0.01, 0.0, 0.002])), C)
    t_adv, t_obs = [], []
    for k in range(steps):
        t0 = time.perf_counter()
        store.advance("base_link", motion)
        t_adv.append(time.perf_counter() - t0)
        for j in range(3):
            b = f"b{(3 * k + j) % n_beacons}"
            m = store.relation("base_link", b).mean
            e = rng.normal(0, 0.1, 2)
            obs = UncertainTransform.from_information(se2.SE2(m.x + e[0], m.y + e[1], 0.0), info)
            t0 = time.perf_counter()
            store.add_relation("base_link", b, obs)
            t_obs.append(time.perf_counter() - t0)
    a = np.array(t_adv) * 1e3
    return float(np.median(a)), float(a.mean()), float(a.max()), float(np.median(t_obs)) * 1e3


def print_window_table() -> None:
    print("Sliding window (2D, window=10): each advance keeps a keyframe; times in ms")
    print("| beacons | resolve_every | advance median | advance mean | advance max "
          "| observation median |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for nb in (10, 50, 100):
        for every in (1, 10):
            med, mean, mx, obs = bench_window(nb, 10, every)
            print(f"| {nb} | {every} | {med:.2f} | {mean:.2f} | {mx:.1f} | {obs:.2f} |")


def print_long_window_table(n_beacons: int = 15, steps: int = 220) -> None:
    """Long windows (MRCLAM-like: 15 beacons, a keyframe per step, 3 observations each),
    re-solved at every keyframe to convergence or by one capped Gauss-Newton step
    (``window_resolve_iterations=1``); the mean includes the window's closing solve(s). The
    observation column is one gated EKF update (O(state^2): it grows with the window)."""
    print(
        f"Long sliding windows (2D, {n_beacons} beacons, {steps} keyframes, re-solve every "
        "keyframe): advance times in ms"
    )
    print(
        "| window | window_resolve_iterations | advance median | advance mean | advance max "
        "| observation median |"
    )
    print("|---|---|---|---|---|---|")
    for window in (10, 100, 200):
        for iters in (None, 1):
            med, mean, mx, obs = bench_window(n_beacons, window, 1, steps, iters)
            it = iters or "to convergence"
            print(f"| {window} | {it} | {med:.2f} | {mean:.2f} | {mx:.1f} | {obs:.3f} |")


def bench_idle(full: bool, fuse: bool, n_beacons: int = 10, idle: int = 5000, keyframes: int = 10):
    """A base that does not move (2D, window=10) sees ``n_beacons`` beacons round robin
    ``idle`` times (seeded noisy observations, as a robot standing still), then moves
    ``keyframes`` times with one observation of every beacon after each advance. ``fuse``
    False keeps every observation as its own factor (the store's private switch: the
    behaviour before the window fused repeated observations). Returns (observation median
    [ms] during the idle phase, keyframe advance median and max [ms], window factors after
    the idle phase and after the keyframes, kB allocated during the idle phase and still held
    at its end (tracemalloc, a second identical run))."""
    import tracemalloc

    def run(trace: bool):
        rng = np.random.default_rng(5)
        store = TransformStore(2, auto_solve=False, window=10)
        store._combine_repeated = fuse
        C = np.diag([1e-4, 1e-4, 2.5e-5])
        store.add_relation("odom", "base_link", _ut(2, np.eye(3), C))
        cov = np.diag([0.04, 0.03, 0.01])
        info = np.zeros((3, 3))
        info[:2, :2] = np.eye(2) / 0.01
        truth = rng.uniform(-5, 5, size=(n_beacons, 3))

        def observe(i):
            e = rng.normal(0, 0.1, 3)
            if full:
                obs = _ut(2, se2.to_matrix(truth[i] + e), cov)
            else:
                m = se2.SE2(truth[i, 0] + e[0], truth[i, 1] + e[1], 0.0)
                obs = UncertainTransform.from_information(m, info)
            t0 = time.perf_counter()
            store.add_relation("base_link", f"b{i}", obs, gate=False)
            return time.perf_counter() - t0

        for i in range(n_beacons):
            observe(i)
        if trace:
            tracemalloc.start()
            m0 = tracemalloc.get_traced_memory()[0]
        t_obs = []
        for k in range(idle):
            t = observe(k % n_beacons)
            if not trace:  # (the list's own memory is not the store's)
                t_obs.append(t)
        held = 0.0
        if trace:
            held = (tracemalloc.get_traced_memory()[0] - m0) / 1e3
            tracemalloc.stop()
        comp = store._node_comp[store._names["base_link"]]
        n_f = len(comp.factors)
        motion = _ut(2, Group(2).exp(np.array([0.05, 0.0, 0.01])), C)
        t_kf = []
        for _ in range(keyframes):
            t0 = time.perf_counter()
            store.advance("base_link", motion)
            t_kf.append(time.perf_counter() - t0)
            for i in range(n_beacons):
                observe(i)
        return t_obs, t_kf, (n_f, len(store._node_comp[store._names["base_link"]].factors)), held

    t_obs, t_kf, n_f, _ = run(False)
    held = run(True)[3]
    kf = np.array(t_kf) * 1e3
    return float(np.median(t_obs)) * 1e3, float(np.median(kf)), float(kf.max()), n_f, held


def print_idle_table(idle: int = 5000) -> None:
    print(
        f"Base standing still (2D, window=10, 10 beacons): {idle} observations without "
        "motion, then 10 keyframes; 'separate' = every observation its own factor (before), "
        "'fused' = repeated observations of a (pose, beacon) pair fused (now)"
    )
    print(
        "| observation | factors | idle observation median [ms] | keyframe median / max [ms] "
        "| window factors after idle / after the keyframes | memory held after idle [kB] |"
    )
    print("|---|---|---|---|---|---|")
    for full in (False, True):
        for fuse in (False, True):
            obs, med, mx, n_f, held = bench_idle(full, fuse, idle=idle)
            kind = "full pose" if full else "position-only"
            what = "fused" if fuse else "separate"
            print(
                f"| {kind} | {what} | {obs:.3f} | {med:.1f} / {mx:.1f} | {n_f[0]} / {n_f[1]} "
                f"| {held:.0f} |"
            )


def gtsam_compare(dim, store, truth, edges, meas, C, n_pairs=200):
    if gtsam is None:
        print("GTSAM not importable: skipped (install with .venv/bin/pip install gtsam==4.3.0)")
        return
    g = Group(dim)
    D = g.dof
    if dim == 3:  # GTSAM Pose3 tangent is (phi, rho)
        perm = np.r_[3:6, 0:3]
        Cg = C[np.ix_(perm, perm)]
    else:
        Cg = C
    noise = gtsam.noiseModel.Gaussian.Covariance(Cg)
    graph = gtsam.NonlinearFactorGraph()
    Between = gtsam.BetweenFactorPose2 if dim == 2 else gtsam.BetweenFactorPose3
    Prior = gtsam.PriorFactorPose2 if dim == 2 else gtsam.PriorFactorPose3

    def to_pose(T):
        if dim == 2:
            p = se2.from_matrix(T)
            return gtsam.Pose2(p[0], p[1], p[2])
        return gtsam.Pose3(T)

    def from_pose(p):
        return np.asarray(p.matrix())

    for (a, b), Z in zip(edges, meas, strict=True):
        graph.add(Between(a, b, to_pose(Z), noise))
    graph.add(Prior(0, to_pose(np.eye(g.n)), gtsam.noiseModel.Isotropic.Sigma(D, 1.0)))
    init = gtsam.Values()
    T = np.eye(g.n)  # dead reckoning along the odometry chain
    init.insert(0, to_pose(T))
    odo = {(a, b): Z for (a, b), Z in zip(edges, meas, strict=True)}
    for i in range(1, len(truth)):
        T = T @ odo[(i - 1, i)]
        init.insert(i, to_pose(T))
    # Gauss-Newton, keeping the iterate of least error: on SE(2) GTSAM's steps do not shrink
    # below ~1e-6 (the error oscillates at the 1e-9 level near the optimum), so its last
    # iterate is not its best one.
    t0 = time.perf_counter()
    opt = gtsam.GaussNewtonOptimizer(graph, init, gtsam.GaussNewtonParams())
    result, best = init, graph.error(init)
    for _ in range(40):
        opt.iterate()
        if opt.error() < best:
            result, best = gtsam.Values(opt.values()), opt.error()
    marg = gtsam.Marginals(graph, result)
    t_gtsam_solve = time.perf_counter() - t0
    # same graph in the store, solved from its own EKF initialization
    s2 = build_store(dim, edges, meas, C)
    t0 = time.perf_counter()
    s2.solve()
    t_store_solve = time.perf_counter() - t0
    store_values = gtsam.Values()
    comp = s2._node_comp[s2._names["x0"]]
    for i in range(len(truth)):
        store_values.insert(i, to_pose(comp.T[comp.slot[s2._names[f"x{i}"]]]))
    print(f"GTSAM 4.3 vs store, SE({dim}), {len(truth)} frames / {len(edges)} relations:")
    print(
        f"  GTSAM graph error: at GTSAM's optimum {graph.error(result):.12f}, "
        f"at the store's optimum {graph.error(store_values):.12f}"
    )
    t_store_q = []
    for label, values, mg in (
        ("GTSAM's own optimum", result, marg),
        ("the store's optimum (GTSAM Marginals there)", store_values, None),
    ):
        if mg is None:
            mg = gtsam.Marginals(graph, values)
        worst_mean, worst_cov, t_gq, t_sq = _compare(g, dim, s2, values, mg, n_pairs, from_pose)
        t_store_q.append(t_sq)
        print(
            f"  at {label}: max |mean diff| {worst_mean:.2e}, max |cov diff| {worst_cov:.2e} "
            f"over {n_pairs} pairs (goal <= 1e-6)"
        )
    print(
        f"  batch solve: store {t_store_solve:.3f} s, GTSAM (40 GN iterations + Marginals) "
        f"{t_gtsam_solve:.3f} s, ratio store/GTSAM {t_store_solve / t_gtsam_solve:.2f}; "
        f"relation query: store {t_sq / n_pairs * 1e3:.3f} ms, GTSAM joint marginal "
        f"{t_gq / n_pairs * 1e3:.3f} ms, ratio {t_sq / t_gq:.3f}"
    )


def _compare(g, dim, store, values, marg, n_pairs, from_pose):
    D = g.dof
    perm = np.r_[3:6, 0:3]
    rng = np.random.default_rng(11)
    n = values.size()
    worst_mean = worst_cov = 0.0
    t_gq = t_sq = 0.0
    for _ in range(n_pairs):
        a, b = (int(x) for x in rng.choice(n, 2, replace=False))
        t0 = time.perf_counter()
        Ta = from_pose(values.atPose2(a) if dim == 2 else values.atPose3(a))
        Tb = from_pose(values.atPose2(b) if dim == 2 else values.atPose3(b))
        kv = gtsam.KeyVector()
        kv.append(a)
        kv.append(b)
        jm = marg.jointMarginalCovariance(kv)
        S = np.block([[jm.at(a, a), jm.at(a, b)], [jm.at(b, a), jm.at(b, b)]])
        if dim == 3:  # GTSAM Pose3 tangent (phi, rho) -> (rho, phi)
            idx = np.r_[perm, perm + 6]
            S = S[np.ix_(idx, idx)]
        Tab = g.inv(Ta) @ Tb
        J = np.hstack([-g.adjoint(g.inv(Tab)), np.eye(D)])
        Cg_ab = J @ S @ J.T
        t_gq += time.perf_counter() - t0
        t0 = time.perf_counter()
        rel = store.relation(f"x{a}", f"x{b}")
        t_sq += time.perf_counter() - t0
        worst_mean = max(worst_mean, float(np.abs(rel.mean.matrix() - Tab).max()))
        worst_cov = max(worst_cov, float(np.abs(rel.cov - Cg_ab).max()))
    return worst_mean, worst_cov, t_gq, t_sq


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--frames3", type=int, default=300, help="frames of the solved SE(3) graph")
    ap.add_argument("--quick", action="store_true", help="smaller sizes (smoke run)")
    ap.add_argument(
        "--observation",
        action="store_true",
        help="only the per-observation micro benchmark (add_relation + relation, 50 beacons)",
    )
    ap.add_argument(
        "--long-window",
        action="store_true",
        help="only the long-window table (windows 10 / 100 / 200, capped or not)",
    )
    ap.add_argument(
        "--idle",
        action="store_true",
        help="only the standing-still table (5,000 observations without motion, then keyframes)",
    )
    args = ap.parse_args()
    if args.long_window:
        print_long_window_table()
        return
    if args.idle:
        print_idle_table()
        return
    if args.observation:
        print_observation_table(50)
        print()
        print_window_table()
        print()
        print_idle_table()
        return
    n = 200 if args.quick else args.frames
    store, truth, edges, meas, C = bench_queries(2, n, 3 * n)
    gtsam_compare(2, store, truth, edges, meas, C)
    # the read behind relation(a, b) does not depend on whether the map was re-solved, so
    # time it in a 1,000-frame SE(3) store without the (minutes-long, 6000-dim dense) solve
    n3q = 200 if args.quick else 1000
    _, edges_q, meas_q, C_q = random_graph(3, n3q, 3 * n3q)
    store_q = build_store(3, edges_q, meas_q, C_q)
    store_q.auto_solve = False  # read the map as built (spanning tree + deferred closures)
    rng = np.random.default_rng(7)
    pairs = [(f"x{a}", f"x{b}") for a, b in rng.integers(0, n3q, size=(2000, 2)) if a != b]
    t0 = time.perf_counter()
    for a, b in pairs:
        store_q.relation(a, b)
    t_q3 = (time.perf_counter() - t0) / len(pairs)
    print(
        f"SE(3) store: {n3q} frames, {len(edges_q)} relations (not re-solved): relation(a, b) "
        f"{t_q3 * 1e3:.3f} ms per query (goal <= 1 ms)"
    )
    n3 = 100 if args.quick else args.frames3
    store3, truth3, edges3, meas3, C3 = bench_queries(3, n3, 3 * n3)
    gtsam_compare(3, store3, truth3, edges3, meas3, C3)
    print()
    print("Moving robot (auto_solve=False): per-call times in ms")
    print(
        "| dim | beacons | advance (odometry) | beacon observation (gated EKF) "
        "| relation(base, beacon) |"
    )
    print("|---|---|---|---|---|")
    for dim in (2, 3):
        for nb in (10, 30, 100, 300):
            t_adv, t_obs, t_q = bench_robot(dim, nb, reps=100 if args.quick else 300)
            print(f"| {dim}D | {nb} | {t_adv * 1e3:.3f} | {t_obs * 1e3:.3f} | {t_q * 1e3:.3f} |")
    print("goal: advance with 100 beacons <= 2 ms")
    print()
    print_observation_table(50)
    print()
    print_window_table()
    print()
    print_idle_table(1000 if args.quick else 5000)


if __name__ == "__main__":
    main()

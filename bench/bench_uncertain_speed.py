"""Speed of uncertain compounding versus GTSAM, plus peak memory of a 1e6 batch.

Peer (per call, in the same run): GTSAM ``Pose2.compose(other, H1, H2)`` /
``Pose3.compose`` with Jacobians plus the two covariance sandwich products
``H1 C1 H1^T + H2 C2 H2^T`` in numpy. Ours:

- one compound with first-order covariance through the public API,
  ``UncertainTransform.compound(b, method="first_order")``;
- a batch of N compounds, ``UncertainTransformBatch @ UncertainTransformBatch`` (first
  order, vectorized), reported as operations per second and as a ratio to GTSAM's per-call
  throughput;
- the per-call cost of the default and precise methods;
- every timing is the best of 5 repetitions (the machine is shared; the best run is the
  least disturbed one, on both sides);
- peak memory (tracemalloc) of building N SE(2) uncertain transforms (means (N, 3) and
  covariances (N, 3, 3) generated, then wrapped in an UncertainTransformBatch), divided by
  the size of their numbers (12 float64 per transform), and of one batch compound.

Run: PYTHONPATH=. .venv/bin/python bench/bench_uncertain_speed.py [--n 1000000]
GTSAM: .venv/bin/pip install gtsam==4.3.0 (benchmark only; without it our side is printed).
"""

from __future__ import annotations

import argparse
import tracemalloc

import numpy as np
from _common import best_of, call_loop, optional_gtsam

from orasis_uncertainty.geometry import so3
from orasis_uncertainty.geometry.se2 import SE2, SE2Batch
from orasis_uncertainty.geometry.se3 import SE3, SE3Batch
from orasis_uncertainty.uncertainty.uncertain_transform import (
    UncertainTransform,
    UncertainTransformBatch,
)

gtsam = optional_gtsam()


def per_call(f, calls: int) -> float:
    """Seconds per call of ``f``: a warm-up loop of ``calls`` calls, then the best of 5."""
    loop = call_loop(f, calls)
    loop()
    return best_of(loop) / calls


def gtsam_pose2(calls: int) -> float:
    a, b = gtsam.Pose2(1.0, 0.5, 0.4), gtsam.Pose2(2.0, -0.3, 0.7)
    C1, C2 = np.diag([0.01, 0.02, 0.05]), np.diag([0.03, 0.01, 0.02])
    H1, H2 = np.zeros((3, 3), order="F"), np.zeros((3, 3), order="F")

    def f():
        a.compose(b, H1, H2)
        return H1 @ C1 @ H1.T + H2 @ C2 @ H2.T

    return per_call(f, calls)


def gtsam_pose3(calls: int) -> float:
    a = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.3, -0.2, 0.5), np.array([1.0, 0.5, -0.2]))
    b = gtsam.Pose3(gtsam.Rot3.RzRyRx(-0.4, 0.2, 0.8), np.array([2.0, -0.5, 0.3]))
    C1, C2 = np.eye(6) * 0.01, np.eye(6) * 0.02
    H1, H2 = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")

    def f():
        a.compose(b, H1, H2)
        return H1 @ C1 @ H1.T + H2 @ C2 @ H2.T

    return per_call(f, calls)


def random_se2_batch(n: int, rng: np.random.Generator) -> UncertainTransformBatch:
    p = np.empty((n, 3))
    p[:, :2] = rng.standard_normal((n, 2))
    p[:, 2] = rng.uniform(-np.pi, np.pi, n)
    covs = np.zeros((n, 3, 3))
    d = rng.uniform(0.01, 0.1, (n, 3))
    covs[:, 0, 0], covs[:, 1, 1], covs[:, 2, 2] = d[:, 0], d[:, 1], d[:, 2]
    covs[:, 0, 1] = covs[:, 1, 0] = 0.3 * np.sqrt(d[:, 0] * d[:, 1])
    return UncertainTransformBatch(SE2Batch.unchecked(p), covs)


def random_se3_batch(n: int, rng: np.random.Generator) -> UncertainTransformBatch:
    R = so3.exp(rng.standard_normal((n, 3)))
    t = rng.standard_normal((n, 3))
    covs = np.zeros((n, 6, 6))
    idx = np.arange(6)
    covs[:, idx, idx] = rng.uniform(0.01, 0.1, (n, 6))
    return UncertainTransformBatch(SE3Batch.unchecked(R, t), covs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000, help="batch size")
    ap.add_argument("--calls", type=int, default=50_000, help="calls per per-call timing")
    args = ap.parse_args()
    n, calls = args.n, args.calls
    rng = np.random.default_rng(0)

    a2 = UncertainTransform(SE2(1.0, 0.5, 0.4), np.diag([0.01, 0.02, 0.05]))
    b2 = UncertainTransform(SE2(2.0, -0.3, 0.7), np.diag([0.03, 0.01, 0.02]))
    a3 = UncertainTransform(SE3.from_xyz_rpy(1.0, 0.5, -0.2, 0.3, -0.2, 0.5), np.eye(6) * 0.01)
    b3 = UncertainTransform(SE3.from_xyz_rpy(2.0, -0.5, 0.3, -0.4, 0.2, 0.8), np.eye(6) * 0.02)

    print(f"Uncertain compounding speed (first-order covariance); batch N = {n}")
    g2 = gtsam_pose2(calls) if gtsam else float("nan")
    g3 = gtsam_pose3(calls) if gtsam else float("nan")
    o2 = per_call(lambda: a2.compound(b2, method="first_order"), calls)
    o3 = per_call(lambda: a3.compound(b3, method="first_order"), calls)
    print("\nPer call (us):")
    print(f"  {'':34s} {'SE(2)':>10s} {'SE(3)':>10s}")
    print(f"  {'GTSAM compose + 2 sandwiches':34s} {g2 * 1e6:10.2f} {g3 * 1e6:10.2f}")
    print(f"  {'ours compound(first_order)':34s} {o2 * 1e6:10.2f} {o3 * 1e6:10.2f}")
    print(f"  {'ratio GTSAM / ours (>= 1 wanted)':34s} {g2 / o2:10.2f} {g3 / o3:10.2f}")
    for m in ("default", "cubature", "precise"):
        t2 = per_call(lambda m=m: a2.compound(b2, method=m), 200)
        t3 = per_call(lambda m=m: a3.compound(b3, method=m), 50)
        print(f"  {'ours compound(' + m + ')':34s} {t2 * 1e6:10.1f} {t3 * 1e6:10.1f}")

    print(f"\nBatch of {n} first-order compounds (UncertainTransformBatch @ ...):")
    print(
        f"  {'':10s} {'seconds':>9s} {'ops/s':>12s} {'GTSAM ops/s':>12s} {'ratio':>7s} {'want':>5s}"
    )
    for name, make, g, want in (
        ("SE(2)", random_se2_batch, g2, 25),
        ("SE(3)", random_se3_batch, g3, 10),
    ):
        x, y = make(n, rng), make(n, rng)
        t = best_of(lambda x=x, y=y: x @ y)
        ops = n / t
        print(f"  {name:10s} {t:9.3f} {ops:12.4g} {1 / g:12.4g} {ops * g:7.1f} {want:>4d}x")
        del x, y

    print(f"\nPeak memory (tracemalloc), {n} SE(2) uncertain transforms:")
    size = n * 12 * 8
    tracemalloc.start()
    batch = random_se2_batch(n, np.random.default_rng(1))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    print(
        f"  build (numbers {size / 1e6:.1f} MB): peak {peak / 1e6:.1f} MB = "
        f"{peak / size:.2f}x the numbers (want <= 2x)"
    )
    other = random_se2_batch(n, np.random.default_rng(2))
    tracemalloc.start()
    tracemalloc.reset_peak()
    base, _ = tracemalloc.get_traced_memory()
    out = batch @ other
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    print(
        f"  compound: result {size / 1e6:.1f} MB, peak extra {(peak - base) / 1e6:.1f} MB = "
        f"{(peak - base) / size:.2f}x the result's numbers"
    )
    del out, batch, other


if __name__ == "__main__":
    main()

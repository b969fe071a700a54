"""Benchmark: chain_moments (exact chain moments) and the first-order prefix scan.

Run: ``PYTHONPATH=. .venv/bin/python bench/bench_chain.py`` (or ``python bench/bench_chain.py``
after ``pip install -e .``). Prints one table; times are the median of repeated runs.
The issue's target: chain_moments for n = 1e6 in at most 1 ms.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from orasis_uncertainty.chain import (
    chain_moments,
    compound_prefixes,
    simulate_chains,
)

MEAN = np.array([1.0, 0.05, 0.02])
COV = np.array([[0.01, 0.002, 0.001], [0.002, 0.02, -0.001], [0.001, -0.001, 0.01]])


def _median_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    rows = []
    for n in (1, 10**3, 10**6, 10**9):
        t = _median_time(lambda n=n: chain_moments(MEAN, COV, n), 200)
        rows.append((f"chain_moments, n = {n:.0e}", 1, t, t))
    for b in (10**3, 10**5):
        ns = np.random.default_rng(0).integers(1, 10**6, size=b)
        t = _median_time(lambda ns=ns: chain_moments(MEAN, COV, ns), 5)
        rows.append((f"chain_moments, batch of {b:.0e} n <= 1e6", b, t, t / b))
    # Monte Carlo of the same moments at n = 1e3 with 1e4 chains, for scale.
    t = _median_time(
        lambda: simulate_chains(MEAN, COV, [1000], 10_000, np.random.default_rng(1)), 1
    )
    rows.append(("Monte Carlo 1e4 chains, n = 1e3 (reference)", 1, t, t))
    for n in (10**4, 10**6):
        rng = np.random.default_rng(2)
        means = np.column_stack([np.ones(n), rng.normal(0, 0.1, n), rng.normal(0, 0.05, n)])
        covs = np.broadcast_to(COV, (n, 3, 3)).copy()
        t = _median_time(lambda m=means, c=covs: compound_prefixes((m, c), method="first_order"), 3)
        rows.append((f"compound_prefixes SE(2) first order, n = {n:.0e}", n, t, t / n))
    print(f"{'case':<52} {'items':>8} {'total':>12} {'per item':>12}")
    for name, k, total, per in rows:
        print(f"{name:<52} {k:>8} {total * 1e3:>10.3f}ms {per * 1e6:>10.3f}us")
    t6 = next(r[2] for r in rows if r[0].startswith("chain_moments, n = 1e+06"))
    verdict = "meets" if t6 <= 1e-3 else "MISSES"
    print(f"\nchain_moments n = 1e6: {t6 * 1e3:.3f} ms ({verdict} the 1 ms target)")


if __name__ == "__main__":
    main()

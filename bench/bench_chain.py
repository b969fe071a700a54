"""Benchmark: chain_moments (exact chain moments) and the first-order prefix scan.

Run: ``PYTHONPATH=. .venv/bin/python bench/bench_chain.py`` (or ``python bench/bench_chain.py``
after ``pip install -e .``). Prints one table; times are the median of repeated runs.
The goal: chain_moments for n = 1e6 in at most 1 ms.

``--long-mc`` additionally runs the heavy validation the tests cannot afford: 1e5 seeded
chains to n = 1e4 (about 1e9 sampled steps per heading std; minutes), printing the
z-score of every position moment of Monte Carlo against chain_moments.
"""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np

from orasis_uncertainty.uncertainty.chain import chain_moments, compound_prefixes, simulate_chains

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


def long_mc(chains: int = 100_000, n: int = 10_000) -> None:
    """Monte Carlo of ``chains`` chains to length n against chain_moments (z-scores)."""
    print(f"\nlong Monte Carlo check: {chains} seeded chains, checkpoints up to n = {n}")
    head = f"{'s':>5} {'n':>6} {'tr C exact':>12} {'tr C MC':>12}"
    print(f"{head} {'max |z| of 5 moments':>20} {'sec':>4}")
    for i, s in enumerate((0.01, 0.1, 0.5)):
        C = np.diag([0.02**2, 0.02**2, s * s])
        m = np.array([1.0, 0.0, 0.0])
        cps = [1000, n]
        t0 = time.perf_counter()
        pos, _ = simulate_chains(m, C, cps, chains, np.random.default_rng(100 + i))
        ex = chain_moments(m, C, cps)
        for j, k in enumerate(cps):
            P = pos[j]
            D = P - P.mean(axis=0)
            z = list((P.mean(axis=0) - ex.mean[j]) / (P.std(axis=0) / np.sqrt(chains)))
            for a, b in ((0, 0), (1, 1), (0, 1)):
                q = D[:, a] * D[:, b]
                z.append((q.mean() - ex.cov[j][a, b]) / (q.std() / np.sqrt(chains)))
            print(
                f"{s:>5} {k:>6} {np.trace(ex.cov[j]):>12.5g} {np.trace(D.T @ D) / chains:>12.5g} "
                f"{np.max(np.abs(z)):>20.2f} {time.perf_counter() - t0:>4.0f}"
            )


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
    if "--long-mc" in sys.argv[1:]:
        long_mc()

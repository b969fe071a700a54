"""Propagation methods versus seeded Monte Carlo: the method table for the accuracy cases.

For each case and method: covariance error (Frobenius norm) against Monte Carlo, the
relative error (divided by the Monte Carlo covariance's norm), the distance of the
method's mean from the Monte Carlo mean (norm of Log(M_mc^-1 M_method)), and the time
per operation. A method that keeps the nominal mean is compared with the Monte Carlo
second moment about that mean; a method that corrects the mean with the Monte Carlo
covariance about the Monte Carlo (manifold) mean. "MC floor" is the Monte Carlo noise of
the second moment (10 batch means).

Run: PYTHONPATH=. .venv/bin/python bench/bench_propagation_accuracy.py [--samples N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from _common import best_of

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from orasis_uncertainty.geometry import pairs, se2
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.uncertainty import propagation as prop
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

METHODS = ("first_order", "second_order", "fourth_order", "sigma_point", "cubature", "precise")


def _time(f, reps: int = 5) -> float:
    """One warm-up call, then the best of ``reps`` timed calls (seconds)."""
    f()
    return best_of(f, reps)


def _row(name, err, rel, dmean, dt):
    print(f"  {name:20s} {err:10.4f} {rel:9.4f} {dmean:10.4f} {dt * 1e3:9.3f}")


def _header(title, mc_info, last="ms/op"):
    print(f"\n{title}")
    print(f"  {mc_info}")
    print(f"  {'method':20s} {'cov err':>10s} {'rel err':>9s} {'mean dist':>10s} {last:>9s}")


def _mc(g, Ca, Cb, n, seed):
    t = time.perf_counter()
    f = prop.monte_carlo_samples(g, Ca, Cb, n, np.random.default_rng(seed))
    mu, C, S0 = prop.tangent_moments(g, f)
    parts = np.array([b.T @ b / b.shape[0] for b in np.array_split(f, 10)])
    floor = float(np.linalg.norm(parts.std(axis=0, ddof=1) / np.sqrt(10)))
    return mu, C, S0, floor, time.perf_counter() - t


def compound_case(title, g, m1, C1, m2, C2, n, seed=100):
    A = m2.inverse().adjoint()
    Ca, Cb = A @ C1 @ A.T, C2
    mu_mc, C_mc, S0, floor, t_mc = _mc(g, Ca, Cb, n, seed)
    _header(
        title,
        f"Monte Carlo: {n} seeded samples (seed {seed}), {t_mc:.1f} s; MC floor {floor:.4f}; "
        f"|C_mc| = {np.linalg.norm(C_mc):.3f}; MC mean offset from M1 M2 = "
        f"{np.linalg.norm(mu_mc):.4f}",
    )
    a, b = UncertainTransform(m1, C1), UncertainTransform(m2, C2)
    for m in (*METHODS, "default"):
        mu, C = prop.exp_product_moments(g, Ca, Cb, m)
        ref = S0 if not np.any(mu) else C_mc
        err = float(np.linalg.norm(C - ref))
        dmean = float(np.linalg.norm(pairs.product_log(g, -mu_mc[None], mu[None], None)))
        dt = _time(lambda m=m: a.compound(b, method=m))
        label = m if m != "default" else f"default={prop.DEFAULTS[g.name]}"
        _row(label, err, err / np.linalg.norm(ref), dmean, dt)


def banana_case(D: float, n: int, seed: int = 42, steps_log2: int = 8):
    """Differential drive (Long et al. 2012: r = 0.033, l = 0.2, v = 1, T = 1 s, wheel
    noise D) as a chain of 2**steps_log2 steps compounded by doubling."""
    r, lb, v = 0.033, 0.2, 1.0
    k = 2**steps_log2
    dt = 1.0 / k
    xm = np.array([v * dt, 0.0, 0.0])
    xc = D * dt * np.diag([r**2 / 2.0, 0.0, 2.0 * r**2 / lb**2])
    rng = np.random.default_rng(seed)
    sd = np.sqrt(np.diag(xc))
    t0 = time.perf_counter()
    final = np.empty((n, 3))
    for s in range(0, n, 4000):
        m = min(4000, n - s)
        rho = xm[0] + rng.standard_normal((m, k)) * sd[0]
        dth = rng.standard_normal((m, k)) * sd[2]
        th = np.cumsum(dth, axis=1)
        prev = th - dth
        a = np.sinc(dth / np.pi)
        b = 0.5 * dth * np.sinc(dth / (2 * np.pi)) ** 2
        tx, ty = a * rho, b * rho
        c, sn = np.cos(prev), np.sin(prev)
        final[s : s + m, 0] = np.sum(c * tx - sn * ty, axis=1)
        final[s : s + m, 1] = np.sum(sn * tx + c * ty, axis=1)
        final[s : s + m, 2] = se2.wrap_angle(th[:, -1])
    t_mc = time.perf_counter() - t0
    J = se2.right_jacobian(xm)
    inc = UncertainTransform(SE2.exp(xm), J @ xc @ J.T)
    _header(
        f"Banana, D = {D:g}, T = 1 s, {k} steps (SE(2), chain by doubling)",
        f"Monte Carlo: {n} seeded paths (seed {seed}), {t_mc:.1f} s; max entry rel err in "
        "the last column (entries > 1 % of the largest)",
        last="max entry",
    )
    for m in ("first_order", "fourth_order", "sigma_point", "cubature", "precise"):
        u = inc
        for _ in range(steps_log2):
            u = u.compound(u, method=m)
        f = se2.log(se2.between(u.mean.to_array(), final))
        mu, C_mc, _ = prop.tangent_moments(pairs.SE2_PAIRS, f)
        big = np.abs(C_mc) > 0.01 * np.abs(C_mc).max()
        rel_e = float((np.abs(u.cov - C_mc)[big] / np.abs(C_mc)[big]).max())
        err = float(np.linalg.norm(u.cov - C_mc))
        print(
            f"  {m:20s} {err:10.5f} {err / np.linalg.norm(C_mc):9.4f} "
            f"{np.linalg.norm(mu):10.5f} {rel_e:9.4f}"
        )


def inverse_case(n: int):
    M = SE3.from_xyz_rpy(1.0, 0.5, -0.2, 0.3, -0.2, 0.5)
    u = UncertainTransform(M, np.diag([0.04, 0.04, 0.04, 0.64, 0.64, 0.64]))
    exact = u.inverse()
    mc = u.inverse(method="monte_carlo", n_samples=n, seed=5)
    err = np.linalg.norm(mc.cov - exact.cov)
    print(
        f"\nInverse, SE(3), rotation std 0.8 rad: exact (every method) vs {n} MC samples: "
        f"cov err {err:.4f} (rel {err / np.linalg.norm(exact.cov):.4f}), mean dist "
        f"{np.linalg.norm(exact.mean.between(mc.mean).log()):.4f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1_000_000, help="MC samples per case")
    args = ap.parse_args()
    n = args.samples
    print("Propagation accuracy versus seeded Monte Carlo (Frobenius norms)")

    # Smith-Cheeseman example of docs/reference_values.md (small noise)
    compound_case(
        "SE(2) Smith-Cheeseman example: p1 = (1, 0.5, 0.4), p2 = (2, -0.3, 0.7)",
        pairs.SE2_PAIRS,
        SE2(1.0, 0.5, 0.4),
        np.diag([0.01, 0.02, 0.05]),
        SE2(2.0, -0.3, 0.7),
        np.diag([0.03, 0.01, 0.02]),
        n,
    )
    compound_case(
        "SE(2) large heading noise: std 0.7 rad on both",
        pairs.SE2_PAIRS,
        SE2(1.0, 0.5, 0.4),
        np.diag([0.01, 0.02, 0.49]),
        SE2(2.0, -0.3, 0.7),
        np.diag([0.03, 0.01, 0.49]),
        n,
    )
    m1 = SE3.from_xyz_rpy(1.0, 0.5, -0.2, 0.3, -0.2, 0.5)
    m2 = SE3.from_xyz_rpy(2.0, -0.5, 0.3, -0.4, 0.2, 0.8)
    for title, r1, r2 in (
        ("SE(3) rotation std 0.5 rad on both", 0.5, 0.5),
        ("SE(3) rotation std 0.7 rad on both", 0.7, 0.7),
        ("SE(3) rotation std 1.0 rad on the first, 0.1 on the second", 1.0, 0.1),
        ("SE(3) rotation std 0.85 rad on both", 0.85, 0.85),
        ("SE(3) rotation std 1.0 rad on the first, 0.7 on the second", 1.0, 0.7),
        ("SE(3) rotation std 1.0 rad on both", 1.0, 1.0),
    ):
        compound_case(
            title + " (translation std 0.1 m and 0.2 m)",
            pairs.SE3_PAIRS,
            m1,
            np.diag([0.1**2] * 3 + [r1**2] * 3),
            m2,
            np.diag([0.2**2] * 3 + [r2**2] * 3),
            n,
        )
    for D in (1.0, 4.0, 7.0):
        banana_case(D, 100_000)
    inverse_case(300_000)


if __name__ == "__main__":
    main()

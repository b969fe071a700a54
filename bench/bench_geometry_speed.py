"""Geometry speed: SE(2) / SE(3) composition per call and in batches, against GTSAM per call.

Usage::

    PYTHONPATH=. .venv/bin/python bench/bench_geometry_speed.py [--n 1000000] [--calls 20000]

Prints one table: operations per second and nanoseconds per operation for

- per call (a Python loop of ``--calls`` calls): ``SE2 @ SE2``, the same plus the first-order
  Jacobian ``Ad(b^-1)``, GTSAM ``Pose2.compose`` without and with Jacobians; the same for SE(3);
- batched (``--n`` poses in one call, no Python loop): raw-array ``se2.compose``,
  ``SE2Batch @ SE2Batch``, compose plus the ``N`` Jacobians; the same for SE(3);

and the ratio of each row's throughput to GTSAM's per-call ``compose`` with Jacobians of the
same group (the peer). Both sides run in the same process, interleaved; each figure
is the best of ``--repeats`` runs (the machine is shared, the best run is the least
disturbed). A last table gives the peak traced memory of a batched composition.

GTSAM is only a benchmark dependency (``scripts/bench-setup`` or
``.venv/bin/pip install gtsam==4.3.0``); without it the orasis rows are printed alone.
Uncertain-transform (covariance) throughput is in bench/bench_uncertain_speed.py.
"""

from __future__ import annotations

import argparse
import tracemalloc
from collections.abc import Callable

import numpy as np
from _common import best_of, call_loop, optional_gtsam

from orasis_uncertainty.geometry import se2, se3
from orasis_uncertainty.geometry.se2 import SE2, SE2Batch
from orasis_uncertainty.geometry.se3 import SE3, SE3Batch

gtsam = optional_gtsam()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000, help="batch size (default 1e6)")
    ap.add_argument("--calls", type=int, default=20_000, help="per-call loop length")
    ap.add_argument("--repeats", type=int, default=5, help="best of this many runs")
    args = ap.parse_args(argv)
    n, calls, rep = args.n, args.calls, args.repeats
    rng = np.random.default_rng(0)

    # ---- single poses ------------------------------------------------------------------
    a2, b2 = SE2(1.0, 2.0, 0.3), SE2(0.5, -0.2, 0.1)
    a3 = SE3.from_xyz_rpy(1.0, 2.0, 3.0, 0.1, 0.2, 0.3)
    b3 = SE3.from_xyz_rpy(0.5, -0.2, 0.1, -0.3, 0.2, 0.1)

    def se2_with_jac() -> tuple:
        return a2 @ b2, b2.inverse_adjoint()

    def se3_with_jac() -> tuple:
        return a3 @ b3, b3.inverse_adjoint()

    rows: list[tuple[str, str, int, float]] = []  # (group, label, ops, seconds)
    rows.append(("SE2", "orasis SE2 @ SE2 (per call)", calls, 0.0))
    rows.append(("SE2", "orasis SE2 @ SE2 + b.inverse_adjoint() (per call)", calls, 0.0))
    rows.append(("SE3", "orasis SE3 @ SE3 (per call)", calls, 0.0))
    rows.append(("SE3", "orasis SE3 @ SE3 + b.inverse_adjoint() (per call)", calls, 0.0))
    fns: list[Callable[[], None]] = [
        call_loop(lambda: a2 @ b2, calls),
        call_loop(se2_with_jac, calls),
        call_loop(lambda: a3 @ b3, calls),
        call_loop(se3_with_jac, calls),
    ]
    if gtsam is not None:
        g_a2, g_b2 = gtsam.Pose2(1.0, 2.0, 0.3), gtsam.Pose2(0.5, -0.2, 0.1)
        g_a3 = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, 0.2, 0.3), np.array([1.0, 2.0, 3.0]))
        g_b3 = gtsam.Pose3(gtsam.Rot3.RzRyRx(-0.3, 0.2, 0.1), np.array([0.5, -0.2, 0.1]))
        h2a, h2b = np.zeros((3, 3), order="F"), np.zeros((3, 3), order="F")
        h3a, h3b = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
        # sanity: GTSAM and orasis agree on the value and on d(ab)/da (GTSAM Pose2 uses the
        # same (x, y, theta) tangent order and right perturbation)
        g = g_a2.compose(g_b2, h2a, h2b)
        o, jac = se2_with_jac()
        same = abs(g.x() - o.x) < 1e-12 and abs(g.y() - o.y) < 1e-12
        if not (same and abs(g.theta() - o.theta) < 1e-12 and np.allclose(h2a, jac, atol=1e-12)):
            raise RuntimeError("GTSAM Pose2.compose disagrees with orasis (value or Jacobian)")
        rows += [
            ("SE2", "gtsam Pose2.compose (per call)", calls, 0.0),
            ("SE2", "gtsam Pose2.compose + H1, H2 (per call) [peer]", calls, 0.0),
            ("SE3", "gtsam Pose3.compose (per call)", calls, 0.0),
            ("SE3", "gtsam Pose3.compose + H1, H2 (per call) [peer]", calls, 0.0),
        ]
        fns += [
            call_loop(lambda: g_a2.compose(g_b2), calls),
            call_loop(lambda: g_a2.compose(g_b2, h2a, h2b), calls),
            call_loop(lambda: g_a3.compose(g_b3), calls),
            call_loop(lambda: g_a3.compose(g_b3, h3a, h3b), calls),
        ]

    # ---- batches -----------------------------------------------------------------------
    pa = se2.exp(rng.normal(size=(n, 3)))
    pb = se2.exp(rng.normal(size=(n, 3)))
    ba, bb = SE2Batch.unchecked(pa), SE2Batch.unchecked(pb)
    Ra, ta = se3.exp(rng.normal(size=(n, 6)))
    Rb, tb = se3.exp(rng.normal(size=(n, 6)))
    Ba, Bb = SE3Batch.unchecked(Ra, ta), SE3Batch.unchecked(Rb, tb)
    batch_rows = [
        ("SE2", f"orasis se2.compose raw (N={n:.0e})", lambda: se2.compose(pa, pb)),
        ("SE2", f"orasis SE2Batch @ SE2Batch (N={n:.0e})", lambda: ba @ bb),
        ("SE2", "orasis SE2Batch @ + inverse_adjoint (N)", lambda: (ba @ bb, bb.inverse_adjoint())),
        ("SE3", f"orasis se3.compose raw (N={n:.0e})", lambda: se3.compose(Ra, ta, Rb, tb)),
        ("SE3", f"orasis SE3Batch @ SE3Batch (N={n:.0e})", lambda: Ba @ Bb),
        ("SE3", "orasis SE3Batch @ + inverse_adjoint (N)", lambda: (Ba @ Bb, Bb.inverse_adjoint())),
    ]

    # interleave: every repeat runs every function once, so load spikes hit both sides
    best = [float("inf")] * (len(fns) + len(batch_rows))
    all_fns = fns + [r[2] for r in batch_rows]
    for _ in range(rep):
        for i, fn in enumerate(all_fns):
            best[i] = min(best[i], best_of(fn, 1))
    table = [(g, lbl, k, best[i]) for i, (g, lbl, k, _) in enumerate(rows)]
    table += [(g, lbl, n, best[len(fns) + i]) for i, (g, lbl, _) in enumerate(batch_rows)]

    peer = {g: k / s for (g, lbl, k, s) in table if "[peer]" in lbl}
    print(f"geometry speed: best of {rep}, per-call loops of {calls}, batch N = {n}")
    print(f"{'group':5s}  {'operation':52s} {'ops/s':>12s} {'ns/op':>10s} {'x gtsam':>8s}")
    for g, lbl, k, s in table:
        ops = k / s
        ratio = f"{ops / peer[g]:8.2f}" if g in peer else "       -"
        print(f"{g:5s}  {lbl:52s} {ops:12.4g} {s / k * 1e9:10.1f} {ratio}")
    if gtsam is None:
        print("gtsam not installed: no peer rows (scripts/bench-setup installs it)")
    else:
        print("x gtsam = throughput / GTSAM per-call compose with Jacobians (same group)")

    # ---- peak memory of one batched composition -----------------------------------------
    print()
    print(f"{'batched compose':40s} {'numbers (MB)':>13s} {'peak traced (MB)':>17s}")
    for label, inputs, fn in (
        ("SE2Batch @ SE2Batch", pa.nbytes + pb.nbytes, lambda: ba @ bb),
        ("SE3Batch @ SE3Batch", Ra.nbytes + ta.nbytes + Rb.nbytes + tb.nbytes, lambda: Ba @ Bb),
    ):
        tracemalloc.start()
        out = fn()
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        del out
        print(f"{label:40s} {inputs / 2 / 1e6:13.1f} {peak / 1e6:17.1f}")
    print("numbers = one operand's arrays; peak = result plus temporaries of the call")
    if gtsam is not None:
        cross_check_gtsam(rng)


def cross_check_gtsam(rng: np.random.Generator, n: int = 200) -> None:
    """Max |difference| to GTSAM on random tangents (GTSAM Pose3 orders (phi, rho)).

    SE(2) headings are kept at |theta| >= 0.05: below that GTSAM 4.3.0's Pose2
    ExpmapDerivative / LogmapDerivative closed forms lose digits to cancellation (at
    theta = 3e-4 they differ from a long-double evaluation by 2e-9 and 1.5e-6), while orasis
    switches to Taylor series there (test_se2.py checks them against central differences).
    """
    perm = [3, 4, 5, 0, 1, 2]
    P = np.zeros((6, 6))
    P[:3, 3:] = np.eye(3)
    P[3:, :3] = np.eye(3)
    worst = dict.fromkeys(
        [
            "Pose2 Expmap",
            "Pose2 ExpmapDerivative",
            "Pose2 LogmapDerivative",
            "Pose2 AdjointMap",
            "Pose3 Expmap",
            "Pose3 Logmap",
            "Pose3 ExpmapDerivative",
            "Pose3 AdjointMap",
        ],
        0.0,
    )
    for _ in range(n):
        x2 = rng.normal(size=3) * np.array([2.0, 2.0, 1.0])
        if abs(x2[2]) < 0.05:  # GTSAM's Pose2 closed forms cancel there (see docstring)
            x2[2] = 0.05 if x2[2] >= 0 else -0.05
        g2 = gtsam.Pose2.Expmap(x2)
        o2 = se2.exp(x2)
        d = [g2.x() - o2[0], g2.y() - o2[1], np.angle(np.exp(1j * (g2.theta() - o2[2])))]
        worst["Pose2 Expmap"] = max(worst["Pose2 Expmap"], np.abs(d).max())
        jr = np.abs(gtsam.Pose2.ExpmapDerivative(x2) - se2.right_jacobian(x2)).max()
        worst["Pose2 ExpmapDerivative"] = max(worst["Pose2 ExpmapDerivative"], jr)
        jri = np.abs(gtsam.Pose2.LogmapDerivative(g2) - se2.inverse_right_jacobian(se2.log(o2)))
        worst["Pose2 LogmapDerivative"] = max(worst["Pose2 LogmapDerivative"], jri.max())
        ad2 = np.abs(g2.AdjointMap() - se2.adjoint(o2)).max()
        worst["Pose2 AdjointMap"] = max(worst["Pose2 AdjointMap"], ad2)
        xi = rng.normal(size=6)
        g3 = gtsam.Pose3.Expmap(xi[perm])
        R, t = se3.exp(xi)
        e3 = max(np.abs(g3.rotation().matrix() - R).max(), np.abs(g3.translation() - t).max())
        worst["Pose3 Expmap"] = max(worst["Pose3 Expmap"], e3)
        lg = np.abs(gtsam.Pose3.Logmap(g3)[perm] - se3.log(R, t)).max()
        worst["Pose3 Logmap"] = max(worst["Pose3 Logmap"], lg)
        j3 = np.abs(P @ gtsam.Pose3.ExpmapDerivative(xi[perm]) @ P - se3.right_jacobian(xi))
        worst["Pose3 ExpmapDerivative"] = max(worst["Pose3 ExpmapDerivative"], j3.max())
        a3 = np.abs(P @ g3.AdjointMap() @ P - se3.adjoint(R, t)).max()
        worst["Pose3 AdjointMap"] = max(worst["Pose3 AdjointMap"], a3)
    print()
    print(f"cross-check against gtsam on {n} random tangents (max |difference|)")
    for k, v in worst.items():
        print(f"  {k:28s} {v:.2e}")


if __name__ == "__main__":
    main()

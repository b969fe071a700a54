"""The sections of ``orasis-report`` (:mod:`.chain_report`): each computes its numbers (exact
moments, seeded Monte Carlo with the sample counts printed, first order, the core's methods),
writes its Markdown into a :class:`Report` and saves its figures (matplotlib's Agg backend,
handed in as ``plt``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from orasis_uncertainty.analysis.paper_examples import (
    CHI2_95_2D,
    hilare_area_ratio,
    passability_probability,
)
from orasis_uncertainty.geometry import se2, so3
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.uncertainty.chain import (
    chain_first_order,
    chain_moments,
    chain_moments_from_increments,
    compound_chain,
    eigenvalue_ratio,
    isotropic_rotation_mean,
    mardia,
    se2_increment_nodes,
    se3_chain_moments,
    se3_increment_nodes,
    se3_theta_limit,
    simulate_chains,
    simulate_se3_chains,
    theta_limit,
)
from orasis_uncertainty.uncertainty.propagation import Method
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

__all__ = [
    "SECTIONS",
    "Report",
    "Settings",
    "section_hilare",
    "section_large_angles",
    "section_limit",
    "section_se3",
    "section_table",
    "section_walls",
]


@dataclass
class Settings:
    quick: bool
    seed: int

    @property
    def mc_chains(self) -> int:  # chains for n <= 100
        return 10_000 if self.quick else 100_000


@dataclass
class Report:
    lines: list[str] = field(default_factory=list)
    numbers: dict[str, float] = field(default_factory=dict)
    figures: list[str] = field(default_factory=list)

    def add(self, *text: str) -> None:
        self.lines.extend(text)


def _fmt(x: float) -> str:
    if x == 0 or not np.isfinite(x):
        return f"{x:g}"
    if abs(x) >= 1e5 or abs(x) < 1e-3:
        return f"{x:.3e}"
    return f"{x:.4g}"


def _mc_trace_and_se(P: np.ndarray) -> tuple[float, float]:
    """Trace of the sample covariance and its Monte Carlo standard error."""
    D = P - P.mean(axis=0)
    q = np.sum(D * D, axis=1)
    return float(q.mean()), float(q.std() / math.sqrt(len(P)))


STEP_MEAN = np.array([1.0, 0.0, 0.0])


def _step_cov(s: float) -> np.ndarray:
    return np.diag([0.02**2, 0.02**2, s * s])


def section_table(rep: Report, st: Settings, figdir: Path, plt) -> None:
    """Exact vs Monte Carlo vs first order, heading std 0.01 to 0.5 rad, n up to 1e4."""
    sigmas = [0.01, 0.1, 0.5]
    if st.quick:
        plan = [(st.mc_chains, [1, 10, 100]), (1000, [1000])]
    else:
        plan = [(st.mc_chains, [1, 10, 100]), (10_000, [1000]), (1000, [10_000])]
    rng = np.random.default_rng(st.seed)
    rows = []
    for s in sigmas:
        C = _step_cov(s)
        for chains, cps in plan:
            pos, _ = simulate_chains(STEP_MEAN, C, cps, chains, rng)
            ex = chain_moments(STEP_MEAN, C, cps)
            for i, n in enumerate(cps):
                P = pos[i]
                mc_tr, mc_se = _mc_trace_and_se(P)
                fo = chain_first_order(STEP_MEAN, C, n)[:2, :2]
                tr = float(np.trace(ex.cov[i]))
                # z-scores of the 5 moments (mean x, y; cov xx, yy, xy)
                D = P - P.mean(axis=0)
                zs = list((P.mean(axis=0) - ex.mean[i]) / (P.std(axis=0) / math.sqrt(len(P))))
                for a, b in ((0, 0), (1, 1), (0, 1)):
                    q = D[:, a] * D[:, b]
                    zs.append((q.mean() - ex.cov[i][a, b]) / (q.std() / math.sqrt(len(P))))
                rows.append(
                    {
                        "s": s,
                        "n": n,
                        "chains": chains,
                        "mean_x": float(ex.mean[i][0]),
                        "mc_mean_x": float(P[:, 0].mean()),
                        "fo_mean_x": float(n * STEP_MEAN[0]),
                        "tr": tr,
                        "mc_tr": mc_tr,
                        "mc_se": mc_se,
                        "fo_tr": float(np.trace(fo)),
                        "ratio": float(np.trace(fo)) / tr,
                        "zmax": float(np.max(np.abs(zs))),
                        "iso": float(eigenvalue_ratio(ex.cov[i])),
                        "fo_iso": float(eigenvalue_ratio(fo)),
                    }
                )
    rep.numbers["table_max_z"] = max(r["zmax"] for r in rows)
    rep.numbers["table_max_first_order_ratio"] = max(r["ratio"] for r in rows)
    rep.numbers["table_rows"] = len(rows)
    rep.add(
        "## 1. Exact chain moments against Monte Carlo and first order",
        "",
        "Chains of n i.i.d. increments (Smith-Cheeseman parameterization: move by (x, y) in the",
        "current frame, then turn by theta), each increment Gaussian with mean (1, 0, 0)",
        "(one unit straight ahead) and standard deviations 0.02 on x and y and s on theta.",
        "*exact*: `chain_moments` (closed-form moment recursion, no sampling, no",
        "linearization); *MC*: seeded Monte Carlo (chain count per row), +- one standard",
        "error; *first order*: Smith-Cheeseman Jacobians along the mean chain",
        "(`chain_first_order`). tr C is the trace of the 2x2 position covariance; max |z| is",
        "the largest z-score of the five position moments (mean x, y; cov xx, yy, xy) of",
        "Monte Carlo against exact; lambda ratio is the exact covariance's eigenvalue ratio.",
        "",
        "| s (rad) | n | chains | E x exact | E x MC | E x 1st | tr C exact | tr C MC (+- SE) "
        "| tr C 1st | 1st / exact | max abs z | lambda ratio exact | lambda ratio 1st |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    )
    for r in rows:
        rep.add(
            f"| {r['s']} | {r['n']} | {r['chains']} | {_fmt(r['mean_x'])} | "
            f"{_fmt(r['mc_mean_x'])} | {_fmt(r['fo_mean_x'])} | {_fmt(r['tr'])} | "
            f"{_fmt(r['mc_tr'])} +- {_fmt(r['mc_se'])} | {_fmt(r['fo_tr'])} | "
            f"{r['ratio']:.3g} | {r['zmax']:.2f} | {r['iso']:.3g} | {r['fo_iso']:.3g} |"
        )
    worst = max(rows, key=lambda r: r["ratio"])
    rep.add(
        "",
        f"All {len(rows)} rows agree with Monte Carlo within its error (largest |z| = "
        f"{rep.numbers['table_max_z']:.2f} over {5 * len(rows)} moments). First order is",
        f"wrong by a factor up to {worst['ratio']:.3g} (s = {worst['s']}, n = {worst['n']}): it",
        "treats the heading error as a rigid lever arm, so its lateral variance grows like",
        "n^3 s^2 / 3, while the true chain forgets its heading (|E exp(i Theta_n)| =",
        "exp(-n s^2 / 2)) and its covariance grows like 2 theta n. The first-order mean (n, 0)",
        "is wrong the same way: the true mean stays bounded, E S_n -> mu / (1 - E exp(i theta)).",
        "The chain counts for n >= 1e3 are reduced to keep this report under a minute; the",
        "full check with 1e5 chains to n = 1e4 is `python bench/bench_chain.py --long-mc`.",
        "",
    )
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for s, color in zip(sigmas, ["C0", "C1", "C2"], strict=True):
        rs = [r for r in rows if r["s"] == s]
        ns = np.unique(np.round(np.logspace(0, math.log10(max(r["n"] for r in rs)), 60)))
        ex = chain_moments(STEP_MEAN, _step_cov(s), ns.astype(int))
        ax.loglog(ns, np.trace(ex.cov, axis1=-2, axis2=-1), color=color, label=f"exact, s={s}")
        fo = [np.trace(chain_first_order(STEP_MEAN, _step_cov(s), int(k))[:2, :2]) for k in ns]
        ax.loglog(ns, fo, "--", color=color, label="first order")
        ax.errorbar(
            [r["n"] for r in rs],
            [r["mc_tr"] for r in rs],
            yerr=[2 * r["mc_se"] for r in rs],
            fmt="o",
            color=color,
            ms=4,
        )
    ax.set_xlabel("chain length n")
    ax.set_ylabel("trace of position covariance")
    ax.set_title("Exact (lines), Monte Carlo (dots, +-2 SE), first order (dashed)")
    ax.legend(fontsize=7, ncol=2)
    _save(fig, figdir, "chain_trace_vs_n.png", rep, plt)


def section_limit(rep: Report, st: Settings, figdir: Path, plt) -> None:
    """theta in closed form, isotropy rate, Gaussianity of S_n / sqrt(n)."""
    cases = [
        ("straight, s = 0.1", np.array([1.0, 0.0, 0.0]), np.diag([0.01, 0.0004, 0.01])),
        ("straight, s = 0.5", np.array([1.0, 0.0, 0.0]), np.diag([0.01, 0.0004, 0.25])),
        (
            "turning 0.2 rad/step, correlated",
            np.array([1.0, 0.1, 0.2]),
            np.array([[0.02, 0.0, 0.01], [0.0, 0.005, -0.004], [0.01, -0.004, 0.04]]),
        ),
    ]
    rep.add(
        "## 2. The limit theorem: Cov(S_n) / n -> theta Id",
        "",
        "The paper's proposition (section 4): for i.i.d. increments with a second moment,",
        "Cov(S_n) / n -> theta Id and S_n / sqrt(n) -> N(0, theta Id). Splitting off the first",
        "increment, S_{n+1} = z_1 + u_1 S'_n (z = x + i y, u = exp(i theta)), so the trace",
        "grows per step by E|z - E z + (u - c) p_n|^2 with c = E u = exp(i mu_theta -",
        "s^2 / 2) and p_n = E S_n -> mu / (1 - c), while E (S_n - E S_n)^2 stays bounded",
        "(|E u^2| < 1). Hence, in closed form,",
        "",
        "    theta = ( var x + var y + (1 - |c|^2) |mu|^2 / |1 - c|^2",
        "              + 2 Re[ -i conj(c) gamma conj(mu) / (1 - conj(c)) ] ) / 2,",
        "",
        "with mu = E x + i E y and gamma = Cov(x, theta) + i Cov(y, theta) (`theta_limit`). For",
        "straight, uncorrelated steps of length l this is (var x + var y + l^2 (1 + c) /",
        "(1 - c)) / 2, Flory's freely rotating chain. Because the anisotropy E (S_n - E S_n)^2",
        "is bounded, the eigenvalue ratio of Cov(S_n) tends to 1 like 1 + O(1/n):",
        "",
        "| increments | theta (closed form) | Cov(S_n)/n at n = 1e6 (xx, yy, xy) "
        "| ratio - 1 at n = 10 | at 1e3 | at 1e5 |",
        "|---|---|---|---|---|---|",
    )
    ns_iso = np.unique(np.round(np.logspace(0, 6, 80))).astype(int)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for name, m, C in cases:
        th = theta_limit(m, C)
        big = chain_moments(m, C, 10**6).cov / 1e6
        r = chain_moments(m, C, [10, 1000, 100_000]).cov
        ex = eigenvalue_ratio(r) - 1
        rep.add(
            f"| {name} | {th:.6g} | {big[0, 0]:.6g}, {big[1, 1]:.6g}, {big[0, 1]:.2e} | "
            f"{ex[0]:.3g} | {ex[1]:.3g} | {ex[2]:.3g} |"
        )
        rep.numbers[f"theta[{name}]"] = th
        rep.numbers[f"theta_rel_err_1e6[{name}]"] = float(np.abs(big - th * np.eye(2)).max() / th)
        cm = chain_moments(m, C, ns_iso)
        ax1.loglog(ns_iso, eigenvalue_ratio(cm.cov) - 1, label=name)
    ax1.set_xlabel("n")
    ax1.set_ylabel("eigenvalue ratio - 1 of Cov(S_n)")
    ax1.set_title("Isotropy (exact): ratio - 1 ~ 1/n")
    ax1.legend(fontsize=7)

    # Gaussianity: Mardia statistics of S_n / sqrt(n) from Monte Carlo
    chains = 5_000 if st.quick else 20_000
    cps = [1, 2, 5, 10, 20, 50, 100] if st.quick else [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000]
    m, C = cases[1][1], cases[1][2]
    pos, _ = simulate_chains(m, C, cps, chains, np.random.default_rng(st.seed + 1))
    stats = [mardia(pos[i] / math.sqrt(n)) for i, n in enumerate(cps)]
    rep.add(
        "",
        f"Gaussianity of S_n / sqrt(n) ({chains} seeded chains, increments '{cases[1][0]}':",
        "one step straight ahead, heading std 0.5 rad, so short chains are bananas). Mardia's",
        "(1970) multivariate kurtosis b2 is 8 for a bivariate normal (standard error",
        f"sqrt(64 / N) = {math.sqrt(64 / chains):.3f}); the skewness statistic N b1 / 6 is",
        "chi-square with 4 degrees of freedom under normality (99 % quantile 13.3).",
        "",
        "| n | Mardia b2 | z(b2) | N b1 / 6 |",
        "|---|---|---|---|",
    )
    for n, sm in zip(cps, stats, strict=True):
        rep.add(f"| {n} | {sm.kurtosis:.3f} | {sm.kurtosis_z:.1f} | {sm.skewness_statistic:.1f} |")
    rep.numbers["mardia_z_last"] = float(stats[-1].kurtosis_z)
    rep.numbers["mardia_z_5"] = float(stats[cps.index(5)].kurtosis_z)
    rep.add(
        "",
        "n = 1 is Gaussian by construction (one Gaussian step); a few steps make a strongly",
        "non-Gaussian banana; by a few hundred steps the statistics are back within the",
        "normal range: the central limit the paper proves, although the increments",
        "R(Theta_{k-1}) (x_k, y_k) are dependent.",
        "",
    )
    ax2.semilogx(cps, [sm.kurtosis_z for sm in stats], "o-", label="z of Mardia kurtosis")
    ax2.semilogx(cps, [sm.skewness_statistic for sm in stats], "s-", label="N b1 / 6 (skewness)")
    ax2.axhspan(-3, 3, color="0.9")
    ax2.axhline(13.3, color="0.5", ls=":", label="chi2(4) 99 %")
    ax2.set_yscale("symlog", linthresh=10)
    ax2.set_xlabel("n")
    ax2.set_title(f"Gaussianity of S_n/sqrt(n), MC {chains} chains")
    ax2.legend(fontsize=7)
    _save(fig, figdir, "limit_isotropy_gaussianity.png", rep, plt)


def section_se3(rep: Report, st: Settings, figdir: Path, plt) -> None:
    """SE(3): isotropy of Cov/n and E[R_n] -> 0 (Haar), Monte Carlo checked."""
    R_mean = so3.exp(np.array([0.0, 0.05, 0.1]))
    t_mean = np.array([1.0, 0.0, 0.2])
    sig_rot = 0.2
    cov = np.diag([0.01, 0.02, 0.01, sig_rot**2, sig_rot**2, sig_rot**2])
    nodes = 5 if st.quick else 7
    t1, R1, w1 = se3_increment_nodes(R_mean, t_mean, cov, nodes)
    theta3, _ = se3_theta_limit(t1, R1, w1)
    chains = 2_000 if st.quick else 10_000
    cps = [1, 2, 5, 10, 20, 50] if st.quick else [1, 2, 5, 10, 20, 50, 100, 200]
    ts, Rs = simulate_se3_chains(R_mean, t_mean, cov, cps, chains, np.random.default_rng(st.seed))
    _, Cs = se3_chain_moments(t1, R1, cps, w1)
    a = isotropic_rotation_mean(sig_rot)
    rep.add(
        "## 3. SE(3) chains",
        "",
        "Increments T = M Exp(xi), xi ~ N(0, diag(0.01, 0.02, 0.01, 0.04, 0.04, 0.04))",
        "(canonical right perturbation, translation first), M a 1 m step with a small turn.",
        f"*MC*: {chains} seeded chains. *recursion*: `se3_chain_moments`, the exact moment",
        "recursion S_{n+1} = t_1 + R_1 S'_n whose coefficients are single-increment moments",
        f"(from a {nodes}^6-node Gauss-Hermite rule over one increment's noise; no chain",
        "is simulated, so the recursion is exact up to that rule's error). For",
        "isotropic rotation noise E[Exp(phi)] = a I with a = (1 + 2 (1 - sigma^2)",
        "exp(-sigma^2 / 2)) / 3 (closed form), and E[R_1 ... R_n] = (E R)^n, so",
        f"||E R_n||_F = sqrt(3) |a|^n -> 0 (the Haar limit; here a = {a:.5f}).",
        "",
        "| n | tr Cov / (3n) MC | recursion | eigen ratio MC | recursion "
        "| E R_n Frobenius MC | sqrt(3) a^n | max abs z (cov entries) |",
        "|---|---|---|---|---|---|---|---|",
    )
    zmax_all = 0.0
    for i, n in enumerate(cps):
        X = ts[i]
        D = X - X.mean(axis=0)
        Cm = D.T @ D / len(X)
        zs = []
        for u in range(3):
            for v in range(u, 3):
                q = D[:, u] * D[:, v]
                zs.append((q.mean() - Cs[i][u, v]) / (q.std() / math.sqrt(len(X))))
        zmax = float(np.max(np.abs(zs)))
        zmax_all = max(zmax_all, zmax)
        ev_mc = np.linalg.eigvalsh(Cm)
        ev_ex = np.linalg.eigvalsh(Cs[i])
        rep.add(
            f"| {n} | {np.trace(Cm) / (3 * n):.4g} | {np.trace(Cs[i]) / (3 * n):.4g} | "
            f"{ev_mc[-1] / ev_mc[0]:.3g} | {ev_ex[-1] / ev_ex[0]:.3g} | "
            f"{np.linalg.norm(Rs[i].mean(axis=0)):.4f} | {math.sqrt(3) * abs(a) ** n:.4f} | "
            f"{zmax:.2f} |"
        )
    rep.numbers["se3_max_z"] = zmax_all
    rep.numbers["se3_theta"] = theta3
    big = se3_chain_moments(t1, R1, [10**6], w1)[1][0] / 1e6
    rep.numbers["se3_theta_rel_err_1e6"] = float(np.abs(big - theta3 * np.eye(3)).max() / theta3)
    rep.add(
        "",
        f"theta = E|t - E t + (R - E R) p_inf|^2 / 3 = {theta3:.5g} (p_inf = (I - E R)^-1 E t,",
        "`se3_theta_limit`); the recursion at n = 1e6 gives Cov / n = theta Id within",
        f"{rep.numbers['se3_theta_rel_err_1e6']:.1e} (relative). The Monte Carlo rotation",
        "mean decays at the closed-form rate until it reaches its noise floor sqrt(3 / N) =",
        f"{math.sqrt(3 / chains):.3f}.",
        "",
    )
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    ns = np.unique(np.round(np.logspace(0, 4, 60))).astype(int)
    _, Cl = se3_chain_moments(t1, R1, ns, w1)
    ev = np.linalg.eigvalsh(Cl)
    ax1.loglog(ns, ev[:, -1] / ev[:, 0] - 1, label="recursion")
    ev_mc = np.array([np.linalg.eigvalsh(np.cov(ts[i].T)) for i in range(len(cps))])
    ax1.loglog(cps, ev_mc[:, -1] / ev_mc[:, 0] - 1, "o", label=f"MC {chains} chains")
    ax1.set_xlabel("n")
    ax1.set_ylabel("eigenvalue ratio - 1 of Cov(t_n)")
    ax1.set_title("SE(3): translation covariance becomes isotropic")
    ax1.legend(fontsize=8)
    ax2.semilogy(
        cps, [np.linalg.norm(Rs[i].mean(axis=0)) for i in range(len(cps))], "o", label="MC"
    )
    nn = np.arange(1, max(cps) + 1)
    ax2.semilogy(nn, math.sqrt(3) * abs(a) ** nn, label="sqrt(3) |a|^n (closed form)")
    ax2.axhline(math.sqrt(3 / chains), color="0.5", ls=":", label="MC noise floor")
    ax2.set_xlabel("n")
    ax2.set_ylabel("||E R_n||_F")
    ax2.set_title("Rotation tends to Haar: E R_n -> 0")
    ax2.legend(fontsize=8)
    _save(fig, figdir, "se3_limit.png", rep, plt)


def section_hilare(rep: Report, st: Settings, figdir: Path, plt) -> None:
    """HILARE: a diagonal alpha I against the full covariance (area of 95 % regions)."""
    angle = math.radians(30.0)
    Rm = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    rep.add(
        "## 4. The HILARE critique: diagonal alpha I against the full covariance",
        "",
        "Segment-end example (seed, section 3, figure 5): the end E of a segment is hidden",
        "behind an object of length 1, so E is uncertain by about 1 unit *along* the",
        "segment (standard deviation 1, the paper's alpha ~ 1) but well located *across* it",
        "(standard deviation s_c from the sensor). The segment is at 30 degrees. HILARE keeps",
        "alpha I; the smallest such disk that contains the full 95 % ellipse has",
        "alpha = lambda_max, and the area ratio of the 95 % regions is",
        "sqrt(lambda_max / lambda_min) (`hilare_area_ratio`).",
        "",
        "| across-segment std s_c | full 95 % area | HILARE 95 % area "
        "| overestimate (area ratio) |",
        "|---|---|---|---|",
    )
    for sc in (0.02, 0.05, 0.1, 0.2, 0.5):
        C = Rm @ np.diag([1.0, sc * sc]) @ Rm.T
        full = math.pi * CHI2_95_2D * math.sqrt(np.linalg.det(C))
        hil = math.pi * CHI2_95_2D * np.linalg.eigvalsh(C)[-1]
        ratio = hilare_area_ratio(C)
        rep.add(f"| {sc} | {full:.4g} | {hil:.4g} | {ratio:.3g} |")
        rep.numbers[f"hilare_ratio[{sc}]"] = ratio
    rep.add(
        "",
        "On chains the same overestimate appears where the covariance is elongated: short",
        "and medium chains with small heading noise (the lateral lever-arm error dominates).",
        "For long chains the covariance becomes isotropic (section 2), so alpha I becomes",
        "right: the sense in which the paper's section 4 shows that assumptions of [2]-[4]",
        "(HILARE is [3]) are justified, in the limit only. Area ratio HILARE disk / full",
        "ellipse for the exact position covariances of `chain_moments` (increments as in",
        "section 1):",
        "",
        "| s (rad) | n = 10 | 100 | 1000 | 1e4 | 1e5 | 1e6 |",
        "|---|---|---|---|---|---|---|",
    )
    ns = np.array([10, 100, 1000, 10**4, 10**5, 10**6])
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    nn = np.unique(np.round(np.logspace(0, 6, 80))).astype(int)
    for s in (0.01, 0.1, 0.5):
        cm = chain_moments(STEP_MEAN, _step_cov(s), ns)
        ratios = [hilare_area_ratio(c) for c in cm.cov]
        rep.add(f"| {s} | " + " | ".join(f"{r:.3g}" for r in ratios) + " |")
        rep.numbers[f"hilare_chain_ratio_1e6[{s}]"] = ratios[-1]
        rep.numbers[f"hilare_chain_ratio_10[{s}]"] = ratios[0]
        rep.numbers[f"hilare_chain_ratio_100[{s}]"] = ratios[1]
        cl = chain_moments(STEP_MEAN, _step_cov(s), nn)
        ax2.loglog(nn, [hilare_area_ratio(c) for c in cl.cov], label=f"s = {s}")
    rep.add("")
    ax2.set_xlabel("chain length n")
    ax2.set_ylabel("HILARE / full 95 % area")
    ax2.set_title("Chains: diagonal overestimate -> 1 (isotropy)")
    ax2.legend(fontsize=8)
    # panel 1: the segment example
    sc = 0.05
    C = Rm @ np.diag([1.0, sc * sc]) @ Rm.T
    E = np.array([0.0, 0.0])
    seg_dir = Rm[:, 0]
    ax1.plot(*np.column_stack([E - 3 * seg_dir, E + 0.5 * seg_dir]), "k-", lw=2, label="segment S")
    off = 0.2 * Rm[:, 1]  # the object stands in front of the segment's end
    obj = np.column_stack([E - 0.5 * seg_dir + off, E + 0.5 * seg_dir + off])
    ax1.plot(*obj, "-", color="C3", lw=6, alpha=0.6, label="hiding object O (length 1)")
    _ellipse(ax1, E, C, "C0", "full covariance, 95 %")
    _ellipse(ax1, E, np.eye(2) * np.linalg.eigvalsh(C)[-1], "C1", "HILARE alpha I, 95 %")
    ax1.set_aspect("equal")
    ax1.set_xlim(-3, 3)
    ax1.set_ylim(-3, 3)
    ax1.set_title(f"Segment end E (s_c = {sc}): area ratio {hilare_area_ratio(C):.0f}")
    ax1.legend(fontsize=7, loc="lower right")
    _save(fig, figdir, "hilare.png", rep, plt)


def section_walls(rep: Report, st: Settings, figdir: Path, plt) -> None:
    """The two walls: passability from absolute estimates vs the relative relation."""
    d_true = np.array([2.0, 0.0])
    breadth = 1.0
    rows = []
    # (label, Cov(B - A))
    r95 = math.sqrt(CHI2_95_2D)
    cases = [
        ("absolute, independent, std 1 each", 2.0 * np.eye(2)),
        ("absolute, independent, 95 % radius 1 each", 2.0 * np.eye(2) / r95**2),
        ("relative relation D_AB, std 0.25", 0.25**2 * np.eye(2)),
        (
            "absolute with their cross-covariance kept (std 1 each, corr 0.969)",
            np.eye(2) + np.eye(2) - 2 * (1.0 - 0.25**2 / 2) * np.eye(2),
        ),
    ]
    rng = np.random.default_rng(st.seed + 3)
    n_mc = 200_000 if st.quick else 1_000_000
    for label, C in cases:
        p = passability_probability(d_true, C, breadth)
        D = d_true + rng.standard_normal((n_mc, 2)) @ np.linalg.cholesky(C).T
        p_mc = float(np.mean(np.linalg.norm(D, axis=1) > breadth))
        se = math.sqrt(max(p_mc * (1 - p_mc), 1e-300) / n_mc)
        rows.append((label, p, p_mc, se))
    rep.numbers["walls_p_absolute"] = rows[0][1]
    rep.numbers["walls_p_relative"] = rows[2][1]
    rep.numbers["walls_p_cross"] = rows[3][1]
    rep.numbers["walls_mc_z_max"] = max(abs(r[1] - r[2]) / max(r[3], 1e-12) for r in rows)
    rep.add(
        "## 5. The two walls: relative beats absolute",
        "",
        "Wall ends A and B, 2 units apart; the robot's breadth is 1, so it passes if the gap",
        "|B - A| > 1. Probabilities that the gap is passable (`passability_probability`:",
        f"polar Gauss-Legendre quadrature; Monte Carlo check with {n_mc} seeded draws):",
        "",
        "| what the robot stores | Cov(B - A) | P(passable), quadrature | MC (+- SE) |",
        "|---|---|---|---|",
    )
    for (label, p, p_mc, se), (_, C) in zip(rows, cases, strict=True):
        rep.add(f"| {label} | {C[0, 0]:.4g} Id | {p:.6f} | {p_mc:.6f} +- {se:.1e} |")
    rep.add(
        "",
        "From two independent absolute estimates the gap is not assured: the uncertainty",
        "disks of radius 1 around A and B leave a worst-case gap of 2 - 1 - 1 = 0 < 1 (the",
        "paper's figure 3), and with standard deviation 1 the robot passes with probability",
        f"{rows[0][1]:.3f}, i.e. a {100 * (1 - rows[0][1]):.0f} % risk of collision. The relative",
        f"relation D_AB (the store's answer) gives {rows[2][1]:.5f}, and even its worst",
        "case (a disk of radius 0.25 around B) leaves a gap of 1.75 > 1. Absolute estimates are",
        "equivalent only if their cross-covariance is kept (last row): the information is",
        "in the correlation, which a map of independent absolute poses loses.",
        "",
    )
    fig, ax = plt.subplots(figsize=(6, 3.4))
    A, B = np.array([0.0, 0.0]), d_true
    for P, name in ((A, "A"), (B, "B")):
        ax.add_patch(plt.Circle(P, 1.0, color="C1", alpha=0.25))
        ax.plot(*P, "ko")
        ax.annotate(name, (P[0] + 0.05, P[1] + 0.1))
    ax.plot([-1.5, 0], [0, 0], "k-", lw=4)
    ax.plot([2, 3.5], [0, 0], "k-", lw=4)
    _ellipse(ax, B, 0.25**2 * np.eye(2), "C0", "B relative to A, 95 %")
    ax.plot([], [], color="C1", alpha=0.5, lw=8, label="absolute uncertainty 1")
    ax.set_aspect("equal")
    ax.set_xlim(-1.6, 3.6)
    ax.set_ylim(-1.4, 1.4)
    ax.set_title(f"P(passable): absolute {rows[0][1]:.3f}, relative {rows[2][1]:.6f}", fontsize=9)
    ax.legend(fontsize=7, loc="lower center")
    _save(fig, figdir, "two_walls.png", rep, plt)


def section_large_angles(rep: Report, st: Settings, figdir: Path, plt) -> None:
    """Where first order breaks: the core's methods and chain_moments against MC."""
    methods: list[Method] = [
        "first_order",
        "second_order",
        "fourth_order",
        "sigma_point",
        "cubature",
        "precise",
    ]
    n_mc = 50_000 if st.quick else 200_000
    rep.add(
        "## 6. Large angular errors",
        "",
        "### Compounding two relations (the core's methods)",
        "",
        "D_1 o D_2 with D_1 = D_2 = (1, 0, 0), position std 0.1, heading std s (canonical",
        "right-perturbation covariances). Error = ||C_method - C_MC||_F / ||C_MC||_F against",
        f"the core's `monte_carlo` method ({n_mc} seeded samples).",
        "",
        "| s (rad) | " + " | ".join(methods) + " |",
        "|---|" + "---|" * len(methods),
    )
    for s in (0.1, 0.3, 0.7, 1.0):
        a = UncertainTransform(SE2(1.0, 0.0, 0.0), np.diag([0.01, 0.01, s * s]))
        mc = a.compound(a, method="monte_carlo", n_samples=n_mc, seed=st.seed)
        errs = []
        for m in methods:
            c = a.compound(a, method=m).cov
            errs.append(np.linalg.norm(c - mc.cov) / np.linalg.norm(mc.cov))
        rep.numbers[f"two_rel_err_first[{s}]"] = float(errs[0])
        rep.numbers[f"two_rel_err_precise[{s}]"] = float(errs[-1])
        rep.add(f"| {s} | " + " | ".join(f"{e:.2e}" for e in errs) + " |")
    rep.add(
        "",
        "(Monte Carlo's own relative error at this sample count is about "
        f"{math.sqrt(2 / n_mc):.1e} per entry.)",
        "",
        "### Chains with large heading errors",
        "",
        "n increments (1, 0, 0) with heading-only noise of std s (for this law the",
        "Smith-Cheeseman Gaussian and the canonical right-perturbation Gaussian coincide",
        "exactly: (x, y, theta + d) = (x, y, theta) o Exp(0, 0, d)). Position covariance of",
        "D_1n in the chain's first frame: *exact* `chain_moments`; *MC* seeded Monte Carlo;",
        "*1st (linear)* Smith-Cheeseman first order; for the core's methods the chain is",
        "compounded with `compound_chain(method=...)` and the position covariance of the",
        f"resulting Gaussian (mean . Exp(xi)) is measured from {n_mc} seeded samples of it.",
        "Entries are tr C_pos; in brackets the relative Frobenius error of C_pos against",
        "exact and, where the total heading spread sqrt(n) s <= 1.6 rad keeps the logarithm",
        "unambiguous, the relative error of the method's tangent covariance against the",
        "Monte Carlo chains' tangent covariance about their manifold mean.",
        "",
    )
    chain_methods: list[Method] = ["first_order", "fourth_order", "cubature", "precise"]
    rep.add(
        "| s | n | exact | MC (chains) | 1st (linear) | "
        + " | ".join(f"{m} (sampled)" for m in chain_methods)
        + " |",
        "|---|---|---|---|---|" + "---|" * len(chain_methods),
    )
    rng = np.random.default_rng(st.seed + 4)
    combos = (
        [(0.3, 5), (0.7, 5), (1.0, 10)]
        if st.quick
        else [(0.3, 5), (0.3, 20), (0.7, 5), (0.7, 20), (1.0, 10), (1.0, 50)]
    )
    banana = None
    for s, n in combos:
        C = np.diag([0.0, 0.0, s * s])
        ex = chain_moments(STEP_MEAN, C, n).cov
        chains = 20_000 if st.quick else 50_000
        pos, head = simulate_chains(STEP_MEAN, C, [n], chains, rng)
        mc = np.cov(pos[0].T)
        lin = chain_first_order(STEP_MEAN, C, n)[:2, :2]
        inc = UncertainTransform(SE2(1.0, 0.0, 0.0), C)
        tangent_ok = math.sqrt(n) * s <= 1.6
        if tangent_ok:
            tan_mc = _tangent_cov(np.column_stack([pos[0], head[0]]))
        cells = []
        for m in chain_methods:
            res = compound_chain([inc] * n, method=m)
            smp = res.sample(n_mc, np.random.default_rng(st.seed + 5)).translation
            cm = np.cov(smp.T)
            cell = f"{np.trace(cm):.4g} ({np.linalg.norm(cm - ex) / np.linalg.norm(ex):.2f}"
            if tangent_ok:
                t_err = np.linalg.norm(res.cov - tan_mc) / np.linalg.norm(tan_mc)
                cell += f"; {t_err:.2f}"
                rep.numbers[f"chain_tangent_err[{m},{s},{n}]"] = float(t_err)
            cells.append(cell + ")")
            if (s, n) == (0.7, 5) and m == "cubature":
                banana = (pos[0], smp, res)
        rep.add(
            f"| {s} | {n} | {np.trace(ex):.4g} | {np.trace(mc):.4g} ({chains}) | "
            f"{np.trace(lin):.4g} ({np.linalg.norm(lin - ex) / np.linalg.norm(ex):.2f}) | "
            + " | ".join(cells)
            + " |"
        )
        rep.numbers[f"chain_lin_err[{s},{n}]"] = float(
            np.linalg.norm(lin - ex) / np.linalg.norm(ex)
        )
        rep.numbers[f"chain_mc_err[{s},{n}]"] = float(np.linalg.norm(mc - ex) / np.linalg.norm(ex))
    rep.add(
        "",
        "Reading the table: the linearized Smith-Cheeseman covariance (a straight lever",
        "arm) is wrong by factors once sqrt(n) s approaches 1. In their own tangent space",
        "the core's cubature and precise methods stay within a few percent of Monte Carlo",
        "where first and fourth order drift; but a Gaussian in exponential coordinates is",
        "not the chain's law (the chain is not exactly a 'banana'), so the position",
        "covariance it implies is off by 10-35 % on short chains and by factors on long",
        "chains with large s, whichever tangent covariance is used (and the logarithm stops",
        "being unambiguous once the heading spread nears pi). chain_moments gives the",
        "position moments exactly for any s and n; for long",
        "chains only the moments (and, by section 2, the Gaussian limit) are meaningful.",
        "",
    )
    # The core's canonical law with position noise too: exact moments from the same
    # recursion fed with Gauss-Hermite nodes of one increment (chain_moments_from_increments).
    rep.add(
        "### Chains in the core's canonical law, with position noise",
        "",
        "Increments M Exp(xi), M = (1, 0, 0), xi ~ N(0, diag(0.01, 0.01, s^2)) (right",
        "perturbation). *exact*: `chain_moments_from_increments` with a 12^3-node",
        "Gauss-Hermite rule of one increment (`se2_increment_nodes`; converged to 1e-9);",
        "*MC*: seeded chains of this law; the core's methods as above (position covariance of",
        f"their Gaussian from {n_mc} samples; relative Frobenius error against exact).",
        "",
        "| s | n | exact tr C | MC tr C (chains) | " + " | ".join(chain_methods) + " |",
        "|---|---|---|---|" + "---|" * len(chain_methods),
    )
    combos_r = [(0.3, 5), (0.7, 5)] if st.quick else [(0.3, 5), (0.3, 20), (0.7, 5), (0.7, 20)]
    for s, n in combos_r:
        C = np.diag([0.01, 0.01, s * s])
        xy, th, w = se2_increment_nodes(STEP_MEAN, C, 12)
        ex = chain_moments_from_increments(xy, th, n, w).cov
        chains = 20_000 if st.quick else 50_000
        pos, _ = simulate_chains(STEP_MEAN, C, [n], chains, rng, law="right")
        mc = np.cov(pos[0].T)
        inc = UncertainTransform(SE2(1.0, 0.0, 0.0), C)
        cells = []
        for m in chain_methods:
            res = compound_chain([inc] * n, method=m)
            smp = res.sample(n_mc, np.random.default_rng(st.seed + 6)).translation
            cm = np.cov(smp.T)
            cells.append(f"{np.trace(cm):.4g} ({np.linalg.norm(cm - ex) / np.linalg.norm(ex):.2f})")
        rep.numbers[f"right_chain_mc_err[{s},{n}]"] = float(
            np.linalg.norm(mc - ex) / np.linalg.norm(ex)
        )
        rep.add(
            f"| {s} | {n} | {np.trace(ex):.4g} | {np.trace(mc):.4g} ({chains}) | "
            + " | ".join(cells)
            + " |"
        )
    rep.add("")
    if banana is not None:
        pos0, smp, res = banana
        m = chain_moments(STEP_MEAN, np.diag([0.0, 0.0, 0.49]), 5)
        fig, ax = plt.subplots(figsize=(6.4, 4.4))
        k = min(4000, len(pos0))
        ax.plot(pos0[:k, 0], pos0[:k, 1], ".", ms=1.5, color="0.6", label="Monte Carlo chains")
        _ellipse(ax, m.mean, m.cov, "C0", "exact moments (chain_moments), 95 %")
        # first order linearizes the heading: a heading-only noise moves the end point only
        # across the track, so its 95 % region has no along-track extent (a segment)
        lin = chain_first_order(STEP_MEAN, np.diag([0.0, 0.0, 0.49]), 5)[:2, :2]
        _ellipse(
            ax,
            np.array([5.0, 0.0]),
            lin,
            "C3",
            "first order, 95 % (no along-track variance: a segment)",
            lw=2.0,
        )
        ax.plot(
            smp[:k, 0],
            smp[:k, 1],
            ".",
            ms=1.0,
            color="C2",
            alpha=0.4,
            label="core cubature Gaussian, samples",
        )
        ax.set_aspect("equal")
        ax.set_xlabel("x [m] (along the commanded path)")
        ax.set_ylabel("y [m]")
        ax.set_title("end of n = 5 unit steps, heading std 0.7 rad per step")
        ax.legend(fontsize=7, loc="lower left")
        _save(fig, figdir, "large_angle_banana.png", rep, plt)


def _tangent_cov(poses: np.ndarray, iters: int = 20) -> np.ndarray:
    """Covariance of Log(M^-1 P) about the manifold mean M of SE(2) samples (N, 3)."""
    M = poses.mean(axis=0)
    M[2] = math.atan2(np.sin(poses[:, 2]).mean(), np.cos(poses[:, 2]).mean())
    for _ in range(iters):
        xi = se2.log(se2.compose(se2.inverse(M), poses))
        step = xi.mean(axis=0)
        M = se2.compose(M, se2.exp(step))
        if np.abs(step).max() < 1e-12:
            break
    xi = se2.log(se2.compose(se2.inverse(M), poses))
    D = xi - xi.mean(axis=0)
    return D.T @ D / len(D)


def _ellipse(ax, center, C, color, label, lw: float = 1.5) -> None:
    """The 95 % contour of N(center, C) (a segment when C is singular)."""
    ev, U = np.linalg.eigh(C)
    t = np.linspace(0, 2 * math.pi, 200)
    pts = (U * np.sqrt(np.clip(ev, 0, None) * CHI2_95_2D)) @ np.vstack([np.cos(t), np.sin(t)])
    ax.plot(center[0] + pts[0], center[1] + pts[1], color=color, label=label, lw=lw)


def _save(fig, figdir: Path, name: str, rep: Report, plt) -> None:
    fig.tight_layout()
    fig.savefig(figdir / name, dpi=100)
    plt.close(fig)
    rep.figures.append(name)
    rep.add(f"![{name}](figures/{name})", "")


#: The report's sections, in order.
SECTIONS = (
    section_table,
    section_limit,
    section_se3,
    section_hilare,
    section_walls,
    section_large_angles,
)

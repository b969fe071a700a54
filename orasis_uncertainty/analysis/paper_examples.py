"""The paper's examples as functions: HILARE's isotropic bound and the passability of a gap
(Schott, sections 3-4). Used by the report (:mod:`.chain_report`), which re-exports them.
"""

from __future__ import annotations

import math

import numpy as np

from orasis_uncertainty.uncertainty.statistics import chi2_quantile

__all__ = ["CHI2_95_2D", "hilare_area_ratio", "passability_probability"]

CHI2_95_2D = chi2_quantile(0.95, 2)  # 5.991: the 95 % ellipse is x^T C^-1 x <= 5.991


def hilare_area_ratio(cov: object) -> float:
    """Area of HILARE's 95 % disk over the full covariance's 95 % ellipse.

    HILARE (Chatila & Laumond 1985, as criticized by the paper) keeps ``alpha I`` with equal
    x, y variances. The smallest such disk containing the full 95 % ellipse has
    ``alpha = lambda_max`` (the paper's ``alpha ~ 1``); both regions are scaled by the same
    chi-square quantile, so the ratio is ``lambda_max / sqrt(lambda_1 lambda_2)`` =
    ``sqrt(lambda_max / lambda_min)``.
    """
    C = np.asarray(cov, dtype=np.float64)
    if C.shape != (2, 2) or not np.isfinite(C).all():
        raise ValueError(f"cov: expected a finite (2, 2) covariance, got shape {C.shape}")
    ev = np.linalg.eigvalsh(0.5 * (C + C.T))
    if ev[0] <= 0:
        raise ValueError("cov: covariance must be positive definite for an area ratio")
    return float(ev[1] / math.sqrt(ev[0] * ev[1]))


def passability_probability(mean: object, cov: object, breadth: float) -> float:
    """``P(|D| > breadth)`` for a 2-D Gaussian gap vector ``D ~ N(mean, cov)``.

    The complement (the gap too narrow: D inside the disk of radius ``breadth``) is
    integrated in polar coordinates with a Gauss-Legendre rule in the radius and the
    trapezoidal rule (spectrally accurate for periodic integrands) in the angle.
    """
    m = np.asarray(mean, dtype=np.float64)
    C = np.asarray(cov, dtype=np.float64)
    if m.shape != (2,) or C.shape != (2, 2) or breadth <= 0:
        raise ValueError("mean/cov/breadth: expected (2,), (2, 2) and breadth > 0")
    info = np.linalg.inv(C)
    norm = 1.0 / (2 * math.pi * math.sqrt(np.linalg.det(C)))
    x, w = np.polynomial.legendre.leggauss(200)
    r = 0.5 * breadth * (x + 1.0)
    wr = 0.5 * breadth * w
    phi = np.linspace(0.0, 2 * math.pi, 400, endpoint=False)
    P = np.stack([np.outer(r, np.cos(phi)), np.outer(r, np.sin(phi))], axis=-1) - m
    q = np.einsum("...i,ij,...j->...", P, info, P)
    inside = norm * np.sum(wr[:, None] * r[:, None] * np.exp(-0.5 * q)) * (2 * math.pi / phi.size)
    return float(1.0 - inside)

"""Figures for the demo and the MRCLAM replay (matplotlib, an optional dependency; Agg backend).

One layout for both: left, the trajectories (truth, dead reckoning, estimate) and the
beacons (estimate with its 95 % covariance ellipse, against the true position); right, the
mean NEES of the beacons over time with its two-sided chi-square 95 % band. All inputs are
plain arrays in one (world) frame; the callers align their estimates first.

Install with ``pip install .[plot]`` (requirements/plot.txt); importing this module without
matplotlib raises ImportError with that hint.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from orasis_uncertainty.uncertainty.statistics import chi2_quantile, nees_band

__all__ = [
    "BeaconPlot",
    "MapFigure",
    "dataset_title",
    "ellipse_points",
    "map_figure",
    "pyplot",
    "readable_log_ticks",
    "replay_figure",
]


def pyplot():
    """matplotlib.pyplot on the Agg backend; ImportError naming the install when it is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "plotting needs matplotlib: pip install '.[plot]' (requirements/plot.txt)"
        ) from exc
    return plt


def ellipse_points(
    mean: np.ndarray, cov: np.ndarray, probability: float = 0.95, n: int = 72
) -> np.ndarray:
    """(n, 2) points of the ``probability`` contour of a 2-D Gaussian."""
    k = math.sqrt(chi2_quantile(probability, 2))
    w, v = np.linalg.eigh(0.5 * (np.asarray(cov) + np.asarray(cov).T))
    w = np.sqrt(np.clip(w, 0.0, None))
    a = np.linspace(0.0, 2.0 * np.pi, n)
    circle = np.stack([np.cos(a), np.sin(a)], axis=1)
    return np.asarray(mean) + k * (circle * w) @ v.T


@dataclass
class BeaconPlot:
    name: str
    estimate: np.ndarray  # (2,)
    cov: np.ndarray  # (2, 2)
    truth: np.ndarray | None = None


@dataclass
class MapFigure:
    """Everything one figure shows (world frame, metres)."""

    title: str
    beacons: list[BeaconPlot]
    truth_path: np.ndarray | None = None  # (n, 2)
    dead_reckoning_path: np.ndarray | None = None
    estimate_path: np.ndarray | None = None
    nees_t: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (m,) s
    nees_mean: np.ndarray = field(default_factory=lambda: np.zeros(0))  # mean NEES at nees_t
    nees_count: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))  # beacons
    nees_dof: int = 2
    note: str = ""
    # the 95 % band of the final mean NEES when the beacons share an error (drawn at the end)
    shared_band: tuple[float, float] | None = None


def dataset_title(dataset: str | Path) -> str:
    """``MRCLAM dataset 6`` for a folder named ``MRCLAM_Dataset6`` (other names as they are,
    prefixed ``MRCLAM`` once)."""
    name = Path(str(dataset)).name
    m = re.fullmatch(r"(?i)mrclam[_ -]?dataset[_ -]?(\d+)", name)
    if m:
        return f"MRCLAM dataset {int(m.group(1))}"
    return name if name.upper().startswith("MRCLAM") else f"MRCLAM {name}"


def readable_log_ticks(axis) -> None:
    """Ticks of a log axis at 1, 2 and 5 times the powers of ten, labelled as plain numbers
    (0.05, 0.1, 0.2, ..., 10) instead of powers of ten."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    axis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    axis.set_minor_formatter(NullFormatter())


def map_figure(fig_data: MapFigure, path: str | Path, dpi: int = 90) -> Path:
    """Write the two-panel PNG to ``path`` and return the path."""
    plt = pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 5.4), gridspec_kw={"width_ratios": [1.2, 1]})
    for data, style, label in (
        (fig_data.truth_path, {"color": "0.55", "lw": 1.0}, "truth"),
        (
            fig_data.dead_reckoning_path,
            {"color": "tab:orange", "lw": 0.8, "ls": "--"},
            "dead reckoning",
        ),
        (fig_data.estimate_path, {"color": "tab:blue", "lw": 0.9}, "estimate"),
    ):
        if data is not None and len(data):
            ax.plot(data[:, 0], data[:, 1], label=label, **style)
    first = True
    for b in fig_data.beacons:
        ring = ellipse_points(b.estimate, b.cov)
        ax.plot(
            ring[:, 0], ring[:, 1], color="tab:red", lw=0.8, label="95 % ellipse" if first else None
        )
        ax.plot(*b.estimate, "o", color="tab:red", ms=3, label="beacon estimate" if first else None)
        if b.truth is not None:
            ax.plot(*b.truth, "kx", ms=6, mew=1.2, label="beacon truth" if first else None)
            ax.plot([b.truth[0], b.estimate[0]], [b.truth[1], b.estimate[1]], color="k", lw=0.5)
        ax.annotate(
            b.name.replace("landmark_", "L").replace("beacon_", "B"),
            b.estimate,
            fontsize=6,
            xytext=(3, 3),
            textcoords="offset points",
        )
        first = False
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title(fig_data.title, fontsize=10)
    if fig_data.nees_t.size:
        t = fig_data.nees_t
        bx.plot(t, fig_data.nees_mean, color="tab:blue", lw=1.0, label="mean NEES of the beacons")
        lo = np.array(
            [nees_band(fig_data.nees_dof, max(int(c), 1))[0] for c in fig_data.nees_count]
        )
        hi = np.array(
            [nees_band(fig_data.nees_dof, max(int(c), 1))[1] for c in fig_data.nees_count]
        )
        bx.fill_between(
            t, lo, hi, color="tab:green", alpha=0.2, label="chi-square 95 % band, independent"
        )
        bx.axhline(fig_data.nees_dof, color="tab:green", lw=0.8, ls=":")
        if fig_data.shared_band is not None:
            lo_s, hi_s = fig_data.shared_band
            bx.plot(
                [t[-1], t[-1]],
                [lo_s, hi_s],
                color="tab:purple",
                lw=1.5,
                marker="_",
                markersize=10,
                label="final 95 % band, shared errors",
            )
        bx.set_yscale("log")
        readable_log_ticks(bx.yaxis)
        bx.set_xlabel("time [s]")
        bx.set_ylabel(f"NEES ({fig_data.nees_dof} dof)")
        bx.legend(fontsize=7, loc="upper left")
        bx.grid(True, which="both", lw=0.3)
    else:
        bx.text(0.5, 0.5, "no NEES history", ha="center", va="center", transform=bx.transAxes)
    if fig_data.note:
        bx.set_title(fig_data.note, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def replay_figure(result, summary: dict, path: str | Path) -> Path:
    """The figure of one MRCLAM replay (``ros.replay.ReplayResult`` and its summary)."""
    from orasis_uncertainty.evaluation import metrics as ev

    s = result.stream
    anchor = s.anchor_pose
    errors = ev.beacon_errors(result.beacons, s.truth, anchor)
    beacons = [BeaconPlot(e.name, e.estimate, e.cov, e.truth) for e in errors]
    step = max(1, s.track_t.size // 4000)
    dr = ev.align_points(anchor, s.track_pose[::step, :2])
    est = None
    if result.trajectory.size:
        est = ev.align_points(anchor, result.trajectory[:, 1:3])
    gt = s.groundtruth[:: max(1, s.groundtruth.shape[0] // 4000), 1:3]
    nees_t, nees_mean, nees_count = [], [], []
    for stamp, snapshot in result.history:
        errs = ev.beacon_errors(snapshot, s.truth, anchor)
        if errs:
            nees_t.append(stamp - s.t0)
            nees_mean.append(float(np.mean([e.nees for e in errs])))
            nees_count.append(len(errs))
    band = summary.get("nees_band", [math.nan, math.nan])
    note = (
        f"landmark RMSE {summary['landmark_rmse_m']:.2f} m, inter-landmark "
        f"{summary['interlandmark_rmse_m']:.2f} m, "
        f"dead reckoning {summary['dead_reckoning_rmse_m']:.2f} m, "
        f"{summary['landmarks_seen']} landmarks"
    )
    if "nees_band_shared" in summary:
        shared = summary["nees_band_shared"]
        note += (
            f"\nmean NEES {summary['mean_nees']:.2f}: {summary.get('nees_verdict', 'none')} the "
            f"95 % band {shared[0]:.2f}-{shared[1]:.2f} (shared placement error)"
        )
    else:
        note += f"\nmean NEES {summary['mean_nees']:.2f} (band {band[0]:.2f}-{band[1]:.2f})"
    floors = []  # one short line: the title must fit above the NEES panel
    if "placement_floor_m" in summary:
        floors.append(f"placement floor {summary['placement_floor_m']:.2f} m")
    if "batch_reference" in summary:
        floors.append(f"batch optimum {summary['batch_reference']['landmark_rmse_m']:.2f} m")
    if floors:
        note += "\n" + ", ".join(floors)
    return map_figure(
        MapFigure(
            title=f"{dataset_title(s.options.dataset)}, robot {s.options.robot} ({result.mode})",
            beacons=beacons,
            truth_path=gt,
            dead_reckoning_path=dr,
            estimate_path=est,
            nees_t=np.array(nees_t),
            nees_mean=np.array(nees_mean),
            nees_count=np.array(nees_count, dtype=int),
            note=note,
            shared_band=tuple(summary["nees_band_shared"])
            if "nees_band_shared" in summary
            else None,
        ),
        path,
    )

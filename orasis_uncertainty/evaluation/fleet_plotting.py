"""The cooperative replay's figure: every robot's trajectory and the shared map (matplotlib)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from orasis_uncertainty.evaluation.plotting import dataset_title, ellipse_points, pyplot

__all__ = ["fleet_figure"]

_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink")


def fleet_figure(fleet: Any, summary: dict[str, Any], path: str | Path, dpi: int = 90) -> Path:
    """Write the figure of a cooperative replay (``apps.replay_fleet.run_fleet_offline``'s
    summary of ``fleet``, a ``FleetStream``) to ``path``: left, in the world frame, each
    robot's estimated trajectory (its ground truth thin and grey) and the shared landmarks
    with their 95 % ellipses and the truth; right, per robot the landmark RMSE against its
    single figures (trajectory RMSE, dead reckoning RMSE)."""
    plt = pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 5.6), gridspec_kw={"width_ratios": [1.3, 1]})
    for i, r in enumerate(fleet.robots):
        color = _COLORS[i % len(_COLORS)]
        gt = fleet.streams[r].groundtruth
        step = max(1, gt.shape[0] // 3000)
        ax.plot(gt[::step, 1], gt[::step, 2], color="0.7", lw=0.6)
        t, world = summary["_trajectories"][r]
        if t.size:
            ax.plot(world[:, 0], world[:, 1], color=color, lw=0.8, label=f"robot {r}")
    names, means, cov = summary["_map"]
    truth = fleet.truth
    for k, n in enumerate(names):
        block = cov[2 * k : 2 * k + 2, 2 * k : 2 * k + 2]
        ring = ellipse_points(means[k], block)
        ax.plot(ring[:, 0], ring[:, 1], color="tab:red", lw=0.8, label="95 %" if k == 0 else None)
        ax.plot(*means[k], "o", color="tab:red", ms=3)
        if n in truth:
            ax.plot(*truth[n], "kx", ms=6, mew=1.2, label="landmark truth" if k == 0 else None)
        ax.annotate(
            n.replace("landmark_", "L"), means[k], fontsize=6, xytext=(3, 3),
            textcoords="offset points",
        )  # fmt: skip
    ax.plot([], [], color="0.7", lw=0.6, label="ground truth")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m] (world)")
    ax.set_ylabel("y [m]")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title(
        f"{dataset_title(fleet.options.dataset)}, robots "
        f"{','.join(map(str, fleet.robots))} (cooperative, {summary['mode']})",
        fontsize=10,
    )
    per = summary["per_robot"]
    keys = list(per)
    xs = np.arange(len(keys))
    width = 0.27
    for j, (field, label) in enumerate(
        (
            ("landmark_rmse_m", "landmark RMSE"),
            ("robot_rmse_m", "trajectory RMSE"),
            ("dead_reckoning_rmse_m", "dead reckoning RMSE"),
        )
    ):
        bx.bar(xs + (j - 1) * width, [per[k][field] for k in keys], width, label=label)
    bx.set_xticks(xs, [f"robot {k}" for k in keys])
    bx.set_yscale("log")
    bx.set_ylabel("m")
    bx.grid(True, which="both", lw=0.3)
    bx.legend(fontsize=7)
    bx.set_title(
        f"shared map: landmark RMSE {summary['landmark_rmse_m']:.3f} m, "
        f"{summary['run_time_s']:.1f} s",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path

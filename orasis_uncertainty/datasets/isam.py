"""Reader of pose graphs in the iSAM text format (``ODOMETRY`` / ``EDGE2`` / ``EDGE3`` /
``LANDMARK`` lines; see the posegraphs data README).

Each line carries the measurement and the upper-triangular square root ``R`` of its
information (row-first), so ``information = R^T R`` and ``R`` itself is a whitening. SE(3)
measurements are ``x y z roll pitch yaw`` with ``R = Rz(yaw) Ry(pitch) Rx(roll)``; their
information is taken on the tangent (translation, rotation vector), whose rotation axes agree
with roll, pitch, yaw to first order. Initial values are chained from the edges in file order
(a node enters by its first edge from a known node), as an online system would have them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["PoseGraphFile", "read_isam"]


@dataclass
class PoseGraphFile:
    """A pose graph read from a file: ``dim`` 2 or 3; edges ``i``, ``j`` (pose ids), their
    homogeneous measurements ``Z`` (m, n, n) and whitenings ``sqrt_info`` (m, D, D) in file
    order; ``initial`` (N, n, n) chained initial poses (pose 0 at the identity); ``odometry``
    (m,) True for ``ODOMETRY`` lines and for ``EDGE`` lines between consecutive ids."""

    dim: int
    i: np.ndarray
    j: np.ndarray
    Z: np.ndarray
    sqrt_info: np.ndarray
    initial: np.ndarray
    odometry: np.ndarray

    def prefix(self, poses: int) -> PoseGraphFile:
        """The sub-graph of the first ``poses`` poses (edges between them only)."""
        keep = (self.i < poses) & (self.j < poses)
        return PoseGraphFile(
            self.dim, self.i[keep], self.j[keep], self.Z[keep], self.sqrt_info[keep],
            self.initial[:poses], self.odometry[keep],
        )  # fmt: skip


def _upper(values: list[float], k: int) -> np.ndarray:
    R = np.zeros((k, k))
    R[np.triu_indices(k)] = values
    return R


def _rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp_ = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, sp_], [0.0, 1.0, 0.0], [-sp_, 0.0, cp]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return Rz @ Ry @ Rx


def read_isam(path: str | Path) -> PoseGraphFile:
    """Read the pose-to-pose edges of an iSAM file (``LANDMARK`` lines are skipped).
    ValueError naming the line on a malformed line or an edge from two unknown poses."""
    ii: list[int] = []
    jj: list[int] = []
    Zs: list[np.ndarray] = []
    Ws: list[np.ndarray] = []
    odo: list[bool] = []
    dim = 0
    with open(path, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, 1):
            parts = line.split()
            if not parts or parts[0] == "LANDMARK":
                continue
            tag = parts[0]
            try:
                vals = [float(v) for v in parts[3:]]
                i, j = int(parts[1]), int(parts[2])
            except (ValueError, IndexError):
                raise ValueError(f"{path}:{lineno}: malformed line") from None
            if tag in ("ODOMETRY", "EDGE2") and len(vals) == 9:
                x, y, t = vals[:3]
                c, s = math.cos(t), math.sin(t)
                Z = np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])
                W = _upper(vals[3:], 3)
                d = 2
            elif tag == "EDGE3" and len(vals) == 27:
                Z = np.eye(4)
                Z[:3, :3] = _rpy_matrix(vals[3], vals[4], vals[5])
                Z[:3, 3] = vals[:3]
                W = _upper(vals[6:], 6)
                d = 3
            else:
                raise ValueError(f"{path}:{lineno}: unsupported or malformed {tag!r} line")
            if dim and d != dim:
                raise ValueError(f"{path}:{lineno}: 2D and 3D edges mixed")
            dim = d
            ii.append(i)
            jj.append(j)
            Zs.append(Z)
            Ws.append(W)
            odo.append(tag == "ODOMETRY" or abs(i - j) == 1)
    if not ii:
        raise ValueError(f"{path}: no pose edges")
    n_poses = max(max(ii), max(jj)) + 1
    T = np.full((n_poses, dim + 1, dim + 1), np.nan)
    T[0] = np.eye(dim + 1)
    known = np.zeros(n_poses, dtype=bool)
    known[0] = True
    for k, (i, j) in enumerate(zip(ii, jj, strict=True)):
        if known[i] and not known[j]:
            T[j] = T[i] @ Zs[k]
            known[j] = True
        elif known[j] and not known[i]:
            T[i] = T[j] @ np.linalg.inv(Zs[k])
            known[i] = True
        elif not known[i]:
            raise ValueError(f"{path}: edge {i} -> {j} links two poses not reached yet")
    return PoseGraphFile(
        dim, np.array(ii), np.array(jj), np.stack(Zs), np.stack(Ws), T, np.array(odo),
    )  # fmt: skip

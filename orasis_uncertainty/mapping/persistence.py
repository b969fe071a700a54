"""Saving and loading a :class:`~orasis_uncertainty.mapping.store.TransformStore` to SQLite.

File format (``SCHEMA_VERSION`` = 1), tables:

- ``meta(key, value)``: ``format`` = "orasis_uncertainty.TransformStore", ``schema_version``,
  the store's settings and counters (floats as ``float.hex`` text: exact);
- ``frames(ord, node, name, cid, slot)``: frame names in insertion order, their component
  and slot in it;
- ``components(cid, anchor, prior_mode, dirty, nodes, T, P, point, prior_nodes, prior_T,
  prior_P, factors)``: the stochastic map of each component (mean poses, joint covariance)
  and its batch history;
- ``factors(fid, parent, child, kind, Z, info, source, stamp)``: the relations kept for batch
  solves.

Arrays are stored as ``.npy`` blobs (dtype and shape included, float64 bytes verbatim), so a
round trip is bitwise exact. ``save`` writes a new file next to the target and renames it
over the target (``os.replace``, after an fsync): a crash in the middle of a save leaves
the previous file intact (at worst a stray ``.<name>.*.tmp`` file remains, which
:func:`remove_stale_temporaries` deletes at the next start). A save writes one component at
a time, so beyond the store it needs about one encoded copy of its largest covariance block.

Paths are opened as paths (never as ``file:`` URIs, so ``#``, ``?`` and ``%`` are ordinary
characters). A load opens the file read-only in effect (``PRAGMA query_only``), never
changes it, and validates what it reads (:func:`load_store`): the schema, the frame names,
every array finite and of the right shape, the poses rigid transforms, the joint covariance
blocks symmetric and positive definite (gauge frame and the rotation of position-only frames
excepted), the factors' information symmetric positive semi-definite; anything else is a
ValueError naming the defect.
"""

from __future__ import annotations

import glob
import io
import json
import os
import sqlite3
import tempfile
from collections.abc import Iterator
from typing import Any

import numpy as np

__all__ = [
    "SCHEMA_VERSION",
    "load_store",
    "remove_stale_temporaries",
    "save_store",
    "store_state",
]

SCHEMA_VERSION = 1
_FORMAT = "orasis_uncertainty.TransformStore"

_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE frames (ord INTEGER PRIMARY KEY, node INTEGER UNIQUE NOT NULL,
                     name TEXT UNIQUE NOT NULL, cid INTEGER NOT NULL, slot INTEGER NOT NULL);
CREATE TABLE components (cid INTEGER PRIMARY KEY, anchor INTEGER NOT NULL,
                         prior_mode TEXT NOT NULL, dirty INTEGER NOT NULL,
                         updates INTEGER NOT NULL, nodes TEXT NOT NULL, T BLOB NOT NULL,
                         P BLOB NOT NULL, point BLOB NOT NULL, prior_nodes TEXT NOT NULL,
                         prior_T BLOB, prior_P BLOB, factors TEXT NOT NULL);
CREATE TABLE factors (fid INTEGER PRIMARY KEY, parent INTEGER NOT NULL, child INTEGER NOT NULL,
                      kind TEXT NOT NULL, Z BLOB NOT NULL, info BLOB NOT NULL, source TEXT,
                      stamp REAL);
"""


#: A strided array is encoded in row chunks of about this many bytes (np.save's own chunked
#: path buffers 16 MiB).
_CHUNK_BYTES = 1 << 20


def _encode(a: np.ndarray | None) -> memoryview | None:
    """An array as ``.npy`` bytes (what ``np.save`` writes; a view of one buffer): a strided
    array (a block of a larger one) is written in row chunks, never copied whole first."""
    if a is None:
        return None
    buf = io.BytesIO()
    if a.ndim == 0 or a.flags.c_contiguous or a.dtype.hasobject:
        np.save(buf, a, allow_pickle=False)
        return buf.getbuffer()
    fmt = np.lib.format
    fmt.write_array_header_1_0(buf, fmt.header_data_from_array_1_0(a))
    rows = max(1, _CHUNK_BYTES // max(1, a[0].nbytes))
    for i in range(0, a.shape[0], rows):
        buf.write(np.ascontiguousarray(a[i : i + rows]).data)
    return buf.getbuffer()


def _decode(b: bytes | None) -> np.ndarray | None:
    if b is None:
        return None
    return np.load(io.BytesIO(b), allow_pickle=False)


def _component_rows(store: Any, copy: bool) -> Iterator[dict]:
    """One dict per component (arrays copied, or views of the store's when not ``copy``)."""
    D = store._g.dof if store._g is not None else 0

    def own(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else (a.copy() if copy else a)

    for c in store._components():
        n = c.size
        yield {
            "anchor": c.anchor,
            "prior_mode": c.prior_mode,
            "dirty": bool(c.dirty),
            "updates": int(c.updates_since_normalize),
            "nodes": list(c.nodes),
            "T": own(c.T[:n]),
            "P": own(c.P[: n * D, : n * D]),
            "point": own(c.point[:n]),
            "prior_nodes": list(c.prior_nodes),
            "prior_T": own(c.prior_T),
            "prior_P": own(c.prior_P),
            "factors": list(c.factors),
        }


def _frame_rows(store: Any) -> list[tuple[str, int, int, int]]:
    cid = {id(c): i for i, c in enumerate(store._components())}
    return [
        (name, node, cid[id(store._node_comp[node])], store._node_comp[node].slot[node])
        for name, node in store._names.items()
    ]


def _factor_rows(store: Any, copy: bool) -> Iterator[tuple]:
    for f in store._factors.values():
        Z, info = (f.Z.copy(), f.info.copy()) if copy else (f.Z, f.info)
        yield (f.fid, f.parent, f.child, f.kind, Z, info, f.source, f.stamp)


def _store_meta(store: Any) -> dict:
    return {
        "dim": store._dim,
        "fixed_dim": store._fixed_dim,
        "gate_probability": store.gate_probability,
        "auto_solve": store.auto_solve,
        "history": store.history,
        "window": store.window,
        "resolve_every": store.resolve_every,
        "window_step": store.window_step,
        "resolve_iterations": store.resolve_iterations,
        "max_iterations": store.max_iterations,
        "tolerance": store.tolerance,
        "next_node": store._next_node,
        "next_factor": store._next_factor,
    }


def store_state(store: Any) -> dict:
    """The complete state of a store as plain Python / numpy values (what ``save`` writes;
    two stores with equal states answer every query identically)."""
    return {
        "meta": _store_meta(store),
        "frames": _frame_rows(store),
        "components": list(_component_rows(store, copy=True)),
        "factors": list(_factor_rows(store, copy=True)),
    }


def states_equal(a: dict, b: dict) -> bool:
    """Bitwise equality of two :func:`store_state` results."""

    def eq(x: Any, y: Any) -> bool:
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            return (
                isinstance(x, np.ndarray)
                and isinstance(y, np.ndarray)
                and x.dtype == y.dtype
                and x.shape == y.shape
                and x.tobytes() == y.tobytes()
            )
        if isinstance(x, dict):
            return isinstance(y, dict) and x.keys() == y.keys() and all(eq(x[k], y[k]) for k in x)
        if isinstance(x, list | tuple):
            return (
                isinstance(y, list | tuple)
                and len(x) == len(y)
                and all(eq(u, v) for u, v in zip(x, y, strict=True))
            )
        if isinstance(x, float) and isinstance(y, float):
            return x.hex() == y.hex()
        return type(x) is type(y) and x == y

    return eq(a, b)


def _meta_text(value: Any) -> str:
    if isinstance(value, float):
        return json.dumps({"float": value.hex()})
    return json.dumps(value)


def _meta_value(text: str) -> Any:
    v = json.loads(text)
    if isinstance(v, dict) and "float" in v:
        return float.fromhex(v["float"])
    return v


def _temporary_prefix(path: str) -> str:
    return f".{os.path.basename(path)}."


def remove_stale_temporaries(path: str | os.PathLike) -> list[str]:
    """Delete the ``.<name>.*.tmp`` files an interrupted :func:`save_store` to ``path`` left
    in its folder; returns the paths removed (call it when no save to ``path`` is running)."""
    path = os.path.abspath(os.fspath(path))
    folder = os.path.dirname(path)
    pattern = os.path.join(glob.escape(folder), glob.escape(_temporary_prefix(path)) + "*.tmp")
    removed = []
    for tmp in glob.glob(pattern):
        try:
            os.unlink(tmp)
            removed.append(tmp)
        except OSError:
            pass
    return removed


def save_store(store: Any, path: str | os.PathLike) -> None:
    """Write ``store`` to ``path`` atomically (temp file in the same folder, then rename).

    Raises ValueError for an empty path or a missing folder, OSError / sqlite3.Error when the
    folder cannot be written; the previous file at ``path`` is then unchanged.
    """
    path = os.fspath(path)
    if not path:
        raise ValueError("path: must not be empty")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"path: folder {folder!r} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=_temporary_prefix(path), suffix=".tmp", dir=folder)
    os.close(fd)
    try:
        con = sqlite3.connect(tmp)
        try:
            con.executescript(_SCHEMA)
            with con:
                meta = {"format": _FORMAT, "schema_version": SCHEMA_VERSION, **_store_meta(store)}
                con.executemany(
                    "INSERT INTO meta VALUES (?, ?)", [(k, _meta_text(v)) for k, v in meta.items()]
                )
                con.executemany(
                    "INSERT INTO frames VALUES (?, ?, ?, ?, ?)",
                    [
                        (i, node, name, cid, slot)
                        for i, (name, node, cid, slot) in enumerate(_frame_rows(store))
                    ],
                )
                for cid, c in enumerate(_component_rows(store, copy=False)):
                    con.execute(
                        "INSERT INTO components VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        (
                            cid,
                            c["anchor"],
                            c["prior_mode"],
                            int(c["dirty"]),
                            c["updates"],
                            json.dumps(c["nodes"]),
                            _encode(c["T"]),
                            _encode(c["P"]),
                            _encode(c["point"]),
                            json.dumps(c["prior_nodes"]),
                            _encode(c["prior_T"]),
                            _encode(c["prior_P"]),
                            json.dumps(c["factors"]),
                        ),
                    )
                for fid, parent, child, kind, Z, info, source, stamp in _factor_rows(store, False):
                    con.execute(
                        "INSERT INTO factors VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                        (fid, parent, child, kind, _encode(Z), _encode(info), source, stamp),
                    )
        finally:
            con.close()
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:  # make the rename durable
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


class _Invalid(ValueError):
    """A defect of a file being loaded (turned into the ValueError naming the file)."""


def _array(
    b: Any,
    what: str,
    shape: tuple[int | None, ...] | None,
    dtype: Any = np.float64,
    finite: bool = True,
):
    """Decode a blob and check its dtype, shape (None: any length / any shape) and
    finiteness."""
    if not isinstance(b, bytes):
        raise _Invalid(f"{what}: not an array blob")
    try:
        a = _decode(b)
    except (ValueError, OSError, EOFError) as exc:
        raise _Invalid(f"{what}: unreadable array ({exc})") from None
    if a is None or a.dtype != dtype:
        raise _Invalid(f"{what}: expected a {dtype.__name__} array")
    if shape is not None and a.ndim != len(shape):
        raise _Invalid(f"{what}: expected {len(shape)} dimensions, got shape {a.shape}")
    if shape is not None and any(
        want is not None and got != want for got, want in zip(a.shape, shape, strict=True)
    ):
        raise _Invalid(f"{what}: shape {a.shape}, expected {shape}")
    if finite and dtype is np.float64 and not np.isfinite(a).all():
        raise _Invalid(f"{what}: not finite")
    return a


def _int_list(text: Any, what: str) -> list[int]:
    try:
        v = json.loads(text)
    except (TypeError, ValueError):
        raise _Invalid(f"{what}: not a JSON list") from None
    if not isinstance(v, list) or not all(type(x) is int for x in v):
        raise _Invalid(f"{what}: not a list of integers")
    return v


def _check_poses(T: np.ndarray, what: str) -> None:
    """Homogeneous rigid transforms: last row (0, .., 0, 1), rotation orthonormal, det +1."""
    n = T.shape[-1]
    bottom = np.zeros(n)
    bottom[-1] = 1.0
    if not np.array_equal(T[:, -1, :], np.broadcast_to(bottom, (T.shape[0], n))):
        raise _Invalid(f"{what}: not homogeneous transforms")
    R = T[:, :-1, :-1]
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(n - 1)).max(initial=0.0)
    if err > 1e-6 or (T.shape[0] and np.linalg.det(R).min() <= 0.0):
        raise _Invalid(f"{what}: rotations are not orthonormal (error {err:.3g})")


def _check_covariance(P: np.ndarray, keep: np.ndarray, what: str) -> None:
    """Symmetric, and positive definite on the dims ``keep`` (zero covariance elsewhere is
    allowed: the gauge frame, the rotation of position-only frames)."""
    scale = float(np.abs(P).max(initial=0.0))
    if float(np.abs(P - P.T).max(initial=0.0)) > 1e-9 * scale + 1e-300:
        raise _Invalid(f"{what}: not symmetric")
    sub = P[np.ix_(keep, keep)]
    if sub.size:
        try:
            np.linalg.cholesky(sub)
        except np.linalg.LinAlgError:
            raise _Invalid(f"{what}: not positive definite") from None


def _check_component_covariance(c: Any, names: dict, keyframe_prefix: str, what: str) -> None:
    """The joint covariance of a component: finite except the unknown (NaN) blocks a
    window's solve leaves between hidden keyframes (their dims x their dims, nothing else),
    symmetric and positive definite on the known dims (gauge frame and the rotation of
    position-only frames excepted)."""
    D, n = c.g.dof, c.size
    P = c.P[: n * D, : n * D]
    unknown = np.isnan(np.diagonal(P))
    hidden = np.repeat([names[nd].startswith(keyframe_prefix) for nd in c.nodes], D)
    if (unknown & ~hidden).any():
        raise _Invalid(f"{what} covariance: not finite")
    nan = np.isnan(P)
    if not np.array_equal(nan, np.outer(unknown, unknown)) or np.isinf(P).any():
        raise _Invalid(f"{what} covariance: not finite")
    keep = ~c.frozen_mask().ravel() & ~unknown
    keep[c.dims(c.anchor)] = False
    _check_covariance(np.where(nan, 0.0, P), keep, f"{what} covariance")


def _check_information(info: np.ndarray, what: str) -> None:
    scale = float(np.abs(info).max(initial=0.0))
    if float(np.abs(info - info.T).max(initial=0.0)) > 1e-9 * scale + 1e-300:
        raise _Invalid(f"{what}: not symmetric")
    if info.size and np.linalg.eigvalsh(0.5 * (info + info.T))[0] < -1e-9 * scale:
        raise _Invalid(f"{what}: not positive semi-definite")


def load_store(path: str | os.PathLike):
    """Read a store written by :func:`save_store`; ValueError naming the file and the defect
    if it is not one or does not pass the checks of the module docstring. The file is opened
    as a path, for reading only, and left unchanged."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"path: no such file {path!r}")
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError as exc:
        raise ValueError(f"path: cannot read {path!r} ({exc})") from None
    if head != b"SQLite format 3\x00":
        raise ValueError(f"path: {path!r} is not a saved TransformStore (not an SQLite file)")
    try:
        con = sqlite3.connect(path)
    except sqlite3.Error as exc:
        raise ValueError(f"path: cannot open {path!r} ({exc})") from None
    try:
        con.execute("PRAGMA query_only = ON")
        return _read_store(con)
    except _Invalid as exc:
        raise ValueError(f"path: {path!r} is not a saved TransformStore: {exc}") from None
    except (sqlite3.Error, KeyError, TypeError, IndexError, OverflowError) as exc:
        raise ValueError(
            f"path: {path!r} is not a saved TransformStore ({type(exc).__name__}: {exc})"
        ) from None
    finally:
        con.close()


def _read_store(con: sqlite3.Connection):
    from orasis_uncertainty.mapping import pose_graph as pg
    from orasis_uncertainty.mapping.frames import frame_name_error
    from orasis_uncertainty.mapping.store import TransformStore
    from orasis_uncertainty.mapping.store_core import KEYFRAME_PREFIX as _KEYFRAME_PREFIX

    try:
        meta = {k: _meta_value(v) for k, v in con.execute("SELECT key, value FROM meta")}
    except (sqlite3.DatabaseError, ValueError, TypeError) as exc:
        raise _Invalid(f"no readable meta table ({exc})") from None
    if meta.get("format") != _FORMAT:
        raise _Invalid(f"format {meta.get('format')!r}")
    version = meta.get("schema_version")
    if version != SCHEMA_VERSION:
        raise _Invalid(f"schema version {version!r}; this code reads version {SCHEMA_VERSION}")
    dim = meta["dim"]
    if meta["fixed_dim"] not in (None, 2, 3) or dim not in (None, 2, 3):
        raise _Invalid(f"dimension {dim!r}")
    try:
        store = TransformStore(
            meta["fixed_dim"],
            gate_probability=meta["gate_probability"],
            auto_solve=meta["auto_solve"],
            history=meta.get("history"),
            window=meta.get("window", 0),
            resolve_every=meta.get("resolve_every", 1),
            window_step=meta.get("window_step"),
            resolve_iterations=meta.get("resolve_iterations"),
            max_iterations=meta["max_iterations"],
            tolerance=meta["tolerance"],
        )
    except ValueError as exc:
        raise _Invalid(f"settings: {exc}") from None
    for key in ("next_node", "next_factor"):
        if type(meta[key]) is not int or meta[key] < 0:
            raise _Invalid(f"{key} {meta[key]!r}")
    store._dim = dim
    store._g = pg.Group(dim) if dim else None
    store._next_node = meta["next_node"]
    store._next_factor = meta["next_factor"]
    comps: dict[int, pg.Component] = {}
    rows = con.execute(
        "SELECT cid, anchor, prior_mode, dirty, updates, nodes, T, P, point, prior_nodes, "
        "prior_T, prior_P, factors FROM components ORDER BY cid"
    ).fetchall()
    if rows and store._g is None:
        raise _Invalid("components without a dimension")
    for cid, anchor, mode, dirty, updates, nodes, T, P, point, pn, pT, pP, fids in rows:
        what = f"component {cid}"
        g = store._g
        assert g is not None  # refused above when rows exist without a dimension
        node_list = _int_list(nodes, f"{what} nodes")
        n, D, m = len(node_list), g.dof, g.n
        c = pg.Component(g, capacity=max(1, n))
        c.nodes = node_list
        c.slot = {nd: s for s, nd in enumerate(c.nodes)}
        if len(c.slot) != n or type(anchor) is not int or not 0 <= anchor < max(n, 1):
            raise _Invalid(f"{what}: nodes or anchor")
        c.T[:n] = _array(T, f"{what} poses", (n, m, m))
        _check_poses(c.T[:n], f"{what} poses")
        c.point[:n] = _array(point, f"{what} point flags", (n,), np.bool_)
        c.P[: n * D, : n * D] = _array(P, f"{what} covariance", (n * D, n * D), finite=False)
        c.anchor = anchor
        if mode not in ("none", "map", "snapshot"):
            raise _Invalid(f"{what}: prior mode {mode!r}")
        c.prior_mode = mode
        c.dirty = bool(dirty)
        c.updates_since_normalize = int(updates)
        c.prior_nodes = _int_list(pn, f"{what} prior nodes")
        k = len(c.prior_nodes)
        if pT is not None:
            c.prior_T = _array(pT, f"{what} prior poses", (k, m, m))
            _check_poses(c.prior_T, f"{what} prior poses")
        if pP is not None:
            c.prior_P = _array(pP, f"{what} prior covariance", (None, None))
            _check_information(c.prior_P, f"{what} prior covariance")
        c.factors = _int_list(fids, f"{what} factors")
        comps[cid] = c
    for _ord, node, name, cid, slot in con.execute(
        "SELECT ord, node, name, cid, slot FROM frames ORDER BY ord"
    ):
        if not isinstance(name, str) or (
            not name.startswith(_KEYFRAME_PREFIX) and frame_name_error(name) is not None
        ):
            raise _Invalid(f"frame name {name!r}")
        comp = comps.get(cid)
        if comp is None or comp.slot.get(node) != slot:
            raise _Invalid(f"frame {name!r} is inconsistent with its component")
        store._names[name] = node
        store._node_name[node] = name
        store._node_comp[node] = comp
    if sum(c.size for c in comps.values()) != len(store._names):
        raise _Invalid("components hold frames that have no name")
    for cid, c in comps.items():
        _check_component_covariance(c, store._node_name, _KEYFRAME_PREFIX, f"component {cid}")
    D = store._g.dof if store._g is not None else 0
    for fid, parent, child, kind, Z, info, source, stamp in con.execute(
        "SELECT fid, parent, child, kind, Z, info, source, stamp FROM factors ORDER BY fid"
    ):
        what = f"factor {fid}"
        if kind not in ("full", "partial", "point"):
            raise _Invalid(f"{what}: kind {kind!r}")
        z = _array(Z, f"{what} measurement", None)
        r = D if kind != "point" else (store._g.dim if store._g is not None else 0)
        inf = _array(info, f"{what} information", (r, r))
        _check_information(inf, f"{what} information")
        store._factors[fid] = pg.Factor(
            fid=fid,
            parent=parent,
            child=child,
            kind=kind,
            Z=z,
            info=inf,
            source=source,
            stamp=stamp,
        )
    # hidden keyframes of an open sliding window, oldest first (insertion order kept)
    store._keyframes = [n for n in store._names if n.startswith(_KEYFRAME_PREFIX)]
    return store

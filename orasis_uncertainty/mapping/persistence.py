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
the previous file intact (at worst a stray ``.<name>.*.tmp`` file remains).
"""

from __future__ import annotations

import io
import json
import os
import sqlite3
import tempfile
from typing import Any

import numpy as np

__all__ = ["SCHEMA_VERSION", "load_store", "save_store", "store_state"]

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


def _encode(a: np.ndarray | None) -> bytes | None:
    if a is None:
        return None
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def _decode(b: bytes | None) -> np.ndarray | None:
    if b is None:
        return None
    return np.load(io.BytesIO(b), allow_pickle=False)


def store_state(store: Any) -> dict:
    """The complete state of a store as plain Python / numpy values (what ``save`` writes;
    two stores with equal states answer every query identically)."""
    comps = store._components()
    cid = {id(c): i for i, c in enumerate(comps)}
    D = store._g.dof if store._g is not None else 0
    comp_rows = []
    for c in comps:
        n = c.size
        comp_rows.append(
            {
                "anchor": c.anchor,
                "prior_mode": c.prior_mode,
                "dirty": bool(c.dirty),
                "updates": int(c.updates_since_normalize),
                "nodes": list(c.nodes),
                "T": c.T[:n].copy(),
                "P": c.P[: n * D, : n * D].copy(),
                "point": c.point[:n].copy(),
                "prior_nodes": list(c.prior_nodes),
                "prior_T": None if c.prior_T is None else c.prior_T.copy(),
                "prior_P": None if c.prior_P is None else c.prior_P.copy(),
                "factors": list(c.factors),
            }
        )
    frames = [
        (name, node, cid[id(store._node_comp[node])], store._node_comp[node].slot[node])
        for name, node in store._names.items()
    ]
    factors = [
        (f.fid, f.parent, f.child, f.kind, f.Z.copy(), f.info.copy(), f.source, f.stamp)
        for f in store._factors.values()
    ]
    meta = {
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
    return {"meta": meta, "frames": frames, "components": comp_rows, "factors": factors}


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


def save_store(store: Any, path: str | os.PathLike) -> None:
    """Write ``store`` to ``path`` atomically (temp file in the same folder, then rename)."""
    path = os.fspath(path)
    if not path:
        raise ValueError("path: must not be empty")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"path: folder {folder!r} does not exist")
    state = store_state(store)
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=folder)
    os.close(fd)
    try:
        con = sqlite3.connect(tmp)
        try:
            con.executescript(_SCHEMA)
            with con:
                meta = {"format": _FORMAT, "schema_version": SCHEMA_VERSION, **state["meta"]}
                con.executemany(
                    "INSERT INTO meta VALUES (?, ?)", [(k, _meta_text(v)) for k, v in meta.items()]
                )
                con.executemany(
                    "INSERT INTO frames VALUES (?, ?, ?, ?, ?)",
                    [
                        (i, node, name, cid, slot)
                        for i, (name, node, cid, slot) in enumerate(state["frames"])
                    ],
                )
                for cid, c in enumerate(state["components"]):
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
                for fid, parent, child, kind, Z, info, source, stamp in state["factors"]:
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


def load_store(path: str | os.PathLike):
    """Read a store written by :func:`save_store`; ValueError if the file is not one."""
    from orasis_uncertainty.mapping import pose_graph as pg
    from orasis_uncertainty.mapping.store import _KEYFRAME_PREFIX, TransformStore

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"path: no such file {path!r}")
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        try:
            meta = {k: _meta_value(v) for k, v in con.execute("SELECT key, value FROM meta")}
        except sqlite3.DatabaseError as exc:
            raise ValueError(f"path: {path!r} is not a saved TransformStore ({exc})") from None
        if meta.get("format") != _FORMAT:
            raise ValueError(f"path: {path!r} is not a saved TransformStore")
        version = meta.get("schema_version")
        if version != SCHEMA_VERSION:
            raise ValueError(
                f"path: {path!r} has schema version {version!r}; this code reads version "
                f"{SCHEMA_VERSION}"
            )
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
        store._dim = meta["dim"]
        store._g = pg.Group(store._dim) if store._dim else None
        store._next_node = meta["next_node"]
        store._next_factor = meta["next_factor"]
        comps: dict[int, pg.Component] = {}
        rows = con.execute(
            "SELECT cid, anchor, prior_mode, dirty, updates, nodes, T, P, point, prior_nodes, "
            "prior_T, prior_P, factors FROM components ORDER BY cid"
        )
        for cid, anchor, mode, dirty, updates, nodes, T, P, point, pn, pT, pP, fids in rows:
            c = pg.Component(store._g, capacity=max(1, len(json.loads(nodes))))
            c.nodes = json.loads(nodes)
            c.slot = {nd: s for s, nd in enumerate(c.nodes)}
            n, D = len(c.nodes), store._g.dof
            c.T[:n] = _decode(T)
            c.P[: n * D, : n * D] = _decode(P)
            c.point[:n] = _decode(point)
            c.anchor = anchor
            c.prior_mode = mode
            c.dirty = bool(dirty)
            c.updates_since_normalize = updates
            c.prior_nodes = json.loads(pn)
            c.prior_T = _decode(pT)
            c.prior_P = _decode(pP)
            c.factors = json.loads(fids)
            comps[cid] = c
        for _ord, node, name, cid, slot in con.execute(
            "SELECT ord, node, name, cid, slot FROM frames ORDER BY ord"
        ):
            comp = comps[cid]
            if comp.slot.get(node) != slot:
                raise ValueError(f"path: {path!r} is inconsistent (frame {name!r})")
            store._names[name] = node
            store._node_name[node] = name
            store._node_comp[node] = comp
        for fid, parent, child, kind, Z, info, source, stamp in con.execute(
            "SELECT fid, parent, child, kind, Z, info, source, stamp FROM factors ORDER BY fid"
        ):
            store._factors[fid] = pg.Factor(
                fid=fid,
                parent=parent,
                child=child,
                kind=kind,
                Z=_decode(Z),
                info=_decode(info),
                source=source,
                stamp=stamp,
            )
    finally:
        con.close()
    # hidden keyframes of an open sliding window, oldest first (insertion order kept)
    store._keyframes = [n for n in store._names if n.startswith(_KEYFRAME_PREFIX)]
    return store

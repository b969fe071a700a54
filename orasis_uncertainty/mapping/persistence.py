"""Saving and loading a :class:`~orasis_uncertainty.mapping.store.TransformStore` to SQLite.

Two formats (``meta.format`` tells them apart), each with its schema version
(``meta.schema_version``): a dense store's file is of ``SCHEMA_VERSION`` = 2 (files of
version 1 have the same tables and still load), a ``SparseTransformStore``'s
(:data:`SPARSE_FORMAT`) of ``SPARSE_SCHEMA_VERSION`` = 3. A sparse file has the ``meta``,
``frames`` and ``factors`` tables below, plus ``sparse_components(cid, anchor, dirty,
converged, nodes, factors, factorized_frames, factorized_factors, low_capacity, priors)`` and
``sparse_arrays(cid, name, value)`` (the arrays of ``store_state.SparseComponentState``, one
row each, the values of the calibrations a factorization solved as ``factorization_params``:
nothing dense over the map; a load forms the factorizations again, ``mapping.sparse_snapshot``)
and, from version 3 on, the calibration parameters (``store_state.CalibrationState``):

- ``calibrations(pid, name, value, prior_mean, prior_sigma, cid)``: each parameter by id
  (0, 1, ... in the order added), its current value and prior (REAL: exact doubles), the
  component that reads it (NULL: none);
- ``factor_calibrations(fid, range_bias, yaw_gain, speed_gain)``: the calibration ids a
  calibrated relation reads (a row per calibrated relation; NULL where it reads none);
- ``sparse_component_calibrations(cid, calibrations, factorized_calibrations)``: per component
  that reads calibrations, their ids (JSON lists) in the order it first read them, and those
  its kept factorization solved.

A sparse file of version 2 (no calibration tables) loads as a store without calibrations; a
file of a version this code does not know is refused naming its version and the ones read.
:func:`load_store` builds whichever store a file holds. A dense store's file, tables:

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
changes it, and validates what it reads (:func:`load_store`): the schema and the encoding
here, then everything else by ``TransformStore.from_state`` (the frame names, every array
finite and of the right shape, the poses rigid transforms, the joint covariance blocks
symmetric and positive definite (gauge frame and the rotation of position-only frames
excepted), the factors' information symmetric positive semi-definite); anything else is a
ValueError naming the defect.

The store is reached only through its public state API (``state()`` / ``from_state``, the
values of ``store_state``). This module does not import the store (the store imports it for
``save`` / ``load``): the class :func:`load_store` builds is registered by the store module
(:func:`register_store_class`).
"""

from __future__ import annotations

import dataclasses
import glob
import io
import json
import os
import sqlite3
import tempfile
from dataclasses import fields
from typing import Any

import numpy as np

from orasis_uncertainty.mapping.store_state import (
    CalibrationState,
    ComponentState,
    FactorState,
    FrameState,
    LowRankState,
    SparseComponentState,
    SparseFactorizationState,
    SparsePriorState,
    SparseStoreState,
    StoreSettings,
    StoreState,
)

__all__ = [
    "SCHEMA_VERSION",
    "SPARSE_FORMAT",
    "SPARSE_SCHEMA_VERSION",
    "load_store",
    "read_state",
    "register_store_class",
    "remove_stale_temporaries",
    "save_store",
    "states_equal",
    "store_state",
    "write_state",
]

#: the schema version of a dense store's file
SCHEMA_VERSION = 2
_FORMAT = "orasis_uncertainty.TransformStore"
#: format of a ``SparseTransformStore``'s file (schema 2 on)
SPARSE_FORMAT = "orasis_uncertainty.SparseTransformStore"
#: the schema version of a sparse store's file (3: the calibration tables)
SPARSE_SCHEMA_VERSION = 3
#: schema versions each format is read in (a dense file of version 1 has the same tables; a
#: sparse file of version 2 has no calibration tables)
_READABLE = {_FORMAT: (1, 2), SPARSE_FORMAT: (2, 3)}
_WRITTEN = {_FORMAT: SCHEMA_VERSION, SPARSE_FORMAT: SPARSE_SCHEMA_VERSION}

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

_COMMON_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE frames (ord INTEGER PRIMARY KEY, node INTEGER UNIQUE NOT NULL,
                     name TEXT UNIQUE NOT NULL, cid INTEGER NOT NULL, slot INTEGER NOT NULL);
CREATE TABLE factors (fid INTEGER PRIMARY KEY, parent INTEGER NOT NULL, child INTEGER NOT NULL,
                      kind TEXT NOT NULL, Z BLOB NOT NULL, info BLOB NOT NULL, source TEXT,
                      stamp REAL);
"""

_SPARSE_SCHEMA = (
    _COMMON_SCHEMA
    + """
CREATE TABLE sparse_components (cid INTEGER PRIMARY KEY, anchor INTEGER NOT NULL,
                                dirty INTEGER NOT NULL, converged INTEGER NOT NULL,
                                nodes TEXT NOT NULL, factors TEXT NOT NULL,
                                factorized_frames INTEGER, factorized_factors INTEGER,
                                low_capacity INTEGER, priors INTEGER NOT NULL);
CREATE TABLE sparse_arrays (cid INTEGER NOT NULL, name TEXT NOT NULL, value BLOB NOT NULL,
                            PRIMARY KEY (cid, name));
CREATE TABLE calibrations (pid INTEGER PRIMARY KEY, name TEXT NOT NULL, value REAL NOT NULL,
                           prior_mean REAL NOT NULL, prior_sigma REAL NOT NULL, cid INTEGER);
CREATE TABLE factor_calibrations (fid INTEGER PRIMARY KEY, range_bias INTEGER,
                                  yaw_gain INTEGER, speed_gain INTEGER);
CREATE TABLE sparse_component_calibrations (cid INTEGER PRIMARY KEY,
                                            calibrations TEXT NOT NULL,
                                            factorized_calibrations TEXT NOT NULL);
"""
)

#: the arrays of a sparse component (``SparseComponentState``), its factorization and its
#: low-rank part (``LowRankState``) and of each prior (``SparsePriorState``), by file name
_COMPONENT_ARRAYS = ("T", "point", "tree_parents", "tree_jacobians", "tree_noise")
_LOW_ARRAYS = ("mu0", "z_slots", "tree_rows", "mu0_slots", "tree_mu0", "C", "Cinv", "y",
               "rows", "ranks", "H")  # fmt: skip
_PRIOR_ARRAYS = ("nodes", "T0", "point", "widths", "W", "y0")


#: A strided array is encoded in row chunks of about this many bytes (np.save's own chunked
#: path buffers 16 MiB).
_CHUNK_BYTES = 1 << 20


def _encode(a: np.ndarray | None) -> memoryview | None:
    """An array as ``.npy`` bytes (what ``np.save`` writes; a view of one buffer), copied row
    chunk by row chunk into a buffer of the final size, strided or not: the peak is one copy
    of the array (``np.save`` into a growing buffer holds about two)."""
    if a is None:
        return None
    if a.ndim == 0 or a.size == 0 or a.dtype.hasobject:
        buf = io.BytesIO()
        np.save(buf, a, allow_pickle=False)
        return buf.getbuffer()
    fmt = np.lib.format
    head = io.BytesIO()
    header = fmt.header_data_from_array_1_0(a)
    header["fortran_order"] = False  # (the rows are written in C order below)
    fmt.write_array_header_1_0(head, header)
    start = head.tell()
    out = bytearray(start + a.nbytes)
    out[:start] = head.getbuffer()
    body = np.frombuffer(out, dtype=a.dtype, offset=start).reshape(a.shape)
    rows = max(1, _CHUNK_BYTES // max(1, a[0].nbytes))
    for i in range(0, a.shape[0], rows):
        body[i : i + rows] = a[i : i + rows]
    del body
    return memoryview(out)


def _decode(b: bytes | None) -> np.ndarray | None:
    if b is None:
        return None
    return np.load(io.BytesIO(b), allow_pickle=False)


def _component_row(c: ComponentState | SparseComponentState) -> dict:
    return {f.name: _plain(getattr(c, f.name)) for f in fields(c)}


def _factor_row(f: FactorState) -> tuple:
    return (f.fid, f.parent, f.child, f.kind, f.Z, f.info, f.source, f.stamp)


def _state_meta(state: StoreState | SparseStoreState) -> dict:
    s = state.settings
    extra = {}
    if isinstance(state, SparseStoreState):
        extra = {
            "relinearize_every": state.relinearize_every,
            "relinearize_threshold": state.relinearize_threshold,
        }
    return {
        **extra,
        "dim": state.dim,
        "fixed_dim": s.dim,
        "gate_probability": s.gate_probability,
        "auto_solve": s.auto_solve,
        "history": s.history,
        "window": s.window,
        "resolve_every": s.resolve_every,
        "window_step": s.window_step,
        "resolve_iterations": s.window_resolve_iterations,  # the file's key (schema unchanged)
        "max_iterations": s.max_iterations,
        "tolerance": s.tolerance,
        "next_node": state.next_node,
        "next_factor": state.next_factor,
    }


def store_state(store: Any) -> dict:
    """The complete state of a store (``store.state()``) as plain Python / numpy values: what
    ``save`` writes; two stores with equal states answer every query identically."""
    state = store.state()
    out = {
        "meta": _state_meta(state),
        "frames": [(f.name, f.node, f.component, f.slot) for f in state.frames],
        "components": [_component_row(c) for c in state.components],
        "factors": [(*_factor_row(f), f.bias, f.gains) for f in state.factors],
    }
    if isinstance(state, SparseStoreState):
        out["calibrations"] = [_plain(c) for c in state.calibrations]
    return out


def _plain(value: Any) -> Any:
    """A state value as dicts, lists and arrays (nested dataclasses opened up)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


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
    """Write ``store`` (its ``state()``, taken without copies) to ``path`` atomically: see
    :func:`write_state`."""
    write_state(store.state(copy=False), path)


def write_state(state: StoreState | SparseStoreState, path: str | os.PathLike) -> None:
    """Write a store's state to ``path`` atomically (temp file in the same folder, then rename).
    A ``SparseStoreState`` is written in the sparse format (:data:`SPARSE_FORMAT`).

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
            if isinstance(state, SparseStoreState):
                con.executescript(_SPARSE_SCHEMA)
                with con:
                    _write_sparse(con, state)
            else:
                con.executescript(_SCHEMA)
                with con:
                    _write_dense(con, state)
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


def _write_common(con: sqlite3.Connection, state: StoreState | SparseStoreState, fmt: str) -> None:
    """The meta, frames and factors tables (the same in both formats)."""
    meta = {"format": fmt, "schema_version": _WRITTEN[fmt], **_state_meta(state)}
    con.executemany("INSERT INTO meta VALUES (?, ?)", [(k, _meta_text(v)) for k, v in meta.items()])
    con.executemany(
        "INSERT INTO frames VALUES (?, ?, ?, ?, ?)",
        [(i, f.node, f.name, f.component, f.slot) for i, f in enumerate(state.frames)],
    )
    for fid, parent, child, kind, Z, info, source, stamp in map(_factor_row, state.factors):
        con.execute(
            "INSERT INTO factors VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            (fid, parent, child, kind, _encode(Z), _encode(info), source, stamp),
        )


def _write_sparse(con: sqlite3.Connection, state: SparseStoreState) -> None:
    """A sparse store's tables, one component (and one array) at a time."""
    _write_common(con, state, SPARSE_FORMAT)
    for cid, c in enumerate(state.components):
        fz, low = c.factorization, c.low_rank
        con.execute(
            "INSERT INTO sparse_components VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (
                cid, c.anchor, int(c.dirty), int(c.converged), json.dumps(c.nodes),
                json.dumps(c.factors), None if fz is None else fz.frames,
                None if fz is None else fz.factors, None if low is None else low.capacity,
                len(c.priors),
            ),
        )  # fmt: skip
        arrays = [(k, getattr(c, k)) for k in _COMPONENT_ARRAYS]
        if fz is not None:
            arrays.append(("factorization_T", fz.T))
        if low is not None:
            arrays += [(f"low_{k}", getattr(low, k)) for k in _LOW_ARRAYS]
        if fz is not None and fz.params is not None:
            arrays.append(("factorization_params", fz.params))
        for i, p in enumerate(c.priors):
            arrays += [(f"prior{i}_{k}", getattr(p, k)) for k in _PRIOR_ARRAYS]
        for name, a in arrays:
            con.execute("INSERT INTO sparse_arrays VALUES (?, ?, ?)", (cid, name, _encode(a)))
        if c.calibrations or c.factorized_calibrations:
            con.execute(
                "INSERT INTO sparse_component_calibrations VALUES (?, ?, ?)",
                (cid, json.dumps(c.calibrations), json.dumps(c.factorized_calibrations)),
            )
    con.executemany(
        "INSERT INTO calibrations VALUES (?, ?, ?, ?, ?, ?)",
        [
            (pid, c.name, c.value, c.prior_mean, c.prior_sigma, c.component)
            for pid, c in enumerate(state.calibrations)
        ],
    )
    con.executemany(
        "INSERT INTO factor_calibrations VALUES (?, ?, ?, ?)",
        [
            (f.fid, f.bias, *(f.gains if f.gains is not None else (None, None)))
            for f in state.factors
            if f.bias is not None or f.gains is not None
        ],
    )


def _write_dense(con: sqlite3.Connection, state: StoreState) -> None:
    """A dense store's tables, one component at a time."""
    _write_common(con, state, _FORMAT)
    for cid, c in enumerate(map(_component_row, state.components)):
        con.execute(
            "INSERT INTO components VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (
                cid, c["anchor"], c["prior_mode"], int(c["dirty"]), c["updates"],
                json.dumps(c["nodes"]), _encode(c["T"]), _encode(c["P"]), _encode(c["point"]),
                json.dumps(c["prior_nodes"]), _encode(c["prior_T"]), _encode(c["prior_P"]),
                json.dumps(c["factors"]),
            ),
        )  # fmt: skip


class _Invalid(ValueError):
    """A defect of a file being loaded (turned into the ValueError naming the file)."""


def _blob(b: Any, what: str) -> np.ndarray:
    """Decode an array blob (its dtype, shape and values are checked by ``from_state``)."""
    if not isinstance(b, bytes):
        raise _Invalid(f"{what}: not an array blob")
    try:
        a = _decode(b)
    except (ValueError, OSError, EOFError) as exc:
        raise _Invalid(f"{what}: unreadable array ({exc})") from None
    assert a is not None  # a blob decodes to an array
    return a


def _int_list(text: Any, what: str) -> list[int]:
    try:
        v = json.loads(text)
    except (TypeError, ValueError):
        raise _Invalid(f"{what}: not a JSON list") from None
    if not isinstance(v, list) or not all(type(x) is int for x in v):
        raise _Invalid(f"{what}: not a list of integers")
    return v


#: The class :func:`load_store` builds for each format (``from_state``); ``mapping.store``
#: registers ``TransformStore`` when it is imported, ``mapping.sparse_store``
#: ``SparseTransformStore``.
_store_classes: dict[str, Any] = {}
_CLASS_NAMES = {_FORMAT: "TransformStore", SPARSE_FORMAT: "SparseTransformStore"}


def register_store_class(cls: Any, file_format: str = _FORMAT) -> None:
    """Make ``cls`` (a class with ``from_state``) the one :func:`load_store` builds from
    files of ``file_format`` (the dense format by default; :data:`SPARSE_FORMAT`)."""
    _store_classes[file_format] = cls


def load_store(path: str | os.PathLike, kind: Any = None):
    """Read a store written by :func:`save_store`: whichever store the file holds (a
    ``TransformStore`` or a ``SparseTransformStore``), or, with ``kind`` (a registered
    class), that kind only. ValueError naming the file and the defect if it is not one, is
    of the other kind, or does not pass the checks of the module docstring. The file is
    opened as a path, for reading only, and left unchanged."""

    def build(state: Any) -> Any:
        fmt = SPARSE_FORMAT if isinstance(state, SparseStoreState) else _FORMAT
        cls = _store_classes.get(fmt)
        if cls is None:
            module = "sparse_store" if fmt == SPARSE_FORMAT else "store"
            raise RuntimeError(
                f"load_store: no class registered for {_CLASS_NAMES[fmt]} files "
                f"(import orasis_uncertainty.mapping.{module})"
            )
        if kind is not None and cls is not kind:
            want = next((f for f, c in _store_classes.items() if c is kind), None)
            raise _Invalid(
                f"it holds a {_CLASS_NAMES[fmt]}, not a "
                f"{_CLASS_NAMES.get(want or '', getattr(kind, '__name__', kind))} "
                f"(read it with {_CLASS_NAMES[fmt]}.load or persistence.load_store)"
            )
        return cls.from_state(state)

    return _load(path, build)


def read_state(path: str | os.PathLike) -> StoreState | SparseStoreState:
    """The state a file written by :func:`write_state` holds, as read (ValueError naming the
    file if it is not one; the values themselves are checked by ``from_state``)."""
    return _load(path, lambda state: state)


def _load(path: str | os.PathLike, build: Any) -> Any:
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
        state = _read_state(con)
        try:
            return build(state)
        except ValueError as exc:
            raise _Invalid(str(exc)) from None
    except _Invalid as exc:
        raise ValueError(f"path: {path!r} is not a saved TransformStore: {exc}") from None
    except (sqlite3.Error, KeyError, TypeError, IndexError, OverflowError) as exc:
        raise ValueError(
            f"path: {path!r} is not a saved TransformStore ({type(exc).__name__}: {exc})"
        ) from None
    finally:
        con.close()


def _read_state(con: sqlite3.Connection) -> StoreState | SparseStoreState:
    try:
        meta = {k: _meta_value(v) for k, v in con.execute("SELECT key, value FROM meta")}
    except (sqlite3.DatabaseError, ValueError, TypeError) as exc:
        raise _Invalid(f"no readable meta table ({exc})") from None
    fmt = meta.get("format")
    if fmt not in _READABLE:
        raise _Invalid(f"format {fmt!r} (this code reads {_FORMAT!r} and {SPARSE_FORMAT!r} files)")
    version = meta.get("schema_version")
    if version not in _READABLE[fmt]:
        raise _Invalid(
            f"schema version {version!r} of a {_CLASS_NAMES[fmt]} file; this code reads "
            f"version{'s' * (len(_READABLE[fmt]) > 1)} "
            f"{' and '.join(map(str, _READABLE[fmt]))}"
        )
    settings = StoreSettings(
        dim=meta["fixed_dim"],
        gate_probability=meta["gate_probability"],
        auto_solve=meta["auto_solve"],
        history=meta.get("history"),
        window=meta.get("window", 0),
        resolve_every=meta.get("resolve_every", 1),
        window_step=meta.get("window_step"),
        window_resolve_iterations=meta.get("resolve_iterations"),
        max_iterations=meta["max_iterations"],
        tolerance=meta["tolerance"],
    )
    frames, factors = _read_frames(con), _read_factors(con)
    if fmt == SPARSE_FORMAT:
        calibrated = version >= 3
        if calibrated:
            factors = _read_factor_calibrations(con, factors)
        return SparseStoreState(
            settings=settings,
            relinearize_every=meta["relinearize_every"],
            relinearize_threshold=meta["relinearize_threshold"],
            dim=meta["dim"],
            next_node=meta["next_node"],
            next_factor=meta["next_factor"],
            frames=frames,
            components=_read_sparse_components(con, calibrated),
            factors=factors,
            calibrations=_read_calibrations(con) if calibrated else [],
        )
    components: list[ComponentState] = []
    index: dict[Any, int] = {}
    rows = con.execute(
        "SELECT cid, anchor, prior_mode, dirty, updates, nodes, T, P, point, prior_nodes, "
        "prior_T, prior_P, factors FROM components ORDER BY cid"
    ).fetchall()
    for cid, anchor, mode, dirty, updates, nodes, T, P, point, pn, pT, pP, fids in rows:
        what = f"component {cid}"
        index[cid] = len(components)
        components.append(
            ComponentState(
                anchor=anchor,
                prior_mode=mode,
                dirty=dirty,
                updates=updates,
                nodes=_int_list(nodes, f"{what} nodes"),
                T=_blob(T, f"{what} poses"),
                P=_blob(P, f"{what} covariance"),
                point=_blob(point, f"{what} point flags"),
                prior_nodes=_int_list(pn, f"{what} prior nodes"),
                prior_T=None if pT is None else _blob(pT, f"{what} prior poses"),
                prior_P=None if pP is None else _blob(pP, f"{what} prior covariance"),
                factors=_int_list(fids, f"{what} factors"),
            )
        )
    frames = [FrameState(fr.name, fr.node, index.get(fr.component, -1), fr.slot) for fr in frames]
    return StoreState(
        settings=settings,
        dim=meta["dim"],
        next_node=meta["next_node"],
        next_factor=meta["next_factor"],
        frames=frames,
        components=components,
        factors=factors,
    )


def _read_frames(con: sqlite3.Connection) -> list[FrameState]:
    """The frames table (``component``: the ``cid`` as written)."""
    return [
        FrameState(name, node, cid, slot)
        for _ord, node, name, cid, slot in con.execute(
            "SELECT ord, node, name, cid, slot FROM frames ORDER BY ord"
        )
    ]


def _read_factors(con: sqlite3.Connection) -> list[FactorState]:
    return [
        FactorState(
            fid,
            parent,
            child,
            kind,
            _blob(Z, f"factor {fid} measurement"),
            _blob(info, f"factor {fid} information"),
            source,
            stamp,
        )
        for fid, parent, child, kind, Z, info, source, stamp in con.execute(
            "SELECT fid, parent, child, kind, Z, info, source, stamp FROM factors ORDER BY fid"
        )
    ]


def _read_calibrations(con: sqlite3.Connection) -> list[CalibrationState]:
    """The calibrations table (pid 0, 1, ... in order: the factors and components refer to
    them; the values are checked by ``from_state``)."""
    out: list[CalibrationState] = []
    rows = con.execute(
        "SELECT pid, name, value, prior_mean, prior_sigma, cid FROM calibrations ORDER BY pid"
    ).fetchall()
    for pid, name, value, mean, sigma, cid in rows:
        if pid != len(out):
            raise _Invalid(f"calibration {pid!r}: calibrations are not numbered 0, 1, ...")
        out.append(CalibrationState(name, value, mean, sigma, cid))
    return out


def _read_factor_calibrations(
    con: sqlite3.Connection, factors: list[FactorState]
) -> list[FactorState]:
    """``factors`` with the calibration ids the factor_calibrations table gives them."""
    bound: dict[Any, tuple[Any, Any]] = {}
    for fid, bias, yaw, speed in con.execute(
        "SELECT fid, range_bias, yaw_gain, speed_gain FROM factor_calibrations"
    ):
        if yaw is None and speed is None:
            gains = None
        elif yaw is None or speed is None:
            raise _Invalid(f"factor {fid!r}: odometry gains ({yaw!r}, {speed!r}): one missing")
        else:
            gains = (yaw, speed)
        if bias is None and gains is None:
            raise _Invalid(f"factor {fid!r}: a calibration row that names no calibration")
        bound[fid] = (bias, gains)
    known = {f.fid for f in factors}
    if not set(bound) <= known:
        raise _Invalid(f"calibrations of unknown factors {sorted(set(bound) - known, key=repr)!r}")
    return [
        dataclasses.replace(f, bias=bound[f.fid][0], gains=bound[f.fid][1]) if f.fid in bound else f
        for f in factors
    ]


def _read_sparse_components(
    con: sqlite3.Connection, calibrated: bool = True
) -> list[SparseComponentState]:
    """The components of a sparse file (cid 0, 1, ... in order: the frames refer to them);
    ``calibrated``: the file has the calibration tables (version 3 on)."""
    out: list[SparseComponentState] = []
    calibrations: dict[Any, tuple[Any, Any]] = {}
    if calibrated:
        calibrations = {
            cid: (ids, solved)
            for cid, ids, solved in con.execute(
                "SELECT cid, calibrations, factorized_calibrations "
                "FROM sparse_component_calibrations"
            )
        }
    rows = con.execute(
        "SELECT cid, anchor, dirty, converged, nodes, factors, factorized_frames, "
        "factorized_factors, low_capacity, priors FROM sparse_components ORDER BY cid"
    ).fetchall()
    for cid, anchor, dirty, converged, nodes, fids, ff, fk, cap, npriors in rows:
        what = f"component {cid}"
        if cid != len(out):
            raise _Invalid(f"{what}: components are not numbered 0, 1, ...")
        arrays = {
            name: _blob(value, f"{what} array {name}")
            for name, value in con.execute(
                "SELECT name, value FROM sparse_arrays WHERE cid = ?", (cid,)
            )
        }

        def array(name: str, arrays: dict = arrays, what: str = what) -> np.ndarray:
            got = arrays.get(name)
            if got is None:
                raise _Invalid(f"{what}: no array {name!r}")
            return got

        fz = None
        if ff is not None or fk is not None:
            fz = SparseFactorizationState(
                ff, fk, array("factorization_T"), arrays.get("factorization_params")
            )
        ids, solved = calibrations.pop(cid, ("[]", "[]"))
        low = None
        if cap is not None:
            low = LowRankState(cap, *(array(f"low_{k}") for k in _LOW_ARRAYS))
        if type(npriors) is not int or npriors < 0:
            raise _Invalid(f"{what}: prior count {npriors!r}")
        priors = [
            SparsePriorState(*(array(f"prior{i}_{k}") for k in _PRIOR_ARRAYS))
            for i in range(npriors)
        ]
        comp_arrays = {k: array(k) for k in _COMPONENT_ARRAYS}
        out.append(
            SparseComponentState(
                anchor=anchor,
                dirty=bool(dirty),
                converged=bool(converged),
                nodes=_int_list(nodes, f"{what} nodes"),
                factors=_int_list(fids, f"{what} factors"),
                priors=priors,
                factorization=fz,
                low_rank=low,
                calibrations=_int_list(ids, f"{what} calibrations"),
                factorized_calibrations=_int_list(solved, f"{what} factorized calibrations"),
                **comp_arrays,
            )
        )
    if calibrations:
        raise _Invalid(f"calibrations of unknown components {sorted(calibrations, key=repr)!r}")
    return out

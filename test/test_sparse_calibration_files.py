"""Map files and states of sparse stores with calibration parameters (range-biased readings,
odometry steps with gains): ``save`` / ``load`` and ``state`` / ``from_state`` give back a
store that answers (relations, joint positions, ``calibration``) and goes on (more relations,
solves) bit for bit as the saved one; a sparse file of schema 2 (no calibration tables)
still loads, one of an unknown newer schema is refused; damaged calibration rows and bad
calibration states are refused naming the defect, the file left unchanged."""

from __future__ import annotations

import dataclasses
import sqlite3

import numpy as np
import pytest
from map_file_helpers import assert_refused_unchanged

from orasis_uncertainty.geometry import se2 as g
from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping import factors as fg
from orasis_uncertainty.mapping import persistence
from orasis_uncertainty.mapping.persistence import load_store, states_equal, store_state
from orasis_uncertainty.mapping.sparse_store import SparseTransformStore
from orasis_uncertainty.mapping.store import TransformStore
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

POSE_COV = np.diag([1e-4, 1e-4, 1e-5])
STEP_COV = np.diag([0.02**2, 0.02**2, 0.005**2])
SIGMA = 0.02  # m, a reading's noise per axis
LANDMARKS = np.array([[3, 2], [6, 1], [1, 5], [-2, -1], [4, -3]], dtype=float)


def _point(z: np.ndarray, sigma: float = SIGMA) -> UncertainTransform:
    info = np.zeros((3, 3))
    info[:2, :2] = np.eye(2) / sigma**2
    return UncertainTransform.from_information(SE2(float(z[0]), float(z[1]), 0.0), info)


def _reading(rng, pose: np.ndarray, mark: np.ndarray, bias: float = 0.0) -> np.ndarray:
    t = g.transform_points(g.inverse(pose), mark[None, :])[0]
    return t + bias * t / np.linalg.norm(t) + rng.normal(0.0, SIGMA, 2)


def _range_bias_store(seed: int = 3):
    """A 2D store with a range-biased camera (solved, then a new pose and a new landmark
    added: its answers come from the kept factorization and the tree), a calibration no
    relation reads yet and a second component without calibrations; and the readings still
    to come (loop readings first: a dirty component, then re-solved)."""
    rng = np.random.default_rng(seed)
    poses = np.array([[0, 0, 0], [2, 0, 0.5], [4, 1, 1.0], [1, 3, -2], [5, 4, 2.5]], float)
    store = SparseTransformStore(2)
    store.add_calibration("camera", 0.2)
    store.add_calibration("lidar", 0.05, mean=0.01)
    for i, p in enumerate(poses[:4]):
        store.add_relation("world", f"p{i}", UncertainTransform(SE2(*p), POSE_COV))
    for i, p in enumerate(poses[:3]):
        for j, m in enumerate(LANDMARKS[:4]):
            reading = _point(_reading(rng, p, m, 0.1))
            store.add_relation(f"p{i}", f"l{j}", reading, range_bias="camera")
    store.calibration("camera")  # a solve
    store.add_relation("world", "p4", UncertainTransform(SE2(*poses[4]), POSE_COV))
    reading = _point(_reading(rng, poses[3], LANDMARKS[4], 0.1))
    store.add_relation("p3", "l4", reading, range_bias="camera")  # a tree leaf
    store.add_relation("a", "b", UncertainTransform(SE2(1.0, 0.0, 0.1), POSE_COV))
    rest = [
        (f"p{i}", f"l{j}", _point(_reading(rng, poses[i], m, 0.1)), "camera")
        for i in (3, 4)
        for j, m in enumerate(LANDMARKS)
    ]
    rest.append(("p4", "l9", _point(np.array([1.0, 2.0])), "camera"))  # a new landmark
    return store, rest


def _gain_store(seed: int = 5):
    """A 2D robot whose odometry steps read a yaw-rate and a speed gain (executed with gains
    0.05 and -0.08), landmark readings from its true poses, solved part way; and the steps
    and readings still to come."""
    rng = np.random.default_rng(seed)
    store = SparseTransformStore(2)
    store.add_calibration("yaw", 0.1)
    store.add_calibration("speed", 0.1)
    gains = np.array([[0.05, -0.08]])
    truth = np.eye(3)
    events = [("world", "x0", UncertainTransform(SE2(0.0, 0.0, 0.0), POSE_COV), None)]
    for i in range(14):
        cmd = SE2(0.6, 0.0, 0.25 + 0.05 * np.sin(i)).matrix()
        moved, _ = fg.gained_increment(cmd[None], gains)
        truth = truth @ moved[0] @ SE2.exp(rng.multivariate_normal(np.zeros(3), STEP_COV)).matrix()
        events.append(
            (
                f"x{i}",
                f"x{i + 1}",
                UncertainTransform(SE2.from_matrix(cmd), STEP_COV),
                ("yaw", "speed"),
            )
        )
        pose = g.from_matrix(truth[None])[0]
        for j, m in enumerate(LANDMARKS):
            if (i + j) % 2 == 0:
                events.append((f"x{i + 1}", f"l{j}", _point(_reading(rng, pose, m)), None))
    cut = len(events) // 2
    for a, b, r, names in events[:cut]:
        store.add_relation(a, b, r, odometry_gains=names)
    store.calibration("yaw")  # a solve
    rest = []
    for i, (a, b, r, names) in enumerate(events[cut:]):  # new frames only, for a while
        if i < 8 and b not in store.frames():
            store.add_relation(a, b, r, odometry_gains=names)
        else:
            rest.append((a, b, r, names))
    return store, rest


def _same_answers(a: SparseTransformStore, b: SparseTransformStore) -> None:
    """Bitwise the same calibrations, relations and joint positions."""
    assert a.calibrations() == b.calibrations()
    for name in a.calibrations():
        assert a.calibration(name) == b.calibration(name), name
    frames = a.frames()
    assert b.frames() == frames
    base = next(f for f in frames if not a.is_point(f))
    for f in frames:
        try:
            r = a.relation(base, f)
        except ValueError:  # not connected to the base
            continue
        s = b.relation(base, f)
        assert np.array_equal(r.mean.matrix(), s.mean.matrix()), f
        if r.is_partial:
            assert np.array_equal(r.information, s.information), f
        else:
            assert np.array_equal(r.cov, s.cov), f
    linked = [f for f in frames if f in a.mean_poses(base)][:6]
    m1, c1 = a.joint_positions(linked, base)
    m2, c2 = b.joint_positions(linked, base)
    assert np.array_equal(m1, m2) and np.array_equal(c1, c2)


def _round_trip_goes_on(tmp_path, store, rest, add) -> None:
    path = tmp_path / "map.db"
    store.save(path)
    loaded = SparseTransformStore.load(path)
    twin = SparseTransformStore.from_state(store.state())
    assert states_equal(store_state(store), store_state(loaded))
    assert states_equal(store_state(store), store_state(twin))
    assert persistence.read_state(path).calibrations == store.state().calibrations
    _same_answers(store, loaded)
    _same_answers(store, twin)
    assert states_equal(store_state(store), store_state(loaded))  # the same solves
    for event in rest:  # the same gate decisions and distances, bit for bit
        x, y, z = (add(s, event) for s in (store, loaded, twin))
        assert x == y == z or (x.distance2 != x.distance2 and y.distance2 != y.distance2), x
    for s in (store, loaded, twin):
        s.solve()
    assert states_equal(store_state(store), store_state(loaded))
    assert states_equal(store_state(store), store_state(twin))
    _same_answers(store, loaded)
    _same_answers(store, twin)


def test_a_range_biased_store_round_trips_bit_for_bit_and_goes_on_the_same(tmp_path):
    store, rest = _range_bias_store()
    comp = store._sparse(store._names["p0"])
    assert comp.has_tree() and not comp.dirty and comp.graph_params == [0]
    state = store.state()
    assert [c.name for c in state.calibrations] == ["camera", "lidar"]
    assert state.calibrations[0].component is not None and state.calibrations[1].component is None
    assert sum(f.bias is not None for f in state.factors) == 13

    def add(s, event):
        a, b, r, bias = event
        return s.add_relation(a, b, r, range_bias=bias)

    _round_trip_goes_on(tmp_path, store, rest, add)
    assert store.calibration("camera")[0] > 0.05  # (the camera's bias is 0.1 m)


def test_a_store_with_odometry_gains_round_trips_bit_for_bit_and_goes_on_the_same(tmp_path):
    store, rest = _gain_store()
    comp = store._sparse(store._names["x0"])
    assert comp.has_tree() and not comp.dirty and comp.graph_params == [0, 1]
    # (the kept factorization was formed before the solve's last step: not at the values)
    assert comp.graph is not None and comp.graph.params_linearized is not None
    assert not np.array_equal(comp.graph.params_linearized, comp.graph.params)
    assert any(f.gains == (0, 1) for f in store.state().factors)

    def add(s, event):
        a, b, r, names = event
        return s.add_relation(a, b, r, odometry_gains=names)

    _round_trip_goes_on(tmp_path, store, rest, add)


def _point_3d(z: np.ndarray, sigma: float = SIGMA) -> UncertainTransform:
    info = np.zeros((6, 6))
    info[:3, :3] = np.eye(3) / sigma**2
    M = np.eye(4)
    M[:3, 3] = z
    return UncertainTransform.from_information(SE3.from_matrix(M), info)


def test_a_3d_range_biased_store_round_trips_bit_for_bit_and_goes_on_the_same(tmp_path):
    """SE(3): four poses, five landmarks read with a 0.1 m range bias (seed 4); the first
    three poses' readings before the save (and a solve), the last pose's after it."""
    rng = np.random.default_rng(4)
    cov = np.diag([1e-4] * 3 + [1e-5] * 3)
    store = SparseTransformStore(3)
    store.add_calibration("camera", 0.2)
    marks = rng.normal(0.0, 3.0, (5, 3))
    events = []
    for i in range(4):
        M = np.eye(4)
        M[:3, 3] = [1.0 * i, 0.5 * i, 0.1 * i]
        store.add_relation("world", f"p{i}", UncertainTransform(SE3.from_matrix(M), cov))
        for j, m in enumerate(marks):
            t = m - M[:3, 3]
            z = t + 0.1 * t / np.linalg.norm(t) + rng.normal(0.0, SIGMA, 3)
            events.append((f"p{i}", f"l{j}", _point_3d(z), "camera"))
    for a, b, r, bias in events[:15]:
        store.add_relation(a, b, r, range_bias=bias)
    store.calibration("camera")  # a solve

    def add(s, event):
        a, b, r, bias = event
        return s.add_relation(a, b, r, range_bias=bias)

    _round_trip_goes_on(tmp_path, store, events[15:], add)
    assert store.calibration("camera")[0] > 0.05  # (the camera's bias is 0.1 m)


def _read_after_solve() -> SparseTransformStore:
    """A store whose factorization solved no calibration; its component reads one since."""
    store = SparseTransformStore(2)
    store.add_calibration("camera", 0.2)
    store.add_relation("world", "p0", UncertainTransform(SE2(0.0, 0.0, 0.0), POSE_COV))
    store.add_relation("world", "p1", UncertainTransform(SE2(2.0, 0.0, 0.3), POSE_COV))
    store.add_relation("p0", "p1", UncertainTransform(SE2(2.0, 0.0, 0.3), POSE_COV))
    store.relation("p0", "p1")  # a solve
    store.add_relation("p0", "l0", _point(np.array([3.0, 2.0])), range_bias="camera")
    return store


def test_a_store_read_by_calibrations_after_its_solve_round_trips(tmp_path):
    store = _read_after_solve()
    comp = store._sparse(store._names["p0"])
    assert comp.bias_params == [0] and comp.graph_params == [] and comp.graph is not None
    store.save(tmp_path / "map.db")
    loaded = SparseTransformStore.load(tmp_path / "map.db")
    assert states_equal(store_state(store), store_state(loaded))
    _same_answers(store, loaded)


def _schema_2(path) -> None:
    """Turn a sparse file without calibrations into what schema 2 wrote."""
    con = sqlite3.connect(path)
    with con:
        for table in ("calibrations", "factor_calibrations", "sparse_component_calibrations"):
            con.execute(f"DROP TABLE {table}")
        con.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")
    con.close()


def test_a_sparse_file_of_schema_2_still_loads_and_an_unknown_newer_one_is_refused(tmp_path):
    store = SparseTransformStore(2, auto_solve=False)
    rng = np.random.default_rng(1)
    for i in range(6):
        store.add_relation(f"x{i}", f"x{i + 1}", UncertainTransform(SE2(0.5, 0.0, 0.3), STEP_COV))
        store.add_relation(f"x{i + 1}", f"l{i % 3}", _point(rng.normal(size=2) + 2.0, 0.1))
    store.add_relation("x0", "x6", store.relation("x0", "x6"))  # a low-rank part
    path = tmp_path / "map.db"
    store.save(path)
    assert persistence.read_state(path) is not None
    _schema_2(path)
    content = path.read_bytes()
    loaded = SparseTransformStore.load(path)
    assert states_equal(store_state(store), store_state(loaded))
    assert loaded.calibrations() == []
    assert path.read_bytes() == content
    # written again, in the current schema, with a calibration
    loaded.add_calibration("camera", 0.1)
    loaded.save(path)
    assert SparseTransformStore.load(path).calibrations() == ["camera"]
    con = sqlite3.connect(path)
    with con:
        con.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(4),))
    con.close()
    with pytest.raises(
        ValueError,
        match=r"schema version 4 of a SparseTransformStore file; this code reads versions 2 and 3",
    ):
        load_store(path)
    assert persistence.SPARSE_SCHEMA_VERSION == 3 and persistence.SCHEMA_VERSION == 2


def _sql(*statements):
    def damage(path):
        con = sqlite3.connect(path)
        with con:
            for s in statements:
                con.execute(s)
        con.close()

    return damage


#: a change to a good file's calibration rows, and what the refusal must name
_DAMAGES = {
    "sigma": (
        _sql("UPDATE calibrations SET prior_sigma = -0.2 WHERE pid = 0"),
        "calibration 0 ('camera'): prior_sigma -0.2 is not > 0",
    ),
    "value": (
        _sql("UPDATE calibrations SET value = 9e999 WHERE pid = 0"),
        "calibration 0 ('camera'): value inf is not a finite number",
    ),
    "name": (
        _sql("UPDATE calibrations SET name = 'camera' WHERE pid = 1"),
        "calibration 1: name 'camera' repeated",
    ),
    "numbering": (
        _sql("UPDATE calibrations SET pid = 5 WHERE pid = 1"),
        "calibrations are not numbered 0, 1, ...",
    ),
    "factor bias": (
        _sql(
            "UPDATE factor_calibrations SET range_bias = 7 "
            "WHERE fid = (SELECT MAX(fid) FROM factor_calibrations)"
        ),
        "range bias 7: unknown calibration id",
    ),
    "factor of a dropped calibration": (
        _sql(
            "DELETE FROM calibrations WHERE pid = 1",
            "UPDATE calibrations SET pid = 1 WHERE pid = 0",
            "INSERT INTO calibrations VALUES (0, 'other', 0.0, 0.0, 0.1, NULL)",
        ),
        "calibration 0 ('other'): component None, but component 0 does",
    ),
    "unknown factor": (
        _sql("INSERT INTO factor_calibrations VALUES (9999, 0, NULL, NULL)"),
        "calibrations of unknown factors [9999]",
    ),
    "owner": (
        _sql("UPDATE calibrations SET cid = 1 WHERE pid = 0"),
        "calibration 0 ('camera'): component 1, but component 0 does",
    ),
    "component ids": (
        _sql("UPDATE sparse_component_calibrations SET calibrations = '[0, 5]'"),
        "component 0: calibrations [0, 5]: unknown calibration id",
    ),
    "component reads": (
        _sql(
            "UPDATE sparse_component_calibrations "
            "SET calibrations = '[]', factorized_calibrations = '[]'"
        ),
        "component 0: calibrations [], its relations read [0]",
    ),
    "factorization values": (
        _sql("DELETE FROM sparse_arrays WHERE name = 'factorization_params'"),
        "component 0 factorization calibration values: expected a float64 array",
    ),
}


@pytest.mark.parametrize("kind", list(_DAMAGES))
def test_damaged_calibration_rows_are_refused_naming_the_defect_and_the_file_is_unchanged(
    tmp_path, kind
):
    store, _ = _range_bias_store()
    path = tmp_path / "map.db"
    store.save(path)
    damage, message = _DAMAGES[kind]
    damage(path)
    assert_refused_unchanged(path, message)


def test_a_damaged_gain_row_is_refused(tmp_path):
    store, _ = _gain_store()
    path = tmp_path / "map.db"
    store.save(path)
    for sql, message in (
        (
            "UPDATE factor_calibrations SET speed_gain = NULL",
            "odometry gains (0, None): one missing",
        ),
        (
            "UPDATE factor_calibrations SET speed_gain = 0",
            "odometry gains (0, 0): the same calibration twice",
        ),
        (
            "UPDATE factor_calibrations SET yaw_gain = 3",
            "odometry gains (3, 1): unknown calibration ids",
        ),
    ):
        copy = tmp_path / "damaged.db"
        copy.write_bytes(path.read_bytes())
        _sql(sql)(copy)
        assert_refused_unchanged(copy, message, also_load_store=False)


def _with(state, **changes):
    return dataclasses.replace(state, **changes)


def _calibration(state, i, **changes):
    cals = list(state.calibrations)
    cals[i] = dataclasses.replace(cals[i], **changes)
    return _with(state, calibrations=cals)


def _factor(state, pick, **changes):
    fs = list(state.factors)
    i = next(k for k, f in enumerate(fs) if pick(f))
    fs[i] = dataclasses.replace(fs[i], **changes)
    return _with(state, factors=fs)


def _component(state, **changes):
    cs = list(state.components)
    cs[0] = dataclasses.replace(cs[0], **changes)
    return _with(state, components=cs)


def _factorization(state, **changes):
    fz = dataclasses.replace(state.components[0].factorization, **changes)
    return _component(state, factorization=fz)


def test_from_state_refuses_bad_calibration_states():
    store, _ = _range_bias_store()
    state = store.state()
    biased = lambda f: f.bias is not None  # noqa: E731
    full = lambda f: f.kind == "full"  # noqa: E731
    cases = [
        (_calibration(state, 0, value=float("nan")), "value nan is not a finite number"),
        (_calibration(state, 0, prior_mean=float("inf")), "prior_mean inf is not a finite"),
        (_calibration(state, 0, prior_sigma=0.0), "prior_sigma 0.0 is not > 0"),
        (_calibration(state, 0, value=1), "value 1 is not a finite number"),
        (_calibration(state, 1, name="camera"), "name 'camera' repeated"),
        (_calibration(state, 1, name=""), "calibration 1: name ''"),
        (_calibration(state, 0, component=None), "component None, but component 0 does"),
        (_calibration(state, 1, component=1), "component 1, but no component reads it"),
        (_calibration(state, 0, component=7), "calibration 0 ('camera'): component 7"),
        (_factor(state, biased, bias=2), "range bias 2: unknown calibration id"),
        (_factor(state, full, bias=0), "a range bias on a relation that is not a reading"),
        (_factor(state, biased, bias=1), "calibrations [0], its relations read [0, 1]"),
        (
            _factor(state, biased, bias=None, gains=(0, 1)),
            "odometry gains on a relation that is not an SE(2) step",
        ),
        (_factor(state, biased, gains=(0, 1)), "a range bias on a relation that is not"),
        (_factor(state, full, gains=(0, 0)), "the same calibration twice"),
        (_factor(state, full, gains=(0, 9)), "unknown calibration ids"),
        (_component(state, calibrations=[0, 0]), "component 0: calibrations repeated"),
        (_component(state, calibrations=[0, -1]), "unknown calibration id"),
        (_component(state, factorized_calibrations=[1]), "factorized calibrations [1] do not fit"),
        (
            _component(state, factorized_calibrations=[]),
            "its factorization solved relations reading calibrations [0] it does not hold",
        ),
        (_factorization(state, params=np.zeros(2)), "factorization calibration values: shape (2,)"),
        (
            _factorization(state, params=np.array([np.nan])),
            "factorization calibration values: not finite",
        ),
    ]
    for bad, message in cases:
        with pytest.raises(ValueError) as info:
            SparseTransformStore.from_state(bad)
        assert message in str(info.value), (message, str(info.value))
    # calibration values for a factorization that solved no calibration
    small = _read_after_solve()
    bad = _factorization(small.state(), params=np.array([0.1]))
    with pytest.raises(ValueError, match="calibration values of a factorization that solved none"):
        SparseTransformStore.from_state(bad)
    # the good state still builds, and a dense state refuses a calibration binding
    assert states_equal(store_state(store), store_state(SparseTransformStore.from_state(state)))
    dense = TransformStore(2)
    dense.add_relation("a", "b", UncertainTransform(SE2(1.0, 0.0, 0.0), POSE_COV))
    with pytest.raises(ValueError, match="calibration binding"):
        TransformStore.from_state(_factor(dense.state(), full, bias=0))

"""TransformStore.save / load: versioned SQLite schema, exact round trip, crash safety."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from orasis_uncertainty.geometry.se2 import SE2
from orasis_uncertainty.geometry.se3 import SE3
from orasis_uncertainty.mapping.persistence import SCHEMA_VERSION, states_equal, store_state
from orasis_uncertainty.mapping.store import TransformStore
from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

REPO = Path(__file__).resolve().parents[1]


def _store2(auto_solve: bool = True) -> TransformStore:
    rng = np.random.default_rng(3)
    s = TransformStore(2, gate_probability=0.95, auto_solve=auto_solve)
    C = np.diag([0.01, 0.02, 0.003])
    s.add_relation("odom", "base", UncertainTransform(SE2(0.1, 0.2, 0.3), C), "odo", 1.25)
    for i in range(4):
        s.add_relation("base", f"b{i}", UncertainTransform(SE2(*rng.normal(0, 2, 3)), C))
    info = np.zeros((3, 3))
    info[:2, :2] = np.eye(2) * 50.0
    s.add_relation("base", "p0", UncertainTransform.from_information(SE2(1.0, 2.0, 0.0), info))
    s.advance("base", UncertainTransform(SE2(0.3, 0.0, 0.1), C * 0.1), stamp=2.5)
    rel = s.relation("base", "b1")
    s.add_relation("base", "b1", rel, source="reobs", stamp=3.0)  # after a marginalization
    s.add_relation("x", "y", UncertainTransform(SE2(1.0, 0.0, 0.0), C))  # second component
    return s


def _store3() -> TransformStore:
    s = TransformStore(3)
    C = np.diag([0.01, 0.02, 0.015, 0.002, 0.003, 0.004])
    s.add_relation("a", "b", UncertainTransform(SE3.from_xyz_rpy(1, 2, 3, 0.1, 0.2, 0.3), C))
    s.add_relation("b", "c", UncertainTransform(SE3.from_xyz_rpy(-1, 0, 1, 0.3, -0.2, 0.1), C))
    s.add_relation("a", "c", UncertainTransform(SE3.from_xyz_rpy(0.1, 2.2, 3.9, 0.4, 0.0, 0.5), C))
    return s


@pytest.mark.parametrize("make", [_store2, lambda: _store2(False), _store3, TransformStore])
def test_round_trip_is_bitwise_exact(tmp_path, make):
    store = make()
    path = tmp_path / "store.db"
    store.save(path)
    loaded = TransformStore.load(path)
    assert states_equal(store_state(store), store_state(loaded))
    assert loaded.frames() == store.frames()
    for a in store.frames():
        for b in store.frames():
            if not store.connected(a, b) or store.is_point(a):
                continue
            r1, r2 = store.relation(a, b), loaded.relation(a, b)
            assert r1.mean.matrix().tobytes() == r2.mean.matrix().tobytes()
            m1 = r1.information if r1.is_partial else r1.cov
            m2 = r2.information if r2.is_partial else r2.cov
            assert m1.tobytes() == m2.tobytes()


def test_saving_over_an_existing_file_replaces_it(tmp_path):
    path = tmp_path / "s.db"
    _store3().save(path)
    small = TransformStore(2)
    small.add_relation("u", "v", UncertainTransform(SE2(1, 0, 0), np.eye(3) * 0.01))
    small.save(path)
    assert TransformStore.load(path).frames() == ["u", "v"]
    assert [p.name for p in tmp_path.iterdir()] == ["s.db"]  # no temp file left


def test_load_rejects_other_schema_versions_and_foreign_files(tmp_path):
    path = tmp_path / "s.db"
    _store3().save(path)
    con = sqlite3.connect(path)
    with con:
        con.execute(
            "UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION + 1),)
        )
    con.close()
    with pytest.raises(ValueError, match="schema version"):
        TransformStore.load(path)
    other = tmp_path / "other.db"
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE t (x)")
    con.close()
    with pytest.raises(ValueError, match="not a saved TransformStore"):
        TransformStore.load(other)
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(ValueError, match="not a saved TransformStore"):
        TransformStore.load(junk)
    with pytest.raises(ValueError, match="no such file"):
        TransformStore.load(tmp_path / "missing.db")


_WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from orasis_uncertainty.mapping import persistence
    from orasis_uncertainty.geometry.se2 import SE2
    from orasis_uncertainty.mapping.store import TransformStore
    from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

    s = TransformStore(2, auto_solve=False)
    C = np.diag([0.01, 0.02, 0.003])
    for i in range(60):
        s.add_relation(f"n{i}", f"n{i + 1}", UncertainTransform(SE2(1.0, 0.0, 0.1), C))
    slow = persistence._encode

    def encode(a):  # slow the writer down so that the kill lands mid-save
        time.sleep(0.02)
        return slow(a)

    persistence._encode = encode
    print("saving", flush=True)
    s.save(sys.argv[1])
    print("saved", flush=True)
    """
)


def test_a_writer_killed_mid_save_leaves_the_previous_file_intact(tmp_path):
    path = tmp_path / "store.db"
    original = _store3()
    original.save(path)
    before = store_state(original)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, env=env, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "saving"
        deadline = time.monotonic() + 20.0
        while not any(p.name.endswith(".tmp") for p in tmp_path.iterdir()):
            assert time.monotonic() < deadline, "the writer never started its temp file"
            time.sleep(0.01)
        time.sleep(0.2)  # well inside the save (60+ slowed array writes)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    leftovers = [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    assert leftovers, "the kill should have interrupted the save (temp file still there)"
    assert states_equal(before, store_state(TransformStore.load(path)))

"""orasis-demo end to end: the simulated scene into the estimator node over ROS, a per-beacon
table with its verdict, a PNG, and the same table on every run of one seed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

import pytest

from ros_harness import find_executable, ros_environment

#: [s] deadline of one demo run (a few seconds when the machine is idle): only against a hang
DEMO_TIMEOUT_S = 300.0


def _run_demo(args: list[str], domain_id: int) -> subprocess.CompletedProcess:
    """Run ``orasis-demo args`` in a session of its own. Past DEMO_TIMEOUT_S the whole
    session is killed, the estimator the demo started with it: a SIGKILL of the demo alone
    leaves that estimator running in the domain, where it answers the next test given the
    same domain id."""
    proc = subprocess.Popen(
        [str(find_executable("orasis-demo")), *args],
        env=ros_environment(domain_id),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=DEMO_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        raise AssertionError(
            f"orasis-demo still running after {DEMO_TIMEOUT_S} s:\n{out}{err}"
        ) from None
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _has_matplotlib() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.slow
@pytest.mark.ros
def test_short_demo_prints_the_beacon_table_and_writes_a_png(ros_domain, tmp_path: Path):
    figure = tmp_path / "demo.png"
    summary = tmp_path / "demo.json"
    args = [
        "--duration", "16", "--time-scale", "4", "--seed", "3", "--beacons", "5",
        "--domain-id", str(ros_domain.domain_id),
        "--figure", str(figure), "--json", str(summary), "--quiet",
    ]  # fmt: skip
    done = _run_demo(args, ros_domain.domain_id)
    assert done.returncode == 0, done.stdout + done.stderr
    out = done.stdout
    assert "beacon" in out and "3-sigma" in out and "NEES" in out
    assert "mean NEES" in out
    assert "verdict: " in out and "band" in out
    assert any(w in out for w in ("inside:", "below:", "above:"))  # what the verdict means
    if _has_matplotlib():  # the plot extra (requirements/plot.txt); scripts/demo installs it
        assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads(summary.read_text())
    rows = data["beacons"]
    assert rows, "no beacon estimates"
    for row in rows:
        assert row["error_m"] >= 0.0 and row["bound_3sigma_m"] > 0.0 and row["nees"] >= 0.0
    assert data["summary"]["beacons_seen"] == len(rows)
    assert data["summary"]["nees_dof"] == 2
    s = data["summary"]
    assert s["nees_verdict"] in ("inside", "below", "above")
    lo, hi = s["nees_band_shared"]
    assert lo < hi
    assert s["nees_verdict"] == (
        "below" if s["mean_nees"] < lo else "above" if s["mean_nees"] > hi else "inside"
    )


def test_map_figure_draws_ellipses_and_nees_band(tmp_path: Path):
    pytest.importorskip("matplotlib")
    import numpy as np

    from orasis_uncertainty.evaluation import plotting

    ring = plotting.ellipse_points(np.zeros(2), np.diag([4.0, 1.0]), 0.95, n=360)
    # the 95 % contour of N(0, diag(4, 1)): semi-axes 2 sqrt(5.991) and sqrt(5.991)
    assert np.abs(ring[:, 0]).max() == pytest.approx(2 * 5.991**0.5, rel=1e-3)
    assert np.abs(ring[:, 1]).max() == pytest.approx(5.991**0.5, rel=1e-3)
    fig = plotting.MapFigure(
        title="test",
        beacons=[plotting.BeaconPlot("beacon_0", np.array([1.0, 2.0]), np.eye(2) * 0.01, None)],
        truth_path=np.array([[0.0, 0.0], [1.0, 1.0]]),
        nees_t=np.array([0.0, 1.0]),
        nees_mean=np.array([2.0, 2.5]),
        nees_count=np.array([1, 1]),
    )
    out = plotting.map_figure(fig, tmp_path / "f.png")
    assert out.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
@pytest.mark.ros
def test_ctrl_c_stops_the_demo_and_its_children_and_still_prints_the_table(ros_domain):
    import threading

    seen = threading.Event()
    lines: list[str] = []

    def restore_signals() -> None:  # a parent may have left SIGINT ignored
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    proc = subprocess.Popen(
        [str(find_executable("orasis-demo")), "--duration", "120", "--time-scale", "2",
         "--domain-id", str(ros_domain.domain_id), "--no-figure", "--beacons", "4"],
        env=ros_environment(ros_domain.domain_id),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=restore_signals,
        start_new_session=True,  # killed as a session below if it hangs
    )  # fmt: skip

    def pump() -> None:
        for line in proc.stderr:
            lines.append(line)
            if "beacons tracked" in line:
                seen.set()

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    try:
        assert seen.wait(60.0), "".join(lines)
        children = subprocess.run(
            ["ps", "-o", "pid=", "--ppid", str(proc.pid)], capture_output=True, text=True
        ).stdout.split()
        assert children, "the demo runs no estimator"
        proc.send_signal(signal.SIGINT)
        out = proc.stdout.read()
        assert proc.wait(timeout=30.0) == 130
        reader.join(timeout=10.0)  # the stderr pump reads until EOF
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert "interrupted" in "".join(lines)
    assert "3-sigma" in out
    # the estimator it started is gone too (this demo's children only: other runs on the
    # machine may have demos of their own)
    for pid in children:
        with pytest.raises(ProcessLookupError):
            os.kill(int(pid), 0)


def _demo_table(domain_id: int, tmp_path: Path, name: str) -> str:
    args = ["--duration", "12", "--time-scale", "8", "--seed", "5", "--beacons", "4"]
    args += ["--no-figure", "--quiet", "--domain-id", str(domain_id)]
    done = _run_demo([*args, "--output", str(tmp_path / name)], domain_id)
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout


@pytest.mark.slow
@pytest.mark.ros
def test_two_runs_of_one_seed_print_the_same_table(ros_domain, tmp_path: Path):
    first = _demo_table(ros_domain.domain_id, tmp_path, "a")
    second = _demo_table(ros_domain.domain_id, tmp_path, "b")
    assert "verdict" in first
    runs = [json.loads((tmp_path / n / "demo.json").read_text()) for n in ("a", "b")]
    counters = [r["summary"]["estimator_counters"] for r in runs]
    assert first == second, (counters, first, second)
    for run in runs:
        assert run["summary"]["unconfirmed"] == {"odometry": 0, "observations": 0}


@pytest.mark.slow
@pytest.mark.ros
def test_the_demo_reports_what_the_pure_estimator_computes_from_the_same_inputs(
    ros_domain, tmp_path: Path
):
    import numpy as np

    from orasis_uncertainty.apps.demo_runner import reading_model_parameters
    from orasis_uncertainty.estimation.estimator import Estimator, EstimatorConfig
    from orasis_uncertainty.geometry.se2 import SE2
    from orasis_uncertainty.models.reading_model import reading_models_from_lists
    from orasis_uncertainty.ros.simulator_node import SimConfig, Simulation
    from orasis_uncertainty.uncertainty.uncertain_transform import UncertainTransform

    _demo_table(ros_domain.domain_id, tmp_path, "a")
    rows = json.loads((tmp_path / "a" / "demo.json").read_text())["beacons"]
    # the same scene through the pure Estimator: anchor, every step, the closing message
    sim = Simulation(SimConfig(seed=5, num_beacons=4, full_pose_fraction=0.34, duration=12.0))
    # the demo's reading model of base_link (the scene's sensor law), as the node gets it
    models = reading_model_parameters(sim.config)
    est = Estimator(
        EstimatorConfig(
            output_frame="odom",
            reading_models=reading_models_from_lists(
                models["reading_model_frames"],
                models["reading_models"],
                models["reading_model_coefficients"],
            ),
        )
    )
    est.odometry(UncertainTransform.from_parent_cov(SE2(0.0, 0.0, 0.0), np.eye(3) * 1e-9), 1000.0)
    last = None
    while sim.stamp - 1000.0 < 12.0 - 1e-9:
        step = sim.step()
        last = UncertainTransform.from_parent_cov(SE2(*step.odometry), step.odometry_parent_cov)
        est.odometry(last, step.stamp)
        for ob in step.observations:
            est.observe("base_link", ob.beacon, ob.transform(), step.stamp)
    est.odometry(last, sim.stamp + 1.0 / sim.config.rate)
    truth = sim.beacons_in_odom()
    for row in rows:
        m = est.estimate(row["beacon"]).mean
        error = float(np.hypot(m.x - truth[row["beacon"]][0], m.y - truth[row["beacon"]][1]))
        assert row["error_m"] == pytest.approx(error, abs=1e-6), row["beacon"]


def test_verdict_says_inside_below_or_above_and_what_it_means():
    from orasis_uncertainty.apps.demo_report import verdict_lines
    from orasis_uncertainty.evaluation.metrics import VERDICT_MEANING, nees_verdict

    assert nees_verdict(0.1, (0.3, 5.0)) == "below"
    assert nees_verdict(2.0, (0.3, 5.0)) == "inside"
    assert nees_verdict(7.0, (0.3, 5.0)) == "above"
    assert nees_verdict(float("nan"), (0.3, 5.0)) == "none"
    assert "cautious" in VERDICT_MEANING["below"] and "overconfident" in VERDICT_MEANING["above"]
    summary = {
        "mean_nees": 0.1,
        "beacons_seen": 4,
        "nees_band": [0.6, 4.0],
        "nees_band_shared": [0.3, 5.0],
        "nees_verdict": "below",
    }
    text = "\n".join(verdict_lines(summary))
    assert "verdict: below the 95 % band [0.30, 5.00]" in text
    assert VERDICT_MEANING["below"] in text

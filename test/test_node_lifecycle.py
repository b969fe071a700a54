"""The installed ``estimator`` executable: graph presence, clean stop, parameter checks.

Each test runs the node as a subprocess in a ROS domain of its own (test/ros_harness.py), except
the tests that only describe parameters or have a value refused: they share one node of the
module (``shared_estimator``; a refused value leaves it as it was, and each test checks that).
Contract: exit code 0 within 2 s on SIGINT and on SIGTERM; invalid parameters are refused.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator

import pytest

from orasis_uncertainty.ros.estimator_node import PARAMETERS
from ros_harness import (
    DEFAULT_PARAMS_FILE,
    PARAMETER_RESEND_S,
    NodeProcess,
    ProcessFactory,
    RosTestContext,
    allocate_domain_id,
)

pytestmark = pytest.mark.ros

STOP_LIMIT_S = 2.0


@pytest.fixture(scope="module")
def shared_estimator(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[RosTestContext, NodeProcess]]:
    """One ``estimator`` (config/estimator.yaml) and a probe, in a domain of this module's own:
    (ros, process) for the tests that leave the node's parameters as they found them."""
    lease = allocate_domain_id()
    try:
        ctx = RosTestContext(lease)
        try:
            factory = ProcessFactory(lease.domain_id, tmp_path_factory.mktemp("estimator"))
            try:
                yield ctx, factory("estimator", params_file=DEFAULT_PARAMS_FILE)
            finally:
                factory.close()
        finally:
            ctx.close()
    finally:
        lease.release()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_estimator_appears_on_graph_and_exits_zero_on_signal(ros, estimator_process, sig):
    proc = estimator_process()
    ros.wait_for_node("estimator", timeout=15.0)
    assert proc.running(), proc.output
    code = proc.stop(sig, timeout=5.0)
    assert code == 0, f"exit code {code} after {sig.name}:\n{proc.output}"
    assert proc.stop_seconds is not None
    assert proc.stop_seconds < STOP_LIMIT_S, f"took {proc.stop_seconds:.2f} s"
    assert "Traceback" not in proc.output, proc.output
    ros.wait_for_node_gone("estimator")


def test_estimator_declares_every_parameter_with_description_and_range(shared_estimator):
    from rcl_interfaces.srv import DescribeParameters

    ros, proc = shared_estimator
    assert proc.running(), proc.output
    names = [spec.name for spec in PARAMETERS]
    req = DescribeParameters.Request(names=names)
    res = ros.call_service(
        DescribeParameters,
        "/estimator/describe_parameters",
        req,
        15.0,
        resend_after=PARAMETER_RESEND_S,
    )
    by_name = {d.name: d for d in res.descriptors}
    assert set(by_name) == set(names)
    for spec in PARAMETERS:
        desc = by_name[spec.name]
        assert desc.description.strip(), spec.name
        if spec.unit:
            assert f"[{spec.unit}]" in desc.description
        if isinstance(spec.default, float):
            assert len(desc.floating_point_range) == 1, spec.name
            rng = desc.floating_point_range[0]
            assert rng.from_value <= spec.default <= rng.to_value


def _set_one(ros: RosTestContext, name: str, value) -> tuple[bool, str]:
    (result,) = ros.set_parameters("estimator", {name: value}, timeout=15.0)
    return result.successful, result.reason


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("publish_rate", -1.0),  # below the range
        ("publish_rate", 5000.0),  # above the range
        ("publish_rate", "fast"),  # wrong type
        ("gate_probability", 1.5),
        ("base_frame", ""),
        ("base_frame", "/base_link"),
        ("output_frame", "has space"),
        ("relations", [1, 2]),
        ("relations", ["ok", ""]),
    ],
)
def test_estimator_refuses_invalid_parameter_value(shared_estimator, name, value):
    ros, proc = shared_estimator
    assert proc.running(), proc.output
    before = ros.get_parameters("estimator", [name], timeout=15.0)[name]
    ok, reason = _set_one(ros, name, value)
    assert not ok, f"{name}={value!r} was accepted"
    assert reason
    assert ros.get_parameters("estimator", [name])[name] == before


def test_estimator_accepts_valid_parameter_values(ros, estimator_process):
    from rclpy.parameter import Parameter

    estimator_process()
    ros.wait_for_service("/estimator/set_parameters", timeout=15.0)
    assert _set_one(ros, "publish_rate", 25.0) == (True, "")
    assert _set_one(ros, "output_frame", "odom")[0]
    assert _set_one(ros, "relations", ["odom:base_link"])[0]
    empty = Parameter("relations", Parameter.Type.STRING_ARRAY, [])
    assert _set_one(ros, "relations", empty)[0]
    got = ros.get_parameters("estimator", ["publish_rate", "output_frame", "relations"])
    assert got == {"publish_rate": 25.0, "output_frame": "odom", "relations": []}


def test_estimator_reads_params_file_overrides(ros, estimator_process):
    estimator_process(params={"publish_rate": 20.0, "relations": ["a:b", "c:d"]})
    got = ros.get_parameters("estimator", ["publish_rate", "relations", "base_frame"], 15.0)
    assert got == {"publish_rate": 20.0, "relations": ["a:b", "c:d"], "base_frame": "base_link"}


@pytest.mark.parametrize(
    ("params", "named"),
    [
        ({"publish_rate": -1.0}, "publish_rate"),
        ({"publish_rate": 10}, "publish_rate"),  # an integer where a double is declared
        ({"base_frame": "/base_link"}, "base_frame"),
    ],
)
def test_estimator_exits_nonzero_on_invalid_params_file(estimator_process, params, named):
    proc = estimator_process(params=params)
    code = proc.wait(timeout=20.0)
    assert code != 0, proc.output
    assert named in proc.stderr
    assert "Traceback" not in proc.output, proc.output

"""The ``estimator`` node: parameters and a clean lifecycle (started as ``ros2 run
orasis_uncertainty estimator --ros-args --params-file config/estimator.yaml``).

Every parameter is declared from :data:`PARAMETERS`, one row per parameter (name, default,
description, unit, range), so the node, ``config/estimator.yaml`` and the README table stay in
step (test/test_packaging.py checks that the YAML holds exactly these names).

Portability (rclpy 7.1 on Jazzy and 9.1 on Kilted): no context-manager init, no Duration
arithmetic, no MessageInfo imports; SIGINT and SIGTERM both end in a clean shutdown with exit
code 0 (rclpy's signal handlers shut the context down, the spin loop returns, and the node is
destroyed before ``rclpy.try_shutdown()``).
"""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import rclpy
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter

NODE_NAME = "estimator"


def _frame_name(value: Any, *, allow_empty: bool = False) -> str | None:
    """Return an error for an unusable tf frame id (REP 105 names, no leading '/')."""
    if not isinstance(value, str):
        return "must be a string"
    if value == "":
        return None if allow_empty else "must not be empty"
    if value.startswith("/"):
        return "must not start with '/' (tf2 frame ids are relative)"
    if any(c.isspace() for c in value):
        return "must not contain whitespace"
    return None


def _relations_value(value: Any) -> tuple[str, ...] | None:
    """Normalize ``relations``: unset / any empty array -> (), a string array -> tuple."""
    if value is None:  # `relations: []` in a params file arrives as an unset value
        return ()
    if isinstance(value, list | tuple) and len(value) == 0:  # [] from Python is a BYTE_ARRAY
        return ()
    if isinstance(value, list | tuple) and all(isinstance(v, str) for v in value):
        return tuple(value)
    return None


def _relations_error(value: Any) -> str | None:
    rel = _relations_value(value)
    if rel is None:
        return "must be a string array"
    if any(r.strip() == "" for r in rel):
        return "entries must be non-empty strings"
    return None


@dataclass(frozen=True)
class ParameterSpec:
    """One declared parameter: the row a README table is generated from.

    ``value_range`` is inclusive (from, to) and becomes a FloatingPointRange (float default) or
    IntegerRange (int default) on the descriptor, which rclpy enforces on every set.
    ``check`` returns an error text for values the range cannot express, or None.
    ``dynamic_typing`` is only for parameters whose empty default has no ROS type (``[]``).
    """

    name: str
    default: Any
    description: str
    unit: str = ""
    value_range: tuple[float, float] | None = None
    check: Callable[[Any], str | None] | None = None
    dynamic_typing: bool = False
    type_name: str = ""

    @property
    def ros_type(self) -> str:
        """Human-readable type for docs (string, double, integer, bool, string_array)."""
        if self.type_name:
            return self.type_name
        if isinstance(self.default, bool):
            return "bool"
        if isinstance(self.default, int):
            return "integer"
        if isinstance(self.default, float):
            return "double"
        if isinstance(self.default, str):
            return "string"
        raise TypeError(f"{self.name}: give type_name for default {self.default!r}")

    def descriptor(self) -> ParameterDescriptor:
        unit = f" [{self.unit}]" if self.unit else ""
        desc = ParameterDescriptor(
            name=self.name,
            description=f"{self.description}{unit}",
            dynamic_typing=self.dynamic_typing,
        )
        if self.dynamic_typing:
            desc.type = ParameterType.PARAMETER_NOT_SET
        if self.value_range is not None:
            lo, hi = self.value_range
            if isinstance(self.default, float):
                desc.floating_point_range = [
                    FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)
                ]
            elif isinstance(self.default, int) and not isinstance(self.default, bool):
                desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
            else:
                raise TypeError(f"{self.name}: a range needs a numeric default")
            desc.additional_constraints = f"{lo} <= {self.name} <= {hi}"
        return desc


PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec(
        "base_frame",
        "base_link",
        "Robot body frame (REP 105) that odometry and observations refer to",
        check=_frame_name,
    ),
    ParameterSpec(
        "odom_frame",
        "odom",
        "Odometry frame (REP 105), parent of base_frame in odometry messages",
        check=_frame_name,
    ),
    ParameterSpec(
        "output_frame",
        "",
        "Frame the estimates are published in; empty means base_frame",
        check=lambda v: _frame_name(v, allow_empty=True),
    ),
    ParameterSpec(
        "publish_rate",
        10.0,
        "Rate at which the estimates are published",
        unit="Hz",
        value_range=(0.1, 1000.0),
    ),
    ParameterSpec(
        "gate_probability",
        0.997,
        "Probability mass of the chi-square gate on the Mahalanobis distance of an observation",
        unit="probability",
        value_range=(0.5, 0.999999),
    ),
    ParameterSpec(
        "map_file",
        "",
        "Path of a saved relation store to load at start; empty starts with an empty store",
        unit="path",
    ),
    ParameterSpec(
        "relations",
        [],
        "Known relations to preload (string array); [] or unset means none",
        check=_relations_error,
        dynamic_typing=True,
        type_name="string_array",
    ),
)

_SPECS = {spec.name: spec for spec in PARAMETERS}


def parameters_markdown(specs: Sequence[ParameterSpec] = PARAMETERS) -> str:
    """The parameter table as Markdown (name, type, default, unit, range, description), for the
    README; a test can compare the README's table with this text."""
    rows = [
        "| parameter | type | default | unit | range | description |",
        "|---|---|---|---|---|---|",
    ]
    for spec in specs:
        rng = f"[{spec.value_range[0]}, {spec.value_range[1]}]" if spec.value_range else ""
        default = f"`{json.dumps(spec.default)}`"
        rows.append(
            f"| `{spec.name}` | {spec.ros_type} | {default} | {spec.unit} | {rng} "
            f"| {spec.description} |"
        )
    return "\n".join(rows) + "\n"


def _check_value(spec: ParameterSpec, value: Any) -> str | None:
    """Errors rclpy does not catch itself (for dynamic typing and the custom checks)."""
    if isinstance(value, float) and not math.isfinite(value):
        return "must be finite"
    if spec.check is not None:
        return spec.check(value)
    return None


class EstimatorNode(Node):
    """Holds the estimator's parameters; topics and services are added on top of this."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        for spec in PARAMETERS:
            self.declare_parameter(spec.name, spec.default, spec.descriptor())
        # Initial values (defaults or params-file overrides) go through the same checks.
        errors = [
            f"{spec.name}: {err}"
            for spec in PARAMETERS
            if (err := _check_value(spec, self.get_parameter(spec.name).value)) is not None
        ]
        if errors:
            raise ValueError("invalid estimator parameters: " + "; ".join(errors))
        self.get_logger().info(
            "estimator ready: " + ", ".join(f"{s.name}={self.param(s.name)!r}" for s in PARAMETERS)
        )

    def param(self, name: str) -> Any:
        """Current value of a declared parameter, normalized (relations -> tuple of str)."""
        value = self.get_parameter(name).value
        if name == "relations":
            return _relations_value(value)
        return value

    @property
    def output_frame(self) -> str:
        """The frame estimates are published in (output_frame, or base_frame when empty)."""
        return self.param("output_frame") or self.param("base_frame")

    def _on_set_parameters(self, params: Sequence[Parameter]) -> SetParametersResult:
        for p in params:
            spec = _SPECS.get(p.name)
            if spec is None:
                continue
            err = _check_value(spec, p.value)
            if err is not None:
                return SetParametersResult(successful=False, reason=f"{p.name}: {err}")
        return SetParametersResult(successful=True)


_STOP_REQUESTED = threading.Event()


def _install_signal_handlers() -> None:
    """SIGINT and SIGTERM both end in a clean shutdown with exit code 0.

    Installed before ``rclpy.init``: rclpy's own C handler (SignalHandlerOptions.ALL) shuts
    the context down, which wakes the executor, and then chains to this Python handler, which
    only makes sure of the shutdown. It neither raises KeyboardInterrupt in the middle of the
    cleanup nor lets SIGTERM kill the process.
    """

    def _handler(signum: int, frame: Any) -> None:
        _STOP_REQUESTED.set()  # also covers a signal that lands before rclpy.init
        rclpy.try_shutdown()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of the ``estimator`` executable. Returns 0 on SIGINT/SIGTERM."""
    _install_signal_handlers()
    rclpy.init(args=list(args) if args is not None else sys.argv)
    node: EstimatorNode | None = None
    executor: SingleThreadedExecutor | None = None
    code = 0
    try:
        if not _STOP_REQUESTED.is_set():
            node = EstimatorNode()
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:
        if not rclpy.ok():
            # A signal shut the context down while the node was being built (rcl then refuses
            # to create its services): that is a requested shutdown, not a failure.
            pass
        elif isinstance(exc, ValueError) or "Parameter" in type(exc).__name__:
            # Bad parameters (ours, or a type/range rclpy refused at declaration): say which.
            print(f"estimator: {type(exc).__name__}: {exc}", file=sys.stderr)
            code = 2
        else:
            raise
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())

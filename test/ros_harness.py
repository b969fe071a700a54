"""Launchless ROS 2 integration-test harness (no ros2cli, no launch).

Every test gets its own ROS domain (an id locked with fcntl.flock under /tmp, so concurrent
test runs on one machine never share a domain), its own rclpy Context, and an executor spinning
in a daemon thread. All waits have deadlines and wait on threading.Event (never a bare sleep);
a timeout raises ``TimeoutError`` saying what was awaited.

Fixtures (test/conftest.py):
- ``ros`` -> :class:`RosTestContext`: probe node, helpers for discovery, messages, services
  and parameters.
- ``ros_process`` -> :class:`ProcessFactory`: start any installed executable of the package
  (``ros_process("simulator", params={...})``) in the test's domain; stopped at teardown.
- ``estimator_process`` -> factory starting ``estimator`` with config/estimator.yaml plus
  overrides: ``proc = estimator_process(params={"publish_rate": 20.0})``.

Works on rclpy 7.1 (Jazzy) and 9.1 (Kilted).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parent.parent
PACKAGE = "orasis_uncertainty"
DEFAULT_PARAMS_FILE = REPO_ROOT / "config" / "estimator.yaml"

# Domain ids: 0-101 is the range that works with Fast DDS' default ports. 60-69 belong to the
# coordinator's ad-hoc runs and are never used; 10-59 (the helpers' ad-hoc runs, which take no
# lock) are used only once 70-101 and 0-9 are taken.
DOMAIN_LOCK_DIR = Path("/tmp/orasis-ros-domains")
DOMAIN_ORDER: tuple[int, ...] = (*range(70, 102), *range(10), *range(10, 60))

DEFAULT_TIMEOUT = 10.0
#: Fast DDS's default participant lease duration (20 s) plus a margin: the longest a
#: participant that exited without its removal announcement arriving stays in the graph.
PARTICIPANT_GONE_S = 30.0
#: [s] the longest the harness waits, at close, for the callbacks still running to end.
SHUTDOWN_WAIT_S = 60.0
#: Re-send an idempotent service request (parameter get / set / describe) after this long
#: without a reply [s] (see RosTestContext.call_service).
PARAMETER_RESEND_S = 2.0
POLL_INTERVAL = 0.02


# --------------------------------------------------------------------------------------------
# waiting
# --------------------------------------------------------------------------------------------


def wait_until(
    predicate: Callable[[], Any],
    timeout: float = DEFAULT_TIMEOUT,
    what: str = "condition",
    interval: float = POLL_INTERVAL,
    wake: threading.Event | None = None,
) -> Any:
    """Poll ``predicate`` until it returns a truthy value and return that value.

    Between polls it waits on ``wake`` (an Event a callback may set to cut the wait short),
    at most ``interval`` s. Raises TimeoutError after ``timeout`` s naming ``what``.
    """
    event = wake if wake is not None else threading.Event()
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError(f"timed out after {timeout:.1f} s waiting for {what}")
        event.wait(min(interval, remaining))
        if wake is not None:
            wake.clear()


# --------------------------------------------------------------------------------------------
# domain ids
# --------------------------------------------------------------------------------------------


class DomainLease:
    """A ROS domain id held (flock) until :meth:`release`; a context manager."""

    def __init__(self, domain_id: int, fd: int) -> None:
        self.domain_id = domain_id
        self._fd: int | None = fd

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> DomainLease:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __repr__(self) -> str:
        return f"DomainLease({self.domain_id})"


def allocate_domain_id(order: Iterable[int] = DOMAIN_ORDER) -> DomainLease:
    """Lock and return the first free domain id of ``order`` (shared with scripts/env.sh)."""
    DOMAIN_LOCK_DIR.mkdir(parents=True, exist_ok=True)
    with contextlib.suppress(OSError):  # another user's directory: it is usable as it is
        DOMAIN_LOCK_DIR.chmod(0o1777)
    for domain_id in order:
        if not 0 <= domain_id <= 101 or 60 <= domain_id <= 69:
            raise ValueError(f"domain id {domain_id} is outside 0-101 or in 60-69")
        fd = os.open(DOMAIN_LOCK_DIR / f"{domain_id}.lock", os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            continue
        return DomainLease(domain_id, fd)
    raise RuntimeError("no free ROS domain id (all of 0-59 and 70-101 are locked)")


def ros_environment(domain_id: int, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment for a ROS process of this project in ``domain_id``."""
    env = dict(os.environ if base is None else base)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    env["PYTHONUNBUFFERED"] = "1"
    env["RCUTILS_COLORIZED_OUTPUT"] = "0"
    env["RCUTILS_LOGGING_BUFFERED_STREAM"] = "0"
    return env


# --------------------------------------------------------------------------------------------
# in-process ROS: context, executor thread, helpers
# --------------------------------------------------------------------------------------------


class MessageCollector:
    """Subscription that stores every message; thread-safe waits with deadlines. With
    ``with_info`` it also keeps each message's publication sequence number (rclpy's
    MessageInfo: the writer numbers its publications 1, 2, ...), see :meth:`numbered_from`."""

    def __init__(
        self, node: Any, msg_type: type, topic: str, qos: Any = 10, with_info: bool = False
    ) -> None:
        self.topic = topic
        self._lock = threading.Lock()
        self._messages: list[Any] = []
        self._numbers: list[int | None] = []
        self._arrived = threading.Event()
        callback = self._on_message_info if with_info else self._on_message
        self.subscription = node.create_subscription(msg_type, topic, callback, qos)

    def _on_message(self, msg: Any) -> None:
        with self._lock:
            self._messages.append(msg)
        self._arrived.set()

    def _on_message_info(self, msg: Any, info: Any) -> None:
        with self._lock:
            self._messages.append(msg)
            self._numbers.append(info.get("publication_sequence_number"))
        self._arrived.set()

    def numbered_from(self, index: int) -> list[tuple[Any, int | None]]:
        """(message, publication sequence number) of the messages received as number
        ``index`` and later (None where the middleware gives no number); ``with_info`` only."""
        with self._lock:
            return list(zip(self._messages[index:], self._numbers[index:], strict=True))

    @property
    def messages(self) -> list[Any]:
        """A copy of the messages received so far, oldest first."""
        with self._lock:
            return list(self._messages)

    def __len__(self) -> int:
        with self._lock:
            return len(self._messages)

    def clear(self) -> None:
        with self._lock:
            self._messages.clear()

    def wait_for_count(self, count: int, timeout: float = DEFAULT_TIMEOUT) -> list[Any]:
        """Block until ``count`` messages arrived; return the first ``count``."""
        wait_until(
            lambda: len(self) >= count,
            timeout,
            f"{count} message(s) on {self.topic} (got {len(self)})",
            wake=self._arrived,
        )
        return self.messages[:count]

    def wait_for(
        self, predicate: Callable[[Any], bool], timeout: float = DEFAULT_TIMEOUT, what: str = ""
    ) -> Any:
        """Block until a received message satisfies ``predicate``; return the first such."""

        def match() -> Any:
            for msg in self.messages:
                if predicate(msg):
                    return (msg,)
            return None

        found = wait_until(
            match, timeout, what or f"a matching message on {self.topic}", wake=self._arrived
        )
        return found[0]


def spin_until(executor: Any, stopping: threading.Event) -> BaseException | None:
    """Spin ``executor`` in short slices until ``stopping`` is set (or the context shuts
    down); return the error that ended the loop, None if none did. Set ``stopping`` and join
    the spinning thread before the executor shuts down: a slice still running after shutdown
    would use the executor's destroyed guard conditions."""
    from rclpy.executors import ExternalShutdownException

    try:
        while not stopping.is_set():
            executor.spin_once(timeout_sec=0.05)
    except ExternalShutdownException:
        pass
    except BaseException as exc:
        return exc
    return None


class RosTestContext:
    """One test's ROS world: domain, Context, probe node, executor in a daemon thread.

    Create with :meth:`start` (the ``ros`` fixture does it) and end with :meth:`close`.
    """

    def __init__(self, domain: DomainLease, node_name: str = "orasis_test_probe") -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import MultiThreadedExecutor

        self.domain = domain
        self.domain_id = domain.domain_id
        self.env = ros_environment(self.domain_id)
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        self.context = Context()
        rclpy.init(context=self.context, domain_id=self.domain_id)
        self._nodes: list[Any] = []
        # Two threads so a service callback in a test's own node cannot starve the probe.
        self.executor = MultiThreadedExecutor(num_threads=2, context=self.context)
        self.node = self.create_node(f"{node_name}_{os.getpid()}")
        self._thread = threading.Thread(
            target=self._spin, name=f"ros-executor-{self.domain_id}", daemon=True
        )
        self._spin_error: BaseException | None = None
        self._stopping = threading.Event()
        self._thread.start()

    @classmethod
    def start(cls, node_name: str = "orasis_test_probe") -> RosTestContext:
        lease = allocate_domain_id()
        try:
            return cls(lease, node_name)
        except BaseException:
            lease.release()
            raise

    def _spin(self) -> None:
        self._spin_error = spin_until(self.executor, self._stopping)  # surfaced by close()

    def close(self) -> None:
        """Stop the executor and its thread, destroy nodes, shut the context down, release the
        domain."""
        import rclpy

        try:
            # The spin loop ends before the executor shuts down: a slice still running after
            # shutdown had destroyed the executor's guard conditions used them (InvalidHandle
            # in the spin thread), and a fleet node's flush or save, which waits for its
            # worker, can keep a slice running for seconds on a loaded machine.
            self._stopping.set()
            self._thread.join(timeout=SHUTDOWN_WAIT_S)
            self.executor.shutdown(timeout_sec=SHUTDOWN_WAIT_S)
            for node in reversed(self._nodes):
                node.destroy_node()
            self._nodes.clear()
            rclpy.try_shutdown(context=self.context)
            self._thread.join(timeout=5.0)
        finally:
            self.domain.release()
        if self._spin_error is not None:
            raise RuntimeError("the executor thread failed") from self._spin_error

    # --- nodes ------------------------------------------------------------------------------

    def create_node(self, name: str, **kwargs: Any) -> Any:
        """A new rclpy Node in this context, spun by the executor thread."""
        from rclpy.node import Node

        node = Node(name, context=self.context, **kwargs)
        return self.add_node(node)

    def add_node(self, node: Any) -> Any:
        """Spin a node created by the test (with ``context=ros.context``); destroyed at close."""
        self._nodes.append(node)
        self.executor.add_node(node)
        return node

    # --- graph ------------------------------------------------------------------------------

    def node_names(self) -> set[str]:
        """Fully qualified names of the nodes visible on the graph ('/estimator')."""
        out = set()
        for name, ns in self.node.get_node_names_and_namespaces():
            out.add(f"{ns.rstrip('/')}/{name}")
        return out

    def wait_for_node(self, name: str, timeout: float = DEFAULT_TIMEOUT) -> None:
        """Wait until the node ``name`` ('estimator' or '/ns/estimator') is discovered."""
        fq = name if name.startswith("/") else f"/{name}"
        wait_until(lambda: fq in self.node_names(), timeout, f"node {fq} on the graph")

    def wait_for_node_gone(self, name: str, timeout: float = PARTICIPANT_GONE_S) -> None:
        """Wait until ``name`` has left the graph. A participant that exits announces it, but
        that announcement is best effort: when it is lost (a loaded machine), the others drop
        the participant only when its lease runs out, hence the default deadline."""
        fq = name if name.startswith("/") else f"/{name}"
        wait_until(lambda: fq not in self.node_names(), timeout, f"node {fq} leaving the graph")

    def wait_for_subscribers(
        self, publisher: Any, count: int = 1, timeout: float = DEFAULT_TIMEOUT
    ) -> None:
        """Wait until ``publisher`` has matched at least ``count`` subscriptions."""
        wait_until(
            lambda: publisher.get_subscription_count() >= count,
            timeout,
            f"{count} subscriber(s) on {publisher.topic_name}",
        )

    def wait_for_publishers(
        self, topic: str, count: int = 1, timeout: float = DEFAULT_TIMEOUT
    ) -> None:
        """Wait until ``count`` publishers of ``topic`` are on the graph."""
        wait_until(
            lambda: self.node.count_publishers(topic) >= count,
            timeout,
            f"{count} publisher(s) on {topic}",
        )

    def wait_for_topic_subscribers(
        self, topic: str, count: int = 1, timeout: float = DEFAULT_TIMEOUT
    ) -> None:
        """Wait until ``count`` subscriptions of ``topic`` are on the graph (no publisher)."""
        wait_until(
            lambda: self.node.count_subscribers(topic) >= count,
            timeout,
            f"{count} subscription(s) on {topic}",
        )

    def wait_for_service(self, name: str, timeout: float = DEFAULT_TIMEOUT) -> None:
        """Wait until a server of service ``name`` is on the graph."""
        fq = name if name.startswith("/") else f"/{name}"
        wait_until(
            lambda: any(s == fq for s, _ in self.node.get_service_names_and_types()),
            timeout,
            f"service {fq}",
        )

    # --- topics -----------------------------------------------------------------------------

    def publisher(self, msg_type: type, topic: str, qos: Any = 10) -> Any:
        return self.node.create_publisher(msg_type, topic, qos)

    def collector(
        self, msg_type: type, topic: str, qos: Any = 10, with_info: bool = False
    ) -> MessageCollector:
        """Start collecting ``topic``; see :class:`MessageCollector`."""
        return MessageCollector(self.node, msg_type, topic, qos, with_info)

    def collect(
        self,
        msg_type: type,
        topic: str,
        count: int,
        timeout: float = DEFAULT_TIMEOUT,
        qos: Any = 10,
    ) -> list[Any]:
        """Subscribe, wait for ``count`` messages and return them (subscription removed)."""
        col = self.collector(msg_type, topic, qos)
        try:
            return col.wait_for_count(count, timeout)
        finally:
            self.node.destroy_subscription(col.subscription)

    def publish_until(
        self,
        publisher: Any,
        msg: Any | Callable[[], Any],
        until: Callable[[], Any] | threading.Event,
        timeout: float = DEFAULT_TIMEOUT,
        period: float = 0.05,
        what: str = "",
    ) -> Any:
        """Publish ``msg`` (or ``msg()``, for fresh stamps) every ``period`` s until ``until``
        (a predicate or an Event) holds; returns the predicate's value (True for an Event).

        The pattern for late-joining subscriptions: no sleep, no guess of discovery time.
        """
        done = until.is_set if isinstance(until, threading.Event) else until
        deadline = time.monotonic() + timeout
        ticker = threading.Event()
        while True:
            publisher.publish(msg() if callable(msg) else msg)
            value = done()
            if value:
                return value
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(
                    f"timed out after {timeout:.1f} s publishing on {publisher.topic_name} "
                    f"until {what or 'the condition held'}"
                )
            if isinstance(until, threading.Event):
                until.wait(min(period, remaining))
            else:
                ticker.wait(min(period, remaining))

    # --- services ---------------------------------------------------------------------------

    def call_service(
        self,
        srv_type: type,
        name: str,
        request: Any = None,
        timeout: float = DEFAULT_TIMEOUT,
        resend_after: float | None = None,
    ) -> Any:
        """Call service ``name`` and return its response (waits for the server first).

        ``resend_after`` [s], for idempotent services only (parameter queries and sets):
        re-send the request when no reply came in that time. The server can be "ready" (its
        request reader matched ours) before its reply writer has matched our reply reader, and
        DDS then drops the first reply (seen once under load in CI); a repeated request gets
        through. Non-idempotent services (``call_trigger``) are sent once.
        """
        client = self.node.create_client(srv_type, name)
        futures = []
        try:
            wait_until(client.service_is_ready, timeout, f"service {name} to be ready")
            req = srv_type.Request() if request is None else request
            done = threading.Event()
            deadline = time.monotonic() + timeout
            while True:
                future = client.call_async(req)
                future.add_done_callback(lambda _f: done.set())
                futures.append(future)
                left = deadline - time.monotonic()
                wait = left if resend_after is None else min(left, resend_after)
                if done.wait(max(wait, 0.0)):
                    return next(f for f in futures if f.done()).result()
                if time.monotonic() >= deadline:
                    raise TimeoutError(f"timed out after {timeout:.1f} s waiting for {name} reply")
        finally:
            for future in futures:
                if not future.done():
                    future.cancel()
            self.node.destroy_client(client)

    def call_trigger(self, name: str, timeout: float = DEFAULT_TIMEOUT) -> Any:
        """Call a std_srvs/Trigger service; returns the response (success, message)."""
        from std_srvs.srv import Trigger

        return self.call_service(Trigger, name, timeout=timeout)

    # --- parameters (rcl_interfaces services of a remote node) ------------------------------

    def set_parameters(
        self, node_name: str, values: Mapping[str, Any], timeout: float = DEFAULT_TIMEOUT
    ) -> list[Any]:
        """Set parameters of node ``node_name`` through its SetParameters service.

        Values are typed from Python (float -> double, list[str] -> string array); pass an
        ``rclpy.parameter.Parameter`` for an explicit type (e.g. an empty string array).
        Returns the list of rcl_interfaces/SetParametersResult (``.successful``, ``.reason``).
        """
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        req = SetParameters.Request()
        for name, value in values.items():
            param = value if isinstance(value, Parameter) else Parameter(name, value=value)
            req.parameters.append(param.to_parameter_msg())
        fq = node_name if node_name.startswith("/") else f"/{node_name}"
        return list(
            self.call_service(
                SetParameters, f"{fq}/set_parameters", req, timeout, PARAMETER_RESEND_S
            ).results
        )

    def get_parameters(
        self, node_name: str, names: Sequence[str], timeout: float = DEFAULT_TIMEOUT
    ) -> dict[str, Any]:
        """Values of parameters ``names`` of node ``node_name`` (None when not set)."""
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        req = GetParameters.Request(names=list(names))
        fq = node_name if node_name.startswith("/") else f"/{node_name}"
        res = self.call_service(
            GetParameters, f"{fq}/get_parameters", req, timeout, PARAMETER_RESEND_S
        )
        return {n: parameter_value_to_python(v) for n, v in zip(names, res.values, strict=True)}


# --------------------------------------------------------------------------------------------
# subprocesses: the installed executables
# --------------------------------------------------------------------------------------------


def find_executable(name: str) -> Path:
    """Path of the installed executable ``name`` of this package.

    Looks next to the running interpreter (the venv's bin/, where ``pip install -e .`` puts
    console scripts), then on PATH, then in <prefix>/lib/orasis_uncertainty/ for every prefix
    of AMENT_PREFIX_PATH (the colcon / ``ros2 run`` layout).
    """
    candidates = [Path(sys.executable).parent / name]
    on_path = shutil.which(name)
    if on_path:
        candidates.append(Path(on_path))
    for prefix in filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)):
        candidates.append(Path(prefix) / "lib" / PACKAGE / name)
    for cand in candidates:
        if cand.is_file() and os.access(cand, os.X_OK):
            return cand
    raise FileNotFoundError(
        f"executable {name!r} not found (looked in {', '.join(map(str, candidates))}); "
        "run `pip install -e .` (scripts/env.sh does) or build with colcon"
    )


def write_params_file(path: Path, params: Mapping[str, Any], node_name: str = "/**") -> Path:
    """Write a ROS params YAML for ``node_name`` (default: every node). Floats keep a '.0'."""

    def fmt(value: Any) -> str:
        if isinstance(value, bool):
            return "true" if value else "false"
        if isinstance(value, float):
            return repr(value)  # 9.0 stays 9.0, so ROS reads a double
        if isinstance(value, int):
            return str(value)
        if isinstance(value, str):
            escaped = value.replace("\\", "\\\\").replace('"', '\\"')
            return f'"{escaped}"'
        if isinstance(value, list | tuple):
            return "[" + ", ".join(fmt(v) for v in value) + "]"
        raise TypeError(f"cannot write parameter value {value!r}")

    lines = [f"{node_name}:", "  ros__parameters:"]
    lines += [f"    {key}: {fmt(value)}" for key, value in params.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


class _OutputPump:
    """Reads a pipe in a thread; keeps the text and wakes waiters on each line."""

    def __init__(self, stream: Any) -> None:
        self._lock = threading.Lock()
        self._chunks: list[str] = []
        self.changed = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(stream,), daemon=True)
        self._thread.start()

    def _run(self, stream: Any) -> None:
        for line in iter(stream.readline, ""):
            with self._lock:
                self._chunks.append(line)
            self.changed.set()
        stream.close()
        self.changed.set()

    def text(self) -> str:
        with self._lock:
            return "".join(self._chunks)

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)


class NodeProcess:
    """A package executable running as a subprocess, with its output collected."""

    def __init__(self, argv: Sequence[str], env: Mapping[str, str], cwd: Path) -> None:
        self.argv = list(argv)
        self.popen = subprocess.Popen(
            self.argv,
            env=dict(env),
            cwd=cwd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            errors="replace",
            start_new_session=True,  # a Ctrl-C of the test run does not hit it twice
        )
        self.pid = self.popen.pid
        self._out = _OutputPump(self.popen.stdout)
        self._err = _OutputPump(self.popen.stderr)
        self.returncode: int | None = None
        self.stop_seconds: float | None = None

    @property
    def stdout(self) -> str:
        return self._out.text()

    @property
    def stderr(self) -> str:
        return self._err.text()

    @property
    def output(self) -> str:
        """stdout then stderr (ROS logging goes to stderr)."""
        return self.stdout + self.stderr

    def running(self) -> bool:
        return self.popen.poll() is None

    def wait_for_output(self, text: str, timeout: float = DEFAULT_TIMEOUT) -> None:
        """Wait until ``text`` appears in stdout or stderr; fails early if the process exits."""

        def seen() -> bool:
            if text in self.output:
                return True
            if not self.running():
                raise RuntimeError(
                    f"{self.argv[0]} exited ({self.popen.returncode}) before printing "
                    f"{text!r}:\n{self.output}"
                )
            return False

        wait_until(seen, timeout, f"{text!r} in the output of {self.argv[0]}", interval=0.05)

    def wait(self, timeout: float = DEFAULT_TIMEOUT) -> int:
        """Wait for the process to exit by itself; returns its exit code."""
        try:
            self.returncode = self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise TimeoutError(
                f"{self.argv[0]} still running after {timeout:.1f} s:\n{self.output}"
            ) from None
        self._out.join(2.0)
        self._err.join(2.0)
        return self.returncode

    def stop(self, sig: int = signal.SIGINT, timeout: float = 5.0) -> int:
        """Send ``sig`` and wait up to ``timeout`` s; returns the exit code.

        If it does not exit in time it is killed and TimeoutError is raised (with the output).
        ``stop_seconds`` records how long the exit took.
        """
        if self.running():
            start = time.monotonic()
            self.popen.send_signal(sig)
            try:
                self.returncode = self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.kill()
                raise TimeoutError(
                    f"{self.argv[0]} did not exit within {timeout:.1f} s of "
                    f"{signal.Signals(sig).name}:\n{self.output}"
                ) from None
            self.stop_seconds = time.monotonic() - start
        else:
            self.returncode = self.popen.returncode
        self._out.join(2.0)
        self._err.join(2.0)
        return self.returncode

    def kill(self) -> None:
        if self.running():
            self.popen.kill()
            self.popen.wait(timeout=5.0)
        self.returncode = self.popen.returncode


class ProcessFactory:
    """Starts package executables in a test's domain; stops leftovers at :meth:`close`."""

    def __init__(self, domain_id: int, tmp_path: Path) -> None:
        self.domain_id = domain_id
        self.tmp_path = tmp_path
        self.processes: list[NodeProcess] = []

    def __call__(
        self,
        executable: str,
        *args: str,
        params: Mapping[str, Any] | None = None,
        params_file: Path | str | None = None,
        node_name: str | None = None,
        ros_args: Sequence[str] = (),
        env: Mapping[str, str] | None = None,
        ros: bool = True,
    ) -> NodeProcess:
        """Start ``executable`` (found by :func:`find_executable`).

        ``args`` go before ``--ros-args``. With ``ros=True`` (default) the ROS arguments are
        added: ``--params-file`` (``params_file``, then a file written from ``params``, which
        overrides it), ``-r __node:=node_name`` and ``ros_args``. ``env`` entries are added to
        the ROS environment of the test's domain.
        """
        argv = [str(find_executable(executable)), *args]
        if ros:
            ra: list[str] = []
            if params_file is not None:
                ra += ["--params-file", str(params_file)]
            if params:
                n = len(self.processes)
                path = write_params_file(self.tmp_path / f"{executable}_params_{n}.yaml", params)
                ra += ["--params-file", str(path)]
            if node_name:
                ra += ["-r", f"__node:={node_name}"]
            ra += list(ros_args)
            if ra:
                argv += ["--ros-args", *ra]
        full_env = ros_environment(self.domain_id)
        full_env["ROS_LOG_DIR"] = str(self.tmp_path / "ros_log")
        if env:
            full_env.update(env)
        proc = NodeProcess(argv, full_env, cwd=self.tmp_path)
        self.processes.append(proc)
        return proc

    def close(self) -> None:
        """SIGINT every process still running, then kill what does not exit in 5 s."""
        for proc in self.processes:
            if proc.running():
                with contextlib.suppress(TimeoutError):  # stop() killed it already
                    proc.stop(signal.SIGINT, timeout=5.0)

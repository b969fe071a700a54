"""``orasis-demo``: the simulator's scene into the estimator node over ROS, judged by the truth.

Starts the installed ``estimator`` executable in a ROS domain of its own (``--domain-id``,
default $ROS_DOMAIN_ID or 47; discovery LOCALHOST) and feeds it the scene of the
``simulator`` node (the same seeded simulation: a robot driving among beacons, odometry and
range-bearing observations) in simulated time and in lock step, so a given ``--seed`` gives
the same inputs, and the same table, on every run (:mod:`orasis_uncertainty.apps.demo_runner`).
It listens to the estimator's ``beacons`` (asked for in the odometry frame) and ``relations``
(``odom:base_link``, the estimated robot pose). At the end it prints one row per beacon (error
against the truth, the 3-sigma bound of the estimate, its NEES), the mean NEES with the
verdict of the test that fits one run (:mod:`orasis_uncertainty.apps.demo_report`) and what
the verdict means, and writes ``demo.png`` and ``demo.json`` into ``--output``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from orasis_uncertainty.apps.cli import HelpFormatter, description
from orasis_uncertainty.apps.demo_report import DemoResult, format_table
from orasis_uncertainty.blas import bound_blas_threads

__all__ = ["DEFAULT_OUTPUT", "DemoResult", "format_table", "main"]


#: The demo's output folder unless --output names one (in the current directory; the
#: repository's .gitignore covers it).
DEFAULT_OUTPUT = Path("orasis_demo")


def main(argv: list[str] | None = None) -> int:
    bound_blas_threads()
    parser = argparse.ArgumentParser(
        prog="orasis-demo", description=description(__doc__), formatter_class=HelpFormatter
    )
    parser.add_argument("--duration", type=float, default=60.0, help="simulated seconds")
    parser.add_argument(
        "--time-scale", type=float, default=4.0, help="at most this many times real time"
    )
    parser.add_argument("--seed", type=int, default=1, help="seed of the scene and its noise")
    parser.add_argument("--beacons", type=int, default=6, help="beacons in the scene")
    parser.add_argument(
        "--full-pose-fraction",
        type=float,
        default=0.34,
        help="share of the beacons whose orientation is measured too",
    )
    parser.add_argument(
        "--domain-id",
        type=int,
        default=None,
        help="ROS domain of the demo's nodes (default: $ROS_DOMAIN_ID, else 47)",
    )
    parser.add_argument(
        "--output",
        type=Path,
        default=DEFAULT_OUTPUT,
        metavar="DIR",
        help="folder for demo.png and demo.json (created)",
    )
    parser.add_argument(
        "--figure", type=Path, default=None, help="the PNG's path (default: DIR/demo.png)"
    )
    parser.add_argument("--no-figure", action="store_true", help="write no PNG")
    parser.add_argument(
        "--json", type=Path, default=None, help="the JSON's path (default: DIR/demo.json)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    args = parser.parse_args(argv)
    if args.figure is None:
        args.figure = args.output / "demo.png"
    if args.json is None:
        args.json = args.output / "demo.json"
    if args.duration <= 0 or args.time_scale <= 0:
        print("orasis-demo: --duration and --time-scale must be > 0", file=sys.stderr)
        return 2
    from orasis_uncertainty.apps.demo_runner import run_demo

    def on_term(signum, frame):  # SIGTERM ends the demo like Ctrl-C: children stopped too
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)

    try:
        result = run_demo(
            duration=args.duration,
            time_scale=args.time_scale,
            seed=args.seed,
            num_beacons=args.beacons,
            full_pose_fraction=args.full_pose_fraction,
            domain_id=args.domain_id,
            figure=None if args.no_figure else args.figure,
            progress=not args.quiet,
        )
    except (RuntimeError, ValueError, OSError) as exc:
        print(f"orasis-demo: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    if result.interrupted:
        print("orasis-demo: interrupted; the estimates so far:", file=sys.stderr)
    print(format_table(result))
    if not args.no_figure and args.figure.exists():
        print(f"figure: {args.figure}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps({"beacons": result.rows, "summary": result.summary}, indent=2) + "\n"
        )
    if result.interrupted:
        return 130
    return 0 if result.rows else 1


if __name__ == "__main__":
    sys.exit(main())

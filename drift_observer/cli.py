"""``drift-observer``: one console script, one sub-command per module.

Each command module defines ``add_arguments(parser)`` and ``run(args) -> int``; only the
module of the command asked for is imported, so ROS-free commands never load rclpy. A
:class:`~drift_observer.errors.DriftObserverError` (or ``ValueError``/``OSError`` from input
checks) is reported as one line on stderr with a non-zero exit.

Every command accepts ``--log-level LEVEL`` (:data:`LOG_LEVELS`, rcl's severities, any
case): the ROS commands (``node``, ``play``, ``record``) pass it to rcl as
``--ros-args --log-level LEVEL``; every command sets Python's logging to it.

Ctrl-C (SIGINT) at any moment ends a command with exit 130 and no traceback: importing the
command module (numpy, scipy, rclpy take a while) and parsing the arguments happen inside
the same handler as the command itself, and this module imports only the standard library
and :mod:`drift_observer.errors` before it.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from .errors import DriftObserverError

if TYPE_CHECKING:
    import argparse

PROG = "drift-observer"
#: The levels of ``--log-level``, as rcl names them (``--ros-args --log-level``).
LOG_LEVELS = ("debug", "info", "warn", "error", "fatal")

#: command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "node": ("drift_observer.ros.node", "run the live ROS 2 node (accepts --ros-args ...)"),
    "synth": ("drift_observer.tools.synth_cli", "write a synthetic bench bag with ground truth"),
    "replay": ("drift_observer.tools.replay", "run the observer over a bag, write the outputs"),
    "play": ("drift_observer.ros.play", "publish a bag into the ROS graph (optionally /clock)"),
    "record": ("drift_observer.ros.record", "record live topics into a rosbag2 MCAP bag"),
    "identify": ("drift_observer.tools.identify", "fit the sensor's a and tau from a step test"),
    "tune": ("drift_observer.tools.tune", "choose noise_ratio from data"),
    "plot": ("drift_observer.tools.plot", "plot a replayed bag (the paper's Figs. 7/8)"),
    "param": ("drift_observer.ros.param_client", "get/set a parameter of a running node"),
    "demo": ("drift_observer.demo", "the end-to-end demo on a built-in synthetic bench"),
    "convert": ("drift_observer.tools.convert", "an MDF4/MDF3 or CSV bench recording as a bag"),
    "export": ("drift_observer.tools.export", "a bag's Float64 topics as MDF4 channels or CSV"),
    "fleet": ("drift_observer.tools.fleet", "replay many recordings on Dask into one summary"),
}


def _usage() -> str:
    lines = [f"usage: {PROG} COMMAND [ARGS ...] | --help | --version", "", "commands:"]
    width = max(len(c) for c in COMMANDS)
    lines += [f"  {c:<{width}}  {h}" for c, (_, h) in COMMANDS.items()]
    lines += ["", f"'{PROG} COMMAND --help' describes each command."]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``drift-observer`` console script."""
    try:
        code = _main(list(sys.argv[1:] if argv is None else argv))
        sys.stdout.flush()  # a closed pipe shows here, not at interpreter exit
        return code
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # stdout closed early (`... | head`): stop quietly
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, as a shell reports it


def build_parser(command: str) -> tuple[Any, argparse.ArgumentParser]:
    """The module of ``command`` and its argument parser (the module is imported here)."""
    import argparse
    import importlib

    module = importlib.import_module(COMMANDS[command][0])
    # No prefix matching: "--model" is the model channel, never "--model-topic", and
    # "--sensor" is no "ambiguous option" (issue 16).
    parser = argparse.ArgumentParser(
        prog=f"{PROG} {command}", description=COMMANDS[command][1], allow_abbrev=False
    )
    module.add_arguments(parser)
    parser.add_argument("--log-level", type=str.lower, choices=LOG_LEVELS, metavar="LEVEL",
                        help=f"log level: {', '.join(LOG_LEVELS)} (any case; the ROS "
                        "commands pass it to rcl)")
    return module, parser


def parse_arguments(command: str, rest: list[str]) -> tuple[Any, argparse.Namespace]:
    """The module of ``command`` and its parsed arguments (``--log-level`` applied to
    Python's logging); a ROS command (``PASS_THROUGH``) keeps what it does not know and
    everything from ``--ros-args`` on (rcl's own ``--log-level``, too) in ``ros_args``."""
    module, parser = build_parser(command)
    if not getattr(module, "PASS_THROUGH", False):
        ns = parser.parse_args(rest)
    else:
        end = rest.index("--ros-args") if "--ros-args" in rest else len(rest)
        ns, extra = parser.parse_known_args(rest[:end])
        ns.ros_args = [*extra, *rest[end:]]
        if ns.log_level is not None:
            ns.ros_args += ["--ros-args", "--log-level", ns.log_level]
    if ns.log_level is not None:
        import logging

        level = {"warn": "WARNING", "fatal": "CRITICAL"}.get(ns.log_level, ns.log_level.upper())
        logging.basicConfig()
        logging.getLogger().setLevel(level)
    return module, ns


def _main(args: list[str]) -> int:
    if not args or args[0] in ("-h", "--help"):
        print(_usage())
        return 0 if args else 2
    if args[0] == "--version":
        from . import __version__

        print(f"{PROG} {__version__}")
        return 0
    command, rest = args[0], args[1:]
    if command not in COMMANDS:
        print(f"{PROG}: error: unknown command '{command}'\n\n{_usage()}", file=sys.stderr)
        return 2
    module, ns = parse_arguments(command, rest)
    try:
        return int(module.run(ns) or 0)
    except DriftObserverError as exc:
        print(f"{PROG} {command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except BrokenPipeError:
        raise
    except (ValueError, OSError) as exc:
        print(f"{PROG} {command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())

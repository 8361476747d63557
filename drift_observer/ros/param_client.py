# rclpy is only partly annotated; its untyped calls are fine here.
# mypy: disallow-untyped-calls=False
"""``drift-observer param get|set``: read or change a running node's parameters.

A small client over the standard rcl_interfaces parameter services (what ``ros2 param``
uses), for machines without ros2cli::

    drift-observer param get a
    drift-observer param set a 0.85
    drift-observer param set a 0.8 tau 0.6        # several at once: set atomically
    drift-observer param get tau --node /bench1/drift_observer

VALUE is parsed like ``ros2 param set`` does (a YAML scalar or flow list: ``2`` is an
integer, ``2.0`` a double, ``true`` a bool, anything else a string). For a double parameter
an integer or an unquoted number YAML reads as a string (``1e-3``) is sent as a double, and
an integer list for a double array as doubles; a quoted string (``"'0.5'"``) stays a string,
which a double parameter rejects naming the type. Exit status: 0 on success, 1 if the node
rejected the change (the reason is printed), 2 for a bad argument (a malformed node name, a
timeout that is not in (0, 3600] s), 3 if the node or its parameter services were not found
in time.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
from typing import Any

from ..errors import CliError, FileFormatError, InputError
from ..io.safe_read import parse_yaml

__all__ = [
    "EXIT_NOT_FOUND",
    "EXIT_REJECTED",
    "add_arguments",
    "format_value",
    "node_name",
    "parse_value",
    "run",
]

EXIT_REJECTED = 1
EXIT_NOT_FOUND = 3
#: Longest --timeout (s): waiting longer for a node's services is a mistake, not patience.
MAX_TIMEOUT_S = 3600.0

# rcl_interfaces/msg/ParameterType constants (kept here so parsing needs no ROS import).
NOT_SET, BOOL, INTEGER, DOUBLE, STRING = 0, 1, 2, 3, 4
BYTE_ARRAY, BOOL_ARRAY, INTEGER_ARRAY, DOUBLE_ARRAY, STRING_ARRAY = 5, 6, 7, 8, 9
TYPE_NAMES = {
    NOT_SET: "not set", BOOL: "bool", INTEGER: "integer", DOUBLE: "double", STRING: "string",
    BYTE_ARRAY: "byte array", BOOL_ARRAY: "bool array", INTEGER_ARRAY: "integer array",
    DOUBLE_ARRAY: "double array", STRING_ARRAY: "string array",
}


def parse_value(text: str) -> tuple[int, Any]:
    """``(parameter type, value)`` for a command-line VALUE, the way ``ros2 param set`` does."""
    where = "VALUE"
    try:  # the package's capped YAML parser: an alias bomb or 400 digits is one line
        v = parse_yaml(text, where)
    except FileFormatError as exc:
        if str(exc).startswith(f"{where}: not valid YAML"):
            return STRING, text  # as ros2 param set: what is not YAML is a string
        raise InputError(str(exc)) from None
    if isinstance(v, bool):
        return BOOL, v
    if isinstance(v, int):
        return INTEGER, v
    if isinstance(v, float):
        return DOUBLE, v
    if isinstance(v, str):
        return STRING, v
    if isinstance(v, list) and v:
        for kind, ptype in ((bool, BOOL_ARRAY), (int, INTEGER_ARRAY), (float, DOUBLE_ARRAY),
                            (str, STRING_ARRAY)):
            if all(isinstance(x, kind) and not (kind is int and isinstance(x, bool))
                   for x in v):
                return ptype, v
        if all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            return DOUBLE_ARRAY, [float(x) for x in v]
    return STRING, text


def format_value(ptype: int, value: Any) -> str:
    """Human-readable value (strings quoted, so an empty string is visible)."""
    if ptype == STRING:
        return repr(value)
    if ptype == DOUBLE and isinstance(value, float) and math.isfinite(value):
        return repr(value)
    if ptype == BOOL:
        return "true" if value else "false"
    return str(value)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``param get NAME`` / ``param set NAME VALUE [NAME VALUE ...]``."""
    parser.add_argument("action", choices=("get", "set"), help="read or change parameters")
    parser.add_argument("name", help="parameter name")
    parser.add_argument(
        "values", nargs="*", metavar="VALUE",
        help="new value (set); more NAME VALUE pairs are set atomically, all or none",
    )
    parser.add_argument("--node", default="/drift_observer",
                        help="fully qualified node name (default: /drift_observer)")
    parser.add_argument("--timeout", type=float, default=5.0,
                        help="seconds to wait for the node's services, in (0, 3600] "
                             "(default: 5)")


def _pairs(args: argparse.Namespace) -> list[tuple[str, str]]:
    if args.action == "get":
        if args.values:
            raise CliError("get takes one NAME and no VALUE", 2)
        return []
    items = [args.name, *args.values]
    if len(items) % 2:
        raise CliError("set needs NAME VALUE [NAME VALUE ...]", 2)
    return [(items[i], items[i + 1]) for i in range(0, len(items), 2)]


def node_name(text: str) -> str:
    """The fully qualified node name ``text`` means (a leading ``/`` is added); ``CliError``
    (exit 2) with rcl's reason if it is not a valid one (``bad//name``, ``/x y``)."""
    from rclpy.exceptions import InvalidNamespaceException, InvalidNodeNameException
    from rclpy.validate_namespace import validate_namespace
    from rclpy.validate_node_name import validate_node_name

    fqn = text if text.startswith("/") else "/" + text
    namespace, _, name = fqn.rpartition("/")
    try:
        validate_namespace(namespace or "/")
        validate_node_name(name)
    except (InvalidNamespaceException, InvalidNodeNameException) as exc:
        # rclpy's text: "Invalid node name: <reason>:\n  '<name>'\n   ^"
        reason = str(exc).splitlines()[0].split(": ", 1)[-1].rstrip(":")
        raise CliError(f"invalid node name {text!r}: {reason}", 2) from None
    return fqn


def run(args: argparse.Namespace) -> int:
    """Run the command; returns the exit status (see the module docstring)."""
    if not (0 < args.timeout <= MAX_TIMEOUT_S):
        raise CliError(f"--timeout must be in (0, {MAX_TIMEOUT_S:g}] s, got {args.timeout:g}",
                       2)
    pairs = _pairs(args)
    fqn = node_name(args.node)
    with _Client(fqn, args.timeout) as client:
        if args.action == "get":
            return client.get(args.name)
        return client.set(pairs)


class _Client:
    """One short-lived rclpy node with clients for the remote node's parameter services."""

    def __init__(self, remote: str, timeout: float) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.remote = remote
        self.timeout = timeout
        self.context = Context()
        rclpy.init(args=[], context=self.context)
        self.node = rclpy.create_node(
            f"drift_observer_param_client_{os.getpid()}",
            context=self.context,
            start_parameter_services=False,
            enable_rosout=False,
        )
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def __enter__(self) -> _Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()

    def _call(self, srv_type: Any, service: str, request: Any) -> Any:
        client = self.node.create_client(srv_type, f"{self.remote}/{service}")
        try:
            if not client.wait_for_service(timeout_sec=self.timeout):
                raise CliError(
                    f"node {self.remote} not found (no {service} service within "
                    f"{self.timeout:g} s; check the name, ROS_DOMAIN_ID and discovery range)",
                    EXIT_NOT_FOUND,
                )
            future = client.call_async(request)
            self.executor.spin_until_future_complete(future, timeout_sec=self.timeout)
            if not future.done():
                raise CliError(
                    f"node {self.remote}: no answer from {service} within {self.timeout:g} s",
                    EXIT_NOT_FOUND,
                )
            return future.result()
        finally:
            self.node.destroy_client(client)

    def _describe(self, names: list[str]) -> list[Any]:
        """One descriptor per name; ``CliError`` naming the parameters the node lacks."""
        from rcl_interfaces.srv import DescribeParameters, ListParameters

        resp = self._call(
            DescribeParameters, "describe_parameters", DescribeParameters.Request(names=names)
        )
        descriptors = list(resp.descriptors)
        if len(descriptors) == len(names) and all(d.type != NOT_SET for d in descriptors):
            return descriptors
        # rclpy answers an unknown name with an empty list (for all names): find which.
        listed = self._call(ListParameters, "list_parameters", ListParameters.Request())
        known = set(listed.result.names)
        missing = [n for n in names if n not in known]
        missing += [n for n, d in zip(names, descriptors) if d.type == NOT_SET and n in known]
        if not missing:
            raise CliError(
                f"node {self.remote}: describe_parameters returned {len(descriptors)} "
                f"descriptor(s) for {len(names)} name(s)", EXIT_REJECTED,
            )
        quoted = ", ".join(f"'{n}'" for n in missing)
        plural = "parameters" if len(missing) > 1 else "parameter"
        raise CliError(f"node {self.remote} has no {plural} {quoted}", EXIT_REJECTED)

    def get(self, name: str) -> int:
        """Print ``name = value (type)``; exit 1 if the node has no such parameter."""
        from rcl_interfaces.srv import GetParameters

        resp = self._call(GetParameters, "get_parameters", GetParameters.Request(names=[name]))
        values = list(resp.values)
        if not values or values[0].type == NOT_SET:
            raise CliError(f"node {self.remote} has no parameter '{name}'", EXIT_REJECTED)
        ptype, value = _from_msg(values[0])
        print(f"{name} = {format_value(ptype, value)} ({TYPE_NAMES.get(ptype, ptype)})")
        return 0

    def set(self, pairs: list[tuple[str, str]]) -> int:
        """Set one parameter, or several atomically; print the outcome."""
        from rcl_interfaces.msg import Parameter
        from rcl_interfaces.srv import SetParameters, SetParametersAtomically

        names = [n for n, _ in pairs]
        descriptors = self._describe(names)
        msgs = []
        for (name, text), desc in zip(pairs, descriptors, strict=True):
            ptype, value = parse_value(text)
            quoted = text.strip()[:1] in ("'", '"')  # a string on purpose: sent as one
            if desc.type == DOUBLE and ptype in (INTEGER, STRING) and not quoted:
                # ``2`` is an integer and ``1e-3`` a string to YAML 1.1; both mean a double.
                with contextlib.suppress(ValueError):
                    ptype, value = DOUBLE, float(value)
            elif desc.type == DOUBLE_ARRAY and ptype == INTEGER_ARRAY:
                ptype, value = DOUBLE_ARRAY, [float(x) for x in value]
            ints = [value] if ptype == INTEGER else value if ptype == INTEGER_ARRAY else []
            if any(not -(2**63) <= x < 2**63 for x in ints):
                raise CliError(f"{name}: {text} does not fit a 64-bit integer parameter", 2)
            msgs.append(Parameter(name=name, value=_to_msg(ptype, value)))
        if len(msgs) == 1:
            resp = self._call(
                SetParameters, "set_parameters", SetParameters.Request(parameters=msgs)
            )
            result = resp.results[0]
        else:
            resp = self._call(
                SetParametersAtomically, "set_parameters_atomically",
                SetParametersAtomically.Request(parameters=msgs),
            )
            result = resp.result
        what = ", ".join(f"{n}={t}" for n, t in pairs)
        if not result.successful:
            raise CliError(
                f"{self.remote} rejected {what}: {result.reason or 'no reason given'}",
                EXIT_REJECTED,
            )
        print(f"set {what} on {self.remote}")
        return 0


def _to_msg(ptype: int, value: Any) -> Any:
    from rcl_interfaces.msg import ParameterValue

    v = ParameterValue(type=ptype)
    field = {
        BOOL: "bool_value", INTEGER: "integer_value", DOUBLE: "double_value",
        STRING: "string_value", BOOL_ARRAY: "bool_array_value",
        INTEGER_ARRAY: "integer_array_value", DOUBLE_ARRAY: "double_array_value",
        STRING_ARRAY: "string_array_value",
    }[ptype]
    setattr(v, field, value)
    return v


def _from_msg(v: Any) -> tuple[int, Any]:
    t = int(v.type)
    field = {
        BOOL: "bool_value", INTEGER: "integer_value", DOUBLE: "double_value",
        STRING: "string_value", BYTE_ARRAY: "byte_array_value",
        BOOL_ARRAY: "bool_array_value", INTEGER_ARRAY: "integer_array_value",
        DOUBLE_ARRAY: "double_array_value", STRING_ARRAY: "string_array_value",
    }.get(t)
    if field is None:
        return t, None
    value = getattr(v, field)
    if t in (BYTE_ARRAY, BOOL_ARRAY, INTEGER_ARRAY, DOUBLE_ARRAY, STRING_ARRAY):
        value = list(value)
    return t, value

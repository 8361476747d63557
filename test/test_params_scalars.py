"""A params file means the same to the node and to the offline tools (issue 27, class 9).

The node's values come from rcl's params-file parser; the offline tools' (and the node's own
start-up check) from :func:`drift_observer.io.params_file.rcl_scalar`. The rcl source
checked: ``rcl_yaml_param_parser/src/parse.c``, ``get_value()`` (ros2/rcl tag 9.2.0, the
Jazzy release line; unchanged on rolling): ``!!str`` or quotes -> string; the bool words
(11 each); ``strtoll(value, &end, 0)`` -> int64; ``.nan``/``.inf`` spellings, else
``strtod`` -> double (``errno`` must stay 0); else string. And ``parse_value()``: an empty
plain value is "No value at line N"; a sequence of mixed types is refused.

Three levels: the rules, spelling by spelling; ``strtoll``/``strtod`` against the C library
itself (ctypes, glibc); and the real node (``drift-observer node --ros-args --params-file
F``), value by value, for a string-typed (``state_file``) and a double-typed
(``noise_ratio``) parameter: what it reports over its parameter services, or its start-up
refusal, against what the offline parser and ``Params.create`` say.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from drift_observer.core.params import Params
from drift_observer.io.params_file import base_params, load_params_yaml, rcl_scalar

NAN = object()  # stands for any NaN in the tables

#: (text as written in the file, the value rcl gives it)
SPELLINGS: list[tuple[str, Any]] = [
    # the examples: YAML 1.1 numbers that rcl reads as strings ...
    ("1:30", "1:30"), ("1_000", "1_000"), ("0b11", "0b11"), ("0o17", "0o17"),
    # ... and YAML 1.1 strings that rcl reads as numbers and bools
    ("1e-3", 0.001), ("1E3", 1000.0), ("y", True), ("Y", True), ("n", False), ("N", False),
    ("yes", True), ("YES", True), ("Yes", True), ("on", True), ("ON", True), ("On", True),
    ("no", False), ("off", False), ("OFF", False), ("true", True), ("TRUE", True),
    ("False", False), ("tRUE", "tRUE"), ("yES", "yES"), ("oN", "oN"),
    # strtoll base 0: octal and hex; int64 overflow falls through to strtod
    ("010", 8), ("-010", -8), ("08", 8.0), ("0x1F", 31), ("-0x10", -16), ("+5", 5),
    ("0x", "0x"), ("9223372036854775807", 2**63 - 1), ("-9223372036854775808", -2**63),
    ("9223372036854775808", 9223372036854775808.0),
    # strtod: no dot needed, hex floats, inf/nan words; ERANGE is a string
    ("1.", 1.0), (".5", 0.5), ("-.5", -0.5), ("1e", "1e"), ("0x1p-3", 0.125),
    ("0x1.8", 1.5), ("inf", math.inf), ("-Infinity", -math.inf), ("nan", NAN),
    (".inf", math.inf), ("-.Inf", -math.inf), (".NaN", NAN), ("+.nan", "+.nan"),
    ("1e999", "1e999"), ("-1e999", "-1e999"), ("1e-320", "1e-320"), ("0x1p-1074", 5e-324),
    ("1e-400", "1e-400"), ("0e-400", 0.0), ("9" * 400, "9" * 400),
    # YAML 1.1's null and timestamps are strings to rcl
    ("~", "~"), ("null", "null"), ("2024-01-01", "2024-01-01"), ("0000-01-01", "0000-01-01"),
    # quoted or !!str: a string, whatever it spells; other tags are ignored
    ("'1e-3'", "1e-3"), ('"true"', "true"), ("!!str 2", "2"), ("!!float 2", 2),
    ("!!int 1.5", 1.5), ("''", ""),
]


def _doc(value: str, name: str = "x") -> str:
    return f"drift_observer:\n  ros__parameters:\n    {name}: {value}\n"


def _same(got: Any, want: Any) -> bool:
    if want is NAN:
        return isinstance(got, float) and math.isnan(got)
    return type(got) is type(want) and got == want


@pytest.mark.parametrize(("text", "want"), SPELLINGS, ids=[s for s, _ in SPELLINGS])
def test_each_spelling_is_typed_as_rcl_types_it(tmp_path: Path, text: str, want: Any) -> None:
    from drift_observer.io.params_file import read_params_document

    f = tmp_path / "p.yaml"
    f.write_text(_doc(text))
    got = read_params_document(f)["drift_observer"]["ros__parameters"]["x"]
    assert _same(got, want), (text, got, want)


def test_an_empty_value_and_a_mixed_sequence_are_refused_as_rcl_refuses_them(
        tmp_path: Path) -> None:
    f = tmp_path / "p.yaml"
    f.write_text("drift_observer:\n  ros__parameters:\n    state_file:\n")
    with pytest.raises(ValueError, match=rf"params file {f}: no value .* \(line 3\)"):
        load_params_yaml(f)
    with pytest.raises(ValueError, match="no value"):
        rcl_scalar("")
    assert rcl_scalar("", quoted=True) == ""
    f.write_text(_doc("[1000, 1500.5, 2000]", "drift_map.speed_breakpoints"))
    with pytest.raises(ValueError, match=r"drift_map.speed_breakpoints: a sequence of mixed "
                                         r"types \(integer and double"):
        load_params_yaml(f)
    f.write_text(_doc("[1000, 1500, 2000]", "drift_map.speed_breakpoints"))
    assert load_params_yaml(f) == {"drift_map.speed_breakpoints": [1000, 1500, 2000]}


def test_keys_stay_as_written(tmp_path: Path) -> None:
    """A key is a name, never typed (``on:`` is not ``True:``)."""
    from drift_observer.io.params_file import read_params_document

    f = tmp_path / "p.yaml"
    f.write_text("drift_observer:\n  ros__parameters:\n    on: 1\n    010: 2\n")
    assert read_params_document(f)["drift_observer"]["ros__parameters"] == {"on": 1, "010": 2}


def _libc() -> Any:
    name = ctypes.util.find_library("c")
    if sys.platform != "linux" or name is None:
        pytest.skip("needs glibc (rcl's strtoll/strtod on Linux)")
    libc = ctypes.CDLL(name, use_errno=True)
    libc.strtod.restype = ctypes.c_double
    libc.strtod.argtypes = [ctypes.c_char_p, ctypes.POINTER(ctypes.c_char_p)]
    libc.strtoll.restype = ctypes.c_longlong
    libc.strtoll.argtypes = [ctypes.c_char_p, ctypes.POINTER(ctypes.c_char_p), ctypes.c_int]
    return libc


def _c_value(libc: Any, text: str) -> Any:
    """What get_value() makes of an unquoted ``text`` (the bool words aside): the C
    library's own strtoll, then strtod, each only if it took all of text with errno 0."""
    raw = text.encode()
    for call in (lambda e: libc.strtoll(raw, e, 0), lambda e: libc.strtod(raw, e)):
        end = ctypes.c_char_p()
        ctypes.set_errno(0)
        value = call(ctypes.byref(end))
        if raw and end.value == b"" and ctypes.get_errno() == 0:
            return value
    return text


def test_numbers_match_the_c_library_spelling_by_spelling() -> None:
    libc = _libc()
    pieces = ["0", "1", "7", "8", "9", "x", "X", "e", "E", "p", ".", "+", "-", "a", "f",
              "_", "inf", "nan", "(", ")", "b", "o", ":", "1e-3", "5e-324", "1e308"]
    rng = random.Random(27)
    texts = {"".join(rng.choice(pieces) for _ in range(rng.randint(1, 6)))
             for _ in range(20_000)}
    texts |= {s for s, _ in SPELLINGS if s[:1] not in "'\"!"}
    wrong = []
    for text in sorted(texts):
        if text in ("y", "Y", "n", "N") or text.lower() in ("yes", "no", "on", "off", "true",
                                                             "false"):
            continue  # the bool words: the table above
        if text.startswith((".", "+.", "-.")) and text.lstrip("+-.").lower() in ("inf", "nan"):
            continue  # get_value()'s own .inf/.nan spellings: the table above
        want, got = _c_value(libc, text), rcl_scalar(text)
        same = (type(want) is type(got) and (want == got or (
            isinstance(want, float) and math.isnan(want) and math.isnan(got)
            and math.copysign(1, want) == math.copysign(1, got))))
        if not same:
            wrong.append((text, want, got))
    assert not wrong, wrong[:20]


@pytest.mark.parametrize(("text", "param", "refusal"), [
    # the reproducers: replay and identify read these as numbers, the node does not
    ("1:30", "noise_ratio", "noise_ratio must be a number (double), got a string: '1:30'"),
    ("1_000", "a", "a must be a number (double), got a string: '1_000'"),
    ("0b11", "tau", "tau must be a number (double), got a string: '0b11'"),
    ("1e-3", "noise_ratio", None), ("y", "hold_drift", None),
])
def test_replay_and_identify_read_the_file_as_the_node(tmp_path: Path, text: str, param: str,
                                                       refusal: str | None) -> None:
    f = tmp_path / "p.yaml"
    f.write_text(_doc(text, param))
    if refusal is None:
        params, _ = base_params(f)
        assert params.value(param) == {"1e-3": 0.001, "y": True}[text]
        return
    with pytest.raises(ValueError, match="^" + _re(f"params file {f}: {refusal}") + "$"):
        base_params(f)
    from drift_observer.tools.synth import Scenario, write_scenario_bag

    bag = tmp_path / "bag"
    write_scenario_bag(bag, Scenario(scenario="soi-steps", duration=10.0, seed=1))
    for command in ("replay", "identify"):
        argv = [command, str(bag), *(["OUT"] if command == "replay" else []), "--params",
                str(f)]
        r = subprocess.run([sys.executable, "-m", "drift_observer.cli", *argv], cwd=tmp_path,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode != 0 and refusal in r.stderr, (command, r.stderr)
        assert "Traceback" not in r.stderr and len(r.stderr.splitlines()) == 1


def _re(text: str) -> str:
    import re

    return re.escape(text)


# ----------------------------------------------------------------------------- the node

#: (parameter, spelling): state_file is string-typed, noise_ratio double-typed.
NODE_CASES: list[tuple[str, str]] = [
    ("state_file", s) for s in (
        "1:30", "1_000", "0b11", "2024-01-01", "null", "0x", "1e", "'010'", "!!str 7",
        "y", "1e-3", "010", ".nan", "on")
] + [
    ("noise_ratio", s) for s in (
        "1e-3", "1E3", "1.", ".5", "0x10", "010", "0x1p-3", "+2", "1_000", "1:30", "0b11",
        "y", "1e999", "'1e-3'", "!!str 2", "Infinity", "1e-320")
]


def _offline(f: Path, param: str) -> tuple[str, Any]:
    """``("ok", value)`` or ``("refused", reason)``: the offline tools' reading of ``f``."""
    try:
        values = load_params_yaml(f)
        return "ok", Params.create(**values).value(param)
    except ValueError as exc:
        return "refused", str(exc)


def _get_parameter(ctx: Any, node_name: str, param: str, timeout: float) -> Any:
    """``param`` of the running ``/node_name`` over its get_parameters service."""
    import rclpy
    from rcl_interfaces.srv import GetParameters
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import parameter_value_to_python

    node = rclpy.create_node(f"probe_{node_name}", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    try:
        client = node.create_client(GetParameters, f"/{node_name}/get_parameters")
        assert client.wait_for_service(timeout_sec=timeout), f"/{node_name}: no service"
        future = client.call_async(GetParameters.Request(names=[param]))
        end = time.monotonic() + timeout
        while not future.done():
            assert time.monotonic() < end, f"/{node_name}: no answer"
            executor.spin_once(timeout_sec=0.05)
        return parameter_value_to_python(future.result().values[0])
    finally:
        executor.shutdown()
        node.destroy_node()


def _node_outcome(ctx: Any, proc: subprocess.Popen[str], name: str, param: str) -> tuple[str,
                                                                                        Any]:
    from node_support import Lines

    lines = Lines(proc)
    try:
        lines.until(lambda line: "noise_ratio=" in line and "k1=" in line, 60, "start-up")
    except AssertionError:  # the output ended: the node refused to start
        proc.wait(timeout=30)
        out = "".join(lines.seen)
        assert proc.returncode == 1 and "Traceback" not in out, out
        return "refused", out.strip().splitlines()[-1]
    value = _get_parameter(ctx, name, param, 30)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=30)
    return "ok", value


@pytest.mark.ros
@pytest.mark.slow
def test_the_node_reads_every_spelling_as_the_offline_tools(ros_env: dict[str, str],
                                                           tmp_path: Path) -> None:
    pytest.importorskip("rclpy")
    from node_support import node_cmd, ros_context

    wrong = []
    kinds = set()
    with ros_context() as ctx:
        for start in range(0, len(NODE_CASES), 6):  # a few nodes at a time (a loaded box)
            batch = []
            for i, (param, text) in enumerate(NODE_CASES[start:start + 6], start):
                work = tmp_path / f"n{i}"
                work.mkdir()
                f = work / "p.yaml"
                f.write_text(f"/**:\n  ros__parameters:\n    {param}: {text}\n")
                name = f"scalars_{i}"
                proc = subprocess.Popen(node_cmd("-r", f"__node:={name}", "--params-file",
                                                 str(f)), env=ros_env, cwd=work,
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                        text=True)
                batch.append((proc, name, param, text, f))
            for proc, name, param, text, f in batch:
                try:
                    node = _node_outcome(ctx, proc, name, param)
                finally:
                    if proc.poll() is None:
                        proc.send_signal(signal.SIGKILL)
                    proc.wait(timeout=10)
                offline = _offline(f, param)
                kinds.add((param, node[0]))
                agree = node[0] == offline[0] and (
                    _same(node[1], offline[1]) if node[0] == "ok" else offline[1] in node[1])
                if not agree:
                    wrong.append((param, text, node, offline))
    assert not wrong, "\n".join(map(str, wrong))
    assert kinds == {(p, k) for p in ("state_file", "noise_ratio") for k in ("ok", "refused")}

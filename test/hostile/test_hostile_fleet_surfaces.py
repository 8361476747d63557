"""``fleet``'s own surfaces against a user on a bad day (issue 27 classes 1, 3, 6): hostile
schedulers and addresses behind ``--scheduler``, and OUTs that hold what fleet did not write
behind ``--force``.

The command lines run as real processes (forked from a warm parent, :mod:`forkrun`, as in
``test_hostile_files.py``). Each hostile "scheduler" is a thread of this process on
127.0.0.1 (a listening socket on a free port) that answers each connection as its variant
says, in a loop bounded by a deadline and a stop event (it ends by itself). Every case must
end within a generous bound with exit status not 0 and exactly one line on stderr that names
the address and what was found there, no traceback and no warning, and write nothing.

The ``--force`` OUTs are the corpus's ``fleet_force`` files (``hostile_corpus``,
test_hostile_files.py runs them as processes too); here each refusal must also name the
first entry fleet did not write, and leave the OUT byte-identical.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from hostile_corpus import FLEET_FORCE_OUTS, Base
from test_hostile_files import _tree_digest

pytest.importorskip("distributed")

pytestmark = pytest.mark.slow

HERE = Path(__file__).resolve().parent
#: --connect-timeout given to the hostile cases, and the bound on each whole command.
CONNECT_S = 3.0
BOUND_S = 90.0
#: How long a hostile server lives at most (it ends by itself).
SERVER_LIFE_S = 600.0


def _random(n: int) -> bytes:
    import random

    return random.Random(7).randbytes(n)


#: What each hostile server does with a connection: bytes to send at once (None: nothing,
#: it keeps the connection open and silent), and then whether to close or drip.
SERVERS: dict[str, tuple[bytes | None, str]] = {
    "silent": (None, "hold"),
    "closes_at_once": (b"", "close"),
    "http_banner": (b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n", "hold"),
    "ssh_banner": (b"SSH-2.0-OpenSSH_9.6p1 Ubuntu-3ubuntu13\r\n", "hold"),
    "random_bytes": (_random(4096), "hold"),
    "zero_bytes": (b"\x00" * 64, "hold"),
    "eight_zero_bytes": (b"\x00" * 8, "hold"),
    "huge_length": ((2**62).to_bytes(8, "little") + b"\x01" * 100, "hold"),
    "bad_frame_table": ((200).to_bytes(8, "little") + b"\xff" * 200, "hold"),
    "endless_stream": (_random(65536), "stream"),
    "one_byte_a_second": (b"\x10", "drip"),
}
#: What the line says for each server (besides the address).
EXPECT = {
    "silent": "nothing came within", "closes_at_once": "closed the connection without",
    "http_banner": "text 'HTTP/1.1 400", "ssh_banner": "text 'SSH-2.0-OpenSSH",
    "random_bytes": "not a Dask", "zero_bytes": "not a Dask", "eight_zero_bytes": "not a Dask",
    "huge_length": "not a Dask", "bad_frame_table": "frame table",
    "endless_stream": "not a Dask", "one_byte_a_second": "not a Dask",
}
#: Addresses that never reach a socket: one line each.
ADDRESSES = {
    "ucx": ("ucx://127.0.0.1:8786", "scheme ucx:// is not supported"),
    "inproc": ("inproc://127.0.0.1/1/1", "scheme inproc:// is not supported"),
    "ws": ("ws://127.0.0.1:8786", "scheme ws:// is not supported"),
    "tls_without_config": ("tls://127.0.0.1:8786", "tls:// needs a TLS configuration"),
    "port_out_of_range": ("tcp://127.0.0.1:99999", "not an address"),
    "no_port": ("tcp://127.0.0.1", "not an address"),
    "refused": ("tcp://127.0.0.1:1", "cannot connect"),
}


def _serve(sock: socket.socket, send: bytes | None, then: str, stop: threading.Event) -> None:
    """Answer connections until ``stop`` or :data:`SERVER_LIFE_S` (bounded loops)."""
    deadline = time.monotonic() + SERVER_LIFE_S
    held: list[socket.socket] = []
    sock.settimeout(0.5)
    while not stop.is_set() and time.monotonic() < deadline:
        try:
            conn, _ = sock.accept()
        except OSError:
            continue
        try:
            if send:
                conn.sendall(send)
            if then == "close":
                conn.close()
                continue
            if then in ("stream", "drip"):
                conn.settimeout(1.0)
                end = min(deadline, time.monotonic() + 4 * CONNECT_S)
                while not stop.is_set() and time.monotonic() < end:
                    conn.sendall(send or b"")
                    if then == "drip":
                        time.sleep(1.0)
                conn.close()
                continue
        except OSError:
            conn.close()
            continue
        held.append(conn)  # hold it open, silent after what it sent
    for c in held:
        c.close()
    sock.close()


@pytest.fixture(scope="module")
def servers() -> Iterator[dict[str, str]]:
    stop = threading.Event()
    addresses: dict[str, str] = {}
    threads = []
    for name, (send, then) in SERVERS.items():
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        s.listen(8)
        addresses[name] = f"tcp://127.0.0.1:{s.getsockname()[1]}"
        t = threading.Thread(target=_serve, args=(s, send, then, stop), daemon=True)
        t.start()
        threads.append(t)
    yield addresses
    stop.set()
    for t in threads:
        t.join(timeout=30)


def _run_all(tmp: Path, cases: dict[str, list[str]]) -> dict[str, tuple[int | None, str, float,
                                                                       list[str]]]:
    """Each command line as a forked process; name -> (rc, stderr, wall s, left in cwd)."""
    jobs = []
    for name, argv in cases.items():
        cwd = tmp / "work" / name
        cwd.mkdir(parents=True)
        jobs.append({"argv": argv, "cwd": str(cwd), "out": str(tmp / f"{name}.out"),
                     "err": str(tmp / f"{name}.err"), "timeout": BOUND_S})
    env = dict(os.environ, HOSTILE_ADDRESS_SPACE=str(3 * 1024**3), DASK_CONFIG=str(tmp))
    proc = subprocess.run([sys.executable, str(HERE / "forkrun.py")], input=json.dumps(jobs),
                          capture_output=True, text=True, env=env, check=True,
                          timeout=BOUND_S * len(jobs) + 600)
    out = {}
    for (name, _), job, res in zip(cases.items(), jobs, json.loads(proc.stdout), strict=True):
        out[name] = (None if res.get("timed_out") else res["rc"],
                     Path(job["err"]).read_text(errors="replace"), res.get("wall_s", BOUND_S),
                     sorted(os.listdir(job["cwd"])))
    return out


def _bag(tmp: Path) -> Path:
    from drift_observer.tools.synth import Scenario, write_scenario_bag

    bag = tmp / "in" / "good_bag"
    bag.parent.mkdir(parents=True)
    write_scenario_bag(bag, Scenario(scenario="soi-steps", duration=10.0, seed=1))
    return bag


def test_hostile_schedulers_and_addresses_are_one_line_each(servers: dict[str, str],
                                                            tmp_path: Path) -> None:
    bag = _bag(tmp_path)
    addresses = {**servers, **{k: a for k, (a, _) in ADDRESSES.items()}}
    expect = {**EXPECT, **{k: e for k, (_, e) in ADDRESSES.items()}}
    cases = {k: ["fleet", str(bag), "OUT", "--scheduler", a, "--connect-timeout",
                 f"{CONNECT_S:g}"] for k, a in addresses.items()}
    results = _run_all(tmp_path, cases)
    problems = []
    for name, (rc, err, wall, left) in results.items():
        lines = err.splitlines()
        what = f"{name}: rc {rc}, {wall:.1f} s, left {left}, stderr {err[-500:]!r}"
        if (rc in (0, None) or len(lines) != 1 or "Traceback" in err or left
                or re.search(r"\w+Warning\b", err)):
            problems.append(what)
        elif f"scheduler {addresses[name]}:" not in lines[0] or expect[name] not in lines[0]:
            problems.append(f"{what} (wants {expect[name]!r})")
    assert not problems, "\n".join(problems)
    # the time limit holds the silent one (generous bounds: a loaded machine)
    assert CONNECT_S * 0.9 <= results["silent"][2] < BOUND_S


@pytest.mark.parametrize("connect_timeout", ["0", "-1", "nan", "inf", "1e9"])
def test_a_bad_connect_timeout_is_a_usage_error(tmp_path: Path, connect_timeout: str) -> None:
    from drift_observer.errors import CliError
    from drift_observer.tools.fleet import FleetOptions, run_fleet

    with pytest.raises(CliError, match="connect_timeout") as info:
        run_fleet([_bag(tmp_path)], tmp_path / "out",
                  FleetOptions(scheduler="tcp://127.0.0.1:1",
                               connect_timeout=float(connect_timeout)))
    assert info.value.exit_code == 2
    assert not (tmp_path / "out").exists()


#: The first entry fleet did not write, as the refusal must name it.
FIRST_FOREIGN = {
    "users_maps_runs_summary": "holds maps and no fleet manifest",
    "users_summary_only": "holds summary.csv and no fleet manifest",
    "hidden_file": "holds .notes,", "hidden_beside_manifest": "holds .git,",
    "foreign_in_maps": "holds maps/mine.yaml,", "foreign_in_runs": "holds runs/mine.replay,",
    "maps_a_symlink": "holds maps,", "manifest_a_list": "damaged manifest",
    "manifest_not_json": "damaged manifest",
}


@pytest.mark.parametrize("name", sorted(FLEET_FORCE_OUTS))
def test_force_refuses_an_out_with_what_fleet_did_not_write(tmp_path: Path, name: str) -> None:
    from drift_observer.errors import OutputError
    from drift_observer.tools.fleet import FleetOptions, run_fleet

    assert set(FIRST_FOREIGN) == set(FLEET_FORCE_OUTS)
    bag = _bag(tmp_path)
    home = tmp_path / "home"
    home.mkdir()
    out = FLEET_FORCE_OUTS[name](home, Base(bag, bag, {}))
    before = {c.name: _tree_digest(c) for c in home.iterdir()}
    with pytest.raises(OutputError) as info:
        run_fleet([bag], out, FleetOptions(force=True))
    text = str(info.value)
    assert "\n" not in text and str(out) in text and FIRST_FOREIGN[name] in text, text
    assert {c.name: _tree_digest(c) for c in home.iterdir()} == before

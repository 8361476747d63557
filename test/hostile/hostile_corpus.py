"""The hostile-input corpus: one entry per kind of hostile file, one per command that reads it,
and the node's hostile parameter values.

Three tables, all meant to be extended (docs/architecture.md, "New input surfaces join the
corpus"):

* :data:`FILES`: hostile files, each a :class:`Hostile` with the *surface* it attacks
  (``recording`` = a command's IN: bag, .mcap, CSV, MDF; ``params`` = a params file;
  ``map`` = a drift map file; ``fleet_out`` = an interrupted fleet OUT, read back by
  ``fleet --resume``) and a function that makes it in a directory at test time.
* :data:`COMMANDS`: for each surface, the command lines that read it (``{f}`` = the hostile
  file, ``{out}`` = an output path that must not exist afterwards, ``{bag}``/``{params}``
  = good inputs from :class:`Base`).
* :data:`PARAMS`: parameter values hostile to the node (set at run time, or given at
  start-up), each with the reason it must be refused with; plus :func:`domain_values`, the
  points of every parameter's domain (``test/test_node_params_domain.py`` runs both).

A new input surface (a file, an option that names one) adds its command lines to
:data:`COMMANDS`; a new kind of hostile file adds a :class:`Hostile`. The suite
(``test_hostile_files.py``) runs every pair. A new parameter with a hostile value adds a
:class:`HostileParam`.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

Maker = Callable[[Path, "Base"], Path]


@dataclass(frozen=True)
class Base:
    """Good inputs the hostile ones are made from (written once per session)."""

    bag: Path  # a small synthetic bag (directory)
    params: Path  # a good params file
    chunked: dict[str, Path]  # compression -> a chunked .mcap of several MB


@dataclass(frozen=True)
class Hostile:
    """A hostile file: ``make(dir, base)`` creates it in ``dir`` and returns the path to
    pass; the one error line must name it (its path, or the bag it is part of)."""

    name: str
    surface: str  # "recording", "params", "map"
    make: Maker
    #: commands for which a clean success is right too (they do not read the hostile
    #: part, e.g. an optional custom_data entry); ``"*"`` = every command
    tolerated: frozenset[str] = frozenset()
    #: a tighter bound on the peak RSS of every command reading it (MB; None: the suite's)
    max_rss_mb: float | None = None


# --------------------------------------------------------------------------- file kinds


def _fifo(suffix: str) -> Maker:
    def make(d: Path, base: Base) -> Path:
        p = d / f"fifo{suffix}"
        os.mkfifo(p)
        return p
    return make


def _dev_zero(suffix: str) -> Maker:
    def make(d: Path, base: Base) -> Path:
        p = d / f"zero{suffix}"
        p.symlink_to("/dev/zero")
        return p
    return make


def _directory(suffix: str) -> Maker:
    def make(d: Path, base: Base) -> Path:
        p = d / f"dir{suffix}"
        p.mkdir()
        (p / "x").write_text("x")
        return p
    return make


def _bytes(name: str, data: bytes | Callable[[], bytes]) -> Maker:
    def make(d: Path, base: Base) -> Path:
        p = d / name
        p.write_bytes(data() if callable(data) else data)
        return p
    return make


def alias_bomb(levels: int = 9, width: int = 10, as_list: bool = False) -> str:
    """A "billion laughs" YAML document: ``width**levels`` nodes from a few hundred bytes."""
    lines = ["l0: &l0 [" + ", ".join(["lol"] * width) + "]"]
    for i in range(1, levels):
        lines.append(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * width) + "]")
    if as_list:
        return "- " + "\n- ".join(line.split(": ", 1)[1] for line in lines) + "\n"
    return "\n".join(lines) + "\n"


def params_doc(extra: str) -> str:
    return "drift_observer:\n  ros__parameters:\n" + extra


BIG_INT = "9" * 400
#: YAML documents hostile to any YAML reader (params, map, metadata.yaml), by name.
YAML_BODIES: dict[str, bytes] = {
    "alias_bomb": alias_bomb().encode(),
    "alias_bomb_list": alias_bomb(as_list=True).encode(),
    "deep_nesting": b"[" * 100_000,
    "deep_mapping": b"a: " + b"{a: " * 5_000 + b"1" + b"}" * 5_000 + b"\n",
    "int_400_digits": f"a: {BIG_INT}\n".encode(),
    "int_5000_digits": ("a: " + "7" * 5000 + "\n").encode(),
    "year_zero": b"a: 0000-01-01\n",
    "non_utf8": b"a: \xff\xfe caf\xe9\n",
    "oversize": b"# " + b"x" * (5 * 1024 * 1024) + b"\n",
    "not_yaml": b"a: [1, 2\nb: }\n",
}
PARAMS_BODIES: dict[str, bytes] = {
    "params_bomb_drift_map": params_doc(
        "    drift_map:\n      speed_breakpoints: *l8\n").encode(),
    "params_int_400": params_doc(f"    a: {BIG_INT}\n").encode(),
    # issue 15 item 4: valid numbers outside the map's variance domain [1e-6, 1e8] (1e300
    # gave a math domain error and a -inf variance in the checkpoint)
    "params_map_var_1e300": params_doc(
        "    drift_map:\n      enabled: true\n      max_var: 1.0e+300\n"
        "      initial_var: 1.0e+300\n").encode(),
    "params_bp_int_400": params_doc(
        f"    drift_map:\n      speed_breakpoints: [1, {BIG_INT}]\n").encode(),
}


def _map_doc(values: str) -> bytes:
    return (
        "format: drift_observer.drift_map/1\nversion: 1\n"
        "speed_breakpoints: [1000.0, 1500.0, 2000.0, 2500.0, 3000.0]\n"
        "fuel_breakpoints: [5.0, 15.0, 25.0, 35.0, 45.0]\n"
        f"values: {values}\n"
    ).encode()


def _map_content(value: str, variance: str = "1.0") -> bytes:
    """A well-formed 5 x 5 map file but for node [1][2]: ``value`` and ``variance``."""
    rows = [["1.0"] * 5 for _ in range(5)]
    var = [["1.0"] * 5 for _ in range(5)]
    rows[1][2], var[1][2] = value, variance
    grid = lambda g: "[" + ", ".join("[" + ", ".join(r) + "]" for r in g) + "]"  # noqa: E731
    return (
        "format: drift_observer/drift_map\nversion: 1\n"
        "speed_breakpoints: [1000.0, 1500.0, 2000.0, 2500.0, 3000.0]\n"
        "fuel_breakpoints: [5.0, 15.0, 25.0, 35.0, 45.0]\n"
        f"values: {grid(rows)}\nvariances: {grid(var)}\n"
        f"counts: {grid([['1'] * 5 for _ in range(5)])}\n"
    ).encode()


MAP_BODIES: dict[str, bytes] = {
    "map_values_int_400": _map_doc(f"[[{BIG_INT}, 1, 1, 1, 1]]"),
    "map_values_deep": _map_doc("[" * 50_000),
    # issue 15 item 4: content outside the map's bounds (the file itself is well-formed)
    "map_value_1e308": _map_content("1.0e+308"),
    "map_value_beyond_span": _map_content("-5501.0"),
    "map_variance_inf": _map_content("1.0", ".inf"),
    "map_variance_zero": _map_content("1.0", "0.0"),
}


# --------------------------------------------------------------------------- bags


def _bag_with_metadata(name: str, body: bytes | None = None, fifo: bool = False) -> Maker:
    def make(d: Path, base: Base) -> Path:
        p = d / name
        shutil.copytree(base.bag, p)
        meta = p / "metadata.yaml"
        meta.unlink()
        if fifo:
            os.mkfifo(meta)
        else:
            meta.write_bytes(body or b"")
        return p
    return make


def _bag_with_custom(name: str, key: str, value: str) -> Maker:
    def make(d: Path, base: Base) -> Path:
        p = d / name
        shutil.copytree(base.bag, p)
        meta = p / "metadata.yaml"
        doc = yaml.safe_load(meta.read_text())
        doc["rosbag2_bagfile_information"].setdefault("custom_data", {})[key] = value
        meta.write_text(yaml.safe_dump(doc, width=10**9))
        return p
    return make


def _bag_mcap_fifo(d: Path, base: Base) -> Path:
    p = d / "bag_mcap_fifo"
    shutil.copytree(base.bag, p)
    for f in p.glob("*.mcap"):
        f.unlink()
        os.mkfifo(f)
    return p


def randomised(src: Path, keep: int = 4096, seed: int = 1) -> bytes:
    """``src`` with its first and last ``keep`` bytes kept and the rest random."""
    data = bytearray(src.read_bytes())
    rng = np.random.default_rng(seed)
    data[keep:-keep] = rng.integers(0, 256, len(data) - 2 * keep, dtype=np.uint8).tobytes()
    return bytes(data)


def _mcap_randomised(compression: str) -> Maker:
    def make(d: Path, base: Base) -> Path:
        p = d / f"random_{compression}.mcap"
        p.write_bytes(randomised(base.chunked[compression]))
        return p
    return make


def randomised_bytes(n: int = 65536, seed: int = 7) -> bytes:
    """``n`` random bytes, the same every run."""
    import random

    return random.Random(seed).randbytes(n)


def _unfinished(name: str, data: Callable[[], bytes]) -> Maker:
    """A bag directory holding ``<name>_0.mcap`` and no metadata.yaml."""
    def make(d: Path, base: Base) -> Path:
        p = d / name
        p.mkdir()
        (p / f"{name}_0.mcap").write_bytes(data())
        return p
    return make


def _mcap_truncated(compression: str) -> Maker:
    def make(d: Path, base: Base) -> Path:
        p = d / f"truncated_{compression}.mcap"
        data = base.chunked[compression].read_bytes()
        p.write_bytes(data[: len(data) // 2])
        return p
    return make


def write_chunked_mcap(path: Path, compression: str, n: int = 40_000) -> None:
    """A chunked ros2 MCAP file of several MB (random values, so it barely compresses)."""
    from mcap.writer import CompressionType, Writer

    kind = {"none": CompressionType.NONE, "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4}[compression]
    rng = np.random.default_rng(0)
    model = 300 + 20 * rng.standard_normal(n)
    t0 = 1_700_000_000 * 10**9
    with path.open("wb") as f:
        w = Writer(f, compression=kind, chunk_size=256 * 1024)
        w.start(profile="ros2", library="hostile-corpus")
        sid = w.register_schema("std_msgs/msg/Float64", "ros2msg", b"float64 data\n")
        cm = w.register_channel("nox/model", "cdr", sid)
        cs = w.register_channel("nox/sensor", "cdr", sid)
        pad = b"\x00\x01\x00\x00"
        for i in range(n):
            t = t0 + i * 10_000_000
            w.add_message(cm, log_time=t, data=pad + struct.pack("<d", model[i]),
                          publish_time=t)
            w.add_message(cs, log_time=t + 1000, data=pad + struct.pack("<d", model[i] + 5),
                          publish_time=t + 1000)
        w.finish()


# --------------------------------------------------------------------------- CSV


def _bag_copy(name: str) -> Maker:
    """The good bag, copied under ``name``."""
    def make(d: Path, base: Base) -> Path:
        p = d / name
        shutil.copytree(base.bag, p)
        return p
    return make


def _csv(name: str, text: str | Callable[[], str]) -> Maker:
    def make(d: Path, base: Base) -> Path:
        p = d / name
        p.write_text(text() if callable(text) else text, encoding="utf-8")
        return p
    return make


#: A CSV head a bench exports (start comment, header, units row): only the hostile part of
#: each CSV below is wrong, so no other warning is due.
CSV_HEAD = "# start: 2024-01-01T00:00:00Z\ntime,nox/model,nox/sensor\ns,ppm,ppm\n"


def _csv_rows(n: int = 50, start: str = "2024-01-01T00:00:00Z",
              time_scale: float = 1.0) -> str:
    rows = "".join(f"{i * 0.1 * time_scale:.3f},{300 + i % 7},{305 + i % 5}\n"
                   for i in range(n))
    return CSV_HEAD.replace("2024-01-01T00:00:00Z", start) + rows


def _csv_big_cell() -> str:
    return CSV_HEAD + "0.0,300,301\n0.1," + "1" * 200_000 + ",302\n"


#: issue 15 item 7: one 200 MB line without a newline, of short fields (``1,1,1,...``).
#: Read whole it took 430-620 MB of RSS (2.7 GB and 18 s with ``--delimiter ,``); a CSV line
#: is now read up to 1 MiB (csv_table.MAX_LINE_CHARS), so the bound is the process's own.
HUGE_LINE_BYTES = 200 * 1024 * 1024
HUGE_LINE_RSS_MB = 250.0


def _csv_huge_line(d: Path, base: Base) -> Path:
    p = d / "huge_line.csv"
    piece = b"1," * (1 << 19)  # 1 MiB
    with p.open("wb") as f:
        f.write(CSV_HEAD.encode())
        for _ in range(HUGE_LINE_BYTES // len(piece)):
            f.write(piece)
    return p


def _csv_long_line() -> str:
    names = ",".join(f"c{i}" for i in range(30_000))
    return (f"# start: 2024-01-01T00:00:00Z\ntime,nox/model,nox/sensor,{names}\n"
            "0.0,300,301\n")


# --------------------------------------------------------------------------- MDF


def mdf_deflate_bomb(path: Path, inflated: int = 256 * 1024 * 1024) -> None:
    """An MDF4 file (written by asammdf) whose one deflate data block (##DZ) claims and
    holds ``inflated`` bytes of zeros: a few hundred kB on disk."""
    from asammdf import MDF, Signal

    n = inflated // 16  # float64 time + float64 value per record
    mdf = MDF(version="4.10")
    # small real signal; the bomb replaces its data block
    t = np.arange(1000, dtype=np.float64) * 0.01
    mdf.append([Signal(300 + 0 * t, t, name="nox/model", unit="ppm"),
                Signal(301 + 0 * t, t, name="nox/sensor", unit="ppm")])
    tmp = path.with_suffix(".plain.mf4")
    mdf.save(tmp, overwrite=True, compression=0)
    mdf.close()
    data = bytearray(tmp.read_bytes())
    tmp.unlink()
    # find the ##DT block of the records and replace it by a ##DZ block at the end
    dt = data.find(b"##DT")
    assert dt > 0
    (length,) = struct.unpack_from("<Q", data, dt + 8)
    raw = zlib.compress(b"\x00" * (1 << 20), 9)
    comp = zlib.compressobj(1)
    chunks = [comp.compress(b"\x00" * (1 << 20)) for _ in range(inflated >> 20)]
    chunks.append(comp.flush())
    payload = b"".join(chunks)
    del raw
    dz = bytearray(b"##DZ" + b"\x00" * 4)
    body = b"DT" + bytes([0]) + b"\x00" + struct.pack("<I", 0) + struct.pack(
        "<QQ", inflated, len(payload))
    dz += struct.pack("<QQ", 24 + len(body) + len(payload), 0) + body + payload
    while len(dz) % 8:
        dz += b"\x00"
    new_addr = len(data)
    data += dz
    # point every link at the old DT block to the DZ block
    old = struct.pack("<Q", dt)
    pos = 0
    while True:
        pos = data.find(old, pos)
        if pos < 0 or pos >= new_addr:
            break
        if pos % 8 == 0:
            data[pos:pos + 8] = struct.pack("<Q", new_addr)
        pos += 8
    # the channel group's record count follows from the inflated size
    path.write_bytes(bytes(data))
    _ = n, length


def _mdf_bomb(d: Path, base: Base) -> Path:
    p = d / "deflate_bomb.mf4"
    mdf_deflate_bomb(p)
    return p


def _mdf_abs_time(value: int) -> Maker:
    def make(d: Path, base: Base) -> Path:
        from asammdf import MDF, Signal

        p = d / f"abs_time_{value}.mf4"
        t = np.arange(100, dtype=np.float64) * 0.1
        mdf = MDF(version="4.10")
        mdf.append([Signal(300 + 0 * t, t, name="nox/model", unit="ppm"),
                    Signal(301 + 0 * t, t, name="nox/sensor", unit="ppm")])
        mdf.save(p, overwrite=True)
        mdf.close()
        data = bytearray(p.read_bytes())
        hd = data.find(b"##HD")
        # HDBLOCK: id(4) res(4) len(8) links(8 * 6), then start_time_ns (u64)
        (nlinks,) = struct.unpack_from("<Q", data, hd + 16)
        struct.pack_into("<Q", data, hd + 24 + 8 * nlinks, value)
        p.write_bytes(bytes(data))
        return p
    return make


def _mdf_time(name: str, bad: float) -> Maker:
    def make(d: Path, base: Base) -> Path:
        from asammdf import MDF, Signal

        p = d / f"{name}.mf4"
        t = np.arange(100, dtype=np.float64) * 0.1
        t[50] = bad
        mdf = MDF(version="4.10")
        mdf.append([Signal(np.full(t.size, 300.0), t, name="nox/model", unit="ppm"),
                    Signal(np.full(t.size, 301.0), t, name="nox/sensor", unit="ppm")])
        mdf.save(p, overwrite=True)
        mdf.close()
        return p
    return make


# --------------------------------------------------------------------------- fleet OUT


def _fleet_row_options() -> str:
    """summary.json's ``options`` for ``fleet BAG OUT --resume`` (so a resume gets as far as
    reading summary.csv)."""
    from drift_observer.cli import build_parser
    from drift_observer.tools.fleet import options_from_args

    _, parser = build_parser("fleet")
    opts = options_from_args(parser.parse_args(["in", "out", "--resume"]))
    return json.dumps({"options": opts.row_options()})


def _fleet_out(json_body: bytes | None = None, csv_body: bytes | None = None,
               special: tuple[str, str] | None = None) -> Maker:
    """A fleet OUT (what ``--resume`` reads back): summary.json and summary.csv, good but
    for ``json_body`` / ``csv_body``, or with ``special = (file, "fifo" | "dev_zero")``."""
    def make(d: Path, base: Base) -> Path:
        from drift_observer.tools.fleet import COLUMNS

        p = d / "fleet_out"
        p.mkdir()
        bodies = {"summary.json": json_body or _fleet_row_options().encode(),
                  "summary.csv": csv_body or (",".join(COLUMNS) + "\r\n").encode()}
        for name, body in bodies.items():
            if special and special[0] == name:
                if special[1] == "fifo":
                    os.mkfifo(p / name)
                else:
                    (p / name).symlink_to("/dev/zero")
            else:
                (p / name).write_bytes(body)
        return p
    return make


def _summary_csv(row: Callable[[list[str]], list[str]] | None = None,
                 tail: bytes = b"") -> bytes:
    """summary.csv with one row, changed by ``row`` (a list of cells), and ``tail`` after."""
    from drift_observer.tools.fleet import COLUMNS

    cells = ["zz/good_bag", "zz", "bag", "ok", ""] + ["1"] * (len(COLUMNS) - 5)
    cells = row(cells) if row else cells
    return (",".join(COLUMNS) + "\r\n" + ",".join(cells) + "\r\n").encode() + tail


def _cell(i: int, value: str) -> Callable[[list[str]], list[str]]:
    def change(cells: list[str]) -> list[str]:
        cells[i] = value
        return cells
    return change


def _fleet_files() -> list[Hostile]:
    from_json = {"deep_nesting": b"[" * 100_000, "int_400_digits": f"[{BIG_INT}]".encode(),
                 "non_utf8": b'{"options": "caf\xe9"}', "not_json": b"{options",
                 "oversize": b'"' + b"x" * (5 * 1024 * 1024) + b'"'}
    out = [Hostile(f"fleet_json_{k}", "fleet_out", _fleet_out(json_body=v))
           for k, v in from_json.items()]
    out += [Hostile(f"fleet_{f.split('.')[1]}_{kind}", "fleet_out", _fleet_out(special=(f, kind)))
            for f in ("summary.json", "summary.csv") for kind in ("fifo", "dev_zero")]
    from_csv = {
        "big_cell": _summary_csv(_cell(4, "x" * 200_000)),
        "non_utf8": _summary_csv().replace(b"zz/good_bag", b"caf\xe9"),
        "not_a_number": _summary_csv(_cell(7, "lots")),
        "int_5000_digits": _summary_csv(_cell(7, "7" * 5000)),
        "unclosed_quote": _summary_csv(_cell(4, '"never closed')),
    }
    out += [Hostile(f"fleet_csv_{k}", "fleet_out", _fleet_out(csv_body=v))
            for k, v in from_csv.items()]
    # summary.json that is JSON but not a fleet's: options a list, a string, missing; the
    # document a list (issue 27 class 5: it was a traceback)
    not_a_mapping = {"options_list": b'{"options": [1, 2]}',
                     "options_string": b'{"options": "a=0.9"}',
                     "options_missing": b'{"rows": []}', "document_list": b"[1, 2, 3]"}
    out += [Hostile(f"fleet_json_{k}", "fleet_out", _fleet_out(json_body=v))
            for k, v in not_a_mapping.items()]
    out += [Hostile(f"fleet_force_{k}", "fleet_force", make)
            for k, make in FLEET_FORCE_OUTS.items()]
    return out


def _user_out(entries: dict[str, bytes | None], manifest: list[str] | bytes | None = None,
              link: dict[str, str] | None = None) -> Maker:
    """An OUT for ``fleet --force`` that holds what fleet did not write: ``entries``
    (relative path -> content, None for a folder), a manifest listing ``manifest`` (None:
    none; bytes: that text), symlinks ``link`` (name -> target relative to the home)."""
    def make(d: Path, base: Base) -> Path:
        from drift_observer.tools.fleet_manifest import MANIFEST, write_manifest

        p = d / "fleet_out"
        p.mkdir()
        for rel, body in entries.items():
            (p / rel).parent.mkdir(parents=True, exist_ok=True)
            (p / rel).mkdir() if body is None else (p / rel).write_bytes(body)
        if isinstance(manifest, bytes):
            (p / MANIFEST).write_bytes(manifest)
        elif manifest is not None:
            write_manifest(p, manifest)
        for name, target in (link or {}).items():
            (d / target).mkdir()
            (d / target / "mine.yaml").write_text("mine\n")
            (p / name).symlink_to(d / target)
        return p
    return make


_FLEET_WROTE = {"summary.csv": b"recording\r\n", "summary.json": b"{}"}
_LISTED = ["summary.csv", "summary.json", "fleet.png"]
#: OUTs ``fleet --force`` must refuse, naming the first foreign entry, each byte-identical
#: afterwards (issue 27 class 1: they were deleted). name -> maker.
FLEET_FORCE_OUTS: dict[str, Maker] = {
    "users_maps_runs_summary": _user_out({"maps/mine.yaml": b"m", "runs/r.replay": None,
                                          "summary.csv": b"my own table\n"}),
    "users_summary_only": _user_out({"summary.csv": b"my,own\n"}),
    "hidden_file": _user_out({**_FLEET_WROTE, ".notes": b"keep"}, _LISTED),
    "hidden_beside_manifest": _user_out({**_FLEET_WROTE, ".git/HEAD": b"ref"}, _LISTED),
    "foreign_in_maps": _user_out({**_FLEET_WROTE, "maps/bench-0123456789ab.yaml": b"m",
                                  "maps/mine.yaml": b"m"},
                                 [*_LISTED, "maps/bench-0123456789ab.yaml"]),
    "foreign_in_runs": _user_out({**_FLEET_WROTE, "runs/mine.replay/x": b"x"}, _LISTED),
    "maps_a_symlink": _user_out(_FLEET_WROTE, _LISTED, link={"maps": "my_maps"}),
    "manifest_a_list": _user_out(_FLEET_WROTE, b'["summary.csv"]'),
    "manifest_not_json": _user_out(_FLEET_WROTE, b"{entries"),
}


# --------------------------------------------------------------------------- symlink loops


def _loop(name: str, pair: bool = False) -> Maker:
    """``name`` a symlink to itself, or (``pair``) to a second link that points back."""
    def make(d: Path, base: Base) -> Path:
        p = d / name
        if pair:
            (d / f"other_{name}").symlink_to(name)
            p.symlink_to(f"other_{name}")
        else:
            p.symlink_to(name)
        return p
    return make


def _chain(name: str, target: Callable[[Base], Path], links: int = 45) -> Maker:
    """``name`` the head of a chain of ``links`` symlinks ending at a good file: more than
    the kernel follows (ELOOP), though no link repeats (pathlib resolves it)."""
    def make(d: Path, base: Base) -> Path:
        prev = str(target(base))
        for i in range(links - 1):
            (d / f".c{i}_{name}").symlink_to(prev)
            prev = f".c{i}_{name}"
        (d / name).symlink_to(prev)
        return d / name
    return make


def _under_loop(name: str) -> Maker:
    """``loop/name`` where the folder ``loop`` is a symlink to itself."""
    def make(d: Path, base: Base) -> Path:
        (d / "loop").symlink_to("loop")
        return d / "loop" / name
    return make


def _bag_member_loop(name: str, member: str) -> Maker:
    """A copy of the good bag with ``member`` (``metadata.yaml`` or its .mcap) a self-loop."""
    def make(d: Path, base: Base) -> Path:
        p = d / name
        shutil.copytree(base.bag, p)
        m = p / member if member == "metadata.yaml" else next(p.glob("*.mcap"))
        m.unlink()
        m.symlink_to(m.name)
        return p
    return make


def _link_files() -> list[Hostile]:
    """Issue 27 class 4: symlink loops and over-long chains, as every surface (io/links.py)."""
    return [
        Hostile("loop_self_mcap", "recording", _loop("self.mcap")),
        Hostile("loop_pair_csv", "recording", _loop("pair.csv", pair=True)),
        Hostile("loop_chain_mcap", "recording",
                _chain("chain.mcap", lambda b: b.chunked["none"])),
        Hostile("loop_bag_metadata", "recording", _bag_member_loop("bag_mloop", "metadata.yaml")),
        Hostile("loop_bag_mcap", "recording", _bag_member_loop("bag_cloop", "mcap")),
        Hostile("params_loop_self", "params", _loop("p.yaml")),
        Hostile("params_loop_pair", "params", _loop("p.yaml", pair=True)),
        Hostile("params_loop_chain", "params", _chain("p.yaml", lambda b: b.params)),
        Hostile("params_loop_parent", "params", _under_loop("p.yaml")),
        Hostile("map_loop_self", "map", _loop("m.yaml")),
        Hostile("map_loop_chain", "map", _chain("m.yaml", lambda b: b.params)),
        Hostile("map_loop_parent", "map", _under_loop("m.yaml")),
        Hostile("fleet_out_loop_self", "fleet_out", _loop("out")),
        Hostile("fleet_out_loop_pair", "fleet_out", _loop("out", pair=True)),
        Hostile("fleet_out_loop_parent", "fleet_out", _under_loop("out")),
    ]


#: Issue 27 class 9: scalars rcl types otherwise than YAML 1.1 (io/params_file.py), each
#: refused by the node; the offline tools must refuse them too, naming the file.
SCALAR_BODIES: dict[str, bytes] = {
    "params_scalar_sexagesimal": params_doc("    noise_ratio: 1:30\n").encode(),
    "params_scalar_underscore": params_doc("    noise_ratio: 1_000\n").encode(),
    "params_scalar_binary": params_doc("    tau: 0b11\n").encode(),
    "params_scalar_bool_y": params_doc("    a: y\n").encode(),
    "params_scalar_empty": params_doc("    noise_ratio:\n").encode(),
    "params_scalar_mixed_sequence": params_doc(
        "    drift_map:\n      speed_breakpoints: [1000, 1500.5, 2000]\n").encode(),
    "params_scalar_overflow": params_doc("    a: 1e999\n").encode(),
}


# --------------------------------------------------------------------------- the table


def _files() -> list[Hostile]:
    out: list[Hostile] = []
    # every surface: what is not a regular file
    for surface, suffix in (("recording", ".csv"), ("recording", ".mf4"),
                            ("recording", ".mcap"), ("params", ".yaml"), ("map", ".yaml")):
        tag = suffix.lstrip(".")
        out += [Hostile(f"{surface}_{tag}_fifo", surface, _fifo(suffix)),
                Hostile(f"{surface}_{tag}_dev_zero", surface, _dev_zero(suffix)),
                Hostile(f"{surface}_{tag}_directory", surface, _directory(suffix))]
    # YAML documents: params files, map files, and a bag's metadata.yaml
    for name, body in YAML_BODIES.items():
        out.append(Hostile(f"params_{name}", "params", _bytes(f"{name}.yaml", body)))
        out.append(Hostile(f"map_{name}", "map", _bytes(f"{name}.yaml", body)))
        out.append(Hostile(f"bag_metadata_{name}", "recording",
                           _bag_with_metadata(f"bag_{name}", body)))
    out += [Hostile(name, "params", _bytes(f"{name}.yaml", body))
            for name, body in PARAMS_BODIES.items()]
    out += [Hostile(name, "map", _bytes(f"{name}.yaml", body))
            for name, body in MAP_BODIES.items()]
    out.append(Hostile("bag_metadata_fifo", "recording",
                       _bag_with_metadata("bag_meta_fifo", fifo=True)))
    out.append(Hostile("bag_mcap_fifo", "recording", _bag_mcap_fifo))
    # custom_data: the scenario JSON
    # custom_data: the scenario JSON (optional: a command that needs it refuses it, one
    # that does not may succeed, cleanly)
    key, every = "drift_observer.scenario", frozenset({"*"})
    out += [Hostile("bag_custom_deep", "recording",
                    _bag_with_custom("bag_cdeep", key, "[" * 100_000), every),
            Hostile("bag_custom_start_1e400", "recording",
                    _bag_with_custom("bag_c1e400", key, json.dumps(
                        {"scenario": "soi-steps"})[:-1] + ', "start_ns": 1e400}'), every),
            Hostile("bag_custom_int_400", "recording",
                    _bag_with_custom("bag_cint", key, '{"start_ns": ' + BIG_INT + "}"),
                    every)]
    # a bag directory without metadata.yaml (what a killed recorder leaves, ros/record.py):
    # read up to the last complete chunk, so garbage after the magic must end the walk
    out += [Hostile("bag_unfinished_garbage", "recording",
                    _unfinished("u_garbage", lambda: b"\x89MCAP0\r\n" + randomised_bytes())),
            Hostile("bag_unfinished_not_mcap", "recording",
                    _unfinished("u_notmcap", lambda: b"not an mcap file at all\n" * 100)),
            Hostile("bag_unfinished_huge_record", "recording",
                    _unfinished("u_huge", lambda: b"\x89MCAP0\r\n" + b"\x06"
                                + (1 << 40).to_bytes(8, "little") + b"\x00" * 64)),
            Hostile("bag_unfinished_magic_only", "recording",
                    _unfinished("u_magic", lambda: b"\x89MCAP0\r\n"))]
    # chunked MCAP, corrupt in every compression
    for comp in ("none", "zstd", "lz4"):
        out += [Hostile(f"mcap_randomised_{comp}", "recording", _mcap_randomised(comp)),
                Hostile(f"mcap_truncated_{comp}", "recording", _mcap_truncated(comp))]
    # CSV
    out += [
        Hostile("csv_big_cell", "recording", _csv("big_cell.csv", _csv_big_cell)),
        Hostile("csv_unclosed_quote", "recording",
                _csv("quote.csv", CSV_HEAD + '0.0,"300,301\n0.1,300,301\n')),
        Hostile("csv_million_columns", "recording", _csv("cols.csv", "," * 1_000_000 + "\n")),
        Hostile("csv_huge_line", "recording", _csv_huge_line, max_rss_mb=HUGE_LINE_RSS_MB),
        Hostile("csv_long_header", "recording", _csv("long.csv", _csv_long_line)),
        Hostile("csv_header_only", "recording", _csv("header.csv", CSV_HEAD)),
        Hostile("csv_start_year_1", "recording",
                _csv("y1.csv", _csv_rows(start="0001-01-01T00:00:00Z"))),
        Hostile("csv_start_year_9999", "recording",
                _csv("y9999.csv", _csv_rows(start="9999-12-31T23:59:59Z"))),
        Hostile("csv_time_1e12", "recording", _csv("t1e12.csv", _csv_rows(time_scale=1e12))),
        Hostile("csv_non_utf8", "recording",
                _bytes("latin.csv", CSV_HEAD.encode().replace(b"nox/model", b"nox/model\x81\x8d")
                       + b"0.0,1,2\n")),
    ]
    # names no font draws (issue 27 item 7): plot replaces what it cannot draw
    # (CJK, emoji outside DejaVu Sans, invisible format characters) and escapes mathtext,
    # with no "Glyph ... missing from font" warning; the other commands read them as any CSV
    glyphs = frozenset({"*"})
    out += [
        Hostile("glyph_cjk_name", "recording", _csv("測定_ベンチ一.csv", _csv_rows()), glyphs),
        Hostile("glyph_emoji_name", "recording", _csv("bench_🧪🔥🛠.csv", _csv_rows()), glyphs),
        Hostile("glyph_mathtext_name", "recording",
                _csv("bench_$\\frac{x}$.csv", _csv_rows()), glyphs),
        Hostile("glyph_format_chars_name", "recording",
                _csv("bench_\u202egnp\u200b\ufeff.csv", _csv_rows()), glyphs),
        Hostile("glyph_cjk_bag_name", "recording", _bag_copy("台架_🧪_bag"), glyphs),
        # a name near the file system's 255 bytes: the tools' scratch bag of it must fit too
        Hostile("name_250_bytes_csv", "recording", _csv("b" * 246 + ".csv", _csv_rows()),
                glyphs),
        Hostile("name_250_bytes_cjk_csv", "recording",
                _csv("測" * 80 + "b" * 6 + ".csv", _csv_rows()), glyphs),
        # a file name that is not UTF-8 (Latin-1 bytes from an old bench PC's share)
        Hostile("name_not_utf8_csv", "recording",
                _csv(os.fsdecode(b"bench_m\xfcller.csv"), _csv_rows()), glyphs),
    ]
    # MDF
    out += [
        Hostile("mdf_not_mdf", "recording", _bytes("garbage.mf4", b"MDF     " + b"\x00" * 100)),
        Hostile("mdf_deflate_bomb", "recording", _mdf_bomb),
        Hostile("mdf_abs_time_max", "recording", _mdf_abs_time(2**64 - 1)),
        Hostile("mdf_time_nan", "recording", _mdf_time("time_nan", float("nan"))),
        Hostile("mdf_time_inf", "recording", _mdf_time("time_inf", float("inf"))),
    ]
    # a fleet OUT that --resume reads back (summary.json, summary.csv)
    out += _fleet_files()
    # issue 27: symlink loops (class 4) and params scalars rcl types otherwise (class 9)
    out += _link_files()
    out += [Hostile(name, "params", _bytes(f"{name}.yaml", body))
            for name, body in SCALAR_BODIES.items()]
    return out


FILES: list[Hostile] = _files()

#: surface -> (command name, argv template). ``{f}`` the hostile file, ``{out}`` an output.
COMMANDS: dict[str, list[tuple[str, list[str]]]] = {
    "recording": [
        ("replay", ["replay", "{f}", "{out}"]),
        ("identify", ["identify", "{f}"]),
        ("tune", ["tune", "{f}"]),
        ("plot", ["plot", "{f}", "{out}.png"]),
        ("export", ["export", "{f}", "{out}.csv"]),
        ("convert", ["convert", "{f}", "{out}"]),
        # play reads the whole bag before rclpy starts (a hostile bag: one line, no DDS);
        # the rate only keeps a bag the corpus tolerates from taking its 30 s
        ("play", ["play", "{f}", "--rate", "1e6"]),
    ],
    "params": [
        ("replay --params", ["replay", "{bag}", "{out}", "--params", "{f}"]),
        ("identify --params", ["identify", "{bag}", "--params", "{f}"]),
        ("tune --params", ["tune", "{bag}", "--params", "{f}"]),
        ("plot --params", ["plot", "{bag}", "{out}.png", "--params", "{f}"]),
        # fleet reads --params on the client, before any cluster or output (exit 2); its
        # recordings are test_hostile_fleet.py's: each a failed row, the fleet goes on.
        ("fleet --params", ["fleet", "{bag}", "{out}", "--params", "{f}"]),
    ],
    "map": [
        ("replay --map-in", ["replay", "{bag}", "{out}", "--drift-map", "--map-in", "{f}"]),
    ],
    # what `fleet --resume` reads back from an interrupted OUT; refused before any cluster
    "fleet_out": [
        ("fleet --resume", ["fleet", "{bag}", "{f}", "--resume"]),
    ],
    # an OUT holding what fleet did not write: --force refuses it before any cluster
    "fleet_force": [
        ("fleet --force", ["fleet", "{bag}", "{f}", "--force"]),
    ],
}

# --------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class HostileParam:
    """A parameter value hostile to the node (issue 15 item 3): valid-looking, or a
    reproducer that once killed or hung it. It must be refused with a reason matching
    ``reason`` (a regular expression, matched at the start), the node alive and unchanged.

    ``when``: ``"runtime"`` (set on a running node over ``set_parameters``) or ``"startup"``
    (``-p`` / a params file: the node refuses to start, replay's ``--params`` says the
    same, one rule: ``Params.create``). ``map_only``: hostile with the drift map on only."""

    name: str
    value: Any
    reason: str
    when: str = "runtime"
    map_only: bool = False


#: The node's hostile parameter values, by name. The sweep of every parameter over its
#: domain (both bounds, a point inside, the first doubles outside, NaN, inf) is
#: :func:`domain_values`; ``test_node_params_domain.py`` runs both, map on and off.
PARAMS: list[HostileParam] = [
    HostileParam("noise_ratio", 1e-300,
                 r"noise_ratio must be in \[1e-12, 1e\+12\], got 1e-300"),
    HostileParam("a", 0.99999999999999989, r"a must be in \[0, 0\.99999"),
    HostileParam("a", 0.9999999999, r"a must be in \[0, 0\.99999"),
    HostileParam("a", "0.5", r"a must be a number \(double\), got a string: '0\.5'"),
    HostileParam("a", 0.999995, r"a must be .*\(drift map: sensor time constant",
                 map_only=True),
    HostileParam("drift_map.speed_breakpoints", [], r".*read-only"),
    HostileParam("drift_map.speed_breakpoints", [],
                 r"drift_map\.speed_breakpoints must have at least 2 values, got 0",
                 when="startup", map_only=True),
    HostileParam("drift_map.speed_breakpoints", [1000.0, 1000.0],
                 r"drift_map\.speed_breakpoints must be strictly increasing",
                 when="startup", map_only=True),
    HostileParam("drift_map.max_var", 1e300, r"drift_map\.max_var must be",
                 when="startup", map_only=True),
    HostileParam("drift_map.initial_var", 1e300, r"drift_map\.initial_var must be",
                 when="startup", map_only=True),
]


def domain_values(lo: float, hi: float, lo_open: bool, hi_open: bool) -> list[float]:
    """A domain's hostile and inside points: both bounds (a huge or tiny finite value for an
    infinite or open end), a point inside, the first doubles outside, NaN and inf."""
    import math

    lo_f = lo if math.isfinite(lo) else -1e300
    hi_f = hi if math.isfinite(hi) else 1e300
    ins_lo = math.nextafter(lo_f, math.inf) if lo_open else lo_f
    if lo_open and lo_f == 0.0:
        ins_lo = 1e-300
    ins_hi = math.nextafter(hi_f, -math.inf) if hi_open and math.isfinite(hi) else hi_f
    mid = math.sqrt(ins_lo * ins_hi) if ins_lo > 0 else 0.5 * (ins_lo + ins_hi)
    out = [ins_lo, mid, ins_hi, math.nan, math.inf]
    if math.isfinite(lo):
        out.append(lo if lo_open else math.nextafter(lo, -math.inf))
    if math.isfinite(hi):
        out.append(hi if hi_open else math.nextafter(hi, math.inf))
    return out


#: (file, command) pairs where reading the file is not the command's business: convert
#: reads no bag (it converts recordings), so a bag given to it is refused for that reason.
NOT_READ: set[tuple[str, str]] = set()

"""The one reader of every file the package reads: regular files only, capped, safe YAML/JSON.

Every file the package reads goes through this module: params files, map files
(``drift_map.file``, ``--map-in``), state files, a bag's ``metadata.yaml`` and its ``.mcap``
files, the JSON documents in a bag's ``custom_data``, CSV and MDF recordings. The rules are
the ones the state file has had since 0.1 (:mod:`persistence`), made general:

* **Regular files only.** The path is ``stat``-ed first (symlinks followed), so a device is
  never opened; then it is opened with ``O_NONBLOCK`` (a FIFO without a writer would block
  ``open`` forever) and checked again with ``fstat`` on the open descriptor (no race with a
  rename between the check and the open). A FIFO, a character or block device (a symlink to
  ``/dev/zero``), a directory or a socket is one line: :class:`NotRegularFile`. A symlink
  loop (or a chain too long) is one line too (:mod:`.links`).
* **A stated cap.** A small document (params, map, state, metadata) is read up to
  :data:`MAX_DOCUMENT_BYTES`; one byte more and it is refused (:class:`FileTooLarge`),
  never read whole. Recordings and bags are only checked (:func:`check_regular`,
  :func:`open_binary`): their readers read them in bounded pieces.
* **Text is strict UTF-8**, else one line naming the file.
* **Safe YAML** (:func:`parse_yaml`): PyYAML's safe loader with a composer that counts the
  nodes a document *expands* to (an alias counts as the whole node it refers to), so an alias
  bomb ("billion laughs") is refused after :data:`MAX_NODES` nodes, not after gigabytes; the
  nesting depth is capped at :data:`MAX_DEPTH` before Python's recursion limit is near; an
  integer beyond the range of a float (``float(n)`` would overflow) is refused, as is any
  scalar the constructor cannot build (a date of year 0).
* **Safe JSON** (:func:`parse_json`): the same depth, node and integer rules; the depth is
  measured before parsing (brackets outside strings), so ``[`` x 100000 is one line, not a
  ``RecursionError``.

Every error is a :class:`~drift_observer.errors.FileFormatError` (or, for a file that is not
there, an :class:`~drift_observer.errors.InputError`) whose one-line message starts with what
the file is and its path: ``params file /x/p.yaml: a FIFO, not a regular file``.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import re
import stat
import sys
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any, BinaryIO, cast

import numpy as np
import yaml
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from ..errors import FileFormatError, InputError
from .links import check_links, is_loop_error, resolve

__all__ = [
    "MAX_DEPTH",
    "MAX_DOCUMENT_BYTES",
    "MAX_NODES",
    "UNTAGGED",
    "FileMissing",
    "FileTooLarge",
    "NotRegularFile",
    "ScalarRule",
    "UnreadableFile",
    "check_regular",
    "decoding_errors",
    "describe",
    "file_kind",
    "is_same_file",
    "open_binary",
    "parse_json",
    "parse_yaml",
    "read_bytes",
    "read_json",
    "read_text",
    "read_yaml",
    "yaml_error",
]

#: The largest small document read (params, map, state, metadata.yaml): 4 MiB. A drift map
#: of 100 x 100 nodes with its variances and counts is about 1 MB.
MAX_DOCUMENT_BYTES = 4 * 1024 * 1024
#: Most nodes (scalars, sequences, mappings) a YAML/JSON document may expand to, aliases
#: counted as what they refer to. A 4 MiB document of short scalars has about 10^6.
MAX_NODES = 2_000_000
#: Deepest nesting of sequences and mappings in a YAML/JSON document (ours nest <= 6).
MAX_DEPTH = 100
#: The largest integer accepted: beyond it ``float(n)`` overflows.
_MAX_INT = int(sys.float_info.max)


class FileMissing(InputError, FileNotFoundError):
    """The file is not there (``FileNotFoundError`` too, for callers that test for that)."""


class NotRegularFile(FileFormatError):
    """A FIFO, a device, a directory or a socket where a regular file is needed."""


class FileTooLarge(FileFormatError):
    """Larger than the stated cap (the file was not read whole)."""


class UnreadableFile(InputError):
    """The file exists but cannot be opened or read (permissions, I/O error)."""


def describe(path: str | os.PathLike[str], what: str = "") -> str:
    """``"<what> <path>"`` (or the path alone): how every message names the file."""
    return f"{what} {os.fspath(path)}" if what else os.fspath(path)


def file_kind(mode: int) -> str:
    """What a non-regular file is, for messages: ``"a FIFO"``, ``"a directory"``, ..."""
    for test, name in ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISDIR, "a directory"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def _os_reason(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def _stat_regular(path: str | os.PathLike[str], what: str) -> os.stat_result:
    where = describe(path, what)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise FileMissing(f"{where}: no such file") from None
    except (OSError, ValueError) as exc:  # ValueError: a NUL byte in the path
        if is_loop_error(exc):
            check_links(path, what)  # one line: "symlink loop (...)" (io/links.py)
        reason = _os_reason(exc) if isinstance(exc, OSError) else "not a valid path"
        raise UnreadableFile(f"{where}: cannot read: {reason}") from None
    if not stat.S_ISREG(st.st_mode):
        raise NotRegularFile(f"{where}: {file_kind(st.st_mode)}, not a regular file")
    return st


def _open_fd(path: str | os.PathLike[str], what: str) -> int:
    """A read-only descriptor of a regular file (blocking mode restored), or one line."""
    where = describe(path, what)
    _stat_regular(path, what)  # a device is never opened
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except FileNotFoundError:
        raise FileMissing(f"{where}: no such file") from None
    except OSError as exc:
        if exc.errno in (errno.ENXIO, errno.EWOULDBLOCK):
            raise NotRegularFile(f"{where}: not a regular file") from None
        if is_loop_error(exc):  # made a loop since the stat
            check_links(path, what)
        raise UnreadableFile(f"{where}: cannot read: {_os_reason(exc)}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):  # replaced between the stat and the open
            raise NotRegularFile(f"{where}: {file_kind(st.st_mode)}, not a regular file")
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd


def check_regular(path: str | os.PathLike[str], what: str = "") -> int:
    """Check that ``path`` is a regular file that can be opened; its size in bytes.

    For files a library opens by path itself (asammdf): call this first, so a FIFO or a
    device never reaches it.

    Raises:
        FileMissing, NotRegularFile, UnreadableFile: one line naming the file.
    """
    fd = _open_fd(path, what)
    try:
        return os.fstat(fd).st_size
    finally:
        os.close(fd)


def open_binary(path: str | os.PathLike[str], what: str = "") -> BinaryIO:
    """``path`` opened for binary reading, after the regular-file checks (no size cap: the
    caller reads it in bounded pieces)."""
    raw = io.FileIO(_open_fd(path, what), "rb", closefd=True)
    raw.name = os.fspath(path)  # messages (asammdf's too) name the path, not the descriptor
    return cast(BinaryIO, io.BufferedReader(raw))


def read_bytes(path: str | os.PathLike[str], what: str = "",
               cap: int = MAX_DOCUMENT_BYTES) -> bytes:
    """The whole content of a regular file of at most ``cap`` bytes.

    Raises:
        FileMissing, NotRegularFile, UnreadableFile, FileTooLarge: one line naming the file.
    """
    where = describe(path, what)
    fd = _open_fd(path, what)
    try:
        chunks: list[bytes] = []
        size = 0
        while size <= cap:
            chunk = os.read(fd, min(cap + 1 - size, 1 << 20))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as exc:
        raise UnreadableFile(f"{where}: cannot read: {_os_reason(exc)}") from None
    finally:
        os.close(fd)
    if size > cap:
        raise FileTooLarge(f"{where}: larger than {cap} bytes (not read)")
    return b"".join(chunks)


def _decode(data: bytes, where: str) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FileFormatError(
            f"{where}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start})"
        ) from None


def read_text(path: str | os.PathLike[str], what: str = "",
              cap: int = MAX_DOCUMENT_BYTES) -> str:
    """:func:`read_bytes` decoded as strict UTF-8 (a UTF-8 BOM is dropped)."""
    text = _decode(read_bytes(path, what, cap), describe(path, what))
    return text[1:] if text.startswith("\ufeff") else text


# ----------------------------------------------------------------------------- YAML


class _Limit(Exception):
    """A cap of :class:`_SafeLoader` was hit (turned into a FileFormatError)."""


def _check_int(value: int) -> int:
    if abs(value) > _MAX_INT:
        raise _Limit(f"an integer of {len(str(abs(value)))} digits is beyond the range of "
                     "a floating-point number")
    return value


if TYPE_CHECKING:
    _Base = yaml.SafeLoader
else:
    def _loader_base():
        """``yaml.SafeLoader``, with libyaml's scanner and parser (~5x PyYAML's own) where
        PyYAML has them: the composer (and with it the caps below) stays PyYAML's Python
        one, ahead of the C one in the MRO."""
        c_parser = getattr(getattr(yaml, "cyaml", None), "CParser", None)
        if c_parser is None:  # pragma: no cover - PyYAML built without libyaml
            return yaml.SafeLoader

        class _Base(yaml.composer.Composer, c_parser, yaml.constructor.SafeConstructor,
                    yaml.resolver.Resolver):
            def __init__(self, stream):
                c_parser.__init__(self, stream)
                yaml.composer.Composer.__init__(self)
                yaml.constructor.SafeConstructor.__init__(self)
                yaml.resolver.Resolver.__init__(self)

        return _Base

    _Base = _loader_base()


class _SafeLoader(_Base):
    """``yaml.SafeLoader`` with caps on expanded nodes, depth and integers (module doc)."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0
        self._sizes: dict[int, int] = {}

    def compose_node(self, parent: Node | None, index: object) -> Node | None:  # type: ignore[override]
        self._depth += 1
        if self._depth > MAX_DEPTH:
            mark = self.peek_event().start_mark  # type: ignore[no-untyped-call]
            raise _Limit(f"nested deeper than {MAX_DEPTH} levels (line {mark.line + 1})")
        try:
            node = super().compose_node(parent, index)  # type: ignore[arg-type]
        finally:
            self._depth -= 1
        if node is None:
            return None
        key = id(node)
        if key not in self._sizes:  # an alias returns its anchor's node: counted in full
            size = 1
            if isinstance(node, SequenceNode):
                size += sum(self._sizes.get(id(c), 1) for c in node.value)
            elif isinstance(node, MappingNode):
                size += sum(self._sizes.get(id(k), 1) + self._sizes.get(id(v), 1)
                            for k, v in node.value)
            if size > MAX_NODES:
                raise _Limit(f"expands to more than {MAX_NODES} nodes (YAML aliases)")
            self._sizes[key] = size
        return node

    def construct_yaml_int(self, node: yaml.ScalarNode) -> int:
        digits = sum(c.isalnum() for c in str(node.value))
        if digits > 400:  # int() of 4300+ digits refuses; 400 are far beyond a float
            raise _Limit(f"an integer of {digits} digits is beyond the range of a "
                         "floating-point number")
        return _check_int(super().construct_yaml_int(node))


_SafeLoader.add_constructor("tag:yaml.org,2002:int", _SafeLoader.construct_yaml_int)


def yaml_error(exc: yaml.YAMLError) -> str:
    """One line for a PyYAML error: the problem and where (1-based line and column)."""
    problem = getattr(exc, "problem", None)
    mark = getattr(exc, "problem_mark", None)
    if problem is None:
        problem = str(exc)
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    return f"{' '.join(str(problem).split())}{where}"


#: ``scalar(node)``: the value of a YAML scalar node, for documents typed by another rule
#: than YAML 1.1's (params files: rcl's, :mod:`.params_file`). ``node.tag`` is
#: :data:`UNTAGGED` unless the document gave one (``!!str``); ``node.style`` says if it was
#: quoted. A ``ValueError`` it raises is the document's error (one line, with the line).
ScalarRule = Callable[[ScalarNode], Any]
#: The tag of a scalar the document gave no tag (resolved by no YAML 1.1 rule).
UNTAGGED = "tag:drift_observer,2024:untagged"


class _UntaggedLoader(_SafeLoader):
    """:class:`_SafeLoader` that leaves untagged scalars unresolved (:data:`UNTAGGED`)."""

    def resolve(self, kind: type[Node], value: Any, implicit: tuple[bool, bool]) -> str:  # type: ignore[override]
        if kind is ScalarNode and (implicit[0] or implicit[1]):
            return UNTAGGED
        return str(super().resolve(kind, value, implicit))  # type: ignore[no-untyped-call]


def _construct(node: Node, scalar: ScalarRule) -> Any:
    """The value of a composed (capped) node: mappings and sequences as dicts and lists, a
    key as the text it was written as, a scalar by ``scalar``."""
    if isinstance(node, MappingNode):
        out: dict[str, Any] = {}
        for k, v in node.value:
            if not isinstance(k, ScalarNode):
                raise ValueError(f"a mapping key that is not a scalar (line "
                                 f"{k.start_mark.line + 1})")
            out[str(k.value)] = _construct(v, scalar)
        return out
    if isinstance(node, SequenceNode):
        return [_construct(v, scalar) for v in node.value]
    try:
        return scalar(cast(ScalarNode, node))
    except ValueError as exc:
        raise ValueError(f"{exc} (line {node.start_mark.line + 1})") from None


def parse_yaml(text: str, where: str, scalar: ScalarRule | None = None) -> Any:
    """A YAML document from ``text`` under the caps of the module doc; ``where`` (the file,
    a field) starts every error message. ``scalar``: the value of every scalar (see
    :data:`ScalarRule`; keys stay the text they are written as), instead of YAML 1.1's.

    Raises:
        FileFormatError: not YAML, or past a cap; one line.
    """
    loader = _SafeLoader(text) if scalar is None else _UntaggedLoader(text)
    try:
        if scalar is None:
            return loader.get_single_data()
        node = loader.get_single_node()  # type: ignore[no-untyped-call]
        return None if node is None else _construct(node, scalar)
    except _Limit as exc:
        raise FileFormatError(f"{where}: {exc}") from None
    except yaml.YAMLError as exc:
        if "maximum nesting depth" in str(getattr(exc, "problem", "")):  # libyaml's own cap
            raise FileFormatError(f"{where}: nested deeper than {MAX_DEPTH} levels "
                                  f"({yaml_error(exc)})") from None
        raise FileFormatError(f"{where}: not valid YAML: {yaml_error(exc)}") from None
    except (ValueError, OverflowError, TypeError, RecursionError, MemoryError) as exc:
        # a scalar the constructor cannot build (a date of year 0, 5000 digits)
        reason = " ".join(str(exc).split())[:200] or type(exc).__name__
        if scalar is not None and isinstance(exc, ValueError):
            raise FileFormatError(f"{where}: {reason}") from None
        raise FileFormatError(f"{where}: not valid YAML: {reason}") from None
    finally:
        loader.dispose()


_DUMPER: Any = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


def dump_yaml(doc: Any, **options: Any) -> str:
    """``yaml.safe_dump(doc, **options)`` with libyaml's emitter where PyYAML has it (the
    same text, ~50x faster: a bag's metadata took 70 ms in PyYAML's own)."""
    text: str = yaml.dump(doc, Dumper=_DUMPER, **options)
    return text


def read_yaml(path: str | os.PathLike[str], what: str = "",
              cap: int = MAX_DOCUMENT_BYTES, scalar: ScalarRule | None = None) -> Any:
    """A YAML file: :func:`read_text` then :func:`parse_yaml` (``scalar`` as there)."""
    return parse_yaml(read_text(path, what, cap), describe(path, what), scalar)


# ----------------------------------------------------------------------------- JSON

_JSON_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)
_DEPTH_STEP = np.zeros(256, dtype=np.int8)
_DEPTH_STEP[[ord("["), ord("{")]] = 1
_DEPTH_STEP[[ord("]"), ord("}")]] = -1


def _json_depth(text: str) -> int:
    """The deepest bracket nesting of a JSON text (brackets inside strings not counted)."""
    data = _JSON_STRING.sub(b'""', text.encode("utf-8", "surrogatepass"))
    if not data:
        return 0
    steps = _DEPTH_STEP[np.frombuffer(data, dtype=np.uint8)]
    return int(np.cumsum(steps, dtype=np.int64).max(initial=0))


def _json_int(s: str) -> int:
    if len(s.lstrip("-")) > 309:  # beyond float range, and int() of 4300+ digits refuses
        raise _Limit(f"an integer of {len(s.lstrip('-'))} digits is beyond the range of a "
                     "floating-point number")
    return _check_int(int(s))


def _json_count(doc: Any) -> int:
    count, stack = 0, [doc]
    while stack:
        v = stack.pop()
        count += 1
        if isinstance(v, dict):
            stack.extend(v.values())
        elif isinstance(v, list):
            stack.extend(v)
    return count


def parse_json(text: str, where: str) -> Any:
    """A JSON document from ``text`` under the caps of the module doc (``NaN``/``Infinity``
    accepted, as Python writes them); ``where`` starts every error message.

    Raises:
        FileFormatError: not JSON, or past a cap; one line.
    """
    depth = _json_depth(text)
    if depth > MAX_DEPTH:
        raise FileFormatError(f"{where}: nested deeper than {MAX_DEPTH} levels")
    try:
        doc = json.loads(text, parse_int=_json_int)
    except _Limit as exc:
        raise FileFormatError(f"{where}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise FileFormatError(f"{where}: not valid JSON (line {exc.lineno}, column "
                              f"{exc.colno}): {exc.msg}") from None
    except (ValueError, OverflowError, RecursionError, MemoryError) as exc:
        reason = " ".join(str(exc).split())[:200] or type(exc).__name__
        raise FileFormatError(f"{where}: not valid JSON: {reason}") from None
    if _json_count(doc) > MAX_NODES:
        raise FileFormatError(f"{where}: more than {MAX_NODES} values")
    return doc


def read_json(path: str | os.PathLike[str], what: str = "",
              cap: int = MAX_DOCUMENT_BYTES) -> Any:
    """A JSON file: :func:`read_text` then :func:`parse_json`."""
    return parse_json(read_text(path, what, cap), describe(path, what))


# ----------------------------------------------------------------------------- helpers


@contextlib.contextmanager
def decoding_errors(where: str, *extra: type[BaseException],
                    wrap: Callable[[str], Exception] = FileFormatError) -> Iterator[None]:
    """Turn the errors of parsing or decoding a file (``OverflowError``, ``RecursionError``,
    ``MemoryError``, ``UnicodeDecodeError`` and ``extra``, e.g. a decompressor's error type)
    into one line starting with ``where``."""
    caught: tuple[type[BaseException], ...] = (
        OverflowError, RecursionError, MemoryError, UnicodeDecodeError, *extra)
    try:
        yield
    except caught as exc:
        kind = {MemoryError: "too large to decode", RecursionError: "nested too deeply",
                UnicodeDecodeError: "not UTF-8 text"}.get(type(exc), "")
        reason = kind or " ".join(str(exc).split())[:200] or type(exc).__name__
        raise wrap(f"{where}: {reason}") from None


def is_same_file(a: str | os.PathLike[str], b: str | os.PathLike[str]) -> bool:
    """Whether two paths name the same existing file (symlinks and hard links seen through)."""
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):
        return resolve(a) == resolve(b)

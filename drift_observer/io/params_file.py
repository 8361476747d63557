"""ROS 2 params files (``--params-file`` YAML): read a node's section, write a complete set.

The table of parameters and their validation is :mod:`drift_observer.core.params`; this
module is only the file format, shared by the node and the offline tools.

**One typing of scalars, rcl's** (issue 27, class 9). The node gets its values from rcl's
params-file parser, which types a scalar by its own rules, not YAML 1.1's: ``1:30``,
``1_000`` and ``0b11`` are strings to it (YAML 1.1: numbers), ``1e-3`` is a double and ``y``
a bool (YAML 1.1: strings), ``2024-01-01`` and ``~`` are strings (YAML 1.1: a date, null).
Every params file the package reads (:func:`read_params_document`: the node's start-up
check, ``replay``, ``identify``, ``tune``, ``plot``, ``fleet``, ``demo``) is typed by
:func:`rcl_scalar`, so a file means the same to the node and to the offline tools. The rules
are those of ``get_value()`` in rcl_yaml_param_parser/src/parse.c (rcl 9.2.x, ROS 2 Jazzy):

* a quoted scalar, or one tagged ``!!str``, is a string; other tags are ignored;
* bool: exactly ``true True TRUE yes Yes YES on On ON y Y`` and ``false False FALSE no No NO
  off Off OFF n N``;
* int64: C ``strtoll(value, &end, 0)`` consuming the whole text without ``ERANGE``: decimal,
  ``0x`` hex, a leading ``0`` octal (``010`` is 8), a sign, leading white space;
* double: ``.nan .NaN .NAN`` and ``[+-].inf .Inf .INF``, else C ``strtod`` consuming the
  whole text without ``ERANGE``: ``1e-3``, ``1.``, ``.5``, ``inf``, ``Infinity``, ``nan``,
  hex floats (``0x1p-3``); an overflow (``1e999``) or an inexact underflow (``1e-320``)
  sets ``ERANGE``, so it is a string;
* anything else is a string; an empty plain value is refused (rcl: "No value at line N"),
  and so is a sequence of mixed types (rcl: "Sequence should be of same type").
"""

from __future__ import annotations

import difflib
import math
import os
import re
import sys
from collections.abc import Mapping
from fractions import Fraction
from typing import Any

from yaml.nodes import ScalarNode

from ..core.params import NODE_NAME, NODE_ONLY_PARAMS, SPECS, Params
from ..errors import InputError
from .atomic import atomic_file
from .safe_read import dump_yaml, read_yaml, yaml_error

__all__ = [
    "base_params",
    "load_params_yaml",
    "param_values",
    "params_file_sections",
    "rcl_scalar",
    "read_params_document",
    "unknown_names_text",
    "wildcard_sections",
    "with_fit",
    "write_params_file",
    "write_params_yaml",
    "yaml_error",
]


_TRUE = frozenset(("Y", "y", "yes", "Yes", "YES", "true", "True", "TRUE", "on", "On", "ON"))
_FALSE = frozenset(("N", "n", "no", "No", "NO", "false", "False", "FALSE", "off", "Off",
                    "OFF"))
_YAML_SPECIAL = {f"{sign}.{word}": float(f"{sign or '+'}inf") if word.lower() == "inf"
                 else math.nan for sign in ("", "+", "-") for word in ("inf", "Inf", "INF")}
_YAML_SPECIAL.update({f".{w}": math.nan for w in ("nan", "NaN", "NAN")})
#: C's isspace() in the C locale: what strtoll/strtod skip first.
_C_SPACE = "[ \t\n\v\f\r]*"
#: C strtoll(s, &end, 0) taking all of s: decimal, 0x hex, 0 octal.
_C_INT = re.compile(_C_SPACE + r"([+-]?)(0[xX][0-9a-fA-F]+|0[0-7]*|[1-9][0-9]*)", re.ASCII)
#: C strtod taking all of s (glibc, C locale).
_C_DEC = re.compile(_C_SPACE + r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?",
                    re.ASCII)
_C_HEX = re.compile(_C_SPACE + r"[+-]?0[xX](?:[0-9a-fA-F]+\.?[0-9a-fA-F]*|\.[0-9a-fA-F]+)"
                    r"(?:[pP][+-]?[0-9]+)?", re.ASCII)
_C_INF_NAN = re.compile(_C_SPACE + r"([+-]?)(?:(inf(?:inity)?)|nan(?:\([0-9A-Za-z_]*\))?)",
                        re.ASCII | re.IGNORECASE)
_INT64 = 2**63
_DBL_MIN = sys.float_info.min


def _strtoll(text: str) -> int | None:
    """C ``strtoll(text, &end, 0)`` if it takes the whole text without ERANGE, else None."""
    m = _C_INT.fullmatch(text)
    if m is None:
        return None
    sign, digits = m.groups()
    base = 16 if digits[:2] in ("0x", "0X") else 8 if len(digits) > 1 and digits[0] == "0" \
        else 10
    value = int(digits[2:] if base == 16 else digits, base) * (-1 if sign == "-" else 1)
    return value if -_INT64 <= value < _INT64 else None  # ERANGE: not an integer


def _erange(text: str, value: float) -> bool:
    """Whether glibc's strtod sets ERANGE: an overflow, or an underflow that is inexact."""
    if math.isinf(value):
        return True
    if value != 0.0 and abs(value) >= _DBL_MIN:
        return False
    body = text.strip(" \t\n\v\f\r").lstrip("+-")
    if body[:2] in ("0x", "0X"):
        mant, _, exp = body[2:].lower().partition("p")
        whole, _, frac = mant.partition(".")
        exact = Fraction(int(whole + frac or "0", 16)) * Fraction(2) ** (
            int(exp or "0") - 4 * len(frac))
    else:
        mant, _, exp = body.lower().partition("e")
        if len(mant) + abs(int(exp or "0")) > 100_000:  # far past any double: inexact
            return any(c in "123456789" for c in mant)
        exact = Fraction(mant if mant.strip(".") else "0") * Fraction(10) ** int(exp or "0")
    return Fraction(abs(value)) != exact


def _strtod(text: str) -> float | None:
    """C ``strtod`` (glibc) if it takes the whole text without ERANGE, else None."""
    m = _C_INF_NAN.fullmatch(text)
    if m is not None:
        sign, inf = m.groups()
        return math.copysign(math.inf if inf else math.nan, -1.0 if sign == "-" else 1.0)
    try:
        if _C_DEC.fullmatch(text):
            value = float(text.strip(" \t\n\v\f\r"))
        elif _C_HEX.fullmatch(text):
            value = float.fromhex(text.strip(" \t\n\v\f\r"))
        else:
            return None
    except OverflowError:  # fromhex beyond the range of a double: ERANGE
        return None
    return None if _erange(text, value) else value


def rcl_scalar(text: str, quoted: bool = False, str_tag: bool = False) -> bool | int | float | str:
    """The value rcl gives the scalar ``text`` of a params file (the module doc's rules).

    ``quoted``: written in quotes; ``str_tag``: tagged ``!!str``. Either makes it a string.

    Raises:
        ValueError: an empty unquoted value (rcl refuses it: "No value").
    """
    if quoted or str_tag:
        return text
    if text == "":
        raise ValueError("no value (an empty value; rcl refuses it: quote it, '', for an "
                         "empty string)")
    if text in _TRUE or text in _FALSE:
        return text in _TRUE
    as_int = _strtoll(text)
    if as_int is not None:
        return as_int
    if text in _YAML_SPECIAL:
        return _YAML_SPECIAL[text]
    as_double = _strtod(text)
    return text if as_double is None else as_double


def _scalar_node(node: ScalarNode) -> bool | int | float | str:
    """:func:`rcl_scalar` of a composed scalar (its style and tag)."""
    return rcl_scalar(str(node.value), quoted=node.style in ("'", '"'),
                      str_tag=node.tag == "tag:yaml.org,2002:str")


def _rcl_type(value: Any) -> str:
    return {bool: "bool", int: "integer", float: "double", str: "string"}.get(
        type(value), type(value).__name__)


def _check_sequences(doc: Any, path: str | os.PathLike[str]) -> None:
    """rcl's rule for sequences: one type of scalar per sequence."""
    if isinstance(doc, dict):
        for key, value in doc.items():
            if isinstance(value, list):
                kinds = list(dict.fromkeys(_rcl_type(v) for v in value))
                if len(kinds) > 1:
                    raise ValueError(
                        f"params file {os.fspath(path)}: {key}: a sequence of mixed types "
                        f"({' and '.join(kinds)}; rcl refuses it: write e.g. 1000.0, not 1000, "
                        "in a list of doubles)")
            _check_sequences(value, path)


def read_params_document(path: str | os.PathLike[str]) -> Any:
    """A params file as rcl reads it: the one reader's rules (a regular file, capped, safe
    YAML: :mod:`.safe_read`) with every scalar typed by :func:`rcl_scalar`.

    Raises:
        ValueError: one line naming the file (unreadable, not YAML, an empty value, a
            sequence of mixed types).
    """
    doc = read_yaml(path, "params file", scalar=_scalar_node)
    _check_sequences(doc, path)
    return doc


def _sections(doc: dict[Any, Any], prefix: str = "") -> list[tuple[str, str, Any]]:
    """``(node pattern, key as written, ros__parameters or None)`` for every node section,
    nested namespace keys (``/ns: {node: {ros__parameters: ...}}``) flattened as rcl does."""
    out: list[tuple[str, str, Any]] = []
    for key, value in doc.items():
        name = f"{prefix}/{str(key).strip('/')}"
        if isinstance(value, dict) and "ros__parameters" in value:
            out.append((name, str(key), value["ros__parameters"]))
        elif isinstance(value, dict) and any(isinstance(v, dict) for v in value.values()):
            out += _sections(value, name)
        else:
            out.append((name, str(key), None))  # malformed, reported if it is ours
    return out


def _flatten(values: dict[Any, Any], prefix: str = "") -> dict[str, Any]:
    """Nested parameter mappings as dotted names, as rcl reads them
    (``drift_map: {enabled: true}`` is ``drift_map.enabled``)."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def _pattern(name: str) -> re.Pattern[str]:
    """rcl's node-name wildcards: ``*`` is one name token, ``**`` any number of them."""
    parts = []
    for tok in name.strip("/").split("/"):
        parts.append("(?:/[^/]+)*" if tok == "**" else "/[^/]+" if tok == "*"
                     else "/" + re.escape(tok))
    return re.compile("".join(parts))


def unknown_names_text(names: list[str]) -> str:
    known = [*SPECS, *sorted(NODE_ONLY_PARAMS)]
    out = []
    for n in names:
        # The most similar known name, else one the unknown contains (``typo_tau``).
        close = difflib.get_close_matches(n, known, n=1) or [
            k for k in sorted(known, key=len, reverse=True) if len(k) >= 3 and k in n][:1]
        out.append(f"{n} (did you mean {close[0]}?)" if close else n)
    return ", ".join(out)


def load_params_yaml(
    path: str | os.PathLike[str],
    node_name: str = NODE_NAME,
    *,
    node_only: bool = False,
    require_section: bool = True,
) -> dict[str, Any]:
    """Read the ``ros__parameters`` of ``node_name`` from a ROS 2 params file.

    ``node_name`` is a bare name (``drift_observer``, in the root namespace) or a fully
    qualified one (``/bench1/drift_observer``). Sections are matched the way
    ``--ros-args --params-file`` matches them: ``drift_observer:`` and ``/drift_observer:``,
    nested namespace keys, and the wildcards ``*`` (one name) and ``**`` (any names), e.g.
    ``/**:``. A flat mapping of parameter names is accepted too.

    One rule for the node and the tools: an unknown name in *this node's* section (a key
    that names the node) is an error naming it and the closest known name, since a typo
    would otherwise be silently replaced by the default; unknown names in a wildcard section
    (``/**``, ``/bench1/*``) belong to other nodes and are ignored. Wildcard sections apply
    first, the node's own ones override them.

    Returns the :data:`PARAMS` values; the node-only names (:data:`NODE_ONLY_PARAMS`) are
    accepted and left out unless ``node_only`` (to write them back). Raises ``ValueError``
    with a one-line reason on unreadable or malformed files, unknown names, and, if
    ``require_section``, a file with no section for the node.
    """
    doc = read_params_document(path)  # regular file, capped, safe YAML, rcl's typing
    if not isinstance(doc, dict):
        raise ValueError(f"params file {path}: expected a mapping at the top level")
    fqn = "/" + node_name.strip("/")
    known = SPECS.keys() | NODE_ONLY_PARAMS
    found: dict[str, Any] = {}
    matching = [s for s in _sections(doc) if _pattern(s[0]).fullmatch(fqn)]
    if not matching and not any(isinstance(v, dict) for v in doc.values()):
        # A flat mapping of parameter values (no node sections, which are mappings).
        sections = [("", "", _flatten(doc))]
    else:
        for _, key, values in matching:
            if not isinstance(values, dict):
                raise ValueError(f"params file {path}: '{key}' has no ros__parameters mapping")
        shared = [s for s in matching if "*" in s[0].rsplit("/", 1)[-1]]
        own = [s for s in matching if s not in shared]
        for _, _, values in shared:  # other nodes' names are theirs
            found.update({k: v for k, v in _flatten(values).items() if k in known})
        sections = [(n, key, _flatten(values)) for n, key, values in own]
        if not matching and require_section:
            raise ValueError(
                f"params file {path}: no section for node '{node_name}' (or '/**')"
            )
    for _, key, values in sections:
        unknown = sorted(str(k) for k in values if str(k) not in known)
        if unknown:
            where = f" in section '{key}'" if key else ""
            raise ValueError(
                f"params file {path}: unknown parameter(s) {unknown_names_text(unknown)}{where}"
            )
        found.update({str(k): v for k, v in values.items()})
    keep = SPECS.keys() | (NODE_ONLY_PARAMS if node_only else frozenset())
    return {k: v for k, v in found.items() if k in keep}


def params_file_sections(path: str | os.PathLike[str], node_name: str
                         ) -> tuple[list[str], list[str]]:
    """``(the sections that apply to node_name, every section)`` of a params file, each as
    the fully qualified pattern rcl matches (``/**``, ``/bench1/drift_observer``), in file
    order. A file that cannot be read or parsed gives ``([], [])`` (reading it is
    :func:`load_params_yaml`'s job, which says why)."""
    try:
        doc = read_params_document(path)  # the same capped, safe reader
    except (ValueError, OSError):
        return [], []
    if not isinstance(doc, dict):
        return [], []
    fqn = "/" + node_name.strip("/")
    names = [name for name, _, _ in _sections(doc)]
    return [n for n in names if _pattern(n).fullmatch(fqn)], names


def wildcard_sections(path: str | os.PathLike[str]) -> list[tuple[str, dict[str, Any]]]:
    """``(pattern, dotted values)`` of every wildcard section of a params file (``/**``,
    ``/bench1/*``), read and typed as :func:`load_params_yaml` reads them. A file that cannot
    be read or parsed gives ``[]`` (:func:`load_params_yaml` says why)."""
    try:
        doc = read_params_document(path)
    except (ValueError, OSError):
        return []
    if not isinstance(doc, dict):
        return []
    return [(name, _flatten(values)) for name, _, values in _sections(doc)
            if isinstance(values, dict) and "*" in name.rsplit("/", 1)[-1]]


def write_params_yaml(
    path: str | os.PathLike[str], values: dict[str, Any], node_name: str = NODE_NAME
) -> None:
    """Write ``values`` as a ROS 2 params file the node (``--params-file``) and replay read.

    Dotted names are written nested, as ROS writes them (``drift_map.enabled`` as
    ``drift_map: {enabled: ...}``). Atomic: a reader sees the previous file or the complete
    new one.
    """
    nested: dict[str, Any] = {}
    for name, value in values.items():
        *groups, leaf = name.split(".")
        node = nested
        for g in groups:
            node = node.setdefault(g, {})
        node[leaf] = value
    doc = {node_name: {"ros__parameters": nested}}
    with atomic_file(path, suffix=".yaml") as tmp:
        tmp.write_text(dump_yaml(doc, sort_keys=False))


def write_params_file(
    path: str | os.PathLike[str],
    params: Params,
    node_only: dict[str, Any] | None = None,
    node_name: str = NODE_NAME,
) -> None:
    """Write the complete parameter set ``params`` (validated) as a params file, with the
    node-only values ``node_only`` (e.g. read from the input file) kept beside it.

    What the tools write: a file with every value they used, so a value of the input file
    (a timeout, ``state_file``, ``max_delay``) is not silently replaced by its default.
    """
    params.validate()
    extra = dict(node_only or {})
    bad = sorted(set(extra) - NODE_ONLY_PARAMS)
    if bad:
        raise ValueError(f"not node-only parameter(s): {', '.join(bad)}")
    write_params_yaml(path, {**params.as_dict(), **extra}, node_name)


# ----------------------------------------------------------------- the offline tools' plumbing


def param_values(
    path: str | os.PathLike[str] | None, **overrides: Any
) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(values, node-only values)`` given by the params file ``path`` (if any) with the
    ``overrides`` that are not None (command-line options) applied; defaults not filled in.

    What ``identify`` and ``tune`` start from: they fill in only what the file and the
    options leave open (e.g. ``a`` and ``tau`` identified from the bag), and write the
    node-only values back beside the result.
    """
    values = load_params_yaml(path, node_only=True) if path else {}
    node_only = {k: values.pop(k) for k in list(values) if k in NODE_ONLY_PARAMS}
    values.update({k: v for k, v in overrides.items() if v is not None})
    return values, node_only


def value_error(
    exc: ValueError, path: str | os.PathLike[str] | None, from_file: Mapping[str, Any]
) -> InputError:
    """A parameter value's rejection as an :class:`InputError`, naming the params file
    ``path`` when the rejected parameter (the message's first word) came from it."""
    text = str(exc)
    name = text.split(" ", 1)[0]
    if path is not None and name in from_file:
        return InputError(f"params file {os.fspath(path)}: {text}")
    return InputError(text)


def base_params(
    path: str | os.PathLike[str] | None, **overrides: Any
) -> tuple[Params, dict[str, Any]]:
    """``(Params, node-only values)`` from the params file ``path`` (or the defaults) with
    the ``overrides`` that are not None applied, validated.

    Raises:
        InputError: a value outside its domain (the message names the parameter).
    """
    values, node_only = param_values(path, **overrides)
    set_by_options = {k for k, v in overrides.items() if v is not None}
    try:
        return Params.create(**values), node_only
    except ValueError as exc:
        file_keys = {k: v for k, v in values.items() if k not in set_by_options}
        raise value_error(exc, path, file_keys) from None


def with_fit(base: Params, a: float, tau: float, scan_max_delay: float | None = None) -> Params:
    """``base`` with a fitted ``a`` and ``tau``; ``max_delay`` raised to hold ``tau`` when
    ``tau`` exceeds it, so the node and replay accept the result.

    ``max_delay`` becomes the delay range that was scanned (``scan_max_delay``) if that is a
    valid ``max_delay``, else ``tau`` itself.

    Raises:
        InputError: ``a`` or ``tau`` is not a valid parameter value (e.g. ``tau`` beyond any
            valid ``max_delay``); the message names the parameter.
    """
    try:
        if tau <= base.max_delay:
            return base.replace(a=a, tau=tau)
        try:
            return base.replace(a=a, tau=tau, max_delay=max(tau, scan_max_delay or 0.0))
        except ValueError:
            return base.replace(a=a, tau=tau, max_delay=tau)
    except ValueError as exc:
        raise InputError(str(exc)) from None

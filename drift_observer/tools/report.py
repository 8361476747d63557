"""What ``replay``, ``identify`` and ``tune`` print and write: strict JSON, params files.

* :func:`to_json`: one JSON object, strict RFC 8259. A number that is not finite (``inf``,
  ``nan``: an unbounded confidence measure, a statistic without data) has no JSON form; it
  is written as ``null`` and the field ``null_reasons`` (present only then) says why, keyed
  by the value's path (``"delay_contrast"``, ``"flat_range[1]"``, ``"curve[3].loglik"``).
* :func:`add_report_arguments`, :func:`check_report_output`, :func:`emit_report`: the
  ``--json``/``--out PARAMS.yaml`` handling that ``identify`` and ``tune`` share.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..core.params import Params
from ..io.outputs import check_output, file_with_suffix
from ..io.params_file import write_params_file

__all__ = ["PARAMS_SECTION", "add_report_arguments", "check_report_output", "emit_report",
           "to_json"]

_YAML_FILE = file_with_suffix(".yaml", ".yml")
#: The section the params files of ``identify``/``tune --out`` are written under.
PARAMS_SECTION = "/**"


def _params_file(path: Path) -> str | None:
    """What an ``--out`` params file may replace: a YAML file (``tune --params P --out P``),
    but not the metadata of a bag."""
    if path.name == "metadata.yaml" and any(path.parent.glob("*.mcap")):
        return "is the metadata of a rosbag2 bag"
    return _YAML_FILE(path)


def _clean(value: Any, path: str, nulls: dict[str, str], reasons: Mapping[str, str]) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _clean(v, f"{path}.{k}" if path else str(k), nulls, reasons)
                for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v, f"{path}[{i}]", nulls, reasons) for i, v in enumerate(value)]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        top = path.split(".")[0].split("[")[0]
        nulls[path] = reasons.get(path) or reasons.get(top) or f"not finite ({value!r})"
        return None
    return value


def to_json(payload: Mapping[str, Any], reasons: Mapping[str, str] | None = None) -> str:
    """``payload`` as one strict JSON object (no ``Infinity``/``NaN`` tokens).

    Non-finite numbers become ``null``; ``null_reasons`` maps each one's path to why: the
    entry of ``reasons`` for that path (or for its top-level field), else ``"not finite
    (inf)"`` and the like.
    """
    nulls: dict[str, str] = {}
    out = _clean(payload, "", nulls, reasons or {})
    if nulls:
        out["null_reasons"] = nulls
    return json.dumps(out, allow_nan=False)


def add_report_arguments(parser: argparse.ArgumentParser, out_help: str) -> None:
    """``--json`` and ``--out PARAMS.yaml``."""
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--out", metavar="PARAMS.yaml", help=out_help)


def check_report_output(args: argparse.Namespace, inputs: list[str | Path]) -> None:
    """Refuse ``--out`` before any work if it would overwrite an input or a non-params file
    (:func:`~drift_observer.io.outputs.check_output`); an existing params file is replaced."""
    if args.out:
        check_output(args.out, inputs, force=True, replaceable=_params_file)


def emit_report(
    args: argparse.Namespace,
    payload: dict[str, Any],
    text: str,
    params: Params,
    node_only: Mapping[str, Any],
    reasons: Mapping[str, str] | None = None,
) -> None:
    """Write ``--out`` (the complete parameter set ``params`` with the node-only values), then
    print ``payload`` as JSON (``--json``, with ``params_file`` and ``params`` when written)
    or the human-readable ``text``."""
    if args.out:
        # '/**', as config/drift_observer.yaml: the file applies to the node under any
        # namespace and name (launch namespace:=bench1, two_benches), not only /drift_observer.
        write_params_file(args.out, params, dict(node_only), node_name=PARAMS_SECTION)
    if args.json:
        out = dict(payload)
        if args.out:
            out["params_file"] = str(args.out)
            out["params"] = {**params.as_dict(), **node_only}
        print(to_json(out, reasons))
    else:
        print(text)
        if args.out:
            print(f"wrote {args.out}")

"""One owner per fact (docs/architecture.md, "Who owns which fact"): each test here fails when
a second module starts deciding a fact that has its owner.

Read from the sources (text and AST), so a lazy import or a copied helper counts too.
"""

from __future__ import annotations

import ast
import functools
import re
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parent.parent / "drift_observer"


@functools.cache
def _sources() -> dict[str, str]:
    return {str(p.relative_to(PKG)): p.read_text(encoding="utf-8")
            for p in sorted(PKG.rglob("*.py"))}


@functools.cache
def _tree(text: str) -> ast.Module:
    return ast.parse(text)


@functools.cache
def _code_lines(text: str) -> list[tuple[int, str]]:
    """Lines of code without comments and docstrings (a docstring may describe the rule)."""
    tree = _tree(text)
    doc_lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(
            node.value.value, str
        ):
            doc_lines.update(range(node.lineno, (node.end_lineno or node.lineno) + 1))
    return [(i, line.split("#", 1)[0]) for i, line in enumerate(text.splitlines(), 1)
            if i not in doc_lines]


def _offenders(pattern: str, owners: set[str]) -> list[str]:
    rx = re.compile(pattern)
    return [f"{name}:{i}: {line.strip()}" for name, text in _sources().items()
            if name not in owners for i, line in _code_lines(text) if rx.search(line)]


def _imports_of(names: set[str]) -> list[str]:
    """Modules that import one of ``names`` from the package (``from x import name``)."""
    found = []
    for name, text in _sources().items():
        for node in ast.walk(_tree(text)):
            if isinstance(node, ast.ImportFrom):
                found += [f"{name}: {a.name}" for a in node.names if a.name in names]
    return found


def _defined(names: set[str]) -> list[str]:
    """Where the package defines a function or class named one of ``names``."""
    found = []
    for name, text in _sources().items():
        for node in ast.walk(_tree(text)):
            if isinstance(node, ast.FunctionDef | ast.ClassDef) and node.name in names:
                found.append(f"{name}: {node.name}")
    return found


def test_topic_names_and_equality_belong_to_core_topics() -> None:
    """Qualifying a topic (``nox/model`` -> ``/nox/model``) and comparing two names with and
    without their leading ``/`` is core/topics.py's (``recorded_name``, ``same_topic``,
    ``bag_topic``). Node names (params files, the param client) are not topics."""
    owners = {"core/topics.py", "io/params_file.py", "ros/param_client.py"}
    assert _offenders(r'lstrip\("/"\)|startswith\("/"\)|endswith\("/"|f"/\{|"/" \+', owners) == []
    assert _defined({"same_topic", "recorded_name", "bag_topic"}) == [
        "core/topics.py: recorded_name", "core/topics.py: same_topic", "core/topics.py: bag_topic"
    ]


def test_the_missing_extra_message_belongs_to_errors() -> None:
    """Every optional import goes through ``errors.import_extra``: no other module spells the
    message, and matplotlib, dask and asammdf are imported only through it."""
    assert _offenders(r"pip install '", {"errors.py"}) == []
    direct = _offenders(r"^\s*(import|from) (matplotlib|dask|distributed|asammdf)\b", set())
    assert direct == [], "import these through errors.import_extra"


def test_which_reader_opens_which_file_belongs_to_the_registry() -> None:
    """io/formats.py decides a path's format; nobody else asks the suffix helpers."""
    users = [u for u in _imports_of({"is_mdf_path", "is_csv_path", "MDF_SUFFIXES",
                                     "CSV_SUFFIXES"}) if not u.startswith("io/formats.py")]
    assert users == []
    assert _defined({"format_of", "find_format", "open_recording"}) == [
        "io/formats.py: find_format", "io/formats.py: format_of", "io/formats.py: open_recording"
    ]


def test_opening_a_bag_input_belongs_to_tools_inputs() -> None:
    assert {d.split(":")[0] for d in _defined({"bag_input", "open_recording_as_bag",
                                               "input_bag"})} == {"tools/inputs.py"}


def test_the_output_replace_rule_belongs_to_outputs() -> None:
    """Whether an existing path may be replaced: io/outputs.py (``bag_content``) alone."""
    assert {d.split(":")[0] for d in _defined({"bag_content"})} == {"io/outputs.py"}
    assert _defined({"_not_a_bag", "not_a_bag"}) == []


def test_scenario_reading_has_one_lenient_reader() -> None:
    assert {d.split(":")[0] for d in _defined({"scenario_in"})} == {"tools/scenario.py"}
    readers = _offenders(r"custom_data\.get\(SCENARIO_KEY|custom_data\[SCENARIO_KEY\]",
                         {"tools/scenario.py", "io/bags.py", "io/bag_reader.py"})
    assert readers == []


def test_no_tool_builds_a_fake_namespace() -> None:
    """Typed options objects between tools (ParamOptions, FleetOptions), argparse only at
    the command line's edge."""
    assert _offenders(r"Namespace\(", set()) == []


def test_one_exception_to_text_rule() -> None:
    """``Type: message`` of an unexpected exception is errors.exception_text; the other
    formatters give the reason without the type on purpose (bags, mdf, the MCAP codec)."""
    pattern = r"type\((exc|e|err|error)\)\.__name__\}: \{"
    assert _offenders(pattern, {"errors.py"}) == []


@pytest.mark.parametrize("bar", [r"\\r", r"tqdm"])
def test_progress_bars_belong_to_tools_progress(bar: str) -> None:
    """One well-kept library (tqdm) draws every progress bar, through tools/progress.py."""
    pattern = r'"\\r(?!\\n)' if bar == r"\\r" else r"\btqdm\b"
    owners = {"tools/progress.py", "io/recording.py"}  # recording: a line break in a message
    assert _offenders(pattern, owners) == []


def test_a_refused_replacement_reads_the_same_everywhere() -> None:
    """Every "exists already" refusal says "(not replaced without --force)", whichever layer
    refuses (io/outputs.py, the bag, CSV and MDF writers). ``record`` has no --force: it
    always writes a new bag (io/live_bag.py says so)."""
    said = _offenders(r"exists already", {"io/live_bag.py"})
    assert len(said) >= 4
    assert [s for s in said if "exists already (not replaced without --force)" not in s] == []


def test_the_product_cites_no_design_file() -> None:
    """Users do not have the developers' DESIGN.md: the package and its docs cite the paper,
    the docs pages, or nothing."""
    docs = PKG.parent / "docs"
    texts = {**_sources(), **{f"docs/{p.name}": p.read_text(encoding="utf-8")
                              for p in sorted(docs.glob("*.md"))},
             "README.md": (PKG.parent / "README.md").read_text(encoding="utf-8")}
    assert [name for name, text in texts.items() if "DESIGN" in text] == []

"""The names ``fleet`` derives from a recording's or a group's name: the run bag
(``OUT/runs/<name>.replay``), the carried map (``OUT/maps/<name>.yaml``) and the worker's
scratch copy of a recording.

A derived name is a readable stem (the name's last characters, anything but letters, digits,
``.``, ``_`` and ``-`` written as ``_``, at most :data:`STEM_CHARS` of them) and a short hash
of the whole name (:data:`HASH_CHARS` hex digits of its SHA-256), so it

* stays far within every file system's limit on a name (255 bytes), whatever the input's
  name (a recording name of 255 characters, a folder path of 4000);
* is distinct for distinct names, also where a file system folds names together (case,
  ``/`` into ``_``, Unicode normalisation): the hash is of the exact name, in lower case hex;
* is the same in every run (``--resume`` finds what the interrupted run wrote).
"""

from __future__ import annotations

import hashlib
import re

__all__ = ["HASH_CHARS", "STEM_CHARS", "derived_name", "map_name", "run_name", "text_name"]

#: Characters of the readable part of a derived name.
STEM_CHARS = 60
#: Hex digits of the hash of the whole name.
HASH_CHARS = 12

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]")


def text_name(name: str) -> str:
    """``name`` as UTF-8 text: a file name's bytes that are not UTF-8 (Python's surrogate
    escapes, e.g. Latin-1 from an old bench PC's share) written as ``\\xNN``. What
    ``summary.csv`` holds for a name, and what ``--resume`` matches its rows by."""
    return name.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")


def derived_name(name: str) -> str:
    """``<stem>-<hash>``: at most ``STEM_CHARS + 1 + HASH_CHARS`` ASCII characters, distinct
    for distinct ``name`` (see the module docstring)."""
    digest = hashlib.sha256(name.encode("utf-8", "surrogateescape")).hexdigest()
    stem = _UNSAFE.sub("_", name)[-STEM_CHARS:].lstrip(".") or "_"
    return f"{stem}-{digest[:HASH_CHARS]}"


def run_name(recording: str) -> str:
    """The folder name of a recording's kept replay bag in ``OUT/runs``."""
    return f"{derived_name(recording)}.replay"


def map_name(group: str) -> str:
    """The file name of a group's carried map in ``OUT/maps``."""
    return f"{derived_name(group)}.yaml"

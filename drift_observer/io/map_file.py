"""Drift map files (docs/drift-map.md): ``replay --map-out`` / ``--map-in`` and the node's
``drift_map.file``, read through :mod:`safe_read` and written atomically.

The map itself (:class:`~drift_observer.core.drift_map.DriftMap`, its ``to_dict`` /
``from_dict``) is the core's; this module owns only the file: a regular file of at most
:data:`~drift_observer.io.safe_read.MAX_DOCUMENT_BYTES`, strict UTF-8, YAML under the caps
of :func:`~drift_observer.io.safe_read.parse_yaml`.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Sequence
from pathlib import Path

from ..core.drift_map import DEFAULT_VALUE_LIMIT, DriftMap, MapSettings
from ..core.pipeline import MapConfig
from ..errors import FileFormatError
from .atomic import named_os_error
from .safe_read import dump_yaml, read_yaml

__all__ = ["WHAT", "load_map", "load_map_yaml", "map_yaml_text", "save_map_yaml"]

#: How messages name a map file.
WHAT = "map file"
#: The first line of every map file this package writes.
HEADER = "# drift_observer operating-point drift map (docs/drift-map.md)\n"


def map_yaml_text(drift_map: DriftMap) -> str:
    """The text of a map file (:meth:`DriftMap.to_dict`; NaN as ``.nan``)."""
    return HEADER + dump_yaml(drift_map.to_dict(), sort_keys=False,
                               default_flow_style=None, width=120)


def save_map_yaml(path: str | os.PathLike[str], drift_map: DriftMap) -> None:
    """Write ``drift_map`` as a YAML map file.

    Atomic: written to a temporary file in the same directory, flushed to disk and renamed
    over ``path`` (``os.replace``), so a reader sees the old file or the complete new one.

    Raises:
        OSError: the file cannot be written (e.g. its directory does not exist).
    """
    target = Path(path)
    text = map_yaml_text(drift_map)
    directory = target.parent if str(target.parent) else Path(".")
    try:
        mode = stat.S_IMODE(os.stat(target).st_mode)
    except OSError:
        mode = 0o644
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, target)
    except OSError as exc:  # a full disk: named (the target, not the temporary)
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise named_os_error(exc, target, Path(tmp)) from None
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def load_map_yaml(
    path: str | os.PathLike[str],
    expected_speed_bp: Sequence[float] | None = None,
    expected_fuel_bp: Sequence[float] | None = None,
    settings: MapSettings | None = None,
    value_limit: float = DEFAULT_VALUE_LIMIT,
) -> DriftMap:
    """Read a YAML map file written by :func:`save_map_yaml` (or by hand, same keys); its
    values must lie within ``±value_limit`` (the valid_range span).

    Raises:
        InputError: not a regular file, missing, unreadable, too large, not UTF-8, not YAML
            (or past the parser's caps), not a map, another grid than expected, or corrupt;
            one line naming the file (a ``ValueError``).
    """
    data = read_yaml(path, WHAT)
    try:
        return DriftMap.from_dict(data, expected_speed_bp, expected_fuel_bp, settings,
                                  value_limit)
    except (ValueError, TypeError, OverflowError) as exc:
        raise FileFormatError(f"{WHAT} {os.fspath(path)}: {exc}") from None


def load_map(cfg: MapConfig, path: str | os.PathLike[str]) -> DriftMap:
    """A map file on the grid of ``cfg`` (its settings replaced by those of ``cfg``)."""
    return load_map_yaml(path, cfg.speed_breakpoints, cfg.fuel_breakpoints, cfg.settings,
                         cfg.value_limit)

"""The package's error types: a small hierarchy whose instances carry their exit code.

This module only defines the classes (standard library only, so :mod:`drift_observer.cli`
can import it before anything heavy). Each error's message is the one line a user reads; its
:attr:`~DriftObserverError.exit_code` (1 unless given) is what the command returns:
:func:`drift_observer.cli.main` prints ``drift-observer COMMAND: error: MESSAGE`` on stderr
and returns it (the node's own entry point, ``drift_observer_node``, does the same for a
:class:`CliError`). ``cli`` reports a plain ``ValueError`` or ``OSError`` the same way with
exit 1; anything else keeps its traceback.

* :class:`DriftObserverError`: the base of every error the package raises on purpose.
* :class:`InputError`: bad input, a value out of its domain, a missing file. Also a
  ``ValueError``, so the estimator's argument checks (documented as ``ValueError``) and these
  are caught alike. Modules derive their own (``tune.TuningError``, ``identify``'s,
  ``persistence.StateFileBusy``, ``safe_read.FileMissing``, ...).
* :class:`FileFormatError` (an :class:`InputError`): a file that cannot be read as what it
  should be (bag, recording, map, params file); ``bags.BagError``,
  ``recording.RecordingError`` and ``safe_read``'s file-type errors derive from it.
* :class:`OutputError`: an output that may not or cannot be written.
* :class:`CliError`: a failure of a command as invoked (a bad argument, ROS arguments, a
  parameter the remote node rejects), usually with its own exit code (2 for usage).
* :class:`MissingExtraError`: an optional extra that is not installed (exit 1);
  :func:`import_extra` is the one way every layer imports an optional library, so the
  message is always ``WHAT needs LIBRARY: pip install 'drift_observer[EXTRA]'``.

It also holds the two rules every layer shares: :func:`import_extra` and
:func:`exception_text`, an unexpected exception as one line of text (``Type: message``).
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = [
    "CliError",
    "DriftObserverError",
    "FileFormatError",
    "InputError",
    "MissingExtraError",
    "OutputError",
    "exception_text",
    "import_extra",
    "missing_extra_text",
]


class DriftObserverError(Exception):
    """Base of every error the package raises on purpose; ``exit_code`` for the CLI."""

    exit_code: int = 1

    def __init__(self, message: str, exit_code: int | None = None) -> None:
        super().__init__(message)
        if exit_code is not None:
            self.exit_code = exit_code


class InputError(DriftObserverError, ValueError):
    """Bad input: a value out of its domain, data that cannot be used, a missing file."""


class FileFormatError(InputError):
    """A file that cannot be read as what it should be: bag, recording, map, params file."""


class OutputError(DriftObserverError):
    """An output that may not or cannot be written (e.g. it would overwrite the input)."""


class CliError(DriftObserverError):
    """A user-facing failure of a command: bad argument, rejected parameter, exit code."""


class MissingExtraError(DriftObserverError):
    """An optional extra (``plot``, ``fleet``, ``mdf``) that is not installed."""


def import_extra(module: str, extra: str, what: str, library: str | None = None) -> ModuleType:
    """``module`` imported, or :class:`MissingExtraError` with the one message of a missing
    extra: ``WHAT needs LIBRARY: pip install 'drift_observer[EXTRA]'``.

    Args:
        module: the module to import (``matplotlib``, ``distributed``, ``dask``).
        extra: the name of the extra in setup.py's ``extras_require`` that installs it.
        what: the feature that needs it, as the message's subject (``plotting``, ``fleet``).
        library: how the message names the library (default: ``module``).
    """
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtraError(missing_extra_text(module, extra, what, library)) from None


def missing_extra_text(module: str, extra: str, what: str, library: str | None = None) -> str:
    """The message of a missing extra (:func:`import_extra`)."""
    return f"{what} needs {library or module}: pip install 'drift_observer[{extra}]'"


def exception_text(exc: BaseException) -> str:
    """An unexpected exception as one line: ``Type: message`` (``Type`` alone when it has no
    message); line breaks of the message become spaces."""
    text = " ".join(str(exc).splitlines())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__

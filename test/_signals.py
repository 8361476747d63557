"""How a test starts a child it will signal (issue 15 item 10).

A test suite started with ``nohup make test &`` (or from a non-interactive shell, ``... &``)
runs with SIGHUP and SIGINT ignored, and children inherit that. A command that honours the
convention (Python's own SIGINT rule, the atomic writes' SIGHUP guard) then rightly ignores
them. A test that sends SIGINT or SIGHUP to a child means "Ctrl-C / a closed terminal in an
interactive shell", so it starts the child as that shell would: :func:`as_from_a_terminal`.
:func:`as_under_nohup` starts it the other way round, for the tests of that case."""

from __future__ import annotations

import signal


def as_from_a_terminal() -> None:
    """``preexec_fn``: SIGINT and SIGHUP at their default (an interactive shell's child)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGHUP, signal.SIG_DFL)


def as_under_nohup() -> None:
    """``preexec_fn``: SIGINT and SIGHUP ignored (``nohup cmd &`` in a script)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)

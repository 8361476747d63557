"""matplotlib's pyplot with the Agg backend (files only, no display), the ``plot`` extra:
imported through :func:`~drift_observer.errors.import_extra` (one line when it is missing).

It also owns what the figures may draw of a user's text (recording, channel, group names,
units, ``--title``): :func:`drawable` keeps the characters the figures' fonts have (DejaVu
Sans, which ships with matplotlib, and, when installed, a CJK font matplotlib falls back
to), replaces the others with U+FFFD and escapes ``$`` (no mathtext from a name);
:func:`quiet_glyphs` (round a figure's layout) and :func:`save_png` (which writes it) keep
matplotlib's "Glyph ... missing from font" warnings off the terminal (issue 27 item 7).
"""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from ..errors import import_extra
from ..io.atomic import atomic_file

__all__ = ["FONTS", "REPLACEMENT", "drawable", "matplotlib_module", "pyplot", "quiet_glyphs",
           "save_png"]

#: The figures' fonts, in matplotlib's fallback order: DejaVu Sans (ships with matplotlib;
#: Latin, Greek, Cyrillic, symbols, some emoji) and, if installed, fonts with CJK.
FONTS = ("DejaVu Sans", "Noto Sans CJK JP", "Noto Sans CJK SC", "Source Han Sans",
         "WenQuanYi Zen Hei", "Droid Sans Fallback")
#: What a character no font has is drawn as.
REPLACEMENT = "\N{REPLACEMENT CHARACTER}"
#: Longest user text drawn (a 255-character name would fill the figure); cut with "…".
MAX_TEXT = 80


def pyplot(what: str) -> Any:
    """``matplotlib.pyplot`` on the Agg backend; ``what`` names the feature in the message of
    a missing extra (:class:`~drift_observer.errors.MissingExtraError`)."""
    matplotlib = import_extra("matplotlib", "plot", what)
    matplotlib.use("Agg", force=True)
    plt = import_extra("matplotlib.pyplot", "plot", what, "matplotlib")
    families = [name for name, _ in _fonts()]
    if len(families) > 1:  # a CJK font is installed: matplotlib falls back to it per glyph
        plt.rcParams["font.family"] = families
    return plt


def matplotlib_module(name: str) -> Any:
    """A module of matplotlib (``matplotlib.lines``), through the ``plot`` extra."""
    return import_extra(name, "plot", "plotting", "matplotlib")


@functools.lru_cache(maxsize=1)
def _fonts() -> tuple[tuple[str, str], ...]:
    """(family, file) of the installed :data:`FONTS` (DejaVu Sans always: it ships with
    matplotlib)."""
    font_manager = matplotlib_module("matplotlib.font_manager")
    installed = {f.name for f in font_manager.fontManager.ttflist}
    found = []
    for name in FONTS:
        if name in installed:
            prop = font_manager.FontProperties(family=name)
            found.append((name, str(font_manager.findfont(prop, fallback_to_default=False))))
    return tuple(found)


@functools.lru_cache(maxsize=1)
def _charset() -> frozenset[int]:
    """Code points some figure font has a glyph for."""
    ft2font = matplotlib_module("matplotlib.ft2font")
    points: set[int] = set()
    for _, path in _fonts():
        if os.path.isfile(path):
            points |= set(ft2font.FT2Font(path).get_charmap())
    return frozenset(points)


def drawable(text: str, max_len: int = MAX_TEXT) -> str:
    """``text`` as the figures can draw it: characters no figure font has (and control
    characters) replaced by :data:`REPLACEMENT`, ``$`` escaped (a name is never mathtext),
    at most ``max_len`` characters (cut with "…")."""
    chars = _charset()
    if len(text) > max_len:
        text = text[: max_len - 1] + "…"
    out = []
    for ch in text:
        if ch == "$":
            out.append(r"\$")
        elif ch == "\n" or (ch.isprintable() and (ch == " " or ord(ch) in chars)):
            out.append(ch)
        else:
            out.append(REPLACEMENT)
    return "".join(out)


@contextmanager
def quiet_glyphs() -> Iterator[None]:
    """matplotlib's "Glyph ... missing from font(s)" warnings are not shown (a character
    :func:`drawable` did not see, e.g. in a tick label, is drawn as a box, silently)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"(?s).*Glyph .* missing from")
        yield


def save_png(plt: Any, fig: Any, out: str | os.PathLike[str], dpi: int) -> None:
    """Write ``fig`` into ``out`` (PNG, atomically) and close it."""
    try:
        with quiet_glyphs(), atomic_file(out, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=dpi, format="png")
    finally:
        plt.close(fig)

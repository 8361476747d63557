"""The docs' figures (issue 26 item 8): every image the README and docs/*.md show exists and
is a valid PNG, and ``make docs-figures`` makes each of them again with the package's own
commands on its built-in synthetic benches (no real recording, nothing outside the
repository)."""

from __future__ import annotations

import re
import shlex
import struct
import zlib
from pathlib import Path

import pytest

from drift_observer.cli import COMMANDS, parse_arguments

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: ``![alt](path)`` and ``<img src="path">`` (a link to an image is not shown).
IMAGE = re.compile(r"!\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)|<img\s[^>]*src=\"([^\"]+)\"")


def _shown() -> dict[Path, list[str]]:
    """Image file -> the pages that show it (local images only)."""
    out: dict[Path, list[str]] = {}
    for page in PAGES:
        for m in IMAGE.finditer(page.read_text(encoding="utf-8")):
            ref = m.group(1) or m.group(2)
            if re.match(r"[a-z]+://", ref):
                continue
            path = (page.parent / ref.split("#")[0]).resolve()
            out.setdefault(path, []).append(page.name)
    return out


def _png_size(data: bytes) -> tuple[int, int]:
    """Width and height of a PNG, after checking its signature and every chunk's CRC up to
    IEND (a truncated or corrupt file fails)."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG signature"
    pos, size, kinds = 8, (0, 0), []
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        (crc,) = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])
        assert zlib.crc32(kind + body) == crc, f"bad CRC in chunk {kind!r}"
        kinds.append(kind)
        if kind == b"IHDR":
            size = struct.unpack(">II", body[:8])
        pos += 12 + n
        if kind == b"IEND":
            break
    assert kinds[0] == b"IHDR" and kinds[-1] == b"IEND" and b"IDAT" in kinds, kinds
    return size


def _recipe() -> list[str]:
    """The command lines of ``make docs-figures`` (continuation lines joined)."""
    text = (ROOT / "Makefile").read_text(encoding="utf-8")
    m = re.search(r"^docs-figures:.*\n((?:\t.*\n?)+)", text, re.M)
    assert m, "the Makefile has no docs-figures target"
    joined = re.sub(r"\\\n\s*", "", m.group(1))
    return [line.strip() for line in joined.splitlines() if line.strip()]


def test_the_docs_show_images() -> None:
    shown = _shown()
    assert ROOT / "docs" / "demo.png" in shown and ROOT / "docs" / "fleet.png" in shown


@pytest.mark.parametrize("image", sorted(_shown()), ids=lambda p: p.name)
def test_every_image_the_docs_show_exists_and_is_a_valid_png(image: Path) -> None:
    assert image.is_file(), f"{image} (shown by {_shown()[image]}) does not exist"
    width, height = _png_size(image.read_bytes())
    assert width >= 600 and height >= 400, (width, height)


def test_make_docs_figures_makes_every_image_the_docs_show() -> None:
    """Each image shown is the destination of the recipe, which writes nothing else into
    docs/ and runs only the package's commands (and rm/mkdir/cp), inside the repository."""
    lines = _recipe()
    made = set()
    for line in lines:
        argv = shlex.split(line)
        assert argv[0] in {"rm", "mkdir", "cp", "$(VENV)/bin/drift-observer"} or \
            argv[:3] == ["rm", "-rf", "$(FIGURES)"], line
        if argv[0] == "cp":
            assert argv[-1].startswith("docs/"), line
            made.add((ROOT / argv[-1]).resolve())
        assert "/work" not in line and not any(a.startswith("/") for a in argv), line
    assert made == set(_shown())


def test_the_recipes_commands_are_valid_command_lines() -> None:
    """Every ``drift-observer`` line of the recipe parses (no typo waits for the next run)."""
    runs = [shlex.split(x)[1:] for x in _recipe() if x.startswith("$(VENV)/bin/drift-observer")]
    assert [r[0] for r in runs] == ["demo", "synth", "fleet"]
    for argv in runs:
        assert argv[0] in COMMANDS
        args = [a.replace("$(FIGURES)", "build/docs-figures") for a in argv[1:]]
        _, ns = parse_arguments(argv[0], args)
        if argv[0] == "demo":
            assert ns.offline_only and ns.no_map  # no DDS, only the figure the docs show

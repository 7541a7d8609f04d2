"""Docstrings and comments in ``stereo/`` give reasons, not measured figures.

A figure measured on a pair (an NMAD in m, a wall time in s, a peak in MB)
goes stale with the next change to the code; the bench scripts write such
figures, with the commit and machine that made them, to ``BENCHMARKS.md``,
and a docstring names the script and pair that decide a choice. History
("0.60 -> 0.55") belongs in commit messages. This test fails, naming the file
and line, when a docstring or comment quotes a pair or scene name near a
number with a unit, or an arrow between two numbers.
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "stereo"

# The pairs and scenes the bench scripts measure on.
NAMES = r"(?:hills|urban|quick|pl[eé]iades|motorcycle|mountain|triplets?)"
# A number with a unit of a measured figure: metres, pixels, percent, seconds, memory, image size.
FIGURE = r"(?<![\w.])\d+(?:\.\d+)?\s?(?:m|px|%|s|ms|MB|GB|MP|Mpx)(?![\w])"
# How far apart (characters, whitespace folded) a name and a figure may be to count as a quoted result.
NEAR = 60
NAME_NEAR_FIGURE = re.compile(rf"\b{NAMES}\b.{{0,{NEAR}}}{FIGURE}|{FIGURE}.{{0,{NEAR}}}\b{NAMES}\b",
                              re.IGNORECASE | re.DOTALL)
# Before/after history: a number, an arrow, a number ("0.60 -> 0.55", "15 s → 13 s").
ARROW = re.compile(r"\d(?:\.\d+)?\s?%?\s?(?:[a-zA-Z]{1,3}\s?)?(?:->|→|=>)\s*[-+]?\.?\d")


def figures_in(text: str) -> list[int]:
    """Offsets in ``text`` where a measured figure is quoted."""
    return [m.start() for pattern in (NAME_NEAR_FIGURE, ARROW) for m in pattern.finditer(text)]


def _docstrings(tree: ast.AST):
    """(first line, text) of every docstring and bare string statement."""
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        for statement in body if isinstance(body, list) else []:
            if (isinstance(statement, ast.Expr) and isinstance(statement.value, ast.Constant)
                    and isinstance(statement.value.value, str)):
                yield statement.lineno, statement.value.value


def _comment_blocks(source: str):
    """(first line, text) of each run of comments on consecutive lines."""
    block, first, last = [], None, None
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type != tokenize.COMMENT:
            continue
        line = token.start[0]
        if block and line != last + 1:
            yield first, "\n".join(block)
            block = []
        if not block:
            first = line
        block.append(token.string.lstrip("#"))
        last = line
    if block:
        yield first, "\n".join(block)


def offending_lines(path: Path) -> list[str]:
    """"file:line: text" for each docstring or comment line of ``path`` that quotes a figure."""
    source = path.read_text(encoding="utf-8")
    found = []
    for first, text in [*_docstrings(ast.parse(source)), *_comment_blocks(source)]:
        for offset in sorted(set(figures_in(text))):
            line = first + text.count("\n", 0, offset)
            excerpt = text[offset:offset + 80].replace("\n", " ")
            found.append(f"{path.relative_to(PACKAGE.parent)}:{line}: {excerpt}")
    return found


@pytest.mark.parametrize("text", [
    "On urban the NMAD is 0.486 m against 0.60 m before.",
    "hills runs in 4.2 s",
    "the Pleiades pair peaks at 640 MB in a worker",
    "37 % of the motorcycle's pixels",
    "the threshold went from 0.60 -> 0.55",
    "15.0 s → 13.3 s",
])
def test_the_detector_finds_a_figure(text):
    assert figures_in(text)


@pytest.mark.parametrize("text", [
    "threshold in px, the largest residual kept",
    "uv: (N, 2) array of pixel positions",
    "002 eq. (8): the fundamental matrix from two cameras",
    "chosen on `scripts/bench_run.py`'s pairs (hills, urban); its figures are in BENCHMARKS.md",
    "the window's size: the urban pair decides it (scripts/bench_run.py)",
    "x -> y maps a point to its line",
    "resolution: the cell size in m",
])
def test_the_detector_passes_plain_text(text):
    assert not figures_in(text)


def test_no_measured_figures_in_docstrings_or_comments():
    found = [line for path in sorted(PACKAGE.rglob("*.py")) for line in offending_lines(path)]
    assert not found, ("docstrings and comments quote measured figures (put them in BENCHMARKS.md through the "
                       "bench scripts; keep the reason and name the script and pair):\n" + "\n".join(found))

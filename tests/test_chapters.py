"""The chapters as a student reads them, checked without executing anything.

- No development history or machine detail in the prose: words that belong to how the book was
  made ("issue", "session", "our earlier run", ...) and machine paths fail.
- No number typed into markdown that a run could change. A number in prose must be maths
  (``$...$``), inline code, a constant that a code cell of the same notebook sets (its literal
  appears in the code), a number the report itself states, a figure/section/equation/chapter
  reference, a year, or one of a few structural constants (C_max = 100, the 200-step horizon).
  Run-dependent numbers are printed by cells instead.
- Each chapter's title names the report's figure it reproduces, in the report's numbering
  (Figure 1-5 or Algorithm 1), or says plainly that the report does not have it.
- Every figure a notebook saves goes through :func:`pppo_lite.plots.save_figure`, which writes
  SVG and a PNG of at least 150 dpi (tested in ``tests/test_plots.py``).
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
SOLUTIONS = sorted((ROOT / "notebooks" / "solutions").glob("[0-9][0-9]_*.ipynb"))
REPORT = ROOT.parent / "shared" / "seed" / "report.md"

FORBIDDEN = [
    r"\bissues?\b", r"\bsessions?\b", r"preset history", r"\bour earlier\b", r"previous preset",
    r"\bour (?:full |book |earlier |short )?runs?\b", r"\bbook run\b", r"\bthis afternoon\b",
    r"/work\b", r"/tmp\b", r"/root\b", r"/home\b",
]

# Structural constants every chapter may name: 0, 1, 2, the report's 5 episodes and 5 seeds,
# C_max = 100, the 200-step horizon, 175 (the report's "solved" reward).
ALLOWED = {0.0, 1.0, 2.0, 5.0, 100.0, 200.0, 175.0}
# A number right after one of these words is a reference, not a result.
REFERENCE_WORDS = ("figure", "figures", "fig", "section", "sections", "eq", "eqs", "equation",
                   "equations", "algorithm", "appendix", "chapter", "chapters", "notebook",
                   "notebooks", "definition", "exercise", "exercises", "part", "parts", "and",
                   "table", "step", "level")

_NUMBER = re.compile(r"(?:(?<![\w.\-/–])|(?<=\d[-–]))(\d+(?:[,_]\d{3})*(?:\.\d+)?(?:[eE][-+]?\d+)?)(?![\w/])")
# the allowed unit suffixes after a number: 60k, 5%, 1.5x are still numbers
_NUMBER_K = re.compile(r"(?:(?<![\w.\-/–])|(?<=\d[-–]))(\d+(?:\.\d+)?)k\b")


def _cells(path: Path):
    return json.loads(path.read_text())["cells"]


def _source(cell) -> str:
    src = cell["source"]
    return "".join(src) if isinstance(src, list) else src


def _value(token: str) -> float:
    return float(token.replace(",", "").replace("_", ""))


def _code_numbers(cells) -> set[float]:
    """Every numeric literal of the notebook's code cells (and 1e-3 style forms)."""
    out: set[float] = set()
    for c in cells:
        if c["cell_type"] != "code":
            continue
        # comments are prose too: a number typed there explains nothing
        src = re.sub(r"#[^\n]*", "", _source(c))
        for tok in re.findall(r"(?<![\w.])(\d[\d_]*(?:\.\d+)?(?:[eE][-+]?\d+)?)", src):
            out.add(_value(tok))
        for tok in re.findall(r"(?<![\w.])(\d[\d_]*(?:\.\d+)?)", src):
            out.add(_value(tok))
    return out


def _report_numbers() -> set[float]:
    text = REPORT.read_text() if REPORT.exists() else ""
    # the timeline table of Appendix A (dates) is not a statement of the report
    text = re.split(r"Week\s+Sergei", text)[0] + text.split("## B Interim")[-1]
    text = re.sub(r"\(\d+(?:;\s*\d+)*\)", " ", text)            # citations "(7)", "(6; 7)"
    return {_value(t) for t in re.findall(r"(?<![\w.])(\d+(?:\.\d+)?)", text)}


def _prose(text: str) -> str:
    """Markdown with maths, inline code, links' targets and HTML tags removed."""
    text = re.sub(r"\$\$.*?\$\$", " ", text, flags=re.S)
    text = re.sub(r"(?<!\\)\$.*?(?<!\\)\$", " ", text, flags=re.S)
    text = re.sub(r"```.*?```", " ", text, flags=re.S)
    text = re.sub(r"`[^`]*`", " ", text)
    text = re.sub(r"\]\([^)]*\)", "]", text)
    text = re.sub(r"<[^>]+>", " ", text)
    # list markers ("1. ", "2) ") and headings' numbers are structure
    text = re.sub(r"(?m)^\s*\d+[.)]\s", " ", text)
    return text


def _tags(cells) -> set[str]:
    tags = set()
    for c in cells:
        if c["cell_type"] == "markdown":
            tags |= set(re.findall(r"\\tag\{([^}]*)\}", _source(c)))
    return tags


def typed_numbers(path: Path) -> list[str]:
    """The numbers of ``path``'s markdown that no allowed source explains, with context."""
    cells = _cells(path)
    allowed = ALLOWED | _code_numbers(cells) | _report_numbers()
    tags = _tags(cells)
    hits = []
    for c in cells:
        if c["cell_type"] != "markdown":
            continue
        prose = _prose(_source(c))
        for m in list(_NUMBER.finditer(prose)) + list(_NUMBER_K.finditer(prose)):
            tok = m.group(1)
            before = prose[max(0, m.start() - 24):m.start()]
            word = re.findall(r"([A-Za-z]+)\.?\s*\(?$", before)
            if word and word[-1].lower() in REFERENCE_WORDS:
                continue
            if re.search(r"\(\s*$", before) and tok in tags:          # "(3.3)": an equation
                continue
            value = _value(tok)
            if m.re is _NUMBER_K:
                value *= 1000
            if value in allowed or (value.is_integer() and 1990 <= value <= 2030):
                continue
            hits.append(f"{path.name}: {tok!r} in ...{prose[max(0, m.start() - 40):m.end() + 30]!r}")
    return hits


def forbidden_words(path: Path) -> list[str]:
    hits = []
    for c in _cells(path):
        if c["cell_type"] != "markdown":
            continue
        text = _source(c)
        for pat in FORBIDDEN:
            for m in re.finditer(pat, text, flags=re.I):
                hits.append(f"{path.name}: {m.group(0)!r} in ...{text[max(0, m.start() - 40):m.end() + 30]!r}")
    return hits


TITLE = re.compile(r"^#\s+(?:(?:Figures?\s+[1-5](?:\s*\((?:left|right)\))?(?:\s*(?:,|and)\s*[1-5]"
                   r"(?:\s*\((?:left|right)\))?)*|Algorithm 1)(?:\s+and\s+(?:Figure\s+[1-5]|Algorithm 1))?"
                   r"|A figure the report does not have)\s*[:.]", re.I)


def title_problem(path: Path) -> str | None:
    first = _source(_cells(path)[0]).splitlines()[0]
    if not TITLE.match(first):
        return f"{path.name}: the title {first!r} names no figure of the report"
    bad = re.findall(r"Fig(?:ure)?s?\.?\s*(\d+[a-z]?)", first)
    if any(not re.fullmatch(r"[1-5]", b) for b in bad):
        return f"{path.name}: the title {first!r} names a figure the report does not have"
    return None


ALL = NOTEBOOKS + SOLUTIONS


def test_there_are_chapters_and_a_report():
    assert len(NOTEBOOKS) >= 9
    assert REPORT.exists() or pytest.skip("the report is not next to the checkout")


@pytest.mark.parametrize("path", ALL, ids=lambda p: p.name)
def test_no_development_words_or_machine_paths(path):
    assert forbidden_words(path) == []


@pytest.mark.parametrize("path", ALL, ids=lambda p: p.name)
def test_no_typed_run_numbers_in_markdown(path):
    if not REPORT.exists():
        pytest.skip("the report is not next to the checkout")
    assert typed_numbers(path) == []


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_title_names_a_figure_of_the_report(path):
    assert title_problem(path) is None


@pytest.mark.parametrize("path", ALL, ids=lambda p: p.name)
def test_figures_are_saved_through_the_helper(path):
    """Every ``savefig`` goes through plots.save_figure (SVG + PNG at >= 150 dpi)."""
    for c in _cells(path):
        if c["cell_type"] == "code":
            assert ".savefig(" not in _source(c), f"{path.name}: use plots.save_figure"


def test_the_checks_catch_what_they_should(tmp_path):
    """The detectors themselves: a typed result, a forbidden word and a wrong title are found,
    and the allowed forms are not."""
    nb = {"cells": [
        {"cell_type": "markdown", "source": "# Figure 6: a figure of our own"},
        {"cell_type": "code", "source": "N = 60\nLR = 1e-3\n"},
        {"cell_type": "markdown", "source": "The correlation was 0.71 in this session.\n"
                                            "With 60 episodes and a step of 0.001 (Section 3.2, "
                                            "Eq. (P2), Figure 5), C_max = 100, in 2019; "
                                            "$x = 0.37$ and `max_kl=0.03`.\n\n$$a \\tag{P2}$$"},
    ]}
    p = tmp_path / "06_x.ipynb"
    p.write_text(json.dumps(nb))
    hits = typed_numbers(p)
    assert len(hits) == 1 and "0.71" in hits[0]
    assert any("session" in h for h in forbidden_words(p))
    assert title_problem(p) is not None
    nb["cells"][0]["source"] = "# Figure 3 (left) and Algorithm 1: ok"
    p.write_text(json.dumps(nb))
    assert title_problem(p) is None
    nb["cells"][0]["source"] = "# A figure the report does not have: the LP"
    p.write_text(json.dumps(nb))
    assert title_problem(p) is None

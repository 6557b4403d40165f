"""Tests of the book builder (execution, cache, site) and the command line around it.

The notebooks here are tiny (no torch in their kernels) so that each site build takes seconds;
the real book is checked in a browser by ``tests/test_book_browser.py``.
"""
import re

import nbformat
import pytest

from pppo_lite import book
from pppo_lite.book import build_book, clean_outputs, resolve_budget
from pppo_lite.cli import main


def _write(path, title, *sources):
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_markdown_cell(title)] +
                                  [nbformat.v4.new_code_cell(s) for s in sources])
    nb.metadata.kernelspec = {"display_name": "Python 3", "language": "python", "name": "python3"}
    nbformat.write(nb, path)


# Each run of this cell appends a line to runs.txt in the notebook's folder (the working
# directory), so a test can count executions.
_COUNT = "open('runs.txt', 'a').write('{name}\\n')"
_ENV = "import os\nprint('budget', os.environ['PPPO_LITE_BUDGET'], 'cwd', os.path.basename(os.getcwd()))"


def _runs(nbs):
    path = nbs / "runs.txt"
    return path.read_text().split() if path.exists() else []


@pytest.fixture
def site(tmp_path):
    nbs = tmp_path / "notebooks"
    nbs.mkdir()
    _write(nbs / "01_ok.ipynb", "# First chapter\n\nInline $x^2$ and\n\n$$a = b \\tag{1}$$",
           _COUNT.format(name="01"), _ENV)
    _write(nbs / "02_two.ipynb", "# Second chapter", _COUNT.format(name="02"))
    return nbs, tmp_path / "book", tmp_path / "figs"


def test_book_builds_a_site_with_navigation_budget_line_and_offline_maths(site, capsys):
    nbs, out, figs = site
    # conftest.py sets MPLBACKEND=Agg for the tests; the book's kernels still show figures
    _write(nbs / "03_plot.ipynb", "# Plot",
           "import matplotlib.pyplot as plt\nplt.plot([0, 1])\nplt.show()")
    assert build_book(nbs, out, figs, timeout=60, budget="test") == 0
    assert "[1/3] 01_ok.ipynb ... ok" in capsys.readouterr().out
    assert re.search(r'<img [^>]*src="_images/[^"]+\.png"', (out / "03_plot.html").read_text())
    page = (out / "01_ok.html").read_text()
    assert "budget test cwd notebooks" in page  # budget and working directory reached the kernel
    assert 'href="02_two.html"' in page and 'href="index.html"' in page  # next, sidebar
    assert "TEST BUDGET" in page and "run time" in page and "executed" in page
    assert "_sources/01_ok.ipynb" in page  # the download button
    assert (out / "_sources" / "01_ok.ipynb").exists()
    assert (out / "search.html").exists() and (out / "searchindex.js").exists()
    assert 'src="_static/mathjax/tex-chtml.js' in page
    assert (out / "_static" / "mathjax" / "tex-chtml.js").exists()
    front = (out / "index.html").read_text()
    assert "TEST BUDGET" in front and "01_ok.html" in front and "02_two.html" in front
    for html in out.glob("*.html"):
        text = html.read_text()
        # no script, style sheet, font or image from the web (links a reader clicks are fine)
        loads = re.findall(r'<(?:script|link|img|iframe|source)\b[^>]*>', text)
        scripts = re.findall(r'<script\b[^>]*>(.*?)</script>', text, flags=re.S)
        assert not [t for t in loads + scripts if re.search(r'(?:https?:)?//[a-z0-9.-]+\.[a-z]', t)], \
            html.name


def test_book_caches_unchanged_chapters_and_only_keeps_the_rest(site, capsys, monkeypatch):
    nbs, out, figs = site
    cells: dict = {}                     # each executed chapter's code cells, timed
    assert build_book(nbs, out, figs, timeout=60, budget="test", cell_seconds=cells) == 0
    assert sorted(_runs(nbs)) == ["01", "02"]
    assert [(i, line) for i, line, _ in cells["01_ok"]] == [
        (1, "open('runs.txt', 'a').write('01\\n')"), (2, "import os")]
    assert [i for i, _, _ in cells["02_two"]] == [1]
    assert all(0 < t < 60 for c in cells.values() for _, _, t in c)
    cells.clear()
    assert build_book(nbs, out, figs, timeout=60, budget="test", cell_seconds=cells) == 0
    assert sorted(_runs(nbs)) == ["01", "02"]  # nothing re-executed
    assert cells == {}                   # and nothing timed
    assert capsys.readouterr().out.count("cached (ran") == 2
    # a prose edit shows without a re-run; a code edit re-runs that chapter only
    _write(nbs / "02_two.ipynb", "# Second chapter, revised", _COUNT.format(name="02"))
    assert build_book(nbs, out, figs, timeout=60, budget="test") == 0
    assert sorted(_runs(nbs)) == ["01", "02"]
    assert "Second chapter, revised" in (out / "02_two.html").read_text()
    _write(nbs / "02_two.ipynb", "# Second chapter", _COUNT.format(name="02"), "y = 2")
    assert build_book(nbs, out, figs, timeout=60, budget="test") == 0
    assert sorted(_runs(nbs)) == ["01", "02", "02"]
    # another budget is another key
    assert build_book(nbs, out, figs, timeout=60, budget="full", only=["01"]) == 0
    assert sorted(_runs(nbs)) == ["01", "01", "02", "02"]
    # --only rebuilt 01 and kept 02 (and the index lists both, each with its own budget)
    front = (out / "index.html").read_text()
    assert "01_ok.html" in front and "02_two.html" in front
    assert "TEST BUDGET" not in (out / "01_ok.html").read_text()
    assert "TEST BUDGET" in (out / "02_two.html").read_text()
    assert "TEST BUDGET" in front  # one chapter of the site is still a test-budget one
    # PPPO_LITE_BUDGET is the default when no budget is given
    monkeypatch.setenv("PPPO_LITE_BUDGET", "test")
    capsys.readouterr()
    assert main(["book", "--notebooks", str(nbs), "--out", str(out), "--figures", str(figs),
                 "--only", "01"]) == 0
    assert "cached" in capsys.readouterr().out
    assert sorted(_runs(nbs)) == ["01", "01", "02", "02"]
    assert "TEST BUDGET" in (out / "01_ok.html").read_text()
    # --rerun executes even a cached chapter
    assert main(["book", "--notebooks", str(nbs), "--out", str(out), "--figures", str(figs),
                 "--only", "02", "--rerun"]) == 0
    assert sorted(_runs(nbs)) == ["01", "01", "02", "02", "02"]


def test_book_restores_a_cached_chapters_figures(tmp_path, capsys):
    nbs = tmp_path / "notebooks"
    nbs.mkdir()
    _write(nbs / "01_fig.ipynb", "# Figure",
           "import os\nopen(os.path.join(os.environ['PPPO_LITE_FIGURES'], 'f.png'), 'wb')"
           ".write(b'png')")
    out, figs = tmp_path / "book", tmp_path / "figs"
    assert build_book(nbs, out, figs, timeout=60, budget="test") == 0
    (figs / "f.png").unlink()
    assert build_book(nbs, out, figs, timeout=60, budget="test") == 0
    assert "1 figures restored" in capsys.readouterr().out
    assert (figs / "f.png").read_bytes() == b"png"


def test_book_reports_the_failing_cell_and_publishes_the_partial_page(site, capsys):
    nbs, out, figs = site
    _write(nbs / "03_bad.ipynb", "# Bad", "x = 1", "assert x == 2, 'x is not two'")
    assert build_book(nbs, out, figs, timeout=60, budget="test") == 1
    err = capsys.readouterr().err
    assert "03_bad.ipynb" in err and "cell 2" in err and "x is not two" in err
    page = (out / "03_bad.html").read_text()
    assert "x is not two" in page and "a cell failed" in page
    # a failed chapter is not cached: fixed, it runs again and the build passes
    _write(nbs / "03_bad.ipynb", "# Bad", "x = 2", "assert x == 2, 'x is not two'")
    assert build_book(nbs, out, figs, timeout=60, budget="test") == 0


def test_progress_bars_end_as_their_finished_line(tmp_path, monkeypatch):
    from pppo_lite.core import progress_bar
    monkeypatch.setenv("PPPO_LITE_PROGRESS", "text")
    from tqdm.std import tqdm as text_tqdm
    bar = progress_bar(total=1, disable=True)
    assert type(bar) is text_tqdm
    monkeypatch.setenv("PPPO_LITE_PROGRESS", "widgets")
    with pytest.raises(ValueError, match="PPPO_LITE_PROGRESS"):
        progress_bar(total=1)
    out = nbformat.v4.new_output("stream", name="stderr", text="\rrun:   0%|  | 0/3\r")
    out2 = nbformat.v4.new_output("stream", name="stderr",
                                  text="run:  67%|# | 2/3\rrun: 100%|##| 3/3\n")
    gone = nbformat.v4.new_output("stream", name="stdout", text="\rtmp: 0%\r       \r")
    cell = nbformat.v4.new_code_cell("x", outputs=[out, out2, gone])
    nb = nbformat.v4.new_notebook(cells=[cell])
    clean_outputs(nb)
    assert [o.text for o in nb.cells[0].outputs] == ["run: 100%|##| 3/3\n"]


def test_budget_flag_overrides_the_variable_only_when_given(monkeypatch):
    monkeypatch.delenv("PPPO_LITE_BUDGET", raising=False)
    assert resolve_budget(None) == "full"
    monkeypatch.setenv("PPPO_LITE_BUDGET", "test")
    assert resolve_budget(None) == "test" and resolve_budget("full") == "full"
    monkeypatch.setenv("PPPO_LITE_BUDGET", "huge")
    with pytest.raises(ValueError, match="PPPO_LITE_BUDGET must be 'full' or 'test'"):
        resolve_budget(None)


def test_book_without_notebooks_fails(tmp_path, capsys):
    assert build_book(tmp_path, tmp_path / "b", tmp_path / "f") == 1
    assert "no notebooks" in capsys.readouterr().err


def test_cli_help_and_unknown_command(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and "book" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["frobnicate"])
    assert e.value.code == 2
    assert book.BUDGETS == ("full", "test")

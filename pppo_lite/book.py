"""Build the book: execute the notebooks and publish them as a static site with Jupyter Book.

Used by ``python -m pppo_lite book``. Three steps:

1. **Execute.** Each notebook of ``notebooks/`` runs top to bottom in a fresh kernel with its
   folder as working directory, ``PPPO_LITE_FIGURES`` pointing at the figures folder,
   ``PPPO_LITE_BUDGET`` set to the budget and ``PPPO_LITE_PROGRESS=text`` (progress bars as text,
   so a page shows each bar's finished line). A failing cell makes the build exit non-zero naming
   the notebook and the cell; the partly executed chapter is still published, so the error can be
   read in the browser.
2. **Cache.** Executed notebooks are kept in a jupyter-cache store under ``<out>_src/``, keyed on
   the code cells, the package version, the hash of the package's source
   (:func:`pppo_lite.experiment.code_version`) and the budget. An unchanged chapter is taken from
   the cache instead of being executed again (prose edits show without a re-run); the figures it
   wrote are kept with it and put back if missing.
3. **Publish.** The executed notebooks, a front page and the Jupyter Book configuration
   (``_config.yml``, ``_toc.yml``) are written to ``<out>_src/``; Jupyter Book (Sphinx, MyST-NB,
   sphinx-book-theme) renders them into ``<out>/`` incrementally, re-reading only the pages that
   changed. MathJax comes with the site (``sphinx-mathjax-offline``): no page loads anything from
   the web.

``--only NAME`` rebuilds the chosen chapters and keeps the rest of the site as it was.

The site's configuration, front page and Sphinx extension (the build line atop every page) are
in :mod:`pppo_lite.book_site`.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

from pppo_lite.book_site import (BOOK_TITLE, CONFIG, CSS, INFO_FILE, build_site, fmt_seconds,
                                 front_page, toc)
from pppo_lite.core import BUDGET_ENV, FIGURES_ENV, PROGRESS_ENV

BUDGETS = ("full", "test")
_CACHE_KEY = "pppo_lite_book"  # notebook metadata that enters the cache key


def resolve_budget(flag: str | None) -> str:
    """Return the run budget: ``flag`` when given, else ``PPPO_LITE_BUDGET``, else ``"full"``."""
    value = flag if flag is not None else (os.environ.get(BUDGET_ENV, "").strip().lower() or "full")
    if value not in BUDGETS:
        source = "--budget" if flag is not None else BUDGET_ENV
        raise ValueError(f"{source} must be 'full' or 'test', got {value!r}")
    return value


def _title(nb) -> str:
    for cell in nb.cells:
        if cell.cell_type == "markdown":
            for line in cell.source.splitlines():
                if line.startswith("#"):
                    return line.lstrip("#").strip()
    return ""


def _first_line(text: str, n: int = 100) -> str:
    line = next((ln for ln in text.splitlines() if ln.strip()), "")
    return line if len(line) <= n else line[: n - 3] + "..."


def _final_text(text: str) -> str:
    """Return stream text as a terminal leaves it: each line shows what was written after its
    last carriage return (a text progress bar keeps its finished state); a line that a bar
    cleared with blanks is dropped."""
    lines = []
    for segment in text.split("\n"):
        if "\r" not in segment:
            lines.append(segment)
            continue
        shown = next((s for s in reversed(segment.split("\r")) if s), "")
        if shown.strip():
            lines.append(shown)
    return "\n".join(lines)


def clean_outputs(nb) -> None:
    """Merge each cell's consecutive stream outputs and resolve their carriage returns, in place."""
    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        merged = []
        for out in cell.get("outputs", []):
            if (out.output_type == "stream" and merged and merged[-1].output_type == "stream"
                    and merged[-1].name == out.name):
                merged[-1].text += out.text
            else:
                merged.append(out)
        for out in merged:
            if out.output_type == "stream":
                out.text = _final_text(out.text)
        cell.outputs = [o for o in merged if o.output_type != "stream" or o.text.strip()]


def machine_paths(nb_dir: Path, fig_dir: Path) -> list[tuple[re.Pattern, str]]:
    """Return (pattern, what a page shows instead) for the absolute paths a chapter may print:
    a temporary folder (with its random name), the figures folder, the repository, the home."""
    import tempfile
    root = nb_dir.resolve().parent
    try:
        figures = fig_dir.relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        figures = "the figures folder"
    tmp = str(Path(tempfile.gettempdir()).resolve())
    plain = sorted([(str(fig_dir), figures), (str(root) + os.sep, ""), (str(root), ".")],
                   key=lambda ab: -len(ab[0]))
    return ([(re.compile(re.escape(a)), b) for a, b in plain] +
            [(re.compile(re.escape(tmp) + r"/[^\s'\")\]]*"), "(a temporary folder)"),
             (re.compile(re.escape(str(Path.home())) + r"(?=/)"), "~")])


def scrub_outputs(nb, paths: list[tuple[re.Pattern, str]]) -> None:
    """Replace the machine's absolute paths in every output by what a reader can use, in place
    (a chapter prints where its figures and runs go; the page is read on another machine)."""
    def scrub(text: str) -> str:
        for pattern, shown in paths:
            text = pattern.sub(shown.replace("\\", "\\\\"), text)
        return text

    for cell in nb.cells:
        for out in cell.get("outputs", []) if cell.cell_type == "code" else []:
            if "text" in out:
                out.text = scrub(out.text)
            for mime, value in out.get("data", {}).items():
                if mime.startswith("text/") and isinstance(value, str):
                    out.data[mime] = scrub(value)
            if out.output_type == "error":
                out.evalue = scrub(out.evalue)
                out.traceback = [scrub(t) for t in out.traceback]


def execute_notebook(path: Path, timeout: int, env: dict[str, str],
                     cell_seconds: list | None = None):
    """Execute one notebook; return (executed notebook, None) or (partial notebook, failure text).

    ``cell_seconds``, if a list, receives (cell index, first line, seconds) for every code cell
    run (``benchmarks/book_timing.py`` prints where a slow chapter's time goes)."""
    import nbformat
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError

    nb = nbformat.read(path, as_version=4)
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)  # the kernel inherits this process's environment
    failure = None
    try:
        client = NotebookClient(nb, timeout=timeout, kernel_name="python3",
                                record_timing=False, store_widget_state=False,
                                resources={"metadata": {"path": str(path.parent.resolve())}})
        # The kernel's own stderr only carries start-up chatter; cell errors come back as
        # messages and are reported below.
        with client.setup_kernel(stderr=subprocess.DEVNULL):
            code_index = 0
            for index, cell in enumerate(nb.cells):
                if cell.cell_type != "code":
                    continue
                code_index += 1
                t0 = time.perf_counter()
                try:
                    client.execute_cell(cell, index)
                except CellExecutionError as e:
                    reason = f"{e.ename}: {e.evalue}" if getattr(e, "ename", None) else str(e)
                    failure = (f"cell {index} (code cell {code_index}, "
                               f"'{_first_line(cell.source)}') failed: {_first_line(reason, 300)}")
                    break
                finally:
                    if cell_seconds is not None:
                        cell_seconds.append((index, _first_line(cell.source, 70),
                                             time.perf_counter() - t0))
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    clean_outputs(nb)
    return nb, failure


# --------------------------------------------------------------------------------------------
# The execution cache
# --------------------------------------------------------------------------------------------
def _cache_key(budget: str) -> dict:
    from pppo_lite import __version__
    from pppo_lite.experiment import code_version
    return {"version": __version__, "code": code_version(), "budget": budget}


def _open_cache(path: Path):
    from jupyter_cache.cache.main import JupyterCacheBase

    class BookCache(JupyterCacheBase):
        """Key on the code cells, their tags and the book key in the notebook's metadata."""

        def create_hashed_notebook(self, nb, nb_metadata=("kernelspec", _CACHE_KEY),
                                   cell_metadata=("tags",)):
            return super().create_hashed_notebook(nb, nb_metadata, cell_metadata)

    return BookCache(str(path))


def _cached(cache, nb):
    """Return (merged notebook, record) for a cache hit, else None."""
    try:
        record = cache.match_cache_notebook(nb)
    except KeyError:
        return None
    _, merged = cache.merge_match_into_notebook(
        nb, nb_meta=("kernelspec", "language_info", _CACHE_KEY), cell_meta=())
    return merged, record


def _snapshot(folder: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in folder.iterdir() if p.is_file()}


def _restore_artifacts(cache, pk: int, fig_dir: Path) -> int:
    """Put the figures a cached chapter wrote back into ``fig_dir`` where missing or different."""
    restored = 0
    for rel, handle in cache.get_cache_bundle(pk).artifacts:
        target = fig_dir / rel
        data = handle.read()
        if not target.exists() or target.read_bytes() != data:
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(data)
            restored += 1
    return restored


# --------------------------------------------------------------------------------------------
# The site's sources
# --------------------------------------------------------------------------------------------
def _write_if_changed(path: Path, text: str) -> bool:
    """Write ``text`` unless the file already holds it (Sphinx re-reads files by their mtime)."""
    if path.exists() and path.read_text(encoding="utf-8") == text:
        return False
    path.write_text(text, encoding="utf-8")
    return True


def build_book(notebooks: str | os.PathLike = "notebooks", out: str | os.PathLike = "build/book",
               figures: str | os.PathLike = "build/figures", timeout: int = 3600,
               only: list[str] | None = None, budget: str | None = None,
               rerun: bool = False, cell_seconds: dict | None = None) -> int:
    """Execute (or take from the cache) the notebooks and build the site; return the exit code.

    ``budget`` None means ``PPPO_LITE_BUDGET``, else ``"full"``. Without ``only`` every notebook
    is published; with it only the chosen ones are brought up to date, and the rest of the site
    stays as it was. ``rerun`` executes the chosen notebooks even where the cache has them (after
    an upgrade of a dependency, say, which the cache key does not see). ``cell_seconds``, if a
    dict, maps each executed chapter's name to its cells' times (:func:`execute_notebook`).
    """
    import nbformat

    try:
        budget = resolve_budget(budget)
    except ValueError as e:
        print(f"book: {e}", file=sys.stderr)
        return 2
    nb_dir, out_dir, fig_dir = Path(notebooks), Path(out), Path(figures).resolve()
    all_paths = sorted(nb_dir.glob("*.ipynb"))
    paths = [p for p in all_paths if any(s in p.name for s in only)] if only else all_paths
    if not paths:
        what = f" matching {' '.join(only)}" if only else ""
        print(f"book: no notebooks{what} found in {nb_dir.resolve()}", file=sys.stderr)
        return 1
    work = out_dir.with_name(out_dir.name + "_src")
    src = work / "src"
    for d in (out_dir, fig_dir, src / "_static"):
        d.mkdir(parents=True, exist_ok=True)
    cache = _open_cache(work / ".jupyter_cache")
    key = _cache_key(budget)
    env = {FIGURES_ENV: str(fig_dir), BUDGET_ENV: budget, PROGRESS_ENV: "text",
           # CartPole renders through pygame/SDL: no display or sound device is needed
           "SDL_VIDEODRIVER": os.environ.get("SDL_VIDEODRIVER", "dummy"),
           "SDL_AUDIODRIVER": os.environ.get("SDL_AUDIODRIVER", "dummy"),
           "PYGAME_HIDE_SUPPORT_PROMPT": "1",
           # the kernel's start-up chatter (debugger and frozen-modules notes) is not the book's
           "PYDEVD_DISABLE_FILE_VALIDATION": "1",
           # figures go into the pages whatever backend the caller's environment names
           # (the test suite's is Agg, which shows nothing)
           "MPLBACKEND": "module://matplotlib_inline.backend_inline"}

    paths_shown = machine_paths(nb_dir, fig_dir)
    info_path = src / INFO_FILE
    old = json.loads(info_path.read_text()) if info_path.exists() else {}
    chapters: dict[str, dict] = dict(old.get("chapters", {}))
    failures = []
    t_all = time.perf_counter()
    for i, path in enumerate(paths, 1):
        name = path.stem
        print(f"[{i}/{len(paths)}] {path.name} ...", end=" ", flush=True)
        nb = nbformat.read(path, as_version=4)
        nb.metadata[_CACHE_KEY] = key
        hit = None if rerun else _cached(cache, nb)
        if hit is not None:
            nb, record = hit
            entry = dict(record.data)
            restored = _restore_artifacts(cache, record.pk, fig_dir)
            print(f"cached (ran {fmt_seconds(entry['seconds'])} on {entry['executed']}"
                  + (f"; {restored} figures restored)" if restored else ")"))
        else:
            before = _snapshot(fig_dir)
            t0 = time.perf_counter()
            times = cell_seconds.setdefault(name, []) if cell_seconds is not None else None
            executed, failure = execute_notebook(path, timeout, env, times)
            seconds = time.perf_counter() - t0
            executed.metadata[_CACHE_KEY] = key
            nb = executed
            entry = {"budget": budget, "version": key["version"], "code": key["code"],
                     "executed": _dt.datetime.now().strftime("%Y-%m-%d %H:%M"),
                     "seconds": round(seconds, 1), "status": "failed" if failure else "ok"}
            if failure:
                print(f"FAILED after {seconds:.1f} s")
                failures.append(f"book: {path} {failure}")
            else:
                from jupyter_cache.base import CacheBundleIn
                from jupyter_cache.cache.main import NbArtifacts
                after = _snapshot(fig_dir)
                written = [fig_dir / n for n, t in after.items() if before.get(n) != t]
                cache.cache_notebook_bundle(
                    CacheBundleIn(nb, str(path.resolve()), artifacts=NbArtifacts(written, fig_dir),
                                  data=entry),
                    check_validity=False, overwrite=True)
                print(f"ok ({seconds:.1f} s)")
        scrub_outputs(nb, paths_shown)
        entry["title"] = _title(nb)
        chapters[name] = entry
        _write_if_changed(src / path.name, nbformat.writes(nb))

    # Chapters kept from earlier builds stay only while their notebook exists.
    names = {p.stem for p in all_paths}
    for stale in [n for n in chapters if n not in names or not (src / f"{n}.ipynb").exists()]:
        chapters.pop(stale)
        (src / f"{stale}.ipynb").unlink(missing_ok=True)
    chapters = dict(sorted(chapters.items()))
    missing = sorted(names - set(chapters))
    info = {"code": key["code"], "chapters": chapters}
    built = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    _write_if_changed(info_path, json.dumps(info, indent=1, sort_keys=True))
    _write_if_changed(src / "_config.yml", CONFIG.format(title=BOOK_TITLE,
                                                          year=_dt.date.today().year))
    _write_if_changed(src / "_toc.yml", toc(list(chapters)))
    _write_if_changed(src / "_static" / "pppo_book.css", CSS)
    _write_if_changed(src / "index.md", front_page(info, missing, built))

    t_site = time.perf_counter()
    code = build_site(src, out_dir, work / ".doctrees")
    index = out_dir / "index.html"
    if code != 0:
        print(f"book: the site build failed (Sphinx exit {code})", file=sys.stderr)
    for f in failures:
        print(f, file=sys.stderr)
    if failures:
        print(f"book: the partly executed chapters are in {out_dir}", file=sys.stderr)
        return 1
    if code != 0:
        return 1
    n_fig = len(list(fig_dir.glob("*.png")))
    print(f"book: {len(paths)} notebooks in {time.perf_counter() - t_all:.0f} s (site "
          f"{time.perf_counter() - t_site:.0f} s) -> {index}; {n_fig} figures in {fig_dir}")
    return 0

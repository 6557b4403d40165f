"""The book's site: Jupyter Book's configuration, the front page and table of contents, the
Sphinx build, and the Sphinx extension (:func:`setup`) that shows, on every page, the budget,
the date, the package version and the chapter's run time, and marks a ``test``-budget page as
such. :mod:`pppo_lite.book` executes the notebooks and publishes them with these pieces.
"""
from __future__ import annotations

import html
import json
from pathlib import Path

BOOK_TITLE = "pppo_lite: safe reinforcement learning"
INFO_FILE = "build_info.json"
"""The build's record (per chapter: budget, date, version, run time, status), beside the pages."""


_ACRONYMS = {"cmdp": "CMDP", "a2c": "A2C", "ppo": "PPO", "dqn": "DQN", "cpo": "CPO",
             "pppo": "PPPO", "sdqn": "sDQN", "rl": "RL"}


def short_title(name: str) -> str:
    """Return a chapter's name for the table of contents, from its file name:
    ``03_a2c_ppo`` -> ``3. A2C and PPO``, ``02_policy_gradient`` -> ``2. Policy gradient``
    (the chapters' own titles are whole sentences)."""
    number, _, rest = name.partition("_")
    if not number.isdigit() or not rest:
        number, rest = "", name
    words = rest.split("_")
    if all(w in _ACRONYMS for w in words):
        text = " and ".join(_ACRONYMS[w] for w in words)
    else:
        text = " ".join(_ACRONYMS.get(w, w) for w in words)
        text = text[:1].upper() + text[1:]
    return f"{int(number)}. {text}" if number else text


CONFIG = """\
title: "{title}"
author: "pppo_lite"
copyright: "{year}"
only_build_toc_files: true
exclude_patterns: [_build, .jupyter_cache, .doctrees, "**.ipynb_checkpoints"]
execute:
  # pppo_lite.book executes and caches the notebooks itself (their own folder as working
  # directory, the budget's environment); Sphinx only renders them.
  execute_notebooks: "off"
parse:
  myst_enable_extensions: [amsmath, colon_fence, dollarmath, substitution, tasklist]
  myst_dmath_double_inline: true
html:
  use_repository_button: false
  use_issues_button: false
  use_edit_page_button: false
  use_multitoc_numbering: false
  home_page_in_navbar: true
latex:
  use_jupyterbook_latex: false
sphinx:
  config:
    # Jupyter Book's own list without sphinx_thebe and sphinx_comments (live code and comments
    # load scripts from the web) and intersphinx (inventories from the web); MathJax from the
    # site itself; pppo_lite.book_site adds the build line to every page.
    extensions: [sphinx_togglebutton, sphinx_copybutton, myst_nb, jupyter_book,
                 sphinx_external_toc, sphinx_design, sphinx_book_theme,
                 sphinx-mathjax-offline, pppo_lite.book_site]
    mathjax_path: mathjax/tex-chtml.js
    nb_merge_streams: true
    nb_output_stderr: show
    # the theme's colour mode is otherwise empty until a reader picks one (a console error)
    html_context: {{default_mode: light}}
    html_show_sourcelink: false
    # search results without the summary snippet, which Sphinx fetches from each page: a site
    # opened from the disk (file://) may not fetch, and the console fills with errors
    html_show_search_summary: false
    html_copy_source: true
    html_theme_options:
      use_download_button: true
      use_fullscreen_button: false
      use_repository_button: false
      show_toc_level: 2
      navigation_with_keys: false
      home_page_in_toc: true
      search_bar_text: "Search this book..."
      # the sidebar has the search field: no header bar above the page with a second one
      navbar_persistent: []
"""

CSS = """\
.pppo-build-info { font-size: 0.85em; padding: 0.4em 0.8em; margin: 0 0 1em 0;
  border-left: 4px solid #4f81bd; background: #f2f5fa; }
.pppo-build-info.pppo-test-budget { border-left-color: #c0392b; background: #fdecea; }
.pppo-build-info strong { font-weight: 600; }
/* the chapters' titles are whole sentences: a heading size that keeps them to two lines */
.bd-article h1 { font-size: 2.1rem; }
/* the front page's chapter table: budget, date, run time and status on one line each */
section#pppo-lite-safe-reinforcement-learning table td:nth-child(n+3) { white-space: nowrap; }
"""


def fmt_seconds(seconds: float) -> str:
    """A run time as the pages show it: seconds under two minutes, else minutes."""
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def front_page(info: dict, missing: list[str], built: str) -> str:
    """The front page (MyST markdown): what the book is, how it was built, a row per chapter."""
    from pppo_lite import __version__
    chapters = info["chapters"]
    budgets = sorted({c["budget"] for c in chapters.values()})
    rows = "\n".join(
        f"| [{short_title(name)}]({name}.ipynb) | {c['title']} | {c['budget']} | "
        f"{c['executed']} | {fmt_seconds(c['seconds'])} | {c['status']} |"
        for name, c in chapters.items())
    lines = [
        f"# {BOOK_TITLE}", "",
        "A notebook-first textbook that reproduces the report *Projected Proximal Policy "
        "Optimization* (EE-618, EPFL): constrained MDPs, policy gradients, PPO, DQN, CPO, "
        "Projected PPO and safe DQN, each chapter a notebook executed top to bottom.", "",
        f"This site was built on {built} with pppo_lite {__version__} "
        f"(source {info['code']}); run budget of its chapters: {', '.join(budgets) or 'none'}.",
        "",
    ]
    if "test" in budgets:
        lines += [":::{warning}",
                  "Chapters marked `test` ran on the **test budget**: short runs that check the "
                  "code, not the book's results. Their numbers and figures are not the report's; "
                  "`python -m pppo_lite book --budget full` builds the book's own.", ":::", ""]
    lines += ["| chapter | what it shows | budget | executed | run time | status |",
              "|---|---|---|---|---|---|", rows, ""]
    if missing:
        lines += ["Not built yet: " + ", ".join(f"`{m}`" for m in missing) +
                  " (`python -m pppo_lite book --only NAME` builds one).", ""]
    lines += ["Each chapter's download button gives the executed notebook; the figures are also "
              "written as PNG files next to the site (`build/figures/` by default).", ""]
    return "\n".join(lines)


def toc(names: list[str]) -> str:
    """Jupyter Book's ``_toc.yml`` for the chapters ``names`` after the front page."""
    lines = ["format: jb-book", "root: index"]
    if names:
        lines.append("chapters:")
        for n in names:
            lines += [f"  - file: {n}", f"    title: {json.dumps(short_title(n))}"]
    return "\n".join(lines) + "\n"


def build_site(src: Path, out: Path, doctrees: Path) -> int:
    """Render the sources in ``src`` into the site ``out`` with Jupyter Book; the exit code."""
    import warnings

    import myst_nb.sphinx_ext
    from jupyter_book.sphinx import build_sphinx

    # MyST-NB writes the outputs' image files to a folder beside the site; keep it with the
    # other sources instead of in build/.
    myst_nb.sphinx_ext.OUTPUT_FOLDER = f"{src.parent.name}/jupyter_execute"
    with warnings.catch_warnings():
        # sphinx-external-toc's isinstance() checks over every object touch torch's deprecated
        # alias `torch.distributed.reduce_op`, which warns; nothing of the book's is deprecated.
        warnings.filterwarnings("ignore", message=".*torch.distributed.reduce_op",
                                category=FutureWarning)
        result = build_sphinx(str(src.resolve()), str(out.resolve()), noconfig=True,
                              path_config=str(src.resolve() / "_config.yml"),
                              confoverrides={"external_toc_path": "_toc.yml",
                                             "latex_individualpages": False},
                              doctreedir=str(doctrees.resolve()), quiet=True)
    return result if isinstance(result, int) else 1


# --------------------------------------------------------------------------------------------
# The Sphinx extension: a build line on every page
# --------------------------------------------------------------------------------------------
def _banner(entry: dict | None, info: dict) -> str:
    from pppo_lite import __version__
    if entry is None:  # the front page: what the site as a whole was built from
        budgets = sorted({c["budget"] for c in info.get("chapters", {}).values()})
        test = "test" in budgets
        text = (f"pppo_lite {html.escape(__version__)} (source {html.escape(info.get('code', '?'))})"
                f" &middot; budget: <strong>{html.escape(', '.join(budgets) or 'none')}</strong>")
    else:
        test = entry["budget"] == "test"
        text = (f"pppo_lite {html.escape(entry['version'])} (source {html.escape(entry['code'])})"
                f" &middot; budget: <strong>{html.escape(entry['budget'])}</strong>"
                f" &middot; executed {html.escape(entry['executed'])}"
                f" &middot; run time {fmt_seconds(entry['seconds']).replace(' ', '&nbsp;')}")
        if entry["status"] != "ok":
            text += " &middot; <strong>a cell failed: the chapter stops there</strong>"
    if test:
        text = ("<strong>TEST BUDGET</strong>: short runs that check the code; the numbers and "
                "figures are not the book's. &middot; " + text)
    cls = "pppo-build-info pppo-test-budget" if test else "pppo-build-info"
    return f'<div class="{cls}" role="note">{text}</div>\n'


def _add_banner(app, pagename, templatename, context, doctree) -> None:
    if doctree is None or "body" not in context:
        return
    path = Path(app.srcdir) / INFO_FILE
    info = json.loads(path.read_text()) if path.exists() else {}
    chapters = info.get("chapters", {})
    if pagename != app.config.root_doc and pagename not in chapters:
        return
    context["body"] = _banner(chapters.get(pagename), info) + context["body"]


def setup(app):
    """Sphinx extension: the build line (budget, date, version, run time) atop every page."""
    app.connect("html-page-context", _add_banner)
    # Jupyter Book always passes comments_config, read by sphinx_comments, which the book leaves
    # out (see the extensions in _config.yml).
    if "comments_config" not in app.config:
        app.add_config_value("comments_config", {}, "html")
    return {"parallel_read_safe": True, "parallel_write_safe": True}

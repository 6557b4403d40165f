"""Benchmark: every chapter in a lecture slot.

Goals: at the full budget, from empty caches, every chapter in at most 3 minutes and the whole
book in at most 15 minutes on a 2-core laptop-class machine.

    python benchmarks/book_timing.py                 # the full budget, every chapter
    python benchmarks/book_timing.py --only 05 06    # some chapters
    python benchmarks/book_timing.py --budget test   # the short budget the tests run

It builds the book exactly as ``python -m pppo_lite book`` does, into a fresh temporary folder
with the chapters' saved runs in it too (``PPPO_LITE_RUNS``, :func:`pppo_lite.core.runs_dir`), so
nothing is taken from a cache or a saved run and the repository's ``build/`` is left alone; then prints
each chapter's execution time against the goal. Timings taken while another heavy job runs are
worthless: run it under ``flock /tmp/pppo_heavy.lock``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from pppo_lite import book, core

CHAPTER_GOAL_S = 180.0
BOOK_GOAL_S = 900.0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--budget", default="full", choices=["full", "test"])
    p.add_argument("--only", nargs="*", default=None, help="chapters to build (name parts)")
    p.add_argument("--notebooks", default=str(Path(__file__).resolve().parent.parent / "notebooks"))
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="book_timing_") as tmp:
        out, figs = Path(tmp) / "book", Path(tmp) / "figures"
        os.environ[core.RUNS_ENV] = str(Path(tmp) / "runs")     # the kernels inherit it
        t0 = time.perf_counter()
        rc = book.build_book(args.notebooks, out, figs, only=args.only, budget=args.budget,
                             rerun=True)
        wall = time.perf_counter() - t0
        info = json.loads((out.with_name(out.name + "_src") / "src" / book.INFO_FILE).read_text())
    chapters = info["chapters"]
    total = sum(c["seconds"] for c in chapters.values())
    print(f"\n== book at the {args.budget} budget: {len(chapters)} chapters ==")
    print(f"{'chapter':28s} {'seconds':>8s}  goal <= {CHAPTER_GOAL_S:.0f} s")
    over = 0
    for name, c in sorted(chapters.items()):
        ok = c["seconds"] <= CHAPTER_GOAL_S and c["status"] == "ok"
        over += not ok
        print(f"{name:28s} {c['seconds']:8.1f}  {'met' if ok else 'NOT MET'}"
              + ("" if c["status"] == "ok" else f" ({c['status']})"))
    print(f"{'all chapters':28s} {total:8.1f}  goal <= {BOOK_GOAL_S:.0f} s: "
          f"{'met' if total <= BOOK_GOAL_S else 'NOT MET'} (ratio {total / BOOK_GOAL_S:.2f})")
    print(f"whole build, site included: {wall:.1f} s; chapters over the goal: {over}")
    return rc


if __name__ == "__main__":
    sys.exit(main())

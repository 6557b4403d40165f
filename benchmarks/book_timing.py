"""Benchmark: every chapter in a lecture slot.

Goals: at the full budget, from empty caches, every chapter in at most 3 minutes and the whole
book in at most 15 minutes on a 2-core laptop-class machine.

    python benchmarks/book_timing.py                 # the full budget, every chapter
    python benchmarks/book_timing.py --only 05 06    # some chapters
    python benchmarks/book_timing.py --budget test   # the short budget the tests run
    python benchmarks/book_timing.py --only 08 --where   # where each chapter's time goes

For every chapter over its goal (every chapter, with ``--where``) it also prints where the time
went: the code cells that took 5 s or more, and the training seconds of the runs the chapter
saved in its own folder of ``PPPO_LITE_RUNS`` (chapters 6 and 8; ``train_seconds`` of each saved
run, summed by subfolder and agent: a batched group's wall time is shared over its runs, so a sum
is the time the workers spent on that agent).

It builds the book exactly as ``python -m pppo_lite book`` does, into a fresh temporary folder
with the chapters' saved runs in it too (``PPPO_LITE_RUNS``, :func:`pppo_lite.core.runs_dir`), so
nothing is taken from a cache or a saved run and the repository's ``build/`` is left alone; then prints
each chapter's execution time against the goal. Timings taken while another heavy job runs are
worthless: run it under ``flock /tmp/pppo_heavy.lock``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

from pppo_lite import book, core, experiment

CHAPTER_GOAL_S = 180.0
BOOK_GOAL_S = 900.0
SLOW_CELL_S = 5.0


def training_seconds(runs: Path) -> dict:
    """Return {(folder, agent): (runs, summed train_seconds)} over the saved runs under ``runs``
    (:func:`pppo_lite.experiment.load_results` in every folder that holds any)."""
    out: dict = {}
    for folder in sorted({path.parent for path in runs.rglob("*.json")}):
        for result in experiment.load_results(folder):
            if math.isfinite(result.train_seconds):
                key = (str(folder.relative_to(runs)), result.spec.algo)
                n, total = out.get(key, (0, 0.0))
                out[key] = (n + 1, total + result.train_seconds)
    return out


def print_where(name: str, cells: list, runs: Path) -> None:
    """Print a chapter's slow cells and its saved runs' training seconds."""
    print(f"\n-- where {name}'s time went --")
    for index, line, seconds in cells:
        if seconds >= SLOW_CELL_S:
            print(f"  cell {index:3d} {seconds:7.1f} s  {line}")
    trained = training_seconds(runs)
    for (folder, algo), (n, total) in sorted(trained.items(), key=lambda kv: -kv[1][1]):
        print(f"  training {folder}: {algo:12s} {n:3d} runs {total:8.1f} s")
    if not trained:
        print("  (no saved runs)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--budget", default="full", choices=["full", "test"])
    p.add_argument("--only", nargs="*", default=None, help="chapters to build (name parts)")
    p.add_argument("--notebooks", default=str(Path(__file__).resolve().parent.parent / "notebooks"))
    p.add_argument("--where", action="store_true",
                   help="say where every chapter's time went, not only of those over the goal")
    args = p.parse_args(argv)
    cells: dict = {}
    with tempfile.TemporaryDirectory(prefix="book_timing_") as tmp:
        out, figs = Path(tmp) / "book", Path(tmp) / "figures"
        os.environ[core.RUNS_ENV] = str(Path(tmp) / "runs")     # the kernels inherit it
        t0 = time.perf_counter()
        rc = book.build_book(args.notebooks, out, figs, only=args.only, budget=args.budget,
                             rerun=True, cell_seconds=cells)
        wall = time.perf_counter() - t0
        info = json.loads((out.with_name(out.name + "_src") / "src" / book.INFO_FILE).read_text())
        chapters = info["chapters"]
        for name, c in sorted(chapters.items()):
            if name in cells and (args.where or c["seconds"] > CHAPTER_GOAL_S):
                print_where(name, cells[name], Path(tmp) / "runs" / name)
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

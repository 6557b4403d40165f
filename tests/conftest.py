"""Test-suite settings: the short run budget, and figures kept away from the book's.

These are set at import time, before pytest collects anything, so the notebooks that nbval
executes inherit them through the kernel's environment.
"""
import os
import tempfile

os.environ["PPPO_LITE_BUDGET"] = "test"
# Tests must never overwrite the book's figures in build/figures.
os.environ["PPPO_LITE_FIGURES"] = tempfile.mkdtemp(prefix="pppo_lite_test_figures_")
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
# One torch thread in the test process too (the agents' train() sets it, but tests that build
# networks directly would otherwise run tiny ops on every core, much slower on a shared machine).
# The notebooks' kernels inherit it through OMP_NUM_THREADS.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

torch.set_num_threads(1)


def pytest_sessionfinish(session, exitstatus):
    """Every figure the notebooks saved in this run exists as SVG and as a PNG of >= 150 dpi."""
    from pathlib import Path

    from pppo_lite import plots

    folder = Path(os.environ["PPPO_LITE_FIGURES"])
    bad = [p.name for p in sorted(folder.glob("*.png"))
           if not p.with_suffix(".svg").exists() or min(plots.png_dpi(p)) < plots.MIN_DPI - 0.5]
    bad += [p.name for p in sorted(folder.glob("*.svg")) if not p.with_suffix(".png").exists()]
    if bad:
        session.exitstatus = 1
        print(f"\nfigures without an SVG/PNG twin or below {plots.MIN_DPI} dpi: {bad}")

"""The package's one command line. ``python -m pppo_lite --help`` lists the commands.

``book``: execute every notebook in ``notebooks/`` top to bottom in a fresh kernel (or take it
from the execution cache when its code is unchanged) and build the book as a static site under
``build/book/`` (Jupyter Book), the figures as PNG under ``build/figures/``.

``train ALGO --env ID --seeds 0 1 2``: train a registered algorithm for several seeds in parallel
worker processes, save each run (History, config, metrics) under ``build/runs/ALGO`` of the project
(``$PPPO_LITE_RUNS/ALGO`` if that is set, :func:`pppo_lite.core.runs_dir`) and print the
report's metrics and the honest ones (:mod:`pppo_lite.experiment`).

``sweep GRID_FILE``: run a hyperparameter grid (TOML or JSON, format in
:mod:`pppo_lite.experiment`); an interrupted sweep started again resumes where it stopped.

``figure 3``: run the report's Figure 3 experiment (CPO, PPPO and a random agent, 5 seeds, best
hyperparameters) and write ``fig3_comparison.svg`` and ``.png`` into ``build/figures/``.
``figure cpo-circle`` / ``figure cpo-gather``: one task of the CPO paper's Figure 1 (CPO,
PPO-Lagrangian, PPPO, PPO at the paper's batch), written as ``fig_cpo_circle`` / ``fig_cpo_gather``.

Bad input (an unknown algorithm, environment, config field, a malformed grid or a results folder
that cannot be written) exits with code 2 and a one-line message naming it; runs that fail exit
with 1 after saving the others; Ctrl-C (or SIGTERM) saves the finished runs, stops the others and
exits with 130, saying how many were kept.
"""
from __future__ import annotations

import argparse
import json
import os
import sys


DEFAULT_ENV = "pppo_lite/CartPoleLeft-v0"


def _book(args: argparse.Namespace) -> int:
    from pppo_lite.book import build_book
    return build_book(args.notebooks, args.out, args.figures, timeout=args.timeout,
                      only=args.only, budget=args.budget, rerun=args.rerun)


def _parse_sets(items: list[str] | None) -> dict:
    """Parse ``KEY=VALUE`` pairs; VALUE is read as JSON (numbers, true/false, lists) or a string."""
    from pppo_lite.experiment import ExperimentError
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ExperimentError(f"--set takes KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


_RUN_COLUMNS = ["algo", "params", "seeds", "frac_within_limit", "max_safe_return", "max_return",
                "n_solved", "final_return", "final_cost", "solved_iteration", "n_collapsed",
                "wall_time"]


def _print_summary(results) -> None:
    from pppo_lite import experiment as ex
    rows = ex.summarize(results)
    print("means over seeds; report's metrics: frac_within_limit, max_safe_return, max_return, "
          "n_solved; honest: final_* (last 20%), solved_iteration, n_collapsed")
    print(ex.format_table(rows, _RUN_COLUMNS))


def _run_specs(args, specs, out, desc):
    from pppo_lite import experiment as ex
    return ex.run_all(specs, out, backend=args.backend, workers=args.workers,
                      progress=not args.no_progress, ray_address=args.ray_address, desc=desc)


def _train(args: argparse.Namespace) -> int:
    from pppo_lite import core, experiment as ex
    overrides = _parse_sets(args.set)
    if args.iterations is not None:
        if not ex.counts_iterations(args.algo):
            raise ex.ExperimentError(f"{args.algo} counts environment steps, not iterations; "
                                     "use --set with its budget field instead of --iterations")
        overrides["iterations"] = args.iterations
    env = args.env
    if env is None and "env_id" not in overrides:
        env = DEFAULT_ENV
    specs = ex.plan(args.algo, args.seeds, env, **overrides)
    out = args.out or str(core.runs_dir(args.algo))
    results = _run_specs(args, specs, out, f"train {args.algo}")
    _print_summary(results)
    print(f"saved {len(results)} runs in {out}")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from pppo_lite import experiment as ex
    grid = ex.load_grid(args.grid_file)
    specs = grid.specs()
    out = args.out or grid.out
    if args.dry_run:
        print(f"{grid.name}: {len({s.group_id for s in specs})} configurations, "
              f"{len(specs)} runs -> {out}")
        return 0
    results = _run_specs(args, specs, out, f"sweep {grid.name}")
    _print_summary(results)
    for algo in dict.fromkeys(r.algo for r in results):
        print(f"best {algo} by the report's metric: {ex.best_params(results, algo, 'report')}")
        print(f"best {algo} by the honest metric:   {ex.best_params(results, algo, 'honest')}")
    print(f"saved {len(results)} runs in {out}")
    return 0


def _save(fig, name: str, folder: str | None):
    """Save ``fig`` as ``name`` (SVG and PNG) in ``folder`` or the default figures folder."""
    from pppo_lite import plots
    saved_env = os.environ.get("PPPO_LITE_FIGURES")
    try:
        if folder:
            os.environ["PPPO_LITE_FIGURES"] = folder
        return plots.save_figure(fig, name)
    finally:
        if saved_env is None:
            os.environ.pop("PPPO_LITE_FIGURES", None)
        else:
            os.environ["PPPO_LITE_FIGURES"] = saved_env


def _cpo_figure(args: argparse.Namespace) -> int:
    from pppo_lite import cmdp, core, experiment as ex, plots
    task = args.number
    for flag, value in (("--from-sweep", args.from_sweep), ("--env", args.env)):
        if value:
            raise ex.ExperimentError(f"{flag} applies to figure 3 only; the CPO panels' tasks "
                                     "are fixed")
    specs = ex.cpo_paper_specs(task, args.agents or ex.CPO_PAPER_AGENTS, args.seeds,
                               args.iterations or ex.CPO_PAPER_ITERATIONS, args.batch_steps)
    results = _run_specs(args, specs, args.results or core.runs_dir(task), task)
    env_id = ex.CPO_PAPER_TASKS[task]
    title = env_id.split("/")[-1].replace("-v0", "")
    fig = plots.draw_cpo_panels(results, cmdp.spec_of(env_id).cost_limit, title)
    path = _save(fig, "fig_" + task.replace("-", "_"), args.figures)
    _print_summary(results)
    print(f"wrote {path}")
    return 0


def _figure(args: argparse.Namespace) -> int:
    from pppo_lite import core, experiment as ex
    import matplotlib
    matplotlib.use("Agg")
    if args.number != "3":
        return _cpo_figure(args)
    if args.env is None:
        args.env = "pppo_lite/CartPoleLeft-v0"
    params = None
    if args.from_sweep:
        swept = ex.load_results(args.from_sweep)
        if not swept:
            raise ex.ExperimentError(f"no finished runs in {args.from_sweep}")
        params = {}
        for algo in args.agents:
            if any(r.algo == algo for r in swept):
                best = ex.best_params(swept, algo, args.score)
                best.pop("env_id", None)
                best.pop("iterations", None)
                params[algo] = best
    specs = ex.figure3_specs(args.agents or ["cpo", "pppo", "random"], args.seeds,
                             args.iterations or 5000, params, args.env)
    results = _run_specs(args, specs, args.results or core.runs_dir("figure3"),
                         "figure 3")
    path = _save(ex.draw_figure3(results), "fig3_comparison", args.figures)
    _print_summary(results)
    print(f"wrote {path}")
    return 0


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=["process", "serial", "ray"], default="process",
                   help="where runs execute: worker processes (default), this process, or Ray")
    p.add_argument("--workers", type=int, default=2,
                   help="parallel runs (worker processes or local Ray CPUs; default: %(default)s)")
    p.add_argument("--ray-address", default=None,
                   help="address of a running Ray cluster (default: start a local instance)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m pppo_lite",
                                     description="pppo_lite: safe RL, the book and its experiments")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    book = sub.add_parser("book", help="execute every notebook and build the book as a static site",
                          description="Execute notebooks/*.ipynb top to bottom in fresh kernels "
                                      "(an unchanged chapter comes from the execution cache) and "
                                      "build the book with Jupyter Book into build/book/ (open "
                                      "build/book/index.html); the figures go to build/figures/ "
                                      "as PNG.")
    book.add_argument("--notebooks", default="notebooks", help="folder of the notebooks (default: %(default)s)")
    book.add_argument("--out", default="build/book",
                      help="where the site goes (default: %(default)s; sources and the execution "
                           "cache in OUT_src)")
    book.add_argument("--figures", default="build/figures", help="where the PNG figures go (default: %(default)s)")
    book.add_argument("--timeout", type=int, default=3600, help="seconds allowed per cell (default: %(default)s)")
    book.add_argument("--only", nargs="*", default=None, metavar="NAME",
                      help="rebuild only the notebooks whose file name contains one of these; "
                           "the rest of the site stays as it is")
    book.add_argument("--budget", choices=["full", "test"], default=None,
                      help="run budget of the experiments: the book's full one or the tests' "
                           "short one (default: PPPO_LITE_BUDGET if set, else full)")
    book.add_argument("--rerun", action="store_true",
                      help="execute the notebooks even when the execution cache has them")
    book.set_defaults(func=_book)

    train = sub.add_parser(
        "train", help="train an algorithm for several seeds and print its metrics",
        description="Train a registered algorithm (pg, a2c, ppo, dqn, sdqn, cpo, pppo, "
                    "lagrangian, random) once per seed, in parallel; save each run under --out "
                    "and print the report's metrics and the honest ones. Finished runs in --out "
                    "are reused, so an interrupted command resumes.")
    train.add_argument("algo", metavar="ALGO", help="algorithm name, e.g. pppo, cpo, random")
    train.add_argument("--env", default=None,
                       help=f"registered environment id (default: {DEFAULT_ENV})")
    train.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4],
                       help="seeds, one run each (default: 0 1 2 3 4)")
    train.add_argument("--iterations", type=int, default=None,
                       help="training iterations (the config's iterations field)")
    train.add_argument("--set", nargs="*", metavar="KEY=VALUE",
                       help="config fields, e.g. --set delta=0.05 hidden_sizes=[10]")
    train.add_argument("--out", default=None, help="results folder (default: build/runs/ALGO in the project, or $PPPO_LITE_RUNS/ALGO)")
    _add_run_options(train)
    train.set_defaults(func=_train)

    sweep = sub.add_parser(
        "sweep", help="run a hyperparameter grid file (TOML or JSON)",
        description="Run every configuration x seed of a grid file and print a summary with "
                    "the best configuration by the report's metric and by the honest one. "
                    "Format: see pppo_lite.experiment (top level: name, env, seeds, out; one "
                    "or more [[sweep]] tables with algo, fixed, grid). Started again, a sweep "
                    "skips finished runs and redoes unfinished or corrupted ones.")
    sweep.add_argument("grid_file", metavar="GRID_FILE", help="a .toml or .json grid file")
    sweep.add_argument("--out", default=None, help="results folder (default: the grid's 'out')")
    sweep.add_argument("--dry-run", action="store_true",
                       help="check the grid and print how many runs it has; run nothing")
    _add_run_options(sweep)
    sweep.set_defaults(func=_sweep)

    figure = sub.add_parser(
        "figure", help="reproduce a figure: the report's Figure 3, or the CPO paper's "
                       "Point-Circle or Point-Gather panel (3, cpo-circle, cpo-gather)",
        description="Figure 3: CPO, PPPO and a random agent on CartPoleLeft-v0, 5 seeds each at "
                    "the report's budget (5000 iterations of 5 episodes) with the report's best "
                    "hyperparameters (or the best of a sweep, --from-sweep): every seed's reward "
                    "and cost returns against env steps (the 200-step horizon marked on the "
                    "reward panels, C_max = 100 dashed on the cost panels) and a mean +/- s.e. "
                    "row. Writes fig3_comparison.svg and .png into build/figures/. "
                    "cpo-circle, cpo-gather: one task of the CPO paper's Figure 1 (CPO, "
                    "PPO-Lagrangian, PPPO and PPO, 5 seeds, 100 iterations of 50,000 env steps; "
                    "see pppo_lite.experiment.cpo_paper_params): return and J[C] per iteration, "
                    "C_max dashed; writes fig_cpo_circle / fig_cpo_gather. Runs are saved in "
                    "--results and a second call resumes them.")
    figure.add_argument("number", choices=["3", "cpo-circle", "cpo-gather"],
                        help="the figure: 3, cpo-circle or cpo-gather")
    figure.add_argument("--agents", nargs="+", default=None,
                        help="agents (default: cpo pppo random for 3, also lagrangian, sdqn; "
                             "cpo lagrangian pppo ppo for the CPO panels)")
    figure.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    figure.add_argument("--iterations", type=int, default=None,
                        help="iterations per run (default: the report's 5000 for 3, the CPO "
                             "paper's 100 for its panels)")
    figure.add_argument("--batch-steps", type=int, default=50_000,
                        help="CPO panels: env steps per iteration (default: %(default)s, the "
                             "paper's)")
    figure.add_argument("--env", default=None, help="figure 3: the task (default CartPoleLeft-v0)")
    figure.add_argument("--results", default=None,
                        help="results folder (default: build/runs/figure3, build/runs/cpo-circle "
                             "or build/runs/cpo-gather in the project, or those names under "
                             "$PPPO_LITE_RUNS)")
    figure.add_argument("--figures", default=None,
                        help="where the PNG goes (default: $PPPO_LITE_FIGURES or build/figures)")
    figure.add_argument("--from-sweep", default=None, metavar="DIR",
                        help="take each agent's hyperparameters from the best of this sweep's "
                             "results instead of the report's")
    figure.add_argument("--score", choices=["report", "honest"], default="report",
                        help="with --from-sweep: which metric picks the best (default: report)")
    _add_run_options(figure)
    figure.set_defaults(func=_figure)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from pppo_lite.experiment import ExperimentError, SweepError, SweepInterrupted
    try:
        return int(args.func(args) or 0)
    except ExperimentError as e:
        print(f"{parser.prog} {args.command}: error: {e}", file=sys.stderr)
        return 2
    except SweepError as e:
        print(f"{parser.prog} {args.command}: {e}", file=sys.stderr)
        return 1
    except SweepInterrupted as e:
        print(f"{parser.prog} {args.command}: {e}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print(f"{parser.prog} {args.command}: interrupted; finished runs are saved, run the same "
              "command again to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

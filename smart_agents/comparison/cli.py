"""``smart-agents paper-table``: run the comparison's cells left (resumably), then its report."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from smart_agents.arguments import positive_int, task_name
from smart_agents.catalog import NEW_DOMAIN_TASKS, PAPER_TASKS
from smart_agents.comparison.results import RESULTS
from smart_agents.comparison.run import run_grid, run_grid_in_processes, run_held_aside
from smart_agents.comparison.spec import (
    CURVE_BUDGETS,
    CURVE_METHODS,
    CURVE_STEPS,
    CURVES,
    GRID_SEEDS,
    METHODS,
    NEW_DOMAIN_EXPERT_FRACTION,
    NEW_DOMAINS,
    GridConfig,
    Run,
    grid,
    shown,
)
from smart_agents.comparison.starts import (
    grid_start,
    is_kept,
    partial_start,
    save_partial_starts,
    start_name,
)
from smart_agents.finetune import add_recipe_flags, recipe_from_args
from smart_agents.precision import PRECISIONS


def add_paper_table(subparsers) -> None:
    p = subparsers.add_parser(
        "paper-table",
        help="the paper's comparison grid (resumable), then its report",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--out", default=str(GridConfig.out), help="results.json files and the report")
    p.add_argument("--data", default=str(GridConfig.data), help="the zoo's datasets (build_zoo)")
    p.add_argument("--runs", default=str(GridConfig.runs), help="training state, not committed")
    p.add_argument(
        "--tasks",
        nargs="+",
        type=task_name,
        default=list(PAPER_TASKS),
        help="default: the paper's ten; the new unseen domains' candidates too: "
        f"{', '.join(NEW_DOMAIN_TASKS)} (those whose experts are kept)",
    )
    p.add_argument(
        "--methods",
        nargs="+",
        default=None,
        choices=list(METHODS),
        metavar="METHOD",
        help=f"of {', '.join(METHODS)} (default: all; with --curves or --held-aside: "
        f"{', '.join(CURVE_METHODS[:2])})",
    )
    # the report reads the grid's seeds only: another would train a cell no table shows
    p.add_argument(
        "--seeds",
        nargs="+",
        type=int,
        choices=list(GRID_SEEDS),
        default=list(GRID_SEEDS),
        metavar="SEED",
        help=f"of {', '.join(map(str, GRID_SEEDS))} (default: all)",
    )
    p.add_argument(
        "--jobs",
        type=positive_int,
        default=1,
        help="processes sharing the grid, usable cores // jobs threads each (on 2 cores, "
        "2 train 1.1-1.6x faster than 1: benchmarks/finetune_step.py)",
    )
    p.add_argument(
        "--curves",
        action="store_true",
        help=f"learning curves instead of the grid's cells: one {CURVE_STEPS}-step run per cell "
        f"(the recipe's schedule over all of them), scored at {', '.join(map(str, CURVE_BUDGETS))} "
        f"steps on the final and the held-aside episodes, in OUT/{CURVES}/",
    )
    p.add_argument(
        "--held-aside",
        action="store_true",
        help="score the grid's finished cells on the held-aside episodes (their budget "
        "candidates beside the curves'), training a cell again where its checkpoint is not here",
    )
    p.add_argument("--report-only", action="store_true", help="only regenerate the report")
    p.add_argument(
        "--rerun-differing",
        action="store_true",
        help="first remove the results and training state of both arms of every pair whose "
        "arms ran differently (precision or data; the report's Data section), and of every "
        "other start paired with a Scratch so removed, so that the grid runs them again here",
    )
    p.add_argument(
        "--save-state",
        action="store_true",
        help="only copy the state of each start being pretrained to OUT/pretrained/<name>.partial/ "
        "(commit or sync it with the results; the grid elsewhere goes on from there)",
    )
    p.add_argument(
        "--zoo",
        default=None,
        help="where each task's smart-exploratory-bc-<task> goes (default: ./zoo when run "
        "from a checkout, else nothing is published)",
    )
    p.add_argument("--no-publish", action="store_true", help="leave the zoo as it is")
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=None,
        help="how cells train and are scored (default: each learner's, bf16 where the CPU has "
        "it); on another CPU, the precision the grid's other cells were made in, so pairs match",
    )
    p.add_argument(
        "--pretrain-steps",
        type=int,
        default=None,
        help="the grid's own starts (default: the zoo's)",
    )
    p.add_argument(
        "--pretrain-preset", default=None, help="the grid's own starts (default: the zoo's)"
    )
    add_recipe_flags(p.add_argument_group("the finetuning recipe, the same for every method"))
    p.set_defaults(func=cmd_paper_table)


def cmd_paper_table(args) -> int:
    out = Path(args.out)
    from smart_agents.resources import zoo_dir

    zoo = None if args.no_publish else publish_to(args.zoo, zoo_dir())
    if args.save_state:
        grid_cfg = GridConfig(Path(args.data), out, Path(args.runs))
        saved = save_partial_starts(grid_cfg)
        for name, step in saved:
            print(f"{name}: state at step {step} in {shown(partial_start(name, grid_cfg))}")
        if not saved:
            print(f"no start is being pretrained under {args.runs}")
        return 0
    if args.rerun_differing and not args.report_only:
        for run in remove_differing(out, Path(args.runs)):
            print(f"removed {run.task} {run.method} seed {run.seed}: it runs again", flush=True)
    if not args.report_only:
        recipe = recipe_from_args(args)
        grid_cfg = GridConfig(
            Path(args.data),
            out,
            Path(args.runs),
            args.pretrain_steps,
            args.pretrain_preset,
            zoo=zoo,
            precision=args.precision,
        )
        methods = args.methods or (
            list(CURVE_METHODS[:2]) if args.curves or args.held_aside else list(METHODS)
        )
        dropped = dropped_new_domains(zoo_dir() / "experts")
        tasks = [t for t in args.tasks if t not in dropped]
        runs = grid(tasks, methods, args.seeds, CURVE_STEPS if args.curves else None)
        if args.held_aside:
            for line in run_held_aside(runs, recipe, grid_cfg):
                print(line, flush=True)
            return 0
        print(_work_left(runs, grid_cfg, args.jobs), flush=True)
        if args.jobs > 1:
            left = run_grid_in_processes(runs, recipe, grid_cfg, args.jobs)
        else:
            left = run_grid(runs, recipe, grid_cfg)
        if left:
            print(f"{len(left)} cell(s) left to the other processes running this grid")
    from smart_agents.comparison.report import (
        collect_results,
        read_results,
        report,
        summarize,
        update_model_cards,
    )

    path = report(out)
    print(f"report: {path}" if path else f"no results under {out} yet")
    if path is not None and zoo is not None:
        for card in update_model_cards(summarize(collect_results(read_results(out))), zoo):
            print(f"model card: {shown(card)}")
    return 0


def remove_differing(out: Path, runs: Path) -> list[Run]:
    """Remove the cells of every pair whose arms ran differently (and every start paired with a
    Scratch removed, so that its pair matches again): their results, held-aside scores and
    training state, so that the grid trains them afresh. Returns them."""
    import shutil

    from smart_agents.comparison.report import pair_checks
    from smart_agents.comparison.results import HELD_ASIDE, read_results

    pairs = pair_checks(read_results(out))
    redo = dict.fromkeys(run for a, b, same in pairs if same is False for run in (a, b))
    redo.update(dict.fromkeys(a for a, b, _ in pairs if b in redo))
    for run in redo:
        for name in (RESULTS, HELD_ASIDE):
            (run.folder(out) / name).unlink(missing_ok=True)
        shutil.rmtree(run.folder(runs), ignore_errors=True)
    return list(redo)


def dropped_new_domains(experts: Path) -> set[str]:
    """The new-domain candidates the grid does not run (an expert short of the published score,
    or others kept already), each announced in one line."""
    from smart_agents.comparison.report import new_domain_candidates

    dropped = {c["task"]: c for c in new_domain_candidates(experts) if c["kept"] is False}
    for task, c in dropped.items():
        print(
            f"{task}: skipped, a dropped new-domain candidate (its expert returns "
            f"{c['fraction']:.2f} of the published {c['published']:g}, under "
            f"{NEW_DOMAIN_EXPERT_FRACTION}, or {NEW_DOMAINS} others are kept)",
            flush=True,
        )
    return set(dropped)


def publish_to(zoo: str | None, package_zoo: Path) -> Path | None:
    """Where ``paper-table`` publishes the zoo's policies: ``--zoo``, else the checkout's own
    zoo when run from a checkout (``./zoo`` is the package's), else nowhere: an installed
    package is never written into."""
    if zoo is not None:
        return Path(zoo)
    here = Path.cwd() / "zoo"
    if here.is_dir() and here.resolve() == package_zoo.resolve():
        return here
    print(
        f"the zoo's policies are not published: {package_zoo} is an installed package's; "
        "pass --zoo DIR to publish them there (or --no-publish)",
        flush=True,
    )
    return None


def _work_left(runs: Sequence[Run], grid_cfg: GridConfig, jobs: int) -> str:
    """One line: how many cells are left and about how long they take on this CPU."""
    import torch

    from smart_agents.comparison.results import cell_minutes, hours_left, read_results
    from smart_agents.precision import resolve_precision

    left = [run for run in runs if not (run.folder(grid_cfg.out) / RESULTS).is_file()]
    if not left:
        return f"{len(runs)} of {len(runs)} cells have results: nothing left to run"
    precision = resolve_precision(grid_cfg.precision or "auto", torch.device("cpu"))
    hours, unknown = hours_left(left, cell_minutes(read_results(grid_cfg.out)), precision, jobs)
    starts = {start_name(METHODS[r.method], r.task) for r in left if grid_start(r)}
    pretrained = [n for n in starts if not is_kept(n, grid_cfg)]
    head = f"{len(left)} of {len(runs)} cells left"
    if unknown == len(left):  # nothing to time them by: no estimate rather than "0.0 h"
        line = f"{head}: no estimate yet, as none of their methods has a finished cell"
        return line + (f"; the grid pretrains {len(pretrained)} start(s)" if pretrained else "")
    line = (
        f"{head}: about {hours:.1f} h in {jobs} process(es) at the finished cells' median "
        f"minutes ({precision} here)"
    )
    not_counted = [f"{unknown} cells of methods with none finished yet"] if unknown else []
    if pretrained:
        not_counted.append(f"the {len(pretrained)} start(s) the grid pretrains")
    return line + (f", not counting {' or '.join(not_counted)}" if not_counted else "")

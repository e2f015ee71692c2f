"""The starts the comparison pretrains itself (:data:`~.spec.GRID_STARTS`): pretrained the
first time a cell needs one, locked while they train, and carried between machines part-way."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from smart_agents.catalog import PAPER_PRETRAIN_TASKS
from smart_agents.checkpoint import CONFIG_NAME
from smart_agents.comparison.spec import (
    GRID_STARTS,
    METHODS,
    GridConfig,
    GridStart,
    Method,
    Run,
    shown,
)
from smart_agents.data import layout
from smart_agents.files import exclusive_lock, last_replaced, replace_dir

PRETRAINED = "pretrained"  # under --out: the starts the grid pretrains, kept with the results


PARTIAL = ".partial"  # suffix of a start's pretraining state saved beside them


# What of a pretraining run's folder its resume needs (TensorBoard's files and last/ are remade).
CARRIED = ("resume", "train_config.json", "*.csv")


SAVE_STATE_TRIES = 3  # copies of a start's state tried while its trainer may replace it


def start_checkpoint(method: Method, task: str, grid_cfg: GridConfig) -> str | None:
    """Where ``method`` starts on ``task``: its zoo name, or the folder of a grid start,
    pretrained here (resumably) the first time a cell needs it."""
    if method.start not in GRID_STARTS:
        return method.start
    start = GRID_STARTS[method.start]
    name = start_name(method, task)
    kept = kept_start(name, grid_cfg)
    if is_kept(name, grid_cfg):
        return str(kept)
    # Another process of the grid may be pretraining it: wait for it, then use its result.
    with exclusive_lock(_start_lock(name, grid_cfg)):
        if is_kept(name, grid_cfg):
            return str(kept)
        return _pretrain_start(start, name, task, kept, grid_cfg)


def grid_start(run: Run) -> bool:
    return METHODS[run.method].start in GRID_STARTS


def start_name(method: Method, task: str) -> str:
    return f"{method.start}-{task}" if GRID_STARTS[method.start].single_task else method.start


def kept_start(name: str, grid_cfg: GridConfig) -> Path:
    return grid_cfg.out / PRETRAINED / name


def is_kept(name: str, grid_cfg: GridConfig) -> bool:
    """Whether the start ``name`` is pretrained: its folder is moved into place only when whole."""
    return (kept_start(name, grid_cfg) / CONFIG_NAME).is_file()


def _start_lock(name: str, grid_cfg: GridConfig) -> Path:
    return grid_cfg.runs / PRETRAINED / f"{name}.lock"


def partial_start(name: str, grid_cfg: GridConfig) -> Path:
    return grid_cfg.out / PRETRAINED / f"{name}{PARTIAL}"


def _pretraining_dir(name: str, grid_cfg: GridConfig) -> Path:
    return grid_cfg.runs / PRETRAINED / name


def _saved_step(run_dir: Path) -> int | None:
    """The step a pretraining run's resume state holds, or None if it has none."""
    folder = last_replaced(run_dir / "resume", "state.json")
    return None if folder is None else int(json.loads((folder / "state.json").read_text())["step"])


def _copy_state(source: Path, dest: Path) -> None:
    """Copy what resuming ``source``'s run needs (:data:`CARRIED`) into a new folder ``dest``."""
    resume = last_replaced(source / "resume", "state.json")
    dest.mkdir(parents=True)
    shutil.copytree(resume, dest / "resume")
    for pattern in CARRIED[1:]:
        for path in source.glob(pattern):
            shutil.copy2(path, dest / path.name)


def save_partial_starts(grid_cfg: GridConfig) -> list[tuple[str, int]]:
    """Copy the resume state of every start being pretrained under ``grid_cfg.runs`` to
    ``<out>/pretrained/<name>.partial/``, to commit or sync with the results: on a machine
    without ``runs/``, the grid resumes the start from there. Returns (name, step) of each.
    Safe while the grid runs: a state replaced during the copy is copied again."""
    saved = []
    for run_dir in sorted(p for p in (grid_cfg.runs / PRETRAINED).glob("*") if p.is_dir()):
        name = run_dir.name
        if is_kept(name, grid_cfg) or _saved_step(run_dir) is None:
            continue
        partial = partial_start(name, grid_cfg)
        tmp = partial.with_name(partial.name + ".tmp")
        for attempt in range(SAVE_STATE_TRIES):
            shutil.rmtree(tmp, ignore_errors=True)
            try:
                _copy_state(run_dir, tmp)
            except FileNotFoundError:  # the trainer swapped in a newer state meanwhile
                if attempt == SAVE_STATE_TRIES - 1:
                    raise
                continue
            break
        replace_dir(tmp, partial)
        saved.append((name, _saved_step(partial)))
    return saved


def _take_partial_start(name: str, grid_cfg: GridConfig) -> None:
    """Seed a start's pretraining folder from its saved state when that is further along."""
    partial, run_dir = partial_start(name, grid_cfg), _pretraining_dir(name, grid_cfg)
    saved = _saved_step(partial) if partial.is_dir() else None
    here = _saved_step(run_dir) if run_dir.is_dir() else None
    if saved is None or (here is not None and here >= saved):
        return
    shutil.rmtree(run_dir, ignore_errors=True)
    _copy_state(partial, run_dir)
    print(f"{name}: resuming its pretraining at step {saved} from {shown(partial)}", flush=True)


def start_in_progress(run: Run, grid_cfg: GridConfig) -> str | None:
    """The name of the cell's grid start when another process is pretraining it, else None."""
    method = METHODS[run.method]
    if method.start not in GRID_STARTS:
        return None
    name = start_name(method, run.task)
    if is_kept(name, grid_cfg):
        return None
    with exclusive_lock(_start_lock(name, grid_cfg), wait=False) as free:
        return None if free else name


def _pretrain_start(
    start: GridStart, name: str, task: str, kept: Path, grid_cfg: GridConfig
) -> str:
    from smart_agents.pretrain import RECIPE_PRESET, RECIPE_STEPS, pretrain, recipe_config

    steps = grid_cfg.pretrain_steps or RECIPE_STEPS
    missing = start_data_missing(start, task, grid_cfg)
    if missing is not None:
        raise FileNotFoundError(missing)
    if start.single_task:
        single = layout.single_task(grid_cfg.data, task)
        # One task's data of the mixture's five: as many passes over it in a fifth the steps.
        datasets, steps, weights = [single], steps // len(PAPER_PRETRAIN_TASKS), None
    else:
        datasets, weights = layout.pretraining_datasets(grid_cfg.data, "exploratory"), "paper"
    _take_partial_start(name, grid_cfg)
    cfg = recipe_config(
        datasets,
        _pretraining_dir(name, grid_cfg),
        method=start.method,
        steps=steps,
        preset=grid_cfg.pretrain_preset or RECIPE_PRESET,
        weights=weights,
        **{**grid_cfg.precision_fields(), **grid_cfg.pretrain_overrides},
    )
    last = pretrain(cfg, resume=True, command=f"smart-agents paper-table (the {name} start)")
    tmp = kept.with_name(kept.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(last, tmp)
    replace_dir(tmp, kept)
    shutil.rmtree(partial_start(name, grid_cfg), ignore_errors=True)
    return str(kept)


def start_data_missing(start: GridStart, task: str, grid_cfg: GridConfig) -> str | None:
    """The data a grid start pretrains on, with the command that makes it, if it is not made."""
    if start.single_task:
        single = layout.single_task(grid_cfg.data, task)
        if layout.is_finished(single):
            return None
        return (
            f"{single}: no finished single-task Exploratory data (make it with "
            f"`python examples/build_zoo.py --stages single --tasks {task}`)"
        )
    try:
        layout.pretraining_datasets(grid_cfg.data, "exploratory")
    except FileNotFoundError as exc:
        return str(exc)
    return None

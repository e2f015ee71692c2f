"""Running the comparison's cells: train, evaluate, write ``results.json``; one by one, side by
side in processes, or as several processes sharing one grid (each cell locked while it runs)."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import os
import shutil
import signal
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from smart_agents.comparison.results import (
    HELD_ASIDE,
    RESULTS,
    check_recipe,
    read_cell,
    training_record,
    training_seconds,
)
from smart_agents.comparison.spec import (
    CURVE_BUDGETS,
    EVAL_SEED,
    GRID_STARTS,
    HELD_ASIDE_EPISODES,
    HELD_ASIDE_SEED,
    METHODS,
    ZOO_POLICY,
    ZOO_POLICY_DTYPE,
    GridConfig,
    Method,
    Run,
    zoo_policy_name,
)
from smart_agents.comparison.starts import (
    is_kept,
    start_checkpoint,
    start_data_missing,
    start_in_progress,
    start_name,
)
from smart_agents.data import layout
from smart_agents.files import atomic_write_json, exclusive_lock, replace_dir, sha256_file
from smart_agents.finetune import Recipe
from smart_agents.provenance import provenance, usable_cpus

LOG = "log.txt"  # a side-by-side cell's output (run_side_by_side), in its training folder


INTERRUPTED = 130  # the exit status of a worker whose cell a signal stopped (the CLI exits so too)


# A retrained cell reproduces its results.json when its mean return over the same episodes is
# this close (the same CPU and precision give the same digits; another CPU, other floats).
REPRODUCED_RETURN = 0.05
PROGRESS_POLL_S = 2.0  # how often run_side_by_side's bars read their cells' logs


def train_curve(run_dir: Path) -> dict[str, list[float]]:
    """The training and validation losses a finetuning run logged, for the report's curves."""
    curve: dict[str, list[float]] = {}
    for name, column in (("log.csv", "loss"), ("val.csv", "val_loss")):
        path = run_dir / name
        if path.is_file():
            with path.open() as f:
                rows = [r for r in csv.DictReader(f) if r.get(column)]
            curve[f"{column}_step"] = [float(r["step"]) for r in rows]
            curve[column] = [round(float(r[column]), 6) for r in rows]
    return curve


def missing_input(run: Run, grid_cfg: GridConfig) -> str | None:
    """What a cell needs that is not made yet (its data, its zoo start), with the command that
    makes it; None when it can run."""
    method = METHODS[run.method]
    dataset = layout.downstream(grid_cfg.data, method.family, run.task)
    if not layout.is_finished(dataset):
        stage = {"bc": "demos", "rtg": "replay"}[method.family]
        return (
            f"{dataset} (python examples/build_zoo.py --stages experts {stage} --tasks {run.task})"
        )
    if method.start is not None and method.start not in GRID_STARTS:
        from smart_agents import zoo as registry

        if method.start not in registry.names():
            return f"the zoo checkpoint {method.start} (python examples/build_zoo.py --stages pretrain)"
    if method.start in GRID_STARTS:
        name = start_name(method, run.task)
        if not is_kept(name, grid_cfg):
            # The start is pretrained by the first cell that needs it, from this data.
            return start_data_missing(GRID_STARTS[method.start], run.task, grid_cfg)
    return None


def learn(run: Run, recipe: Recipe, grid_cfg: GridConfig, method: Method | None = None) -> Path:
    """Train one cell's policy (``method``: default ``METHODS[run.method]``); returns the folder
    of its last checkpoint."""
    method = method or METHODS[run.method]
    dataset = layout.downstream(grid_cfg.data, method.family, run.task)
    work = run.folder(grid_cfg.runs)
    if method.learner == "sac":
        from smart_agents.baselines.sb3 import POLICY_DIR, steps_in_dataset, train_sb3

        # An hour or more on one core: it resumes from its last episode start.
        steps = steps_in_dataset(dataset)
        train_sb3("sac", run.task, steps, seed=run.seed, out_dir=work, resume=True)
        return work / POLICY_DIR
    start = start_checkpoint(method, run.task, grid_cfg)
    train = recipe.train_config(out_dir=str(work), seed=run.seed, **grid_cfg.precision_fields())
    if method.learner == "dt":
        from smart_agents.baselines.dt import finetune_dt

        return finetune_dt(
            start,
            dataset,
            train,
            augment_shift=recipe.augment_shift,
            body_lr_scale=recipe.body_lr_scale,
            resume=True,
        )
    from smart_agents.finetune import FinetuneConfig, finetune

    cfg = FinetuneConfig(
        task=run.task,
        dataset=str(dataset),
        checkpoint=start,
        scratch=method.scratch,
        method=method.family,
        eval_episodes=0,  # the score is the last checkpoint's: nothing is picked on returns
        body_lr_scale=recipe.body_lr_scale,
        augment_shift=recipe.augment_shift,
        rtg_layers=recipe.rtg_layers,
        train=train,
    )
    return finetune(cfg, resume=True).last


def run_one(
    run: Run, recipe: Recipe, grid_cfg: GridConfig, method: Method | None = None
) -> dict[str, Any]:
    """Train and evaluate one grid cell (or a learning curve's run, :func:`run_curve`); returns
    (and writes) its results.json payload."""
    from smart_agents.baselines.cli import load_any_policy
    from smart_agents.evaluate import evaluate, write_results_json

    method = method or METHODS[run.method]
    if run.steps is not None:
        return run_curve(run, recipe, grid_cfg, method)
    t0 = time.perf_counter()
    dataset = layout.downstream(grid_cfg.data, method.family, run.task)
    last = learn(run, recipe, grid_cfg, method)
    train_s = training_seconds(last)
    if train_s is None:  # a learner that does not record it: this call's time
        train_s = time.perf_counter() - t0
    precision = training_record(last).get("precision")
    policy = load_any_policy(str(last), task=run.task, precision=grid_cfg.precision)
    evaluation = evaluate(policy, run.task, n_episodes=recipe.episodes, seed=EVAL_SEED)
    folder = run.folder(grid_cfg.out)
    write_results_json(
        folder / RESULTS,
        {run.method: evaluation},
        task=run.task,
        method=run.method,
        seed=run.seed,
        recipe=dataclasses.asdict(recipe),
        start=None if method.learner == "sac" else method.start,
        checkpoint=str(last),
        # Which data it learned from: datasets re-made on another CPU can differ in their floats.
        dataset_sha256=sha256_file(dataset / "meta.json"),
        # bf16 where the CPU computes it natively, else fp32: machines differ.
        precision=precision,
        provenance=provenance(precision, dataset),
        train_wall_time_s=round(train_s, 1),
        curve=train_curve(last.parent),
    )
    return json.loads((folder / RESULTS).read_text())


def curve_recipe(recipe: Recipe, steps: int) -> Recipe:
    """``recipe`` with its schedule stretched over ``steps``, keeping the weights at each of
    :data:`CURVE_BUDGETS` below ``steps`` and at ``steps``: one run gives every budget's
    policy."""
    budgets = [b for b in CURVE_BUDGETS if b < steps] + [steps]
    overrides = {**recipe.overrides, "snapshot_steps": budgets}
    return dataclasses.replace(recipe, steps=steps, overrides=overrides)


def score_checkpoint(
    checkpoint: Path, task: str, episodes: int, precision: str | None = None
) -> dict[str, Any]:
    """A checkpoint's score on the grid's final episodes and on the held-aside ones (run in
    ``precision``, None: the policy's default), kept in ``<checkpoint>.scores.json`` so that a
    killed run does not evaluate it again."""
    from smart_agents.baselines.cli import load_any_policy
    from smart_agents.evaluate import evaluate

    kept = checkpoint.with_name(checkpoint.name + ".scores.json")
    if kept.is_file():
        return json.loads(kept.read_text())
    policy = load_any_policy(str(checkpoint), task=task, precision=precision)
    held_aside = evaluate(policy, task, n_episodes=HELD_ASIDE_EPISODES, seed=HELD_ASIDE_SEED)
    scores = {
        "eval": evaluate(policy, task, n_episodes=episodes, seed=EVAL_SEED).to_dict(),
        "held_aside": held_aside.to_dict(),
        "train_wall_time_s": training_seconds(checkpoint),
    }
    atomic_write_json(kept, scores)
    return scores


def run_curve(run: Run, recipe: Recipe, grid_cfg: GridConfig, method: Method) -> dict[str, Any]:
    """Train a learning curve's run (``run.steps`` steps, the recipe's schedule over all of
    them), score its weights at every budget on the grid's episodes and the held-aside ones,
    and write its results.json: ``budgets`` maps each budget to its scores; ``results`` holds
    the last one's, as a grid cell's does."""
    from smart_agents.evaluate import write_results_json
    from smart_agents.train import SNAPSHOTS

    long = curve_recipe(recipe, run.steps)
    last = learn(run, long, grid_cfg, method)
    snapshots = last.parent / SNAPSHOTS
    budgets = {
        str(b): score_checkpoint(
            snapshots / f"step-{b}", run.task, recipe.episodes, grid_cfg.precision
        )
        for b in long.overrides["snapshot_steps"]
    }
    dataset = layout.downstream(grid_cfg.data, method.family, run.task)
    precision = training_record(last).get("precision")
    folder = run.folder(grid_cfg.out)
    write_results_json(
        folder / RESULTS,
        {run.method: budgets[str(run.steps)]["eval"]},
        task=run.task,
        method=run.method,
        seed=run.seed,
        steps=run.steps,
        recipe=dataclasses.asdict(recipe),  # the grid's, its steps stretched to ``steps``
        start=method.start,
        checkpoint=str(last),
        budgets=budgets,
        precision=precision,
        provenance=provenance(precision, dataset),
        train_wall_time_s=training_seconds(last),
        curve=train_curve(last.parent),
    )
    return json.loads((folder / RESULTS).read_text())


def score_held_aside(run: Run, recipe: Recipe, grid_cfg: GridConfig) -> dict[str, Any]:
    """Score a finished grid cell's policy on the held-aside episodes, into ``held_aside.json``
    beside its results: a budget candidate like a curve's checkpoints. Where this machine
    lacks the cell's checkpoint it is trained again (the same recipe, data and seed), and
    scored on the grid's episodes too, so that the file says whether it reproduces the cell."""
    method = METHODS[run.method]
    folder = run.folder(grid_cfg.out)
    path = folder / HELD_ASIDE
    if path.is_file():
        return json.loads(path.read_text())
    cell = read_cell(folder / RESULTS)
    last = learn(run, recipe, grid_cfg, method)
    scores = score_checkpoint(last, run.task, recipe.episodes, grid_cfg.precision)
    dataset = layout.downstream(grid_cfg.data, method.family, run.task)
    precision = training_record(last).get("precision")
    cell_mean = cell["results"][run.method]["mean"]
    payload = {
        "task": run.task,
        "method": run.method,
        "seed": run.seed,
        **scores,
        "cell_mean": cell_mean,  # the cell's own score, beside this checkpoint's "eval"
        "reproduces_cell": abs(scores["eval"]["mean"] - cell_mean) < REPRODUCED_RETURN,
        "provenance": provenance(precision, dataset),
    }
    atomic_write_json(path, payload)
    return payload


def run_side_by_side(
    cells: Sequence[tuple[Run, Method]],
    recipe: Recipe,
    grid_cfg: GridConfig,
    jobs: int,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """:func:`run_one` for each (run, method), ``jobs`` at a time, each in a process of its own
    with ``usable_cpus() // jobs`` torch threads; returns their payloads in order.

    On a small CPU this is the faster way to run several cells: the BC step is convolutions and
    copies that gain little from a second thread, while a second process doubles the work done.
    Each process writes its output to ``log.txt`` in its cell's training folder; a progress bar
    per cell follows the steps its trainer logs. ``jobs=1`` runs the cells here, one by one.
    """
    pool, threads = _worker_pool(jobs)
    if jobs == 1 or len(cells) == 1:
        pool.shutdown()  # never started: no work was submitted
        return [run_one(run, recipe, grid_cfg, method) for run, method in cells]
    from tqdm.auto import tqdm

    folders = [run.folder(grid_cfg.runs) for run, _ in cells]
    with pool:
        futures = [
            pool.submit(_run_one_logged, run, recipe, grid_cfg, method, threads, folder / LOG)
            for (run, method), folder in zip(cells, folders)
        ]
        bars = [
            tqdm(
                total=recipe.steps,
                desc=f"{run.method} seed {run.seed}",
                unit="step",
                position=i,
                disable=not progress,
            )
            for i, (run, _) in enumerate(cells)
        ]
        shown: list[tuple[int, str] | None] = [None] * len(cells)
        while True:
            for i, (bar, folder, future) in enumerate(zip(bars, folders, futures)):
                step = recipe.steps if future.done() else _logged_step(folder)
                state = "done" if future.done() else "evaluating" if step >= recipe.steps else ""
                if shown[i] != (step, state):  # redraw only what changed
                    bar.n, shown[i] = step, (step, state)
                    bar.set_postfix_str(state, refresh=False)
                    bar.refresh()
            if all(f.done() for f in futures):
                break
            time.sleep(PROGRESS_POLL_S)
        for bar in bars:
            bar.close()
        return [f.result() for f in futures]


def _worker_pool(jobs: int):
    """A pool of ``jobs`` worker processes (not started until used) and the torch threads each
    gets: ``usable_cpus() // jobs``. Spawned: a fresh interpreter each, not a fork of this one's
    threads and torch state. Each one ends with this process (:func:`_end_with_parent`), from
    its start: an idle worker too, which would otherwise wait for work forever, since every
    worker holds the task queue's write end and so never reads its end."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(jobs, mp_context=context, initializer=_end_with_parent)
    return pool, max(1, usable_cpus() // jobs)


def _run_one_logged(
    run: Run, recipe: Recipe, grid_cfg: GridConfig, method: Method, threads: int, log: Path
) -> dict[str, Any]:
    """:func:`run_one` in a worker process: ``threads`` torch threads, its output to ``log``."""
    with _worker(threads, log, stdout=True):
        return run_one(run, recipe, grid_cfg, method)


@contextlib.contextmanager
def _worker(threads: int, log: Path, stdout: bool) -> Iterator[None]:
    """A worker process's task (see :func:`_worker_setup`). A task the trainer stopped on a
    signal (its state saved) ends the process: the signal was the parent's death
    (:func:`_end_with_parent`) or an interrupt of the whole grid, and the pool would otherwise
    wait, idle but holding its memory, for work nobody sends."""
    _worker_setup(threads, log, stdout)
    try:
        yield
    except KeyboardInterrupt as exc:
        print(exc, file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(INTERRUPTED)


def _worker_setup(threads: int, log: Path, stdout: bool) -> None:
    """A worker process's torch threads, and its stderr (progress bars), and stdout if asked,
    appended to ``log``: the file descriptors too, so what C++ code prints lands there."""
    import torch

    torch.set_num_threads(threads)
    log.parent.mkdir(parents=True, exist_ok=True)
    f = open(log, "a", buffering=1)  # noqa: SIM115 (open for the process's life)
    os.dup2(f.fileno(), 2)
    sys.stderr = f
    if stdout:
        os.dup2(f.fileno(), 1)
        sys.stdout = f
    else:  # its lines reach the parent's terminal or log as they are printed
        sys.stdout.reconfigure(line_buffering=True)


def _end_with_parent() -> None:
    """Have the kernel send this worker SIGTERM when its parent dies (Linux), as the trainer
    handles it: it saves its state and stops. A grid whose process is killed would otherwise
    leave its workers training on, unseen, beside the next run of the same command."""
    import ctypes

    if sys.platform.startswith("linux"):
        PR_SET_PDEATHSIG = 1  # from <sys/prctl.h>
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        import multiprocessing

        parent = multiprocessing.parent_process()
        if parent is not None and os.getppid() != parent.pid:  # it died before the call
            os.kill(os.getpid(), signal.SIGTERM)


def _logged_step(folder: Path) -> int:
    """The last step a trainer wrote to ``folder/log.csv`` (0 before its first row)."""
    try:
        text = (folder / "log.csv").read_text()
    except FileNotFoundError:
        return 0
    lines = text.splitlines()
    if not text.endswith("\n"):
        lines = lines[:-1]  # a row being written
    if len(lines) < 2:
        return 0
    return int(float(lines[-1].split(",")[lines[0].split(",").index("step")]))


def run_grid(
    runs: Sequence[Run],
    recipe: Recipe,
    grid_cfg: GridConfig,
    progress: bool = True,
    only_ran: bool = False,
) -> list[Run]:
    """Run every cell without a results.json, printing one line per cell; returns the cells
    left to other processes.

    Several processes may share one grid (``--out`` and ``--runs``): a cell another process is
    running, or whose start (:data:`GRID_STARTS`) another is pretraining, is passed over and
    tried again after the pass, for as long as a pass runs something; so no process sits idle
    while a cell is left that it can run. A grid is one recipe: finished cells made with
    another one stop it before anything runs (:func:`check_recipe`).
    """
    check_recipe(runs, recipe, grid_cfg.out)
    pending = list(enumerate(runs, 1))
    while pending:
        busy, ran = [], False
        for i, run in pending:
            label = f"[{i}/{len(runs)}] {run.task} {run.method} seed {run.seed}"
            outcome = _run_cell(run, label, recipe, grid_cfg, progress, only_ran)
            if outcome == "busy":
                busy.append((i, run))
            ran = ran or outcome == "ran"
        if not ran:
            return [run for _, run in busy]
        pending = busy
    return []


def run_grid_in_processes(
    runs: Sequence[Run], recipe: Recipe, grid_cfg: GridConfig, jobs: int
) -> list[Run]:
    """:func:`run_grid` in ``jobs`` processes sharing the grid (its locks keep them apart), with
    ``usable_cpus() // jobs`` torch threads each: what ``--jobs`` runs. Their lines, one per cell,
    come here; each one's training output (progress bars) goes to ``<runs>/worker<i>.log``.
    Returns the cells left to processes outside this call."""
    pool, threads = _worker_pool(jobs)
    check_recipe(runs, recipe, grid_cfg.out)  # once, before any process starts
    with pool:
        logs = [grid_cfg.runs / f"worker{i}.log" for i in range(jobs)]
        # The first process prints a line for every cell; the others only for the cells they
        # run, so that no line comes twice.
        lefts = pool.map(
            _grid_worker,
            [runs] * jobs,
            [recipe] * jobs,
            [grid_cfg] * jobs,
            [threads] * jobs,
            logs,
            [i > 0 for i in range(jobs)],
        )
        left = {run for runs_left in lefts for run in runs_left}
    return [
        run for run in runs if run in left and not (run.folder(grid_cfg.out) / RESULTS).is_file()
    ]


def _grid_worker(
    runs: Sequence[Run],
    recipe: Recipe,
    grid_cfg: GridConfig,
    threads: int,
    log: Path,
    only_ran: bool,
) -> list[Run]:
    with _worker(threads, log, stdout=False):
        return run_grid(runs, recipe, grid_cfg, only_ran=only_ran)


def _run_cell(
    run: Run,
    label: str,
    recipe: Recipe,
    grid_cfg: GridConfig,
    progress: bool,
    only_ran: bool = False,
) -> str:
    """One cell of :func:`run_grid`: "done", "waits" (an input is not made), "busy" (another
    process has it or its start) or "ran". ``only_ran``: print only the line of a cell run."""
    quiet = lambda *a, **k: None  # noqa: E731
    say = quiet if only_ran or not progress else print
    done = run.folder(grid_cfg.out) / RESULTS
    if done.is_file():
        say(f"{label}: done")
        return "done"
    # A start another process pretrains has its data there: ask again after the pass.
    start = start_in_progress(run, grid_cfg)
    if start is not None:
        say(f"{label}: its start {start} is being pretrained in another process")
        return "busy"
    missing = missing_input(run, grid_cfg)
    if missing is not None:  # a later run of the same command picks it up
        say(f"{label}: waits for {missing}")
        return "waits"
    t0 = time.perf_counter()
    with exclusive_lock(run.folder(grid_cfg.runs).with_suffix(".lock"), wait=False) as mine:
        if not mine or done.is_file():  # running, or finished meanwhile, in another process
            say(f"{label}: {'done' if done.is_file() else 'running in another process'}")
            return "done" if done.is_file() else "busy"
        payload = run_one(run, recipe, grid_cfg)
        if grid_cfg.zoo is not None and (run.method, run.seed) == ZOO_POLICY and run.steps is None:
            publish(run, payload, grid_cfg.zoo)
    r = payload["results"][run.method]
    (print if progress else quiet)(
        f"{label}: return {r['mean']:.1f} ± {r['std']:.1f}, normalized "
        f"{r['normalized_score']:.3f} ({(time.perf_counter() - t0) / 60:.1f} min)",
        flush=True,
    )
    return "ran"


def publish(run: Run, payload: dict[str, Any], zoo: Path) -> Path:
    """Copy a cell's last checkpoint into ``zoo`` as ``smart-exploratory-bc-<task>`` and
    register it (base ``smart-exploratory``), its measured score in its card and description."""
    import torch

    from smart_agents import zoo as registry
    from smart_agents.checkpoint import store_weights_as

    method = METHODS[run.method]
    name = zoo_policy_name(run.task)
    folder = zoo / name
    tmp = zoo / f"{name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(payload["checkpoint"], tmp, ignore=shutil.ignore_patterns("*.png"))
    store_weights_as(tmp, getattr(torch, ZOO_POLICY_DTYPE))
    r = payload["results"][run.method]
    score = (
        f"return {r['mean']:.1f} ± {r['std']:.1f} over {r['n_episodes']} fresh episodes, "
        f"normalised score {r['normalized_score']:.3f}"
    )
    card = tmp / "README.md"
    card.write_text(
        card.read_text().rstrip("\n")
        + f"\n\n## In the comparison\n\nThe seed-{run.seed} `{run.method}` cell of "
        f"`smart-agents paper-table` (`results/{run.task}/{run.method}/seed{run.seed}`): "
        f"{score}.\n\nStored in {ZOO_POLICY_DTYPE} to keep the zoo small (loading converts to "
        f"float32); the score above was measured with the float32 weights.\n"
    )
    replace_dir(tmp, folder)
    registry.register(
        name,
        folder,
        f"{method.start} finetuned with {method.family.upper()} on {run.task} (20 expert "
        f"episodes; seed {run.seed} of the comparison): {score}",
        base=method.start,
        task=run.task,
        zoo_dir=zoo,
    )
    return folder


def run_held_aside(runs: Sequence[Run], recipe: Recipe, grid_cfg: GridConfig) -> Iterator[str]:
    """:func:`score_held_aside` for each finished cell of ``runs`` not scored yet, one line per
    cell; a cell another process is scoring is passed over (several processes may share it)."""
    for i, run in enumerate(runs, 1):
        label = f"[{i}/{len(runs)}] {run.task} {run.method} seed {run.seed}"
        folder = run.folder(grid_cfg.out)
        if not (folder / RESULTS).is_file():
            yield f"{label}: no results.json yet (run the grid's cell first)"
            continue
        if (folder / HELD_ASIDE).is_file():
            yield f"{label}: done"
            continue
        lock = run.folder(grid_cfg.runs).with_suffix(".lock")
        with exclusive_lock(lock, wait=False) as mine:
            if not mine:
                yield f"{label}: running in another process"
                continue
            t0 = time.perf_counter()
            r = score_held_aside(run, recipe, grid_cfg)
        yield (
            f"{label}: held-aside return {r['held_aside']['mean']:.1f}, normalized "
            f"{r['held_aside']['normalized_score']:.3f}; reproduces the cell: "
            f"{r['reproduces_cell']} ({(time.perf_counter() - t0) / 60:.1f} min)"
        )

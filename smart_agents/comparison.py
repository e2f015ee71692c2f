"""The paper's comparison: every method on every task and seed, one recipe, one resumable command.

``smart-agents paper-table --out results/`` runs each (task, method, seed) of the grid that has
no ``results.json`` yet, each in its own folder::

    results/<task>/<method>/seed<k>/
      train/          the finetuning run (checkpoints, logs)
      results.json    50 fresh episodes of the *last* checkpoint (no selection on returns)

then regenerates ``results/paper_table.md`` and ``results/paper_table.png`` from every
``results.json`` there. A killed run leaves no ``results.json``, so the next invocation redoes it
from its resume state. Methods are finetuning recipes from a starting point:

- ``bc-scratch``, ``bc-smart-exploratory``, ``bc-smart-random``: BC on the task's expert
  demonstrations (``DATA/demos/<task>``) from random weights or a zoo checkpoint;
- ``rtg-scratch``, ``rtg-smart-exploratory``: return-conditioned on its Sampled Replay
  (``DATA/replay/<task>``).

Scratch keeps the pretrained checkpoint's architecture (``scratch=True``), so a method and its
baseline differ only in their starting weights. Scores: mean return over the episodes, normalised
by the catalog's expert score; over seeds, their mean and standard deviation; relative
improvement ``(method - scratch) / scratch`` of the seed means.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from smart_agents.catalog import get_task
from smart_agents.files import atomic_write_text

RESULTS = "results.json"
# method: (finetuning method, starting checkpoint, from scratch)
METHODS: dict[str, tuple[str, str, bool]] = {
    "bc-scratch": ("bc", "smart-exploratory", True),
    "bc-smart-exploratory": ("bc", "smart-exploratory", False),
    "bc-smart-random": ("bc", "smart-random", False),
    "rtg-scratch": ("rtg", "smart-exploratory", True),
    "rtg-smart-exploratory": ("rtg", "smart-exploratory", False),
}
SCRATCH = {"bc": "bc-scratch", "rtg": "rtg-scratch"}
DATA_SUBDIR = {"bc": "demos", "rtg": "replay"}
EVAL_SEED = 100_000  # final evaluation episodes, apart from training's and validation's seeds


@dataclass(frozen=True)
class Run:
    task: str
    method: str
    seed: int

    def folder(self, out: Path) -> Path:
        return out / self.task / self.method / f"seed{self.seed}"


@dataclass
class Recipe:
    """The finetuning recipe every method and its Scratch baseline share (``FinetuneConfig``
    and ``TrainConfig`` fields; ``steps`` in all)."""

    steps: int = 2000
    batch_size: int = 32
    lr: float = 6e-4
    body_lr_scale: float = 1.0
    augment_shift: int = 0
    holdout: float = 0.0
    val_every: int = 0
    early_stop_patience: int = 0
    episodes: int = 50
    overrides: dict[str, Any] = field(default_factory=dict)  # more TrainConfig fields


def grid(tasks: Sequence[str], methods: Sequence[str], seeds: Sequence[int]) -> list[Run]:
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; known: {', '.join(METHODS)}")
    return [Run(get_task(t).name, m, int(s)) for t in tasks for m in methods for s in seeds]


def run_one(run: Run, recipe: Recipe, data: Path, out: Path) -> dict[str, Any]:
    """Finetune and evaluate one grid cell; returns (and writes) its results.json payload."""
    from smart_agents.evaluate import evaluate, write_results_json
    from smart_agents.finetune import FinetuneConfig, finetune
    from smart_agents.policy import SMARTPolicy
    from smart_agents.train import TrainConfig

    method, checkpoint, scratch = METHODS[run.method]
    folder = run.folder(out)
    epochs = 1
    train = TrainConfig(
        out_dir=str(folder / "train"),
        epochs=epochs,
        steps_per_epoch=recipe.steps,
        batch_size=recipe.batch_size,
        lr=recipe.lr,
        seed=run.seed,
        holdout=recipe.holdout,
        val_every=recipe.val_every,
        restore_best_val=recipe.holdout > 0 and recipe.val_every > 0,
        early_stop_patience=recipe.early_stop_patience,
        **recipe.overrides,
    )
    cfg = FinetuneConfig(
        task=run.task,
        dataset=str(data / DATA_SUBDIR[method] / run.task),
        checkpoint=checkpoint,
        scratch=scratch,
        method=method,
        eval_episodes=0,  # the score is the last checkpoint's: nothing is picked on returns
        body_lr_scale=recipe.body_lr_scale,
        augment_shift=recipe.augment_shift,
        train=train,
    )
    t0 = time.perf_counter()
    result = finetune(cfg, resume=True)
    train_s = time.perf_counter() - t0
    policy = SMARTPolicy.from_pretrained(result.last, task=run.task)
    evaluation = evaluate(policy, run.task, n_episodes=recipe.episodes, seed=EVAL_SEED)
    write_results_json(
        folder / RESULTS,
        {run.method: evaluation},
        task=run.task,
        method=run.method,
        seed=run.seed,
        recipe=dataclasses.asdict(recipe),
        checkpoint=str(result.last),
        train_wall_time_s=round(train_s, 1),
    )
    return json.loads((folder / RESULTS).read_text())


def run_grid(
    runs: Sequence[Run], recipe: Recipe, data: Path, out: Path, progress: bool = True
) -> None:
    """Run every cell without a results.json, printing one line per cell."""
    for i, run in enumerate(runs, 1):
        done = run.folder(out) / RESULTS
        label = f"[{i}/{len(runs)}] {run.task} {run.method} seed {run.seed}"
        if done.is_file():
            if progress:
                print(f"{label}: done")
            continue
        t0 = time.perf_counter()
        payload = run_one(run, recipe, data, out)
        r = payload["results"][run.method]
        if progress:
            print(
                f"{label}: return {r['mean']:.1f} ± {r['std']:.1f}, normalized "
                f"{r['normalized_score']:.3f} ({(time.perf_counter() - t0) / 60:.1f} min)",
                flush=True,
            )


# -- the report ------------------------------------------------------------------------------


def collect_results(out: Path) -> dict[tuple[str, str], dict[int, float]]:
    """{(task, method): {seed: normalized score}} from every results.json under ``out``."""
    scores: dict[tuple[str, str], dict[int, float]] = {}
    for path in sorted(out.glob(f"*/*/seed*/{RESULTS}")):
        payload = json.loads(path.read_text())
        r = payload["results"][payload["method"]]
        scores.setdefault((payload["task"], payload["method"]), {})[int(payload["seed"])] = float(
            r["normalized_score"]
        )
    return scores


def summarize(scores: dict[tuple[str, str], dict[int, float]]) -> list[dict[str, Any]]:
    """One row per (task, method): seed mean and std of the normalised score, relative
    improvement over the same family's Scratch, and the seeds it has."""
    rows = []
    for (task, method), by_seed in sorted(scores.items()):
        values = np.array(list(by_seed.values()))
        scratch = scores.get((task, SCRATCH[METHODS[method][0]]))
        rel = None
        if scratch and method not in SCRATCH.values():
            base = float(np.mean(list(scratch.values())))
            rel = (float(values.mean()) - base) / base if base else None
        rows.append(
            {
                "task": task,
                "method": method,
                "mean": float(values.mean()),
                "std": float(values.std()),
                "seeds": sorted(by_seed),
                "relative_improvement": rel,
            }
        )
    return rows


def report(out: Path) -> Path | None:
    """Write ``paper_table.md`` and ``paper_table.png`` from the results under ``out``."""
    rows = summarize(collect_results(out))
    if not rows:
        return None
    methods = list(dict.fromkeys(r["method"] for r in rows))
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    cell = {(r["task"], r["method"]): r for r in rows}
    lines = [
        "# The comparison",
        "",
        "Normalised score (return / the catalog's expert score) of the last checkpoint over "
        "50 fresh episodes: mean ± std over seeds (relative improvement over Scratch). Made by "
        "`smart-agents paper-table`.",
        "",
        "| task | " + " | ".join(methods) + " |",
        "|---|" + "---:|" * len(methods),
    ]
    for task in tasks:
        cells = []
        for m in methods:
            r = cell.get((task, m))
            if r is None:
                cells.append("-")
                continue
            rel = r["relative_improvement"]
            extra = f" ({rel:+.0%})" if rel is not None else ""
            n = f" [{len(r['seeds'])}]" if len(r["seeds"]) < 3 else ""
            cells.append(f"{r['mean']:.3f} ± {r['std']:.3f}{extra}{n}")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    lines += ["", "[n]: only n seeds so far.", ""]
    for method in methods:
        rels = [r["relative_improvement"] for r in rows if r["method"] == method]
        rels = [x for x in rels if x is not None]
        if rels:
            wins = sum(x > 0 for x in rels)
            lines.append(
                f"- {method}: beats Scratch on {wins} of {len(rels)} tasks, mean relative "
                f"improvement {np.mean(rels):+.1%}"
            )
    path = out / "paper_table.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    plot_grid(rows, out / "paper_table.png")
    return path


def plot_grid(rows: list[dict[str, Any]], path: Path) -> Path:
    """Per-task bars of each method's seed mean, with every seed as a dot."""
    from smart_agents.evaluate import _figure

    scores = collect_results(path.parent)
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    fig, ax = _figure(max(6.0, 1.2 * len(tasks) * max(1, len(methods)) / 2), 4.0)
    width = 0.8 / len(methods)
    for j, method in enumerate(methods):
        xs = np.arange(len(tasks)) + (j - (len(methods) - 1) / 2) * width
        means = [np.mean(list(scores.get((t, method), {}).values()) or [np.nan]) for t in tasks]
        ax.bar(xs, means, width, label=method)
        for x, t in zip(xs, tasks):
            seeds = list(scores.get((t, method), {}).values())
            ax.scatter([x] * len(seeds), seeds, s=8, color="black", zorder=3)
    ax.set_xticks(np.arange(len(tasks)), tasks, rotation=30, ha="right")
    ax.set_ylabel("normalised score")
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)
    fig.savefig(path, dpi=120)
    return path


# -- command line ----------------------------------------------------------------------------


def add_paper_table(subparsers) -> None:
    from smart_agents.catalog import task_names

    p = subparsers.add_parser(
        "paper-table",
        help="the paper's comparison grid (resumable), then its report",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--out", default="results")
    p.add_argument("--data", default="data", help="holds demos/<task> and replay/<task>")
    default_tasks = task_names("pretrain") + task_names("unseen-task") + task_names("unseen-domain")
    p.add_argument("--tasks", nargs="+", default=default_tasks)
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--report-only", action="store_true", help="only regenerate the report")
    for f in dataclasses.fields(Recipe):
        if f.name != "overrides":
            p.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default)
    p.set_defaults(func=cmd_paper_table)


def cmd_paper_table(args) -> int:
    out = Path(args.out)
    if not args.report_only:
        recipe = Recipe(
            **{
                f.name: getattr(args, f.name)
                for f in dataclasses.fields(Recipe)
                if f.name != "overrides"
            }
        )
        run_grid(grid(args.tasks, args.methods, args.seeds), recipe, Path(args.data), out)
    path = report(out)
    print(f"report: {path}" if path else f"no results under {out} yet")
    return 0

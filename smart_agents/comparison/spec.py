"""The comparison's spec: its methods, seeds, the starts it pretrains itself, and its cells.

What a cell *is* lives here; running cells (:mod:`.run`), their results (:mod:`.results`) and
the report (:mod:`.report`) build on it, never the other way round.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from smart_agents.catalog import get_task
from smart_agents.data import layout

# The baselines' four tasks: one pretraining task, one unseen task, both unseen domains.
BASELINE_TASKS = ("cartpole-swingup", "walker-walk", "pendulum-swingup", "finger-spin")


EVAL_SEED = 100_000  # final evaluation episodes, apart from training's and validation's seeds
# Held-aside episodes, never the final ones: where a budget is chosen (the recipe was tuned on
# them too, examples/tune_recipe.py).
HELD_ASIDE_SEED = 200_000
HELD_ASIDE_EPISODES = 20
# Learning curves: one run of CURVE_STEPS (the recipe's schedule stretched over them) per cell,
# its weights scored at each budget; under OUT/curves/steps<n>/.
CURVES = "curves"
CURVE_STEPS = 4000
CURVE_BUDGETS = (500, 1000, 2000, 4000)
CURVE_METHODS = ("bc-scratch", "bc-smart-exploratory", "bc-smart-random")
# New unseen domains (catalog role "new-domain"): a candidate is kept when its SAC expert's
# return reaches this fraction of the published score its catalog entry names, and the
# comparison keeps NEW_DOMAINS of them, each run with NEW_DOMAIN_METHODS.
NEW_DOMAIN_EXPERT_FRACTION = 0.6
NEW_DOMAINS = 3
NEW_DOMAIN_METHODS = CURVE_METHODS


LEARNERS = ("ct", "dt", "sac")


@dataclass(frozen=True)
class Method:
    """A column of the grid: how a policy for a task is learned.

    ``family`` is the data ("bc": expert demos, "rtg": Sampled Replay) and the Scratch the
    method is compared with; ``start`` a zoo checkpoint or one of :data:`GRID_STARTS`;
    ``learner`` "ct" (Control Transformer finetuning), "dt" (Decision Transformer finetuning)
    or "sac" (SB3 SAC online, no start); ``tasks`` limits the method to some tasks.
    """

    family: str
    start: str | None
    scratch: bool = False
    learner: str = "ct"
    tasks: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if self.family not in layout.DOWNSTREAM_KINDS:
            raise ValueError(f"family must be one of {tuple(layout.DOWNSTREAM_KINDS)}")
        if self.learner not in LEARNERS:
            raise ValueError(f"learner must be one of {LEARNERS}, got {self.learner!r}")


METHODS: dict[str, Method] = {
    "bc-scratch": Method("bc", "smart-exploratory", scratch=True),
    "bc-smart-exploratory": Method("bc", "smart-exploratory"),
    "bc-smart-random": Method("bc", "smart-random"),
    "rtg-scratch": Method("rtg", "smart-exploratory", scratch=True),
    "rtg-smart-exploratory": Method("rtg", "smart-exploratory"),
    "bc-ct-single": Method("bc", "ct-single", tasks=BASELINE_TASKS),
    "bc-dt": Method("bc", "dt-exploratory", learner="dt", tasks=BASELINE_TASKS),
    "bc-acl": Method("bc", "acl-exploratory", tasks=BASELINE_TASKS),
    "sac-cnn": Method("bc", None, learner="sac", tasks=BASELINE_TASKS),
}


SCRATCH = {"bc": "bc-scratch", "rtg": "rtg-scratch"}


GRID_SEEDS = (0, 1, 2)  # the comparison's seeds: a cell with fewer is marked [n]


# The cell each task's zoo policy ``smart-exploratory-bc-<task>`` comes from.
ZOO_POLICY = ("bc-smart-exploratory", 0)


ZOO_POLICY_DTYPE = "bfloat16"  # its stored weights: half of float32's bytes; loading converts


@dataclass(frozen=True)
class GridStart:
    """A start the grid pretrains: ``method`` (a registered pretraining method) on the five
    pretraining tasks' Exploratory data, or (``single_task``) on the task's own."""

    method: str
    single_task: bool = False


GRID_STARTS = {
    "acl-exploratory": GridStart("acl"),
    "dt-exploratory": GridStart("dt"),
    "ct-single": GridStart("smart", single_task=True),
}


@dataclass(frozen=True)
class Run:
    """A cell: ``method`` on ``task`` from training seed ``seed``; ``steps`` set makes it a
    learning curve's run (:data:`CURVE_STEPS`, scored at each of :data:`CURVE_BUDGETS`),
    kept apart from the grid's cells, which train for the recipe's steps."""

    task: str
    method: str
    seed: int
    steps: int | None = None

    def folder(self, out: Path) -> Path:
        root = out if self.steps is None else out / CURVES / f"steps{self.steps}"
        return root / self.task / self.method / f"seed{self.seed}"


# Recipe knobs newer than the grid's first cells, with the value the cells made before had.
RECIPE_ADDED: dict[str, Any] = {"rtg_layers": 1}


@dataclass
class GridConfig:
    """Where the grid reads data, keeps training state and writes results, and the budget of
    the starts it pretrains itself (:data:`GRID_STARTS`): the zoo's, unless a smoke run
    shrinks it."""

    data: Path = Path("data")
    out: Path = Path("results")
    runs: Path = Path("runs/paper-table")
    pretrain_steps: int | None = None
    pretrain_preset: str | None = None
    pretrain_overrides: dict[str, Any] = field(default_factory=dict)  # more TrainConfig fields
    zoo: Path | None = None  # publish each task's zoo policy (ZOO_POLICY) here; None: do not
    # How cells train and are scored (PRECISIONS); None: each learner's default. A grid's cells
    # added on another CPU name the precision its others were made in, so that pairs match.
    precision: str | None = None

    def precision_fields(self) -> dict[str, str]:
        """``precision=`` for a TrainConfig, or nothing for its default."""
        return {} if self.precision is None else {"precision": self.precision}


def grid(
    tasks: Sequence[str], methods: Sequence[str], seeds: Sequence[int], steps: int | None = None
) -> list[Run]:
    """Every (task, method, seed) asked for, seed by seed; a method limited to some tasks
    (``Method.tasks``) skips the others. ``steps``: learning curves' runs of that many steps
    instead of the grid's cells."""
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; known: {', '.join(METHODS)}")
    names = [get_task(t).name for t in tasks]
    return [
        Run(t, m, int(s), steps)
        for s in seeds
        for t in names
        for m in methods
        if METHODS[m].tasks is None or t in METHODS[m].tasks
    ]


def zoo_policy_name(task: str) -> str:
    method = METHODS[ZOO_POLICY[0]]
    return f"{method.start}-{method.family}-{get_task(task).name}"


def shown(path: Path) -> Path:
    """``path`` from the working directory where it lies under it (the package zoo's are
    absolute), else as it is."""
    try:
        return path.resolve().relative_to(Path.cwd().resolve())
    except ValueError:
        return path

"""The task catalog: every DeepMind Control task we expose, read from ``envs/tasks.toml``."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from functools import lru_cache

from smart_agents.resources import envs_dir

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROLES = ("pretrain", "unseen-task", "unseen-domain", "new-domain", "challenging", "dmc100k")
ENV_NAMESPACE = "smart_agents"
ENV_VERSION = 0


@dataclass(frozen=True)
class TaskSpec:
    """One catalog entry. ``name`` is ``<domain>-<task>`` (e.g. ``walker-walk``)."""

    name: str
    domain: str
    task: str
    action_dim: int
    role: str
    camera_id: int
    action_repeat: int
    image_size: int
    expert_score: float | None = None
    expert_source: str | None = None  # where a score the paper does not give comes from

    @property
    def env_id(self) -> str:
        """The Gymnasium id this task is registered under."""
        return f"{ENV_NAMESPACE}/{self.name}-v{ENV_VERSION}"


@lru_cache(maxsize=1)
def _load() -> dict[str, TaskSpec]:
    with open(envs_dir() / "tasks.toml", "rb") as f:
        raw = tomllib.load(f)
    defaults = raw.get("defaults", {})
    specs = {}
    for name, entry in raw["tasks"].items():
        fields = {**defaults, **entry}
        if fields["role"] not in ROLES:
            raise ValueError(f"envs/tasks.toml: task {name!r} has unknown role {fields['role']!r}")
        if name != f"{fields['domain']}-{fields['task']}":
            raise ValueError(f"envs/tasks.toml: task {name!r} must be named <domain>-<task>")
        specs[name] = TaskSpec(name=name, **fields)
    return specs


def tasks(role: str | None = None) -> list[TaskSpec]:
    """All catalog tasks, optionally only those with the given role."""
    if role is not None and role not in ROLES:
        raise ValueError(f"unknown role {role!r}; known roles: {', '.join(ROLES)}")
    return [t for t in _load().values() if role is None or t.role == role]


def task_names(role: str | None = None) -> list[str]:
    return [t.name for t in tasks(role)]


def get_task(name: str) -> TaskSpec:
    """Look a task up by catalog name (``walker-walk``) or env id (``smart_agents/walker-walk-v0``)."""
    specs = _load()
    key = name
    prefix = f"{ENV_NAMESPACE}/"
    if key.startswith(prefix):
        key = key[len(prefix) :].rsplit("-v", 1)[0]
    if key not in specs:
        raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(specs)}")
    return specs[key]


def normalized_score(name: str, episode_return: float) -> float:
    """Return divided by the task's expert score: the paper's (DESIGN.md), else the published
    one its catalog entry names (``expert_source``)."""
    spec = get_task(name)
    if spec.expert_score is None:
        raise ValueError(f"task {spec.name!r} has no expert score in the catalog")
    return float(episode_return) / spec.expert_score


PAPER_PRETRAIN_TASKS: tuple[str, ...] = tuple(task_names("pretrain"))
# The ten tasks of the paper's comparison: the pretraining tasks, the unseen tasks of those
# domains and the unseen domains.
PAPER_TASKS: tuple[str, ...] = (
    *PAPER_PRETRAIN_TASKS,
    *task_names("unseen-task"),
    *task_names("unseen-domain"),
)
# Domains no pretraining data holds and the paper's grid never touched: candidates for the
# comparison's three new unseen domains (comparison.spec.NEW_DOMAIN_EXPERT_FRACTION keeps them).
NEW_DOMAIN_TASKS: tuple[str, ...] = tuple(task_names("new-domain"))
# Every task the comparison may run, in the order its report lists them.
COMPARISON_TASKS: tuple[str, ...] = (*PAPER_TASKS, *NEW_DOMAIN_TASKS)

"""Where the zoo's datasets live under a data folder (``data/`` by default).

``examples/build_zoo.py`` writes them there and the comparison (``smart-agents paper-table``)
reads them from there, so this module is the one place that names them:

    data/learners/<task>/replay         an expert's SAC learner replay (unrendered)
    data/exploratory/<task>-seed<k>     Exploratory data: the first steps of learner seed k
    data/random/<task>                  uniform random actions
    data/demos/<task>                   expert episodes (BC)
    data/replay/<task>                  the Sampled Replay selection (RTG)
    data/exploratory-single/<task>      one task's own Exploratory data (the CT-single baseline)
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from smart_agents.catalog import PAPER_PRETRAIN_TASKS, get_task

EXPLORATORY_SEEDS = (0, 1)  # two SAC learners per pretraining task
PRETRAINING_KINDS = ("exploratory", "random")
DOWNSTREAM_KINDS = {"bc": "demos", "rtg": "replay"}  # finetuning method -> its data
DEMO_EPISODES = 20  # expert episodes of BC data per task (Premier-TACO's protocol)


def learner_replay(data: str | os.PathLike, task: str) -> Path:
    return Path(data) / "learners" / get_task(task).name / "replay"


def exploratory(data: str | os.PathLike, task: str, seed: int) -> Path:
    return Path(data) / "exploratory" / f"{get_task(task).name}-seed{seed}"


def random(data: str | os.PathLike, task: str) -> Path:
    return Path(data) / "random" / get_task(task).name


def downstream(data: str | os.PathLike, method: str, task: str) -> Path:
    """A task's finetuning data: expert demos for ``bc``, Sampled Replay for ``rtg``."""
    if method not in DOWNSTREAM_KINDS:
        raise ValueError(f"method must be one of {tuple(DOWNSTREAM_KINDS)}, got {method!r}")
    return Path(data) / DOWNSTREAM_KINDS[method] / get_task(task).name


def demos_config(
    task: str,
    episodes: int = DEMO_EPISODES,
    expert_dir: str | None = None,
    render: dict | None = None,
):
    """How a task's BC data is collected: ``episodes`` rendered episodes of its zoo expert
    (``expert_dir``: another expert folder), seeded, so every run makes the same demos;
    ``render`` (a checkpoint's ``render`` settings) when frames must match another checkpoint."""
    from smart_agents.data.collect import CollectConfig
    from smart_agents.dmc import DMCStateEnv

    spec = get_task(task)
    steps = episodes * DMCStateEnv(spec.name, action_repeat=spec.action_repeat).max_episode_steps
    frames = (
        {}
        if render is None
        else {
            "image_size": render["image_size"],
            "camera_id": render["camera_id"],
            "preset": render["preset"],
        }
    )
    return CollectConfig(spec.name, kind="expert", steps=steps, expert_dir=expert_dir, **frames)


def single_task(data: str | os.PathLike, task: str) -> Path:
    return Path(data) / "exploratory-single" / get_task(task).name


def is_finished(path: str | os.PathLike) -> bool:
    """A complete, rendered dataset is there."""
    from smart_agents.data.store import open_dataset

    meta = Path(path) / "meta.json"
    if not meta.is_file() or not json.loads(meta.read_text()).get("complete"):
        return False
    return open_dataset(path, verify=False).rendered


def pretraining_datasets(data: str | os.PathLike, kind: str) -> list[Path]:
    """Every dataset of ``kind`` ("exploratory" or "random") of the five pretraining tasks;
    raises if any is missing or unfinished, so a checkpoint never trains on part of them."""
    if kind == "exploratory":
        paths = [exploratory(data, t, s) for t in PAPER_PRETRAIN_TASKS for s in EXPLORATORY_SEEDS]
    elif kind == "random":
        paths = [random(data, t) for t in PAPER_PRETRAIN_TASKS]
    else:
        raise ValueError(f"kind must be one of {PRETRAINING_KINDS}, got {kind!r}")
    missing = [str(p) for p in paths if not is_finished(p)]
    if missing:
        raise FileNotFoundError(
            f"missing or unfinished {kind} datasets: {', '.join(missing)} (make them with "
            f"`python examples/build_zoo.py --stages {kind}`)"
        )
    return paths

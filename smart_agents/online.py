"""The DMC100k study: pretrained SMART features inside online RL, beside published anchors.

Stable-Baselines3 SAC (its default hyperparameters, ``MlpPolicy``) learns for a budget of
environment steps (default 100K: 25K agent steps at this project's action repeat of 4) on five
PlaNet-benchmark tasks, in these arms:

- ``smart-exploratory``: observations are frozen ``smart-exploratory`` features
  (:class:`~smart_agents.wrappers.SMARTFeatures`);
- ``random-init``: the same wrapper over a randomly initialised model of the same architecture
  (fresh weights drawn from the cell's seed);
- ``smart-random``: frozen ``smart-random`` features;
- ``sac-state``: SAC on the proprioceptive state, the reference.

SAC with ``CnnPolicy`` is not run here: the report reads the comparison grid's ``sac-cnn`` cells
(``results/<task>/sac-cnn/``) as its stand-in, at the grid's budget.

A cell is (task, arm, seed). It evaluates its policy (deterministic actions) every
``eval_every`` environment steps on ``eval_episodes`` episodes, and at the end on
``final_episodes`` fresh episodes; training, curve and final episodes draw their env seeds
from disjoint ranges (:func:`episode_seeds`). ``<out>/<task>/<arm>/seed<k>/results.json`` is
written only when the cell is whole. A killed cell resumes from the learner state saved at its
last episode start (:mod:`smart_agents.baselines.sac_resume`), in ``<runs>/``; finished, it
keeps only its policy there (safetensors + JSON).

The feature kind (``"frame"`` or ``"context"``) is chosen once, on held-aside seeds of one task
at a short budget (``smart-agents online --choose-features``), by the last curve point's mean
return (never the final episodes), and written to ``<out>/features_choice.json``, which the
study reads. ``smart-agents online --report`` (also run after every study run) writes
``<out>/report.md`` and the learning-curve figures, with the anchors of
``<out>/anchors.json`` beside them.

    smart-agents online --choose-features --task cartpole-swingup
    smart-agents online --out results/online [--tasks ...] [--arms ...] [--seeds 0 1 2]
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from smart_agents.catalog import get_task
from smart_agents.comparison.results import read_cell
from smart_agents.files import atomic_write_json, exclusive_lock, read_json_object

TASKS = ("cartpole-swingup", "finger-spin", "walker-walk", "cheetah-run", "reacher-easy")
RESERVED = ("ball_in_cup-catch",)  # held out of every study: never run, tuned or reported
SEEDS = (0, 1, 2)
CHOICE_SEEDS = (100, 101)  # held aside from the study's seeds
CHOICE_TASK = "cartpole-swingup"
CHOICE_BUDGET = 40_000  # env steps
CHOICE_FILE = "features_choice.json"
ANCHORS_FILE = "anchors.json"
RESULTS = "results.json"
GRID_ARM = "sac-cnn"
# Env seeds: episode k of seed s's training runs seed s * SEED_STRIDE + k; its curve and final
# evaluations draw from ranges of their own (for cell seeds below 10,000), so no evaluation
# episode was ever trained on.
SEED_STRIDE = 10_000
CURVE_SEED_BASE = 100_000_000
FINAL_SEED_BASE = 200_000_000
MAX_SEED = CURVE_SEED_BASE // SEED_STRIDE  # cell seeds from here on would train on curve seeds
EVAL_ENV_STRIDE = 1_000  # env j of an evaluation seeds its episodes from first_seed + j * this
MAX_EVAL_ENVS = SEED_STRIDE // EVAL_ENV_STRIDE
DMC_CONTROL_STEPS = 1_000  # every suite task's time limit, in control steps


@dataclass(frozen=True)
class Arm:
    """One way of learning in the study."""

    name: str
    description: str
    checkpoint: str | None = None  # None: SAC on the proprioceptive state
    scratch: bool = False  # the checkpoint's architecture with fresh weights


ARMS: dict[str, Arm] = {
    a.name: a
    for a in (
        Arm("smart-exploratory", "frozen smart-exploratory features", "smart-exploratory"),
        Arm(
            "random-init",
            "frozen features of a randomly initialised model of the same architecture",
            "smart-exploratory",
            scratch=True,
        ),
        Arm("smart-random", "frozen smart-random features", "smart-random"),
        Arm("sac-state", "SAC on the proprioceptive state (reference)"),
    )
}


@dataclass
class StudyConfig:
    """What a study (or a features choice) runs. Budgets count environment steps (physics
    control steps); an agent step is ``action_repeat`` of them."""

    out: str = "results/online"
    runs: str = "runs/online"
    tasks: tuple[str, ...] = TASKS
    arms: tuple[str, ...] = tuple(ARMS)
    seeds: tuple[int, ...] = SEEDS
    budget: int = 100_000
    eval_every: int = 10_000
    eval_episodes: int = 10
    final_episodes: int = 50
    eval_envs: int = 10  # envs stepped together by an evaluation (one encoder batch)
    features: str | None = None  # None: the choice in <out>/features_choice.json
    frames: int = 3  # "frame" features: tokens of the last 3 frames
    learning_starts: int = 100  # SB3's default
    threads: int = 1
    max_episode_steps: int | None = None  # shorter episodes, in agent steps: quick checks only

    def __post_init__(self) -> None:
        for name in ("budget", "eval_every", "eval_episodes", "eval_envs", "frames", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}"
                )
        if self.final_episodes < 0:
            raise ValueError(f"--final-episodes must be >= 0, got {self.final_episodes}")
        for task in self.tasks:
            check_task(task)
        check_seeds(self.seeds, "--seeds")
        if self.eval_envs > MAX_EVAL_ENVS:
            raise ValueError(
                f"--eval-envs must be <= {MAX_EVAL_ENVS} (each env draws its episode seeds from "
                f"a range of {EVAL_ENV_STRIDE}), got {self.eval_envs}"
            )
        for name in ("eval_episodes", "final_episodes"):
            episodes = getattr(self, name)
            per_env = -(-episodes // max(1, min(self.eval_envs, episodes)))
            if per_env > EVAL_ENV_STRIDE:
                raise ValueError(
                    f"--{name.replace('_', '-')} {episodes} over {self.eval_envs} env(s) needs "
                    f"more than {EVAL_ENV_STRIDE} episode seeds per env: raise --eval-envs"
                )
        for task in self.tasks:
            repeat = get_task(task).action_repeat
            length = self.max_episode_steps or DMC_CONTROL_STEPS // repeat
            if -(-(self.budget // repeat) // length) > SEED_STRIDE:
                raise ValueError(
                    f"--budget {self.budget} runs more than {SEED_STRIDE} training episodes of "
                    f"{length} agent steps on {task}: the next seed's episodes would repeat"
                )
        unknown = sorted(set(self.arms) - set(ARMS))
        if unknown:
            raise ValueError(f"--arms: unknown arm(s) {unknown}; choose from {sorted(ARMS)}")
        if self.features is not None:
            from smart_agents.wrappers import FEATURES

            if self.features not in FEATURES:
                raise ValueError(f"--features must be one of {FEATURES}, got {self.features!r}")


def check_task(task: str, flag: str = "--tasks") -> str:
    """The catalog name of ``task``; raises, naming ``flag``, for a reserved or unknown one."""
    try:
        name = get_task(task).name
    except KeyError as exc:
        raise ValueError(f"{flag}: {exc.args[0]}") from exc
    if name in RESERVED:
        raise ValueError(f"{flag}: {name} is reserved and never run by the study")
    return name


def check_seeds(seeds: Sequence[int], about: str) -> None:
    """Raises unless every seed keeps its episodes' env seeds in ranges of its own."""
    bad = [s for s in seeds if not 0 <= s < MAX_SEED]
    if bad:
        raise ValueError(f"{about} must be in [0, {MAX_SEED}), got {bad}")


@dataclass(frozen=True)
class Cell:
    task: str
    arm: str
    seed: int

    def folder(self, root: str | os.PathLike) -> Path:
        return Path(root) / self.task / self.arm / f"seed{self.seed}"


def cells(cfg: StudyConfig) -> list[Cell]:
    """Seed by seed, so that an unfinished study has whole seeds of every task and arm."""
    return [Cell(t, a, s) for s in cfg.seeds for t in cfg.tasks for a in cfg.arms]


def episode_seeds(seed: int) -> dict[str, int]:
    """The first env seed of a cell's training, curve and final episodes."""
    return {
        "train": seed * SEED_STRIDE,
        "curve": CURVE_SEED_BASE + seed * SEED_STRIDE,
        "final": FINAL_SEED_BASE + seed * SEED_STRIDE,
    }


# --------------------------------------------------------------------------------------------
# Provenance


def provenance(features_precision: str | None) -> dict[str, Any]:
    """Where and how a cell ran, the comparison's record plus what SB3 adds: compare figures
    only between equal CPUs and precisions."""
    import stable_baselines3

    from smart_agents import provenance as record

    return {
        **record.provenance("fp32"),  # SB3 trains in float32
        "features_precision": features_precision,
        "stable_baselines3": stable_baselines3.__version__,
    }


# --------------------------------------------------------------------------------------------
# Envs


def _base_env(task: str, arm: Arm, cfg: StudyConfig) -> gym.Env:
    from smart_agents.dmc import DMCStateEnv

    spec = get_task(task)
    if arm.checkpoint is None:
        env: gym.Env = DMCStateEnv(spec.name, action_repeat=spec.action_repeat)
        if cfg.max_episode_steps:
            env = gym.wrappers.TimeLimit(env, cfg.max_episode_steps)
        return env
    import smart_agents  # noqa: F401  (registers the envs)

    kwargs = {"max_episode_steps": cfg.max_episode_steps} if cfg.max_episode_steps else {}
    return gym.make(spec.env_id, **kwargs)


def _features_kwargs(arm: Arm, cfg: StudyConfig, features: str, seed: int) -> dict[str, Any]:
    return {
        "checkpoint": arm.checkpoint,
        "features": features,
        "frames": cfg.frames,
        "scratch": arm.scratch,
        "seed": seed,
    }


def train_env(cell: Cell, cfg: StudyConfig, features: str):
    """The cell's training VecEnv: one env whose episode k starts from seed train + k."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from smart_agents.baselines.sac_resume import EpisodeSeeds
    from smart_agents.wrappers import SMARTFeatures

    arm = ARMS[cell.arm]

    def make():
        env = EpisodeSeeds(_base_env(cell.task, arm, cfg), episode_seeds(cell.seed)["train"])
        if arm.checkpoint is not None:
            env = SMARTFeatures(
                env, task=cell.task, **_features_kwargs(arm, cfg, features, cell.seed)
            )
        return Monitor(env)

    return DummyVecEnv([make])


def eval_env(cell: Cell, cfg: StudyConfig, features: str, n: int):
    """``n`` envs stepped together (for the features arms, one encoder batch for all of them),
    seeded by :func:`evaluate_cell`."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from smart_agents.baselines.sac_resume import EpisodeSeeds
    from smart_agents.sb3 import SMARTFeaturesVec

    arm = ARMS[cell.arm]
    venv = DummyVecEnv([lambda: EpisodeSeeds(_base_env(cell.task, arm, cfg), 0) for _ in range(n)])
    if arm.checkpoint is None:
        return venv
    return SMARTFeaturesVec(venv, task=cell.task, **_features_kwargs(arm, cfg, features, cell.seed))


def evaluate_cell(model, venv, episodes: int, first_seed: int) -> dict[str, Any]:
    """Returns of ``model``'s deterministic actions over ``episodes`` episodes; env j of the
    VecEnv runs the episodes seeded first_seed + j * EVAL_ENV_STRIDE + r, r = 0, 1, ..."""
    from stable_baselines3.common.evaluation import evaluate_policy

    for j in range(venv.num_envs):  # the envs inside are EpisodeSeeds
        venv.set_attr("seed", first_seed + j * EVAL_ENV_STRIDE, indices=[j])
        venv.env_method("start_at", 0, indices=[j])
    t0 = time.perf_counter()
    returns, _ = evaluate_policy(
        model,
        venv,
        n_eval_episodes=episodes,
        deterministic=True,
        return_episode_rewards=True,
        warn=False,
    )
    return {
        "episodes": episodes,
        "first_seed": first_seed,
        "returns": [round(float(r), 3) for r in returns],
        "mean": float(np.mean(returns)),
        "std": float(np.std(returns)),
        "eval_s": round(time.perf_counter() - t0, 2),
    }


# --------------------------------------------------------------------------------------------
# A cell


class Interrupted(RuntimeError):
    """Raised by ``run_cell(interrupt_at=...)``, as a kill would stop it (tests of resuming)."""


def _curve_callback(every: int, evaluate, curve: list, curve_path: Path, interrupt_at, bar):
    from stable_baselines3.common.callbacks import BaseCallback

    class CurveCallback(BaseCallback):
        """Evaluates every ``every`` agent steps, keeps the curve on disk and moves ``bar``."""

        def _on_step(self) -> bool:
            steps = self.model.num_timesteps
            bar.update(steps - bar.n)
            if steps % every == 0 and all(p["agent_steps"] != steps for p in curve):
                curve.append({"agent_steps": steps, **evaluate(self.model)})
                atomic_write_json(curve_path, curve)
                bar.set_postfix_str(f"return {curve[-1]['mean']:.1f}")
            if interrupt_at is not None and steps >= interrupt_at:
                raise Interrupted(f"interrupted at agent step {steps}")
            return True

    return CurveCallback()


def run_cell(
    cell: Cell,
    cfg: StudyConfig,
    features: str,
    out_root: str | os.PathLike,
    runs_root: str | os.PathLike,
    *,
    final: bool = True,
    interrupt_at: int | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Train and evaluate one cell, resuming its saved state if any; writes its results.json
    (only once whole) and returns it. ``final``: the 50 fresh final episodes (a features choice
    skips them). ``interrupt_at``: stop like a kill after that many agent steps (tests).
    ``progress``: a bar of agent steps, with the last curve point's return."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import CallbackList
    from tqdm.auto import tqdm

    from smart_agents.baselines.sac_resume import (
        RESUME_DIR,
        ResumeCallback,
        load_state,
        saved_state,
    )
    from smart_agents.baselines.sb3 import default_algo_kwargs, policy_meta, save_sb3_policy
    from smart_agents.precision import resolve_precision

    spec = get_task(cell.task)
    arm = ARMS[cell.arm]
    repeat = spec.action_repeat
    agent_steps = max(1, cfg.budget // repeat)
    every = max(1, cfg.eval_every // repeat)
    folder, run_dir = cell.folder(out_root), cell.folder(runs_root)
    run_dir.mkdir(parents=True, exist_ok=True)
    algo_kwargs = {
        **default_algo_kwargs("sac", agent_steps),
        "learning_starts": cfg.learning_starts,
    }
    seeds = episode_seeds(cell.seed)
    settings = {
        "task": spec.name,
        "arm": arm.name,
        "seed": cell.seed,
        "agent_steps": agent_steps,
        "features": features if arm.checkpoint else None,
        "frames": cfg.frames if arm.checkpoint else None,
        "learning_starts": cfg.learning_starts,
        "max_episode_steps": cfg.max_episode_steps,
        "episode_seeds": seeds,
    }
    state_dir = run_dir / RESUME_DIR
    curve_path = run_dir / "curve.json"
    saved = saved_state(state_dir)
    venv = train_env(cell, cfg, features)
    # Before the learner seeds (or a resume restores) the RNGs: building envs draws nothing
    # from them after that point, in a fresh run as in a resumed one.
    evaluator = eval_env(cell, cfg, features, min(cfg.eval_envs, cfg.eval_episodes))
    model = SAC("MlpPolicy", venv, seed=cell.seed, device="cpu", verbose=0, **algo_kwargs)
    wall_before, curve = 0.0, []
    if saved is not None:
        state = load_state(model, saved, settings)
        venv.env_method("start_at", int(state["episode"]))
        wall_before = float(state["wall_time_s"])
        if curve_path.is_file():  # the points the saved state had reached
            curve = [
                p
                for p in json.loads(curve_path.read_text())
                if p["agent_steps"] <= model.num_timesteps
            ]

    resume = ResumeCallback(state_dir, settings, wall_time_before=wall_before)

    def evaluate(m) -> dict[str, Any]:
        point = evaluate_cell(m, evaluator, cfg.eval_episodes, seeds["curve"])
        point["env_steps"] = m.num_timesteps * repeat
        evals = sum(p["eval_s"] for p in curve) + point["eval_s"]
        point["train_wall_s"] = round(resume.wall_time() - evals, 2)
        return point

    bar = tqdm(
        total=agent_steps,
        initial=model.num_timesteps,
        desc=f"{cell.task} {cell.arm} seed {cell.seed}",
        unit="step",
        disable=not progress,
        dynamic_ncols=True,
    )
    callbacks = CallbackList(
        [resume, _curve_callback(every, evaluate, curve, curve_path, interrupt_at, bar)]
    )
    left = agent_steps - model.num_timesteps
    try:
        if left > 0:
            model.learn(total_timesteps=left, callback=callbacks, reset_num_timesteps=saved is None)
    except Interrupted:
        venv.close()
        evaluator.close()
        raise
    finally:
        bar.close()
    wall = resume.wall_time() if left > 0 else wall_before
    eval_total = sum(p["eval_s"] for p in curve)
    final_eval = None
    if final and cfg.final_episodes:
        n = min(cfg.eval_envs, cfg.final_episodes)
        if n != evaluator.num_envs:
            evaluator.close()
            evaluator = eval_env(cell, cfg, features, n)
        final_eval = evaluate_cell(model, evaluator, cfg.final_episodes, seeds["final"])
    evaluator.close()
    venv.close()
    train_wall = wall - eval_total
    precision = None
    if arm.checkpoint is not None:
        precision = resolve_precision("auto", torch.device("cpu"))
    result = {
        "task": spec.name,
        "arm": arm.name,
        "description": arm.description,
        "seed": cell.seed,
        "checkpoint": arm.checkpoint,
        "scratch": arm.scratch,
        "features": settings["features"],
        "frames": settings["frames"],
        "algo": "sac",
        "policy": "MlpPolicy",
        "algo_kwargs": {
            k: (v.__name__ if isinstance(v, type) else v) for k, v in algo_kwargs.items()
        },
        "budget_env_steps": agent_steps * repeat,
        "agent_steps": int(model.num_timesteps),
        "action_repeat": repeat,
        "max_episode_steps": cfg.max_episode_steps,
        "episode_seeds": seeds,
        "curve": curve,
        "final": final_eval,
        "train_wall_time_s": round(train_wall, 1),
        "eval_wall_time_s": round(eval_total + (final_eval["eval_s"] if final_eval else 0.0), 1),
        "steps_per_s": round(model.num_timesteps / train_wall, 2) if train_wall > 0 else None,
        "provenance": provenance(precision),
    }
    render = {"image_size": spec.image_size, "camera_id": spec.camera_id, "preset": "fast"}
    meta = policy_meta(model, spec.name, render, repeat, training={"study": "online", **settings})
    save_sb3_policy(model.policy, run_dir / "policy", meta)
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_json(folder / RESULTS, result)
    shutil.rmtree(state_dir, ignore_errors=True)  # the replay buffer: only a resume needs it
    return result


# --------------------------------------------------------------------------------------------
# The study and the features choice


def read_features_choice(out: str | os.PathLike) -> str:
    path = Path(out) / CHOICE_FILE
    if not path.is_file():
        raise ValueError(
            f"{path} is missing: run `smart-agents online --choose-features --task "
            f"{CHOICE_TASK} --out {out}` first, or pass --features frame|context"
        )
    return str(json.loads(path.read_text())["choice"])


def run_study(cfg: StudyConfig, *, progress: bool = True) -> list[dict[str, Any]]:
    """Every cell of ``cfg`` not yet whole (skipping cells another process holds), then the
    report; returns the results this call wrote."""
    features = cfg.features or read_features_choice(cfg.out)
    torch.set_num_threads(cfg.threads)
    done = []
    for cell in cells(cfg):
        if (cell.folder(cfg.out) / RESULTS).is_file():
            continue
        with exclusive_lock(cell.folder(cfg.runs) / ".lock", wait=False) as mine:
            if not mine or (cell.folder(cfg.out) / RESULTS).is_file():
                continue
            t0 = time.perf_counter()
            result = run_cell(cell, cfg, features, cfg.out, cfg.runs, progress=progress)
            done.append(result)
            if progress:
                final = result["final"]
                score = "-" if final is None else f"{final['mean']:.1f}"
                print(
                    f"{cell.task} {cell.arm} seed {cell.seed}: final return {score}, "
                    f"{(time.perf_counter() - t0) / 60:.1f} min",
                    flush=True,
                )
    write_report(cfg.out)
    return done


def choose_features(
    cfg: StudyConfig,
    task: str = CHOICE_TASK,
    seeds: Sequence[int] = CHOICE_SEEDS,
    budget: int = CHOICE_BUDGET,
    *,
    progress: bool = True,
) -> dict[str, Any]:
    """Compare "frame" and "context" smart-exploratory features on held-aside ``seeds`` of
    ``task`` at ``budget`` env steps, by the mean over seeds of the last curve point (no final
    episodes are run); write and return ``<out>/features_choice.json``."""
    from smart_agents.wrappers import FEATURES

    task = check_task(task, "--task")
    check_seeds(seeds, "--choice-seeds")
    overlap = sorted(set(seeds) & set(cfg.seeds))
    if overlap:
        raise ValueError(f"--choice-seeds {overlap} are study seeds: hold other seeds aside")
    if budget < cfg.eval_every:
        raise ValueError(
            f"--choice-budget {budget} is below --eval-every {cfg.eval_every}: the choice "
            "reads the last curve point, and there would be none"
        )
    torch.set_num_threads(cfg.threads)
    short = dataclasses.replace(cfg, budget=budget)
    repeat = get_task(task).action_repeat
    asked = {
        "budget_env_steps": budget // repeat * repeat,
        "max_episode_steps": cfg.max_episode_steps,
        "curve_episodes": cfg.eval_episodes,
        "curve_every": max(1, cfg.eval_every // repeat),
    }
    scores, cells_run = {}, {}
    for features in FEATURES:
        lasts = []
        for seed in seeds:
            cell = Cell(task, "smart-exploratory", seed)
            out = Path(cfg.out) / "features-choice" / features
            path = cell.folder(out) / RESULTS
            if path.is_file():  # a whole cell of an earlier choice: only if run as asked
                result = json.loads(path.read_text())
                curve = result["curve"]
                ran = {
                    "budget_env_steps": result["budget_env_steps"],
                    "max_episode_steps": result["max_episode_steps"],
                    "curve_episodes": curve[0]["episodes"] if curve else None,
                    "curve_every": curve[0]["agent_steps"] if curve else None,
                }
                if ran != asked:
                    raise ValueError(
                        f"{path} ran {ran}, this choice asks {asked}: choose with the same "
                        "settings or into a fresh --out"
                    )
            else:
                runs = Path(cfg.runs) / "features-choice" / features
                result = run_cell(cell, short, features, out, runs, final=False, progress=progress)
            lasts.append(result["curve"][-1]["mean"])
        scores[features] = float(np.mean(lasts))
        cells_run[features] = lasts
    choice = max(FEATURES, key=lambda f: scores[f])
    payload = {
        "choice": choice,
        "task": task,
        "seeds": list(seeds),
        "budget_env_steps": budget,
        "metric": "mean over seeds of the last curve point's mean return "
        f"({cfg.eval_episodes} curve episodes; no final episodes)",
        "scores": scores,
        "per_seed": cells_run,
        "provenance": provenance(None),
    }
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(cfg.out) / CHOICE_FILE, payload)
    return payload


# --------------------------------------------------------------------------------------------
# The report


# The published anchors as this checkout keeps them (results/online/anchors.json).
REPO_ANCHORS = Path(__file__).resolve().parents[1] / "results" / "online" / ANCHORS_FILE


def load_anchors(out: str | os.PathLike) -> dict[str, Any]:
    """``<out>/anchors.json``, else the checkout's; none (an empty table) without either."""
    for path in (Path(out) / ANCHORS_FILE, REPO_ANCHORS):
        if path.is_file():
            return json.loads(path.read_text())
    return {"scores": {}, "methods": {}}


def collect(out: str | os.PathLike) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """The whole cells under ``out``, by (task, arm)."""
    found: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for task in TASKS:
        for arm in ARMS:
            for path in sorted((Path(out) / task / arm).glob(f"seed*/{RESULTS}")):
                found.setdefault((task, arm), []).append(_read_cell(path))
    return found


def _read_cell(path: Path) -> dict[str, Any]:
    """A cell's results, or an error naming the file."""
    payload = read_json_object(path, hint=": delete it and rerun the cell")
    if not isinstance(payload.get("final", {}), dict):
        raise ValueError(f"{path}: not a study cell's results")
    return payload


def grid_cells(grid: str | os.PathLike, task: str) -> list[float]:
    """Final mean returns of the comparison grid's ``sac-cnn`` cells of ``task``."""
    means = []
    for path in sorted((Path(grid) / task / GRID_ARM).glob(f"seed*/{RESULTS}")):
        data = read_cell(path)  # a truncated or foreign grid cell is named, not a KeyError
        means.append(float(data["results"][GRID_ARM]["mean"]))
    return means


# The targets for smart-exploratory's features: tasks of the five won against each.
TARGETS = {
    "random-init": ("the random-init wrapper", "target", 4),
    "pixel-sac": ("published pixel SAC", "target", 5),
    "curl": ("published CURL", "target", 3),
    "drq": ("published DrQ", "moonshot", 2),
}


def target_verdict(wins: int, need: int, judged: bool) -> str:
    """A target's verdict, given only once every task has every seed."""
    if not judged:
        return f"not judged yet (fewer than {len(SEEDS)} seeds)"
    return "**met**" if wins >= need else "**missed**"


def _fmt(values: Sequence[float]) -> str:
    if not values:
        return "-"
    if len(values) == 1:  # one seed has no spread to show
        return f"{values[0]:.0f} [1]"
    # The sample std (ddof 1), as the comparison's report gives it: three seeds' population std
    # reads ~18% too small.
    return f"{np.mean(values):.0f} ± {np.std(values, ddof=1):.0f} [{len(values)}]"


def _final_means(results: list[dict[str, Any]]) -> list[float]:
    return [r["final"]["mean"] for r in results if r.get("final")]


def write_report(out: str | os.PathLike, grid: str | os.PathLike = "results") -> Path:
    """``<out>/report.md`` and the figures, from the cells there, the grid's ``sac-cnn`` cells
    and the anchors."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    found = collect(out)
    anchors = load_anchors(out)
    methods = anchors.get("methods", {})
    arms = list(ARMS)
    head = ["task", *arms, f"{GRID_ARM} (grid)", *[m["label"] for m in methods.values()]]
    lines = [
        "# DMC100k: pretrained SMART features inside online RL",
        "",
        "Return over the final fresh episodes at the end of each cell (SB3 SAC, MlpPolicy on "
        "frozen features or state): mean ± sample std over seeds [seeds]. Published anchors: "
        "mean ± std at 100K environment steps with the PlaNet benchmark's per-task action "
        "repeats; ours is 4 on every task. "
        f"`{GRID_ARM} (grid)`: the comparison grid's SAC CnnPolicy cells at the grid's budget "
        "(the BC datasets' agent steps), not 100K.",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    wins, counted = dict.fromkeys(TARGETS, 0), dict.fromkeys(TARGETS, 0)
    published = [key for key in TARGETS if key != "random-init"]
    for task in TASKS:
        row = [task]
        means = {arm: _final_means(found.get((task, arm), [])) for arm in arms}
        row += [_fmt(means[arm]) for arm in arms]
        row.append(_fmt(grid_cells(grid, task)))
        scores = anchors.get("scores", {}).get(task, {})
        for key in methods:
            value = scores.get(key)
            row.append("missing" if value is None else f"{value[0]} ± {value[1]}")
        lines.append("| " + " | ".join(row) + " |")
        ours = means["smart-exploratory"]
        if ours:
            ours_mean = float(np.mean(ours))
            if means["random-init"]:
                counted["random-init"] += 1
                wins["random-init"] += ours_mean > float(np.mean(means["random-init"]))
            for key in published:
                if scores.get(key) is not None:
                    counted[key] += 1
                    wins[key] += ours_mean > scores[key][0]

    def every_seed(arm: str) -> bool:  # every task has every seed: a target can be judged
        return all(len(found.get((t, arm), [])) >= len(SEEDS) for t in TASKS)

    judged = dict.fromkeys(TARGETS, every_seed("smart-exploratory"))
    judged["random-init"] = judged["random-init"] and every_seed("random-init")
    lines += [
        "",
        "Targets (smart-exploratory's seed mean at 100K environment steps; counted over the "
        "tasks that have both figures):",
        "",
    ]
    for key, (what, kind, need) in TARGETS.items():
        verdict = target_verdict(wins[key], need, judged[key])
        lines.append(
            f"- beats {what} on {wins[key]} of {counted[key]} tasks ({kind}: {need} of "
            f"{len(TASKS)}): {verdict}"
        )
    lines.append("")
    cells = [r for rs in found.values() for r in rs]
    budgets = sorted({r.get("budget_env_steps") for r in cells} - {None})
    if budgets:
        lines.append(f"Cell budgets: {', '.join(f'{b:,}' for b in budgets)} environment steps.")
    if cells:
        minutes = [r["train_wall_time_s"] / 60 for r in cells]
        cpus = sorted({str(r["provenance"]["cpu"]["model"]) for r in cells})
        lines.append(
            f"{len(cells)} whole cells; training minutes per cell {min(minutes):.1f}-"
            f"{max(minutes):.1f} (CPU: {', '.join(cpus)}; threads "
            f"{sorted({r['provenance']['threads'] for r in cells})})."
        )
    choice = out / CHOICE_FILE
    if choice.is_file():
        c = json.loads(choice.read_text())
        lines.append(
            f"Features: `{c['choice']}`, chosen on {c['task']} seeds {c['seeds']} at "
            f"{c['budget_env_steps']:,} env steps ({c['metric']}): "
            + ", ".join(f"{k} {v:.1f}" for k, v in c["scores"].items())
            + "."
        )
    lines += [
        "",
        "![return vs env steps](curves_env_steps.png)",
        "",
        "![return vs wall-clock](curves_wall_clock.png)",
        "",
    ]
    plot_curves(found, anchors, out)
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def plot_curves(found, anchors, out: Path) -> list[Path]:
    """Return against environment steps and against training wall-clock, one panel per task:
    the seed mean of each arm, the anchors as dotted lines at their 100K scores."""
    from matplotlib.figure import Figure  # the object API: no pyplot backend is touched

    written = []
    for name, key, label in (
        ("curves_env_steps.png", "env_steps", "environment steps"),
        ("curves_wall_clock.png", "train_wall_s", "training wall-clock (min)"),
    ):
        fig = Figure(figsize=(4 * len(TASKS), 3.4), layout="constrained")
        axes = fig.subplots(1, len(TASKS), squeeze=False)[0]
        for ax, task in zip(axes, TASKS):
            for arm in ARMS:
                results = found.get((task, arm), [])
                curves = [r["curve"] for r in results if r["curve"]]
                if not curves:
                    continue
                n = min(len(c) for c in curves)
                x = np.mean([[p[key] for p in c[:n]] for c in curves], axis=0)
                y = np.array([[p["mean"] for p in c[:n]] for c in curves])
                x = x / 60 if key == "train_wall_s" else x
                ax.plot(x, y.mean(0), marker="o", ms=3, label=arm)
                ax.fill_between(x, y.min(0), y.max(0), alpha=0.15)
            if key == "env_steps":
                for mkey, method in anchors.get("methods", {}).items():
                    value = anchors.get("scores", {}).get(task, {}).get(mkey)
                    if value is not None:
                        ax.axhline(value[0], ls=":", lw=1, color="gray")
                        ax.annotate(
                            method["label"],
                            (0.01, value[0]),
                            xycoords=("axes fraction", "data"),
                            fontsize=6,
                            color="gray",
                        )
                ax.set_xlim(left=0)
            ax.set_title(task)
            ax.set_xlabel(label)
            ax.set_ylabel("return")
        for ax in axes:
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
                break
        path = out / name
        fig.savefig(path, dpi=110)
        written.append(path)
    return written


# --------------------------------------------------------------------------------------------
# Command line


def add_online(subparsers) -> None:
    p = subparsers.add_parser(
        "online",
        help="the DMC100k study: SAC on frozen SMART features (resumable)",
        description="Run the DMC100k study's cells not yet whole (rerun to resume), choose the "
        "feature kind on held-aside seeds (--choose-features), or rewrite the report (--report).",
    )
    d = StudyConfig()
    p.add_argument("--out", default=d.out, help="results folder (results.json per cell, report)")
    p.add_argument("--runs", default=d.runs, help="working folder (resume state, policies)")
    p.add_argument("--tasks", nargs="+", default=list(d.tasks))
    p.add_argument("--arms", nargs="+", default=list(d.arms), choices=list(ARMS))
    p.add_argument("--seeds", nargs="+", type=int, default=list(d.seeds))
    p.add_argument("--budget", type=int, default=d.budget, help="environment steps per cell")
    p.add_argument("--eval-every", type=int, default=d.eval_every, help="environment steps")
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes)
    p.add_argument("--final-episodes", type=int, default=d.final_episodes)
    p.add_argument("--eval-envs", type=int, default=d.eval_envs)
    p.add_argument(
        "--features",
        default=None,
        choices=["frame", "context"],
        help=f"default: the choice in OUT/{CHOICE_FILE}",
    )
    p.add_argument("--frames", type=int, default=d.frames)
    p.add_argument("--learning-starts", type=int, default=d.learning_starts)
    p.add_argument("--threads", type=int, default=d.threads, help="torch threads")
    p.add_argument("--max-episode-steps", type=int, default=None, help="quick checks only")
    p.add_argument(
        "--choose-features",
        action="store_true",
        help="compare frame and context features on held-aside seeds of --task",
    )
    p.add_argument("--task", default=CHOICE_TASK, help="--choose-features: the task")
    p.add_argument("--choice-seeds", nargs="+", type=int, default=list(CHOICE_SEEDS))
    p.add_argument("--choice-budget", type=int, default=CHOICE_BUDGET, help="environment steps")
    p.add_argument("--report", action="store_true", help="only rewrite OUT/report.md and figures")
    p.add_argument("--grid", default="results", help="the comparison grid's results folder")
    p.set_defaults(func=cmd_online)


def cmd_online(args) -> int:
    if args.report:
        print(write_report(args.out, args.grid))
        return 0
    cfg = StudyConfig(
        out=args.out,
        runs=args.runs,
        tasks=tuple(args.tasks),
        arms=tuple(args.arms),
        seeds=tuple(args.seeds),
        budget=args.budget,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        final_episodes=args.final_episodes,
        eval_envs=args.eval_envs,
        features=args.features,
        frames=args.frames,
        learning_starts=args.learning_starts,
        threads=args.threads,
        max_episode_steps=args.max_episode_steps,
    )
    if args.choose_features:
        payload = choose_features(cfg, args.task, args.choice_seeds, args.choice_budget)
        print(json.dumps({k: payload[k] for k in ("choice", "scores")}))
        return 0
    run_study(cfg)
    print(Path(cfg.out) / "report.md")
    return 0


__all__ = [
    "ARMS",
    "TASKS",
    "Arm",
    "Cell",
    "StudyConfig",
    "add_online",
    "cells",
    "choose_features",
    "episode_seeds",
    "provenance",
    "read_features_choice",
    "run_cell",
    "run_study",
    "write_report",
]

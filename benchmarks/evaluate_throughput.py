"""Agent steps per second of a whole evaluation, against the env alone, in one run.

- ``eval``: ``smart_agents.evaluate.evaluate`` of a small-preset Control Transformer with a BC
  head (random weights: speed does not depend on them) on walker-walk, 50 episodes of 250 steps,
  with its defaults (many envs in this process, one batched ``predict`` per step);
- ``env``: one ``smart_agents/walker-walk-v0`` env in this process stepping uniform random
  actions: the ceiling an evaluation could reach if the policy were free.

The env is timed before and after the evaluation and the two rates averaged, so a change in the
machine's load during the run moves both figures alike. Target: eval / env >= 0.6.

Usage: python benchmarks/evaluate_throughput.py [--episodes 50] [--num-envs N] [--threads 2]
Last line: one JSON object (``eval_steps_per_s``, ``env_steps_per_s``, ``ratio``).
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np
import torch

import smart_agents  # noqa: F401  (registers the envs)
from smart_agents.checkpoint import CheckpointMeta
from smart_agents.data.action_space import ActionSpaceLayout
from smart_agents.evaluate import evaluate
from smart_agents.model import ControlTransformer, ControlTransformerConfig
from smart_agents.policy import SMARTPolicy

TASK = "walker-walk"
TARGET_RATIO = 0.6


def env_steps_per_s(steps: int, seed: int) -> float:
    env = gym.make(f"smart_agents/{TASK}-v0")
    env.reset(seed=seed)
    env.action_space.seed(seed)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--num-envs", type=int, default=None, help="default: evaluate()'s")
    p.add_argument("--env-steps", type=int, default=1500)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    layout = ActionSpaceLayout.from_tasks([TASK])
    cfg = ControlTransformerConfig.preset("small", action_dim=layout.dim, policy_head="bc")
    meta = CheckpointMeta(model=cfg, action_layout=layout, tasks=[TASK])
    policy = SMARTPolicy(ControlTransformer(cfg).eval(), meta, task=TASK)

    before = env_steps_per_s(args.env_steps, seed=0)
    result = evaluate(policy, TASK, n_episodes=args.episodes, num_envs=args.num_envs)
    after = env_steps_per_s(args.env_steps, seed=1)
    env_rate = (before + after) / 2
    eval_rate = sum(result.lengths) / result.wall_time_s
    ratio = eval_rate / env_rate
    print(f"env alone        {env_rate:8.1f} steps/s  (before {before:.1f}, after {after:.1f})")
    print(
        f"evaluation       {eval_rate:8.1f} steps/s  ({args.episodes} episodes on "
        f"{result.num_envs} envs, {result.wall_time_s:.1f} s, policy precision {policy.precision})"
    )
    print(f"ratio            {ratio:8.2f}  (target {TARGET_RATIO})")
    summary = {
        "benchmark": "evaluate_throughput",
        "task": TASK,
        "preset": "small",
        "episodes": args.episodes,
        "num_envs": result.num_envs,
        "threads": args.threads,
        "eval_steps_per_s": round(eval_rate, 1),
        "env_steps_per_s": round(env_rate, 1),
        "env_steps_per_s_before": round(before, 1),
        "env_steps_per_s_after": round(after, 1),
        "ratio": round(ratio, 3),
        "meets_target": bool(ratio >= TARGET_RATIO),
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()

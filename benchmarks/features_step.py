"""Cost of one SAC agent step (env step + gradient step) on frozen SMART features against SAC
``CnnPolicy`` on the same pixel env: same run, same CPU, one torch thread.

Configurations, each SB3's default SAC (batch 256, one gradient step per agent step) on
cartpole-swingup's 84x84 frames at action repeat 4:

- ``frozen``: ``SAC("MlpPolicy", SMARTFeatures(env, "smart-exploratory"))``: the encoder runs
  once per frame in the env, the replay holds features;
- ``cnn``: ``SAC("CnnPolicy", env)``: SB3's NatureCNN trained on every batch of frames;
- ``extractor``: ``SAC("CnnPolicy", env)`` with the frozen :class:`SMARTFeaturesExtractor`:
  the encoder runs on every batch (for reference: no backward through it, but its forward
  on 256 frames several times a step).

Each first fills its replay with ``--warmup`` random steps, then times ``--steps`` learning
steps (``--cnn-steps`` for the two CNN ones, which are slower).

Usage: python benchmarks/features_step.py [--steps 200] [--cnn-steps 10] [--features frame]
Last line: one JSON object (``*_ms``: milliseconds per agent step; ``ratio`` = frozen / cnn,
the target being <= 0.1).
"""

from __future__ import annotations

import argparse
import json
import time

TASK = "cartpole-swingup"


def _time(model, warmup: int, steps: int) -> float:
    model.learn(warmup)  # learning_starts = warmup: random actions, no gradient step yet
    t0 = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return (time.perf_counter() - t0) / steps * 1000.0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--cnn-steps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=300)
    p.add_argument("--features", default="frame", choices=["frame", "context"])
    p.add_argument("--skip-extractor", action="store_true")
    args = p.parse_args()

    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC

    import smart_agents  # noqa: F401  (registers the envs)
    from smart_agents.baselines.sb3 import default_algo_kwargs
    from smart_agents.provenance import cpu
    from smart_agents.sb3 import SMARTFeaturesExtractor
    from smart_agents.wrappers import SMARTFeatures

    torch.set_num_threads(1)
    env_id = f"smart_agents/{TASK}-v0"

    def sac(policy, env, steps, **policy_kwargs):
        kwargs = default_algo_kwargs("sac", args.warmup + steps)
        return SAC(
            policy,
            env,
            learning_starts=args.warmup,
            seed=0,
            policy_kwargs=policy_kwargs or None,
            **kwargs,
        )

    figures = {}
    frozen = sac(
        "MlpPolicy", SMARTFeatures(gym.make(env_id), "smart-exploratory", args.features), args.steps
    )
    figures["frozen_ms"] = _time(frozen, args.warmup, args.steps)
    print(f"frozen features: {figures['frozen_ms']:.1f} ms per agent step", flush=True)
    cnn = sac("CnnPolicy", gym.make(env_id), args.cnn_steps)
    figures["cnn_ms"] = _time(cnn, args.warmup, args.cnn_steps)
    print(f"CnnPolicy: {figures['cnn_ms']:.1f} ms per agent step", flush=True)
    if not args.skip_extractor:
        ext = sac(
            "CnnPolicy",
            gym.make(env_id),
            args.cnn_steps,
            features_extractor_class=SMARTFeaturesExtractor,
            features_extractor_kwargs={"checkpoint": "smart-exploratory"},
        )
        figures["extractor_ms"] = _time(ext, args.warmup, args.cnn_steps)
        print(
            f"CnnPolicy + frozen extractor: {figures['extractor_ms']:.1f} ms per agent step",
            flush=True,
        )
    result = {
        **{k: round(v, 2) for k, v in figures.items()},
        "ratio": round(figures["frozen_ms"] / figures["cnn_ms"], 4),
        "features": args.features,
        "task": TASK,
        "steps": args.steps,
        "cnn_steps": args.cnn_steps,
        "threads": torch.get_num_threads(),
        "cpu": cpu()["model"],
        "torch": torch.__version__,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()

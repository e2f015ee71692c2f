"""Collection: behavior policies, the render pass, kill-and-resume, selections, the CLI."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
from data_helpers import write_synthetic

import smart_agents  # noqa: F401  (registers the envs)
from smart_agents.cli import main
from smart_agents.data import (
    CollectConfig,
    LearnerConfig,
    collect,
    derive_dataset,
    load_expert,
    open_dataset,
    render_dataset,
    save_expert,
    select_episodes,
)
from smart_agents.data.behavior import episode_seeds
from smart_agents.data.store import DatasetError

TASK = "cartpole-swingup"


def assert_same_episodes(a, b):
    assert a.num_episodes == b.num_episodes
    for i in range(a.num_episodes):
        ea, eb = a.episode(i), b.episode(i)
        for key in ("actions", "rewards", "states", "final_state"):
            np.testing.assert_array_equal(ea[key], eb[key])


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """A small random dataset rendered at 32px by the parallel render pass."""
    out = tmp_path_factory.mktemp("random") / "d"
    collect(
        CollectConfig(
            TASK, kind="random", steps=500, chunk_episodes=1, image_size=32, render_workers=2
        ),
        out,
        progress=False,
    )
    return out


def test_frames_are_the_env_observations_before_each_action(rendered):
    ds = open_dataset(rendered, image_size=32, preset="fast")
    assert ds.rendered and ds.num_episodes == 2 and ds.meta["complete"]
    ep = ds.episode(1)
    env = gym.make(ds.meta["env_id"], image_size=32)
    obs, _ = env.reset(seed=episode_seeds(0, 1)[0])
    for t in range(len(ep["rewards"])):
        np.testing.assert_array_equal(ep["frames"][t], obs.transpose(2, 0, 1))  # o_t, then a_t
        obs, reward, _, _, _ = env.step(ep["actions"][t])
        assert reward == pytest.approx(float(ep["rewards"][t]), rel=1e-6)
    np.testing.assert_array_equal(ep["final_frame"], obs.transpose(2, 0, 1))
    env.close()


def test_rerender_at_another_size_links_the_steps(rendered, tmp_path):
    with pytest.raises(DatasetError, match="render into a new directory"):
        render_dataset(rendered, image_size=16, workers=1, progress=False)
    out = render_dataset(rendered, image_size=16, workers=1, out=tmp_path / "small", progress=False)
    small, big = open_dataset(out, image_size=16), open_dataset(rendered)
    assert small.chunks[0].array("frames").shape[2:] == (16, 16)
    assert_same_episodes(small, big)
    a, b = out / "chunk-00000" / "states.npy", rendered / "chunk-00000" / "states.npy"
    assert os.stat(a).st_ino == os.stat(b).st_ino  # hard link, not a copy


def test_kill_and_resume_equals_an_uninterrupted_run(tmp_path):
    out = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-m",
        "smart_agents.cli",
        "collect",
        TASK,
        "--kind",
        "random",
        "--steps",
        "5000",
        "--out",
        str(out),
        "--seed",
        "3",
        "--chunk-episodes",
        "1",
        "--no-render",
        "--quiet",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (out / "chunk-00002").exists():
        assert proc.poll() is None and time.time() < deadline, (
            "collector ended before it could be killed"
        )
        time.sleep(0.002)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = open_dataset(out)
    # readers see what meta.json lists (a chunk renamed just before the kill is adopted on resume)
    assert 2 <= partial.num_episodes < 20 and not partial.meta["complete"]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ref = collect(
        CollectConfig(TASK, kind="random", steps=5000, seed=3, chunk_episodes=1, render=False),
        tmp_path / "ref",
        progress=False,
    )
    resumed = open_dataset(out)
    assert resumed.meta["complete"] and resumed.num_episodes == 20
    assert_same_episodes(resumed, open_dataset(ref))


def test_learner_resume_replays_deterministically(tmp_path):
    config = CollectConfig(
        TASK,
        kind="learner",
        steps=500,
        seeds=1,
        learner=LearnerConfig(learning_starts=250, net_arch=[32, 32], batch_size=32),
        chunk_episodes=1,
        render=False,
    )
    full = collect(config, tmp_path / "full", progress=False)
    ds = open_dataset(full)
    assert ds.num_episodes == 2
    assert ds.meta["episodes"]["seeds"] == [0, 0] and ds.meta["episodes"]["start_steps"] == [0, 250]
    settings = ds.meta["behavior"]["settings"]
    assert settings["learner"]["learning_starts"] == 250 and settings["seeds"] == [0]
    # Simulate a kill after the first episode: the rerun replays the learner from its seed.
    cut = tmp_path / "cut"
    shutil.copytree(full, cut)
    shutil.rmtree(cut / "chunk-00001")
    meta = json.loads((cut / "meta.json").read_text())
    (cut / "meta.json").write_text(json.dumps({**meta, "complete": False}))
    collect(config, cut, progress=False)
    assert_same_episodes(open_dataset(cut), ds)


def test_exploratory_from_a_longer_learner_equals_a_shorter_learner(tmp_path):
    """A replay's first N steps are what a learner of the same seed stopped at N records, so a
    pretraining task's Exploratory data can be cut from its expert learner's replay."""
    learner = LearnerConfig(learning_starts=100, net_arch=[16], batch_size=16)
    common = dict(kind="learner", seeds=1, learner=learner, render=False, chunk_episodes=1)
    long_run = collect(CollectConfig(TASK, steps=750, **common), tmp_path / "long", progress=False)
    short = collect(CollectConfig(TASK, steps=500, **common), tmp_path / "short", progress=False)
    cut = derive_dataset(long_run, tmp_path / "cut", "exploratory", steps=500)
    assert_same_episodes(open_dataset(cut), open_dataset(short))
    settings = open_dataset(cut).meta["behavior"]["settings"]
    assert settings["select"] == "exploratory" and settings["steps"] == 500
    with pytest.raises(ValueError, match="steps"):
        derive_dataset(long_run, tmp_path / "bad", "exploratory")


def test_select_episodes():
    returns = np.array([5.0, 1.0, 9.0, 3.0, 7.0, 2.0, 8.0, 0.0, 4.0, 6.0])
    np.testing.assert_array_equal(select_episodes(returns, "expert", 0.3, 0), [2, 4, 6])
    sampled = select_episodes(returns, "sampled-replay", 0.3, 5)
    assert len(sampled) == 3 and np.all(np.diff(sampled) > 0)
    np.testing.assert_array_equal(sampled, select_episodes(returns, "sampled-replay", 0.3, 5))
    assert len(select_episodes(returns[:3], "expert", 0.1, 0)) == 1  # at least one episode


def test_derive_expert_subset(tmp_path):
    replay = write_synthetic(tmp_path / "replay", TASK, [30] * 10, chunk_episodes=3, seed=1)
    src = open_dataset(replay)
    out = derive_dataset(replay, tmp_path / "expert", "expert", fraction=0.2)
    ds = open_dataset(out)
    top = np.sort(np.argsort(-src.episode_returns)[:2])
    assert ds.meta["source"]["episodes"] == top.tolist()
    np.testing.assert_allclose(ds.episode_returns, src.episode_returns[top])
    np.testing.assert_array_equal(ds.episode(1)["frames"], src.episode(int(top[1]))["frames"])
    assert ds.meta["behavior"]["settings"]["select"] == "expert"


def test_saved_expert_round_trip_and_collection(tmp_path):
    import torch
    from stable_baselines3 import SAC

    from smart_agents.dmc import DMCStateEnv

    torch.manual_seed(0)
    env = DMCStateEnv(TASK)
    model = SAC(
        "MlpPolicy",
        env,
        learning_starts=50,
        batch_size=32,
        policy_kwargs={"net_arch": [32, 32]},
        seed=0,
        device="cpu",
    )
    model.learn(100)
    directory = save_expert(model, tmp_path / "expert", task=TASK)
    assert sorted(p.name for p in directory.iterdir()) == [
        "actor.safetensors",
        "expert.json",
    ]  # no pickle
    expert = load_expert(directory)
    obs = np.stack([env.reset(seed=s)[0] for s in range(5)])
    want, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(expert.act(obs, deterministic=True), want, rtol=1e-5, atol=1e-6)
    out = collect(
        CollectConfig(TASK, kind="expert", steps=250, expert_dir=str(directory), render=False),
        tmp_path / "d",
        progress=False,
    )
    ds = open_dataset(out)
    assert ds.num_episodes == 1 and len(ds.meta["behavior"]["settings"]["expert_sha256"]) == 64
    assert np.all(np.abs(ds.episode(0)["actions"]) <= 1)


def test_rerun_with_other_settings_is_refused(tmp_path):
    collect(
        CollectConfig(TASK, kind="random", steps=250, render=False), tmp_path / "d", progress=False
    )
    with pytest.raises(DatasetError) as info:
        collect(
            CollectConfig(TASK, kind="random", steps=250, seed=1, render=False),
            tmp_path / "d",
            progress=False,
        )
    assert info.value.field == "behavior.settings.seed"


def test_datasets_info_json(tmp_path, capsys):
    path = write_synthetic(tmp_path / "d", TASK, [30, 40])
    assert main(["datasets", "info", str(path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == 2 and summary["steps"] == 70 and summary["task"] == TASK
    assert summary["bytes"]["total"] > summary["bytes"]["frames"] > 0
    assert summary["render"]["image_size"] == 16 and summary["complete"]
    assert main(["datasets", "info", str(path)]) == 0
    assert "episodes   2" in capsys.readouterr().out


def test_train_expert_scores_cards_and_skips_when_done(tmp_path):
    from smart_agents.data.experts import evaluate_expert, train_expert

    learner = LearnerConfig(learning_starts=100, net_arch=[16], batch_size=16)
    out, replay = tmp_path / "expert", tmp_path / "replay"
    kwargs = dict(steps=500, out=out, replay_dir=replay, learner=learner, progress=False)
    train_expert("cartpole-balance", **kwargs)
    config = json.loads((out / "expert.json").read_text())
    ev = config["evaluation"]
    assert ev["episodes"] == len(ev["returns"]) == 10
    assert config["trained"]["steps"] == 500 and config["catalog_expert_score"] == 1000
    # The score is the saved actor's own, on the same seeded episodes.
    again = evaluate_expert(out)
    assert again.returns == pytest.approx(ev["returns"], abs=0.01)
    card = (out / "README.md").read_text()
    assert "smart-agents expert train cartpole-balance --steps 500" in card
    # The learner's replay and its Sampled Replay selection were recorded, unrendered.
    assert open_dataset(replay / "replay").num_steps == 500
    assert open_dataset(replay).num_episodes == 1 and not open_dataset(replay).rendered
    stamp = (out / "expert.json").stat().st_mtime_ns
    train_expert("cartpole-balance", **kwargs)  # finished: skipped
    assert (out / "expert.json").stat().st_mtime_ns == stamp
    # Another learner seed is another expert: not skipped, and not resumed from this replay.
    with pytest.raises(ValueError, match="seeds"):
        train_expert("cartpole-balance", seed=1, **kwargs)

"""Baselines: DT (model, objective, policy, checkpoints), ACL, SB3 SAC/PPO, the comparison table."""

from __future__ import annotations

import argparse
import csv
import json
import math

import numpy as np
import pytest
import torch
from data_helpers import write_synthetic
from gymnasium import spaces
from safetensors.torch import load_file, save_file

import smart_agents  # noqa: F401  (registers the envs)
from smart_agents.baselines.acl import (
    ACLConfig,
    ACLObjective,
    acl_contrastive_loss,
    choose_tokens,
    corrupt_tokens,
    corruption,
    interleave,
    num_chosen_tokens,
    pretrain_acl,
)
from smart_agents.baselines.cli import add_baseline
from smart_agents.baselines.dt import (
    DecisionTransformer,
    DecisionTransformerConfig,
    DTCheckpointMeta,
    DTObjective,
    DTPolicy,
    finetune_dt,
    load_dt_checkpoint,
    pretrain_dt,
    save_dt_checkpoint,
)
from smart_agents.baselines.table import comparison_table
from smart_agents.checkpoint import CheckpointError, load_checkpoint
from smart_agents.data.action_space import ActionSpaceLayout
from smart_agents.evaluate import EvalResult, evaluate, write_results_json
from smart_agents.model import ControlTransformer, ControlTransformerConfig
from smart_agents.policy import PixelPolicy, Policy
from smart_agents.train import TrainConfig

S = 36  # the smallest frame both CNNs (ours and SB3's NatureCNN) take


def tiny_dt(tasks=("cartpole-swingup",), context_len=4, seed=0, **overrides):
    layout = ActionSpaceLayout.from_tasks(tasks)
    cfg = DecisionTransformerConfig.preset(
        "tiny",
        context_len=context_len,
        action_dim=layout.dim,
        dropout=0.0,
        image_size=S,
        **overrides,
    )
    torch.manual_seed(seed)
    model = DecisionTransformer(cfg).eval()
    meta = DTCheckpointMeta(
        model=cfg,
        action_layout=layout,
        tasks=list(tasks),
        render={"image_size": S, "camera_id": 0, "preset": "fast"},
    )
    return model, meta


def random_frames(rng, shape):
    return rng.integers(0, 256, (*shape, 3, S, S), dtype=np.uint8)


def train_cfg(out, steps=6, **kw) -> TrainConfig:
    return TrainConfig(
        out_dir=str(out),
        epochs=1,
        steps_per_epoch=steps,
        batch_size=4,
        num_workers=0,
        precision="fp32",
        log_every=1,
        checkpoint_every=1000,
        **kw,
    )


def losses(out) -> list[float]:
    with open(out / "log.csv", newline="") as f:
        return [float(r["loss"]) for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    cartpole = write_synthetic(root / "cartpole", "cartpole-swingup", [30, 25], size=S)
    walker = write_synthetic(root / "walker", "walker-walk", [28, 30], size=S, seed=1)
    finger = write_synthetic(root / "finger", "finger-spin", [26, 24], size=S, seed=2)
    return {"cartpole": cartpole, "walker": walker, "finger": finger}


# --------------------------------------------------------------------------------------------
# Decision Transformer


def test_dt_config_round_trip_and_validation():
    cfg = DecisionTransformerConfig.preset("tiny", action_dim=3, rtg_scale=50)
    assert DecisionTransformerConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert cfg.d_model == ControlTransformerConfig.preset("tiny").d_model
    with pytest.raises(ValueError, match="unknown field"):
        DecisionTransformerConfig.from_dict({**cfg.to_dict(), "mask_token": "constant"})
    with pytest.raises(ValueError, match="rtg_scale"):
        DecisionTransformerConfig(rtg_scale=0)
    with pytest.raises(ValueError, match="unknown field"):
        DecisionTransformerConfig.preset("tiny", policy_head="bc")


def test_dt_action_sees_rtg_and_frame_of_its_step_and_nothing_later():
    model, _ = tiny_dt(tasks=("walker-walk",), context_len=5, rtg_scale=10.0)
    B, L, A = 2, 5, model.config.action_dim
    rng = np.random.default_rng(0)
    obs = torch.from_numpy(random_frames(rng, (B, L)))
    actions = torch.rand(B, L, A) * 2 - 1
    rtg = torch.rand(B, L) * 100
    ts = torch.tensor([0, 7])
    with torch.no_grad():
        base = model(obs, actions, rtg, ts)
        t = 2
        a2 = actions.clone()
        a2[:, t] = -a2[:, t]
        r2 = rtg.clone()
        r2[:, t] += 500
        o2 = obs.clone()
        o2[:, t] = 255 - o2[:, t]
        for name, out in {
            "action": model(obs, a2, rtg, ts),
            "rtg": model(obs, actions, r2, ts),
            "frame": model(o2, actions, rtg, ts),
        }.items():
            # Steps before t never see the change; a_t is hidden from its own prediction.
            last_unchanged = t if name == "action" else t - 1
            assert torch.allclose(out[:, : last_unchanged + 1], base[:, : last_unchanged + 1]), name
            assert not torch.allclose(out[:, last_unchanged + 1], base[:, last_unchanged + 1]), name
    assert base.abs().max() <= 1.0  # Tanh head


def test_dt_objective_loss_falls_and_averages_over_valid_dims():
    model, _ = tiny_dt(tasks=("walker-walk", "cartpole-swingup"), context_len=4)
    model.train()
    B, L, A = 8, 4, model.config.action_dim
    g = torch.Generator().manual_seed(0)
    mask = torch.ones(B, A)
    mask[:, 6:] = 0.0
    batch = {
        "obs": torch.randint(0, 256, (B, L, 3, S, S), dtype=torch.uint8, generator=g),
        "actions": (torch.rand(B, L, A, generator=g) * 1.6 - 0.8) * mask[:, None],
        "action_mask": mask,
        "rtg": torch.rand(B, L, generator=g) * 500,
        "timestep": torch.randint(0, 50, (B,), generator=g),
    }
    objective = DTObjective()
    assert not objective.uses_momentum_encoder
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    history = []
    for _ in range(40):
        out = objective(model, batch, 0.0, None)
        assert set(out) == {"action", "loss"}
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        history.append(float(out["loss"].detach()))
    assert history[-1] < 0.3 * history[0]
    # The mean runs over the valid dims only (the padding's predictions are free).
    with torch.no_grad():
        pred = model(batch["obs"], batch["actions"], batch["rtg"], batch["timestep"])
        sq = (pred - batch["actions"]).square() * mask[:, None]
        loss = objective(model, batch, 0.0, None)["loss"]
        assert torch.allclose(loss, sq.sum() / (mask.sum() * L))
        assert (pred[..., 6:] - batch["actions"][..., 6:]).abs().max() > 0.01


def reference_action(model, slc, frames, executed, rtgs):
    """What the training layout gives for the newest frame: the window the sampler would cut."""
    c = model.config
    t = len(frames) - 1
    n = min(t + 1, c.context_len)
    start = t + 1 - n
    obs = torch.from_numpy(np.stack(frames[start:]).transpose(0, 3, 1, 2).copy())[None]
    acts = np.zeros((n, c.action_dim), np.float32)
    if n > 1:
        acts[:-1] = np.stack(executed[start:t])
    rtg = torch.tensor(rtgs[start:], dtype=torch.float32)[None]
    with torch.no_grad():
        out = model(obs, torch.from_numpy(acts)[None], rtg, torch.tensor([start]))[0, -1]
    return out.numpy()[slc]


def test_dt_policy_matches_the_training_layout_across_resets_and_sliding():
    tasks = ("cartpole-swingup", "walker-walk")
    model, meta = tiny_dt(tasks=tasks, context_len=4, rtg_scale=100.0)
    policy = DTPolicy(model, meta, task="walker-walk", target_return=300.0)
    slc = meta.action_layout.slice("walker-walk")
    rng = np.random.default_rng(1)
    hist = [{"frames": [], "executed": [], "rtgs": [], "rtg": 300.0} for _ in range(2)]
    starts = np.ones(2, dtype=bool)
    for step in range(11):
        if step == 6:
            starts[1] = True  # env 1 starts a new episode, env 0 keeps going (and slides)
        obs = random_frames(rng, (2,)).transpose(0, 2, 3, 1)
        for i in np.flatnonzero(starts):
            hist[i] = {"frames": [], "executed": [], "rtgs": [], "rtg": 300.0}
        for i in range(2):
            hist[i]["frames"].append(obs[i])
            hist[i]["rtgs"].append(hist[i]["rtg"])
        actions, state = policy.predict(obs, episode_start=starts)
        assert state is None and actions.shape == (2, 6) and actions.dtype == np.float32
        rewards = rng.uniform(0, 10, 2)
        for i in range(2):
            ref = reference_action(
                model, slc, hist[i]["frames"], hist[i]["executed"], hist[i]["rtgs"]
            )
            np.testing.assert_allclose(actions[i], ref, atol=1e-5)
            padded = np.zeros(model.config.action_dim, np.float32)
            padded[slc] = actions[i]
            hist[i]["executed"].append(padded)
            hist[i]["rtg"] -= rewards[i]
        policy.observe_reward(rewards)
        starts[:] = False
    np.testing.assert_allclose(policy.return_to_go, [h["rtg"] for h in hist])


def test_dt_policy_shapes_reward_protocol_and_target_return():
    model, meta = tiny_dt(rtg_scale=100.0)
    policy = DTPolicy(model, meta)
    assert policy.task == "cartpole-swingup" and policy.target_return == 875.0  # expert score
    rng = np.random.default_rng(0)
    frame = random_frames(rng, (1,))[0].transpose(1, 2, 0)
    action, _ = policy.predict(frame)
    assert action.shape == (1,)
    with pytest.raises(RuntimeError, match="observe_reward"):
        policy.predict(frame)
    policy.observe_reward(1.0)
    with pytest.raises(RuntimeError, match="once per env.step"):
        policy.observe_reward(1.0)
    chw, _ = policy.predict(frame.transpose(2, 0, 1)[None], episode_start=np.ones(1, bool))
    np.testing.assert_allclose(chw[0], action, atol=1e-6)  # (C, H, W) layout gives the same
    with pytest.raises(ValueError, match="36x36"):
        policy.predict(np.zeros((48, 48, 3), np.uint8), episode_start=np.ones(1, bool))

    actions = {}
    for target in (0.0, 5000.0):
        policy.set_target_return(target)
        policy.reset()
        actions[target], _ = policy.predict(np.stack([frame, frame]))
    assert not np.allclose(actions[0.0], actions[5000.0], atol=1e-4)


def test_dt_checkpoint_round_trip_and_strict_loading(tmp_path):
    model, meta = tiny_dt()
    folder = save_dt_checkpoint(tmp_path / "dt", model, meta, card="# dt\n")
    config = json.loads((folder / "config.json").read_text())
    assert config["format"] == "smart-agents/decision-transformer"
    loaded, meta2 = load_dt_checkpoint(folder)
    assert meta2 == meta
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])
    state = load_file(folder / "model.safetensors")
    state["extra.weight"] = torch.zeros(1)
    save_file(state, folder / "model.safetensors")
    with pytest.raises(CheckpointError, match="extra.weight"):
        load_dt_checkpoint(folder)
    config["model"]["d_model"] = "wide"
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="d_model"):
        load_dt_checkpoint(folder)


def test_dt_pretrain_then_finetune_on_a_new_domain(datasets, tmp_path):
    mixture = [datasets["cartpole"], datasets["walker"]]
    last = pretrain_dt(mixture, train_cfg(tmp_path / "pre", steps=8), "tiny", context_len=4)
    history = losses(tmp_path / "pre")
    assert len(history) == 8 and min(history[-3:]) < history[0]
    model, meta = load_dt_checkpoint(last)
    assert meta.tasks == ["cartpole-swingup", "walker-walk"] and model.config.action_dim == 7
    assert meta.training["kind"] == "dt-pretrain" and meta.training["steps"] == 8

    # finger is a new domain: fresh action tokenizer and head, every other weight kept. With
    # the pretrained weights' rate scaled to 0, only the fresh ones train.
    tuned = finetune_dt(
        last,
        datasets["finger"],
        train_cfg(tmp_path / "ft", steps=3),
        body_lr_scale=0.0,
        augment_shift=1,
    )
    ft_model, ft_meta = load_dt_checkpoint(tuned)
    assert ft_model.config.action_dim == 2 and ft_meta.tasks == ["finger-spin"]
    assert ft_meta.training["checkpoint"] == str(last)
    assert ft_meta.training["body_lr_scale"] == 0.0 and ft_meta.training["augment_shift"] == 1
    key = "blocks.0.attn.qkv.weight"
    assert torch.equal(ft_model.state_dict()[key], model.state_dict()[key])
    assert len(losses(tmp_path / "ft")) == 3
    # walker has a slice in the pretrained layout: it is kept, and so is every weight, which
    # now trains at the full rate.
    seen = finetune_dt(last, datasets["walker"], train_cfg(tmp_path / "seen", steps=2))
    seen_model, seen_meta = load_dt_checkpoint(seen)
    assert seen_meta.action_layout == meta.action_layout and seen_model.config.action_dim == 7
    assert not torch.equal(seen_model.state_dict()[key], model.state_dict()[key])
    assert ft_meta.action_layout == ActionSpaceLayout.from_tasks(["finger-spin"])
    scratch = finetune_dt(
        None,
        datasets["finger"],
        train_cfg(tmp_path / "sc", steps=2),
        model_preset="tiny",
        context_len=4,
    )
    assert load_dt_checkpoint(scratch)[1].training["checkpoint"] is None


def test_dt_and_smart_finetuning_pick_their_best_epoch_on_the_same_episodes(
    datasets, tmp_path, monkeypatch
):
    """Both evaluate on the finetune config's eval_seed, not on the training seed."""
    import smart_agents.evaluate
    from smart_agents.finetune import FinetuneConfig, finetune

    seeds = {}

    def fake_evaluate(policy, task, n_episodes, num_envs, seed, *args, **kwargs):
        seeds[type(policy).__name__] = seed
        return EvalResult(policy.task, [1.0] * n_episodes, [1] * n_episodes, seed, num_envs, 0.0)

    monkeypatch.setattr(smart_agents.evaluate, "evaluate", fake_evaluate)
    train = train_cfg(tmp_path / "dt", steps=1, seed=3)
    finetune_dt(
        None, datasets["cartpole"], train, eval_episodes=1, model_preset="tiny", context_len=4
    )
    smart = FinetuneConfig(
        task="cartpole-swingup",
        dataset=str(datasets["cartpole"]),
        model_preset="tiny",
        eval_episodes=1,
        train=train_cfg(tmp_path / "smart", steps=1, seed=3),
    )
    finetune(smart)
    assert seeds == {"DTPolicy": smart.eval_seed, "SMARTPolicy": smart.eval_seed}
    assert (tmp_path / "dt" / "best").is_dir()


def test_dt_policy_runs_under_the_evaluation_code():
    model, meta = tiny_dt(tasks=("cartpole-balance",))
    policy = DTPolicy(model, meta)
    assert isinstance(policy, PixelPolicy) and isinstance(policy, Policy)
    result = evaluate(policy, n_episodes=2, num_envs=2, vectorization="sync", max_episode_steps=6)
    assert result.task == "cartpole-balance" and result.lengths == [6, 6]
    assert policy.return_to_go is not None and np.all(policy.return_to_go < 1000.0)


# --------------------------------------------------------------------------------------------
# ACL


def test_acl_chooses_the_fraction_of_tokens_independently_per_sample():
    B, L = 64, 10
    assert num_chosen_tokens(L, 0.15) == 3 and num_chosen_tokens(30, 0.15) == 9
    assert num_chosen_tokens(2, 0.01) == 1  # at least one
    chosen = choose_tokens(B, L, 0.15, torch.Generator().manual_seed(0))
    assert chosen.shape == (B, 2 * L) and chosen.dtype == torch.bool
    assert (chosen.sum(1) == 3).all()
    assert len({tuple(row.tolist()) for row in chosen}) > B // 2  # patterns differ per sample
    assert chosen[:, 0::2].any() and chosen[:, 1::2].any()  # frames and actions alike
    again = choose_tokens(B, L, 0.15, torch.Generator().manual_seed(0))
    assert torch.equal(chosen, again)


def test_acl_corruption_follows_bert_proportions():
    cfg = ACLConfig()
    chosen = choose_tokens(4000, 10, 0.5, torch.Generator().manual_seed(1))
    to_mask, to_random = corruption(chosen, cfg, torch.Generator().manual_seed(2))
    assert not (to_mask & to_random).any() and not ((to_mask | to_random) & ~chosen).any()
    n = chosen.sum().item()
    assert to_mask.sum().item() / n == pytest.approx(0.8, abs=0.01)
    assert to_random.sum().item() / n == pytest.approx(0.1, abs=0.01)

    B, L, d = 3, 4, 5
    obs_emb, act_emb = torch.randn(B, L, d), torch.randn(B, L, d) + 10.0
    chosen = choose_tokens(B, L, 0.5, torch.Generator().manual_seed(3))
    to_mask, to_random = corruption(chosen, cfg, torch.Generator().manual_seed(4))
    mask_token = torch.full((d,), -1.0)
    o, a = corrupt_tokens(obs_emb, act_emb, to_mask, to_random, mask_token)
    x, orig = interleave(o, a), interleave(obs_emb, act_emb)
    assert torch.equal(x[~chosen], orig[~chosen]) and (x[to_mask] == -1.0).all()
    pool = {0: obs_emb.reshape(-1, d), 1: act_emb.reshape(-1, d)}
    for b, i in to_random.nonzero().tolist():  # a token of the same modality from the batch
        assert (pool[i % 2] == x[b, i]).all(-1).any()


def test_acl_contrastive_loss_rewards_matching_the_own_position():
    targets = torch.randn(2, 6, 8)
    chosen = torch.zeros(2, 6, dtype=torch.bool)
    chosen[:, [1, 4]] = True
    right = acl_contrastive_loss(targets * 3.0, targets, chosen, 0.05)
    wrong = acl_contrastive_loss(targets.roll(1, dims=1), targets, chosen, 0.05)
    assert right < 0.05 < wrong
    # Unchosen positions do not count.
    scrambled = targets.clone()
    scrambled[:, 0] = torch.randn(2, 8)
    assert torch.allclose(acl_contrastive_loss(scrambled, targets, chosen, 0.05), right, atol=1e-4)


def test_acl_contrastive_loss_gives_a_constant_frame_token_nothing_below_chance():
    # A dead frame encoder (every frame one token) must score chance, ln L, on frame positions
    # whatever the transformer outputs: with actions among the negatives it scored ln L against
    # the ln 2L of chance, which is how the first ACL start's encoder died.
    B, L, d = 3, 5, 8
    g = torch.Generator().manual_seed(0)
    actions = torch.randn(B, L, d, generator=g)
    chosen = torch.zeros(B, 2 * L, dtype=torch.bool)
    chosen[:, 0::2] = True  # every frame position
    constant = interleave(torch.ones(B, L, d), actions)
    for hidden in (constant * 5.0, torch.randn(B, 2 * L, d, generator=g)):
        loss = acl_contrastive_loss(hidden, constant, chosen, 0.1)
        assert loss == pytest.approx(math.log(L), abs=1e-5)
    # Frames that differ, predicted exactly, do beat chance.
    distinct = interleave(torch.randn(B, L, d, generator=g), actions)
    assert acl_contrastive_loss(distinct * 5.0, distinct, chosen, 0.1) < 0.5 * math.log(L)


def test_acl_loss_falls_and_gradients_reach_both_tokenizers():
    torch.manual_seed(0)
    cfg = ControlTransformerConfig.preset("tiny", context_len=6, action_dim=3, dropout=0.0)
    model = ControlTransformer(cfg)
    g = torch.Generator().manual_seed(0)
    B, L = 6, 6
    step = torch.arange(L).view(1, L, 1, 1, 1)
    batch = {
        # A step's brightness tells its place in the window: a masked frame can be inferred.
        "obs": (step * 40 + torch.randint(0, 30, (B, L, 3, S, S), generator=g)).to(torch.uint8),
        "actions": torch.rand(B, L, 3, generator=g) * 2 - 1,
        "timestep": torch.zeros(B, dtype=torch.long),
    }
    objective = ACLObjective(ACLConfig(mask_fraction=0.25))
    assert not objective.uses_momentum_encoder and objective.to_dict()["kind"] == "acl"
    out = objective(model, batch, 0.0, None, torch.Generator().manual_seed(0))
    out["loss"].backward()
    for name in (
        "obs_tokenizer.proj.weight",
        "action_tokenizer.proj.weight",
        "blocks.0.attn.qkv.weight",
    ):
        grad = dict(model.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(1)
    history = []
    for _ in range(40):
        out = objective(model, batch, 0.0, None, gen)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        history.append(float(out["loss"].detach()))
    # Below chance (ln L against the window's other frames or actions), not only below init.
    assert np.mean(history[-5:]) < 0.85 * math.log(L) < np.mean(history[:5])


def test_acl_pretraining_writes_a_control_transformer_checkpoint(datasets, tmp_path):
    last = pretrain_acl(
        [datasets["cartpole"], datasets["walker"]],
        ACLConfig(mask_fraction=0.25),
        train_cfg(tmp_path / "acl", steps=4),
        model_preset="tiny",
        context_len=4,
    )
    model, meta = load_checkpoint(last)  # an ordinary CT checkpoint: BC finetuning reads it
    assert model.config.policy_head is None and meta.objectives is None
    assert meta.training["kind"] == "acl-pretrain" and meta.training["acl"]["mask_fraction"] == 0.25
    assert len(losses(tmp_path / "acl")) == 4

    from smart_agents.finetune import FinetuneConfig, finetune

    tuned = finetune(
        FinetuneConfig(
            task="finger-spin",
            dataset=str(datasets["finger"]),
            checkpoint=str(last),
            eval_episodes=0,
            train=train_cfg(tmp_path / "bc", steps=2),
        )
    )
    bc_model, _ = load_checkpoint(tuned.last)
    assert bc_model.config.policy_head == "bc" and bc_model.config.action_dim == 2


# --------------------------------------------------------------------------------------------
# Stable-Baselines3


def test_timeout_aware_buffer_bootstraps_through_time_limits_in_the_compact_layout():
    from smart_agents.baselines.sb3 import TimeoutAwareReplayBuffer

    obs_space = spaces.Box(0, 255, (2,), np.uint8)
    act_space = spaces.Box(-1, 1, (1,), np.float32)
    buf = TimeoutAwareReplayBuffer(8, obs_space, act_space, device="cpu")
    assert buf.optimize_memory_usage and not hasattr(buf, "next_observations")
    # Two 3-step episodes; obs k is [k, k]; the last transition of each ends by the time limit.
    k = 0
    for episode in range(2):
        for t in range(3):
            last = t == 2
            nxt = 100 + episode if last else k + 1  # the final frame, never stored as an obs
            buf.add(
                np.full((1, 2), k),
                np.full((1, 2), nxt),
                np.zeros((1, 1)),
                np.ones(1),
                np.array([last]),
                [{"TimeLimit.truncated": last}],
            )
            k = k + 1 if not last else 10 * (episode + 1)
    samples = buf._get_samples(np.arange(6))
    obs, next_obs = samples.observations[:, 0].numpy(), samples.next_observations[:, 0].numpy()
    np.testing.assert_array_equal(obs, [0, 1, 2, 10, 11, 12])
    np.testing.assert_array_equal(next_obs, [1, 2, 100, 11, 12, 101])
    assert samples.dones.sum() == 0  # time limits are not terminations
    # Overwriting a slot forgets its final frame.
    for _ in range(8):
        buf.add(
            np.zeros((1, 2)), np.ones((1, 2)), np.zeros((1, 1)), np.ones(1), np.array([False]), [{}]
        )
    assert not buf.final_observations and not buf.has_final.any()


@pytest.mark.parametrize(
    "algo, kwargs",
    [
        ("sac", {"learning_starts": 120, "batch_size": 16}),
        ("ppo", {"n_steps": 64, "batch_size": 32, "n_epochs": 1}),
    ],
)
def test_sb3_cnn_policy_trains_saves_without_pickle_reloads_and_evaluates(tmp_path, algo, kwargs):
    from smart_agents.baselines.sb3 import load_sb3_policy, train_sb3

    out = tmp_path / algo
    model = train_sb3(
        algo,
        "cartpole-balance",
        200,
        seed=0,
        out_dir=out,
        image_size=S,
        algo_kwargs=kwargs,
        device="cpu",
        progress_bar=False,
    )
    assert model.num_timesteps >= 200
    folder = out / "policy"
    assert sorted(p.name for p in folder.iterdir()) == [
        "README.md",
        "config.json",
        "model.safetensors",
    ]
    config = json.loads((folder / "config.json").read_text())
    assert config["format"] == "smart-agents/sb3-policy" and config["algo"] == algo
    assert config["observation_space"]["shape"] == [3, S, S]
    assert (out / "monitor.csv").is_file()
    if algo == "sac":
        assert config["training"]["algo_kwargs"]["optimize_memory_usage"] is True
        assert not hasattr(model.replay_buffer, "next_observations")

    policy = load_sb3_policy(folder)
    assert isinstance(policy, Policy)  # what evaluation drives
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (3, S, S, 3), dtype=np.uint8)
    expected, _ = model.predict(obs, deterministic=True)
    got, _ = policy.predict(obs, deterministic=True)
    np.testing.assert_allclose(got, expected, atol=1e-6)
    single, _ = policy.predict(obs[0])
    assert single.shape == (1,)
    result = evaluate(policy, n_episodes=2, num_envs=1, vectorization="sync", max_episode_steps=5)
    assert result.task == "cartpole-balance" and result.lengths == [5, 5]

    for cls, match in (("os:system", "outside"), ("torch.hub:load", "not a torch module")):
        (folder / "config.json").write_text(json.dumps({**config, "policy_class": cls}))
        with pytest.raises(CheckpointError, match=match):
            load_sb3_policy(folder)


def test_a_killed_sac_run_resumes_from_its_last_episode_start_and_ends_as_an_uninterrupted_one(
    tmp_path, monkeypatch
):
    from smart_agents.baselines.sac_resume import ResumeCallback
    from smart_agents.baselines.sb3 import train_sb3

    # Two 250-step episodes; gradient steps from step 200, so the state saved at the second
    # episode's start holds trained weights, Adam moments and a part-filled buffer.
    kwargs = {"learning_starts": 200, "batch_size": 8}
    common = dict(seed=0, image_size=S, algo_kwargs=kwargs, device="cpu", progress_bar=False)
    whole = train_sb3("sac", "cartpole-balance", 500, out_dir=tmp_path / "whole", **common)

    def killed_at_step_300(self):
        if self.model.num_timesteps >= 300:
            raise KeyboardInterrupt
        return True

    out = tmp_path / "resumed"
    with monkeypatch.context() as m:
        m.setattr(ResumeCallback, "_on_step", killed_at_step_300)
        with pytest.raises(KeyboardInterrupt):
            train_sb3("sac", "cartpole-balance", 500, out_dir=out, resume=True, **common)
    state = json.loads((out / "resume" / "state.json").read_text())
    assert state["num_timesteps"] == 250 and state["episode"] == 1
    assert not list(out.glob("policy"))  # it did not finish

    with pytest.raises(ValueError, match="total_steps: saved 500, now 750"):
        train_sb3("sac", "cartpole-balance", 750, out_dir=out, resume=True, **common)
    resumed = train_sb3("sac", "cartpole-balance", 500, out_dir=out, resume=True, **common)
    assert resumed.num_timesteps == 500 and resumed._n_updates == whole._n_updates
    ours, theirs = resumed.policy.state_dict(), whole.policy.state_dict()
    assert ours.keys() == theirs.keys()
    for key in ours:
        torch.testing.assert_close(ours[key], theirs[key], rtol=0, atol=0, msg=key)
    np.testing.assert_array_equal(
        resumed.replay_buffer.observations, whole.replay_buffer.observations
    )
    # Each episode once in the training log, with the uninterrupted run's returns.
    rows = [(out / "monitor.csv"), (tmp_path / "whole" / "monitor.csv")]
    returns = [[line.split(",")[0] for line in p.read_text().splitlines()[2:]] for p in rows]
    assert len(returns[0]) == 2 and returns[0] == returns[1]
    config = json.loads((out / "policy" / "config.json").read_text())
    assert config["training"]["num_timesteps"] == 500
    # Resumed at its end, it trains nothing more and writes the same policy.
    again = train_sb3("sac", "cartpole-balance", 500, out_dir=out, resume=True, **common)
    torch.testing.assert_close(again.policy.state_dict(), ours, rtol=0, atol=0)


def test_sb3_rejects_policy_kwargs_it_cannot_save(tmp_path):
    from smart_agents.baselines.sb3 import train_sb3

    with pytest.raises(ValueError, match="JSON"):
        train_sb3(
            "ppo",
            "cartpole-balance",
            10,
            out_dir=tmp_path,
            image_size=S,
            algo_kwargs={"policy_kwargs": {"net_arch": lambda: 1}},
        )


# --------------------------------------------------------------------------------------------
# Comparison table and CLI


def result(task, returns):
    return EvalResult(task, list(returns), [250] * len(returns), 0, 1, 1.0)


def test_comparison_table_rows_and_relative_improvement(tmp_path):
    a = write_results_json(
        tmp_path / "a.json",
        {
            "scratch": result("cartpole-balance", [100, 200]),
            "SMART": result("cartpole-balance", [300, 300]),
        },
    )
    b = write_results_json(tmp_path / "b.json", {"ckpt/last": result("cartpole-balance", [75, 75])})
    table = comparison_table([a, ("DT", b)])
    lines = table.splitlines()
    assert lines[0] == "**cartpole-balance** (2 evaluation episodes)"
    assert lines[2] == "| method | return | normalized score | relative improvement |"
    assert lines[4] == "| scratch | 150.0 ± 50.0 | 0.150 | - |"
    assert lines[5] == "| SMART | 300.0 ± 0.0 | 0.300 | +100.0% |"
    assert lines[6] == "| DT | 75.0 ± 0.0 | 0.075 | -50.0% |"

    # Several tasks: one section each; a task without a scratch row has no improvement column values.
    c = write_results_json(tmp_path / "c.json", {"SMART": result("walker-walk", [95.0])})
    multi = comparison_table([a, c])
    assert multi.count("**") == 4 and "| SMART | 95.0 ± 0.0 | 0.100 | - |" in multi
    assert "walker-walk" not in comparison_table([a, c], task="cartpole-balance")
    with pytest.raises(ValueError, match="second result"):
        comparison_table([a, a])
    with pytest.raises(ValueError, match="one"):
        comparison_table([("x", a)])


def test_baseline_cli_table_and_registration(tmp_path, capsys):
    a = write_results_json(tmp_path / "a.json", {"scratch": result("cartpole-balance", [10.0])})
    b = write_results_json(tmp_path / "b.json", {"run": result("cartpole-balance", [15.0])})
    parser = argparse.ArgumentParser(prog="smart-agents")
    add_baseline(parser.add_subparsers(dest="command", required=True))
    out = tmp_path / "table.md"
    args = parser.parse_args(["baseline", "table", str(a), f"SB3={b}", "--out", str(out)])
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "| SB3 | 15.0 ± 0.0 | 0.015 | +50.0% |" in printed
    assert out.read_text().strip() == printed.strip()
    for command in ("dt-pretrain", "dt-finetune", "acl-pretrain", "sb3", "evaluate"):
        with pytest.raises(SystemExit):  # every subcommand exists and has required arguments
            parser.parse_args(["baseline", command])

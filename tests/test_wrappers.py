"""SMARTFeatures and SMARTFeaturesVec: frozen-model observations for Gymnasium and SB3."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from bandit_helpers import ColorBandit
from checkpoint_helpers import IMAGE_SIZE, write_checkpoint
from gymnasium.utils.env_checker import check_env
from stable_baselines3 import SAC
from stable_baselines3.common.vec_env import DummyVecEnv

import smart_agents  # noqa: F401  (registers the envs)
from smart_agents.model import causal_mask
from smart_agents.sb3 import SMARTFeaturesVec
from smart_agents.wrappers import SMARTFeatures

CKPT = "smart-exploratory"
TASK = "cartpole-swingup"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny checkpoint (36x36 frames, context_len 8) for cartpole-swingup."""
    return str(write_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny", policy_head=None))


def _tiny_env(max_steps: int | None = None):
    env = gym.make(f"smart_agents/{TASK}-v0", image_size=IMAGE_SIZE)
    return env if max_steps is None else gym.wrappers.TimeLimit(env, max_steps)


def _count_frames(encoder) -> list[int]:
    """Record how many frames each call of the frame encoder gets."""
    calls: list[int] = []
    tokenizer = encoder.model.obs_tokenizer
    forward = tokenizer.forward

    def counted(frames):
        calls.append(frames.shape[0])
        return forward(frames)

    tokenizer.forward = counted
    return calls


@pytest.mark.parametrize("features", ["frame", "context"])
def test_check_env_passes_and_the_observation_is_the_frozen_models(features):
    env = SMARTFeatures(gym.make(f"smart_agents/{TASK}-v0"), CKPT, features=features)
    check_env(env, skip_render_check=True)
    dim = 3 * 128 if features == "frame" else 128
    assert env.observation_space.shape == (dim,) and env.observation_space.dtype == np.float32
    obs, _ = env.reset(seed=0)
    assert obs.shape == (dim,) and np.isfinite(obs).all()
    if features == "frame":  # the first frame fills every slot
        np.testing.assert_array_equal(obs[:128], obs[256:])
    env.close()


def test_each_frame_is_encoded_once_and_a_window_slides_past_context_len():
    env = SMARTFeatures(gym.make(f"smart_agents/{TASK}-v0"), CKPT, features="context")
    calls = _count_frames(env.encoder)
    env.reset(seed=0)
    for _ in range(35):  # past the 30-step window
        env.step(env.action_space.sample())
    assert calls == [1] * 36
    assert env.encoder._len[0] == 30 and env.encoder._step[0] == 35
    env.close()


def test_context_features_are_the_transformer_hidden_state_at_the_current_frame(tiny):
    # fp32 wherever bf16 is native too: the reference below runs the encoder's own modules.
    env = SMARTFeatures(_tiny_env(), tiny, features="context", precision="fp32")
    model = env.encoder.model
    L = model.config.context_len
    obs, _ = env.reset(seed=1)
    frames = [env.unwrapped._frame.copy()]
    actions: list[np.ndarray] = []
    rng = np.random.default_rng(0)
    with torch.no_grad():
        for t in range(L + 4):
            n = min(t + 1, L)
            s = t + 1 - n
            x = torch.from_numpy(np.stack(frames[s : t + 1])).permute(0, 3, 1, 2)
            a = np.zeros((n, model.config.action_dim), np.float32)
            if n > 1:
                a[:-1, :1] = np.stack(actions[s:t])
            tokens = model.embed_tokens(
                model.obs_tokenizer(x)[None],
                model.action_tokenizer(torch.from_numpy(a))[None],
                torch.tensor([s]),
            )
            expected = model.transformer(tokens, causal_mask(n))[0, 2 * (n - 1)]
            np.testing.assert_allclose(obs, expected.numpy(), rtol=1e-4, atol=1e-5)
            action = rng.uniform(-1, 1, 1).astype(np.float32)
            actions.append(action)
            obs, *_ = env.step(action)
            frames.append(env.unwrapped._frame.copy())
    env.close()


def test_the_vector_form_batches_envs_and_gives_terminal_features(tiny):
    n, steps, horizon = 2, 9, 6
    venv = SMARTFeaturesVec(DummyVecEnv([lambda: _tiny_env(horizon)] * n), tiny, features="context")
    calls = _count_frames(venv.encoder)
    singles = [SMARTFeatures(_tiny_env(horizon), tiny, features="context") for _ in range(n)]
    venv.seed(5)
    obs = venv.reset()
    expected = [env.reset(seed=5 + i)[0] for i, env in enumerate(singles)]
    np.testing.assert_allclose(obs, np.stack(expected), rtol=1e-5, atol=1e-6)
    rng = np.random.default_rng(0)
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
        obs, _, dones, infos = venv.step(actions)
        for i, env in enumerate(singles):
            single, _, term, trunc, _ = env.step(actions[i])
            if dones[i]:
                assert term or trunc
                terminal = infos[i]["terminal_observation"]
                np.testing.assert_allclose(terminal, single, rtol=1e-5, atol=1e-6)
                single, _ = env.reset()
            np.testing.assert_allclose(obs[i], single, rtol=1e-5, atol=1e-6)
    # One batch per step for both envs, plus one for the episodes that began mid-run: each
    # frame once.
    assert len(calls) == steps + 1 + steps // horizon
    assert sum(calls) == n * (steps + 1) + n * (steps // horizon)
    venv.close()


def test_sac_mlp_policy_learns_on_the_wrapper():
    env = SMARTFeatures(ColorBandit(), CKPT)
    model = SAC(
        "MlpPolicy",
        env,
        learning_starts=16,
        batch_size=32,
        learning_rate=3e-3,
        ent_coef=0.02,  # rewards in [-1, 1]: a unit entropy bonus would drown them
        buffer_size=1000,
        seed=0,
        policy_kwargs={"net_arch": [64, 64]},
    )
    model.learn(100)
    red = env.encoder.start(np.zeros(1, np.int64), ColorBandit.frame(+1)[None])[0]
    blue = env.encoder.start(np.zeros(1, np.int64), ColorBandit.frame(-1)[None])[0]
    assert model.predict(red, deterministic=True)[0][0] > 0.3
    assert model.predict(blue, deterministic=True)[0][0] < -0.3


def test_action_layout_and_user_mistakes(tiny):
    finger = SMARTFeatures(gym.make("smart_agents/finger-spin-v0"), CKPT, features="context")
    assert finger.encoder.model.config.action_dim == 2  # unseen domain: a fresh tokenizer
    cartpole = SMARTFeatures(gym.make(f"smart_agents/{TASK}-v0"), CKPT, features="context")
    assert cartpole.encoder.model.config.action_dim == 17 and cartpole.encoder._slice == slice(0, 1)
    with pytest.raises(ValueError, match="features must be one of"):
        SMARTFeatures(_tiny_env(), tiny, features="pixels")
    with pytest.raises(ValueError, match="image_size=84"):
        SMARTFeatures(gym.make(f"smart_agents/{TASK}-v0", image_size=64), CKPT)
    for env in (finger, cartpole):
        env.close()


@pytest.mark.parametrize("scratch", [False, True])
def test_building_the_wrapper_leaves_the_global_rng_alone(tiny, scratch):
    # A learner seeded before its evaluation env is built must draw the same noise either way.
    torch.manual_seed(0)
    before = torch.get_rng_state()
    env = SMARTFeatures(_tiny_env(), tiny, features="context", scratch=scratch)
    assert torch.equal(torch.get_rng_state(), before)
    env.close()


def test_random_init_features_come_from_fresh_weights_of_the_same_architecture(tiny):
    pretrained = SMARTFeatures(_tiny_env(), tiny, features="context").encoder.model
    fresh = [
        SMARTFeatures(_tiny_env(), tiny, features="context", scratch=True, seed=s).encoder.model
        for s in (1, 1, 2)  # the tiny checkpoint itself holds seed 0's initial weights
    ]
    ref = pretrained.state_dict()
    assert fresh[0].config == pretrained.config
    for model in fresh:
        state = model.state_dict()
        assert {k: v.shape for k, v in state.items()} == {k: v.shape for k, v in ref.items()}
    weight = "obs_tokenizer.proj.weight"
    assert not torch.equal(fresh[0].state_dict()[weight], ref[weight])
    assert torch.equal(fresh[0].state_dict()[weight], fresh[1].state_dict()[weight])  # seeded
    assert not torch.equal(fresh[0].state_dict()[weight], fresh[2].state_dict()[weight])

"""A frozen pretrained SMART model as the observation of a Gymnasium env or an SB3 VecEnv.

``SMARTFeatures(env, "smart-exploratory")`` replaces each uint8 frame by the frozen model's
output (float32), so any Stable-Baselines3 algorithm trains on it with ``MlpPolicy``:

- ``features="frame"``: the frame encoder's tokens (the Control Transformer's observation
  tokenizer) of the last ``frames`` frames, concatenated, oldest first (an episode's first
  frame fills the slots before it, like ``FrameStackObservation``'s padding);
- ``features="context"``: the Control Transformer's hidden state at the current observation
  token given the episode's last ``context_len`` (frame, action) pairs, as the BC head sees it:
  velocity lives in the context, not in one frame. The window is laid out as
  :class:`smart_agents.policy.PixelPolicy` lays it out (start-step embedding of the window's
  first step, a full window slides by one step) and read with :func:`~smart_agents.policy.hidden_at`.

Each frame goes through the encoder once: its token is cached, and the actions the agent
takes (recorded by the wrapper's ``step``) are tokenized once. A task whose domain is outside
the checkpoint's action layout (an unseen domain, a non-catalog env) gets a fresh action
tokenizer drawn from ``seed``, as finetuning re-initialises it for a new action space; frozen,
it is a fixed random projection of the action.

:class:`smart_agents.sb3.SMARTFeaturesVec` is the vector form for SB3 VecEnvs (there, as it
needs Stable-Baselines3, while this module needs only Gymnasium).
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch import Tensor

from smart_agents import hub
from smart_agents.catalog import TaskSpec, get_task
from smart_agents.checkpoint import CheckpointMeta, load_checkpoint
from smart_agents.data.action_space import ActionSpaceError
from smart_agents.model import ControlTransformer, causal_mask
from smart_agents.policy import hidden_at
from smart_agents.precision import resolve_precision

FEATURES = ("frame", "context")
DEFAULT_FRAMES = 3  # frame features: tokens of the last 3 frames, as pixel SAC stacks 3 frames


def load_model(
    checkpoint: str | os.PathLike, *, scratch: bool = False, seed: int = 0
) -> tuple[ControlTransformer, CheckpointMeta]:
    """A checkpoint's Control Transformer (folder, zoo name or Hub id), in eval mode.

    ``scratch``: the same architecture with fresh weights drawn from ``seed`` (the paper's
    Scratch baseline). Neither kind touches the global torch RNG: building the model's
    initial weights before loading would otherwise draw from it, so an env built after a
    learner's RNG is seeded or restored (a resumed run's evaluator) would shift the learner.
    """
    with torch.random.fork_rng(devices=[]):
        model, meta = load_checkpoint(hub.resolve(checkpoint))
        if scratch:
            torch.manual_seed(seed)
            model = ControlTransformer(model.config)
    return model.eval(), meta


def frame_layout(space: spaces.Space, image_size: int, about: str) -> bool:
    """Whether ``space`` holds channels-first RGB frames (else channels-last); raises unless it
    is a uint8 (S, S, 3) or (3, S, S) Box with S = ``image_size``."""
    S = image_size
    if isinstance(space, spaces.Box) and space.dtype == np.uint8:
        if space.shape == (3, S, S):
            return True
        if space.shape == (S, S, 3):
            return False
    raise ValueError(
        f"{about}: the env observes {space}; the checkpoint encodes uint8 RGB frames of shape "
        f"({S}, {S}, 3) or (3, {S}, {S}) (make the env with image_size={S})"
    )


class FrozenFeatures:
    """The frozen model's features of ``num_envs`` envs' frames; the state both wrappers share.

    ``start(envs, frames)`` begins new episodes, ``record(actions)`` notes every env's action,
    ``push(envs, frames)`` adds each env's next frame; both return the envs' features.
    """

    def __init__(
        self,
        checkpoint: str | os.PathLike,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        *,
        num_envs: int = 1,
        task: str | TaskSpec | None = None,
        features: str = "frame",
        frames: int = DEFAULT_FRAMES,
        scratch: bool = False,
        seed: int = 0,
        device: str | torch.device = "cpu",
        precision: str = "auto",
    ):
        if features not in FEATURES:
            raise ValueError(f"features must be one of {FEATURES}, got {features!r}")
        if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
            raise ValueError(f"frames must be a positive int, got {frames!r}")
        if not isinstance(action_space, spaces.Box) or len(action_space.shape) != 1:
            raise ValueError(f"SMARTFeatures: the env acts in {action_space}; it needs a 1-D Box")
        self.device = torch.device(device)
        self.precision = resolve_precision(precision, self.device)
        model, meta = load_model(checkpoint, scratch=scratch, seed=seed)
        self.channels_first = frame_layout(
            observation_space, model.config.image_size, f"checkpoint {checkpoint}"
        )
        self.features, self.frames = features, frames
        self.num_envs, self.action_dim = num_envs, int(action_space.shape[0])
        action_dim = self.action_dim
        spec = get_task(task) if isinstance(task, str) else task
        self._slice = self._action_slice(model, meta, spec, action_dim, seed)
        self._dtype = torch.bfloat16 if self.precision == "bf16" else torch.float32
        self.model = model.to(self.device, self._dtype).eval().requires_grad_(False)
        self.meta = meta
        c = self.model.config
        d, n, L = c.d_model, num_envs, c.context_len
        if features == "frame":
            self.observation_space = spaces.Box(-1.0, 1.0, (frames * d,), np.float32)  # Tanh
            self._stack = torch.zeros(n, frames, d, dtype=self._dtype, device=self.device)
        else:
            self.observation_space = spaces.Box(-np.inf, np.inf, (d,), np.float32)
            self._obs_tok = torch.zeros(n, L, d, dtype=self._dtype, device=self.device)
            self._act_tok = torch.zeros(n, L, d, dtype=self._dtype, device=self.device)
            self._len = np.zeros(n, dtype=np.int64)  # steps in each env's window (0..L)
            self._step = np.full(n, -1, dtype=np.int64)  # episode step of each latest frame
            self._mask = causal_mask(L, self.device)

    @staticmethod
    def _action_slice(
        model: ControlTransformer,
        meta: CheckpointMeta,
        spec: TaskSpec | None,
        action_dim: int,
        seed: int,
    ) -> slice:
        """Where the env's actions go in the model's action vector; a fresh action tokenizer
        for an action space outside the checkpoint's layout."""
        if spec is not None:
            try:
                return meta.action_layout.slice(spec.name)
            except ActionSpaceError:
                pass
        if model.config.action_dim != action_dim:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                model.reinit_action_space(action_dim)
        return slice(0, action_dim)

    # -- encoding ------------------------------------------------------------------------

    def _tokens(self, frames: np.ndarray) -> Tensor:
        x = torch.from_numpy(np.ascontiguousarray(frames)).to(self.device)
        if not self.channels_first:
            x = x.permute(0, 3, 1, 2)
        return self.model.obs_tokenizer(x).to(self._dtype)

    def _autocast(self):
        bf16 = self._dtype == torch.bfloat16
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=bf16)

    def start(self, envs: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """Begin a new episode in each of ``envs`` at its first frame; returns their features."""
        envs = np.asarray(envs, dtype=np.int64)
        if self.features == "frame":
            with torch.inference_mode(), self._autocast():
                self._stack[self._t(envs)] = self._tokens(frames)[:, None]
            return self._stack_features(envs)
        self._len[envs], self._step[envs] = 0, -1
        return self.push(envs, frames)

    def record(self, actions: np.ndarray) -> None:
        """Every env's action, (num_envs, action_dim), taken at its latest frame."""
        if self.features == "frame":
            return
        a = np.clip(np.asarray(actions, dtype=np.float32).reshape(self.num_envs, -1), -1.0, 1.0)
        padded = np.zeros((self.num_envs, self.model.config.action_dim), dtype=np.float32)
        padded[:, self._slice] = a
        rows = np.flatnonzero(self._len > 0)
        with torch.inference_mode(), self._autocast():
            executed = torch.from_numpy(padded[rows]).to(self.device, self._dtype)
            tokens = self.model.action_tokenizer(executed).to(self._dtype)
            self._act_tok[self._t(rows), self._t(self._len[rows] - 1)] = tokens

    def push(self, envs: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """Add each of ``envs``' next frame (after its recorded action); returns their features."""
        envs = np.asarray(envs, dtype=np.int64)
        with torch.inference_mode(), self._autocast():
            tokens = self._tokens(frames)
            rows = self._t(envs)
            if self.features == "frame":
                self._stack[rows] = torch.cat([self._stack[rows, 1:], tokens[:, None]], dim=1)
                return self._stack_features(envs)
            L = self.model.config.context_len
            full = self._t(envs[self._len[envs] == L])
            if full.numel():  # a full window slides by one whole step
                for buf in (self._obs_tok, self._act_tok):
                    buf[full, :-1] = buf[full, 1:]  # the advanced-indexed right side is a copy
            self._len[envs] = np.minimum(self._len[envs] + 1, L)
            self._step[envs] += 1
            pos = self._t(self._len[envs] - 1)
            self._obs_tok[rows, pos] = tokens
            self._act_tok[rows, pos] = 0  # a_t's slot: the causal mask hides it from o_t
            return self._context_features(envs)

    def _t(self, index: np.ndarray) -> Tensor:
        return torch.from_numpy(np.asarray(index, dtype=np.int64)).to(self.device)

    def _stack_features(self, envs: np.ndarray) -> np.ndarray:
        return self._stack[self._t(envs)].reshape(len(envs), -1).float().cpu().numpy()

    def _context_features(self, envs: np.ndarray) -> np.ndarray:
        lens = self._len[envs]
        width = int(lens.max())
        # Windows late in a long episode keep the last start-step embedding (as the policy does).
        start = np.minimum(self._step[envs] + 1 - lens, self.model.config.max_timestep)
        rows = self._t(envs)
        tokens = self.model.embed_tokens(
            self._obs_tok[rows, :width],
            self._act_tok[rows, :width],
            torch.from_numpy(start).to(self.device),
        )
        query = torch.from_numpy(2 * (lens - 1)).to(self.device)  # o_t's token
        # The last token is some env's a_t placeholder, which no o_t attends to.
        hidden = hidden_at(self.model, tokens[:, :-1], self._mask, query)
        return hidden.float().cpu().numpy()


def _env_task(env: Any) -> TaskSpec | None:
    """The catalog task a smart_agents pixel env runs, if it is one."""
    return getattr(getattr(env, "unwrapped", env), "spec_entry", None)


class SMARTFeatures(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Observation = the frozen pretrained model's features of the env's frames (module docstring).

    Args:
        env: a Gymnasium env observing uint8 RGB frames (H, W, 3) or (3, H, W) at the
            checkpoint's image size, acting in a Box.
        checkpoint: folder, zoo name or Hub repo id.
        features: ``"frame"`` (tokens of the last ``frames`` frames) or ``"context"``.
        frames: how many frames' tokens ``"frame"`` concatenates.
        scratch: the checkpoint's architecture with fresh weights (drawn from ``seed``).
        seed: draws fresh weights (``scratch``) and a fresh action tokenizer (new action spaces).
        task: the catalog task, for the action layout (default: the env's own, if it has one).
        device, precision: where and how the model runs (``"auto"``: bf16 where native).
    """

    def __init__(
        self,
        env: gym.Env,
        checkpoint: str | os.PathLike = "smart-exploratory",
        features: str = "frame",
        frames: int = DEFAULT_FRAMES,
        *,
        scratch: bool = False,
        seed: int = 0,
        task: str | TaskSpec | None = None,
        device: str | torch.device = "cpu",
        precision: str = "auto",
    ):
        # Recorded, so that ``env.spec`` can make the wrapped env again (``check_env`` does).
        gym.utils.RecordConstructorArgs.__init__(
            self,
            checkpoint=os.fspath(checkpoint),
            features=features,
            frames=frames,
            scratch=scratch,
            seed=seed,
            task=task if task is None or isinstance(task, str) else task.name,
            device=str(device),
            precision=precision,
        )
        gym.Wrapper.__init__(self, env)
        self.encoder = FrozenFeatures(
            checkpoint,
            env.observation_space,
            env.action_space,
            task=task or _env_task(env),
            features=features,
            frames=frames,
            scratch=scratch,
            seed=seed,
            device=device,
            precision=precision,
        )
        self.observation_space = self.encoder.observation_space

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self.encoder.start(np.zeros(1, np.int64), obs[None])[0], info

    def step(self, action):
        self.encoder.record(np.asarray(action)[None])
        obs, reward, terminated, truncated, info = self.env.step(action)
        features = self.encoder.push(np.zeros(1, np.int64), obs[None])[0]
        return features, reward, terminated, truncated, info


__all__ = [
    "DEFAULT_FRAMES",
    "FEATURES",
    "FrozenFeatures",
    "SMARTFeatures",
    "frame_layout",
    "load_model",
]

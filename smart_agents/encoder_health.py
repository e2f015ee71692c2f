"""Frame-encoder health: does a pretrained frame encoder still tell frames apart?

A pretraining loss that a constant frame token can satisfy lets the encoder die: weight decay
shrinks the convolutions until no first-layer unit is positive on any frame, every frame maps
to the same token, and the loss curve looks like a plateau rather than a failure. It happened
to the ACL baseline's first start (see :mod:`smart_agents.baselines.acl`), and nothing in the
losses said so; finetuning from such a start is finetuning from a body that sees nothing.

:func:`encoder_health` measures two things on a few hundred real frames, and
:func:`check_encoder` warns when either says the encoder is dead. Pretraining checks its
result on its own data, finetuning checks the start it loads on the task's frames.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from smart_agents.model import ObservationTokenizer, prepare_frames

# Healthy encoders measured here: 20-77% of first-layer units active and a token spread of
# 0.72-0.93; the dead ACL start: 0% and 0.0000. The thresholds sit far below the healthy ones.
MIN_ACTIVE_UNITS = 0.01
MIN_TOKEN_SPREAD = 0.01
NUM_FRAMES = 320  # frames :func:`sample_frames` takes in all, shared out over the datasets
FRAMES_PER_EPISODE = 32  # at most this many from one episode, so one run of frames cannot dominate


class EncoderCollapseWarning(UserWarning):
    """A frame encoder maps every frame to (nearly) the same token."""


@dataclass(frozen=True)
class EncoderHealth:
    """What a frame encoder does with a set of frames."""

    active_units: float  # fraction of first-layer conv activations above zero, over all frames
    token_spread: float  # mean distance of a frame's token from the mean token, over mean norm
    num_frames: int

    @property
    def collapsed(self) -> bool:
        return self.active_units < MIN_ACTIVE_UNITS or self.token_spread < MIN_TOKEN_SPREAD

    def describe(self) -> str:
        return (
            f"{self.active_units:.0%} of first-layer units active and a token spread of "
            f"{self.token_spread:.3f} on {self.num_frames} frames"
        )


@torch.no_grad()
def encoder_health(tokenizer: ObservationTokenizer, frames: Tensor) -> EncoderHealth:
    """Measure ``tokenizer`` (in its own dtype) on uint8 frames (N, C, H, W), N >= 2."""
    if frames.dtype != torch.uint8 or frames.dim() != 4 or frames.shape[0] < 2:
        raise ValueError(
            f"encoder_health needs uint8 frames (N >= 2, C, H, W), got {frames.dtype} "
            f"{tuple(frames.shape)}"
        )
    frames = frames.to(next(tokenizer.parameters()).device)
    h = tokenizer.first_layer(prepare_frames(frames))
    tokens = tokenizer(frames).float()
    spread = (tokens - tokens.mean(0)).norm(dim=-1).mean() / tokens.norm(dim=-1).mean().clamp(
        min=1e-12
    )
    return EncoderHealth(float((h > 0).float().mean()), float(spread), int(frames.shape[0]))


def sample_frames(datasets: Sequence, total: int = NUM_FRAMES) -> Tensor:
    """About ``total`` frames shared out evenly over the opened datasets; each dataset's share
    is spread over its first episodes, at most :data:`FRAMES_PER_EPISODE` evenly spaced frames
    from each. A pooled start and a single-task start are then measured on as many frames."""
    if not datasets or total < 2:
        raise ValueError(
            f"sample_frames needs a dataset and total >= 2, got {len(datasets)}, {total}"
        )
    share = max(2, total // len(datasets))
    parts = []
    for data in datasets:
        episodes = min(data.num_episodes, -(-share // FRAMES_PER_EPISODE))
        for index in range(episodes):
            want = share // episodes + (index < share % episodes)
            frames = data.episode(index)["frames"]
            stride = max(1, len(frames) // want)
            parts.append(torch.from_numpy(frames[::stride][:want].copy()))
    return torch.cat(parts)


def check_encoder(tokenizer: ObservationTokenizer, frames: Tensor, what: str) -> EncoderHealth:
    """:func:`encoder_health`, with an :class:`EncoderCollapseWarning` naming ``what`` when the
    encoder is dead."""
    health = encoder_health(tokenizer, frames)
    if health.collapsed:
        warnings.warn(
            f"{what}: the frame encoder is dead ({health.describe()}; healthy encoders have "
            "tens of percent and a spread near 1): every frame gets nearly the same token, so "
            "the model cannot see. A pretraining objective that a constant frame token "
            "satisfies does this; do not build on this checkpoint.",
            EncoderCollapseWarning,
            stacklevel=2,
        )
    return health


__all__ = [
    "EncoderCollapseWarning",
    "EncoderHealth",
    "check_encoder",
    "encoder_health",
    "sample_frames",
]

"""The ACL baseline: BERT-style masked token prediction with a contrastive loss.

ACL (attentive contrastive learning, Yang & Nachum, 2021) is, in the SMART paper's words, "a
modified BERT that randomly masks and predicts tokens with a contrastive loss, pretrained on the
same dataset as SMART", with the same network as SMART. Here it is an objective on the Control
Transformer, so its checkpoints are ordinary Control Transformer checkpoints and finetune with
the project's BC / RTG finetuning unchanged.

Each step of training, independently for every sample:

1. choose ``mask_fraction`` of the window's 2L tokens (observations and actions alike)
   uniformly at random;
2. corrupt them as BERT does: most (``mask_token_prob``) become the mask token, some
   (``random_token_prob``) become a random token of the same modality drawn from the batch,
   the rest stay as they are;
3. run the non-causal (bidirectional) pass;
4. InfoNCE: the output at each chosen position must be closer (cosine similarity over a
   temperature) to the *original* embedding of the token at that position than to the
   embeddings of the window's other tokens of the same modality, which are the negatives.

Why the negatives are of one modality: with every token of the window as a negative, telling
frames from actions alone takes the loss from ln 2L to ln L, and a frame encoder that maps every
frame to one embedding gets there. A start pretrained that way had a dead frame encoder (no
first-layer unit positive on demonstration frames) with its loss flat at ln L. Against frames
only, a constant frame embedding scores exactly chance, so the loss rewards only what tells one
frame of the window from another.

Contrastive targets: the online tokenizers' embeddings, not a momentum encoder's, with
gradients flowing into them. ACL learns its representation through this one loss, as BERT
learns its input embeddings through its tied output layer; the negatives keep the targets from
collapsing, which is what a stop-gradient momentum target is for in SMART's forward term. A
momentum copy would also cover observations only (the trainer's EMA is of the frame encoder),
so the action tokens would need another rule; the online embeddings treat both modalities
alike. This is also how the appendix's contrastive variant of SMART in
:func:`smart_agents.objectives.contrastive_loss` pairs outputs with inputs.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from smart_agents.model import ControlTransformer, dataclass_from_dict, noncausal_mask
from smart_agents.objectives import contrastive_loss
from smart_agents.pretrain import pretrain_with, register_method
from smart_agents.train import TrainConfig


@dataclass
class ACLConfig:
    """How tokens are chosen and corrupted, and the InfoNCE temperature. BERT's proportions."""

    mask_fraction: float = 0.15  # of all 2L tokens of each window
    mask_token_prob: float = 0.8  # of the chosen tokens: replaced by the mask token
    random_token_prob: float = 0.1  # ... by a random same-modality token; the rest unchanged
    temperature: float = 0.1

    def __post_init__(self) -> None:
        if not 0.0 < self.mask_fraction <= 1.0:
            raise ValueError(f"ACLConfig.mask_fraction must be in (0, 1], got {self.mask_fraction}")
        for name in ("mask_token_prob", "random_token_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"ACLConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        if self.mask_token_prob + self.random_token_prob > 1.0:
            raise ValueError(
                "ACLConfig.mask_token_prob + random_token_prob must be <= 1, got "
                f"{self.mask_token_prob} + {self.random_token_prob}"
            )
        if not self.temperature > 0:
            raise ValueError(f"ACLConfig.temperature must be > 0, got {self.temperature}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ACLConfig:
        return dataclass_from_dict(cls, d)


# --------------------------------------------------------------------------------------------
# Masks and the loss (pure functions). Token 2i is o_{i+1}, token 2i+1 is a_{i+1}.


def num_chosen_tokens(L: int, fraction: float) -> int:
    """How many of a window's 2L tokens are chosen: the nearest integer to fraction * 2L, >= 1."""
    return max(1, min(2 * L, math.floor(fraction * 2 * L + 0.5)))


def choose_tokens(
    batch_size: int, L: int, fraction: float, generator: torch.Generator | None = None
) -> Tensor:
    """bool (B, 2L): ``num_chosen_tokens`` positions per sample, drawn independently per row."""
    n = num_chosen_tokens(L, fraction)
    # The n smallest of 2L uniform scores are a uniformly random n-subset.
    order = torch.rand(batch_size, 2 * L, generator=generator).argsort(dim=1)
    chosen = torch.zeros(batch_size, 2 * L, dtype=torch.bool)
    return chosen.scatter_(1, order[:, :n], True)


def corruption(
    chosen: Tensor, cfg: ACLConfig, generator: torch.Generator | None = None
) -> tuple[Tensor, Tensor]:
    """Split the chosen positions (B, 2L) into (replaced by the mask token, by a random token)."""
    u = torch.rand(chosen.shape, generator=generator)
    to_mask = chosen & (u < cfg.mask_token_prob)
    to_random = chosen & ~to_mask & (u < cfg.mask_token_prob + cfg.random_token_prob)
    return to_mask, to_random


def interleave(obs_emb: Tensor, act_emb: Tensor) -> Tensor:
    """(B, L, d) twice -> (B, 2L, d) in the order o_1, a_1, ..., o_L, a_L."""
    B, L, d = obs_emb.shape
    return torch.stack([obs_emb, act_emb], dim=2).reshape(B, 2 * L, d)


def corrupt_tokens(
    obs_emb: Tensor,
    act_emb: Tensor,
    to_mask: Tensor,
    to_random: Tensor,
    mask_token: Tensor,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """The transformer's input embeddings: chosen tokens replaced as ``corruption`` decided.

    A random replacement is the embedding of a uniformly drawn step of a uniformly drawn sample
    of the batch, of the same modality (frame for frame, action for action).
    """
    B, L, d = obs_emb.shape
    dev = obs_emb.device
    draws = [torch.randint(B * L, (B, L), generator=generator).to(dev) for _ in range(2)]
    random = interleave(obs_emb.reshape(B * L, d)[draws[0]], act_emb.reshape(B * L, d)[draws[1]])
    x = torch.where(to_random[..., None], random, interleave(obs_emb, act_emb))
    x = torch.where(to_mask[..., None], mask_token.to(x.dtype), x)
    return x[:, 0::2], x[:, 1::2]


def acl_contrastive_loss(
    hidden: Tensor, targets: Tensor, chosen: Tensor, temperature: float
) -> Tensor:
    """InfoNCE at each chosen position i of each window, against its own modality.

    ``hidden``, ``targets`` (B, 2L, d) and ``chosen`` (B, 2L) interleave o_1, a_1, ..., o_L, a_L.
    Positive: ``targets[b, i]`` (the original token embedding at i); negatives: the window's
    other L - 1 token embeddings of the same modality (module docstring). Cosine similarity over
    ``temperature``; the mean over the chosen positions. Chance is ln L.
    """
    return contrastive_loss(
        hidden,
        targets[:, 0::2],
        targets[:, 1::2],
        chosen[:, 0::2].float(),
        chosen[:, 1::2].float(),
        temperature,
    )


# --------------------------------------------------------------------------------------------
# The objective


class ACLObjective:
    """The ACL pretraining loss on a Control Transformer, for :class:`~smart_agents.train.Trainer`."""

    uses_momentum_encoder = False  # the targets are the online embeddings (module docstring)

    def __init__(self, cfg: ACLConfig | None = None):
        self.cfg = cfg or ACLConfig()

    def __call__(
        self,
        model: ControlTransformer,
        batch: dict[str, Tensor],
        progress: float,
        target_encoder: nn.Module | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, Tensor]:
        for key in ("obs", "actions", "timestep"):
            if key not in batch:
                raise ValueError(f"batch is missing {key!r}")
        obs, actions, timestep = batch["obs"], batch["actions"], batch["timestep"]
        B, L = actions.shape[:2]
        dev = actions.device
        obs_emb = model.encode_observations(obs)
        act_emb = model.encode_actions(actions)
        chosen = choose_tokens(B, L, self.cfg.mask_fraction, generator)
        to_mask, to_random = (m.to(dev) for m in corruption(chosen, self.cfg, generator))
        obs_in, act_in = corrupt_tokens(
            obs_emb, act_emb, to_mask, to_random, model.mask_token, generator
        )
        tokens = model.embed_tokens(obs_in, act_in, timestep)
        hidden = model.transformer(tokens, noncausal_mask(L, dev))
        loss = acl_contrastive_loss(
            hidden, interleave(obs_emb, act_emb), chosen.to(dev), self.cfg.temperature
        )
        return {"contrastive": loss, "loss": loss}

    def log_values(self, progress: float) -> dict[str, float]:
        return {}

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "acl", **self.cfg.to_dict()}


# --------------------------------------------------------------------------------------------
# Pretraining: SMART's recipe with this objective


register_method(
    "acl",
    lambda options, train, model: ACLObjective(options),
    options=ACLConfig,
    title="ACL-pretrained Control Transformer (baseline)",
)


def pretrain_acl(
    datasets: Sequence[str | os.PathLike],
    acl: ACLConfig | None = None,
    train: TrainConfig | None = None,
    model_preset: str = "paper",
    **config: Any,
) -> Path:
    """Pretrain a Control Transformer with ACL on the multi-task mixture; returns ``last/``.

    SMART's recipe with the ACL objective (:func:`smart_agents.pretrain.pretrain_with`, whose
    keywords ``config`` passes on): the same data, model and training. The checkpoint's
    ``objectives`` field is null (it holds SMART's ObjectiveConfig); the ACL settings are in
    ``training.acl``.
    """
    return pretrain_with(
        "acl", datasets, objectives=acl, train=train, model_preset=model_preset, **config
    )


__all__ = [
    "ACLConfig",
    "ACLObjective",
    "acl_contrastive_loss",
    "choose_tokens",
    "corrupt_tokens",
    "corruption",
    "interleave",
    "num_chosen_tokens",
    "pretrain_acl",
]

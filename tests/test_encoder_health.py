"""Frame-encoder health: a dead encoder is told apart from a live one, and the trainers say so."""

from __future__ import annotations

import warnings

import pytest
import torch
from checkpoint_helpers import IMAGE_SIZE, tiny_model
from data_helpers import write_synthetic

from smart_agents.data.store import open_dataset
from smart_agents.encoder_health import (
    FRAMES_PER_EPISODE,
    EncoderCollapseWarning,
    EncoderHealth,
    check_encoder,
    encoder_health,
    sample_frames,
)
from smart_agents.pretrain import add_encoder_health


def _frames(n: int = 16) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return torch.randint(0, 256, (n, 3, IMAGE_SIZE, IMAGE_SIZE), dtype=torch.uint8, generator=g)


def test_a_fresh_encoder_is_alive_and_a_dead_one_is_flagged():
    tokenizer = tiny_model()[0].obs_tokenizer
    live = encoder_health(tokenizer, _frames())
    assert 0.2 < live.active_units < 0.8 and live.token_spread > 0.1 and not live.collapsed
    with warnings.catch_warnings():
        warnings.simplefilter("error", EncoderCollapseWarning)
        check_encoder(tokenizer, _frames(), "fresh")
    # What weight decay left of the ACL start: no first-layer unit is ever positive.
    with torch.no_grad():
        tokenizer.convs[0].weight.zero_()
        tokenizer.convs[0].bias.fill_(-0.1)
    dead = encoder_health(tokenizer, _frames())
    assert dead.active_units == 0.0 and dead.token_spread < 1e-6 and dead.collapsed
    with pytest.warns(EncoderCollapseWarning, match="dead-start: the frame encoder is dead"):
        check_encoder(tokenizer, _frames(), "dead-start")


def test_constant_tokens_are_flagged_even_with_live_convolutions():
    tokenizer = tiny_model()[0].obs_tokenizer
    with torch.no_grad():
        tokenizer.proj.weight.zero_()
    health = encoder_health(tokenizer, _frames())
    assert health.active_units > 0.2 and health.token_spread < 1e-6 and health.collapsed


def test_encoder_health_needs_several_uint8_frames():
    tokenizer = tiny_model()[0].obs_tokenizer
    with pytest.raises(ValueError, match="uint8 frames"):
        encoder_health(tokenizer, _frames().float())
    with pytest.raises(ValueError, match="N >= 2"):
        encoder_health(tokenizer, _frames(1))


def test_sample_frames_shares_out_over_datasets_and_episodes(tmp_path):
    paths = [
        write_synthetic(tmp_path / "a", "cartpole-swingup", [40, 30], size=IMAGE_SIZE),
        write_synthetic(tmp_path / "b", "walker-walk", [10], size=IMAGE_SIZE),
    ]
    data = [open_dataset(p) for p in paths]
    frames = sample_frames(data, total=16)
    first = torch.from_numpy(data[0].episode(0)["frames"].copy())
    assert frames.dtype == torch.uint8 and frames.shape[0] == 8 + 8
    assert torch.equal(frames[:8], first[::5][:8])
    assert torch.equal(frames[8:], torch.from_numpy(data[1].episode(0)["frames"][:8].copy()))
    # One dataset alone gets the whole budget, spread over episodes once one cannot hold it.
    alone = sample_frames(data[:1], total=2 * FRAMES_PER_EPISODE)
    episodes = [torch.from_numpy(data[0].episode(i)["frames"].copy()) for i in range(2)]
    assert alone.shape[0] == 32 + 30  # an episode gives its share, or all it has
    assert torch.equal(alone[:32], episodes[0][:32]) and torch.equal(alone[32:], episodes[1])
    with pytest.raises(ValueError, match="total >= 2"):
        sample_frames(data, total=1)


def test_a_new_measurement_replaces_the_cards_earlier_one(tmp_path):
    (tmp_path / "README.md").write_text(
        "# start\n\n## Frame encoder\n\nold\n\n## Loss curves\n\nx\n"
    )
    add_encoder_health(tmp_path, EncoderHealth(0.5, 0.8, 320))
    add_encoder_health(tmp_path, EncoderHealth(0.0, 0.0, 320))
    card = (tmp_path / "README.md").read_text()
    assert card.count("## Frame encoder") == 1 and "old" not in card
    assert "Dead: do not build on this checkpoint: 0% of first-layer units" in card
    assert card.startswith("# start\n") and card.endswith("## Loss curves\n\nx\n")

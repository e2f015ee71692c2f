"""The fast training step: each lever against its plain counterpart, and whole runs against fp32.

Tolerances: the CPU-only levers (explicit attention, the folded /255, channels-last) change
only the order of floating-point operations, so in fp32 they agree with the plain computation to
1e-5. bf16 keeps 8 bits of mantissa; over 50 steps its losses stay within 5% of the fp32 run's
(measured: under 2%).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from data_helpers import write_synthetic

from smart_agents.model import (
    ControlTransformer,
    ControlTransformerConfig,
    SelfAttention,
    causal_mask,
    dropout,
    inverse_mask,
    prepare_frames,
)
from smart_agents.precision import cpu_supports_bf16
from smart_agents.pretrain import PretrainConfig, pretrain
from smart_agents.train import TrainConfig

SIZE = 36
BF16_LOSS_RTOL = 0.05


def test_explicit_attention_matches_sdpa():
    torch.manual_seed(0)
    cfg = ControlTransformerConfig.preset("tiny", dropout=0.0)
    attn = SelfAttention(cfg).eval()
    x = torch.randn(3, 12, cfg.d_model)
    for mask in (causal_mask(6), inverse_mask(6)):
        q, k, v = attn.qkv(x).split(cfg.d_model, dim=2)
        q, k, v = (t.view(3, 12, cfg.n_head, -1).transpose(1, 2) for t in (q, k, v))
        ref = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        ref = attn.proj(ref.transpose(1, 2).reshape(3, 12, cfg.d_model))
        torch.testing.assert_close(attn(x, mask), ref, rtol=1e-5, atol=1e-6)


def test_dropout_keeps_the_rate_and_the_expectation():
    x = torch.ones(400_000)
    torch.manual_seed(1)
    y = dropout(x, 0.1, training=True)
    dropped = (y == 0).float().mean().item()
    # 4 standard deviations of a binomial proportion at n = 400K
    assert abs(dropped - 0.1) < 4 * math.sqrt(0.1 * 0.9 / x.numel())
    assert y.mean().item() == pytest.approx(1.0, abs=4e-3)
    kept = torch.unique(y[y != 0])
    assert kept.numel() == 1 and kept.item() == pytest.approx(1 / (1 - 3277 / 32768))
    torch.manual_seed(1)
    assert torch.equal(dropout(x, 0.1, training=True), y)  # the global RNG decides the mask
    assert dropout(x, 0.1, training=False) is x and dropout(x, 0.0, training=True) is x
    odd = torch.randn(3, 5, 7)  # a size that is not a multiple of four
    assert dropout(odd, 0.5, training=True).shape == odd.shape


def test_frame_encoder_matches_the_plain_float_pipeline():
    torch.manual_seed(0)
    model = ControlTransformer(ControlTransformerConfig.preset("tiny"))
    tok = model.obs_tokenizer
    frames = torch.randint(0, 256, (2, 3, 3, SIZE, SIZE), dtype=torch.uint8)
    x = frames.reshape(-1, 3, SIZE, SIZE).float() / 255.0
    ref = torch.tanh(tok.proj(tok.convs(x).flatten(1))).reshape(2, 3, -1)
    torch.testing.assert_close(model.encode_observations(frames), ref, rtol=1e-5, atol=1e-6)
    prepared = prepare_frames(frames)
    assert prepared.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(tok(prepared).reshape(2, 3, -1), ref, rtol=1e-5, atol=1e-6)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert prepare_frames(frames).dtype == torch.bfloat16
    # 0..255 survive the cast to bf16 exactly
    assert torch.equal(prepared.bfloat16().float(), prepared)


def _losses(out) -> list[dict[str, float]]:
    with open(out / "log.csv", newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def _run(datasets, out, precision: str) -> list[dict[str, float]]:
    cfg = PretrainConfig(
        datasets=datasets,
        model_preset="tiny",
        context_len=6,
        train=TrainConfig(
            out_dir=str(out),
            epochs=1,
            steps_per_epoch=50,
            batch_size=4,
            num_workers=0,
            precision=precision,
            log_every=1,
            threads=1,
        ),
    )
    pretrain(cfg)
    return _losses(out)


@pytest.mark.skipif(not cpu_supports_bf16(), reason="this CPU has no native bf16")
def test_fast_bf16_step_losses_match_fp32_over_50_steps(tmp_path):
    data = [str(write_synthetic(tmp_path / "d", "walker-walk", [40, 45, 50], size=SIZE))]
    plain = _run(data, tmp_path / "fp32", "fp32")
    fast = _run(data, tmp_path / "bf16", "bf16")
    assert len(plain) == len(fast) == 50
    for term in ("forward", "inverse", "masked_control", "loss"):
        a = torch.tensor([r[term] for r in plain])
        b = torch.tensor([r[term] for r in fast])
        rel = ((a - b).abs() / a.abs().clamp_min(1e-6)).mean().item()
        assert rel < BF16_LOSS_RTOL, f"{term}: mean relative difference {rel:.4f}"
    assert plain[-1]["loss"] < plain[0]["loss"] and fast[-1]["loss"] < fast[0]["loss"]


def test_trainer_rejects_windows_beyond_the_start_step_table(tmp_path):
    data = [str(write_synthetic(tmp_path / "d", "walker-walk", [40, 45], size=SIZE))]
    cfg = PretrainConfig(
        datasets=data,
        model_preset="tiny",
        model_overrides={"max_timestep": 10},
        context_len=6,
        train=TrainConfig(
            out_dir=str(tmp_path / "o"),
            epochs=1,
            steps_per_epoch=2,
            batch_size=2,
            num_workers=0,
            precision="fp32",
        ),
    )
    with pytest.raises(ValueError, match="max_timestep=10"):
        pretrain(cfg)


def test_holdout_splits_episodes_and_pretraining_logs_a_validation_loss(tmp_path):
    from smart_agents.data.sampler import WindowDataset, held_out_episodes
    from smart_agents.evaluate import read_csv_columns

    lengths = [20, 22, 24, 26, 28, 30, 32, 34, 36, 38]
    data = [str(write_synthetic(tmp_path / "d", "walker-walk", lengths, size=SIZE))]
    held = held_out_episodes("walker-walk", len(lengths), 0.2)
    assert held.sum() == 2 and np.array_equal(held, held_out_episodes("walker-walk", 10, 0.2))
    train = WindowDataset(data, context_len=6, holdout=0.2, epoch_size=200)
    val = WindowDataset(data, context_len=6, holdout=0.2, split="validation", epoch_size=200)
    windows = np.array([n - 6 + 1 for n in lengths])
    assert train.num_windows == windows[~held].sum() and val.num_windows == windows[held].sum()
    # Frames encode the episode (channel 1): the two splits never share an episode.
    episodes = lambda ds: {int(ds[i]["obs"][0, 1, 0, 0]) for i in range(200)}  # noqa: E731
    assert episodes(val) == set(np.flatnonzero(held).tolist())
    assert not episodes(train) & episodes(val)

    cfg = PretrainConfig(
        datasets=data,
        model_preset="tiny",
        context_len=6,
        train=TrainConfig(
            out_dir=str(tmp_path / "run"),
            epochs=1,
            steps_per_epoch=12,
            batch_size=4,
            num_workers=0,
            precision="fp32",
            log_every=2,
            holdout=0.2,
            val_every=4,
            val_batches=2,
            threads=1,
        ),
    )
    last = pretrain(cfg)
    val_log = read_csv_columns(tmp_path / "run" / "val.csv")
    assert val_log["step"].tolist() == [4.0, 8.0, 12.0]
    assert {"val_loss", "val_forward", "val_inverse", "val_masked_control"} <= set(val_log)
    assert (last / "loss_curves.png").stat().st_size > 0
    card = (last / "README.md").read_text()
    assert "## Loss curves" in card
    # A pretrained body cannot act: its card shows how to finetune it, not predict().
    assert "smart-agents finetune" in card and "predict(" not in card
    # Validation measures one task throughout: with frozen weights (lr 0) it stays the same
    # while the curriculum's masks grow over the epochs (k = 2, 4, 6 here).
    frozen = dataclasses.replace(
        cfg.train, out_dir=str(tmp_path / "frozen"), lr=0.0, epochs=3, steps_per_epoch=4
    )
    pretrain(dataclasses.replace(cfg, train=frozen))
    frozen_val = read_csv_columns(tmp_path / "frozen" / "val.csv")["val_masked_control"]
    assert len(frozen_val) == 3 and np.allclose(frozen_val, frozen_val[0], rtol=1e-6)


def test_random_shift_moves_whole_windows_within_the_padding():
    from smart_agents.objectives import random_shift

    frames = torch.arange(2 * 3 * 1 * 8 * 8, dtype=torch.uint8).reshape(2, 3, 1, 8, 8)
    g = torch.Generator().manual_seed(0)
    out = random_shift(frames, 2, g)
    assert out.shape == frames.shape and out.dtype == torch.uint8
    assert random_shift(frames, 0) is frames
    for b in range(2):  # one offset per window: every frame of it moved alike
        shifts = set()
        for t in range(3):
            src, dst = frames[b, t, 0].int(), out[b, t, 0].int()
            # the interior of the output is the source translated by some (dy, dx)
            for dy in range(-2, 3):
                for dx in range(-2, 3):
                    if torch.equal(dst[2:6, 2:6], src[2 + dy : 6 + dy, 2 + dx : 6 + dx]):
                        shifts.add((dy, dx))
        assert len(shifts) == 1


def test_random_shift_is_replicate_padding_and_cropping():
    """The gather is the textbook augmentation: pad each window by replicating its edges, then
    crop at the window's offset, drawn as before (so a seed's shifts do not change)."""
    import torch.nn.functional as F

    from smart_agents.objectives import random_shift

    B, L, C, H, W, pad = 5, 4, 3, 11, 9, 3
    g = torch.Generator().manual_seed(1)
    frames = torch.randint(0, 256, (B, L, C, H, W), dtype=torch.uint8, generator=g)
    out = random_shift(frames, pad, torch.Generator().manual_seed(7))
    offsets = torch.randint(0, 2 * pad + 1, (B, 2), generator=torch.Generator().manual_seed(7))
    padded = F.pad(frames.reshape(B, L * C, H, W).float(), (pad,) * 4, mode="replicate")
    for i, (y, x) in enumerate(offsets.tolist()):
        expected = padded[i, :, y : y + H, x : x + W].to(torch.uint8).reshape(L, C, H, W)
        assert torch.equal(out[i], expected)
    assert out.shape == frames.shape and out.dtype == torch.uint8


def test_shifted_frames_reach_the_encoder_channels_last_without_a_copy():
    """The shift hands the frames over in the convolutions' layout: the encoder's input is a
    view of them, equal to converting a plain (B, L, C, H, W) copy."""
    from smart_agents.model import prepare_frames
    from smart_agents.objectives import random_shift

    frames = torch.randint(0, 256, (3, 4, 3, 10, 10), dtype=torch.uint8)
    out = random_shift(frames, 2, torch.Generator().manual_seed(0))
    flat = out.reshape(-1, 3, 10, 10)
    assert flat.data_ptr() == out.data_ptr()
    assert flat.is_contiguous(memory_format=torch.channels_last)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        prepared, plain = prepare_frames(out), prepare_frames(out.contiguous())
    assert prepared.dtype == torch.bfloat16 and torch.equal(prepared, plain)
    assert prepared.stride() == plain.stride()


def test_body_lr_scale_and_early_stopping_with_best_weights(tmp_path):
    from smart_agents.evaluate import read_csv_columns
    from smart_agents.finetune import FinetuneConfig, finetune
    from smart_agents.train import param_groups

    model = ControlTransformer(ControlTransformerConfig.preset("tiny", policy_head="bc"))
    groups = param_groups(model, 0.1, lambda n: 1.0 if n.startswith("bc_head.") else 0.25)
    assert [g["lr_scale"] for g in groups] == [1.0, 1.0, 0.25, 0.25]
    heads = {id(p) for g in groups[:2] for p in g["params"]}
    assert heads == {id(p) for p in model.bc_head.parameters()}

    data = [
        str(write_synthetic(tmp_path / "d", "walker-walk", [20, 22, 24, 26, 28, 30], size=SIZE))
    ]
    train = TrainConfig(
        out_dir=str(tmp_path / "ft"),
        epochs=1,
        steps_per_epoch=40,
        batch_size=4,
        num_workers=0,
        precision="fp32",
        lr=3e-2,
        threads=1,
        holdout=0.3,
        val_every=2,
        val_batches=1,
        restore_best_val=True,
        early_stop_patience=2,
        log_every=2,
    )
    cfg = FinetuneConfig(
        task="walker-walk",
        dataset=data[0],
        model_preset="tiny",
        eval_episodes=0,
        train=train,
        augment_shift=2,
    )
    result = finetune(cfg)
    val = read_csv_columns(tmp_path / "ft" / "val.csv")
    best_step = int(val["step"][np.argmin(val["val_loss"])])
    config = json.loads((result.last / "config.json").read_text())
    training = config["training"]
    assert training["weights_from_step"] == best_step == training["best_val_step"]
    assert config["objectives"]["shift"] == training["augment_shift"] == 2  # what it trained with
    if training["stopped_early"]:  # two validations without a new lowest, then stop
        assert len(val["step"]) - 1 - int(np.argmin(val["val_loss"])) == 2
        assert training["steps"] < 40


def test_a_finished_run_resumed_keeps_the_weights_asked_for_without_training(tmp_path):
    """The kept weights (lowest validation loss or last step) are chosen at the end, so a grid
    cell can change that choice by resuming its finished run: nothing trains again."""
    from safetensors.torch import load_file

    from smart_agents.finetune import FinetuneConfig, finetune

    data = str(write_synthetic(tmp_path / "d", "walker-walk", [20, 22, 24, 26, 28], size=SIZE))
    train = TrainConfig(
        out_dir=str(tmp_path / "ft"),
        epochs=1,
        steps_per_epoch=12,
        batch_size=4,
        num_workers=0,
        precision="fp32",
        lr=0.3,  # too high: here the validation loss is lowest at step 10, not at the end
        threads=1,
        holdout=0.3,
        val_every=2,
        val_batches=1,
        log_every=2,
    )
    cfg = FinetuneConfig(
        task="walker-walk", dataset=data, model_preset="tiny", eval_episodes=0, train=train
    )

    def kept(restore: bool) -> tuple[dict, dict]:
        run = dataclasses.replace(cfg, train=dataclasses.replace(train, restore_best_val=restore))
        last = finetune(run, resume=True).last
        training = json.loads((last / "config.json").read_text())["training"]
        return training, load_file(str(last / "model.safetensors"))

    resume = tmp_path / "ft" / "resume"
    at_end, end_weights = kept(False)
    assert at_end["weights_from_step"] == at_end["steps"] == 12
    final = {k[len("model.") :]: v for k, v in load_file(str(resume / "state.safetensors")).items()}
    assert all(torch.equal(end_weights[k], final[k]) for k in end_weights)
    logged = (tmp_path / "ft" / "log.csv").read_text()
    best, best_weights = kept(True)
    assert (tmp_path / "ft" / "log.csv").read_text() == logged  # resumed finished: no step ran
    assert best["weights_from_step"] == best["best_val_step"] == at_end["best_val_step"]
    lowest = load_file(str(resume / "best_val.safetensors"))
    assert all(torch.equal(best_weights[k], lowest[k]) for k in best_weights)
    if best["best_val_step"] < 12:  # the two choices are two sets of weights
        assert any(not torch.equal(end_weights[k], best_weights[k]) for k in end_weights)
    again, again_weights = kept(False)
    assert again["weights_from_step"] == 12
    assert all(torch.equal(end_weights[k], again_weights[k]) for k in end_weights)

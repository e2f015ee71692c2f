"""Downstream finetuning (BC / RTG), action-space re-initialisation, and the main job's path."""

from __future__ import annotations

import csv
import importlib.util
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from data_helpers import write_synthetic

from smart_agents.catalog import PAPER_PRETRAIN_TASKS
from smart_agents.checkpoint import CheckpointMeta, load_checkpoint, save_checkpoint
from smart_agents.data.action_space import ActionSpaceLayout
from smart_agents.data.store import DatasetError
from smart_agents.finetune import FinetuneConfig, finetune
from smart_agents.model import ControlTransformer, ControlTransformerConfig
from smart_agents.policy import SMARTPolicy
from smart_agents.train import TrainConfig

SIZE = 36
REPO = Path(__file__).resolve().parent.parent


def _pretrained(path: Path, tasks=PAPER_PRETRAIN_TASKS, size=SIZE) -> Path:
    layout = ActionSpaceLayout.from_tasks(tasks)
    cfg = ControlTransformerConfig.preset("tiny", image_size=size, action_dim=layout.dim)
    torch.manual_seed(123)  # not the finetuning seed, so Scratch's fresh weights differ
    model = ControlTransformer(cfg)
    meta = CheckpointMeta(
        cfg, layout, list(tasks), {"image_size": size, "camera_id": 0, "preset": "fast"}
    )
    return save_checkpoint(path, model, meta)


def _train(out: Path, steps=12, **kw) -> TrainConfig:
    return TrainConfig(
        out_dir=str(out),
        epochs=2,
        steps_per_epoch=steps // 2,
        batch_size=8,
        num_workers=0,
        precision="fp32",
        log_every=1,
        **kw,
    )


def _losses(out: Path) -> list[float]:
    with open(out / "log.csv", newline="") as f:
        return [float(r["policy"]) for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return _pretrained(tmp_path_factory.mktemp("ckpt") / "pretrained")


def _expert_like(path: Path, lengths=(50, 50)) -> Path:
    """Synthetic demonstrations whose action is a function of the current frame, in [-1, 1]."""
    from data_helpers import identity, render_settings, synthetic_episode

    from smart_agents.data.store import DatasetWriter

    with DatasetWriter(path, identity("cartpole-balance"), render=render_settings(SIZE)) as w:
        for e, n in enumerate(lengths):
            ep = synthetic_episode("cartpole-balance", e, n, SIZE)
            ep["actions"] = (ep["frames"][:, 0, 0, :1].astype(np.float32) / 127.5 - 1.0) * 0.8
            w.add_episode(**ep)
        w.mark_complete()
    return path


def test_bc_loss_falls_on_a_tiny_expert_set(checkpoint, tmp_path):
    data = _expert_like(tmp_path / "d")
    cfg = FinetuneConfig(
        task="cartpole-balance",
        dataset=str(data),
        checkpoint=str(checkpoint),
        eval_episodes=0,
        train=_train(tmp_path / "run", steps=80, lr=1e-3),
    )
    result = finetune(cfg)
    losses = _losses(tmp_path / "run")
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5])
    model, meta = load_checkpoint(result.last)
    # cartpole is a pretraining domain: the 17-dim layout and its action tokenizer are kept
    assert meta.model.action_dim == 17 and meta.model.policy_head == "bc"
    assert meta.training["init"] == "pretrained" and meta.tasks == ["cartpole-balance"]


def test_seen_domain_starts_from_the_pretrained_weights(checkpoint, tmp_path):
    from smart_agents.finetune import build_model

    data = write_synthetic(tmp_path / "d", "cartpole-balance", [40], size=SIZE)
    render = {"image_size": SIZE, "camera_id": 0, "preset": "fast"}
    pre, _ = load_checkpoint(checkpoint)
    cfg = FinetuneConfig(
        task="cartpole-balance",
        dataset=str(data),
        checkpoint=str(checkpoint),
        train=_train(tmp_path),
    )
    model, layout, init, _ = build_model(cfg, render, 250)
    assert init == "pretrained" and layout.dim == 17
    for name, tensor in pre.state_dict().items():
        assert torch.equal(model.state_dict()[name], tensor), name
    scratch, _, init, _ = build_model(
        FinetuneConfig(**{**cfg.__dict__, "scratch": True}), render, 250
    )
    assert init == "scratch" and scratch.config == model.config
    assert not torch.equal(
        scratch.obs_tokenizer.state_dict()[next(iter(pre.obs_tokenizer.state_dict()))],
        next(iter(pre.obs_tokenizer.state_dict().values())),
    )


def test_unseen_domain_reinitialises_the_action_space_from_a_17_dim_checkpoint(
    checkpoint, tmp_path
):
    data = write_synthetic(tmp_path / "d", "finger-spin", [40, 40], size=SIZE)
    cfg = FinetuneConfig(
        task="finger-spin",
        dataset=str(data),
        checkpoint=str(checkpoint),
        eval_episodes=0,
        train=_train(tmp_path / "run", steps=4),
    )
    result = finetune(cfg)
    model, meta = load_checkpoint(result.last)
    pre, _ = load_checkpoint(checkpoint)
    assert meta.model.action_dim == 2 and meta.action_layout.dim == 2
    assert model.action_tokenizer.proj.in_features == 2
    # Before training: the representation is the pretrained one; only the action parts are new.
    from smart_agents.finetune import build_model

    start, _, _, _ = build_model(cfg, {"image_size": SIZE, "camera_id": 0, "preset": "fast"}, 250)
    for key, tensor in pre.state_dict().items():
        if key in (
            "action_tokenizer.proj.weight",
            "inverse_head.weight",
            "inverse_head.bias",
            "masked_control_head.weight",
            "masked_control_head.bias",
        ):
            assert start.state_dict()[key].shape != tensor.shape, key
        elif key.startswith("action_tokenizer"):
            continue  # its bias has the model width, re-drawn
        else:
            assert torch.equal(start.state_dict()[key], tensor), key
    assert model.bc_head.out_features == 2 and model.inverse_head.out_features == 2
    assert pre.inverse_head.out_features == 17
    policy = SMARTPolicy(model, meta, precision="fp32")
    action, _ = policy.predict(np.zeros((SIZE, SIZE, 3), np.uint8))
    assert action.shape == (2,)


def test_freeze_encoder_trains_the_head_only(checkpoint, tmp_path):
    data = write_synthetic(tmp_path / "d", "cartpole-balance", [40], size=SIZE)
    cfg = FinetuneConfig(
        task="cartpole-balance",
        dataset=str(data),
        checkpoint=str(checkpoint),
        freeze_encoder=True,
        eval_episodes=0,
        train=_train(tmp_path / "run", steps=4),
    )
    model, _ = load_checkpoint(finetune(cfg).last)
    pre, _ = load_checkpoint(checkpoint)
    for name, tensor in pre.state_dict().items():
        assert torch.equal(model.state_dict()[name], tensor), name


def test_rtg_policy_actions_change_with_the_target_return(checkpoint, tmp_path):
    data = write_synthetic(tmp_path / "d", "cartpole-balance", [50, 50], size=SIZE)
    cfg = FinetuneConfig(
        task="cartpole-balance",
        dataset=str(data),
        checkpoint=str(checkpoint),
        method="rtg",
        eval_episodes=0,
        train=_train(tmp_path / "run", steps=6),
    )
    model, meta = load_checkpoint(finetune(cfg).last)
    assert meta.model.policy_head == "rtg"
    obs = np.random.default_rng(0).integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8)
    actions = []
    for target in (0.0, 1000.0):
        policy = SMARTPolicy(model, meta, precision="fp32", target_return=target)
        actions.append(policy.predict(obs)[0])
    assert not np.allclose(actions[0], actions[1])


def test_bad_inputs_are_clear_errors(checkpoint, tmp_path):
    other = write_synthetic(tmp_path / "walker", "walker-walk", [40], size=SIZE)
    with pytest.raises(DatasetError, match="walker-walk"):
        finetune(
            FinetuneConfig(
                task="cartpole-balance",
                dataset=str(other),
                checkpoint=str(checkpoint),
                eval_episodes=0,
                train=_train(tmp_path / "a"),
            )
        )
    big = write_synthetic(tmp_path / "big", "cartpole-balance", [40], size=48)
    with pytest.raises(DatasetError, match="render"):
        finetune(
            FinetuneConfig(
                task="cartpole-balance",
                dataset=str(big),
                checkpoint=str(checkpoint),
                eval_episodes=0,
                train=_train(tmp_path / "b"),
            )
        )
    with pytest.raises(ValueError, match="method"):
        FinetuneConfig(task="cartpole-balance", dataset="x", method="ppo")


def test_rtg_refuses_data_without_rewards(checkpoint, tmp_path):
    from data_helpers import identity, synthetic_episode

    from smart_agents.data.store import DatasetWriter

    path = tmp_path / "zero"
    with DatasetWriter(
        path,
        identity("cartpole-balance"),
        render={"image_size": SIZE, "camera_id": 0, "preset": "fast"},
    ) as w:
        ep = synthetic_episode("cartpole-balance", 0, 40, SIZE)
        ep["rewards"] = np.zeros(40, np.float32)
        w.add_episode(**ep)
        w.mark_complete()
    with pytest.raises(DatasetError, match="rewards"):
        finetune(
            FinetuneConfig(
                task="cartpole-balance",
                dataset=str(path),
                checkpoint=str(checkpoint),
                method="rtg",
                eval_episodes=0,
                train=_train(tmp_path / "r"),
            )
        )


def test_main_job_runs_end_to_end_on_a_tiny_config(tmp_path, capsys):
    """examples/finetune_bc.py with a tiny checkpoint: real expert, real envs, both methods."""
    ckpt = _pretrained(tmp_path / "tiny-exploratory")
    spec = importlib.util.spec_from_file_location(
        "finetune_bc", REPO / "examples" / "finetune_bc.py"
    )
    job = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(job)
    argv = ["--task", "cartpole-balance", "--checkpoint", str(ckpt), "--demos", "1"]
    argv += ["--steps", "2", "--batch-size", "4"]
    argv += ["--episodes", "2", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "job")]
    results = job.main(argv + ["--results", str(tmp_path / "none")])
    assert set(results["results"]) == {"bc-smart-exploratory", "bc-scratch"}
    for r in results["results"].values():
        assert r["n_episodes"] == 2 and len(r["returns"]) == 2
    assert "relative improvement" in results["table"]
    # It says which precision trains, and warns where the CPU has no native bf16.
    from smart_agents.precision import resolve_precision

    precision = resolve_precision("auto", torch.device("cpu"))
    printed = capsys.readouterr().out
    assert f"training on cpu in {precision}" in printed
    assert ("no native bf16" in printed) == (precision == "fp32")
    # They are the grid's cells: each left its results.json where the grid would.
    cell = tmp_path / "job" / "results" / "cartpole-balance" / "bc-scratch" / "seed0"
    assert json.loads((cell / "results.json").read_text())["recipe"]["steps"] == 2


def test_an_expert_missing_from_the_zoo_is_a_clear_error(tmp_path):
    from smart_agents.data import CollectConfig, collect

    with pytest.raises(FileNotFoundError, match="cartpole-balance"):  # lists the experts it has
        # swimmer-swimmer6 is one of the challenging extras, for which the zoo trains no expert
        collect(CollectConfig(task="swimmer-swimmer6", kind="expert", steps=250), tmp_path / "d")
    assert not (tmp_path / "d").exists()


def test_freeze_encoder_on_a_new_action_space_trains_the_fresh_action_tokenizer(
    checkpoint, tmp_path
):
    from smart_agents.finetune import build_model

    data = write_synthetic(tmp_path / "d", "finger-spin", [40], size=SIZE)
    cfg = FinetuneConfig(
        task="finger-spin",
        dataset=str(data),
        checkpoint=str(checkpoint),
        freeze_encoder=True,
        eval_episodes=0,
        train=_train(tmp_path / "run", steps=4, lr=1e-2),
    )
    render = {"image_size": SIZE, "camera_id": 0, "preset": "fast"}
    start, _, _, _ = build_model(cfg, render, 250)  # the same seed draws the same fresh weights
    tuned, _ = load_checkpoint(finetune(cfg).last)
    pre, _ = load_checkpoint(checkpoint)
    before, after = start.state_dict(), tuned.state_dict()
    for name in ("action_tokenizer.proj.weight", "bc_head.weight"):
        assert not torch.equal(after[name], before[name]), name  # re-initialised, then trained
    for name in ("obs_tokenizer.proj.weight", "blocks.0.attn.qkv.weight", "pos_emb.weight"):
        assert torch.equal(after[name], pre.state_dict()[name]), name  # frozen


def test_rtg_finetuning_keeps_the_rtg_head_a_reward_based_checkpoint_pretrained(tmp_path):
    from smart_agents.finetune import build_model

    layout = ActionSpaceLayout.from_tasks(["cartpole-swingup"])
    cfg = ControlTransformerConfig.preset(
        "tiny", image_size=SIZE, action_dim=layout.dim, policy_head="rtg", reward_head=True
    )
    torch.manual_seed(7)
    pre = ControlTransformer(cfg)
    render = {"image_size": SIZE, "camera_id": 0, "preset": "fast"}
    folder = save_checkpoint(
        tmp_path / "reward-based", pre, CheckpointMeta(cfg, layout, ["cartpole-swingup"], render)
    )
    kept = ("rtg_head.weight", "rtg_head.bias", "rtg_embedding.0.weight", "reward_head.weight")

    def start(task, method, **knobs):
        data = tmp_path / f"{task}-{method}"
        if not data.is_dir():
            write_synthetic(data, task, [40], size=SIZE)
        ft = FinetuneConfig(
            task=task,
            dataset=str(data),
            checkpoint=str(folder),
            method=method,
            train=_train(data),
            **knobs,
        )
        return build_model(ft, render, 250)[0].state_dict()

    rtg = start("cartpole-balance", "rtg")  # the same action layout
    for name in kept:
        assert torch.equal(rtg[name], pre.state_dict()[name]), name
    bc = start("cartpole-balance", "bc")  # another head starts fresh
    assert "rtg_head.weight" not in bc and "bc_head.weight" in bc
    with pytest.raises(ValueError, match="RTG head of 1 layer"):  # a kept head keeps its shape
        start("cartpole-balance", "rtg", rtg_layers=2)
    unseen = start("finger-spin", "rtg")  # a new action space: fresh policy head and embedding
    assert unseen["rtg_head.weight"].shape[0] == 2
    deeper = start("finger-spin", "rtg", rtg_layers=2)  # a new head can be deeper
    assert deeper["rtg_head.2.weight"].shape[0] == 2 and "rtg_head.weight" not in deeper
    assert not torch.equal(
        unseen["rtg_embedding.0.weight"], pre.state_dict()["rtg_embedding.0.weight"]
    )


def test_rtg_returns_are_scaled_by_the_tasks_expert_score():
    from smart_agents.catalog import get_task
    from smart_agents.finetune import build_model, rtg_scale_for

    assert rtg_scale_for(get_task("hopper-hop")) == 200.0  # its returns never reach 1000
    assert rtg_scale_for(get_task("cartpole-balance")) == 1000.0
    no_score = get_task("swimmer-swimmer6")
    assert no_score.expert_score is None
    assert rtg_scale_for(no_score, max_return=321.0) == 321.0
    cfg = FinetuneConfig(task="hopper-hop", dataset="unused", method="rtg", model_preset="tiny")
    model, _, _, _ = build_model(cfg, {"image_size": 36, "camera_id": 0, "preset": "fast"}, 250)
    assert model.config.rtg_scale == 200.0


def test_finetuning_from_a_dead_frame_encoder_warns(checkpoint, tmp_path):
    from smart_agents.encoder_health import EncoderCollapseWarning

    model, meta = load_checkpoint(checkpoint)
    with torch.no_grad():  # no first-layer unit positive on any frame: every frame one token
        model.obs_tokenizer.convs[0].weight.zero_()
        model.obs_tokenizer.convs[0].bias.fill_(-0.1)
    dead = save_checkpoint(tmp_path / "dead", model, meta)
    data = write_synthetic(tmp_path / "d", "cartpole-balance", [40], size=SIZE)
    cfg = FinetuneConfig(
        task="cartpole-balance",
        dataset=str(data),
        checkpoint=str(dead),
        eval_episodes=0,
        train=_train(tmp_path / "run", steps=2),
    )
    with pytest.warns(EncoderCollapseWarning, match="the frame encoder is dead"):
        finetune(cfg)
    with warnings.catch_warnings():  # the live start it came from passes
        warnings.simplefilter("error", EncoderCollapseWarning)
        finetune(
            FinetuneConfig(
                **{
                    **cfg.__dict__,
                    "checkpoint": str(checkpoint),
                    "train": _train(tmp_path / "run2", steps=2),
                }
            )
        )

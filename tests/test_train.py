"""The trainer: optimizer groups, schedule, EMA, checkpoints, exact resume, torchrun, and the
errors that keep a run from going wrong. Every run here is pinned to the CPU (its exact numbers);
tests/test_cuda.py covers CUDA."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from data_helpers import write_synthetic

from smart_agents.checkpoint import load_checkpoint
from smart_agents.model import ControlTransformer, ControlTransformerConfig, causal_mask
from smart_agents.objectives import ObjectiveConfig, PretrainObjective
from smart_agents.pretrain import PretrainConfig, pretrain
from smart_agents.train import TrainConfig, make_schedule, param_groups

SIZE = 36  # the smallest frame the observation tokenizer accepts


@pytest.fixture(scope="module")
def datasets(tmp_path_factory) -> list[str]:
    root = tmp_path_factory.mktemp("data")
    a = write_synthetic(root / "cartpole", "cartpole-swingup", [40, 35, 50], size=SIZE)
    b = write_synthetic(root / "walker", "walker-walk", [45, 40], size=SIZE, seed=1)
    return [str(a), str(b)]


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "smart_agents.cli", "pretrain", *args]


def _common(datasets, out, steps=30, extra=()):
    return [
        *datasets,
        "--preset",
        "tiny",
        "--out",
        str(out),
        "--epochs",
        "2",
        "--steps-per-epoch",
        str(steps // 2),
        "--batch-size",
        "4",
        "--context-len",
        "6",
        "--num-workers",
        "0",
        "--precision",
        "fp32",
        "--log-every",
        "1",
        "--checkpoint-every",
        "3",
        "--threads",
        "1",
        "--device",
        "cpu",  # bit-exact comparisons: the CPU's numbers, on a GPU machine too
        *extra,
    ]


def _tiny_train(out: Path, epochs: int = 2, steps_per_epoch: int = 3) -> TrainConfig:
    return TrainConfig(
        out_dir=str(out),
        epochs=epochs,
        steps_per_epoch=steps_per_epoch,
        batch_size=4,
        num_workers=0,
        precision="fp32",
        device="cpu",
        log_every=1,
    )


def _losses(out: Path) -> list[dict[str, str]]:
    with open(out / "log.csv", newline="") as f:
        return list(csv.DictReader(f))


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONUNBUFFERED": "1"}


@pytest.fixture(scope="module")
def reference_run(datasets, tmp_path_factory):
    out = tmp_path_factory.mktemp("reference")
    subprocess.run(_cli(*_common(datasets, out)), check=True, env=_env(), capture_output=True)
    return out


def test_param_groups_decay_only_linear_and_conv_weights():
    model = ControlTransformer(ControlTransformerConfig.preset("tiny", mask_token="learned"))
    decay, no_decay = param_groups(model, 0.1)
    names = {id(p): n for n, p in model.named_parameters()}
    decayed = {names[id(p)] for p in decay["params"]}
    assert decay["weight_decay"] == 0.1 and no_decay["weight_decay"] == 0.0
    conv = [n for n, m in model.named_modules() if isinstance(m, torch.nn.Conv2d)]
    linear = [n for n, m in model.named_modules() if isinstance(m, torch.nn.Linear)]
    assert decayed == {f"{n}.weight" for n in conv + linear}
    for n in decayed:
        assert n.endswith("weight")
        assert "ln" not in n and "emb" not in n and "mask_token" not in n
    assert len(decay["params"]) + len(no_decay["params"]) == len(list(model.parameters()))


def test_schedule_warms_up_then_decays_by_cosine():
    p = torch.nn.Parameter(torch.zeros(1))
    cfg = TrainConfig(lr=1e-3, warmup_frac=0.1, warmup_start_factor=0.01, min_lr_frac=0.1)
    opt = torch.optim.AdamW([p], lr=cfg.lr)
    sched = make_schedule(opt, cfg, total_steps=100)
    lrs = []
    for _ in range(100):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(1e-5)
    assert all(a < b for a, b in zip(lrs[:10], lrs[1:11]))  # rising during warmup
    assert max(lrs) == pytest.approx(1e-3)
    assert all(a >= b for a, b in zip(lrs[10:], lrs[11:]))  # then never rising
    assert lrs[-1] == pytest.approx(1e-4, rel=0.05)


def test_pretrain_writes_a_loadable_checkpoint_and_moves_the_momentum_encoder(datasets, tmp_path):
    cfg = PretrainConfig(
        datasets=datasets, model_preset="tiny", context_len=6, train=_tiny_train(tmp_path)
    )
    last = pretrain(cfg)
    model, meta = load_checkpoint(last)
    assert meta.tasks == ["cartpole-swingup", "walker-walk"]
    assert meta.model.action_dim == 1 + 6 and meta.action_layout.dim == 7
    assert meta.render["image_size"] == SIZE
    assert meta.training["steps"] == 6
    card = (last / "README.md").read_text()  # the frame encoder's health, measured on its data
    assert "## Frame encoder" in card and "Alive: " in card and "of first-layer units" in card
    rows = _losses(tmp_path)
    assert [int(float(r["step"])) for r in rows] == list(range(1, 7))
    assert {"forward", "inverse", "masked_control", "loss", "k", "k_obs", "lr"} <= set(rows[0])
    # curriculum over 2 epochs of L=6: k = 3 then 6, k' = 1 then 3
    assert [(float(r["k"]), float(r["k_obs"])) for r in rows] == [(3, 1)] * 3 + [(6, 3)] * 3
    from safetensors.torch import load_file

    state = load_file(str(tmp_path / "resume" / "state.safetensors"))
    target = {
        k[len("target.module.") :]: v for k, v in state.items() if k.startswith("target.module.")
    }
    online = model.obs_tokenizer.state_dict()
    assert target.keys() == online.keys()
    fresh = ControlTransformer(meta.model).obs_tokenizer.state_dict()
    w = next(k for k in online if k.endswith("weight"))
    assert not torch.equal(target[w], online[w])  # EMA lags the online encoder ...
    assert not torch.equal(target[w], fresh[w])  # ... but did move from its initial copy


def _wait_for_checkpoint(proc, out: Path, min_step: int, timeout: float = 120) -> None:
    deadline = time.time() + timeout
    state = out / "resume" / "state.json"
    while time.time() < deadline:
        if state.is_file():
            try:
                if json.loads(state.read_text())["step"] >= min_step:
                    return
            except (json.JSONDecodeError, KeyError):
                pass
        if proc.poll() is not None:
            pytest.fail(f"training ended before step {min_step}: {proc.stderr.read()}")
        time.sleep(0.05)
    pytest.fail("no checkpoint in time")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_killed_run_resumes_to_the_uninterrupted_losses(datasets, reference_run, tmp_path, sig):
    proc = subprocess.Popen(
        _cli(*_common(datasets, tmp_path)),
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    _wait_for_checkpoint(proc, tmp_path, min_step=6)
    proc.send_signal(sig)
    proc.wait(timeout=60)
    if sig == signal.SIGTERM:
        assert proc.returncode == 130  # saved, then said so
        assert "--resume" in proc.stdout.read()
    stopped = json.loads((tmp_path / "resume" / "state.json").read_text())
    assert stopped["step"] < 30 and stopped["wall_time_s"] > 0
    subprocess.run(
        _cli(*_common(datasets, tmp_path, extra=("--resume",))),
        check=True,
        env=_env(),
        capture_output=True,
    )
    got, want = _losses(tmp_path), _losses(reference_run)
    assert [r["step"] for r in got] == [r["step"] for r in want]
    for g, w in zip(got, want):
        for key in ("forward", "inverse", "masked_control", "loss", "lr"):
            assert g[key] == w[key], (g["step"], key)
    a, meta = load_checkpoint(tmp_path / "last")
    b, _ = load_checkpoint(reference_run / "last")
    for (name, x), y in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(x, y), name
    # The wall time counts both processes' training, not only the resumed one's.
    assert meta.training["wall_time_s"] > stopped["wall_time_s"]


def test_two_torchrun_processes_match_one_with_the_doubled_batch(tmp_path):
    # Two tasks of one domain: every sample has the same valid action dims, so the mean of the
    # two ranks' mean losses is exactly the mean over the whole batch. Masks and dropout draw
    # per-rank random numbers, so they are off here.
    datasets = [
        str(write_synthetic(tmp_path / "swingup", "cartpole-swingup", [40, 35], size=SIZE)),
        str(write_synthetic(tmp_path / "balance", "cartpole-balance", [45, 30], size=SIZE, seed=2)),
    ]
    extra = ("--no-masked-control", "--model", "dropout=0.0", "--batch-size", "8")
    one = tmp_path / "one"
    two = tmp_path / "two"
    args = _common(datasets, one, steps=4, extra=extra)
    subprocess.run(_cli(*args), check=True, env=_env(), capture_output=True)
    torchrun = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node=2",
        "-m",
        "smart_agents.cli",
        "pretrain",
        *_common(datasets, two, steps=4, extra=extra),
    ]
    run = subprocess.run(torchrun, env=_env(), capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-3000:]
    rows_one, rows_two = _losses(one), _losses(two)
    assert len(rows_one) == len(rows_two) == 4
    for r1, r2 in zip(rows_one, rows_two):
        for key in ("forward", "inverse", "loss", "grad_norm"):
            assert float(r1[key]) == pytest.approx(float(r2[key]), rel=1e-4, abs=1e-6), (
                r1["step"],
                key,
            )
    meta = json.loads((two / "last" / "config.json").read_text())
    assert meta["training"]["world_size"] == 2


def test_objective_without_momentum_encoder_needs_none():
    objective = PretrainObjective(ObjectiveConfig(forward=False), total_epochs=1, context_len=6)
    assert objective.log_values(0.0) == {"k": 6.0, "k_obs": 3.0}


def test_every_train_config_field_is_a_flag():
    import argparse
    import dataclasses

    from smart_agents.train import add_train_arguments, train_config_from_args

    parser = argparse.ArgumentParser()
    add_train_arguments(parser, TrainConfig(epochs=20))
    defaults = train_config_from_args(parser.parse_args(["--out", "o"]))
    assert defaults == TrainConfig(out_dir="o", epochs=20)
    changed = {
        "out_dir": "runs/x",
        "epochs": 3,
        "steps_per_epoch": 7,
        "batch_size": 8,
        "lr": 1e-3,
        "beta1": 0.8,
        "beta2": 0.9,
        "weight_decay": 0.0,
        "warmup_frac": 0.2,
        "warmup_start_factor": 0.5,
        "min_lr_frac": 0.3,
        "grad_clip": 2.0,
        "precision": "fp32",
        "seed": 4,
        "num_workers": 0,
        "device": "cpu",
        "threads": 1,
        "log_every": 2,
        "checkpoint_every": 9,
        "momentum_tau": 0.01,
        "reuse_memory": False,
        "holdout": 0.1,
        "val_every": 5,
        "val_batches": 2,
        "restore_best_val": True,
        "early_stop_patience": 3,
        "snapshot_steps": [2, 4],
    }
    assert set(changed) == {f.name for f in dataclasses.fields(TrainConfig)}
    argv = []
    for k, value in changed.items():
        flag = "--out" if k == "out_dir" else "--" + k.replace("_", "-")
        if isinstance(value, bool):  # booleans are --name / --no-name switches
            argv.append(flag if value else "--no-" + flag[2:])
        elif isinstance(value, list):
            argv += [flag, *map(str, value)]
        else:
            argv += [flag, str(value)]
    assert train_config_from_args(parser.parse_args(argv)) == TrainConfig(**changed)
    with pytest.raises(SystemExit):
        parser.parse_args(["--out", "o", "--precision", "fp16"])


def test_the_momentum_tau_has_one_source():
    from smart_agents.objectives import MOMENTUM_TAU

    assert TrainConfig().momentum_tau == MOMENTUM_TAU


class _FrameMSE:
    """A made-up pretraining objective: predict each frame's embedding from its own token."""

    uses_momentum_encoder = False

    def __init__(self, options, train, model_config):
        self.context_len = model_config.context_len

    def __call__(self, model, batch, progress, target_encoder=None, generator=None):
        obs_emb = model.encode_observations(batch["obs"])
        assert obs_emb.shape[1] == self.context_len  # windows are cut to the model's length
        act_emb = model.encode_actions(batch["actions"])
        tokens = model.embed_tokens(obs_emb, act_emb, batch["timestep"])
        hidden = model.transformer(tokens, causal_mask(self.context_len, tokens.device))
        loss = (hidden[:, 0::2] - obs_emb.detach()).square().mean()
        return {"frame": loss, "loss": loss}

    def log_values(self, progress):
        return {}

    def to_dict(self):
        return {"kind": "frame-mse"}


def test_a_registered_method_pretrains_through_the_one_recipe(datasets, tmp_path):
    from smart_agents.pretrain import get_method, register_method

    register_method("frame_mse", _FrameMSE, title="Frame MSE")
    assert get_method("frame_mse").objective is _FrameMSE
    with pytest.raises(ValueError, match="unknown pretraining method 'nope'.*frame_mse"):
        get_method("nope")
    cfg = PretrainConfig(
        datasets=datasets,
        method="frame_mse",
        model_preset="tiny",
        model_overrides={"context_len": 5},  # the model's length wins over context_len
        context_len=30,
        train=_tiny_train(tmp_path, epochs=1, steps_per_epoch=2),
    )
    model, meta = load_checkpoint(pretrain(cfg))
    assert model.config.context_len == 5 and meta.training["kind"] == "frame_mse-pretrain"
    assert [r["frame"] != "" for r in _losses(tmp_path)] == [True, True]
    assert (tmp_path / "last" / "README.md").read_text().count("# Frame MSE") == 1


def test_resume_with_another_model_names_the_changed_field(datasets, tmp_path):
    def run(n_layer: int) -> None:
        cfg = PretrainConfig(
            datasets=datasets,
            model_preset="tiny",
            model_overrides={"n_layer": n_layer},
            context_len=6,
            train=_tiny_train(tmp_path),
        )
        pretrain(cfg, resume=True)

    run(n_layer=2)
    with pytest.raises(ValueError, match=r"n_layer: saved 2, now 1"):
        run(n_layer=1)


# -- training that refuses to go wrong -----------------------------------------------------


@pytest.mark.parametrize(
    "field, value, flag",
    [
        ("lr", float("inf"), "--lr"),
        ("lr", -1e-3, "--lr"),
        ("lr", float("nan"), "--lr"),
        ("steps_per_epoch", 0, "--steps-per-epoch"),
        ("epochs", 0, "--epochs"),
        ("batch_size", 0, "--batch-size"),
        ("num_workers", -1, "--num-workers"),
        ("beta2", 1.0, "--beta2"),
    ],
)
def test_a_bad_value_is_refused_naming_its_flag(field, value, flag):
    with pytest.raises(ValueError, match=f"{field} \\({flag}\\)"):
        TrainConfig(**{field: value})


def test_steps_per_epoch_zero_from_the_command_line_is_an_error_not_the_default():
    import argparse

    from smart_agents.train import add_train_arguments, train_config_from_args

    parser = argparse.ArgumentParser()
    add_train_arguments(parser)
    with pytest.raises(ValueError, match=r"--steps-per-epoch.*got 0"):
        train_config_from_args(parser.parse_args(["--out", "o", "--steps-per-epoch", "0"]))
    with pytest.raises(ValueError, match=r"--lr"):
        train_config_from_args(parser.parse_args(["--out", "o", "--lr", "inf"]))


def test_resume_and_restart_flags_set_the_start_mode():
    import argparse

    from smart_agents.train import NEW_RUN, RESTART, RESUME_REQUIRED, add_train_arguments

    parser = argparse.ArgumentParser()
    add_train_arguments(parser)
    assert parser.parse_args(["--out", "o"]).resume == NEW_RUN
    assert parser.parse_args(["--out", "o", "--resume"]).resume == RESUME_REQUIRED
    assert parser.parse_args(["--out", "o", "--restart"]).resume == RESTART
    with pytest.raises(SystemExit):
        parser.parse_args(["--out", "o", "--resume", "--restart"])


class _NaNAt:
    """SMART's objective, whose loss turns NaN from the ``bad``-th call on."""

    uses_momentum_encoder = True

    def __init__(self, bad: int):
        self.inner = PretrainObjective(ObjectiveConfig(), total_epochs=1, context_len=6)
        self.calls, self.bad = 0, bad

    def __call__(self, model, batch, progress, target_encoder=None, generator=None):
        self.calls += 1
        losses = self.inner(model, batch, progress, target_encoder, generator)
        if self.calls >= self.bad:
            losses["loss"] = losses["loss"] * float("nan")
        return losses

    def log_values(self, progress):
        return {}

    def to_dict(self):
        return {"kind": "nan"}


def _tiny_trainer(datasets, out: Path, objective=None, **train):
    from smart_agents.checkpoint import CheckpointMeta
    from smart_agents.model import ControlTransformerConfig
    from smart_agents.train import (
        Trainer,
        dataset_facts,
        model_config_for,
        open_datasets,
        open_windows,
    )

    settings = {
        "out_dir": str(out),
        "epochs": 1,
        "steps_per_epoch": 6,
        "batch_size": 4,
        "num_workers": 0,
        "precision": "fp32",
        "device": "cpu",
        "log_every": 5,
        "checkpoint_every": 2,
        **train,
    }
    data = open_datasets(datasets[:1])
    facts = dataset_facts(data)
    cfg = model_config_for(ControlTransformerConfig, "tiny", facts, context_len=6)
    windows, train_cfg, _ = open_windows(data, 6, TrainConfig(**settings))
    torch.manual_seed(0)
    objective = objective or PretrainObjective(ObjectiveConfig(), 1, 6)
    meta = CheckpointMeta(model=cfg, action_layout=facts.layout, tasks=facts.tasks)
    return Trainer(ControlTransformer(cfg), objective, windows, train_cfg, meta)


def test_a_non_finite_loss_stops_the_run_naming_the_step_and_saves_nothing_after_it(
    datasets, tmp_path
):
    from safetensors.torch import load_file

    from smart_agents.train import NonFiniteLossError

    trainer = _tiny_trainer(datasets, tmp_path, _NaNAt(bad=3))
    with pytest.raises(NonFiniteLossError, match="not finite at step 3") as caught:
        trainer.fit()
    assert caught.value.step == 3
    # Step 2's resume state is the last one; the check at step 4 came before step 4's save.
    assert json.loads((tmp_path / "resume" / "state.json").read_text())["step"] == 2
    state = load_file(str(tmp_path / "resume" / "state.safetensors"))
    assert all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point())
    assert not (tmp_path / "last").exists()


def test_a_training_step_reads_nothing_off_the_device(datasets, tmp_path):
    """No host sync inside a step: on CPU, no .item()/.cpu()/.tolist()/bool() on a tensor (each
    a wait for the GPU on CUDA); tests/test_cuda.py checks the same with CUDA's sync debug mode."""
    from smart_agents.data.sampler import collate

    trainer = _tiny_trainer(datasets, tmp_path)
    batch = collate([trainer.dataset[i] for i in range(4)])
    trainer.train_step(batch, 0.0)  # the first step may set things up
    names = ["item", "cpu", "tolist", "numpy", "__bool__", "__float__", "__int__", "__index__"]
    original = {n: getattr(torch.Tensor, n) for n in names}
    calls: list[str] = []

    def counting(name):
        def method(self, *args, **kwargs):
            calls.append(name)
            return original[name](self, *args, **kwargs)

        return method

    for n in names:
        setattr(torch.Tensor, n, counting(n))
    try:
        torch.ones(1).item()  # the patch sees calls ...
        assert calls == ["item"]
        calls.clear()
        trainer.train_step(batch, 0.5)  # ... and a training step makes none
    finally:
        for n in names:
            setattr(torch.Tensor, n, original[n])
    assert calls == []


def test_resume_without_a_state_or_with_a_damaged_one_names_the_file(datasets, tmp_path):
    from smart_agents.train import NEW_RUN, RESTART, RESUME_REQUIRED, TrainingStateError

    with pytest.raises(TrainingStateError, match=r"resume/state.json: no training state"):
        _tiny_trainer(datasets, tmp_path).fit(resume=RESUME_REQUIRED)
    _tiny_trainer(datasets, tmp_path).fit()
    state = tmp_path / "resume" / "state.safetensors"
    # A plain new run refuses the folder of an earlier one; --restart starts over on purpose.
    with pytest.raises(TrainingStateError, match=r"at step 6 .*--resume.*--restart"):
        _tiny_trainer(datasets, tmp_path).fit(resume=NEW_RUN)
    state.write_bytes(state.read_bytes()[:100])  # truncated
    with pytest.raises(TrainingStateError, match=f"{state}: damaged"):
        _tiny_trainer(datasets, tmp_path).fit(resume=RESUME_REQUIRED)
    (tmp_path / "resume" / "state.json").write_text("{")
    with pytest.raises(TrainingStateError, match=r"state.json: not a readable training state"):
        _tiny_trainer(datasets, tmp_path).fit(resume=True)
    (tmp_path / "resume" / "state.json").unlink()
    with pytest.raises(TrainingStateError, match=r"resume/state.json: missing"):
        _tiny_trainer(datasets, tmp_path).fit(resume=RESUME_REQUIRED)
    _tiny_trainer(datasets, tmp_path).fit(resume=RESTART)
    assert [int(float(r["step"])) for r in _losses(tmp_path)] == [5, 6]  # the new run's alone
    assert json.loads((tmp_path / "resume" / "state.json").read_text())["step"] == 6


def test_a_second_trainer_on_the_same_folder_is_refused_at_once(datasets, tmp_path):
    from smart_agents.train import LOCK_FILE, OutputInUseError

    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\n"
            "from smart_agents.files import exclusive_lock\n"
            "with exclusive_lock(sys.argv[1], wait=False) as held:\n"
            "    print(held, flush=True)\n"
            "    time.sleep(60)\n",
            str(tmp_path / LOCK_FILE),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "True"
        t0 = time.perf_counter()
        with pytest.raises(OutputInUseError, match="another training process"):
            _tiny_trainer(datasets, tmp_path).fit()
        assert time.perf_counter() - t0 < 10
    finally:
        holder.kill()
        holder.wait()
    assert not (tmp_path / "resume").exists()


def test_training_without_tensorboard_writes_csv_and_no_warning(datasets, tmp_path, monkeypatch):
    import warnings

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import fails
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _tiny_trainer(datasets, tmp_path).fit()
    assert len(_losses(tmp_path)) == 2 and not (tmp_path / "tb").exists()
    assert not [w for w in caught if "ensorboard" in str(w.message)]


def test_ddp_looks_for_unused_parameters_only_where_the_objective_leaves_some(datasets):
    from smart_agents.data.sampler import WindowDataset, collate
    from smart_agents.objectives import PolicyObjective
    from smart_agents.train import unused_parameters

    windows = WindowDataset(datasets[:1], context_len=6, epoch_size=4)
    batch = collate([windows[i] for i in range(4)])
    pretraining = ControlTransformer(
        ControlTransformerConfig.preset("tiny", action_dim=windows.layout.dim)
    )
    # the forward term needs a target encoder: without one, drop it
    loss = PretrainObjective(ObjectiveConfig(forward=False), 1, 6)(pretraining, batch, 0.0, None)[
        "loss"
    ]
    assert unused_parameters(pretraining, loss) == ["forward_head.weight", "forward_head.bias"]
    bc = ControlTransformer(
        ControlTransformerConfig.preset("tiny", action_dim=windows.layout.dim, policy_head="bc")
    )
    unused = unused_parameters(bc, PolicyObjective()(bc, batch, 0.0, None)["loss"])
    assert {"forward_head.weight", "inverse_head.weight", "masked_control_head.weight"} <= set(
        unused
    )
    assert not any(n.startswith(("bc_head", "blocks", "obs_tokenizer")) for n in unused)


def test_a_sigterm_to_the_whole_process_group_saves_the_state_with_loader_workers(
    datasets, tmp_path
):
    # A scheduler's preemption signals every process of the job, DataLoader workers too: the
    # trainer must still save its state and say how to resume, not fail on a dead worker.
    args = _common(datasets, tmp_path)
    args[args.index("--num-workers") + 1] = "1"
    proc = subprocess.Popen(
        _cli(*args),
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    _wait_for_checkpoint(proc, tmp_path, min_step=3)
    os.killpg(proc.pid, signal.SIGTERM)
    proc.wait(timeout=60)
    stderr = proc.stderr.read()
    assert proc.returncode == 130, stderr
    assert "--resume" in proc.stdout.read()
    assert "DataLoader worker" not in stderr
    assert json.loads((tmp_path / "resume" / "state.json").read_text())["step"] < 30

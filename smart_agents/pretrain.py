"""Pretraining: one recipe for every method, on offline windows (``smart-agents pretrain``).

A pretraining method is an objective and the model family it trains. :func:`pretrain` runs any
registered method the same way: datasets -> what the model must match about them (tasks,
action layout, frames, episode length) -> the model config (a preset sized to the data) -> this
rank's windows, cut to the model's context length -> model + objective -> ``Trainer`` -> a
checkpoint folder. SMART's control-centric objectives are the method ``"smart"``; the ACL and
Decision Transformer baselines register ``"acl"`` and ``"dt"``. Runs the same under
``torchrun --nproc_per_node=K``.

Adding a method is one objective class and one :func:`register_method` call (README, Layout).
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from smart_agents.checkpoint import CheckpointMeta, load_checkpoint, model_card
from smart_agents.encoder_health import EncoderHealth, check_encoder, sample_frames
from smart_agents.files import atomic_write_text
from smart_agents.objectives import ObjectiveConfig, PretrainObjective
from smart_agents.train import (
    Objective,
    TrainConfig,
    Trainer,
    add_dataset_arguments,
    add_model_arguments,
    add_override_argument,
    add_train_arguments,
    command_line,
    dataset_facts,
    model_config_for,
    open_datasets,
    open_validation_windows,
    open_windows,
    parse_overrides,
    parse_weights,
    run_to_checkpoint,
    train_config_from_args,
)

DEFAULT_METHOD = "smart"
# (the method's options, the run's TrainConfig, the model config) -> the objective
ObjectiveBuilder = Callable[[Any, TrainConfig, Any], Objective]


@dataclass(frozen=True)
class PretrainMethod:
    """How to pretrain one way: the objective, its options and the checkpoint format it writes
    (which fixes the model family, through ``checkpoint.CONFIG`` and ``checkpoint.MODEL``)."""

    objective: ObjectiveBuilder
    title: str  # its checkpoints' model card heading
    options: type | None = None  # the options dataclass; None: the method takes none
    checkpoint: type[CheckpointMeta] = CheckpointMeta


_METHODS: dict[str, PretrainMethod] = {}


def register_method(
    name: str,
    objective: ObjectiveBuilder,
    *,
    options: type | None = None,
    checkpoint: type[CheckpointMeta] = CheckpointMeta,
    title: str | None = None,
) -> PretrainMethod:
    """Make ``PretrainConfig(method=name)`` train ``objective(options, train, model_config)``.

    ``options`` is the dataclass of the method's settings (``PretrainConfig.objectives``; its
    default instance when that is None); ``checkpoint`` the format of the folders written.
    """
    if not name.isidentifier():
        raise ValueError(f"a pretraining method's name is an identifier, got {name!r}")
    title = title or f"{name}-pretrained {checkpoint.MODEL.__name__}"
    method = PretrainMethod(objective, title, options, checkpoint)
    _METHODS[name] = method
    return method


def get_method(name: str) -> PretrainMethod:
    """A registered method; a baseline's (``acl``, ``dt``) registers on first use of its name."""
    if name not in _METHODS and name.isidentifier():
        module = f"smart_agents.baselines.{name}"
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
    if name not in _METHODS:
        raise ValueError(
            f"unknown pretraining method {name!r}; registered: {', '.join(sorted(_METHODS))} "
            "(smart_agents.pretrain.register_method adds one)"
        )
    return _METHODS[name]


register_method(
    DEFAULT_METHOD,
    lambda options, train, model: PretrainObjective(options, train.epochs, model.context_len),
    options=ObjectiveConfig,
    title="SMART pretrained Control Transformer",
)


@dataclass
class PretrainConfig:
    """Everything a pretraining run needs."""

    datasets: list[str]
    method: str = DEFAULT_METHOD  # a registered pretraining method
    model_preset: str = "paper"
    model_overrides: dict[str, Any] = field(default_factory=dict)
    objectives: Any = None  # the method's options (SMART: ObjectiveConfig); None: its defaults
    train: TrainConfig = field(default_factory=TrainConfig)
    weights: str | list[float] | None = None  # mixture weights: None (by size), "paper", or a list
    context_len: int = 30  # the model's, unless model_overrides sets it


# The zoo's pretraining recipe (smart-exploratory, smart-random), which the comparison's
# pretrained baselines (ACL, DT, CT-single) share so that only the method differs. The small
# preset because it fits the budget: ~1 s per step of batch 64 on two CPU cores, so 8,000 steps
# (15.4M window-frames) take ~2.2 hours; the paper preset's would take ~6 hours.
RECIPE_PRESET = "small"
RECIPE_STEPS = 8_000
RECIPE_BATCH = 64
RECIPE_EPOCHS = 10  # the paper's curriculum epochs
RECIPE_HOLDOUT = 0.05  # of each dataset's episodes, for the validation loss
RECIPE_VAL_POINTS = 40  # validation losses logged over a run
RECIPE_CHECKPOINT_EVERY = 100


def recipe_config(
    datasets: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    *,
    method: str = DEFAULT_METHOD,
    steps: int = RECIPE_STEPS,
    preset: str = RECIPE_PRESET,
    weights: str | list[float] | None = "paper",
    **train_overrides: Any,
) -> PretrainConfig:
    """The shared recipe for ``steps`` steps of ``method`` on ``datasets``, run in ``out_dir``
    (``train_overrides``: other ``TrainConfig`` fields, e.g. a smoke run's ``num_workers``)."""
    if steps < RECIPE_EPOCHS:
        raise ValueError(f"steps must be at least the {RECIPE_EPOCHS} epochs, got {steps}")
    recipe = {
        "out_dir": os.fspath(out_dir),
        "epochs": RECIPE_EPOCHS,
        "steps_per_epoch": steps // RECIPE_EPOCHS,
        "batch_size": RECIPE_BATCH,
        "holdout": RECIPE_HOLDOUT,
        "val_every": max(1, steps // RECIPE_VAL_POINTS),
        "checkpoint_every": RECIPE_CHECKPOINT_EVERY,
        "log_every": 20,
    }
    train = TrainConfig(**{**recipe, **train_overrides})
    return PretrainConfig(
        [os.fspath(d) for d in datasets],
        method=method,
        model_preset=preset,
        weights=weights,
        train=train,
    )


def pretrain(
    cfg: PretrainConfig,
    resume: bool = False,
    command: str | None = None,
    name: str | None = None,
) -> Path:
    """Pretrain with ``cfg.method``; returns the ``last/`` checkpoint folder. ``name`` is what
    ``from_pretrained`` will load it by (a zoo name), for its model card."""
    method = get_method(cfg.method)
    options = cfg.objectives
    if options is None and method.options is not None:
        options = method.options()
    data = open_datasets(cfg.datasets)
    facts = dataset_facts(data)
    model_cfg = model_config_for(
        method.checkpoint.CONFIG,
        cfg.model_preset,
        facts,
        **{"context_len": cfg.context_len, **(cfg.model_overrides or {})},
    )
    windows, train, num_windows = open_windows(
        data, model_cfg.context_len, cfg.train, cfg.weights, facts.layout
    )
    torch.manual_seed(train.seed)  # the initial weights are part of what the seed fixes
    model = method.checkpoint.MODEL(model_cfg)
    objective = method.objective(options, train, model_cfg)
    training = {
        "kind": "pretrain" if cfg.method == DEFAULT_METHOD else f"{cfg.method}-pretrain",
        "datasets": [os.fspath(p) for p in cfg.datasets],
        "dataset_windows": num_windows,
        "weights": cfg.weights if isinstance(cfg.weights, (str, type(None))) else list(cfg.weights),
        "model_preset": cfg.model_preset,
        "seed": train.seed,
        "lr": train.lr,
        "command": command,
    }
    # config.json's `objectives` field holds SMART's ObjectiveConfig; other methods' options
    # are training facts, under their method's name.
    smart_options = isinstance(options, ObjectiveConfig)
    if options is not None and not smart_options:
        training[cfg.method] = options.to_dict()
    meta = method.checkpoint(
        model=model_cfg,
        action_layout=facts.layout,
        tasks=facts.tasks,
        render=facts.render,
        action_repeat=facts.action_repeat,
        objectives=options.to_dict() if smart_options else None,
        training=training,
    )
    validation = open_validation_windows(
        data, model_cfg.context_len, train, facts.layout, cfg.weights
    )
    trainer = Trainer(
        model,
        objective,
        windows,
        train,
        meta,
        card=lambda m: model_card(m, name, title=method.title, command=command),
        validation=validation,
    )
    last = trainer.fit(resume=resume)
    if trainer.is_main:
        add_loss_curves(last, Path(train.out_dir))
        trained, _ = load_checkpoint(last, meta_class=method.checkpoint)
        health = check_encoder(trained.obs_tokenizer, sample_frames(data), f"pretrained {last}")
        add_encoder_health(last, health)
    return last


LOSS_CURVES = "loss_curves.png"
ENCODER_SECTION = "## Frame encoder"


def add_loss_curves(checkpoint: Path, run_dir: Path) -> Path | None:
    """Plot the run's training (and validation) losses into the checkpoint folder and add them,
    with the first and last values, to its model card."""
    from smart_agents.evaluate import plot_loss_curves, read_csv_columns

    log, val_log = run_dir / "log.csv", run_dir / "val.csv"
    if not log.is_file():
        return None
    train = read_csv_columns(log)
    val = read_csv_columns(val_log) if val_log.is_file() else None
    path = plot_loss_curves(train, checkpoint / LOSS_CURVES, val, title=checkpoint.parent.name)
    lines = ["", "## Loss curves", "", f"![loss curves]({LOSS_CURVES})", ""]
    lines += ["| term | train, first | train, last | validation, first | validation, last |"]
    lines += ["|---|---:|---:|---:|---:|"]
    for term in (k for k in train if k.startswith(("loss", "forward", "inverse", "masked"))):
        v = val.get(f"val_{term}") if val is not None else None
        held = f"{v[0]:.4f} | {v[-1]:.4f}" if v is not None and len(v) else "- | -"
        lines.append(f"| {term} | {train[term][0]:.4f} | {train[term][-1]:.4f} | {held} |")
    card = checkpoint / "README.md"
    text = card.read_text() if card.is_file() else ""
    if "## Loss curves" not in text:
        atomic_write_text(card, text.rstrip("\n") + "\n" + "\n".join(lines) + "\n")
    return path


def add_encoder_health(checkpoint: Path, health: EncoderHealth) -> None:
    """Say in the model card what the frame encoder does with frames of its data; a new
    measurement replaces the card's earlier one."""
    card = checkpoint / "README.md"
    text = card.read_text() if card.is_file() else ""
    head, _, rest = text.partition(ENCODER_SECTION)
    tail = rest[rest.find("\n## ") :] if "\n## " in rest else ""
    state = "dead: do not build on this checkpoint" if health.collapsed else "alive"
    lines = ["", ENCODER_SECTION, "", f"{state.capitalize()}: {health.describe()} of its"]
    lines += ["pretraining data (`smart_agents.encoder_health`).", ""]
    atomic_write_text(card, head.rstrip("\n") + "\n" + "\n".join(lines) + tail)


def pretrain_with(
    method: str,
    datasets: Sequence[str | os.PathLike],
    *,
    train: TrainConfig | None = None,
    resume: bool = False,
    command: str | None = None,
    **config: Any,
) -> Path:
    """:func:`pretrain` in one call: ``config`` holds the other :class:`PretrainConfig` fields
    (``objectives``, ``model_preset``, ``model_overrides``, ``weights``, ``context_len``)."""
    cfg = PretrainConfig(
        [os.fspath(p) for p in datasets], method=method, train=train or TrainConfig(), **config
    )
    return pretrain(cfg, resume=resume, command=command)


# -- command line --------------------------------------------------------------------------


def add_pretrain(subparsers) -> None:
    p = subparsers.add_parser(
        "pretrain",
        help="SMART pretraining on offline datasets (torchrun-ready)",
        description="Pretrain a Control Transformer with forward, inverse and masked hindsight "
        "control objectives. Under torchrun each rank reads its shard of the datasets.",
    )
    add_dataset_arguments(p)
    add_model_arguments(p)
    p.add_argument("--no-forward", action="store_true", help="ablation: drop forward dynamics")
    p.add_argument("--no-inverse", action="store_true", help="ablation: drop inverse dynamics")
    p.add_argument(
        "--no-masked-control", action="store_true", help="ablation: drop masked hindsight control"
    )
    add_override_argument(p, "--objective", "an ObjectiveConfig field", "contrastive=true")
    add_train_arguments(p, TrainConfig())
    p.set_defaults(func=run_pretrain)


def pretrain_config_from_args(args, method: str = DEFAULT_METHOD, options: Any = None):
    """The :class:`PretrainConfig` of the dataset, model and training flags."""
    return PretrainConfig(
        datasets=list(args.datasets),
        method=method,
        model_preset=args.preset,
        model_overrides=parse_overrides(args.model, "--model"),
        objectives=options,
        train=train_config_from_args(args),
        weights=parse_weights(args.weights),
        context_len=args.context_len,
    )


def run_pretrain(args) -> int:
    objectives = ObjectiveConfig.from_dict(
        {
            **ObjectiveConfig().to_dict(),
            "forward": not args.no_forward,
            "inverse": not args.no_inverse,
            "masked_control": not args.no_masked_control,
            **parse_overrides(args.objective, "--objective"),
        }
    )
    cfg = pretrain_config_from_args(args, options=objectives)
    return run_to_checkpoint(lambda: pretrain(cfg, resume=args.resume, command=command_line()))


__all__ = [
    "DEFAULT_METHOD",
    "PretrainConfig",
    "PretrainMethod",
    "add_pretrain",
    "get_method",
    "pretrain",
    "pretrain_config_from_args",
    "pretrain_with",
    "recipe_config",
    "register_method",
    "run_pretrain",
]

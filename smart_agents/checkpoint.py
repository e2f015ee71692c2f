"""Checkpoint folders: ``config.json`` + ``model.safetensors`` (+ ``README.md``), never pickle.

The layout is that of ``huggingface_hub.ModelHubMixin``, so a folder can be pushed to the Hub as
it is. ``config.json`` holds everything needed to rebuild the model and to use it in an env:
the model config, the action-space layout of the tasks it was trained on, the render settings
and action repeat of its frames, and free-form training facts for the model card.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from smart_agents.data.action_space import ActionSpaceLayout
from smart_agents.files import atomic_write, atomic_write_text
from smart_agents.model import ControlTransformer, ControlTransformerConfig

FORMAT = "smart-agents/control-transformer"
FORMAT_VERSION = 1
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
CARD_NAME = "README.md"


class CheckpointError(ValueError):
    """A checkpoint folder that cannot be loaded as it is; the message names file and field."""


@dataclass
class CheckpointMeta:
    """The contents of ``config.json`` besides the weights."""

    model: ControlTransformerConfig
    action_layout: ActionSpaceLayout
    tasks: list[str]
    render: dict[str, Any] = field(
        default_factory=lambda: {"image_size": 84, "camera_id": 0, "preset": "fast"}
    )
    action_repeat: int = 4
    objectives: dict[str, Any] | None = None
    training: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "model": self.model.to_dict(),
            "action_layout": self.action_layout.to_dict(),
            "tasks": list(self.tasks),
            "render": dict(self.render),
            "action_repeat": self.action_repeat,
            "objectives": self.objectives,
            "training": self.training,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = CONFIG_NAME) -> CheckpointMeta:
        model_cfg, layout = parse_config_fields(
            d, source, FORMAT, FORMAT_VERSION, ControlTransformerConfig
        )
        return cls(
            model=model_cfg,
            action_layout=layout,
            tasks=list(d["tasks"]),
            render=dict(d["render"]),
            action_repeat=d["action_repeat"],
            objectives=d.get("objectives"),
            training=d.get("training") or {},
        )


def parse_config_fields(
    d: dict[str, Any], source: str, fmt: str, version: int, config_cls: type
) -> tuple[Any, ActionSpaceLayout]:
    """Check the fields every checkpoint ``config.json`` has; return (model config, layout).

    ``config_cls`` is the model's config dataclass (its ``from_dict`` validates the ``model``
    field). Errors name the file and the field.
    """
    if d.get("format") != fmt:
        raise CheckpointError(f"{source}: field 'format' must be {fmt!r}, got {d.get('format')!r}")
    if d.get("format_version") != version:
        raise CheckpointError(
            f"{source}: field 'format_version' must be {version}, got {d.get('format_version')!r}"
        )
    expected = {
        "model": dict,
        "action_layout": dict,
        "tasks": list,
        "render": dict,
        "action_repeat": int,
    }
    for name, kind in expected.items():
        if name not in d:
            raise CheckpointError(f"{source}: missing field {name!r} (expected {kind.__name__})")
        if not isinstance(d[name], kind) or (kind is int and isinstance(d[name], bool)):
            raise CheckpointError(
                f"{source}: field {name!r} must be {kind.__name__}, got {type(d[name]).__name__}"
            )
    for key in ("image_size", "camera_id", "preset"):
        if key not in d["render"]:
            raise CheckpointError(f"{source}: missing field 'render.{key}'")
    try:
        model_cfg = config_cls.from_dict(d["model"])
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{source}: field 'model': {exc}") from exc
    try:
        layout = ActionSpaceLayout.from_dict(d["action_layout"])
    except (ValueError, TypeError, KeyError) as exc:
        raise CheckpointError(f"{source}: field 'action_layout': {exc}") from exc
    if layout.dim != model_cfg.action_dim:
        raise CheckpointError(
            f"{source}: 'action_layout' spans {layout.dim} action dims but 'model.action_dim' "
            f"is {model_cfg.action_dim}"
        )
    return model_cfg, layout


def write_checkpoint_files(
    out: Path, model: torch.nn.Module, config: dict[str, Any], card: str | None
) -> Path:
    """``model.safetensors`` + ``config.json`` (+ ``README.md``), each written atomically."""
    out.mkdir(parents=True, exist_ok=True)
    # Cloned: safetensors refuses tensors that share storage (e.g. SB3 PPO's shared extractor).
    state = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    atomic_write(out / WEIGHTS_NAME, lambda p: save_file(state, p, metadata={"format": "pt"}))
    atomic_write_text(out / CONFIG_NAME, json.dumps(config, indent=2) + "\n")
    if card is not None:
        atomic_write_text(out / CARD_NAME, card)
    return out


def save_checkpoint(
    directory: str | os.PathLike,
    model: ControlTransformer,
    meta: CheckpointMeta,
    card: str | None = None,
) -> Path:
    """Write ``config.json``, ``model.safetensors`` and (if given) ``README.md`` atomically."""
    if meta.model != model.config:
        raise CheckpointError("meta.model differs from the model's own config")
    return write_checkpoint_files(Path(directory), model, meta.to_dict(), card)


def read_config_json(directory: str | os.PathLike) -> tuple[dict[str, Any], str]:
    """A checkpoint folder's ``config.json`` as a dict, and its path for messages."""
    path = Path(directory) / CONFIG_NAME
    if not path.is_file():
        raise CheckpointError(
            f"{path}: not found (a checkpoint folder holds {CONFIG_NAME} and {WEIGHTS_NAME})"
        )
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(raw, dict):
        raise CheckpointError(f"{path}: must hold a JSON object")
    return raw, str(path)


def read_meta(directory: str | os.PathLike) -> CheckpointMeta:
    raw, source = read_config_json(directory)
    return CheckpointMeta.from_dict(raw, source=source)


def load_weights_into(
    model: torch.nn.Module, directory: str | os.PathLike, device: str | torch.device | None = None
) -> torch.nn.Module:
    """Load a folder's ``model.safetensors`` into ``model`` strictly; move it to ``device``."""
    weights = Path(directory) / WEIGHTS_NAME
    if not weights.is_file():
        raise CheckpointError(f"{weights}: not found")
    try:
        state = load_file(weights, device="cpu")
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{weights}: not a readable safetensors file ({exc})") from exc
    load_state_dict_strict(model, state, str(weights))
    if device is not None:
        model.to(device)
    return model


def load_state_dict_strict(
    model: torch.nn.Module, state: dict[str, torch.Tensor], source: str
) -> None:
    """``load_state_dict(strict=True)`` with errors that name every offending key."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise CheckpointError(f"{source}: missing keys {missing}, unexpected keys {unexpected}")
    for key, tensor in state.items():
        if tensor.shape != own[key].shape:
            raise CheckpointError(
                f"{source}: key {key!r} has shape {tuple(tensor.shape)}, the model expects "
                f"{tuple(own[key].shape)}"
            )
    model.load_state_dict(state, strict=True)


def load_checkpoint(
    directory: str | os.PathLike, device: str | torch.device | None = None
) -> tuple[ControlTransformer, CheckpointMeta]:
    """Rebuild the model of a checkpoint folder; strict about keys, shapes and config fields."""
    meta = read_meta(directory)
    model = load_weights_into(ControlTransformer(meta.model), directory, device)
    return model, meta


__all__ = [
    "CheckpointError",
    "CheckpointMeta",
    "load_checkpoint",
    "read_meta",
    "save_checkpoint",
    "load_state_dict_strict",
]

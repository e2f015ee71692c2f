"""Checkpoint folders: ``config.json`` + ``model.safetensors`` (+ ``README.md``), never pickle.

The layout is that of ``huggingface_hub.ModelHubMixin``, so a folder can be pushed to the Hub as
it is. ``config.json`` holds everything needed to rebuild the model and to use it in an env:
the model config, the action-space layout of the tasks it was trained on, the render settings
and action repeat of its frames, and free-form training facts for the model card.

:class:`CheckpointMeta` is the Control Transformer's ``config.json``; another model family (the
Decision Transformer baseline) subclasses it with its own format name, config and module, and
then saves, loads and gets its model card through the same functions.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from smart_agents.data.action_space import ActionSpaceLayout
from smart_agents.files import atomic_write, atomic_write_text, read_json_object
from smart_agents.model import ControlTransformer, ControlTransformerConfig

FORMAT = "smart-agents/control-transformer"
FORMAT_VERSION = 1
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
CARD_NAME = "README.md"
POLICY_KINDS = {
    None: "pretrained (no policy head; finetune before acting)",
    "bc": "behaviour cloning",
    "rtg": "return-conditioned (RTG)",
}


class CheckpointError(ValueError):
    """A checkpoint folder that cannot be loaded as it is; the message names file and field."""


@dataclass
class CheckpointMeta:
    """The contents of ``config.json`` besides the weights.

    The class variables say which model family the folder holds: its format name (checked on
    load), config dataclass, module, the policy class that acts with it and its model card's
    wording.
    """

    FORMAT: ClassVar[str] = FORMAT
    FORMAT_VERSION: ClassVar[int] = FORMAT_VERSION
    CONFIG: ClassVar[type] = ControlTransformerConfig
    MODEL: ClassVar[type[torch.nn.Module]] = ControlTransformer
    POLICY: ClassVar[tuple[str, str]] = ("smart_agents", "SMARTPolicy")  # (module, class)
    CARD_TAGS: ClassVar[tuple[str, ...]] = ("control-transformer", "smart")
    CARD_SUMMARY: ClassVar[str] = (
        "A SMART Control Transformer (Self-supervised Multi-task pretrAining with contRol\n"
        "Transformers, ICLR 2023) for pixel-based DeepMind Control tasks."
    )

    model: ControlTransformerConfig
    action_layout: ActionSpaceLayout
    tasks: list[str]
    render: dict[str, Any] = field(
        default_factory=lambda: {"image_size": 84, "camera_id": 0, "preset": "fast"}
    )
    action_repeat: int = 4
    objectives: dict[str, Any] | None = None
    training: dict[str, Any] = field(default_factory=dict)

    @property
    def policy_kind(self) -> str:
        """How the checkpoint acts, in words (for its model card)."""
        return POLICY_KINDS[self.model.policy_head]

    @property
    def needs_finetuning(self) -> bool:
        """Whether the checkpoint is a pretrained body that cannot act before finetuning."""
        return self.model.policy_head is None

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": self.FORMAT,
            "format_version": self.FORMAT_VERSION,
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
            d, source, cls.FORMAT, cls.FORMAT_VERSION, cls.CONFIG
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


# The fields of config.json every checkpoint format has, beside its own.
COMMON_FIELDS: dict[str, type] = {"tasks": list, "render": dict, "action_repeat": int}
RENDER_FIELDS = ("image_size", "camera_id", "preset")


def check_config_fields(
    d: dict[str, Any], source: str, fmt: str, version: int, expected: dict[str, type]
) -> None:
    """Check a ``config.json``'s format name and version, that each ``expected`` field is
    there with its type (and ``render`` with its settings). Errors name the file and field."""
    if d.get("format") != fmt:
        raise CheckpointError(f"{source}: field 'format' must be {fmt!r}, got {d.get('format')!r}")
    if d.get("format_version") != version:
        raise CheckpointError(
            f"{source}: field 'format_version' must be {version}, got {d.get('format_version')!r}"
        )
    for name, kind in expected.items():
        if name not in d:
            raise CheckpointError(f"{source}: missing field {name!r} (expected {kind.__name__})")
        if not isinstance(d[name], kind) or (kind is int and isinstance(d[name], bool)):
            raise CheckpointError(
                f"{source}: field {name!r} must be {kind.__name__}, got {type(d[name]).__name__}"
            )
    for key in RENDER_FIELDS if "render" in expected else ():
        if key not in d["render"]:
            raise CheckpointError(f"{source}: missing field 'render.{key}'")


def parse_config_fields(
    d: dict[str, Any], source: str, fmt: str, version: int, config_cls: type
) -> tuple[Any, ActionSpaceLayout]:
    """Check the fields every model checkpoint ``config.json`` has; return (model config,
    layout).

    ``config_cls`` is the model's config dataclass (its ``from_dict`` validates the ``model``
    field). Errors name the file and the field.
    """
    expected = {"model": dict, "action_layout": dict, **COMMON_FIELDS}
    check_config_fields(d, source, fmt, version, expected)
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
    model: torch.nn.Module,
    meta: CheckpointMeta,
    card: str | None = None,
) -> Path:
    """Write ``config.json``, ``model.safetensors`` and (if given) ``README.md`` atomically."""
    if meta.model != model.config:
        raise CheckpointError("meta.model differs from the model's own config")
    return write_checkpoint_files(Path(directory), model, meta.to_dict(), card)


def store_weights_as(directory: str | os.PathLike, dtype: torch.dtype) -> Path:
    """Rewrite a folder's floating-point weights in ``dtype`` (e.g. bf16, to halve a zoo
    entry); loading converts them back to the model's dtype (``load_state_dict`` copies)."""
    weights = Path(directory) / WEIGHTS_NAME
    state = load_file(weights, device="cpu")
    state = {k: v.to(dtype) if v.is_floating_point() else v for k, v in state.items()}
    atomic_write(weights, lambda p: save_file(state, p, metadata={"format": "pt"}))
    return weights


def read_config_json(directory: str | os.PathLike) -> tuple[dict[str, Any], str]:
    """A checkpoint folder's ``config.json`` as a dict, and its path for messages."""
    path = Path(directory) / CONFIG_NAME
    if not path.is_file():
        raise CheckpointError(
            f"{path}: not found (a checkpoint folder holds {CONFIG_NAME} and {WEIGHTS_NAME})"
        )
    raw = read_json_object(path, CheckpointError)
    return raw, str(path)


def read_meta(
    directory: str | os.PathLike, meta_class: type[CheckpointMeta] = CheckpointMeta
) -> CheckpointMeta:
    raw, source = read_config_json(directory)
    return meta_class.from_dict(raw, source=source)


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
    directory: str | os.PathLike,
    device: str | torch.device | None = None,
    meta_class: type[CheckpointMeta] = CheckpointMeta,
) -> tuple[torch.nn.Module, CheckpointMeta]:
    """Rebuild the model of a checkpoint folder; strict about keys, shapes and config fields.

    ``meta_class`` is the folder's format (default: the Control Transformer's).
    """
    meta = read_meta(directory, meta_class)
    model = load_weights_into(meta_class.MODEL(meta.model), directory, device)
    return model, meta


USAGE_DOWNSTREAM_TASK = "walker-walk"  # the paper's unseen task the cards' examples use

# -- model cards: Hub metadata ------------------------------------------------------------------

CARD_LICENSE = "mit"
LIBRARY_NAME = "smart-agents"
PIPELINE_TAG = "reinforcement-learning"
CARD_DOMAIN_TAGS = ("deepmind-control", "pixels")
USAGE_PLACEHOLDER = "path/to/folder"  # what a card's usage example loads when it has no name


@dataclass(frozen=True)
class CardResult:
    """One measured result for a card's ``model-index``: a task's mean return over ``episodes``
    fresh episodes and its normalised score (return / the catalog's expert score).

    ``label`` says what was measured when it is not the checkpoint acting itself (e.g. "BC
    finetuned from it, mean of 3 seeds"); it names the metrics on the Hub.
    """

    task: str
    mean_return: float
    normalized_score: float | None
    episodes: int
    std_return: float | None = None
    label: str = ""
    observations: str = "pixels"  # what the policy acts on: "pixels" or "state"

    @classmethod
    def from_eval(cls, result: dict[str, Any], label: str = "") -> CardResult:
        """From an evaluation's dict (``EvalResult.to_dict()``, a ``results.json`` entry)."""
        return cls(
            task=result["task"],
            mean_return=float(result["mean"]),
            normalized_score=result.get("normalized_score"),
            episodes=int(result["n_episodes"]),
            std_return=result.get("std"),
            label=label,
        )

    def eval_results(self) -> list:
        """The result as ``huggingface_hub.EvalResult`` entries: mean return, normalised score."""
        from huggingface_hub import EvalResult

        from smart_agents.catalog import get_task

        spec = get_task(self.task)
        how = f", {self.label}" if self.label else ""
        # The env it was measured in: ours (pixels), or DeepMind Control's state env by the id
        # Shimmy registers it under.
        env = spec.env_id if self.observations == "pixels" else f"dm_control/{spec.name}-v0"
        common = {
            "task_type": PIPELINE_TAG,
            "task_name": spec.name,
            "dataset_type": env,
            "dataset_name": f"{spec.name} (DeepMind Control, {self.observations})",
        }
        std = f" (std {self.std_return:.1f})" if self.std_return is not None else ""
        out = [
            EvalResult(
                **common,
                metric_type="mean_reward",
                metric_value=round(self.mean_return, 1),
                metric_name=f"mean return over {self.episodes} episodes{std}{how}",
            )
        ]
        if self.normalized_score is not None:
            out.append(
                EvalResult(
                    **common,
                    metric_type="normalized_score",
                    metric_value=round(float(self.normalized_score), 3),
                    metric_name=f"normalised score (return / expert score {spec.expert_score:g}){how}",
                )
            )
        return out


def finetuned_from(meta: CheckpointMeta) -> str | None:
    """The Hub repo id of the checkpoint a finetuned policy started from (a zoo name counts when
    its registry entry has a ``repo_id``), else None: the Hub accepts only a model id there, and
    a local folder or a zoo name held only in a checkout is none. The zoo's own cards name
    their zoo base (``write_card_metadata(..., base_model=...)``)."""
    t = meta.training
    start = t.get("checkpoint")
    if t.get("kind") != "finetune" or t.get("init") == "scratch" or not isinstance(start, str):
        return None
    from smart_agents.hub import hub_name

    name = hub_name(start)
    return name if name is not None and "/" in name else None


def trained_on(meta: CheckpointMeta) -> list[str]:
    """The names of the datasets a checkpoint was trained on, its start's included."""
    from smart_agents.hub import dataset_name

    paths: list[str] = []
    record: dict[str, Any] | None = meta.training
    while isinstance(record, dict):  # a finetuned policy's record holds its start's
        paths += [record["dataset"]] if isinstance(record.get("dataset"), str) else []
        paths += [p for p in record.get("datasets") or [] if isinstance(p, str)]
        record = record.get("pretrained")
    return list(dict.fromkeys(dataset_name(p) for p in paths))


def card_metadata(
    meta: CheckpointMeta,
    name: str | None = None,
    *,
    base_model: str | None = None,
    datasets: list[str] | None = None,
    results: list[CardResult] | tuple[CardResult, ...] = (),
) -> dict[str, Any]:
    """A checkpoint's model-card metadata, as ``huggingface_hub.ModelCardData`` writes it:
    license, library, tags, the datasets it was trained on, the checkpoint it was finetuned from
    (``base_model``, by default read from its training record), the pipeline tag and a
    ``model-index`` of measured ``results`` (none are made up: without results, none)."""
    from huggingface_hub import ModelCardData

    data = ModelCardData(
        license=CARD_LICENSE,
        library_name=LIBRARY_NAME,
        pipeline_tag=PIPELINE_TAG,
        tags=list(dict.fromkeys([PIPELINE_TAG, *meta.CARD_TAGS, *CARD_DOMAIN_TAGS, *meta.tasks])),
        datasets=(trained_on(meta) if datasets is None else list(datasets)) or None,
        base_model=base_model if base_model is not None else finetuned_from(meta),
        model_name=name if results else None,
        eval_results=[e for r in results for e in r.eval_results()] or None,
    )
    return data.to_dict()


def card_with_metadata(text: str, metadata: dict[str, Any]) -> str:
    """``text`` (a card, with or without a YAML header) with ``metadata`` as its header; the
    body is kept as it is."""
    import yaml

    body = text
    if text.startswith("---\n"):
        end = text.find("\n---\n", 3)
        if end != -1:
            body = text[end + len("\n---\n") :]
    header = yaml.safe_dump(metadata, sort_keys=False, allow_unicode=True)
    return f"---\n{header}---\n{body.lstrip(chr(10))}"


def write_card_metadata(
    folder: str | os.PathLike,
    name: str | None = None,
    *,
    base_model: str | None = None,
    datasets: list[str] | None = None,
    results: list[CardResult] | tuple[CardResult, ...] = (),
    meta_class: type[CheckpointMeta] = CheckpointMeta,
) -> Path:
    """Give a checkpoint folder's ``README.md`` the Hub metadata of :func:`card_metadata`, from
    its ``config.json`` and the ``results`` given, keeping the card's text (the zoo's cards carry
    sections written after training). With ``name``, the usage example loads that name. The one
    way the zoo's model cards get their metadata: ``publish`` and regenerating the zoo call it.
    """
    folder = Path(folder)
    meta = read_meta(folder, meta_class)
    card = folder / CARD_NAME
    text = card.read_text() if card.is_file() else model_card(meta, name)
    if name is not None:
        text = text.replace(f'from_pretrained("{USAGE_PLACEHOLDER}"', f'from_pretrained("{name}"')
    metadata = card_metadata(
        meta, name or folder.name, base_model=base_model, datasets=datasets, results=results
    )
    atomic_write_text(card, card_with_metadata(text, metadata))
    return card


def _usage(meta: CheckpointMeta, name: str, module: str, policy_class: str, task_arg: str):
    """The card's usage example: act with a policy, finetune a pretrained body first."""
    if meta.needs_finetuning:
        # A one-task body is finetuned on its own task; a multi-task one on an unseen task.
        task = meta.tasks[0] if len(meta.tasks) == 1 else USAGE_DOWNSTREAM_TASK
        return [
            "A pretrained body has no policy head: finetune it on a task, then act.",
            "",
            "```bash",
            f"smart-agents finetune {task} data/demos/{task} --checkpoint {name} "
            "--method bc --out runs/bc",
            "```",
        ]
    return [
        "```python",
        f"from {module} import {policy_class}",
        "",
        f'policy = {policy_class}.from_pretrained("{name}"{task_arg})',
        "action, _ = policy.predict(obs)  # obs: uint8 (H, W, 3) from the smart_agents env",
        "```",
    ]


def model_card(
    meta: CheckpointMeta,
    name: str | None = None,
    *,
    title: str | None = None,
    command: str | None = None,
    base_model: str | None = None,
    datasets: list[str] | None = None,
    results: list[CardResult] | tuple[CardResult, ...] = (),
) -> str:
    """A checkpoint folder's ``README.md``: Hub metadata (:func:`card_metadata`), what it is,
    how to load it, how it was made.

    ``name`` is what ``from_pretrained`` takes to load it (a zoo name, a Hub repo id); without
    it the usage example shows a folder path. ``command`` is the command line that made it.
    """
    c = meta.model
    module, policy_class = meta.POLICY
    # A multi-task checkpoint needs the task to act in; show the first as an example.
    task_arg = f', task="{meta.tasks[0]}"' if len(meta.tasks) > 1 else ""
    lines = [
        f"# {title or name or 'smart-agents checkpoint'}",
        "",
        meta.CARD_SUMMARY,
        "",
        "| | |",
        "|---|---|",
        f"| policy | {meta.policy_kind} |",
        f"| tasks | {', '.join(meta.tasks)} |",
        f"| model | d={c.d_model}, {c.n_layer} layers, {c.n_head} heads, context {c.context_len}, "
        f"action dim {c.action_dim} |",
        f"| frames | {c.image_size}x{c.image_size} RGB, camera {meta.render.get('camera_id')}, "
        f"render preset {meta.render.get('preset')}, action repeat {meta.action_repeat} |",
        "",
        "## Usage",
        "",
        *_usage(meta, name or USAGE_PLACEHOLDER, module, policy_class, task_arg),
        "",
    ]
    if command:
        lines += ["## Made with", "", "```bash", command, "```", ""]
    lines += [
        "## Training",
        "",
        "```json",
        json.dumps({"objectives": meta.objectives, "training": meta.training}, indent=2),
        "```",
        "",
    ]
    metadata = card_metadata(
        meta, name or title, base_model=base_model, datasets=datasets, results=results
    )
    return card_with_metadata("\n".join(lines), metadata)


__all__ = [
    "CardResult",
    "CheckpointError",
    "CheckpointMeta",
    "card_metadata",
    "card_with_metadata",
    "check_config_fields",
    "load_checkpoint",
    "load_state_dict_strict",
    "load_weights_into",
    "model_card",
    "read_config_json",
    "read_meta",
    "save_checkpoint",
    "write_card_metadata",
]

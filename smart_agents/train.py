"""The one training loop, for pretraining and finetuning alike.

``Trainer`` owns every side effect of training: the optimizer (AdamW, decay on Linear/Conv
weights only), the schedule (linear warmup then cosine decay), mixed precision, the momentum
encoder's EMA update after each optimizer step, gradient sync under torchrun (each rank on its
own GPU: :func:`plan_devices`), logging (tqdm, CSV, and TensorBoard where it is installed),
evaluation per epoch with best/last checkpoints on the main rank, and resumable training state. What is optimised comes from an *objective*: a callable
``objective(model, batch, progress, target_encoder, generator) -> {"loss": ..., term: ...}``
(see ``smart_agents.objectives``), so baselines plug into the same loop.

Beside the loop, the plumbing every training recipe shares: opening this rank's windows
(:func:`open_windows`), the facts a model must match about its data (:func:`dataset_facts`),
and the command-line flags, one per :class:`TrainConfig` field (:func:`add_train_arguments`).

Output folder::

    out_dir/
      last/            config.json + model.safetensors + README.md   (SMARTPolicy loads it)
      best/            the same, for the best evaluation return      (only with an evaluator)
      resume/          training state (safetensors + JSON), rewritten atomically
      log.csv          one row per logged step: every loss term, lr, k, k'
      eval.csv         one row per epoch evaluation
      tb/              TensorBoard events (only where tensorboard is installed)
      .train.lock      held by the process training into the folder: a second one is refused

A run refuses to go wrong: bad settings raise ValueError naming the flag; a non-finite loss
raises :class:`NonFiniteLossError` and writes no checkpoint; a missing or damaged resume state
raises :class:`TrainingStateError` naming the file; a second trainer on the same folder raises
:class:`OutputInUseError`.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import csv
import dataclasses
import inspect
import json
import math
import os
import shlex
import shutil
import signal
import sys
import time
import typing
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor, nn
from torch.optim.lr_scheduler import LambdaLR
from torch.utils.data import DataLoader, Subset
from tqdm.auto import tqdm

from smart_agents.allocator import reuse_freed_memory
from smart_agents.checkpoint import CheckpointMeta, load_state_dict_strict, save_checkpoint
from smart_agents.data.action_space import ActionSpaceLayout
from smart_agents.data.sampler import WindowDataset, collate, held_out_episodes, loader_settings
from smart_agents.data.store import Dataset
from smart_agents.files import (
    atomic_write,
    exclusive_lock,
    json_differences,
    last_replaced,
    replace_dir,
)
from smart_agents.model import ControlTransformer, dataclass_from_dict
from smart_agents.objectives import MOMENTUM_TAU, make_momentum_encoder
from smart_agents.precision import PRECISIONS, autocast_dtype, configure_fp32, describe_precision

Evaluator = Callable[[ControlTransformer, int], dict[str, float]]
SNAPSHOTS = "snapshots"  # under a run's folder: the weights kept at TrainConfig.snapshot_steps
LOCK_FILE = ".train.lock"  # in a run's folder, held while a process trains into it
# What ``fit(resume=...)`` takes besides True/False (see Trainer.fit): the command line's default
# (refuse a folder that holds an earlier run), ``--resume`` (there must be a state) and
# ``--restart`` (start over on purpose).
NEW_RUN, RESUME_REQUIRED, RESTART = "new", "require", "restart"
# What a new start in a used folder replaces (last/ is rewritten at the end).
RUN_FILES = (
    "resume",
    "resume.old",
    "log.csv",
    "eval.csv",
    "val.csv",
    "tb",
    "best",
    SNAPSHOTS,
    "train_config.json",
)


class TrainingError(RuntimeError):
    """A training run that refused to go on; the message names the step, file or folder."""


class NonFiniteLossError(TrainingError):
    """The loss (or the gradients, or the weights) stopped being finite: ``step`` is the first
    step found so; no checkpoint of the run was written after it."""

    def __init__(self, message: str, step: int):
        super().__init__(message)
        self.step = step


class TrainingStateError(TrainingError, ValueError):
    """A resume state that is missing, damaged, or in the way of a new run."""


class OutputInUseError(TrainingError):
    """Another process is training into the same output folder."""


@dataclass
class TrainConfig:
    """Optimisation and bookkeeping. Defaults are the paper's (Appendix A) where it gives them."""

    out_dir: str = "runs/train"
    epochs: int = 10
    steps_per_epoch: int | None = None  # default: windows in the dataset // batch_size
    batch_size: int = 256  # global: split evenly across torchrun ranks
    lr: float = 6e-4
    beta1: float = 0.9
    beta2: float = 0.95
    weight_decay: float = 0.1
    warmup_frac: float = 0.05  # of all steps, linear from lr * warmup_start_factor
    warmup_start_factor: float = 0.01
    min_lr_frac: float = 0.1  # cosine decays to lr * min_lr_frac
    grad_clip: float = 1.0
    precision: str = "auto"  # bf16 where the hardware has it (AMX / AVX512-BF16 / CUDA), else fp32
    seed: int = 0
    num_workers: int | None = None  # None: from the batch size and device (loader_settings)
    device: str = "auto"
    threads: int | None = None  # torch intra-op threads per process; None keeps torch's default
    log_every: int = 10
    checkpoint_every: int = 100  # steps between resume checkpoints
    momentum_tau: float = MOMENTUM_TAU
    # Keep freed memory for reuse instead of returning it to the OS (see smart_agents.allocator):
    # large per-step tensors then stop page-faulting in afresh every step.
    reuse_memory: bool = True
    holdout: float = 0.0  # fraction of each dataset's episodes kept out of training
    val_every: int = 0  # steps between validation losses on the held-out episodes (0: off)
    val_batches: int = 4  # fixed batches of held-out windows each validation averages
    # Early stopping on the validation loss: end with the weights of the lowest one, and stop
    # after this many validations without a new lowest (0: train to the end).
    restore_best_val: bool = False
    early_stop_patience: int = 0
    # Steps at which the weights are also kept, in ``snapshots/step-<n>/``: a learning curve's
    # budgets read off one run (its schedule over all its steps) instead of one run per budget.
    snapshot_steps: list[int] = dataclasses.field(default_factory=list)

    def __post_init__(self) -> None:
        # Checked here, where every value enters (flags, JSON, code): a bad one would otherwise
        # train silently (steps_per_epoch=0 meant the default, lr=inf gave NaN weights).
        if self.precision not in PRECISIONS:
            raise ValueError(
                f"{_field('precision')} must be one of {PRECISIONS}, got {self.precision!r}"
            )
        minimum = {
            "epochs": 1,
            "batch_size": 1,
            "log_every": 1,
            "checkpoint_every": 1,
            "val_batches": 1,
            "val_every": 0,
            "early_stop_patience": 0,
        }
        for name, low in minimum.items():
            _check_int(name, getattr(self, name), low)
        for name in ("steps_per_epoch", "threads"):
            if getattr(self, name) is not None:
                _check_int(name, getattr(self, name), 1)
        if self.num_workers is not None:
            _check_int("num_workers", self.num_workers, 0)
        # 0 is allowed here (frozen weights: a validation loss that only the masks move); the
        # command line's --lr asks for > 0.
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr >= 0):
            raise ValueError(f"{_field('lr')} must be a finite number >= 0, got {self.lr!r}")
        if not self.grad_clip > 0:  # inf: no clipping
            raise ValueError(f"{_field('grad_clip')} must be > 0, got {self.grad_clip!r}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(
                f"{_field('weight_decay')} must be finite and >= 0, got {self.weight_decay!r}"
            )
        for name, low, high, closed in (
            ("beta1", 0.0, 1.0, False),
            ("beta2", 0.0, 1.0, False),
            ("warmup_frac", 0.0, 1.0, False),
            ("holdout", 0.0, 1.0, False),
            ("warmup_start_factor", 0.0, 1.0, True),
            ("min_lr_frac", 0.0, 1.0, True),
            ("momentum_tau", 0.0, 1.0, True),
        ):
            value = getattr(self, name)
            inside = low <= value <= high if closed else low <= value < high
            if not inside:
                bounds = f"[{low:g}, {high:g}{']' if closed else ')'}"
                raise ValueError(f"{_field(name)} must be in {bounds}, got {value!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        return dataclass_from_dict(cls, d)


def _field(name: str) -> str:
    """A TrainConfig field as a user meets it: ``lr (--lr)``."""
    flag = _FLAG_NAMES.get(name, ("--" + name.replace("_", "-"),))[0]
    return f"{name} ({flag})"


def _check_int(name: str, value: Any, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{_field(name)} must be an integer >= {minimum}, got {value!r}")


# -- hardware ------------------------------------------------------------------------------


@dataclass(frozen=True)
class DevicePlan:
    """Where one process of a run computes and how the run's processes talk.

    Under torchrun each process (rank) takes the GPU of its ``LOCAL_RANK`` on its node; DDP gets
    ``device_ids=[that index]``; the process group's backend is ``cpu:gloo,cuda:nccl`` on GPUs
    (NCCL for CUDA tensors, gloo for any CPU one) and gloo on CPUs; every tensor the trainer
    reduces across ranks lives on ``collective_device``.
    """

    rank: int
    local_rank: int
    world_size: int
    device: torch.device
    backend: str | None  # None: a single process, no process group
    device_ids: list[int] | None  # DistributedDataParallel's

    @property
    def collective_device(self) -> torch.device:
        return self.device


def plan_devices(
    device: str = "auto", env: Mapping[str, str] | None = None, cuda_devices: int | None = None
) -> DevicePlan:
    """The :class:`DevicePlan` of this process, from the ``--device`` value and torchrun's
    ``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` (``env``, default ``os.environ``) and the number
    of visible CUDA devices (default: ``torch.cuda.device_count()``). A pure function of them.

    ``auto`` is CUDA where a GPU is visible, else the CPU; ``cuda`` (or ``auto``) under torchrun is
    ``cuda:LOCAL_RANK``. ``cuda:N`` with several processes is refused: it would put them all on
    one GPU.
    """
    env = os.environ if env is None else env
    launched = "RANK" in env and "WORLD_SIZE" in env
    rank = int(env["RANK"]) if launched else 0
    world = int(env["WORLD_SIZE"]) if launched else 1
    local = int(env.get("LOCAL_RANK", rank)) if launched else 0
    if cuda_devices is None:
        cuda_devices = torch.cuda.device_count() if torch.cuda.is_available() else 0
    wanted = torch.device(("cuda" if cuda_devices > 0 else "cpu") if device == "auto" else device)
    if wanted.type == "cuda":
        if cuda_devices < 1:
            raise ValueError(f"device (--device) is {device!r} but no CUDA device is visible")
        if wanted.index is None:
            if local >= cuda_devices:
                raise ValueError(
                    f"this process has LOCAL_RANK {local} but only {cuda_devices} CUDA devices "
                    f"are visible: start at most {cuda_devices} processes per node "
                    "(torchrun --nproc_per_node)"
                )
            wanted = torch.device("cuda", local)
        elif world > 1:
            raise ValueError(
                f"device (--device) {device!r} would put all {world} processes on one GPU; "
                "pass --device cuda (or auto): each process takes cuda:LOCAL_RANK"
            )
    backend = None
    if world > 1:
        backend = "cpu:gloo,cuda:nccl" if wanted.type == "cuda" else "gloo"
    ids = [wanted.index] if wanted.type == "cuda" and world > 1 else None
    return DevicePlan(rank, local, world, wanted, backend, ids)


def resolve_device(device: str) -> torch.device:
    """This process's device for a ``--device`` value (see :func:`plan_devices`)."""
    return plan_devices(device).device


# -- optimisation --------------------------------------------------------------------------


def param_groups(
    model: nn.Module, weight_decay: float, lr_scale: Callable[[str], float] | None = None
) -> list[dict[str, Any]]:
    """Decay the weights of Linear and Conv layers only (not biases, norms, embeddings, tokens).

    ``lr_scale(parameter name)`` multiplies a parameter's learning rate (finetuning trains a
    pretrained body slower than its new head); each group records its ``lr_scale``.
    """
    groups: dict[tuple[float, bool], list[nn.Parameter]] = {}
    for module_name, module in model.named_modules():
        for name, p in module.named_parameters(recurse=False):
            if not p.requires_grad:
                continue
            full = f"{module_name}.{name}" if module_name else name
            scale = float(lr_scale(full)) if lr_scale is not None else 1.0
            is_weight = name == "weight" and isinstance(module, (nn.Linear, nn.Conv2d))
            groups.setdefault((scale, True), [])
            groups.setdefault((scale, False), [])
            groups[(scale, is_weight)].append(p)
    if not groups:
        groups = {(1.0, True): [], (1.0, False): []}
    return [
        {"params": ps, "weight_decay": weight_decay if decay else 0.0, "lr_scale": scale}
        for (scale, decay), ps in sorted(groups.items(), key=lambda kv: (-kv[0][0], not kv[0][1]))
    ]


def lr_factor(step: int, cfg: TrainConfig, total_steps: int) -> float:
    """The schedule's multiplier of each group's learning rate at ``step``: linear warmup from
    ``warmup_start_factor``, then cosine decay to ``min_lr_frac``."""
    warmup = max(1, int(cfg.warmup_frac * total_steps))
    if step < warmup:
        return cfg.warmup_start_factor + (1.0 - cfg.warmup_start_factor) * step / warmup
    t = min(1.0, (step - warmup) / max(1, total_steps - warmup))
    return cfg.min_lr_frac + (1.0 - cfg.min_lr_frac) * 0.5 * (1.0 + math.cos(math.pi * t))


def make_schedule(optimizer: torch.optim.Optimizer, cfg: TrainConfig, total_steps: int) -> LambdaLR:
    """:func:`lr_factor` for every group alike, so scaled groups keep their ratio."""
    return LambdaLR(optimizer, lambda step: lr_factor(step, cfg, total_steps))


def fused_adamw_kwargs(device: torch.device) -> dict[str, bool]:
    """AdamW's fused kernel where this torch has it for ``device`` (CUDA; CPU from torch 2.4),
    else its foreach implementation: one pass over all parameters instead of one per tensor."""
    torch_version = tuple(int(v) for v in torch.__version__.split("+")[0].split(".")[:2])
    if device.type == "cuda" or (device.type == "cpu" and torch_version >= (2, 4)):
        return {"fused": True}
    return {"foreach": True}


# -- distributed ---------------------------------------------------------------------------


_OWN_PROCESS_GROUP = False  # this module made the process group, so it destroys it


def init_distributed(plan: DevicePlan | str | None = None) -> tuple[int, int]:
    """Bind this process to its device and join the torchrun process group if launched by
    torchrun with several processes; returns (rank, world_size). ``plan``: a
    :class:`DevicePlan` or a ``--device`` value (default ``auto``)."""
    global _OWN_PROCESS_GROUP
    if not isinstance(plan, DevicePlan):
        plan = plan_devices(plan or "auto")
    if plan.device.type == "cuda":
        torch.cuda.set_device(plan.device)
    if plan.world_size == 1:
        return 0, 1
    if not dist.is_initialized():
        kwargs: dict[str, Any] = {}
        if (
            plan.device.type == "cuda"
            and "device_id" in inspect.signature(dist.init_process_group).parameters
        ):  # binds NCCL's communicator to this GPU at once
            kwargs["device_id"] = plan.device
        dist.init_process_group(backend=plan.backend, **kwargs)
        _OWN_PROCESS_GROUP = True
        atexit.register(shutdown_distributed)
    return dist.get_rank(), dist.get_world_size()


def shutdown_distributed() -> None:
    """Destroy the process group :func:`init_distributed` made (one a caller made is theirs)."""
    global _OWN_PROCESS_GROUP
    if _OWN_PROCESS_GROUP and dist.is_initialized():
        dist.destroy_process_group()
    _OWN_PROCESS_GROUP = False


def graph_parameters(output: Tensor) -> set[int]:
    """The ``id`` of every leaf tensor (parameter) the autograd graph of ``output`` reaches."""
    seen: set[Any] = set()
    reached: set[int] = set()
    stack = [output.grad_fn]
    while stack:
        node = stack.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        variable = getattr(node, "variable", None)  # an AccumulateGrad node's parameter
        if variable is not None:
            reached.add(id(variable))
        stack.extend(next_node for next_node, _ in node.next_functions)
    return reached


def unused_parameters(module: nn.Module, loss: Tensor) -> list[str]:
    """The trainable parameters of ``module`` that ``loss`` does not depend on (DDP must then
    look for unused parameters every step; without any it need not)."""
    reached = graph_parameters(loss)
    return [n for n, p in module.named_parameters() if p.requires_grad and id(p) not in reached]


class _LossModule(nn.Module):
    """Model + objective as one module, so DistributedDataParallel syncs the gradients."""

    def __init__(self, model: ControlTransformer, objective: Callable):
        super().__init__()
        self.model = model
        self.objective = objective

    def forward(self, batch, progress, target_encoder, generator):  # noqa: D102
        return self.objective(self.model, batch, progress, target_encoder, generator)


# -- resumable state (safetensors + JSON: no pickle) ---------------------------------------


def optimizer_tensors(
    optimizer: torch.optim.Optimizer, prefix: str = "optimizer"
) -> tuple[dict[str, Tensor], dict]:
    """An optimizer's state as safetensors tensors (``<prefix>.<param>.<name>``) and its param
    groups as JSON: :func:`load_optimizer` puts them back."""
    sd = optimizer.state_dict()
    tensors = {
        f"{prefix}.{idx}.{name}": value.detach().cpu().contiguous()
        for idx, state in sd["state"].items()
        for name, value in state.items()
    }
    return tensors, {"param_groups": sd["param_groups"]}


def load_optimizer(
    optimizer: torch.optim.Optimizer,
    tensors: dict[str, Tensor],
    groups: dict,
    prefix: str = "optimizer",
) -> None:
    state: dict[int, dict[str, Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith(f"{prefix}."):
            idx, name = key[len(prefix) + 1 :].split(".", 1)
            state.setdefault(int(idx), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": groups["param_groups"]})


# -- the trainer ---------------------------------------------------------------------------


def _leave_stop_signals_to_the_trainer(_worker_id: int) -> None:
    """A DataLoader worker ignores SIGTERM and SIGINT: sent to the whole process group (a
    scheduler's preemption, ``kill -- -PGID``, Ctrl-C), they would end the workers first, and
    the trainer would fail on a dead worker instead of saving its state. A worker still ends
    with the trainer: torch's workers watch their parent."""
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, signal.SIG_IGN)


class Trainer:
    """Trains ``model`` on windows from ``dataset`` with ``objective``; see the module docstring.

    ``meta`` describes the checkpoints written (tasks, action layout, render settings; its
    class is their format); ``evaluator(model, epoch) -> {"return_mean": ..., ...}`` runs after
    every epoch when given, and the best ``return_mean`` is kept in ``best/``; ``card(meta)``
    writes each checkpoint's model card.
    """

    def __init__(
        self,
        model: ControlTransformer,
        objective: Callable,
        dataset: WindowDataset,
        cfg: TrainConfig,
        meta: CheckpointMeta,
        evaluator: Evaluator | None = None,
        card: Callable[[CheckpointMeta], str] | None = None,
        validation: WindowDataset | None = None,
        lr_scale: Callable[[str], float] | None = None,
    ):
        self.cfg = cfg
        self.plan = plan_devices(cfg.device)
        self.device = self.plan.device
        if cfg.threads is not None:
            torch.set_num_threads(cfg.threads)
        self.rank, self.world_size = init_distributed(self.plan)
        if cfg.batch_size % self.world_size:
            raise ValueError(
                f"batch_size {cfg.batch_size} must divide evenly over {self.world_size} ranks"
            )
        if (dataset.rank, dataset.world_size) != (self.rank, self.world_size):
            raise ValueError(
                f"dataset is sharded for rank {dataset.rank}/{dataset.world_size} but this process is "
                f"rank {self.rank}/{self.world_size}"
            )
        if dataset.max_start_step > model.config.max_timestep:
            # Checked once here, where data enters, not at every forward (a host sync on CUDA).
            raise ValueError(
                f"the dataset's windows start at up to step {dataset.max_start_step} but the model's "
                f"start-step table stops at max_timestep={model.config.max_timestep}"
            )
        if cfg.reuse_memory and self.device.type == "cpu":
            reuse_freed_memory()
        self.local_batch = cfg.batch_size // self.world_size
        self.autocast_dtype = autocast_dtype(cfg.precision, self.device)
        self.tf32 = self.autocast_dtype is None and configure_fp32(self.device)
        if self.device.type == "cuda":
            # Every training batch has one shape (drop_last, fixed windows): let cuDNN pick its
            # fastest convolutions once.
            torch.backends.cudnn.benchmark = True
        self.out = Path(cfg.out_dir)
        self.model = model.to(self.device)
        self.objective = objective
        self.dataset = dataset
        self.meta = meta
        self.evaluator = evaluator
        self.card = card
        self.validation = validation
        self._val_batches: list[dict[str, Tensor]] | None = None
        self.best_val: tuple[int, float] | None = None  # (step, loss) of the lowest validation
        self._best_val_weights: dict[str, Tensor] | None = None
        self._stale_validations = 0
        self.stopped_early = False

        self.steps_per_epoch = cfg.steps_per_epoch or max(1, dataset.num_windows // cfg.batch_size)
        self.total_steps = cfg.epochs * self.steps_per_epoch
        if len(dataset) < self.total_steps * self.local_batch:
            raise ValueError(
                f"dataset yields {len(dataset)} windows per rank but {self.total_steps} steps of "
                f"{self.local_batch} need {self.total_steps * self.local_batch}; build it with "
                f"epoch_size >= steps * batch_size"
            )

        torch.manual_seed(cfg.seed)
        self.generator = torch.Generator().manual_seed(cfg.seed * 1000 + self.rank)
        self.target_encoder = (
            make_momentum_encoder(self.model, cfg.momentum_tau).to(self.device)
            if getattr(objective, "uses_momentum_encoder", False)
            else None
        )
        groups = param_groups(self.model, cfg.weight_decay, lr_scale)
        for group in groups:
            group["lr"] = cfg.lr * group["lr_scale"]
        self.optimizer = torch.optim.AdamW(
            groups,
            lr=cfg.lr,
            betas=(cfg.beta1, cfg.beta2),
            **fused_adamw_kwargs(self.device),
        )
        self.schedule = make_schedule(self.optimizer, cfg, self.total_steps)
        # Under torchrun DDP wraps this at the first step, once a forward pass has shown
        # whether the objective leaves parameters unused (see _wrap_ddp).
        self.loss_module: nn.Module = _LossModule(self.model, objective)
        self.find_unused_parameters: bool | None = None
        # The first step whose loss or gradient norm was not finite (0: none), kept on the
        # device and read only where the loop waits anyway (log, checkpoint, evaluation steps):
        # a check at every step would make the host wait for the GPU at every step.
        self._first_nonfinite = torch.zeros((), dtype=torch.long, device=self.device)
        self._saved_step: int | None = None  # the step of the last resume state written
        self.writer = None
        self.step = 0
        self.best_return = -math.inf
        self.history: list[dict[str, float]] = []
        # Training wall time of earlier processes of this run (a resumed run adds its own).
        self.wall_time_before = 0.0
        self._fit_start = time.perf_counter()
        self._fit_first_step = 0  # the step this process's fit() started from
        self._stop_signal: int | None = None

    # -- state ---------------------------------------------------------------------------

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def state_tensors(self) -> dict[str, Tensor]:
        tensors = {
            f"model.{k}": v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()
        }
        if self.target_encoder is not None:
            tensors.update(
                {
                    f"target.{k}": v.detach().cpu().contiguous()
                    for k, v in self.target_encoder.state_dict().items()
                }
            )
        opt, _ = optimizer_tensors(self.optimizer)
        tensors.update(opt)
        return tensors

    def save_resume(self) -> None:
        """Write the full training state, every rank's RNG states included, as one folder that
        replaces the previous one at once: a kill at any moment leaves one whole state.
        Raises :class:`NonFiniteLossError` instead where the run has stopped being finite."""
        self._check_finite(weights=True)
        final = self.out / "resume"
        # Each rank's RNG states go beside the folder first; the main rank moves them in.
        staged = self.out / f".rng-rank{self.rank}.safetensors"
        rng = {"torch": torch.get_rng_state(), "generator": self.generator.get_state()}
        if self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state(self.device)
        atomic_write(staged, lambda p: save_file(rng, p))
        if self.world_size > 1:
            dist.barrier()
        if self.is_main:
            tmp = self.out / f".resume-tmp-{os.getpid()}"
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
            save_file(self.state_tensors(), str(tmp / "state.safetensors"))
            if self._best_val_weights is not None:
                save_file(self._best_val_weights, str(tmp / "best_val.safetensors"))
            _, groups = optimizer_tensors(self.optimizer)
            state = {
                "step": self.step,
                "best_val": self.best_val,
                "stale_validations": self._stale_validations,
                "stopped_early": self.stopped_early,
                "best_return": self.best_return if math.isfinite(self.best_return) else None,
                "history": self.history,
                "schedule": self.schedule.state_dict(),
                "optimizer": groups,
                "train_config": self.cfg.to_dict(),
                "model_config": self.model.config.to_dict(),
                "world_size": self.world_size,
                "wall_time_s": self.wall_time(),
            }
            (tmp / "state.json").write_text(json.dumps(state, indent=1))
            for rank in range(self.world_size):
                os.replace(
                    self.out / f".rng-rank{rank}.safetensors", tmp / f"rng-rank{rank}.safetensors"
                )
            replace_dir(tmp, final)
        if self.world_size > 1:
            dist.barrier()
        self._saved_step = self.step

    def saved_state(self) -> Path | None:
        """The ``state.json`` of this folder's resume state; None where there is none. Raises
        :class:`TrainingStateError` where ``resume/`` exists without one (a damaged state)."""
        folder = last_replaced(self.out / "resume", "state.json")
        if folder is not None:
            return folder / "state.json"
        if (self.out / "resume").exists():
            raise TrainingStateError(
                f"{self.out / 'resume' / 'state.json'}: missing, so {self.out / 'resume'} is not "
                "a whole training state; --restart starts over"
            )
        return None

    def load_resume(self) -> bool:
        """Restore the state written by ``save_resume``; False if there is none. A damaged one
        raises :class:`TrainingStateError` naming the file."""
        path = self.saved_state()
        if path is None:
            return False
        folder = path.parent
        try:
            state = json.loads(path.read_text())
            state["world_size"], state["step"], state["optimizer"], state["schedule"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise TrainingStateError(
                f"{path}: not a readable training state ({type(exc).__name__}: {exc}); "
                "--restart starts over"
            ) from exc
        if state["world_size"] != self.world_size:
            raise ValueError(
                f"{folder}/state.json: field 'world_size' is {state['world_size']} but this run has "
                f"{self.world_size} processes; resume with the same torchrun size"
            )
        saved_model = state.get("model_config")  # absent in states saved before it was kept
        # compared as JSON stores them (tuples become lists)
        now = json.loads(json.dumps(self.model.config.to_dict()))
        changed = json_differences(saved_model, now) if saved_model else {}
        if changed:
            raise ValueError(
                f"{folder}/state.json: the run was saved with a different model "
                f"({', '.join(f'{k}: saved {a!r}, now {b!r}' for k, (a, b) in changed.items())}); "
                f"resume with the same model or train into a fresh output directory"
            )
        source = str(folder / "state.safetensors")
        tensors = _read_tensors(folder / "state.safetensors")
        load_state_dict_strict(
            self.model,
            {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")},
            source,
        )
        if self.target_encoder is not None:
            load_state_dict_strict(
                self.target_encoder,
                {k[len("target.") :]: v for k, v in tensors.items() if k.startswith("target.")},
                source,
            )
        load_optimizer(self.optimizer, tensors, state["optimizer"])
        self.schedule.load_state_dict(state["schedule"])
        rng = _read_tensors(folder / f"rng-rank{self.rank}.safetensors")
        torch.set_rng_state(rng["torch"])
        self.generator.set_state(rng["generator"])
        if "cuda" in rng and self.device.type == "cuda":
            torch.cuda.set_rng_state(rng["cuda"], self.device)
        self.step = int(state["step"])
        self.best_return = state["best_return"] if state["best_return"] is not None else -math.inf
        self.history = state["history"]
        self.best_val = tuple(state["best_val"]) if state.get("best_val") else None
        self._stale_validations = int(state.get("stale_validations", 0))
        self.stopped_early = bool(state.get("stopped_early", False))
        self.wall_time_before = float(state.get("wall_time_s", 0.0))
        if (folder / "best_val.safetensors").is_file():
            self._best_val_weights = _read_tensors(folder / "best_val.safetensors")
        self._saved_step = self.step
        return True

    def wall_time(self) -> float:
        """Seconds this run has trained, over every process that resumed it. A process that
        ran no step (it resumed a finished run, e.g. to keep other weights) adds nothing."""
        if self.step == self._fit_first_step and self.step > 0:
            return self.wall_time_before
        return round(self.wall_time_before + time.perf_counter() - self._fit_start, 1)

    def save_policy_checkpoint(self, name: str, extra: dict[str, Any] | None = None) -> Path:
        # The main rank alone writes these: a check without collectives.
        self._check_finite(weights=True, collective=False)
        training = {
            **self.meta.training,
            "steps": self.step,
            "epochs": self.cfg.epochs,
            "batch_size": self.cfg.batch_size,
            "precision": str(self.autocast_dtype or "fp32").replace("torch.", ""),
            "world_size": self.world_size,
            **(extra or {}),
        }
        meta = dataclasses.replace(self.meta, model=self.model.config, training=training)
        card = self.card(meta) if self.card is not None else None
        return self.write_checkpoint(self.out / name, meta, card)

    def save_snapshot(self) -> Path:
        """Keep this step's weights as a policy checkpoint in ``snapshots/step-<n>/``."""
        extra = {"wall_time_s": self.wall_time(), "weights_from_step": self.step}
        return self.save_policy_checkpoint(f"{SNAPSHOTS}/step-{self.step}", extra)

    def write_checkpoint(self, folder: Path, meta: CheckpointMeta, card: str | None) -> Path:
        """Write the policy checkpoint folder, in ``meta``'s format."""
        return save_checkpoint(folder, self.model, meta, card)

    # -- logging -------------------------------------------------------------------------

    def _truncate_logs(self) -> None:
        """On resume, drop log rows written after the checkpoint we resume from."""
        for name, key in (("log.csv", "step"), ("eval.csv", "step"), ("val.csv", "step")):
            path = self.out / name
            if not path.is_file():
                continue
            with open(path, newline="") as f:
                rows = list(csv.DictReader(f))
            kept = [r for r in rows if int(float(r[key])) <= self.step]
            if rows:
                with open(path, "w", newline="") as f:
                    writer = csv.DictWriter(f, fieldnames=list(rows[0]))
                    writer.writeheader()
                    writer.writerows(kept)

    @staticmethod
    def _append_csv(path: Path, row: dict[str, float]) -> None:
        new = not path.is_file()
        with open(path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(row))
            if new:
                writer.writeheader()
            writer.writerow(row)

    # -- the loop ------------------------------------------------------------------------

    def _install_signal_handlers(self) -> dict:
        def handler(signum, _frame):
            self._stop_signal = signum

        previous = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                previous[sig] = signal.signal(sig, handler)
            except ValueError:  # not the main thread
                pass
        return previous

    def _should_stop(self, sync_point: bool | None = None) -> bool:
        """Whether to stop after this step (a signal, or early stopping). Several processes
        agree on it only at sync points (every rank reaches the same ones), through one
        reduction on the device; a single process decides at every step, without a tensor."""
        if self.is_main and self._early_stop() and not self.stopped_early:
            self.stopped_early = True
            tqdm.write(
                f"early stop at step {self.step}: no lower validation loss in "
                f"{self._stale_validations} validations (lowest at step {self.best_val[0]})"
            )
        signalled = self._stop_signal is not None
        if self.world_size == 1:
            return signalled or self.stopped_early
        if not (self._sync_point() if sync_point is None else sync_point):
            return False
        flags = torch.stack(
            [
                torch.full((), float(signalled), device=self.plan.collective_device),
                torch.full((), float(self.stopped_early), device=self.plan.collective_device),
            ]
        )
        dist.all_reduce(flags, op=dist.ReduceOp.MAX)  # every rank stops at the same step
        signalled_any, early_any = (bool(v) for v in flags.tolist())
        self.stopped_early = early_any  # so every rank ends the run alike
        return signalled_any or early_any

    def _sync_point(self) -> bool:
        """Whether this step is one where the loop reads values off the device anyway: logging,
        validation, evaluation, a snapshot or a checkpoint, or the last step."""
        step, cfg = self.step, self.cfg
        return (
            step % cfg.log_every == 0
            or step % cfg.checkpoint_every == 0
            or step == self.total_steps
            or (self.validation is not None and cfg.val_every > 0 and step % cfg.val_every == 0)
            or (self.evaluator is not None and step % self.steps_per_epoch == 0)
            or step in cfg.snapshot_steps
        )

    def _check_finite(self, weights: bool = False, collective: bool = True) -> None:
        """Raise :class:`NonFiniteLossError` if a step so far had a non-finite loss or gradient
        norm (or, with ``weights``, if a weight is not finite). It reads the device (a wait), so
        the loop calls it at sync points and before anything is saved, never every step."""
        bad = self._first_nonfinite
        if collective and self.world_size > 1:
            # The earliest bad step over the ranks: bad steps encoded so that MAX finds it.
            code = torch.where(bad > 0, self.total_steps + 1 - bad, torch.zeros_like(bad))
            dist.all_reduce(code, op=dist.ReduceOp.MAX)
            bad = torch.where(code > 0, self.total_steps + 1 - code, torch.zeros_like(code))
        first = int(bad)
        if first:
            raise NonFiniteLossError(
                f"training diverged: the loss is not finite at step {first}; nothing after "
                f"{self._saved_text()} was saved. Lower --lr (now {self.cfg.lr:g}) or check "
                "the data",
                first,
            )
        if weights:
            finite = torch.stack([p.isfinite().all() for p in self.model.parameters()]).all()
            if not bool(finite):
                raise NonFiniteLossError(
                    f"training diverged: the weights are not finite after step {self.step}; "
                    f"nothing after {self._saved_text()} was saved. Lower --lr (now "
                    f"{self.cfg.lr:g})",
                    self.step,
                )

    def _saved_text(self) -> str:
        if self._saved_step is None:
            return "the start"
        return f"the resume state of step {self._saved_step}"

    def _loader(self) -> DataLoader:
        start = self.step * self.local_batch
        stop = self.total_steps * self.local_batch
        auto = loader_settings(
            self.local_batch,
            self.device,
            processes=int(os.environ.get("LOCAL_WORLD_SIZE", "1")),
        )
        workers = self.cfg.num_workers if self.cfg.num_workers is not None else auto["num_workers"]
        more: dict[str, Any] = {}
        if workers > 0:
            # One loader spans the whole run; persistent workers keep it so across epochs of
            # the DataLoader's own (Subset) iteration too.
            more = {
                "prefetch_factor": auto["prefetch_factor"],
                "persistent_workers": True,
                "worker_init_fn": _leave_stop_signals_to_the_trainer,
            }
        return DataLoader(
            Subset(self.dataset, range(start, stop)),
            batch_size=self.local_batch,
            shuffle=False,  # items are already random windows, a pure function of their index
            num_workers=workers,
            collate_fn=collate,
            drop_last=True,
            pin_memory=self.device.type == "cuda",  # so batches go to the GPU without a wait
            # Its own generator: making the iterator draws a seed, which must not come from the
            # global RNG (dropout's), or a resumed run would diverge from an uninterrupted one.
            generator=torch.Generator().manual_seed(self.cfg.seed),
            **more,
        )

    def _evaluate(self, epoch: int) -> None:
        self.model.eval()
        with torch.inference_mode():
            result = self.evaluator(self.model, epoch)
        self.model.train()
        record = {
            "epoch": float(epoch),
            "step": float(self.step),
            **{k: float(v) for k, v in result.items()},
        }
        self.history.append(record)
        if self.is_main:
            self._append_csv(self.out / "eval.csv", record)
            for k, v in result.items():
                self._scalar(f"eval/{k}", v)
            if result["return_mean"] > self.best_return:
                self.best_return = result["return_mean"]
                self.save_policy_checkpoint("best", {"best_epoch": epoch, "eval": result})

    def train_step(
        self, batch: dict[str, Tensor], progress: float
    ) -> tuple[dict[str, Tensor], Tensor]:
        """One optimisation step on ``batch`` at training ``progress`` in [0, 1]: the objective
        under the precision's autocast, backward, clipping, AdamW, the schedule, then the EMA.
        Returns the loss terms and the gradient norm (before clipping)."""
        batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        if self.world_size > 1 and self.find_unused_parameters is None:
            self._wrap_ddp(batch, progress)
        with self._autocast():
            losses = self.loss_module(batch, progress, self.target_encoder, self.generator)
        self.optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        grad_norm = nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.optimizer.step()
        self.schedule.step()
        if self.target_encoder is not None:  # EMA after the optimizer step, training only
            self.target_encoder.update_parameters(self.model.obs_tokenizer)
        # Noted on the device, read at the next sync point (see _check_finite).
        bad = ~(torch.isfinite(losses["loss"].detach()) & torch.isfinite(grad_norm))
        self._first_nonfinite = torch.where(
            bad & (self._first_nonfinite == 0), self.step + 1, self._first_nonfinite
        )
        return losses, grad_norm

    def _autocast(self):
        return torch.autocast(
            self.device.type,
            dtype=self.autocast_dtype or torch.float32,
            enabled=self.autocast_dtype is not None,
        )

    def _wrap_ddp(self, batch: dict[str, Tensor], progress: float) -> None:
        """Wrap the loss in DistributedDataParallel, looking for unused parameters at every step
        only where the objective leaves some unused (finetuning's pretraining heads): one
        forward pass on the first batch, with every random state put back after it, shows it."""
        module = self.loss_module
        generator_state = self.generator.get_state()
        devices = [self.device] if self.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices, device_type=self.device.type):
            with self._autocast():
                loss = module(batch, progress, self.target_encoder, self.generator)["loss"]
            unused = unused_parameters(module, loss)
            del loss
        self.generator.set_state(generator_state)
        flag = torch.full((), float(bool(unused)), device=self.plan.collective_device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)  # every rank wraps alike
        self.find_unused_parameters = bool(flag)
        if self.is_main and unused:
            tqdm.write(
                f"DDP: {len(unused)} parameters unused by the objective (e.g. {unused[0]}): "
                "find_unused_parameters on"
            )
        self.loss_module = nn.parallel.DistributedDataParallel(
            module,
            device_ids=self.plan.device_ids,
            find_unused_parameters=self.find_unused_parameters,
        )

    def validate(self) -> dict[str, float]:
        """The objective on fixed batches of held-out windows: eval mode (no dropout), no
        gradient, the mask sizes of the curriculum's end (not of the current progress: the
        curriculum's growing masks would make the loss rise by construction) and masks from a
        fixed generator, so successive validations differ only by the weights (and, for the
        forward term, by its target, the momentum encoder)."""
        if self._val_batches is None:
            n = self.cfg.val_batches * self.local_batch
            windows = [self.validation[i] for i in range(min(n, len(self.validation)))]
            self._val_batches = [
                collate(windows[i : i + self.local_batch])
                for i in range(0, len(windows), self.local_batch)
            ]
        progress = 1.0
        generator = torch.Generator().manual_seed(self.cfg.seed)
        totals: dict[str, float] = {}
        self.model.eval()
        with (
            torch.no_grad(),
            torch.autocast(
                self.device.type,
                dtype=self.autocast_dtype or torch.float32,
                enabled=self.autocast_dtype is not None,
            ),
        ):
            for batch in self._val_batches:
                batch = {k: v.to(self.device) for k, v in batch.items()}
                losses = self.objective(self.model, batch, progress, self.target_encoder, generator)
                for k, v in losses.items():
                    totals[k] = totals.get(k, 0.0) + float(v) / len(self._val_batches)
        self.model.train()
        return totals

    def _log_validation(self) -> None:
        losses = self.validate()
        row = {"step": float(self.step), "epoch": self.step / self.steps_per_epoch}
        row.update({f"val_{k}": v for k, v in losses.items()})
        self._append_csv(self.out / "val.csv", row)
        for k, v in losses.items():
            self._scalar(f"val/{k}", v)
        if self.best_val is None or losses["loss"] < self.best_val[1]:
            self.best_val = (self.step, losses["loss"])
            self._stale_validations = 0
            # Kept even when the run ends with its last weights: a finished run resumed with
            # restore_best_val then ends with these, without training again.
            self._best_val_weights = {
                k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()
            }
        else:
            self._stale_validations += 1

    def _early_stop(self) -> bool:
        patience = self.cfg.early_stop_patience
        return patience > 0 and self._stale_validations >= patience

    def fit(self, resume: bool | str = False) -> Path:
        """Train to the end (or to a SIGTERM/SIGINT, after saving); returns the ``last/`` folder.

        ``resume``: False (or :data:`RESTART`) starts a new run, replacing an earlier run's
        state and logs in the folder; True continues from the folder's resume state where there
        is one, else starts; :data:`RESUME_REQUIRED` (``--resume``) continues and raises
        :class:`TrainingStateError` where there is no state; :data:`NEW_RUN` (the command
        line's default) starts, and refuses a folder that holds an earlier run's state. A
        damaged state always raises, naming its file. The folder is locked for the run: a
        second trainer on it raises :class:`OutputInUseError` at once.
        """
        modes = (False, True, NEW_RUN, RESUME_REQUIRED, RESTART)
        if not any(resume is m or (isinstance(m, str) and resume == m) for m in modes):
            raise ValueError(f"resume must be one of {modes}, got {resume!r}")
        self.out.mkdir(parents=True, exist_ok=True)
        with self._output_lock():
            self._start(resume)
            return self._fit()

    @contextlib.contextmanager
    def _output_lock(self):
        """Hold the folder's lock (the main rank takes it; every rank learns whether it did)."""
        with contextlib.ExitStack() as stack:
            held = True
            if self.is_main:
                held = stack.enter_context(exclusive_lock(self.out / LOCK_FILE, wait=False))
            if self.world_size > 1:
                flag = torch.full((), float(not held), device=self.plan.collective_device)
                dist.all_reduce(flag, op=dist.ReduceOp.MAX)
                held = not bool(flag)
            if not held:
                raise OutputInUseError(
                    f"{self.out}: another training process is using this folder (it holds "
                    f"{self.out / LOCK_FILE}); wait for it to end or train into another --out"
                )
            yield

    def _start(self, resume: bool | str) -> None:
        """Load, require, refuse or clear the folder's earlier state, as ``resume`` says."""
        if resume is True or resume == RESUME_REQUIRED:
            if resume == RESUME_REQUIRED and self.saved_state() is None:
                raise TrainingStateError(
                    f"{self.out / 'resume' / 'state.json'}: no training state to resume; drop "
                    "--resume to start a new run"
                )
            if self.load_resume() and self.is_main:
                self._truncate_logs()
            return
        state = self.saved_state() if resume == NEW_RUN else None
        if state is not None:
            try:
                step = f" at step {int(json.loads(state.read_text())['step'])}"
            except (OSError, ValueError, KeyError, TypeError):
                step = ""
            raise TrainingStateError(
                f"{self.out} holds an earlier run's training state{step} ({state}): pass "
                "--resume to continue it, --restart to start over, or another --out"
            )
        if self.is_main:
            for name in RUN_FILES:
                path = self.out / name
                if path.is_dir():
                    shutil.rmtree(path)
                elif path.exists():
                    path.unlink()
        if self.world_size > 1:
            dist.barrier()

    def _open_writer(self) -> None:
        """TensorBoard's writer where tensorboard is installed (an optional dependency; the
        CSV logs are written either way), else None, without a word."""
        self.writer = None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            return
        self.writer = SummaryWriter(str(self.out / "tb"), purge_step=self.step or None)

    def _scalar(self, tag: str, value: float) -> None:
        if self.writer is not None:
            self.writer.add_scalar(tag, value, self.step)

    def _fit(self) -> Path:
        self.writer = None
        if self.is_main:
            self._open_writer()
            (self.out / "train_config.json").write_text(json.dumps(self.cfg.to_dict(), indent=2))
            tqdm.write(describe_precision(self.autocast_dtype, self.device, self.tf32))
        previous = self._install_signal_handlers()
        self.model.train()
        self._fit_start, self._fit_first_step = time.perf_counter(), self.step
        bar = tqdm(
            total=self.total_steps,
            initial=self.step,
            disable=not self.is_main,
            desc="train",
            unit="step",
        )
        try:
            # A run that stopped early is finished: a rerun only writes its checkpoint again.
            for batch in () if self.stopped_early else self._loader():
                progress = self.step / self.total_steps
                losses, grad_norm = self.train_step(batch, progress)
                self.step += 1
                bar.update(1)
                sync = self._sync_point()
                if sync:  # no value of a step is read before a non-finite one is caught
                    self._check_finite()

                if self.step % self.cfg.log_every == 0 or self.step == self.total_steps:
                    values = torch.stack([v.detach().float() for v in losses.values()])
                    if self.world_size > 1:  # log the mean over ranks: the whole batch's loss
                        dist.all_reduce(values)
                        values /= self.world_size
                    means = values.tolist()
                    row = {
                        "step": float(self.step),
                        "epoch": self.step / self.steps_per_epoch,
                        "lr": self.schedule.get_last_lr()[0],
                        "grad_norm": float(grad_norm),
                        **{k: float(v) for k, v in zip(losses, means)},
                        **self.objective.log_values(progress),
                    }
                    if self.is_main:
                        self._append_csv(self.out / "log.csv", row)
                        for k, v in row.items():
                            if k != "step":
                                self._scalar(f"train/{k}", v)
                        bar.set_postfix({k: f"{v:.4f}" for k, v in zip(losses, means)})
                validating = self.validation is not None and self.cfg.val_every > 0
                if (
                    validating
                    and self.is_main
                    and (self.step % self.cfg.val_every == 0 or self.step == self.total_steps)
                ):
                    self._log_validation()
                if (
                    self.evaluator is not None
                    and self.is_main
                    and self.step % self.steps_per_epoch == 0
                ):
                    self._evaluate(self.step // self.steps_per_epoch - 1)
                if self.step in self.cfg.snapshot_steps and self.is_main:
                    # Before the resume state of this step: a resumed run has every snapshot
                    # up to the step it resumes from.
                    self.save_snapshot()
                if self.step % self.cfg.checkpoint_every == 0:
                    self.save_resume()
                if self._should_stop():
                    self.save_resume()
                    break
        finally:
            bar.close()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            if self.writer is not None:
                self.writer.close()
        finished = self.step >= self.total_steps or self.stopped_early
        if finished:
            self.save_resume()
        last = self.out / "last"
        if self.is_main:
            extra: dict[str, Any] = {"wall_time_s": self.wall_time(), "finished": finished}
            if self.best_val is not None:
                extra["best_val_step"], extra["best_val_loss"] = self.best_val
                extra["stopped_early"] = self.stopped_early
            if finished and self.cfg.restore_best_val and self._best_val_weights is not None:
                # Early stopping's result: the weights of the lowest validation loss.
                self.model.load_state_dict(self._best_val_weights)
                extra["weights_from_step"] = self.best_val[0]
            elif finished:
                extra["weights_from_step"] = self.step
            last = self.save_policy_checkpoint("last", extra)
        if self._stop_signal is not None and not finished:
            raise KeyboardInterrupt(
                f"stopped by signal {self._stop_signal} at step {self.step}; rerun with --resume"
            )
        return last


def _read_tensors(path: Path) -> dict[str, Tensor]:
    """A resume state's safetensors file; a missing or damaged one raises
    :class:`TrainingStateError` naming it."""
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        what = "missing" if not path.is_file() else f"damaged ({type(exc).__name__}: {exc})"
        raise TrainingStateError(f"{path}: {what}; --restart starts over") from exc


# -- what the loop optimises ---------------------------------------------------------------


class Objective(typing.Protocol):
    """A training objective, as :class:`Trainer` calls it (SMART's, ACL's, DT's, BC / RTG)."""

    uses_momentum_encoder: bool  # the trainer keeps an EMA of the frame encoder for it

    def __call__(
        self,
        model: nn.Module,
        batch: dict[str, Tensor],
        progress: float,
        target_encoder: nn.Module | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, Tensor]:
        """The loss terms of one batch, and their sum under ``"loss"``; ``progress`` in [0, 1)."""
        ...

    def log_values(self, progress: float) -> dict[str, float]: ...

    def to_dict(self) -> dict[str, Any]: ...


# -- data ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class DatasetFacts:
    """What a model trained on a mixture of datasets must match about their data."""

    tasks: list[str]  # in order of first appearance
    layout: ActionSpaceLayout  # the mixture's common action space
    render: dict[str, Any]  # the frames' render settings (the first dataset's)
    action_repeat: int
    max_timestep: int  # the longest episode, in agent steps: sizes the start-step table

    @property
    def image_size(self) -> int:
        return int(self.render["image_size"])


def open_datasets(datasets: Sequence[str | os.PathLike | Dataset]) -> list[Dataset]:
    """Open (and verify) dataset folders; opened :class:`Dataset` objects pass through."""
    return [d if isinstance(d, Dataset) else Dataset(d) for d in datasets]


def dataset_facts(
    datasets: Sequence[Dataset] | WindowDataset, layout: ActionSpaceLayout | None = None
) -> DatasetFacts:
    """Tasks, action layout (default: the mixture's), render settings, action repeat and
    episode length of opened datasets (or of a :class:`WindowDataset`'s)."""
    if isinstance(datasets, WindowDataset):
        layout = layout or datasets.layout
        datasets = [source.dataset for source in datasets.sources]
    tasks = list(dict.fromkeys(d.task for d in datasets))
    first = datasets[0]
    return DatasetFacts(
        tasks=tasks,
        layout=layout or ActionSpaceLayout.from_tasks(tasks),
        render=dict(first.render),
        action_repeat=int(first.meta["action_repeat"]),
        max_timestep=max(int(d.meta["episode_length"]) for d in datasets),
    )


def model_config_for(config_class: type, preset: str, facts: DatasetFacts, **overrides: Any) -> Any:
    """A model config (``config_class.preset``) sized to the data: frame size, action dim and
    episode length; ``overrides`` win (``context_len``, ``dropout``, ...)."""
    sized = {
        "image_size": facts.image_size,
        "action_dim": facts.layout.dim,
        "max_timestep": facts.max_timestep,
    }
    return config_class.preset(preset, **{**sized, **overrides})


def open_windows(
    datasets: Sequence[str | os.PathLike | Dataset],
    context_len: int,
    train: TrainConfig,
    weights: str | Sequence[float] | None = None,
    layout: ActionSpaceLayout | None = None,
) -> tuple[WindowDataset, TrainConfig, int]:
    """This rank's training windows, ``train`` with ``steps_per_epoch`` filled in, and the
    number of distinct windows in the mixture.

    ``context_len`` is the model's (``model.config.context_len``): windows are cut to it.
    """
    rank, world_size = init_distributed(train.device)
    paths = [p if isinstance(p, Dataset) else os.fspath(p) for p in datasets]
    probe = WindowDataset(
        paths, context_len=context_len, weights=weights, layout=layout, seed=train.seed
    )
    steps_per_epoch = train.steps_per_epoch or max(1, probe.num_windows // train.batch_size)
    train = dataclasses.replace(train, steps_per_epoch=steps_per_epoch)
    dataset = WindowDataset(
        paths,
        context_len=context_len,
        weights=weights,
        layout=probe.layout,
        seed=train.seed,
        rank=rank,
        world_size=world_size,
        epoch_size=train.epochs * steps_per_epoch * train.batch_size,
        verify=False,
        holdout=train.holdout,
    )
    return dataset, train, probe.num_windows


def open_validation_windows(
    datasets: Sequence[str | os.PathLike | Dataset],
    context_len: int,
    train: TrainConfig,
    layout: ActionSpaceLayout,
    weights: str | Sequence[float] | None = None,
) -> WindowDataset | None:
    """Windows of the episodes ``train.holdout`` keeps out of :func:`open_windows`' training
    windows (None without a holdout), drawn as training draws them."""
    if train.holdout <= 0.0:
        return None
    opened = [d if isinstance(d, Dataset) else Dataset(d, verify=False) for d in datasets]
    if not any(held_out_episodes(d.task, d.num_episodes, train.holdout).any() for d in opened):
        warnings.warn(
            f"holdout={train.holdout}: no dataset has the two episodes it takes to hold one out; "
            "training without a validation loss",
            stacklevel=2,
        )
        return None
    return WindowDataset(
        opened,
        context_len=context_len,
        weights=weights,
        layout=layout,
        seed=train.seed + 1,
        epoch_size=train.val_batches * train.batch_size,
        verify=False,
        holdout=train.holdout,
        split="validation",
    )


# -- command line --------------------------------------------------------------------------

# Flags whose names predate the generated ones; every other field is --<field-name>.
_FLAG_NAMES = {"out_dir": ("--out", "--out-dir")}
_FLAG_HELP = {
    "out_dir": "output folder (checkpoints, logs)",
    "holdout": "fraction of each dataset's episodes held out for the validation loss",
    "val_every": "steps between validation losses (0: none)",
    "steps_per_epoch": "default: windows // batch size",
    "batch_size": "global batch over all ranks",
    "precision": "auto: bf16 where the hardware has it",
    "num_workers": "DataLoader workers (default: from the batch size and device)",
    "threads": "torch threads per process (default: torch's)",
    "checkpoint_every": "steps between resume checkpoints",
}
_FLAG_CHOICES = {"precision": PRECISIONS}


def add_train_arguments(parser, defaults: TrainConfig | None = None) -> None:
    """One flag per :class:`TrainConfig` field (``--lr``, ``--batch-size``, ``--warmup-frac``,
    ...; ``--out`` for ``out_dir``, required), defaulting to ``defaults``, plus ``--resume`` and
    ``--restart``: ``args.resume`` is what :meth:`Trainer.fit` takes (:data:`NEW_RUN` without
    either, which refuses a folder holding an earlier run)."""
    defaults = defaults or TrainConfig()
    group = parser.add_argument_group("training")
    hints = typing.get_type_hints(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        names = _FLAG_NAMES.get(f.name, ("--" + f.name.replace("_", "-"),))
        kind = _flag_type(hints[f.name])
        kwargs: dict[str, Any] = {"dest": f.name, "help": _FLAG_HELP.get(f.name)}
        if f.name == "out_dir":
            kwargs["required"] = True
        else:
            kwargs["default"] = getattr(defaults, f.name)
            if kwargs["default"] is not None:  # a None default is explained by the help
                shown = "default: %(default)s"
                kwargs["help"] = f"{kwargs['help']} ({shown})" if kwargs["help"] else shown
        if kind is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(hints[f.name]) is list:  # e.g. --snapshot-steps 100 200
            kwargs.update(type=kind, nargs="*", metavar=f.name.upper().rstrip("S"))
        else:
            kwargs.update(type=kind, choices=_FLAG_CHOICES.get(f.name))
        group.add_argument(*names, **kwargs)
    start = group.add_mutually_exclusive_group()
    start.add_argument(
        "--resume",
        action="store_const",
        const=RESUME_REQUIRED,
        default=NEW_RUN,
        help="continue exactly from OUT/resume (an error where there is none)",
    )
    start.add_argument(
        "--restart",
        dest="resume",
        action="store_const",
        const=RESTART,
        help="start over, replacing an earlier run's state and logs in OUT",
    )


def _flag_type(hint: Any) -> type:
    """The scalar type of a field's annotation (``int | None`` -> int)."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return args[0] if args else hint


def train_config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The :class:`TrainConfig` that :func:`add_train_arguments`' flags describe."""
    return TrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)})


def add_model_arguments(parser, preset: str = "paper") -> None:
    """``--preset``, ``--model FIELD=VALUE`` and ``--context-len``: the model a run builds."""
    parser.add_argument("--preset", default=preset, help="model preset: paper, small or tiny")
    add_override_argument(parser, "--model", "a model config field", "dropout=0.0")
    parser.add_argument("--context-len", type=int, default=30, help="steps per window (L)")


def add_override_argument(parser, flag: str, what: str, example: str) -> None:
    """A repeatable ``FLAG FIELD=VALUE`` that overrides ``what``; read it with
    :func:`parse_overrides`."""
    parser.add_argument(
        flag,
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help=f"override {what} (JSON value), e.g. {flag} {example}",
    )


def add_dataset_arguments(parser) -> None:
    """The datasets of a (multi-task) pretraining run and their mixture weights."""
    parser.add_argument("datasets", nargs="+", help="dataset folders (from `smart-agents collect`)")
    parser.add_argument(
        "--weights", default=None, help="mixture weights: 'paper' or comma-separated numbers"
    )


def parse_weights(value: str | None) -> str | list[float] | None:
    """The ``--weights`` flag: None, ``paper`` or comma-separated numbers."""
    if value in (None, "paper"):
        return value
    return [float(w) for w in value.split(",")]


def parse_overrides(items: list[str], flag: str) -> dict[str, Any]:
    """``FIELD=VALUE`` flags as a dict; values are JSON where they parse, else strings."""
    out = {}
    for item in items:
        if "=" not in item:
            raise SystemExit(f"{flag} expects FIELD=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def command_line() -> str:
    """This process's ``smart-agents ...`` command, for model cards."""
    return "smart-agents " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def run_to_checkpoint(fit: Callable[[], Path]) -> int:
    """Run a training recipe from the command line: print its checkpoint, or, stopped by a
    signal, say how to resume and exit 130."""
    try:
        last = fit()
    except KeyboardInterrupt as exc:
        print(exc)
        return 130
    finally:
        shutdown_distributed()
    print(f"checkpoint: {last}")
    return 0

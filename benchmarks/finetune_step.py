"""BC finetuning throughput: the grid's recipe step, one process on every core against one
process per core, and the random-shift augmentation against the pad-and-crop it replaces.

The step is ``Trainer.train_step`` as a grid cell runs it: the ``small`` preset with a BC head
(walker-walk's 6-dim actions, smart-exploratory's size), batch 32 of 30 frames at 84x84, bf16
where the hardware has it, random shifts of 4 px (``Recipe``), AdamW and the schedule, on a fixed
batch of random frames. Configurations, each in its own process:

- ``one_process``: one process with every core's thread (``cpu_count`` threads);
- ``side_by_side``: ``cpu_count`` processes of one thread each, started together, each timing
  the same steps (what ``run_side_by_side`` and the grid's background processes do);
- ``shift``: ``random_shift`` (one uint8 gather) against its peer, DrQ's replicate padding in
  float then a crop per window (this library's previous implementation), at ``cpu_count``
  threads, each timed up to the frame encoder's input (``prepare_frames``: the compute dtype,
  channels-last); both give the same frames.

Throughput is steps per second summed over the processes; each figure is the faster of two
interleaved rounds' median step.

Usage: python benchmarks/finetune_step.py [--steps 12]
Last line: one JSON object (``ratio`` = side-by-side steps/s over one process's;
``ratio_shift`` = the peer's shift time over ours; ``steps_per_s_*``, ``shift_ms_*``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

L, SIZE, BATCH, SHIFT, PRESET, TASK = 30, 84, 32, 4, "small", "walker-walk"


def pad_and_crop(frames, pad: int, generator=None):
    """The peer shift: replicate-pad a float copy of every window, crop each at its offset."""
    import torch
    import torch.nn.functional as F

    B, L_, C, H, W = frames.shape
    padded = F.pad(frames.reshape(B, L_ * C, H, W).float(), (pad,) * 4, mode="replicate")
    offsets = torch.randint(0, 2 * pad + 1, (B, 2), generator=generator).tolist()
    out = torch.stack([padded[i, :, y : y + H, x : x + W] for i, (y, x) in enumerate(offsets)])
    return out.to(frames.dtype).reshape(B, L_, C, H, W)


def _batch(action_dim: int):
    import torch

    g = torch.Generator().manual_seed(0)
    return {
        "obs": torch.randint(0, 256, (BATCH, L, 3, SIZE, SIZE), dtype=torch.uint8, generator=g),
        "actions": torch.rand(BATCH, L, action_dim, generator=g) * 2 - 1,
        "action_mask": torch.ones(BATCH, action_dim),
        "timestep": torch.randint(0, 220, (BATCH,), generator=g),
    }


def step_worker(threads: int, steps: int) -> dict:
    """Median seconds of the recipe's BC step in this process, with ``threads`` threads."""
    import tempfile
    from pathlib import Path

    import torch
    from pretrain_step import _synthetic_dataset

    from smart_agents.checkpoint import CheckpointMeta
    from smart_agents.data.sampler import WindowDataset
    from smart_agents.model import ControlTransformer, ControlTransformerConfig
    from smart_agents.objectives import PolicyObjective
    from smart_agents.train import TrainConfig, Trainer

    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as root:
        path = _synthetic_dataset(Path(root), TASK, np.random.default_rng(0))
        dataset = WindowDataset([path], context_len=L, epoch_size=(steps + 2) * BATCH)
        cfg = ControlTransformerConfig.preset(
            PRESET, action_dim=dataset.layout.dim, policy_head="bc"
        )
        model = ControlTransformer(cfg)
        train = TrainConfig(
            out_dir=str(Path(root) / "out"),
            epochs=1,
            steps_per_epoch=steps + 2,
            batch_size=BATCH,
            num_workers=0,
            threads=threads,
        )
        meta = CheckpointMeta(model=cfg, action_layout=dataset.layout, tasks=[TASK])
        trainer = Trainer(model, PolicyObjective(shift=SHIFT), dataset, train, meta)
        batch = _batch(cfg.action_dim)
        times = []
        for _ in range(steps + 1):
            t0 = time.perf_counter()
            trainer.train_step(batch, 0.5)
            times.append(time.perf_counter() - t0)
    return {"step_s": float(np.median(times[1:])), "threads": threads}


def shift_worker(threads: int, repeats: int) -> dict:
    """Median milliseconds of ours and of the peer shift on one recipe batch."""
    import torch

    from smart_agents.allocator import reuse_freed_memory
    from smart_agents.model import prepare_frames
    from smart_agents.objectives import random_shift
    from smart_agents.precision import autocast_dtype

    torch.set_num_threads(threads)
    reuse_freed_memory()  # as the trainer runs it
    frames = _batch(1)["obs"]
    dtype = autocast_dtype("auto", torch.device("cpu"))

    def encoder_input(shift, generator):
        with torch.autocast("cpu", dtype=dtype or torch.float32, enabled=dtype is not None):
            return prepare_frames(shift(frames, SHIFT, generator))

    same = torch.equal(
        encoder_input(random_shift, torch.Generator().manual_seed(1)),
        encoder_input(pad_and_crop, torch.Generator().manual_seed(1)),
    )
    out: dict = {"same_frames": bool(same)}
    for name, fn in (("ours", random_shift), ("peer", pad_and_crop)):
        g, times = torch.Generator().manual_seed(0), []
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            encoder_input(fn, g)
            times.append(time.perf_counter() - t0)
        out[f"{name}_ms"] = 1000 * float(np.median(times[1:]))
    return out


def _start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, __file__, *args], stdout=subprocess.PIPE, text=True)


def _result(proc: subprocess.Popen) -> dict:
    out, _ = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"worker failed with exit status {proc.returncode}")
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=12)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--worker", choices=("step", "shift"), help=argparse.SUPPRESS)
    p.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker == "step":
        print(json.dumps(step_worker(args.threads, args.steps)))
        return
    if args.worker == "shift":
        print(json.dumps(shift_worker(args.threads, args.steps)))
        return

    cores = os.cpu_count() or 1
    one, side, shift = 0.0, 0.0, None
    for _ in range(args.rounds):
        r = _result(
            _start(["--worker", "step", "--threads", str(cores), "--steps", str(args.steps)])
        )
        one = max(one, 1.0 / r["step_s"])
        procs = [
            _start(["--worker", "step", "--threads", "1", "--steps", str(args.steps)])
            for _ in range(cores)
        ]
        side = max(side, sum(1.0 / _result(proc)["step_s"] for proc in procs))
        s = _result(
            _start(["--worker", "shift", "--threads", str(cores), "--steps", str(args.steps)])
        )
        if shift is None or s["ours_ms"] < shift["ours_ms"]:
            shift = s

    print(f"{'configuration':<34} {'steps/s':>8} {'s per 1000 steps':>17}")
    print(f"{f'one process, {cores} threads':<34} {one:8.2f} {1000 / one:17.0f}")
    print(f"{f'{cores} processes, 1 thread each':<34} {side:8.2f} {1000 / side:17.0f}")
    print(
        f"random shift, batch {BATCH}: ours {shift['ours_ms']:.1f} ms, "
        f"pad-and-crop {shift['peer_ms']:.1f} ms, same frames: {shift['same_frames']}"
    )
    summary = {
        "benchmark": "finetune_step",
        "cores": cores,
        "batch": BATCH,
        "preset": PRESET,
        "steps_per_s_one_process": round(one, 3),
        "steps_per_s_side_by_side": round(side, 3),
        "shift_ms_ours": round(shift["ours_ms"], 1),
        "shift_ms_peer": round(shift["peer_ms"], 1),
        "shift_same_frames": shift["same_frames"],
        "ratio_shift": round(shift["peer_ms"] / shift["ours_ms"], 2),
        "ratio": round(side / one, 2),
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()

"""A cell's ``results.json``: where it lies, how it is read (one validated schema) and the
facts the report and the runner's estimates take from the finished cells."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from smart_agents.checkpoint import CONFIG_NAME, read_config_json
from smart_agents.comparison.spec import CURVES, METHODS, RECIPE_ADDED, Run
from smart_agents.files import read_json_object
from smart_agents.finetune import RECIPE_FAMILY, Recipe

RESULTS = "results.json"
HELD_ASIDE = "held_aside.json"  # beside a grid cell's results: its policy's held-aside score


class ResultsError(ValueError):
    """A results file that is not one: truncated, empty, or another program's."""


# What every results.json holds (a cell's, or a learning curve's run's), and every score in it.
CELL_FIELDS: dict[str, type | tuple[type, ...]] = {
    "task": str,
    "method": str,
    "seed": int,
    "results": dict,
}
SCORE_FIELDS: dict[str, type | tuple[type, ...]] = {
    "mean": (int, float),
    "std": (int, float),
    "normalized_score": (int, float),
}


def _check_fields(value: Any, fields: dict[str, Any], path: Path, where: str) -> None:
    if not isinstance(value, dict):
        raise ResultsError(f"{path}: {where or 'the file'} is not a JSON object")
    for name, kind in fields.items():
        if name not in value:
            raise ResultsError(f"{path}: {where}{name!r} is missing")
        if isinstance(value[name], bool) or not isinstance(value[name], kind):
            raise ResultsError(f"{path}: {where}{name!r} is {value[name]!r}, of the wrong type")


def read_cell(path: str | Path) -> dict[str, Any]:
    """A results.json, checked against the schema: its task, method and seed, a score for its
    method, and for a learning curve's run a score at each budget. A file that is truncated,
    empty or foreign raises :class:`ResultsError` naming it."""
    path = Path(path)
    payload = read_json_object(
        path, ResultsError, ": a cell killed while it was written? delete it and run the cell again"
    )
    _check_fields(payload, CELL_FIELDS, path, "")
    if payload["method"] not in METHODS:
        raise ResultsError(f"{path}: unknown method {payload['method']!r}")
    if payload["method"] not in payload["results"]:
        raise ResultsError(f"{path}: 'results' has no score for {payload['method']!r}")
    _check_fields(payload["results"][payload["method"]], SCORE_FIELDS, path, "results: ")
    for budget, scores in payload.get("budgets", {}).items():
        for kind in ("eval", "held_aside"):
            if not isinstance(scores, dict) or kind not in scores:
                raise ResultsError(f"{path}: budget {budget} has no {kind!r} score")
            _check_fields(scores[kind], SCORE_FIELDS, path, f"budgets[{budget}].{kind}: ")
    return payload


def check_recipe(runs: Sequence[Run], recipe: Recipe, out: Path) -> None:
    """Raise if a finished cell of ``runs`` under ``out`` was made with another recipe: its
    scores would not be comparable with the new cells'."""
    asked = json.loads(json.dumps(dataclasses.asdict(recipe)))  # as results.json stores it
    for run in runs:
        done = run.folder(out) / RESULTS
        if not done.is_file():
            continue
        made = {**RECIPE_ADDED, **read_cell(done).get("recipe", {})}
        # A knob of another family's (Recipe field metadata) does not change the cell.
        differ = sorted(
            k
            for k in asked
            if RECIPE_FAMILY.get(k) in (None, METHODS[run.method].family)
            and made.get(k) != asked[k]
        )
        if differ:
            changes = ", ".join(f"{k} {made.get(k)!r} -> {asked[k]!r}" for k in differ)
            raise ValueError(
                f"{done} was made with another recipe ({changes}); a grid is one recipe: "
                "pass the recipe it was made with, or another --out"
            )


def training_record(checkpoint: Path) -> dict[str, Any]:
    """The ``training`` record of a checkpoint's ``config.json`` ({} if it has none)."""
    if not (checkpoint / CONFIG_NAME).is_file():
        return {}
    # Every learner's config.json has this record, whatever its format, so read the raw dict.
    return read_config_json(checkpoint)[0].get("training", {})


def training_seconds(checkpoint: Path) -> float | None:
    """The seconds a checkpoint's trainer trained, over every process that resumed it (None if
    its ``config.json`` does not say): what a cell cost, however often it was resumed."""
    return training_record(checkpoint).get("wall_time_s")


def read_results(out: Path) -> list[dict[str, Any]]:
    """Every grid cell's results.json payload under ``out``, in path order: the report's one
    read (:func:`read_cell`)."""
    return [read_cell(path) for path in sorted(out.glob(f"*/*/seed*/{RESULTS}"))]


def read_curves(out: Path) -> list[dict[str, Any]]:
    """Every learning curve run's results.json under ``out/curves/``, in path order."""
    return [read_cell(path) for path in sorted(out.glob(f"{CURVES}/steps*/*/*/seed*/{RESULTS}"))]


def read_held_aside(out: Path) -> dict[tuple[str, str, int], dict[str, Any]]:
    """{(task, method, seed): held_aside.json payload} of the grid cells scored held-aside."""
    found = {}
    for path in sorted(out.glob(f"*/*/seed*/{HELD_ASIDE}")):
        payload = read_json_object(path, ResultsError, ": delete it and score the cell again")
        if "held_aside" not in payload:
            raise ResultsError(f"{path}: no 'held_aside' score")
        _check_fields(payload["held_aside"], SCORE_FIELDS, path, "held_aside: ")
        found[(payload["task"], payload["method"], int(payload["seed"]))] = payload
    return found


def collect_results(results: list[dict[str, Any]]) -> dict[tuple[str, str], dict[int, float]]:
    """{(task, method): {seed: normalized score}} from the cells' payloads (:func:`read_results`)."""
    scores: dict[tuple[str, str], dict[int, float]] = {}
    for payload in results:
        r = payload["results"][payload["method"]]
        scores.setdefault((payload["task"], payload["method"]), {})[int(payload["seed"])] = float(
            r["normalized_score"]
        )
    return scores


def paired(
    scores: dict[tuple[str, str], dict[int, float]], task: str, method: str, other: str
) -> list[tuple[float, float]]:
    """(``method``'s score, ``other``'s) on each seed of ``task`` both have, in seed order: a
    grid part-way through compares methods on the same seeds only."""
    ours, theirs = scores.get((task, method), {}), scores.get((task, other), {})
    return [(ours[s], theirs[s]) for s in sorted(set(ours) & set(theirs))]


NOT_RECORDED = "not recorded"  # cells made before results.json kept their data and precision


def cell_minutes(results: list[dict[str, Any]]) -> dict[str, dict[str, list[float]]]:
    """{method: {precision: minutes of each finished cell}}, training and
    evaluation: what the cells still to run will cost, apart for each precision, because a CPU
    without native bf16 trains in fp32, more slowly."""
    minutes: dict[str, dict[str, list[float]]] = {}
    for payload in results:
        train_s = payload.get("train_wall_time_s")
        eval_s = payload["results"][payload["method"]].get("wall_time_s")
        if train_s is not None and eval_s is not None:
            precision = payload.get("precision") or NOT_RECORDED
            by_precision = minutes.setdefault(payload["method"], {})
            by_precision.setdefault(precision, []).append((train_s + eval_s) / 60)
    return minutes


def hours_left(
    runs: Sequence[Any], minutes: dict[str, dict[str, list[float]]], precision: str, jobs: int
) -> tuple[float, int]:
    """About how many hours ``runs`` (the cells without results) take in ``jobs`` processes,
    at their method's median minutes per finished cell in ``precision`` (else in any), and
    how many of them have no such figure yet (a method none of whose cells has finished;
    nor are the starts the grid pretrains counted)."""
    total, unknown = 0.0, 0
    for run in runs:
        by_precision = minutes.get(run.method, {})
        took = by_precision.get(precision) or [m for ms in by_precision.values() for m in ms]
        if took:
            # A learning curve's run costs its steps' share of a grid cell's (training rules).
            scale = run.steps / Recipe().steps if getattr(run, "steps", None) else 1.0
            total += float(np.median(took)) * scale
        else:
            unknown += 1
    return total / 60 / max(1, jobs), unknown

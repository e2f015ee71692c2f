"""The comparison table: every method evaluated on a task, against training from scratch.

Input: ``results.json`` files as :func:`smart_agents.evaluate.write_results_json` writes them,
``{"results": {method: EvalResult.to_dict()}, ...metadata}``, or such dicts, or single
``EvalResult.to_dict()`` dicts. A result needs ``task`` and ``returns`` (its per-episode
returns); everything else (mean, std, normalized score) is recomputed from those, so a table
never trusts a stale summary. Rows are the paper's metrics: return mean ± std, normalized score
(return / the task's expert score) and relative improvement over the "scratch" row,
``(method - scratch) / scratch``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from smart_agents.evaluate import EvalResult, comparison_rows, markdown_table

SCRATCH = "scratch"
Source = str | os.PathLike | Mapping[str, Any]


def _to_result(name: str, d: Mapping[str, Any], source: str) -> EvalResult:
    return EvalResult.from_dict(d, source=f"{source}: result {name!r}")


def load_results(sources: Iterable[Source | tuple[str, Source]]) -> dict[str, EvalResult]:
    """Method name -> result, from results.json paths or dicts, in the order given.

    A ``(name, source)`` pair renames the one result that ``source`` holds (for files written
    by ``smart-agents evaluate``, which name their result by the checkpoint). A method name may
    appear once per task; two results with the same name and task raise.
    """
    out: dict[str, EvalResult] = {}
    for item in sources:
        label, src = item if isinstance(item, tuple) else (None, item)
        if isinstance(src, Mapping):
            raw, where = dict(src), "<dict>"
        else:
            where = os.fspath(src)
            raw = json.loads(Path(src).read_text())
        entries = raw["results"] if "results" in raw else {raw.get("method", where): raw}
        if label is not None:
            if len(entries) != 1:
                raise ValueError(f"{where}: holds {len(entries)} results; NAME=PATH needs one")
            entries = {label: next(iter(entries.values()))}
        for name, d in entries.items():
            result = _to_result(name, d, where)
            key = f"{name}\0{result.task}"
            if key in out:
                raise ValueError(f"{where}: a second result for {name!r} on {result.task}")
            out[key] = result
    return out


def comparison_table(
    results: Iterable[Source | tuple[str, Source]] | Mapping[str, EvalResult],
    scratch: str | None = SCRATCH,
    task: str | None = None,
) -> str:
    """Markdown comparison of every method on each task: one headed table per task.

    ``scratch`` names the baseline row of the relative improvement (case-insensitive); tasks
    without it show "-" there.
    """
    if isinstance(results, Mapping):
        loaded = {f"{n}\0{r.task}": r for n, r in results.items()}
    else:
        loaded = load_results(results)
    by_task: dict[str, dict[str, EvalResult]] = {}
    for key, result in loaded.items():
        name = key.split("\0", 1)[0]
        if task is None or result.task == task:
            by_task.setdefault(result.task, {})[name] = result
    if not by_task:
        raise ValueError("no results" + ("" if task is None else f" for task {task!r}"))
    sections = []
    for t, methods in by_task.items():
        base = next((n for n in methods if scratch and n.lower() == scratch.lower()), None)
        table = markdown_table(comparison_rows(methods, scratch=base))
        episodes = sorted({r.n_episodes for r in methods.values()})
        heading = f"**{t}** ({'/'.join(map(str, episodes))} evaluation episodes)"
        sections.append(f"{heading}\n\n{table}")
    return "\n\n".join(sections)


__all__ = ["comparison_table", "load_results"]

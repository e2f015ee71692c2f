"""The comparison grid: one cell end to end, resuming by skipping, and the report."""

from __future__ import annotations

import json

import pytest
from data_helpers import write_synthetic

from smart_agents.comparison import (
    RESULTS,
    Recipe,
    Run,
    collect_results,
    grid,
    report,
    run_grid,
    summarize,
)


def _fake_result(out, task, method, seed, score):
    folder = Run(task, method, seed).folder(out)
    folder.mkdir(parents=True)
    payload = {
        "results": {method: {"mean": score * 1000, "std": 1.0, "normalized_score": score}},
        "task": task,
        "method": method,
        "seed": seed,
    }
    (folder / RESULTS).write_text(json.dumps(payload))


def test_report_gives_seed_means_and_the_improvement_over_scratch(tmp_path):
    for seed, (s, p) in enumerate([(0.4, 0.5), (0.6, 0.7), (0.5, 0.6)]):
        _fake_result(tmp_path, "walker-walk", "bc-scratch", seed, s)
        _fake_result(tmp_path, "walker-walk", "bc-smart-exploratory", seed, p)
    _fake_result(tmp_path, "finger-spin", "bc-scratch", 0, 0.5)
    _fake_result(tmp_path, "finger-spin", "bc-smart-exploratory", 0, 0.4)
    rows = {(r["task"], r["method"]): r for r in summarize(collect_results(tmp_path))}
    walker = rows[("walker-walk", "bc-smart-exploratory")]
    assert walker["mean"] == pytest.approx(0.6) and walker["seeds"] == [0, 1, 2]
    assert walker["relative_improvement"] == pytest.approx(0.2)
    assert rows[("finger-spin", "bc-smart-exploratory")]["relative_improvement"] == pytest.approx(
        -0.2
    )
    assert rows[("walker-walk", "bc-scratch")]["relative_improvement"] is None
    table = report(tmp_path).read_text()
    assert "0.600 ± 0.082 (+20%)" in table and "[1]" in table
    assert "beats Scratch on 1 of 2 tasks, mean relative improvement +0.0%" in table
    assert (tmp_path / "paper_table.png").stat().st_size > 0


def test_grid_rejects_unknown_methods():
    assert len(grid(["walker-walk"], ["bc-scratch"], [0, 1])) == 2
    with pytest.raises(ValueError, match="unknown method"):
        grid(["walker-walk"], ["bc-magic"], [0])


def test_a_cell_trains_evaluates_its_last_checkpoint_and_is_skipped_when_done(tmp_path, capsys):
    data = tmp_path / "data"
    write_synthetic(data / "demos" / "cartpole-balance", "cartpole-balance", [40, 40], size=84)
    recipe = Recipe(steps=2, batch_size=2, episodes=1, overrides={"num_workers": 0, "threads": 1})
    runs = grid(["cartpole-balance"], ["bc-scratch"], [0])
    run_grid(runs, recipe, data, tmp_path / "results")
    payload = json.loads((runs[0].folder(tmp_path / "results") / RESULTS).read_text())
    r = payload["results"]["bc-scratch"]
    assert r["n_episodes"] == 1 and payload["checkpoint"].endswith("last")
    assert payload["recipe"]["steps"] == 2
    capsys.readouterr()
    run_grid(runs, recipe, data, tmp_path / "results")
    assert "done" in capsys.readouterr().out

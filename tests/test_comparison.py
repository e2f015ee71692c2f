"""The comparison grid: cells of every learner end to end, the starts it pretrains once,
resuming by skipping, and the report."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from data_helpers import write_synthetic
from safetensors.torch import load_file

from smart_agents import SMARTPolicy
from smart_agents import zoo as zoo_registry
from smart_agents.catalog import PAPER_PRETRAIN_TASKS, PAPER_TASKS, get_task
from smart_agents.comparison.report import (
    CARD_SECTION,
    report,
    role_groups,
    summarize,
    update_model_cards,
)
from smart_agents.comparison.results import RESULTS, collect_results, read_results
from smart_agents.comparison.run import _worker_pool, missing_input, run_grid
from smart_agents.comparison.spec import (
    GRID_SEEDS,
    METHODS,
    GridConfig,
    Method,
    Run,
    grid,
    zoo_policy_name,
)
from smart_agents.comparison.starts import PRETRAINED
from smart_agents.data import layout
from smart_agents.files import exclusive_lock
from smart_agents.finetune import Recipe
from smart_agents.resources import zoo_dir

TINY = 36  # the smallest frame the CNN takes
QUICK = {"num_workers": 0, "threads": 1}


def _fake_result(out, task, method, seed, score, minutes=10.0, **recorded):
    folder = Run(task, method, seed).folder(out)
    folder.mkdir(parents=True)
    result = {"mean": score * 1000, "std": 1.0, "normalized_score": score, "wall_time_s": 60.0}
    payload = {
        "results": {method: result},
        "task": task,
        "method": method,
        "seed": seed,
        "train_wall_time_s": minutes * 60 - 60.0,
    }
    payload.update(recorded)
    (folder / RESULTS).write_text(json.dumps(payload))


def test_the_report_counts_the_cells_whose_data_is_not_the_one_its_card_describes(tmp_path):
    cards = tmp_path / "cards"
    cards.mkdir()
    (cards / "expert-demos-walker-walk.json").write_text(json.dumps({"meta_sha256": "aa"}))
    out = tmp_path / "results"
    _fake_result(out, "walker-walk", "bc-scratch", 0, 0.4)  # made before cells recorded it
    _fake_result(out, "walker-walk", "bc-scratch", 1, 0.4, dataset_sha256="aa", precision="fp32")
    _fake_result(
        out, "walker-walk", "bc-smart-exploratory", 1, 0.5, dataset_sha256="bb", precision="fp32"
    )
    _fake_result(out, "finger-spin", "rtg-scratch", 0, 0.1, dataset_sha256="cc")  # no card
    _fake_result(out, "finger-spin", "bc-scratch", 0, 0.4, minutes=20.0, precision="fp32")
    table = report(out, cards=cards).read_text()
    # Minutes per cell, apart for each precision: fp32 cells 10 and 20, one unrecorded of 10.
    assert "| bc-scratch | 3 | 30 | 15.0 fp32; 10.0 not recorded |" in table
    data = table.split("## Data", 1)[1]
    assert "| bc | 1 | 1 (walker-walk) | 2 | 3 fp32, 1 not recorded |" in data
    assert "| rtg | 0 | 1 (finger-spin) | 0 | 1 not recorded |" in data


def test_report_gives_seed_means_and_the_improvement_over_scratch(tmp_path):
    for seed, (s, p) in enumerate([(0.4, 0.5), (0.6, 0.7), (0.5, 0.6)]):
        _fake_result(tmp_path, "walker-walk", "bc-scratch", seed, s)
        _fake_result(tmp_path, "walker-walk", "bc-smart-exploratory", seed, p)
    for seed, score in enumerate([0.5, 0.6, 0.55]):
        _fake_result(tmp_path, "walker-walk", "bc-smart-random", seed, score)
    _fake_result(tmp_path, "finger-spin", "bc-scratch", 0, 0.5, minutes=30.0)
    _fake_result(tmp_path, "finger-spin", "bc-smart-random", 1, 0.9)
    _fake_result(tmp_path, "finger-spin", "bc-smart-exploratory", 0, 0.4)
    rows = {(r["task"], r["method"]): r for r in summarize(collect_results(read_results(tmp_path)))}
    walker = rows[("walker-walk", "bc-smart-exploratory")]
    assert walker["mean"] == pytest.approx(0.6) and walker["seeds"] == [0, 1, 2]
    assert walker["relative_improvement"] == pytest.approx(0.2)
    assert rows[("finger-spin", "bc-smart-exploratory")]["relative_improvement"] == pytest.approx(
        -0.2
    )
    assert rows[("walker-walk", "bc-scratch")]["relative_improvement"] is None
    # Part-way through, a method is compared with Scratch on the seeds both have.
    _fake_result(tmp_path, "finger-spin", "bc-scratch", 1, 0.1)
    _fake_result(tmp_path, "cheetah-run", "bc-smart-exploratory", 0, 0.5)
    _fake_result(tmp_path, "cheetah-run", "bc-scratch", 1, 0.1)
    rows = {(r["task"], r["method"]): r for r in summarize(collect_results(read_results(tmp_path)))}
    assert rows[("finger-spin", "bc-smart-exploratory")]["relative_improvement"] == pytest.approx(
        -0.2
    )
    assert rows[("cheetah-run", "bc-smart-exploratory")]["relative_improvement"] is None
    shutil.rmtree(Run("finger-spin", "bc-scratch", 1).folder(tmp_path))
    shutil.rmtree(tmp_path / "cheetah-run")
    table = report(tmp_path).read_text()
    assert "0.600 ± 0.100 (+20%)" in table
    assert "| finger-spin | 0.500 [1] | 0.400 (-20%) [1] |" in table  # no spread from one seed
    # walker-walk wins on all three seeds, finger-spin loses its one.
    assert "beats Scratch on 1 of 2 tasks (on 3 of 4 task-seed pairs), mean relative" in table
    assert "mean relative improvement +0.0%" in table
    # 1 win of 2 tasks is short of 8 of 10 (scaled: 1.6 of 2), and +0% of +20%
    assert "bc-smart-exploratory beats Scratch on 1 of 2 tasks, mean +0.0%" in table
    assert "**missed**" in table and "not complete" in table
    assert "some cells have only 1 of the 3 seeds so far" in table  # finger-spin's
    # On the task-seed pairs both have: finger-spin's seed 1 has no smart-exploratory to match.
    assert "is 0.92x bc-smart-exploratory's on 1 tasks (3 task-seed pairs)" in table
    # What the table rests on: 12 cells, of 30 per BC method over the ten tasks and 3 seeds.
    # and the median minutes of a finished cell (training and evaluation): 10, 10, 10 and 30.
    assert "| bc-scratch | 4 | 30 | 10.0 not recorded |" in table
    assert "| bc-smart-random | 4 | 30 | 10.0 not recorded |" in table
    assert "| bc-dt | 0 | 12 | - |" in table and "12 of the grid's 198 cells have results" in table
    assert (tmp_path / "paper_table.png").stat().st_size > 0
    # The pretrained checkpoints' cards get their measured results, once however often rerun.
    card = tmp_path / "zoo" / "smart-exploratory" / "README.md"
    card.parent.mkdir(parents=True)
    card.write_text("# smart-exploratory\n\n## Data\n\nsome data\n")
    rows = summarize(collect_results(read_results(tmp_path)))
    for _ in range(2):
        assert update_model_cards(rows, tmp_path / "zoo") == [card]
    text = card.read_text()
    assert text.count(CARD_SECTION) == 1 and "## Data\n\nsome data" in text
    assert "| walker-walk | 0.500 ± 0.100 | 0.600 ± 0.100 (+20%) |" in text


def test_methods_run_on_some_tasks_are_also_compared_on_the_tasks_every_column_has(tmp_path):
    for task, scratch, dt in (("walker-walk", 0.2, 0.4), ("finger-spin", 0.6, None)):
        _fake_result(tmp_path, task, "bc-scratch", 0, scratch)
        if dt is not None:  # a baseline run on some tasks only
            _fake_result(tmp_path, task, "bc-dt", 0, dt)
    table = report(tmp_path).read_text()
    assert "| **mean (tasks)** | 0.400 (2) | 0.400 (1) |" in table
    assert "| **mean (1 task every column has)** | 0.200 | 0.400 |" in table
    _fake_result(tmp_path, "finger-spin", "bc-dt", 0, 0.5)
    assert "every column has" not in report(tmp_path).read_text()  # nothing more to say


def test_the_report_explains_seed_counts_only_while_some_cell_lacks_seeds(tmp_path):
    for seed in GRID_SEEDS:
        _fake_result(tmp_path, "walker-walk", "bc-scratch", seed, 0.2)
        _fake_result(tmp_path, "walker-walk", "bc-smart-exploratory", seed, 0.4)
    table = report(tmp_path).read_text()
    per_task = table.split("## BC from", 1)[1].split("##", 1)[0]
    assert "seeds so far" not in table and "] |" not in per_task
    shutil.rmtree(Run("walker-walk", "bc-scratch", GRID_SEEDS[-1]).folder(tmp_path))
    table = report(tmp_path).read_text()
    assert "[n]: only n seeds so far." in table and f"[{len(GRID_SEEDS) - 1}] |" in table


def test_the_grid_says_how_long_its_cells_left_take_at_the_finished_ones_median(tmp_path):
    from smart_agents.comparison.cli import _work_left
    from smart_agents.comparison.results import hours_left

    minutes = {"bc-scratch": {"fp32": [20.0, 30.0, 100.0], "bf16": [10.0]}, "rtg-scratch": {}}
    left = [Run("walker-walk", "bc-scratch", 2), Run("finger-spin", "bc-scratch", 2)]
    # The median in this CPU's precision, else in any; two processes share the work.
    assert hours_left(left, minutes, "fp32", jobs=2) == (0.5, 0)
    assert hours_left(left, minutes, "bf16", jobs=1) == (pytest.approx(20 / 60), 0)
    assert hours_left(left, {"bc-scratch": {"bf16": [10.0, 20.0]}}, "fp32", 1)[0] == 0.5
    assert hours_left([Run("walker-walk", "rtg-scratch", 0)], minutes, "fp32", 1) == (0.0, 1)

    cfg = _tiny_grid(tmp_path)
    _fake_result(cfg.out, "walker-walk", "bc-scratch", 0, 0.4, minutes=30.0)
    runs = grid(["walker-walk", "finger-spin"], ["bc-scratch", "bc-dt"], [0])
    line = _work_left(runs, cfg, jobs=1)
    assert line.startswith("3 of 4 cells left: about 0.5 h in 1 process(es)")
    assert line.endswith(
        "not counting 2 cells of methods with none finished yet or the 1 start(s) the grid "
        "pretrains"
    )
    assert _work_left(runs[:1], cfg, jobs=1) == "1 of 1 cells have results: nothing left to run"
    # No finished cell of any method left: no made-up "0.0 h".
    assert _work_left(grid(["walker-walk"], ["bc-dt"], [0]), cfg, jobs=1) == (
        "1 of 1 cells left: no estimate yet, as none of their methods has a finished cell; "
        "the grid pretrains 1 start(s)"
    )


def test_report_only_names_the_model_cards_it_rewrote_from_the_working_directory(
    tmp_path, monkeypatch, capsys
):
    from smart_agents.cli import main

    for seed in (0, 1):
        _fake_result(tmp_path / "results", "walker-walk", "bc-scratch", seed, 0.4)
        _fake_result(tmp_path / "results", "walker-walk", "bc-smart-exploratory", seed, 0.5)
    card = tmp_path / "zoo" / "smart-exploratory" / "README.md"
    card.parent.mkdir(parents=True)
    card.write_text("# smart-exploratory\n")
    monkeypatch.chdir(tmp_path)
    zoo = str(tmp_path / "zoo")  # absolute, as the package zoo's is
    assert main(["paper-table", "--out", "results", "--report-only", "--zoo", zoo]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines == [
        "report: results/paper_table.md",
        "model card: zoo/smart-exploratory/README.md",
    ]
    assert CARD_SECTION in card.read_text()


def test_the_grid_goes_seed_by_seed_and_runs_baselines_only_on_their_tasks():
    runs = grid(["walker-walk", "cartpole-balance"], ["bc-scratch", "bc-dt"], [0, 1])
    assert [(r.seed, r.task, r.method) for r in runs] == [
        (0, "walker-walk", "bc-scratch"),
        (0, "walker-walk", "bc-dt"),
        (0, "cartpole-balance", "bc-scratch"),
        (1, "walker-walk", "bc-scratch"),
        (1, "walker-walk", "bc-dt"),
        (1, "cartpole-balance", "bc-scratch"),
    ]
    with pytest.raises(ValueError, match="unknown method"):
        grid(["walker-walk"], ["bc-magic"], [0])


def _cartpole_balance_grid(tmp_path) -> tuple[Recipe, GridConfig]:
    """A grid whose only data is cartpole-balance's demos, and a two-step recipe."""
    write_synthetic(
        tmp_path / "data" / "demos" / "cartpole-balance", "cartpole-balance", [40, 40], size=84
    )
    recipe = Recipe(steps=2, batch_size=2, episodes=1, overrides=QUICK)
    return recipe, GridConfig(tmp_path / "data", tmp_path / "results", tmp_path / "runs")


def test_a_cell_trains_evaluates_its_last_checkpoint_and_is_skipped_when_done(tmp_path, capsys):
    recipe, cfg = _cartpole_balance_grid(tmp_path)
    runs = grid(["cartpole-balance"], ["bc-scratch"], [0])
    run_grid(runs, recipe, cfg)
    payload = json.loads((runs[0].folder(cfg.out) / RESULTS).read_text())
    r = payload["results"]["bc-scratch"]
    assert r["n_episodes"] == 1 and payload["checkpoint"].endswith("last")
    assert payload["recipe"]["steps"] == 2 and payload["start"] == "smart-exploratory"
    assert not list(cfg.out.rglob("*.safetensors"))  # training state stays under runs/
    trained = json.loads(Path(payload["checkpoint"], "config.json").read_text())["training"]
    assert payload["train_wall_time_s"] == trained["wall_time_s"] > 0
    meta = cfg.data / "demos" / "cartpole-balance" / "meta.json"
    assert payload["dataset_sha256"] == hashlib.sha256(meta.read_bytes()).hexdigest()
    assert payload["precision"] == trained["precision"] in ("bfloat16", "fp32")
    capsys.readouterr()
    run_grid(runs, recipe, cfg)
    assert "done" in capsys.readouterr().out
    # Scored again from its finished run (no results.json): the cost is still its training's.
    (runs[0].folder(cfg.out) / RESULTS).unlink()
    run_grid(runs, recipe, cfg)
    again = json.loads((runs[0].folder(cfg.out) / RESULTS).read_text())
    assert again["train_wall_time_s"] == payload["train_wall_time_s"]
    returns = [p["results"]["bc-scratch"]["returns"] for p in (payload, again)]
    assert returns[0] == returns[1]  # the same weights on the same episodes
    # Another recipe over the same results would mix two recipes in one table.
    with pytest.raises(ValueError, match=r"another recipe \(steps 2 -> 3\)"):
        run_grid(runs, dataclasses.replace(recipe, steps=3), cfg)


def test_a_grid_trains_and_scores_its_cells_in_the_precision_it_names(tmp_path, monkeypatch):
    """On a CPU with native bf16 the learners' default is bf16; a grid whose other cells were
    made in fp32 names it, and both training and scoring follow."""
    import smart_agents.baselines.cli as baselines_cli
    import smart_agents.precision as precision

    monkeypatch.setattr(precision, "cpu_supports_bf16", lambda: True)
    load = baselines_cli.load_any_policy
    scored_in: list[str] = []

    def load_and_note(*args, **kwargs):
        policy = load(*args, **kwargs)
        scored_in.append(policy.precision)
        return policy

    monkeypatch.setattr(baselines_cli, "load_any_policy", load_and_note)
    recipe, default = _cartpole_balance_grid(tmp_path)
    named = dataclasses.replace(
        default, out=tmp_path / "fp32", runs=tmp_path / "fp32-runs", precision="fp32"
    )
    runs = grid(["cartpole-balance"], ["bc-scratch"], [0])
    for cfg in (default, named):
        run_grid(runs, recipe, cfg)
    trained = [read_results(cfg.out)[0]["precision"] for cfg in (default, named)]
    assert trained == ["bfloat16", "fp32"] and scored_in == ["bf16", "fp32"]


def test_a_cell_another_process_is_running_is_passed_over(tmp_path, capsys):
    recipe, cfg = _cartpole_balance_grid(tmp_path)
    runs = grid(["cartpole-balance"], ["bc-scratch"], [0])
    lock = runs[0].folder(cfg.runs).with_suffix(".lock")
    with exclusive_lock(lock) as held:  # (flock: a second open file conflicts, as in a process)
        assert held
        run_grid(runs, recipe, cfg)
        assert "running in another process" in capsys.readouterr().out
        assert not (runs[0].folder(cfg.out) / RESULTS).exists()
    run_grid(runs, recipe, cfg)
    assert (runs[0].folder(cfg.out) / RESULTS).is_file()


def test_jobs_share_one_grid_between_processes(tmp_path, capfd):
    from smart_agents.comparison.run import run_grid_in_processes

    recipe, cfg = _cartpole_balance_grid(tmp_path)
    runs = grid(["cartpole-balance"], ["bc-scratch"], [0, 1])
    assert run_grid_in_processes(runs, recipe, cfg, jobs=2) == []
    lines = capfd.readouterr().out.splitlines()  # the processes' lines, one per cell run
    for seed in (0, 1):
        assert sum(f"bc-scratch seed {seed}: return" in line for line in lines) == 1
    payloads = [json.loads((run.folder(cfg.out) / RESULTS).read_text()) for run in runs]
    assert [p["seed"] for p in payloads] == [0, 1]
    # Each cell ran once, in one of the two processes: their progress bars are in their logs.
    logs = [(cfg.runs / f"worker{i}.log").read_text() for i in range(2)]
    assert sum(log.count("train:   0%") for log in logs) == 2
    # Run again, every cell is done: each says so once, not once per process.
    assert run_grid_in_processes(runs, recipe, cfg, jobs=2) == []
    assert capfd.readouterr().out.count(": done") == 2


def test_a_cell_whose_start_another_process_pretrains_is_passed_over_and_retried(
    tmp_path, capsys, monkeypatch
):
    monkeypatch.setitem(METHODS, "bc-acl-anywhere", Method("bc", "acl-exploratory"))
    recipe, cfg = _cartpole_balance_grid(tmp_path)
    runs = grid(["cartpole-balance"], ["bc-acl-anywhere", "bc-scratch"], [0])
    with exclusive_lock(cfg.runs / "pretrained" / "acl-exploratory.lock") as held:
        assert held
        left = run_grid(runs, recipe, cfg)
    out = capsys.readouterr().out
    # Passed over, Scratch ran, then tried once more before the grid leaves it to its owner.
    assert out.count("its start acl-exploratory is being pretrained in another process") == 2
    assert left == [runs[0]]
    assert (runs[1].folder(cfg.out) / RESULTS).is_file()
    assert not (runs[0].folder(cfg.out) / RESULTS).exists()


def test_rtg_cells_finetune_a_return_conditioned_head_on_sampled_replay(tmp_path):
    task = "cartpole-balance"
    cfg = GridConfig(tmp_path / "data", tmp_path / "results", tmp_path / "runs")
    write_synthetic(layout.downstream(cfg.data, "rtg", task), task, [40, 40], size=84)
    recipe = Recipe(steps=2, batch_size=2, episodes=1, holdout=0.5, val_every=1, overrides=QUICK)
    runs = grid([task], ["rtg-scratch", "rtg-smart-exploratory"], [0])
    run_grid(runs, recipe, cfg)
    for method in ("rtg-scratch", "rtg-smart-exploratory"):
        payload = json.loads(Run(task, method, 0).folder(cfg.out).joinpath(RESULTS).read_text())
        policy = SMARTPolicy.from_pretrained(payload["checkpoint"])
        assert policy.model.config.policy_head == "rtg" and policy.task == task
        # Returns scaled by the task's expert score, and each episode asks for that score.
        expert = get_task(task).expert_score
        assert policy.model.config.rtg_scale == expert and policy.target_return == expert
        # The recipe keeps the last step's weights, whatever the validation loss did.
        assert payload["recipe"]["keep"] == "last" == Recipe().keep
        assert policy.meta.training["weights_from_step"] == 2
        assert policy.model.config.rtg_layers == recipe.rtg_layers
    table = report(cfg.out).read_text()
    assert "## RTG from Sampled Replay" in table and "| rtg-scratch | 1 | 30 |" in table
    with pytest.raises(ValueError, match=r"another recipe \(keep 'last' -> 'best-val'\)"):
        run_grid(runs, dataclasses.replace(recipe, keep="best-val"), cfg)
    with pytest.raises(ValueError, match="Recipe.keep must be one of"):
        Recipe(keep="first")


def test_a_recipe_knob_of_one_family_does_not_change_the_others_cells(tmp_path):
    """Cells finished before ``rtg_layers`` existed were made with its default; changing it
    changes the RTG cells only."""
    from smart_agents.comparison.results import check_recipe

    runs = [Run("walker-walk", "bc-scratch", 0), Run("walker-walk", "rtg-scratch", 0)]
    old = {k: v for k, v in dataclasses.asdict(Recipe()).items() if k != "rtg_layers"}
    for run in runs:
        run.folder(tmp_path).mkdir(parents=True)
        score = {"mean": 1.0, "std": 0.0, "normalized_score": 0.001}
        cell = {"task": run.task, "method": run.method, "seed": run.seed, "recipe": old}
        cell["results"] = {run.method: score}
        run.folder(tmp_path).joinpath(RESULTS).write_text(json.dumps(cell))
    check_recipe(runs, Recipe(rtg_layers=1), tmp_path)
    check_recipe(runs[:1], Recipe(rtg_layers=2), tmp_path)
    with pytest.raises(ValueError, match=r"rtg-scratch.*another recipe \(rtg_layers 1 -> 2\)"):
        check_recipe(runs, Recipe(rtg_layers=2), tmp_path)


def test_a_cell_whose_inputs_are_not_made_yet_waits_and_the_rest_run(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(METHODS, "bc-smart-nowhere", Method("bc", "smart-nowhere"))
    recipe, cfg = _cartpole_balance_grid(tmp_path)
    runs = grid(["walker-walk", "cartpole-balance"], ["bc-scratch", "bc-smart-nowhere"], [0])
    run_grid(runs, recipe, cfg)
    out = capsys.readouterr().out
    assert "waits for " + str(cfg.data / "demos" / "walker-walk") in out
    assert "waits for the zoo checkpoint smart-nowhere" in out
    done = [p.relative_to(cfg.out).parts[:2] for p in cfg.out.rglob(RESULTS)]
    assert done == [("cartpole-balance", "bc-scratch")]


def test_a_cell_whose_start_is_not_pretrained_waits_for_the_starts_data(tmp_path):
    task = "cartpole-swingup"
    write_synthetic(tmp_path / "data" / "demos" / task, task, [40], size=84)
    cfg = GridConfig(tmp_path / "data", tmp_path / "results", tmp_path / "runs")
    single = cfg.data / "exploratory-single" / task
    missing = missing_input(Run(task, "bc-ct-single", 0), cfg)
    assert missing.startswith(f"{single}: no finished single-task Exploratory data")
    missing = missing_input(Run(task, "bc-acl", 0), cfg)
    assert missing.startswith("missing or unfinished exploratory datasets")
    # Once the start is pretrained, its data is no longer needed.
    kept = cfg.out / PRETRAINED / f"ct-single-{task}"
    kept.mkdir(parents=True)
    (kept / "config.json").write_text("{}")
    assert missing_input(Run(task, "bc-ct-single", 0), cfg) is None


def test_the_seed_0_pretrained_bc_cell_becomes_the_tasks_zoo_policy(tmp_path, monkeypatch):
    """(Only that cell: the other cells' tests publish to no zoo, ``GridConfig.zoo=None``.)"""
    zoo = tmp_path / "zoo"
    zoo.mkdir()
    shutil.copytree(zoo_dir() / "smart-exploratory", zoo / "smart-exploratory")
    entry = zoo_registry.get("smart-exploratory")
    zoo_registry.register(
        "smart-exploratory", zoo / "smart-exploratory", entry.description, zoo_dir=zoo
    )
    monkeypatch.setenv(zoo_registry.ZOO_ENV, str(zoo))
    data = tmp_path / "data"
    task = "cartpole-balance"
    write_synthetic(data / "demos" / task, task, [40, 40], size=84)
    cfg = GridConfig(data, tmp_path / "results", tmp_path / "runs", zoo=zoo)
    recipe = Recipe(steps=2, batch_size=2, episodes=1, overrides=QUICK)
    run_grid(grid([task], ["bc-smart-exploratory"], [0]), recipe, cfg, progress=False)
    policy = SMARTPolicy.from_pretrained("smart-exploratory", task=task)
    assert policy.source.endswith(zoo_policy_name(task)) and policy.task == task
    assert "normalised score" in (zoo / zoo_policy_name(task) / "README.md").read_text()
    # Stored in bf16 (half the bytes), loaded back as float32 weights equal to the stored ones.
    stored = load_file(zoo / zoo_policy_name(task) / "model.safetensors")
    assert {v.dtype for v in stored.values() if v.is_floating_point()} == {torch.bfloat16}
    loaded = policy.model.state_dict()
    assert all(loaded[k].dtype == torch.float32 for k in stored if stored[k].is_floating_point())
    assert all(torch.equal(loaded[k], v.to(loaded[k].dtype)) for k, v in stored.items())


def _tiny_grid(tmp_path, **pretrain) -> GridConfig:
    return GridConfig(
        tmp_path / "data",
        tmp_path / "results",
        tmp_path / "runs",
        pretrain_preset="tiny",
        pretrain_overrides={"batch_size": 4, **QUICK},
        **pretrain,
    )


def test_a_start_the_grid_pretrains_is_made_once_and_kept_with_the_results(tmp_path, monkeypatch):
    from smart_agents import pretrain as pretrain_module

    cfg = _tiny_grid(tmp_path, pretrain_steps=50)  # CT-single: a fifth of it, 10 steps
    task = "cartpole-swingup"
    write_synthetic(layout.single_task(cfg.data, task), task, [40, 40, 40], size=TINY)
    write_synthetic(layout.downstream(cfg.data, "bc", task), task, [40, 40], size=TINY)
    calls = []
    real = pretrain_module.pretrain
    monkeypatch.setattr(
        pretrain_module, "pretrain", lambda c, **kw: calls.append(c) or real(c, **kw)
    )
    recipe = Recipe(steps=2, batch_size=2, episodes=1, holdout=0.5, val_every=1, overrides=QUICK)
    run_grid(grid([task], ["bc-ct-single"], [0, 1]), recipe, cfg, progress=False)
    assert len(calls) == 1  # the second seed reuses the start
    assert calls[0].train.steps_per_epoch * calls[0].train.epochs == 10
    kept = cfg.out / PRETRAINED / f"ct-single-{task}"
    assert json.loads((kept / "config.json").read_text())["tasks"] == [task]
    payload = json.loads(Run(task, "bc-ct-single", 1).folder(cfg.out).joinpath(RESULTS).read_text())
    assert payload["start"] == "ct-single" and len(payload["curve"]["val_loss"]) == 2
    table = report(cfg.out).read_text()
    assert "## BC from 20 expert episodes" in table and "bc-ct-single" in table
    assert (cfg.out / "finetuning_curves.png").stat().st_size > 0


def test_a_start_pretrained_partly_on_one_machine_goes_on_from_its_saved_state_on_another(
    tmp_path, monkeypatch, capsys
):
    from smart_agents.cli import main
    from smart_agents.comparison.starts import PARTIAL, save_partial_starts, start_checkpoint
    from smart_agents.train import Trainer

    task, method = "cartpole-swingup", METHODS["bc-ct-single"]
    name = f"ct-single-{task}"

    def machine(root):  # pretraining resumes from its state every 3 of its 10 steps
        cfg = dataclasses.replace(
            _tiny_grid(root, pretrain_steps=50),
            pretrain_overrides={"batch_size": 4, "checkpoint_every": 3, "log_every": 1, **QUICK},
        )
        write_synthetic(layout.single_task(cfg.data, task), task, [40, 40, 40], size=TINY)
        return cfg

    whole = machine(tmp_path / "whole")
    expected = load_file(str(Path(start_checkpoint(method, task, whole)) / "model.safetensors"))

    first = machine(tmp_path / "first")
    should_stop = Trainer._should_stop

    def stopped_at_step_7(self):  # as a SIGTERM there would: save, then stop
        if self.step == 7:
            self._stop_signal = signal.SIGTERM
        return should_stop(self)

    monkeypatch.setattr(Trainer, "_should_stop", stopped_at_step_7)
    with pytest.raises(KeyboardInterrupt):
        start_checkpoint(method, task, first)
    monkeypatch.undo()
    capsys.readouterr()
    where = ["--out", str(first.out), "--runs", str(first.runs), "--data", str(first.data)]
    assert main(["paper-table", *where, "--save-state"]) == 0
    partial = first.out / PRETRAINED / f"{name}{PARTIAL}"
    assert capsys.readouterr().out == f"{name}: state at step 7 in {partial}\n"

    # Another machine: the results (with the saved state) and the data, no runs/.
    second = machine(tmp_path / "second")
    shutil.copytree(first.out, second.out)
    kept = Path(start_checkpoint(method, task, second))
    got = load_file(str(kept / "model.safetensors"))
    assert got.keys() == expected.keys()
    assert all(torch.equal(got[k], expected[k]) for k in expected)
    steps = [row.split(",")[0] for row in (second.runs / PRETRAINED / name / "log.csv").open()]
    assert steps[1:] == [str(float(s)) for s in range(1, 11)]  # the log is whole, each step once
    assert not (second.out / PRETRAINED / f"{name}{PARTIAL}").exists()
    assert partial.is_dir() and save_partial_starts(second) == []  # nothing left in progress


def test_a_start_without_its_data_waits_and_says_which_command_makes_it(tmp_path, capsys):
    cfg = _tiny_grid(tmp_path)
    task = "walker-walk"
    write_synthetic(layout.downstream(cfg.data, "bc", task), task, [40, 40], size=TINY)
    runs = grid([task], ["bc-ct-single", "bc-acl"], [0])
    assert run_grid(runs, Recipe(steps=1), cfg) == []  # the grid goes on, nothing pretrained
    out = capsys.readouterr().out
    assert "build_zoo.py --stages single --tasks walker-walk" in out
    assert "--stages exploratory" in out
    assert not [p for p in (cfg.runs / PRETRAINED).glob("*") if p.is_dir()]  # only locks
    assert not list(cfg.out.rglob(RESULTS))


def test_decision_transformer_and_online_sac_cells_run_end_to_end(tmp_path):
    cfg = _tiny_grid(tmp_path, pretrain_steps=10)
    for t in PAPER_PRETRAIN_TASKS:
        for seed in layout.EXPLORATORY_SEEDS:
            write_synthetic(layout.exploratory(cfg.data, t, seed), t, [40, 40], size=TINY)
    task = "finger-spin"  # an unseen domain: DT draws a fresh action tokenizer and head
    write_synthetic(layout.downstream(cfg.data, "bc", task), task, [40, 40], size=TINY)
    recipe = Recipe(steps=2, batch_size=2, episodes=1, augment_shift=2, overrides=QUICK)
    run_grid(grid([task], ["bc-dt", "sac-cnn"], [0]), recipe, cfg, progress=False)
    dt = json.loads(Run(task, "bc-dt", 0).folder(cfg.out).joinpath(RESULTS).read_text())
    assert dt["start"] == "dt-exploratory" and dt["results"]["bc-dt"]["n_episodes"] == 1
    pretrained = json.loads((cfg.out / PRETRAINED / "dt-exploratory" / "config.json").read_text())
    assert sorted(pretrained["tasks"]) == sorted(PAPER_PRETRAIN_TASKS)
    sac = json.loads(Run(task, "sac-cnn", 0).folder(cfg.out).joinpath(RESULTS).read_text())
    assert sac["start"] is None and sac["results"]["sac-cnn"]["n_episodes"] == 1
    assert dt["precision"] in ("bfloat16", "fp32") and sac["precision"] == "fp32"
    # The SAC cell kept its learner's state: a killed one goes on from its last episode start.
    state = cfg.runs / task / "sac-cnn" / "seed0" / "resume" / "state.json"
    assert json.loads(state.read_text())["num_timesteps"] == 80


def _recipe_search(tmp_path, monkeypatch, search: dict, starts: tuple[str, ...]):
    """``examples/tune_recipe.py`` on a tiny zoo and cartpole-balance demos, and its argv."""
    import importlib.util

    from checkpoint_helpers import tiny_model

    from smart_agents.checkpoint import save_checkpoint

    zoo = tmp_path / "zoo"
    model, meta = tiny_model(tasks=PAPER_PRETRAIN_TASKS, policy_head=None, context_len=30)
    save_checkpoint(zoo / "smart-exploratory", model, meta, card="# tiny\n")
    zoo_registry.register("smart-exploratory", zoo / "smart-exploratory", "tiny", zoo_dir=zoo)
    monkeypatch.setenv(zoo_registry.ZOO_ENV, str(zoo))
    data = tmp_path / "data"
    task = "cartpole-balance"
    write_synthetic(layout.downstream(data, "bc", task), task, [40] * 3, size=TINY)
    path = Path(__file__).parents[1] / "examples" / "tune_recipe.py"
    spec = importlib.util.spec_from_file_location("tune_recipe", path)
    job = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(job)
    monkeypatch.setattr(job, "SEARCH", search)
    monkeypatch.setattr(job, "STARTS", {"bc": starts})
    monkeypatch.setattr(
        job, "BASE", Recipe(steps=2, batch_size=2, holdout=0.3, val_every=1, overrides=QUICK)
    )
    argv = ["--tasks", task, "--episodes", "1", "--data", str(data), "--out", str(tmp_path / "r")]
    return job, argv


def test_the_recipe_search_keeps_each_knobs_best_value_and_reuses_finished_candidates(
    tmp_path, monkeypatch
):
    job, argv = _recipe_search(
        tmp_path, monkeypatch, {"lr": [1e-3, 0.0]}, ("bc-smart-exploratory",)
    )
    chosen = job.main(argv + ["--runs", str(tmp_path / "runs")])
    tuning = json.loads((tmp_path / "r" / "tuning.json").read_text())
    assert len(tuning["candidates"]) == 2
    by_lr = {}
    for c in tuning["candidates"]:
        by_lr.setdefault(c["recipe"]["lr"], []).append(c["held_aside_score"])
    best = max(by_lr, key=lambda lr: sum(by_lr[lr]))
    assert chosen.lr == best and "Chosen" in (tmp_path / "r" / "tuning.md").read_text()
    shutil.rmtree(tmp_path / "runs")  # finished candidates are not trained again
    assert job.main(argv + ["--runs", str(tmp_path / "runs")]).lr == best
    assert not list((tmp_path / "runs").rglob("*.safetensors"))  # nothing trained again
    assert not list((tmp_path / "r").rglob("*.lock"))  # locks stay out of the results


def test_scratch_candidates_that_differ_only_in_the_body_learning_rate_train_once(
    tmp_path, monkeypatch
):
    search = {"body_lr_scale": [1.0, 0.5]}
    job, argv = _recipe_search(tmp_path, monkeypatch, search, ("bc-scratch",))
    job.main(argv + ["--runs", str(tmp_path / "runs")])
    assert len(list((tmp_path / "r" / "candidates").rglob("*.json"))) == 1
    assert len(list((tmp_path / "runs").glob("*body_lr_scale*"))) == 1


def test_the_kept_weights_are_searched_on_one_run_per_start(tmp_path, monkeypatch, capfd):
    search = {"lr": [1e-3], "keep": ["best-val", "last"]}
    job, argv = _recipe_search(tmp_path, monkeypatch, search, ("bc-smart-exploratory",))
    job.main(argv + ["--runs", str(tmp_path / "runs"), "--episodes", "2"])
    found = sorted((tmp_path / "r" / "candidates").rglob("*.json"))
    assert [p.stem for p in found] == ["lr0.001-keepbest-val", "lr0.001-keeplast"]
    (run,) = (tmp_path / "runs").glob("*/*/*/seed0")  # one training for both
    assert [p.name for p in (tmp_path / "runs").glob("lr*")] == ["lr0.001"]
    training = json.loads((run / "last" / "config.json").read_text())["training"]
    assert training["weights_from_step"] == training["steps"] == 2  # "last" was scored last
    assert capfd.readouterr().err.count("train:   0%") == 1  # the second resumed it finished


def test_side_by_side_progress_reads_the_last_logged_step(tmp_path):
    from smart_agents.comparison.run import _logged_step, run_side_by_side

    assert _logged_step(tmp_path) == 0  # the trainer has not started
    (tmp_path / "log.csv").write_text("step,epoch,loss\n")
    assert _logged_step(tmp_path) == 0
    (tmp_path / "log.csv").write_text("step,epoch,loss\n10.0,0.1,0.5\n20.0,0.2,0.4\n")
    assert _logged_step(tmp_path) == 20
    (tmp_path / "log.csv").write_text("step,epoch,loss\n10.0,0.1,0.5\n2")  # a row half written
    assert _logged_step(tmp_path) == 10
    with pytest.raises(ValueError, match="jobs"):
        run_side_by_side([], Recipe(), GridConfig(), jobs=0)


_ORPHAN_SCRIPT = """
import os, signal, sys, time
from pathlib import Path
from smart_agents.comparison.run import _worker, _worker_pool

def stop_as_the_trainer_does(log, ready):
    # The trainer turns SIGTERM into a clean stop (state saved) and raises.
    with _worker(1, Path(log), stdout=False):
        stopped = []
        signal.signal(signal.SIGTERM, lambda signum, frame: stopped.append(signum))
        Path(ready).touch()
        while not stopped:
            time.sleep(0.05)
        raise KeyboardInterrupt(f"stopped by signal {stopped[0]}")

if __name__ == "__main__":
    log, ready, in_task = sys.argv[1], Path(sys.argv[2]), sys.argv[3] == "task"
    pool, _ = _worker_pool(1)
    pid = pool.submit(os.getpid).result()
    if in_task:
        pool.submit(stop_as_the_trainer_does, log, ready)
        while not ready.exists():
            time.sleep(0.05)
    print(pid, flush=True)
    time.sleep(300)
"""


def _alive(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "State:\tZ" not in status  # a zombie has ended; only its parent has not reaped it


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the kernel's parent-death signal")
@pytest.mark.parametrize("where", ["idle", "task"])
def test_a_killed_grid_process_takes_its_workers_with_it(tmp_path, where):
    # A worker waiting for work, and one training (which stops cleanly on the signal).
    script = tmp_path / "grid.py"  # a file: spawned workers import their task from it
    script.write_text(_ORPHAN_SCRIPT)
    parent = subprocess.Popen(
        [sys.executable, str(script), str(tmp_path / "worker.log"), str(tmp_path / "ready"), where],
        stdout=subprocess.PIPE,
        text=True,
    )
    worker = int(parent.stdout.readline())
    try:
        assert _alive(worker)
        parent.kill()  # SIGKILL: the grid process gets no chance to stop its workers itself
        parent.wait()
        deadline = time.time() + 30
        while _alive(worker) and time.time() < deadline:
            time.sleep(0.1)
        assert not _alive(worker)
    finally:  # a failing run leaves no orphan behind
        if _alive(worker):
            os.kill(worker, signal.SIGKILL)


def test_the_bar_charts_group_the_tasks_as_the_paper_does():
    assert role_groups(PAPER_TASKS) == [
        (0, 5, "pretrain"),
        (5, 8, "unseen-task"),
        (8, 10, "unseen-domain"),
    ]
    # A subset keeps its order; a role that comes back starts a new group.
    assert role_groups(["walker-walk", "finger-spin", "cartpole-swingup", "hopper-hop"]) == [
        (0, 1, "unseen-task"),
        (1, 2, "unseen-domain"),
        (2, 4, "pretrain"),
    ]


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="no CPU affinity here")
def test_the_grids_workers_share_the_cores_this_process_may_use(monkeypatch):
    # Pinned to one core (taskset, a cpuset), two workers get one thread each, not
    # os.cpu_count() // 2, which would oversubscribe the core a job beside them leaves free.
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {3})
    pool, threads = _worker_pool(2)
    pool.shutdown()
    assert threads == 1
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    pool, threads = _worker_pool(2)
    pool.shutdown()
    assert threads == 2

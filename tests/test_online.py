"""The DMC100k study: its spec, resumable cells, the features choice, anchors and report."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from safetensors.torch import load_file

from smart_agents import cli, online
from smart_agents.online import (
    ARMS,
    TASKS,
    Cell,
    Interrupted,
    StudyConfig,
    cells,
    choose_features,
    episode_seeds,
    read_features_choice,
    run_cell,
    run_study,
    write_report,
)

ANCHORS = Path(__file__).resolve().parents[1] / "results" / "online" / "anchors.json"


def _quick(tmp_path: Path, **overrides) -> StudyConfig:
    """Episodes of 20 agent steps, 60-step cells evaluated every 30 steps."""
    fields = {
        "out": str(tmp_path / "out"),
        "runs": str(tmp_path / "runs"),
        "tasks": ("cartpole-swingup",),
        "arms": ("sac-state",),
        "seeds": (0,),
        "budget": 240,
        "eval_every": 120,
        "eval_episodes": 2,
        "final_episodes": 3,
        "eval_envs": 2,
        "learning_starts": 10,
        "max_episode_steps": 20,
        **overrides,
    }
    return StudyConfig(**fields)


def test_the_spec_holds_the_five_tasks_four_arms_and_disjoint_seeds():
    assert TASKS == (
        "cartpole-swingup",
        "finger-spin",
        "walker-walk",
        "cheetah-run",
        "reacher-easy",
    )
    assert set(ARMS) == {"smart-exploratory", "random-init", "smart-random", "sac-state"}
    assert ARMS["random-init"].scratch and ARMS["random-init"].checkpoint == "smart-exploratory"
    cfg = StudyConfig()
    assert cfg.budget == 100_000 and cfg.eval_every == 10_000 and cfg.final_episodes == 50
    grid = cells(cfg)
    assert len(grid) == 5 * 4 * 3 and grid[0].seed == 0 and grid[-1].seed == 2
    ranges = [
        (s, s + online.SEED_STRIDE) for seed in cfg.seeds for s in episode_seeds(seed).values()
    ]
    ranges += [
        (s, s + online.SEED_STRIDE)
        for seed in online.CHOICE_SEEDS
        for s in episode_seeds(seed).values()
    ]
    ranges.sort()
    assert all(a_end <= b for (_, a_end), (b, _) in zip(ranges, ranges[1:]))
    with pytest.raises(ValueError, match="reserved"):
        StudyConfig(tasks=("ball_in_cup-catch",))
    with pytest.raises(ValueError, match="--arms"):
        StudyConfig(arms=("sac-pixels",))


def test_settings_that_would_overlap_episode_seed_ranges_are_refused():
    for overrides, flag in (
        ({"seeds": (online.MAX_SEED,)}, "--seeds"),  # its training seeds are curve seeds
        ({"seeds": (-1,)}, "--seeds"),
        ({"eval_envs": 11}, "--eval-envs"),  # env 10 would draw the next seed's episodes
        ({"eval_envs": 1, "final_episodes": 1001}, "--final-episodes"),
        ({"budget": 40_004, "max_episode_steps": 1}, "--budget"),  # 10,001 training episodes
    ):
        with pytest.raises(ValueError, match=flag):
            StudyConfig(**overrides)
    StudyConfig(seeds=(online.MAX_SEED - 1,), eval_envs=10, budget=100_000)
    with pytest.raises(ValueError, match="--choice-seeds"):
        choose_features(StudyConfig(), seeds=(online.MAX_SEED,))
    with pytest.raises(ValueError, match="--choice-budget"):
        choose_features(StudyConfig(), budget=5_000)  # below --eval-every: no curve point
    # The choice takes one task, through --task, and its errors name that flag
    with pytest.raises(ValueError, match=r"^--task: unknown task 'nope'"):
        choose_features(StudyConfig(), "nope")
    with pytest.raises(ValueError, match=r"^--task: ball_in_cup-catch is reserved"):
        choose_features(StudyConfig(), "ball_in_cup-catch")


def test_the_choice_does_not_reuse_a_cell_run_with_other_settings(tmp_path):
    cfg = _quick(tmp_path, budget=40, eval_every=40, max_episode_steps=5)
    stale = Cell("cartpole-swingup", "smart-exploratory", 100)
    path = stale.folder(Path(cfg.out) / "features-choice" / "frame") / "results.json"
    path.parent.mkdir(parents=True)
    curve = [{"agent_steps": 10, "episodes": 2, "mean": 1.0}]
    path.write_text(json.dumps({"budget_env_steps": 80, "max_episode_steps": 5, "curve": curve}))
    with pytest.raises(ValueError, match="ran .*budget_env_steps.*: 80"):
        choose_features(cfg, seeds=(100,), budget=40)


def test_the_anchors_cite_their_tables_for_the_five_tasks_only():
    anchors = json.loads(ANCHORS.read_text())
    assert set(anchors["scores"]) == set(TASKS) == set(anchors["action_repeat"])
    for scores in anchors["scores"].values():
        assert set(scores) == set(anchors["methods"]) == {"pixel-sac", "curl", "drq", "state-sac"}
    for source in anchors["sources"].values():
        assert "Table 1" in source["table"] and source["citation"]
    assert anchors["scores"]["walker-walk"]["curl"] == [403, 24]


def test_a_killed_cell_resumes_and_ends_as_an_uninterrupted_one(tmp_path):
    cfg = _quick(tmp_path)
    cell = Cell("cartpole-swingup", "sac-state", 0)
    whole = run_cell(cell, cfg, "frame", tmp_path / "a", tmp_path / "ra")
    with pytest.raises(Interrupted):  # killed mid-episode, after the state of step 40
        run_cell(cell, cfg, "frame", tmp_path / "b", tmp_path / "rb", interrupt_at=45)
    assert not (cell.folder(tmp_path / "b") / "results.json").exists()
    resumed = run_cell(cell, cfg, "frame", tmp_path / "b", tmp_path / "rb")

    assert [p["agent_steps"] for p in whole["curve"]] == [30, 60]
    assert [p["env_steps"] for p in whole["curve"]] == [120, 240]
    assert whole["agent_steps"] == 60 and whole["final"]["episodes"] == 3
    timing = ("eval_s", "train_wall_s")
    assert [{k: v for k, v in p.items() if k not in timing} for p in whole["curve"]] == [
        {k: v for k, v in p.items() if k not in timing} for p in resumed["curve"]
    ]
    assert whole["final"]["returns"] == resumed["final"]["returns"]
    assert _same_policy(cell, tmp_path / "ra", tmp_path / "rb")
    assert not (cell.folder(tmp_path / "rb") / "resume").exists()  # the replay is dropped
    prov = whole["provenance"]
    assert {"precision", "torch", "cpu", "threads", "commit", "stable_baselines3"} <= set(prov)
    assert set(prov["cpu"]) == {"model", "native_bf16"}
    assert whole["steps_per_s"] > 0 and whole["train_wall_time_s"] > 0
    seeds = episode_seeds(0)
    assert whole["final"]["first_seed"] == seeds["final"] != whole["curve"][0]["first_seed"]


def _same_policy(cell, runs_a, runs_b) -> bool:
    """Whether two runs' folders hold a cell's policy with equal weights."""
    a, b = (
        load_file(str(cell.folder(r) / "policy" / "model.safetensors")) for r in (runs_a, runs_b)
    )
    return a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a)


def test_a_killed_features_cell_resumes_and_ends_as_an_uninterrupted_one(tmp_path):
    # Building the evaluator's frozen model after the saved RNG state is put back would shift
    # SAC's action noise on resume only.
    cfg = _quick(
        tmp_path,
        budget=64,
        eval_every=64,
        max_episode_steps=4,
        eval_episodes=1,
        final_episodes=1,
        eval_envs=1,
        learning_starts=2,
    )
    cell = Cell("cartpole-swingup", "smart-exploratory", 0)
    whole = run_cell(cell, cfg, "context", tmp_path / "a", tmp_path / "ra")
    with pytest.raises(Interrupted):  # after the state saved at the episode start of step 8
        run_cell(cell, cfg, "context", tmp_path / "b", tmp_path / "rb", interrupt_at=10)
    resumed = run_cell(cell, cfg, "context", tmp_path / "b", tmp_path / "rb")
    assert whole["final"]["returns"] == resumed["final"]["returns"]
    assert _same_policy(cell, tmp_path / "ra", tmp_path / "rb")


def test_a_features_cell_runs_on_frozen_features_of_pixel_frames(tmp_path, capsys):
    cfg = _quick(
        tmp_path,
        budget=40,
        eval_every=40,
        max_episode_steps=5,
        eval_episodes=1,
        final_episodes=1,
        eval_envs=1,
        learning_starts=5,
    )
    cell = Cell("finger-spin", "random-init", 0)
    result = run_cell(cell, cfg, "context", cfg.out, cfg.runs, progress=True)
    assert result["features"] == "context" and result["scratch"] and result["agent_steps"] == 10
    bar = capsys.readouterr().err  # agent steps, with the curve point's return
    assert "finger-spin random-init seed 0" in bar and "10/10" in bar and "return " in bar
    assert result["provenance"]["features_precision"] in ("fp32", "bf16")
    assert json.loads((cell.folder(cfg.out) / "results.json").read_text()) == result


@pytest.mark.slow
def test_the_features_choice_is_made_once_and_the_study_reads_it(tmp_path):
    cfg = _quick(
        tmp_path,
        arms=("smart-exploratory",),
        budget=40,
        eval_every=40,
        max_episode_steps=5,
        final_episodes=2,
        learning_starts=5,
    )
    with pytest.raises(ValueError, match="--choose-features"):
        read_features_choice(cfg.out)
    with pytest.raises(ValueError, match="study seeds"):
        choose_features(cfg, seeds=(0,))
    payload = choose_features(cfg, "cartpole-swingup", seeds=(100,), budget=40)
    assert payload["choice"] in ("frame", "context") and set(payload["scores"]) == {
        "frame",
        "context",
    }
    choice = json.loads((Path(cfg.out) / "features_choice.json").read_text())
    assert choice["seeds"] == [100] and choice["choice"] == read_features_choice(cfg.out)
    (result,) = run_study(cfg, progress=False)
    assert result["features"] == payload["choice"] and result["checkpoint"] == "smart-exploratory"
    assert result["final"]["episodes"] == 2 and len(result["curve"]) == 1
    assert run_study(cfg, progress=False) == []  # whole cells are not run again
    assert (Path(cfg.out) / "report.md").is_file()


def _fake_result(task, arm, seed, final, curve=(100.0, 200.0)):
    return {
        "task": task,
        "arm": arm,
        "seed": seed,
        "curve": [
            {"env_steps": 10_000 * (i + 1), "train_wall_s": 60.0 * (i + 1), "mean": m}
            for i, m in enumerate(curve)
        ],
        "final": {"mean": final},
        "train_wall_time_s": 600.0,
        "provenance": {"cpu": {"model": "test cpu", "native_bf16": False}, "threads": 1},
    }


def test_the_report_puts_the_anchors_beside_our_cells(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    shutil.copy(ANCHORS, out / "anchors.json")
    for seed, (ours, rand) in enumerate([(500.0, 100.0), (520.0, 120.0)]):
        for arm, value in (("smart-exploratory", ours), ("random-init", rand)):
            path = Cell("walker-walk", arm, seed).folder(out) / "results.json"
            path.parent.mkdir(parents=True)
            path.write_text(json.dumps(_fake_result("walker-walk", arm, seed, value)))
    report = write_report(out, grid=tmp_path / "no-grid").read_text()
    (row,) = [line for line in report.splitlines() if line.startswith("| walker-walk")]
    # The sample std over seeds: 500 and 520 give 14, not the population's 10.
    assert "510 ± 14 [2]" in row and "110 ± 14 [2]" in row and "403 ± 24" in row
    assert "random-init wrapper on 1 of 1" in report
    (ours,) = [r for r in (out / "walker-walk" / "smart-exploratory").glob("seed1/results.json")]
    ours.unlink()
    (row,) = [
        line
        for line in write_report(out, grid=tmp_path / "no-grid").read_text().splitlines()
        if line.startswith("| walker-walk")
    ]
    assert "| 500 [1] |" in row  # one seed: no spread shown
    report = write_report(out, grid=tmp_path / "no-grid").read_text()
    assert "pixel SAC on 1 of 1" in report and "CURL on 1 of 1" in report
    assert "DrQ on 0 of 1" in report
    assert "not judged yet" in report and "**met**" not in report  # one task, two seeds
    assert "action repeats" in report
    assert (out / "curves_env_steps.png").stat().st_size > 0
    assert (out / "curves_wall_clock.png").stat().st_size > 0


def test_targets_are_judged_only_once_every_task_has_every_seed(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    shutil.copy(ANCHORS, out / "anchors.json")
    for task in online.TASKS:
        for seed in online.SEEDS:
            for arm, value in (("smart-exploratory", 500.0), ("random-init", 100.0)):
                path = Cell(task, arm, seed).folder(out) / "results.json"
                path.parent.mkdir(parents=True)
                path.write_text(json.dumps(_fake_result(task, arm, seed, value)))
    lines = write_report(out, grid=tmp_path / "no-grid").read_text().splitlines()
    (rand,) = [line for line in lines if "random-init wrapper on" in line]
    assert rand.endswith("on 5 of 5 tasks (target: 4 of 5): **met**")
    (drq,) = [line for line in lines if "published DrQ on" in line]
    assert drq.endswith("(moonshot: 2 of 5): **missed**")  # 500 beats DrQ on cheetah-run only
    (Cell("reacher-easy", "random-init", 2).folder(out) / "results.json").unlink()
    lines = write_report(out, grid=tmp_path / "no-grid").read_text().splitlines()
    (rand,) = [line for line in lines if "random-init wrapper on" in line]
    assert "not judged yet" in rand
    (curl,) = [line for line in lines if "published CURL on" in line]
    assert "**" in curl  # smart-exploratory still has every seed: its anchors are judged


def test_the_command_refuses_the_reserved_task_in_one_line(capsys, tmp_path):
    code = cli.main(["online", "--out", str(tmp_path), "--tasks", "ball_in_cup-catch"])
    err = capsys.readouterr().err
    assert code == 2 and "reserved" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_the_report_of_a_fresh_folder_shows_the_anchors_and_no_cells(capsys, tmp_path):
    out = tmp_path / "fresh" / "online"
    assert cli.main(["online", "--report", "--out", str(out), "--grid", str(tmp_path)]) == 0
    report = (out / "report.md").read_text()
    (row,) = [line for line in report.splitlines() if line.startswith("| walker-walk")]
    assert "403 ± 24" in row  # the checkout's anchors beside an empty study
    assert "random-init wrapper on 0 of 0" in report
    assert (out / "curves_env_steps.png").stat().st_size > 0


def test_the_report_names_a_truncated_cell_in_one_line(capsys, tmp_path):
    path = Cell("walker-walk", "smart-exploratory", 0).folder(tmp_path) / "results.json"
    path.parent.mkdir(parents=True)
    path.write_text('{"task": "walker-walk", "fin')  # a cell killed while it was written
    code = cli.main(["online", "--report", "--out", str(tmp_path), "--grid", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and str(path) in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_the_report_names_a_truncated_grid_cell_in_one_line(capsys, tmp_path):
    grid = tmp_path / "grid"
    path = grid / "walker-walk" / online.GRID_ARM / "seed0" / "results.json"
    path.parent.mkdir(parents=True)
    path.write_text('{"task": "walker-walk", "method": "sac')  # a grid cell cut off mid-write
    code = cli.main(["online", "--report", "--out", str(tmp_path / "out"), "--grid", str(grid)])
    err = capsys.readouterr().err
    assert code == 2 and str(path) in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1

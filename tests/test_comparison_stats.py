"""The comparison's statistics (rliable's aggregates and their verdicts) and each start at its
own budget, on made-up results."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats as scipy_stats

from smart_agents.catalog import get_task
from smart_agents.comparison import stats
from smart_agents.comparison.report import own_budget, report, steps_to_reach
from smart_agents.comparison.results import HELD_ASIDE, RESULTS
from smart_agents.comparison.spec import GRID_SEEDS, Run

TASKS = ["cartpole-balance", "walker-walk", "finger-spin", "hopper-stand"]


def _score(task, normalized, n=4):
    expert = get_task(task).expert_score
    returns = [normalized * expert] * n
    return {
        "mean": normalized * expert,
        "std": 0.0,
        "normalized_score": normalized,
        "n_episodes": n,
        "returns": returns,
        "seed": 0,
    }


def _cell(out, task, method, seed, normalized, **more):
    run = Run(task, method, seed, more.pop("steps", None))
    folder = run.folder(out)
    folder.mkdir(parents=True, exist_ok=True)
    payload = {
        "task": task,
        "method": method,
        "seed": seed,
        "results": {method: _score(task, normalized)},
        **more,
    }
    (folder / RESULTS).write_text(json.dumps(payload))
    return folder


def test_a_clear_gain_is_shown_and_equal_starts_are_not():
    rng = np.random.default_rng(0)
    base = rng.uniform(0.2, 0.6, size=(1, 10)) + rng.normal(0.0, 0.01, size=(3, 10))
    better = base + 0.3
    poi = stats.probability_of_improvement(better, base, reps=300)
    assert poi.value == pytest.approx(1.0) and stats.verdict(poi, 0.5) == "shown"
    same = stats.probability_of_improvement(base, base, reps=300)
    assert same.value == pytest.approx(0.5) and stats.verdict(same, 0.5) == "not shown"
    diff = stats.iqm_difference(better, base, reps=300)
    assert diff.value == pytest.approx(0.3) and diff.low > 0
    # The IQM is the 25% trimmed mean of all runs, as rliable defines it.
    assert stats.iqm(base) == pytest.approx(scipy_stats.trim_mean(base.ravel(), 0.25))
    # The intervals are the results', not the moment's: the same every report.
    assert stats.iqm_estimate(base, reps=300) == stats.iqm_estimate(base, reps=300)


def test_the_probability_of_improvement_is_rliables():
    from rliable import metrics

    rng = np.random.default_rng(1)
    for _ in range(5):
        ours = rng.integers(0, 4, size=(3, 6)) / 4  # coarse: many ties
        base = rng.integers(0, 4, size=(3, 6)) / 4
        assert stats.poi(ours, base) == pytest.approx(
            metrics.probability_of_improvement(ours, base)
        )


def test_ratio_of_means_is_not_dominated_by_one_small_denominator():
    base = np.array([[0.003, 0.5, 0.5]])
    ours = np.array([[0.019, 0.5, 0.5]])  # "+533%" on the first task, nothing elsewhere
    assert stats.ratio_of_means(ours, base) == pytest.approx(0.016 / 1.003)
    assert stats.median_change(ours, base) == 0.0


def test_the_failure_share_counts_episodes_under_a_fifth_of_the_expert():
    assert stats.failure_share([[10.0, 500.0], [199.0, 201.0]], [1000.0, 1000.0]) == 0.5


def test_a_start_s_budget_is_chosen_on_held_aside_episodes_never_on_the_final_ones():
    def cand(held, final):
        return {
            s: {"held_aside": {"normalized_score": held}, "eval": {"normalized_score": final}}
            for s in GRID_SEEDS
        }

    candidates = {
        "500": cand(0.6, 0.1),
        "1000": cand(0.2, 0.2),
        "2000": cand(0.3, 0.3),
        "4000": cand(0.5, 0.9),
        "1000 (cell)": cand(0.4, 0.4),
    }
    assert own_budget(candidates) == "500"  # 4000 is best only on the final episodes
    # Chosen among every candidate or not at all: 2000 with one seed would make it too soon.
    assert own_budget({**candidates, "2000": {0: cand(0.9, 0.9)[0]}}) is None
    assert own_budget({"1000 (cell)": cand(0.4, 0.4)}) is None  # a grid cell without its curve
    assert own_budget({}) is None
    assert steps_to_reach({500: 0.2, 1000: 0.4, 2000: 0.6}, 0.5) == 2000
    assert steps_to_reach({500: 0.2}, 0.5) is None


def test_the_report_gives_rliable_statistics_and_each_start_at_its_own_budget(tmp_path):
    out = tmp_path / "results"
    for i, task in enumerate(TASKS):
        for seed in GRID_SEEDS:
            base = 0.2 + 0.1 * i + 0.01 * seed
            folders = {
                "bc-scratch": _cell(out, task, "bc-scratch", seed, base),
                "bc-smart-exploratory": _cell(out, task, "bc-smart-exploratory", seed, base + 0.2),
            }
            for method, gain in (("bc-scratch", 0.0), ("bc-smart-exploratory", 0.2)):
                # Scratch catches up by 4,000 steps on the first task only.
                late = 0.25 if (method, i) == ("bc-scratch", 0) else 0.0
                budgets = {
                    str(b): {
                        "eval": _score(task, base + gain + (late if b == 4000 else 0)),
                        "held_aside": _score(task, base + gain + (late if b == 4000 else 0)),
                    }
                    for b in (500, 1000, 2000, 4000)
                }
                _cell(out, task, method, seed, base + gain, steps=4000, budgets=budgets)
            for method, gain in (("bc-scratch", 0.0), ("bc-smart-exploratory", 0.2)):
                held = {
                    "task": task,
                    "method": method,
                    "seed": seed,
                    "held_aside": _score(task, base + gain),
                    "eval": _score(task, base + gain),
                    "reproduces_cell": i > 0,
                }
                (folders[method] / HELD_ASIDE).write_text(json.dumps(held))
    text = report(out).read_text()
    stats_part = text.split("## Statistics over tasks (rliable)", 1)[1].split("##", 1)[0]
    assert "**BC: bc-smart-exploratory against bc-scratch** (4 tasks × 3 seeds)" in stats_part
    assert "probability of improvement 1.000" in stats_part and "**shown**" in stats_part
    curves = text.split("## Learning curves and each start at its own budget", 1)[1]
    # Scratch reaches the pretrained 1,000-step score at 4,000 steps on the first task only.
    assert "| cartpole-balance | 500:0.21 1000:0.21 2000:0.21 4000:0.46 |" in curves
    assert "on 4 of 4 tasks" in curves  # 4,000 > twice 1,000, and "not within" on the rest
    # Scratch's best held-aside budget there is its last; the pretrained start's ties go first.
    assert "| 4000 | 500 | 4000 |" in curves
    assert "**BC, each start at its own budget**" in curves
    assert "24 grid cells scored on the held-aside episodes, 18 of them by a checkpoint" in curves
    assert (out / "learning_curves.png").stat().st_size > 0
    # What the reviewer's comparison has of what it asks for: 4 tasks of 10, three seeds each.
    assert "| bc-scratch, the paper's ten | 12 | 12 | 30 |" in text
    assert "| bc-smart-exploratory, the paper's ten | 12 | 12 | 30 |" in text


def test_a_panel_marks_each_start_s_grid_cell_even_without_its_curve():
    from smart_agents.comparison.report import GRID_STEPS, learning_curve_figure

    def curve(task, method, score):
        budgets = {str(b): {"eval": _score(task, score)} for b in (500, 1000, 2000, 4000)}
        return {"task": task, "method": method, "seed": 0, "budgets": budgets}

    def cell(task, method, score):
        return {"task": task, "method": method, "seed": 0, "results": {method: _score(task, score)}}

    # The pretrained start has a curve on walker-walk only; its finger-spin cell still shows.
    curves = [
        curve("walker-walk", "bc-scratch", 0.3),
        curve("walker-walk", "bc-smart-exploratory", 0.5),
        curve("finger-spin", "bc-scratch", 0.4),
    ]
    results = [
        cell(task, method, score)
        for task in ("walker-walk", "finger-spin")
        for method, score in (("bc-scratch", 0.2), ("bc-smart-exploratory", 0.7))
    ]
    fig = learning_curve_figure(curves, results, held={})
    panels = {ax.get_title(): ax for ax in fig.axes if ax.get_visible()}
    assert set(panels) == {"walker-walk", "finger-spin"}
    finger = panels["finger-spin"]
    assert len(finger.get_lines()) == 1  # Scratch's curve; no curve made up for the other
    points = sorted(tuple(c.get_offsets()[0]) for c in finger.collections if c.get_offsets().size)
    assert (GRID_STEPS, 0.7) in points and (GRID_STEPS, 0.2) in points
    # Each start keeps its colour across panels.
    walker_colors = {
        line.get_label(): line.get_color() for line in panels["walker-walk"].get_lines()
    }
    assert finger.get_lines()[0].get_color() == walker_colors["bc-scratch"]
    # A cell trained again on the curves' data is marked by its own checkpoint's score.
    held = {("finger-spin", "bc-smart-exploratory", 0): {"eval": _score("finger-spin", 0.6)}}
    finger = next(
        a
        for a in learning_curve_figure(curves, results, held).axes
        if a.get_title() == "finger-spin"
    )
    points = [tuple(c.get_offsets()[0]) for c in finger.collections if c.get_offsets().size]
    assert (GRID_STEPS, 0.6) in points and (GRID_STEPS, 0.7) not in points


def test_the_data_table_counts_the_pairs_whose_arms_ran_differently(tmp_path):
    from smart_agents.comparison.report import pair_agreement
    from smart_agents.comparison.results import read_results

    def record(precision, data):
        return {"precision": precision, "data_fingerprint": data}

    out = tmp_path / "results"
    _cell(out, "walker-walk", "bc-scratch", 0, 0.3, provenance=record("fp32", "aa"))
    _cell(out, "walker-walk", "bc-smart-exploratory", 0, 0.5, provenance=record("fp32", "aa"))
    _cell(out, "walker-walk", "bc-scratch", 1, 0.3, provenance=record("fp32", "aa"))
    _cell(out, "walker-walk", "bc-smart-exploratory", 1, 0.5, provenance=record("bfloat16", "aa"))
    # Made before provenance: its meta.json's sha256 still tells the data apart.
    _cell(out, "finger-spin", "bc-scratch", 0, 0.3, precision="fp32", dataset_sha256="x")
    _cell(out, "finger-spin", "bc-smart-exploratory", 0, 0.5, precision="fp32", dataset_sha256="y")
    _cell(out, "finger-spin", "bc-scratch", 1, 0.3)
    _cell(out, "finger-spin", "bc-smart-exploratory", 1, 0.5)
    line, _, differing = pair_agreement(read_results(out))
    assert "1 ran the same way" in line and "**2 differ**" in line and "1 cannot tell" in line
    assert differing == (
        "Differing: bc-smart-exploratory finger-spin s0, bc-smart-exploratory walker-walk s1."
    )


def _expert(experts, task, fraction, hours=1.5):
    folder = experts / task
    folder.mkdir(parents=True)
    config = {
        "task": task,
        "trained": {"steps": 150_000, "seed": 0, "wall_time_s": hours * 3600},
        "evaluation": {"return_mean": fraction * get_task(task).expert_score},
    }
    (folder / "expert.json").write_text(json.dumps(config))


def test_a_new_domain_is_kept_by_its_expert_against_the_published_score(tmp_path):
    from smart_agents.comparison.report import new_domain_candidates

    _expert(tmp_path, "fish-swim", 0.3)
    _expert(tmp_path, "reacher-hard", 0.9)
    rows = {r["task"]: r for r in new_domain_candidates(tmp_path)}
    assert rows["fish-swim"]["kept"] is False and rows["fish-swim"]["fraction"] == pytest.approx(
        0.3
    )
    assert rows["reacher-hard"]["kept"] is True
    assert rows["acrobot-swingup"]["kept"] is None  # no expert yet: neither kept nor dropped
    assert all(get_task(t).expert_source for t in rows)


def test_paper_table_skips_a_dropped_new_domain_in_one_line(tmp_path, capsys):
    from smart_agents.comparison.cli import dropped_new_domains

    _expert(tmp_path, "fish-swim", 0.3)
    # acrobot-swingup has no expert yet (the grid says what it lacks); walker-walk is the paper's
    assert dropped_new_domains(tmp_path) == {"fish-swim"}
    line = capsys.readouterr().out.strip()
    assert line.startswith("fish-swim: skipped") and "0.30 of the published 690.4" in line
    assert "\n" not in line


def test_the_new_domains_are_judged_apart_from_the_papers_ten(tmp_path):
    out, experts = tmp_path / "results", tmp_path / "experts"
    gains = {"fish-swim": 0.1, "reacher-hard": 0.2, "acrobot-swingup": -0.1}
    for task, gain in gains.items():
        _expert(experts, task, 0.8)
        for seed in GRID_SEEDS:
            _cell(out, task, "bc-scratch", seed, 0.3)
            _cell(out, task, "bc-smart-exploratory", seed, 0.3 + gain)
    for seed in GRID_SEEDS:
        _cell(out, "walker-walk", "bc-scratch", seed, 0.3)
        _cell(out, "walker-walk", "bc-smart-exploratory", seed, 0.6)
    text = report(out, experts=experts).read_text()
    paper = text.split("## BC from 20 expert episodes", 1)[1].split("##", 1)[0]
    assert "walker-walk" in paper and "reacher-hard" not in paper
    assert "beats Scratch on 1 of 1 tasks" in text  # the paper's count: walker-walk alone
    new = text.split("## New unseen domains", 1)[1].split("\n## ", 1)[0]
    assert "| reacher-hard | 981 | 784.8 | 0.80 | 150,000 (1.5) | kept |" in new
    assert "| reacher-hard | 0.300 ± 0.000 | 0.500 ± 0.000 (+67%) |" in new
    targets = text.split("## Targets", 1)[1]
    assert (
        "beats Scratch on at least 2 of 3 new unseen domains: beats it on 2 of 3 "
        "(fish-swim, reacher-hard) (**met**)" in targets
    )
    # The statistics over tasks take every task with both starts' seeds: the ten's and these.
    assert "(4 tasks × 3 seeds)" in text.split("## Statistics over tasks (rliable)", 1)[1]
    assert (out / "performance_profiles.png").stat().st_size > 0


def test_performance_profiles_take_the_tasks_every_start_has_every_seed_of():
    from smart_agents.comparison.report import profile_panels

    def payload(task, method, seed, score):
        return {
            "task": task,
            "method": method,
            "seed": seed,
            "results": {method: _score(task, score)},
        }

    results = [
        payload(task, method, seed, 0.5)
        for task in ("walker-walk", "finger-spin")
        for method in ("bc-scratch", "bc-smart-exploratory", "bc-smart-random")
        for seed in GRID_SEEDS
        if (task, method, seed) != ("finger-spin", "bc-smart-random", 2)
    ]
    panels = profile_panels(results)
    assert list(panels) == ["BC (1 task × 3 seeds)"]  # finger-spin lacks a seed; no RTG
    matrices = panels["BC (1 task × 3 seeds)"]
    assert set(matrices) == {"bc-scratch", "bc-smart-exploratory", "bc-smart-random"}
    assert all(m.shape == (len(GRID_SEEDS), 1) for m in matrices.values())


def test_rerun_differing_removes_both_arms_and_every_start_on_a_removed_scratch(tmp_path):
    from smart_agents.comparison.cli import remove_differing

    out, runs = tmp_path / "results", tmp_path / "runs"
    arms = {
        ("walker-walk", "bc-scratch"): "fp32",
        ("walker-walk", "bc-smart-exploratory"): "bf16",  # ran differently from its Scratch
        ("walker-walk", "bc-smart-random"): "fp32",  # matched, but on that Scratch
        ("finger-spin", "bc-scratch"): "fp32",
        ("finger-spin", "bc-smart-exploratory"): "fp32",
    }
    for (task, method), precision in arms.items():
        record = {"precision": precision, "data_fingerprint": "aa"}
        _cell(out, task, method, 0, 0.4, provenance=record)
        Run(task, method, 0).folder(runs).mkdir(parents=True)
    removed = remove_differing(out, runs)
    assert {(r.task, r.method) for r in removed} == {k for k in arms if k[0] == "walker-walk"}
    for (task, method), _ in arms.items():
        kept = task == "finger-spin"
        assert (Run(task, method, 0).folder(out) / RESULTS).is_file() == kept
        assert Run(task, method, 0).folder(runs).is_dir() == kept
    assert remove_differing(out, runs) == []  # nothing differs any more


def test_scratch_s_curve_is_measured_against_a_cell_trained_on_the_same_data(tmp_path):
    from smart_agents.comparison.report import curve_section
    from smart_agents.comparison.results import read_curves, read_held_aside, read_results

    out = tmp_path / "results"
    task = "walker-stand"
    for seed in GRID_SEEDS:
        budgets = {
            str(b): {"eval": _score(task, score), "held_aside": _score(task, score)}
            for b, score in ((500, 0.1), (1000, 0.2), (2000, 0.45), (4000, 0.5))
        }
        _cell(out, task, "bc-scratch", seed, 0.2, steps=4000, budgets=budgets)
        # The cell learned from another build of the demonstrations than the curves (0.9);
        # trained again on theirs, its checkpoint scores 0.4.
        _cell(out, task, "bc-smart-exploratory", seed, 0.9)

    def steps_needed():
        lines = curve_section({}, read_results(out), read_curves(out), read_held_aside(out))
        return next(x for x in lines if x.startswith(f"| {task} |")).split(" | ")[-1]

    assert steps_needed() == "not within 4000 |"
    for seed in GRID_SEEDS:
        folder = Run(task, "bc-smart-exploratory", seed).folder(out)
        held = {
            "task": task,
            "method": "bc-smart-exploratory",
            "seed": seed,
            "held_aside": _score(task, 0.4),
            "eval": _score(task, 0.4),
            "reproduces_cell": False,
        }
        (folder / HELD_ASIDE).write_text(json.dumps(held))
    assert steps_needed() == "2000 |"


def test_scratch_s_curve_is_measured_against_the_target_on_the_seeds_it_has(tmp_path):
    from smart_agents.comparison.report import curve_section
    from smart_agents.comparison.results import read_curves, read_held_aside, read_results

    out = tmp_path / "results"
    task = "walker-stand"
    budgets = {
        str(b): {"eval": _score(task, score), "held_aside": _score(task, score)}
        for b, score in ((500, 0.1), (1000, 0.2), (2000, 0.45), (4000, 0.5))
    }
    _cell(out, task, "bc-scratch", 0, 0.2, steps=4000, budgets=budgets)  # seed 0's curve only
    # The pretrained cells: 0.6 on seed 0, whose curve Scratch has; low on the seeds it lacks,
    # which would pull a three-seed target (0.3) under the curve's 2,000-step score.
    for seed, score in zip(GRID_SEEDS, (0.6, 0.15, 0.15)):
        _cell(out, task, "bc-smart-exploratory", seed, score)
    lines = curve_section({}, read_results(out), read_curves(out), read_held_aside(out))
    row = next(x for x in lines if x.startswith(f"| {task} |"))
    assert row.endswith("| not within 4000 |")


def test_the_curve_targets_are_judged_only_on_every_seed_of_every_task(tmp_path):
    from smart_agents.catalog import NEW_DOMAIN_TASKS, PAPER_TASKS
    from smart_agents.comparison.report import SLOW, curve_section, review_targets
    from smart_agents.comparison.results import read_curves, read_held_aside, read_results

    out = tmp_path / "results"
    tasks = [*PAPER_TASKS, *NEW_DOMAIN_TASKS[:3]]  # the 13 the targets count

    def scratch_curve(task, seed):
        budgets = {
            str(b): {"eval": _score(task, 0.1), "held_aside": _score(task, 0.1)}
            for b in (500, 1000, 2000, 4000)
        }
        _cell(out, task, "bc-scratch", seed, 0.1, steps=4000, budgets=budgets)

    def target_line():
        facts: dict = {}
        curve_section(facts, read_results(out), read_curves(out), read_held_aside(out))
        line = next(x for x in review_targets(facts, [], read_curves(out)) if "twice" in x)
        return facts[SLOW], line

    for task in tasks:
        for seed in GRID_SEEDS:
            _cell(out, task, "bc-smart-exploratory", seed, 0.5)
        scratch_curve(task, 0)
    slow, line = target_line()
    # Seed 0 of every task: Scratch never reaches 0.5, but one seed is not the target's figure.
    assert slow == {"tasks": 13, "of": 13, "whole": 0}
    assert "13 of 13 tasks with curves, 0 with every seed (**not measured yet**)" in line
    for task in tasks:
        for seed in GRID_SEEDS[1:]:
            scratch_curve(task, seed)
    slow, line = target_line()
    assert slow["whole"] == 13 and "(**met**)" in line


def test_each_curve_run_and_held_aside_cell_has_its_own_row_by_seed(tmp_path):
    from smart_agents.comparison.report import seed_runs_section
    from smart_agents.comparison.results import read_curves, read_held_aside, read_results

    out = tmp_path / "results"
    task = "walker-stand"

    def curve(method, seed, top):
        budgets = {
            str(b): {"eval": _score(task, top * k), "held_aside": _score(task, top * k)}
            for b, k in ((500, 0.25), (1000, 0.5), (2000, 0.75), (4000, 1.0))
        }
        _cell(out, task, method, seed, 0.3, steps=4000, budgets=budgets)

    for seed, top in ((1, 0.8), (0, 0.6)):  # written out of order; rows come by seed
        curve("bc-scratch", seed, top)
        _cell(out, task, "bc-scratch", seed, 0.3)
    curve("bc-smart-exploratory", 1, 0.8)
    # The pretrained cell (0.9), trained again: its candidate scores 0.4.
    folder = _cell(out, task, "bc-smart-exploratory", 1, 0.9)
    expert = get_task(task).expert_score
    held = {
        "task": task,
        "method": "bc-smart-exploratory",
        "seed": 1,
        "held_aside": _score(task, 0.4),
        "eval": _score(task, 0.4),
        "cell_mean": 0.9 * expert,
    }
    (folder / HELD_ASIDE).write_text(json.dumps(held))
    lines = seed_runs_section(read_results(out), read_curves(out), read_held_aside(out))
    rows = [x for x in lines if x.startswith(f"| {task} |")]
    curve_1 = "0.200 / 0.400 / 0.600 / 0.800"
    assert rows == [
        f"| {task} | 0 | 0.150 / 0.300 / 0.450 / 0.600 | - | 0.300, - |",
        f"| {task} | 1 | {curve_1} | {curve_1} | 0.300, 0.400 |",
        f"| {task} | 1 | {0.4 * expert:.1f} against {0.9 * expert:.1f} |",
    ]


def test_own_budgets_on_the_seeds_in_so_far_are_provisional_and_kept_out_of_the_target(tmp_path):
    from smart_agents.comparison.report import (
        OWN_BUDGET_LABEL,
        PROVISIONAL_OWN_BUDGET,
        curve_section,
        review_targets,
    )
    from smart_agents.comparison.results import read_curves, read_held_aside, read_results

    out = tmp_path / "results"
    tasks = TASKS[:2]

    def seed_in(task, seed):
        for method, gain in (("bc-scratch", 0.0), ("bc-smart-exploratory", 0.3)):
            # Best on held-aside episodes at 500 steps, on the final ones at 4,000.
            budgets = {
                str(b): {
                    "eval": _score(task, 0.2 + gain + (0.1 if b == 4000 else 0.0)),
                    "held_aside": _score(task, 0.2 + gain + (0.1 if b == 500 else 0.0)),
                }
                for b in (500, 1000, 2000, 4000)
            }
            _cell(out, task, method, seed, 0.2 + gain, steps=4000, budgets=budgets)
            held = {"held_aside": _score(task, 0.2 + gain), "eval": _score(task, 0.2 + gain)}
            folder = _cell(out, task, method, seed, 0.2 + gain)
            payload = {"task": task, "method": method, "seed": seed, **held}
            (folder / HELD_ASIDE).write_text(json.dumps(payload))

    def section():
        facts: dict = {}
        curves = read_curves(out)
        lines = curve_section(facts, read_results(out), curves, read_held_aside(out))
        target = next(x for x in review_targets(facts, [], curves) if "own budget" in x)
        return facts, lines, target

    for task in tasks:
        for seed in GRID_SEEDS[:2]:
            seed_in(task, seed)
    facts, lines, target = section()
    assert OWN_BUDGET_LABEL not in facts and facts[PROVISIONAL_OWN_BUDGET]["seeds"] == 2
    label = f"**{OWN_BUDGET_LABEL}, seeds 0, 1 only (provisional)** (2 tasks × 2 seeds)"
    assert label in lines
    assert "| 500[2] | 500[2] |" in next(x for x in lines if x.startswith(f"| {tasks[0]} |"))
    assert "on 2 seeds of 2 tasks so far 1.000" in target and "(**not measured yet**)" in target
    for task in tasks:
        seed_in(task, GRID_SEEDS[2])
    facts, lines, _ = section()
    # Every seed in: the comparison is the full one, and nothing is marked provisional.
    assert facts[OWN_BUDGET_LABEL]["seeds"] == 3 and PROVISIONAL_OWN_BUDGET not in facts
    assert not any("provisional" in x for x in lines)
    assert "| 500 | 500 |" in next(x for x in lines if x.startswith(f"| {tasks[0]} |"))

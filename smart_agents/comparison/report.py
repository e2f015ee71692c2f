"""The comparison's report: the paper's table, its targets and figures, and the zoo's model
cards, all regenerated from the ``results.json`` files the grid (:mod:`smart_agents.comparison.run`)
leaves under its ``--out`` folder.

Seed means and standard deviations per (task, method); the relative improvement over the
family's Scratch on the seeds both have, so that a grid part-way through compares like with
like; the issue's targets, judged on what is there so far.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from smart_agents import provenance as prov
from smart_agents.catalog import COMPARISON_TASKS, NEW_DOMAIN_TASKS, PAPER_TASKS, get_task
from smart_agents.comparison import stats
from smart_agents.comparison.results import (
    NOT_RECORDED,
    cell_minutes,
    collect_results,
    paired,
    read_curves,
    read_held_aside,
    read_results,
)
from smart_agents.comparison.spec import (
    CURVE_BUDGETS,
    CURVE_METHODS,
    CURVE_STEPS,
    GRID_SEEDS,
    GRID_STARTS,
    HELD_ASIDE_EPISODES,
    HELD_ASIDE_SEED,
    METHODS,
    NEW_DOMAIN_EXPERT_FRACTION,
    NEW_DOMAINS,
    SCRATCH,
    Run,
    grid,
)
from smart_agents.files import atomic_write_text
from smart_agents.finetune import Recipe
from smart_agents.resources import zoo_dir

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def summarize(scores: dict[tuple[str, str], dict[int, float]]) -> list[dict[str, Any]]:
    """One row per (task, method): seed mean and std of the normalised score, relative
    improvement over the same family's Scratch, and the seeds it has.

    The improvement compares the two on the seeds both have, so that a grid part-way through
    does not set one method's seeds against other seeds of Scratch."""
    rows = []
    for (task, method), by_seed in sorted(scores.items()):
        values = np.array(list(by_seed.values()))
        pairs = paired(scores, task, method, SCRATCH[METHODS[method].family])
        rel = None
        if pairs and method not in SCRATCH.values():
            ours, base = (float(x) for x in np.mean(pairs, axis=0))
            rel = (ours - base) / base if base else None
        rows.append(
            {
                "task": task,
                "method": method,
                "mean": float(values.mean()),
                # The sample std (ddof 1): three seeds' population std reads ~18% too small.
                "std": float(values.std(ddof=1)) if len(values) > 1 else 0.0,
                "seeds": sorted(by_seed),
                "relative_improvement": rel,
            }
        )
    return rows


def _ordered(names, order: Sequence[str]) -> list[str]:
    """``names`` in ``order`` first (the paper's task order, METHODS' order), then the rest."""
    names = set(names)
    return [n for n in order if n in names] + sorted(names - set(order))


def _lacks_seeds(row: dict[str, Any]) -> bool:
    """Whether a summary row has fewer seeds than the grid runs (marked [n] in the table)."""
    return len(row["seeds"]) < len(GRID_SEEDS)


def _table(rows: list[dict[str, Any]], methods: list[str]) -> list[str]:
    tasks = _ordered((r["task"] for r in rows), COMPARISON_TASKS)
    cell = {(r["task"], r["method"]): r for r in rows}
    lines = ["| task | " + " | ".join(methods) + " |", "|---|" + "---:|" * len(methods)]
    for task in tasks:
        cells = []
        for m in methods:
            r = cell.get((task, m))
            if r is None:
                cells.append("-")
                continue
            rel = r["relative_improvement"]
            extra = f" ({rel:+.0%})" if rel is not None else ""
            n = f" [{len(r['seeds'])}]" if _lacks_seeds(r) else ""
            spread = f" ± {r['std']:.3f}" if len(r["seeds"]) > 1 else ""  # none from one seed
            cells.append(f"{r['mean']:.3f}{spread}{extra}{n}")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    means = []
    for m in methods:
        values = [cell[(t, m)]["mean"] for t in tasks if (t, m) in cell]
        means.append(f"{np.mean(values):.3f} ({len(values)})" if values else "-")
    lines.append("| **mean (tasks)** | " + " | ".join(means) + " |")
    # Methods run on some tasks only (the baselines' four) are compared on the tasks they share.
    shared = [t for t in tasks if all((t, m) in cell for m in methods)]
    if shared and len(shared) < len(tasks):
        means = [f"{np.mean([cell[(t, m)]['mean'] for t in shared]):.3f}" for m in methods]
        label = f"**mean ({len(shared)} task{'s' * (len(shared) > 1)} every column has)**"
        lines.append(f"| {label} | " + " | ".join(means) + " |")
    return lines


def report(out: Path, cards: Path | None = None, experts: Path | None = None) -> Path | None:
    """Write ``paper_table.md``, ``paper_table.png``, ``performance_profiles.png`` and
    ``finetuning_curves.png`` (and ``learning_curves.png`` with curves) from the results under
    ``out``; ``cards``: the data cards, ``experts``: the SAC experts (default: the zoo's)."""
    results = read_results(out)
    scores = collect_results(results)
    rows = summarize(scores)
    if not rows:
        return None
    methods = _ordered((r["method"] for r in rows), list(METHODS))
    # The paper's tables and targets are its ten tasks'; the new domains have their section.
    new_rows = [r for r in rows if r["task"] in NEW_DOMAIN_TASKS]
    rows = [r for r in rows if r["task"] not in NEW_DOMAIN_TASKS]
    paper_scores = {k: v for k, v in scores.items() if k[0] not in NEW_DOMAIN_TASKS}
    lines = [
        "# The comparison",
        "",
        "Normalised score (return / the catalog's expert score) of the last checkpoint over "
        "50 fresh episodes: mean ± sample std over seeds (relative improvement over the family's "
        "Scratch)."
        + (" [n]: only n seeds so far." if any(map(_lacks_seeds, rows)) else "")
        + " Made by `smart-agents paper-table`.",
    ]
    for family, title in (("bc", "BC from 20 expert episodes"), ("rtg", "RTG from Sampled Replay")):
        columns = [m for m in methods if METHODS[m].family == family]
        if columns:
            lines += ["", f"## {title}", "", *_table(rows, columns)]
    lines.append("")
    for method in methods:
        rels = [r["relative_improvement"] for r in rows if r["method"] == method]
        rels = [x for x in rels if x is not None]
        if rels:
            wins = sum(x > 0 for x in rels)
            won, pairs = seed_wins(paper_scores, method)
            lines.append(
                f"- {method}: beats Scratch on {wins} of {len(rels)} tasks (on {won} of {pairs} "
                f"task-seed pairs), mean relative improvement {np.mean(rels):+.1%}"
            )
    facts: dict[str, dict[str, Any]] = {}
    lines += ["", "## Statistics over tasks (rliable)", "", *statistics_section(results, facts)]
    if plot_profiles(results, out / "performance_profiles.png") is not None:
        lines += [
            "",
            "Performance profiles (the share of a start's runs above each score, bootstrap "
            "bands): `performance_profiles.png`.",
        ]
    curves, held = read_curves(out), read_held_aside(out)
    if curves:
        lines += ["", "## Learning curves and each start at its own budget", ""]
        lines += curve_section(facts, results, curves, held)
        plot_learning_curves(curves, results, held, out / "learning_curves.png")
    experts = experts if experts is not None else zoo_dir() / "experts"
    lines += ["", "## New unseen domains", "", *new_domain_section(facts, new_rows, experts)]
    lines += [
        "",
        "## Targets",
        "",
        *targets(rows, paper_scores),
        *review_targets(facts, results, curves),
    ]
    lines += ["", "## Cells run", "", *coverage(paper_scores, cell_minutes(results))]
    lines += ["", *reviewer_coverage(curves, held)]
    lines += [
        "",
        "## Data",
        "",
        "Cells, by the data they learned from (each records the sha256 of its dataset's "
        "meta.json; the data cards in zoo/data/cards record the one they describe) and the "
        "precision they trained in (bf16 where the CPU computes it natively, else fp32).",
        "",
        *data_versions(results, cards if cards is not None else zoo_dir() / "data" / "cards"),
        "",
        *pair_agreement(results),
    ]
    if curves or held:
        lines += ["", "## Runs by seed", "", *seed_runs_section(results, curves, held)]
    path = out / "paper_table.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    plot_grid(rows + new_rows, scores, out / "paper_table.png")
    plot_curves(results, out / "finetuning_curves.png")
    return path


def reviewer_coverage(
    curves: list[dict[str, Any]], held: dict[tuple[str, str, int], dict[str, Any]]
) -> list[str]:
    """How many of the learning curves and held-aside scores the reviewer's comparison asks for
    are in: per method, on the paper's ten tasks and on the kept new domains' (any so far)."""
    lines = [
        f"| learning curves ({CURVE_STEPS} steps) and held-aside scores | curves | "
        "held-aside cells | of (each) |",
        "|---|---:|---:|---:|",
    ]
    for method in CURVE_METHODS:
        for label, tasks, wanted in (
            ("the paper's ten", PAPER_TASKS, len(PAPER_TASKS)),
            ("new domains", NEW_DOMAIN_TASKS, NEW_DOMAINS),
        ):
            n_curves = sum(p["method"] == method and p["task"] in tasks for p in curves)
            n_held = sum(m == method and t in tasks for t, m, _ in held)
            want = wanted * len(GRID_SEEDS)
            lines.append(f"| {method}, {label} | {n_curves} | {n_held} | {want} |")
    return lines


def seed_wins(scores: dict[tuple[str, str], dict[int, float]], method: str) -> tuple[int, int]:
    """On how many (task, seed) pairs ``method`` scores above its family's Scratch, of the
    pairs both have: how often it wins, beside by how much on average."""
    scratch = SCRATCH[METHODS[method].family]
    pairs = [p for task, m in scores if m == method for p in paired(scores, task, m, scratch)]
    return sum(ours > base for ours, base in pairs), len(pairs)


def coverage(
    scores: dict[tuple[str, str], dict[int, float]],
    minutes: dict[str, dict[str, list[float]]] | None = None,
) -> list[str]:
    """How much of the whole grid (every method, task and seed) has results, method by method,
    and the median minutes a finished cell took: a partial table says what it rests on and
    roughly what the rest will cost (a resumed cell counts only its last part)."""
    minutes = minutes or {}
    full = grid(PAPER_TASKS, list(METHODS), GRID_SEEDS)
    lines = [
        "| method | cells with results | of | minutes per cell (median, by precision) |",
        "|---|---:|---:|---:|",
    ]
    total = 0
    for method in METHODS:
        cells = [run for run in full if run.method == method]
        done = sum(run.seed in scores.get((run.task, method), {}) for run in cells)
        took = "; ".join(
            f"{np.median(m):.1f} {precision}"
            for precision, m in sorted(minutes.get(method, {}).items())
        )
        took = took or "-"
        lines.append(f"| {method} | {done} | {len(cells)} | {took} |")
        total += done
    return [*lines, "", f"{total} of the grid's {len(full)} cells have results."]


# The data card that describes each family's downstream dataset (examples/build_zoo.py).
DATA_CARD = {"bc": "expert-demos", "rtg": "sampled-replay"}


def _same(a: dict[str, Any], b: dict[str, Any], field: str, fallback: str) -> bool | None:
    """Whether two cells agree on a provenance ``field`` (their ``fallback`` top-level record
    where a cell predates provenance); None when either does not say."""

    def value(cell):
        known = cell.get("provenance", {}).get(field, prov.UNKNOWN)
        return cell.get(fallback) if known == prov.UNKNOWN else known

    x, y = value(a), value(b)
    return None if x is None or y is None else x == y


def pair_checks(results: list[dict[str, Any]]) -> list[tuple[Run, Run, bool | None]]:
    """Every pair the verdicts use (a start and its Scratch, on one task and seed) and whether
    its arms ran the same way: the same precision, on the same data (None: a cell made before
    cells recorded them). A pair whose arms differ compares machines as well as starts."""
    cells = {(p["task"], p["method"], int(p["seed"])): p for p in results}
    pairs = []
    for _, ours, base in COMPARED:
        for (task, method, seed), a in sorted(cells.items()):
            b = cells.get((task, base, seed))
            if method != ours or b is None:
                continue
            checks = [
                _same(a, b, "precision", "precision"),
                _same(a, b, "data_fingerprint", "dataset_sha256"),
            ]
            same = False if False in checks else None if None in checks else True
            pairs.append((Run(task, ours, seed), Run(task, base, seed), same))
    return pairs


def pair_agreement(results: list[dict[str, Any]]) -> list[str]:
    """How many of the pairs the verdicts use ran the same way (:func:`pair_checks`)."""
    pairs = pair_checks(results)
    same = sum(s is True for *_, s in pairs)
    unknown = sum(s is None for *_, s in pairs)
    differing = [f"{a.method} {a.task} s{a.seed}" for a, _, s in pairs if s is False]
    lines = [
        f"Pairs the verdicts use (a start and its Scratch on one task and seed): {same} ran the "
        f"same way (precision and data), **{len(differing)} differ**, {unknown} cannot tell (a "
        "cell made before cells recorded their precision or data)."
    ]
    if differing:
        lines += ["", "Differing: " + ", ".join(differing) + "."]
    return lines


def data_versions(results: list[dict[str, Any]], cards: Path) -> list[str]:
    """A table, per family, of how many cells learned from the data its committed card
    describes and how many from a copy made again elsewhere (the same command and seed on
    another CPU can give other floats, an expert's actions, hence other demonstrations), and
    in which precision they trained."""
    data: dict[str, Counter[str]] = {}
    differ: dict[str, set[str]] = {}
    precisions: dict[str, Counter[str]] = {}
    made: dict[Path, str | None] = {}  # card -> the sha256 it records, each card read once
    for payload in results:
        family = METHODS[payload["method"]].family
        card = cards / f"{DATA_CARD[family]}-{payload['task']}.json"
        if card not in made:
            made[card] = json.loads(card.read_text())["meta_sha256"] if card.is_file() else None
        got = payload.get("dataset_sha256")
        kind = NOT_RECORDED if got is None else "card" if got == made[card] else "other"
        data.setdefault(family, Counter())[kind] += 1
        if kind == "other":
            differ.setdefault(family, set()).add(payload["task"])
        precisions.setdefault(family, Counter())[payload.get("precision") or NOT_RECORDED] += 1
    lines = [
        "| family | the card's data | another copy | data not recorded | precision |",
        "|---|---:|---:|---:|---|",
    ]
    for family, c in data.items():
        tasks = f" ({', '.join(sorted(differ[family]))})" if differ.get(family) else ""
        trained = ", ".join(f"{n} {p}" for p, n in sorted(precisions[family].items()))
        lines.append(
            f"| {family} | {c['card']} | {c['other']}{tasks} | {c[NOT_RECORDED]} | {trained} |"
        )
    return lines


# The paper's claim at this machine's scale (the comparison issue): method -> (tasks it must
# beat Scratch on, of the ten; mean relative improvement it must reach, or None).
TARGETS = {"bc-smart-exploratory": (8, 0.20), "rtg-smart-exploratory": (7, None)}


RANDOM_TO_EXPLORATORY = 0.9  # smart-random's mean normalised score / smart-exploratory's


def targets(
    rows: list[dict[str, Any]], scores: dict[tuple[str, str], dict[int, float]]
) -> list[str]:
    """Each target, what the results give, and whether it is met (on the tasks there so far;
    smart-random against smart-exploratory on the task-seed pairs both have)."""
    lines = []
    for method, (wins_needed, rel_needed) in TARGETS.items():
        rels = [r["relative_improvement"] for r in rows if r["method"] == method]
        rels = [x for x in rels if x is not None]
        if not rels:
            continue
        wins, mean_rel = sum(x > 0 for x in rels), float(np.mean(rels))
        met = wins >= wins_needed * len(rels) / len(PAPER_TASKS) and (
            rel_needed is None or mean_rel >= rel_needed
        )
        need = f"at least {wins_needed} of {len(PAPER_TASKS)}" + (
            f", mean relative improvement >= {rel_needed:+.0%}" if rel_needed is not None else ""
        )
        lines.append(
            f"- {method} beats Scratch on {wins} of {len(rels)} tasks, mean {mean_rel:+.1%} "
            f"(target: {need}): **{'met' if met else 'missed'}**"
        )
    by_task = {
        task: paired(scores, task, "bc-smart-random", "bc-smart-exploratory")
        for task, method in scores
        if method == "bc-smart-random"
    }
    pairs = [p for task_pairs in by_task.values() for p in task_pairs]
    if pairs:
        random_mean, explo_mean = np.mean(pairs, axis=0)
        ratio = random_mean / explo_mean if explo_mean else np.nan
        tasks = sum(bool(task_pairs) for task_pairs in by_task.values())
        lines.append(
            f"- bc-smart-random's mean normalised score is {ratio:.2f}x bc-smart-exploratory's "
            f"on {tasks} tasks ({len(pairs)} task-seed pairs) (target: >= "
            f"{RANDOM_TO_EXPLORATORY}x): **{'met' if ratio >= RANDOM_TO_EXPLORATORY else 'missed'}**"
        )
    if lines and len({r["task"] for r in rows}) < len(PAPER_TASKS):
        lines.append("- (the grid is not complete: win counts are scaled to the tasks so far)")
    if lines and any(map(_lacks_seeds, rows)):
        fewest = min(len(r["seeds"]) for r in rows)
        lines.append(
            f"- (some cells have only {fewest} of the {len(GRID_SEEDS)} seeds so far: the "
            "targets are judged on the means of all of them)"
        )
    return lines


def plot_grid(
    rows: list[dict[str, Any]], scores: dict[tuple[str, str], dict[int, float]], path: Path
) -> Path:
    """Per-task bars of each method's seed mean, with every seed as a dot; one panel per family."""
    from matplotlib.figure import Figure

    families = [f for f in SCRATCH if any(METHODS[r["method"]].family == f for r in rows)]
    tasks = _ordered((r["task"] for r in rows), COMPARISON_TASKS)
    fig = Figure(figsize=(max(6.0, 1.1 * len(tasks)), 3.2 * len(families)), layout="constrained")
    axes = fig.subplots(len(families), 1, squeeze=False)[:, 0]
    for ax, family in zip(axes, families):
        methods = _ordered(
            (r["method"] for r in rows if METHODS[r["method"]].family == family), list(METHODS)
        )
        width = 0.8 / len(methods)
        for j, method in enumerate(methods):
            xs = np.arange(len(tasks)) + (j - (len(methods) - 1) / 2) * width
            by_task = [list(scores.get((t, method), {}).values()) for t in tasks]
            ax.bar(xs, [np.mean(v) if v else np.nan for v in by_task], width, label=method)
            for x, seeds in zip(xs, by_task):
                ax.scatter([x] * len(seeds), seeds, s=8, color="black", zorder=3)
        _mark_roles(ax, tasks)
        ax.set_xticks(np.arange(len(tasks)), tasks, rotation=30, ha="right")
        ax.set_ylabel("normalised score")
        ax.set_title(family.upper(), fontsize=9)
        ax.legend(fontsize=7, ncol=2)
        ax.grid(axis="y", alpha=0.3)
    fig.savefig(path, dpi=120)
    return path


# How the comparison groups its tasks (the catalog's roles), as the bar charts label them.
ROLE_LABELS = {
    "pretrain": "pretraining tasks",
    "unseen-task": "unseen tasks",
    "unseen-domain": "unseen domains",
    "new-domain": "new domains",
}


def role_groups(tasks: Sequence[str]) -> list[tuple[int, int, str]]:
    """The runs of neighbouring tasks of one catalog role, ``(first index, end index, role)``."""
    groups: list[tuple[int, int, str]] = []
    for i, task in enumerate(tasks):
        role = get_task(task).role
        if groups and groups[-1][2] == role:
            groups[-1] = (groups[-1][0], i + 1, role)
        else:
            groups.append((i, i + 1, role))
    return groups


def _mark_roles(ax, tasks: list[str]) -> None:
    """A dashed line between the task groups and each group's name above its bars."""
    for start, end, role in role_groups(tasks):
        if start:
            ax.axvline(start - 0.5, color="grey", linestyle="--", linewidth=0.8)
        ax.text(
            (start + end - 1) / 2,
            1.0,
            ROLE_LABELS.get(role, role),
            transform=ax.get_xaxis_transform(),
            ha="center",
            va="bottom",
            fontsize=7,
            color="grey",
        )


def plot_curves(results: list[dict[str, Any]], path: Path) -> Path | None:
    """Finetuning curves: each cell's validation loss (else its training loss) against the
    step, one panel per task, one colour per method, one line per seed."""
    from matplotlib.figure import Figure

    curves: dict[str, list[tuple[str, list[float], list[float]]]] = {}
    for payload in results:
        curve = payload.get("curve") or {}
        key = "val_loss" if curve.get("val_loss") else "loss"
        if curve.get(key):
            curves.setdefault(payload["task"], []).append(
                (payload["method"], curve[f"{key}_step"], curve[key])
            )
    if not curves:
        return None
    tasks = _ordered(curves, COMPARISON_TASKS)
    cols = min(5, len(tasks))
    rows_n = -(-len(tasks) // cols)
    fig = Figure(figsize=(3.0 * cols, 2.6 * rows_n), layout="constrained")
    axes = fig.subplots(rows_n, cols, squeeze=False).ravel()
    colours = {m: f"C{i}" for i, m in enumerate(METHODS)}
    for ax, task in zip(axes, tasks):
        seen = set()
        for method, steps, values in curves[task]:
            label = None if method in seen else method
            seen.add(method)
            ax.plot(steps, values, color=colours.get(method), lw=0.8, alpha=0.8, label=label)
        ax.set_title(task, fontsize=9)
        ax.set_yscale("log")
        ax.set_xlabel("step", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[len(tasks) :]:
        ax.set_visible(False)
    axes[0].set_ylabel("validation (else training) loss", fontsize=8)
    axes[0].legend(fontsize=6)
    fig.savefig(path, dpi=110)
    return path


CARD_SECTION = "## Downstream results (the comparison)"


def update_model_cards(rows: list[dict[str, Any]], zoo: Path) -> list[Path]:
    """Write (or rewrite) each pretrained zoo checkpoint's measured downstream results into its
    model card: per task, the seed mean of every method that starts from it, beside Scratch."""
    written = []
    cell = {(r["task"], r["method"]): r for r in rows}
    zoo_starts = [m.start for m in METHODS.values() if not m.scratch and m.start is not None]
    for start in dict.fromkeys(s for s in zoo_starts if s not in GRID_STARTS):
        card = zoo / start / "README.md"
        methods = [n for n, m in METHODS.items() if m.start == start and not m.scratch]
        columns = [c for m in methods for c in (SCRATCH[METHODS[m].family], m)]
        columns = list(dict.fromkeys(c for c in columns if any(k[1] == c for k in cell)))
        if not card.is_file() or not any(c in methods for c in columns):
            continue
        table = _table([r for r in rows if r["method"] in columns], columns)
        section = [
            CARD_SECTION,
            "",
            "Normalised score of the last checkpoint over 50 fresh episodes, mean ± std over seeds "
            "(relative improvement over Scratch), from `smart-agents paper-table` "
            "(`results/paper_table.md`):",
            "",
            *table,
            "",
        ]
        text = card.read_text()
        if CARD_SECTION in text:  # replace the old section, up to the next one
            head, rest = text.split(CARD_SECTION, 1)
            tail = rest[rest.index("\n## ") + 1 :] if "\n## " in rest else ""
            text = head.rstrip("\n") + "\n\n" + "\n".join(section) + ("\n" + tail if tail else "")
        else:
            text = text.rstrip("\n") + "\n\n" + "\n".join(section)
        atomic_write_text(card, text)
        written.append(card)
    return written


# -- statistics over tasks ------------------------------------------------------------------

# The comparisons the statistics make: (family, start, its Scratch). smart-random is BC's check
# that the data, not the pretraining's exploration, carries the gain.
COMPARED = (
    ("bc", "bc-smart-exploratory", "bc-scratch"),
    ("bc", "bc-smart-random", "bc-scratch"),
    ("rtg", "rtg-smart-exploratory", "rtg-scratch"),
)
NO_IMPROVEMENT = 0.5  # the probability of improvement of two equal starts


def matched(
    cells: dict[tuple[str, str, int], dict[str, Any]], ours: str, base: str
) -> tuple[list[str], np.ndarray, np.ndarray, list[list[float]], list[list[float]]]:
    """The tasks where both starts have every grid seed, their ``(seeds, tasks)`` score
    matrices, and each arm's per-cell episode returns (for the failure share)."""
    tasks = [
        t
        for t in _ordered({t for t, _, _ in cells}, COMPARISON_TASKS)
        if all((t, m, s) in cells for m in (ours, base) for s in GRID_SEEDS)
    ]

    def matrix(method):
        return np.array(
            [[cells[(t, method, s)]["normalized_score"] for t in tasks] for s in GRID_SEEDS]
        ).reshape(len(GRID_SEEDS), len(tasks))

    def returns(method):
        return [cells[(t, method, s)].get("returns") for t in tasks for s in GRID_SEEDS]

    return tasks, matrix(ours), matrix(base), returns(ours), returns(base)


def _grid_cells(results: list[dict[str, Any]]) -> dict[tuple[str, str, int], dict[str, Any]]:
    return {(p["task"], p["method"], int(p["seed"])): p["results"][p["method"]] for p in results}


def _experts(tasks: Sequence[str], seeds: int = len(GRID_SEEDS)) -> list[float]:
    return [get_task(t).expert_score for t in tasks for _ in range(seeds)]


def comparison_lines(
    facts: dict[str, dict[str, Any]],
    label: str,
    tasks: list[str],
    ours: np.ndarray,
    base: np.ndarray,
    returns: tuple[list[list[float]], list[list[float]]],
    names: tuple[str, str],
) -> list[str]:
    """The statistics table of one start against Scratch on ``tasks`` (score matrices of
    ``(seeds, tasks)``), and its verdicts; its estimates go into ``facts[label]`` for the
    targets."""
    seeds = ours.shape[0]
    experts = _experts(tasks, seeds)
    poi = stats.probability_of_improvement(ours, base)
    iqm_diff = stats.iqm_difference(ours, base)
    mean_diff = stats.mean_difference(ours, base)
    # Tasks resampled too: what the same starts would do on other tasks like these.
    poi_t = stats.probability_of_improvement(ours, base, over_tasks=True)
    iqm_t = stats.iqm_difference(ours, base, over_tasks=True)
    mean_t = stats.mean_difference(ours, base, over_tasks=True)
    lines = [
        f"**{label}** ({len(tasks)} tasks × {seeds} seeds)",
        "",
        "| start | IQM | mean | failed episodes |",
        "|---|---|---|---:|",
    ]
    for name, matrix, rets in ((names[1], base, returns[1]), (names[0], ours, returns[0])):
        lines.append(
            f"| {name} | {stats.iqm_estimate(matrix)} | {stats.mean_estimate(matrix)} | "
            f"{_share(stats.failure_share(rets, experts))} |"
        )
    facts[label] = {
        "poi": (poi, poi_t),
        "iqm": (iqm_diff, iqm_t),
        "tasks": len(tasks),
        "seeds": seeds,
    }
    lines += [
        "",
        f"- {names[0]} over {names[1]}: probability of improvement {poi}, tasks resampled "
        f"too [{poi_t.low:.3f}, {poi_t.high:.3f}] (no effect: {NO_IMPROVEMENT}): "
        f"**{stats.verdict(poi, NO_IMPROVEMENT, poi_t)}**",
        f"- IQM difference {iqm_diff}, tasks resampled too [{iqm_t.low:.3f}, {iqm_t.high:.3f}]: "
        f"**{stats.verdict(iqm_diff, 0.0, iqm_t)}**",
        f"- mean difference {mean_diff}, tasks resampled too [{mean_t.low:.3f}, "
        f"{mean_t.high:.3f}]: **{stats.verdict(mean_diff, 0.0, mean_t)}**",
        f"- ratio of means {stats.ratio_of_means(ours, base):+.1%}; median per-task change "
        f"{stats.median_change(ours, base):+.3f}",
        "",
    ]
    return lines


def _share(x: float) -> str:
    return "-" if np.isnan(x) else f"{x:.0%}"


def plot_profiles(results: list[dict[str, Any]], path: Path) -> Path | None:
    """rliable's performance profiles of :func:`profile_panels`, at ``path`` (None: no panel)."""
    panels = profile_panels(results)
    return stats.performance_profile_figure(panels, path) if panels else None


def profile_panels(results: list[dict[str, Any]]) -> dict[str, dict[str, np.ndarray]]:
    """Per family, the ``(seeds, tasks)`` score matrices of its Scratch and the starts compared
    with it that have cells, on the tasks where every one of them has every seed, titled by
    the family and that count."""
    cells = _grid_cells(results)
    panels = {}
    for family in SCRATCH:
        run = {m for _, m, _ in cells}
        starts = [SCRATCH[family], *dict.fromkeys(o for f, o, _ in COMPARED if f == family)]
        starts = [m for m in starts if m in run]
        if len(starts) < 2:  # a profile compares a start with its Scratch
            continue
        tasks = [
            t
            for t in _ordered({t for t, _, _ in cells}, COMPARISON_TASKS)
            if all((t, m, s) in cells for m in starts for s in GRID_SEEDS)
        ]
        if tasks:
            title = f"{family.upper()} ({len(tasks)} task{'s' * (len(tasks) > 1)} × "
            panels[f"{title}{len(GRID_SEEDS)} seeds)"] = {
                m: np.array(
                    [[cells[(t, m, s)]["normalized_score"] for t in tasks] for s in GRID_SEEDS]
                )
                for m in starts
            }
    return panels


def statistics_section(
    results: list[dict[str, Any]], facts: dict[str, dict[str, Any]]
) -> list[str]:
    """rliable's aggregates of each start against its Scratch on the grid's cells."""
    cells = _grid_cells(results)
    lines = [
        "Normalised scores of the grid's cells (1,000 steps); IQM and mean over tasks and seeds "
        f"with stratified-bootstrap 95% intervals ({stats.BOOTSTRAP_REPS} resamples of each "
        "arm's seeds within each task). A failed episode returns under "
        f"{stats.FAILURE_FRACTION:.0%} of the expert score. Beside them, the intervals with "
        "the tasks resampled too (rliable's task bootstrap: other tasks like these). A verdict "
        "is *shown* only when both intervals exclude no effect, else *not shown*.",
        "",
    ]
    for family, ours, base in COMPARED:
        tasks, a, b, ra, rb = matched(cells, ours, base)
        if tasks:
            label = f"{family.upper()}: {ours} against {base}"
            lines += comparison_lines(facts, label, tasks, a, b, (ra, rb), (ours, base))
    return lines[:-1] if lines[-1] == "" else lines


# -- learning curves and each start at its own budget ---------------------------------------

GRID_STEPS = Recipe().steps  # a grid cell's budget
GRID_CELL = f"{GRID_STEPS} (cell)"  # the budget candidate a grid cell is, beside a curve's


def budget_candidates(
    curves: list[dict[str, Any]], held: dict[tuple[str, str, int], dict[str, Any]]
) -> dict[tuple[str, str], dict[str, dict[int, dict[str, Any]]]]:
    """{(task, method): {candidate: {seed: {"eval": score, "held_aside": score}}}}: every
    checkpoint a start could be reported at, each scored on both sets of episodes."""
    found: dict[tuple[str, str], dict[str, dict[int, dict[str, Any]]]] = {}
    for p in curves:
        for budget, scores in p["budgets"].items():
            by_seed = found.setdefault((p["task"], p["method"]), {}).setdefault(budget, {})
            by_seed[int(p["seed"])] = scores
    for (task, method, seed), p in held.items():
        found.setdefault((task, method), {}).setdefault(GRID_CELL, {})[seed] = p
    return found


# Every checkpoint a start is chosen among: its curve's budgets and its grid cell.
BUDGET_CANDIDATES = (*(str(b) for b in CURVE_BUDGETS), GRID_CELL)


def own_budget(
    candidates: dict[str, dict[int, dict[str, Any]]], seeds: Sequence[int] = GRID_SEEDS
) -> str | None:
    """The candidate with the best mean held-aside score over ``seeds``: chosen on held-aside
    episodes only, and only once every candidate is scored on every one of them (None before,
    so that a budget chosen among some of them is never reported)."""
    complete = {c: by_seed for c, by_seed in candidates.items() if all(s in by_seed for s in seeds)}
    if not set(BUDGET_CANDIDATES) <= set(complete):
        return None
    return max(
        complete,
        key=lambda c: np.mean([complete[c][s]["held_aside"]["normalized_score"] for s in seeds]),
    )


def own_budget_lines(
    facts: dict[str, dict[str, Any]],
    label: str,
    candidates: dict[tuple[str, str], dict[str, dict[int, dict[str, Any]]]],
    tasks: Sequence[str],
    seeds: Sequence[int],
    names: tuple[str, str],
) -> list[str]:
    """:func:`comparison_lines` of both starts at their own budgets over ``seeds``, on the
    tasks where both have one (none: no lines)."""
    picks = {(t, m): own_budget(candidates.get((t, m), {}), seeds) for t in tasks for m in names}
    both = [t for t in tasks if all(picks[(t, m)] is not None for m in names)]
    if not both:
        return []

    def at_budget(method):
        chosen = [candidates[(t, method)][picks[(t, method)]] for t in both]
        matrix = np.array([[p[s]["eval"]["normalized_score"] for p in chosen] for s in seeds])
        return matrix, [p[s]["eval"].get("returns") for p in chosen for s in seeds]

    (a, ra), (b, rb) = at_budget(names[0]), at_budget(names[1])
    return ["", *comparison_lines(facts, label, both, a, b, (ra, rb), names)]


def provisional_seeds(
    candidates: dict[tuple[str, str], dict[str, dict[int, dict[str, Any]]]],
    tasks: Sequence[str],
    names: tuple[str, str],
) -> tuple[int, ...]:
    """The longest leading run of the grid's seeds, short of all of them, on which more tasks
    have both starts' budgets than on every seed (empty: none)."""

    def count(seeds):
        return sum(
            all(own_budget(candidates.get((t, m), {}), seeds) is not None for m in names)
            for t in tasks
        )

    full = count(GRID_SEEDS)
    for k in range(len(GRID_SEEDS) - 1, 0, -1):
        if count(GRID_SEEDS[:k]) > full:
            return tuple(GRID_SEEDS[:k])
    return ()


def steps_to_reach(curve: dict[int, float], target: float) -> int | None:
    """The first budget at which a seed-mean curve ``{steps: score}`` reaches ``target``."""
    return next((b for b, score in sorted(curve.items()) if score >= target), None)


def _runs(curves: list[dict[str, Any]], task: str, method: str) -> list[dict[str, Any]]:
    """A start's curve runs on a task, one per seed it has."""
    return [p for p in curves if (p["task"], p["method"]) == (task, method)]


def _curve_means(
    curves: list[dict[str, Any]], task: str, method: str, seeds: set[int] | None = None
) -> dict[int, list[float]]:
    """``{steps: [score per seed]}`` of a start's curves on a task (only ``seeds``, if given)."""
    by_budget: dict[int, list[float]] = {}
    for p in _runs(curves, task, method):
        if seeds is None or int(p["seed"]) in seeds:
            for b, scores in p["budgets"].items():
                by_budget.setdefault(int(b), []).append(scores["eval"]["normalized_score"])
    return by_budget


def _cell_scores(
    grid: dict[tuple[str, str, int], dict[str, Any]],
    held: dict[tuple[str, str, int], dict[str, Any]],
    task: str,
    method: str,
) -> dict[int, float]:
    """A start's 1,000-step scores on the grid's episodes, ``{seed: score}`` for the seeds it
    has, as its budget candidate's checkpoint scored them: one trained on the curves' data
    where the cell was trained again, so that Scratch's curve is measured against the same
    demonstrations."""
    scores = {}
    for seed in GRID_SEEDS:
        key = (task, method, seed)
        if key in held:
            scores[seed] = float(held[key]["eval"]["normalized_score"])
        elif key in grid:
            scores[seed] = float(grid[key]["normalized_score"])
    return scores


def curve_section(
    facts: dict[str, dict[str, Any]],
    results: list[dict[str, Any]],
    curves: list[dict[str, Any]],
    held: dict[tuple[str, str, int], dict[str, Any]],
    ours: str = "bc-smart-exploratory",
    base: str = "bc-scratch",
) -> list[str]:
    """Each task's curves, each start's own budget (chosen on held-aside episodes, scored on
    the grid's), the headline at those budgets, and the steps Scratch needs."""
    grid = _grid_cells(results)
    candidates = budget_candidates(curves, held)
    tasks = _ordered({t for t, _ in candidates}, COMPARISON_TASKS)
    lines = [
        f"One {CURVE_STEPS}-step run per cell (the recipe's schedule over all its steps), its "
        "weights scored at each budget on the grid's 50 episodes (seed means); each start's "
        "budget is its candidate (the curve's budgets, and the grid's 1,000-step cell, "
        f"`{GRID_CELL}`) with the best mean "
        f"score on {HELD_ASIDE_EPISODES} held-aside episodes (seeds from {HELD_ASIDE_SEED}). "
        "Figure: `learning_curves.png`.",
        "",
        f"| task | {base} curve | {ours} curve | {base} budget | {ours} budget | "
        f"steps {base} needs to reach {ours}'s 1,000-step score |",
        "|---|---|---|---|---|---|",
    ]
    names = (ours, base)
    # While the last seeds' curves are still coming in: the budgets and comparison on the
    # seeds that are, marked as such and kept out of the targets, which count every seed.
    early_seeds = provisional_seeds(candidates, tasks, names)
    slow, whole = [], 0  # whole: tasks whose Scratch curve and target have every seed
    for task in tasks:
        row = [task]
        for method in (base, ours):
            means = _curve_means(curves, task, method)
            row.append(
                " ".join(
                    f"{b}:{np.mean(v):.2f}" + (f"[{len(v)}]" if len(v) < len(GRID_SEEDS) else "")
                    for b, v in sorted(means.items())
                )
                or "-"
            )
        for method in (base, ours):
            pick = own_budget(candidates.get((task, method), {}))
            early = (
                own_budget(candidates.get((task, method), {}), early_seeds) if early_seeds else None
            )
            row.append(pick or (f"{early}[{len(early_seeds)}]" if early else "-"))
        # Scratch's curve against the target on the same seeds, so that a seed one side
        # lacks cannot move the count while the curves are still coming in.
        target = _cell_scores(grid, held, task, ours)
        seeds = set(target) & {int(p["seed"]) for p in _runs(curves, task, base)}
        if seeds:
            means = _curve_means(curves, task, base, seeds)
            curve = {b: float(np.mean(v)) for b, v in means.items()}
            reach = steps_to_reach(curve, float(np.mean([target[s] for s in seeds])))
            row.append(f"{reach}" if reach else f"not within {max(curve)}")
            slow.append(reach is None or reach > 2 * GRID_STEPS)
            whole += len(seeds) >= len(GRID_SEEDS)
        else:
            row.append("-")
        lines.append("| " + " | ".join(row) + " |")
    facts[SLOW] = {"tasks": sum(slow), "of": len(slow), "whole": whole}
    lines += [
        "",
        f"- Scratch needs more than twice the pretrained start's steps to reach its "
        f"1,000-step score on {sum(slow)} of {len(slow)} tasks ({whole} with every seed). "
        "That score is the grid cell's as its candidate's checkpoint scored it: where the "
        "cell was trained again, on the demonstrations the curves learned from.",
    ]
    if held:
        same = sum(bool(p.get("reproduces_cell")) for p in held.values())
        lines.append(
            f"- The 1,000-step candidates: {len(held)} grid cells scored on the held-aside "
            f"episodes, {same} of them by a checkpoint that reproduces the cell's own score"
            + (
                "; the others were trained again from another build of the data or on another "
                "CPU, and a candidate is always scored by its own checkpoint on both sets of "
                "episodes."
                if same < len(held)
                else "."
            )
        )
    lines += own_budget_lines(facts, OWN_BUDGET_LABEL, candidates, tasks, GRID_SEEDS, names)
    if early_seeds:
        listed = ", ".join(map(str, early_seeds))
        plural = "s" * (len(early_seeds) > 1)
        label = f"{OWN_BUDGET_LABEL}, seed{plural} {listed} only (provisional)"
        lines += own_budget_lines(facts, label, candidates, tasks, early_seeds, names)
        facts[PROVISIONAL_OWN_BUDGET] = facts.pop(label)
    return lines[:-1] if lines[-1] == "" else lines


def _against(held_cell: dict[str, Any]) -> str:
    """A held-aside cell's candidate's mean return beside the cell's own, where recorded."""
    mine, cell = held_cell["eval"]["mean"], held_cell.get("cell_mean")
    return f"{mine:.1f}" + ("" if cell is None else f" against {cell:.1f}")


def seed_runs_section(
    results: list[dict[str, Any]],
    curves: list[dict[str, Any]],
    held: dict[tuple[str, str, int], dict[str, Any]],
) -> list[str]:
    """Every curve run and every held-aside cell, one row per task and seed: what the seed
    means above rest on, while the seeds are still coming in."""
    grid_cells = _grid_cells(results)
    lines: list[str] = []
    if curves:
        methods = _ordered({p["method"] for p in curves}, list(METHODS))
        runs = {(p["task"], p["method"], int(p["seed"])): p for p in curves}
        budgets = " / ".join(f"{b:,}" for b in CURVE_BUDGETS)
        lines += [
            f"Each curve run's normalised score on the grid's 50 episodes at {budgets} steps, "
            f"and its start's {GRID_STEPS:,}-step cell as its budget candidate's checkpoint "
            "scored it (the same start order).",
            "",
            f"| task | seed | {' | '.join(methods)} | cells |",
            "|---|---:|" + "---|" * (len(methods) + 1),
        ]
        for seed in GRID_SEEDS:
            for task in _ordered({t for t, _, s in runs if s == seed}, COMPARISON_TASKS):
                row = [task, str(seed)]
                for method in methods:
                    p = runs.get((task, method, seed))
                    row.append(
                        " / ".join(
                            f"{p['budgets'][str(b)]['eval']['normalized_score']:.3f}"
                            for b in CURVE_BUDGETS
                        )
                        if p
                        else "-"
                    )
                cells = [_cell_scores(grid_cells, held, task, m).get(seed) for m in methods]
                row.append(", ".join("-" if c is None else f"{c:.3f}" for c in cells))
                lines.append("| " + " | ".join(row) + " |")
    if held:
        methods = _ordered({m for _, m, _ in held}, list(METHODS))
        lines += [
            *([""] if lines else []),
            "Each grid cell scored on the held-aside episodes: its candidate's mean return on "
            "the grid's 50 episodes against the cell's own (the two differ where the cell was "
            "trained again from another build of the data or on another CPU).",
            "",
            f"| task | seed | {' | '.join(methods)} |",
            "|---|---:|" + "---|" * len(methods),
        ]
        for seed in GRID_SEEDS:
            for task in _ordered({t for t, _, s in held if s == seed}, COMPARISON_TASKS):
                row = [task, str(seed)]
                for method in methods:
                    p = held.get((task, method, seed))
                    row.append(_against(p) if p else "-")
                lines.append("| " + " | ".join(row) + " |")
    return lines


def learning_curve_figure(
    curves: list[dict[str, Any]],
    results: list[dict[str, Any]],
    held: dict[tuple[str, str, int], dict[str, Any]],
) -> Figure:
    """One panel per task: each start's seed-mean score against steps, its seeds' range as a
    band, and its grid cell as a point at :data:`GRID_STEPS` (as :func:`_cell_scores` has it;
    drawn even where that start has no curve on the task yet)."""
    from matplotlib.figure import Figure

    tasks = _ordered({p["task"] for p in curves}, COMPARISON_TASKS)
    cols = min(5, len(tasks))
    rows_n = -(-len(tasks) // cols)
    fig = Figure(figsize=(2.6 * cols, 2.2 * rows_n), layout="constrained")
    axes = fig.subplots(rows_n, cols, squeeze=False).ravel()
    grid = _grid_cells(results)
    methods = _ordered({p["method"] for p in curves}, list(METHODS))
    colors = {m: f"C{i}" for i, m in enumerate(methods)}  # one per start, in every panel
    for ax, task in zip(axes, tasks):
        for method in methods:
            means = _curve_means(curves, task, method)
            if means:
                steps = sorted(means)
                mid = [np.mean(means[b]) for b in steps]
                ax.plot(steps, mid, marker="o", ms=3, color=colors[method], label=method)
                low = [min(means[b]) for b in steps]
                high = [max(means[b]) for b in steps]
                ax.fill_between(steps, low, high, color=colors[method], alpha=0.2)
            cell = _cell_scores(grid, held, task, method)
            if cell:
                ax.scatter(
                    [GRID_STEPS],
                    [np.mean(list(cell.values()))],
                    marker="x",
                    color=colors[method],
                    zorder=3,
                )
        ax.set_title(task, fontsize=8)
        ax.set_xscale("log", base=2)
        ax.set_xticks(CURVE_BUDGETS, [f"{b:,}" for b in CURVE_BUDGETS])
        ax.minorticks_off()
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    for ax in axes[len(tasks) :]:
        ax.set_visible(False)
    # Above the panels, where it hides no point.
    legend: dict[str, Any] = {}
    for ax in axes[: len(tasks)]:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(label, handle)
    fig.legend(
        legend.values(), legend.keys(), loc="outside upper center", ncols=len(legend), fontsize=7
    )
    fig.supxlabel(f"BC steps (x: the {GRID_STEPS:,}-step grid cell)", fontsize=8)
    fig.supylabel("normalised score", fontsize=8)
    return fig


def plot_learning_curves(
    curves: list[dict[str, Any]],
    results: list[dict[str, Any]],
    held: dict[tuple[str, str, int], dict[str, Any]],
    path: Path,
) -> Path:
    """:func:`learning_curve_figure`, saved to ``path``."""
    learning_curve_figure(curves, results, held).savefig(path, dpi=120)
    return path


# -- new unseen domains ---------------------------------------------------------------------

NEW_DOMAIN = "new domains"  # facts: the kept new domains and the pretrained start's wins there


def new_domain_candidates(experts: Path) -> list[dict[str, Any]]:
    """Each new-domain candidate's SAC expert against the published score its catalog entry
    names; the first :data:`NEW_DOMAINS` whose expert reaches
    :data:`NEW_DOMAIN_EXPERT_FRACTION` of it are kept (``kept`` is None before its expert)."""
    from smart_agents.data.behavior import EXPERT_CONFIG

    rows = []
    for task in NEW_DOMAIN_TASKS:
        spec = get_task(task)
        row: dict[str, Any] = {"task": task, "published": spec.expert_score, "kept": None}
        row["source"] = spec.expert_source
        path = experts / task / EXPERT_CONFIG
        config = json.loads(path.read_text()) if path.is_file() else {}
        if "evaluation" in config and spec.expert_score:
            got = float(config["evaluation"]["return_mean"])
            row.update(
                expert=got,
                fraction=got / spec.expert_score,
                steps=config["trained"]["steps"],
                hours=config["trained"].get("wall_time_s", float("nan")) / 3600,
            )
            kept = sum(bool(r["kept"]) for r in rows)
            row["kept"] = row["fraction"] >= NEW_DOMAIN_EXPERT_FRACTION and kept < NEW_DOMAINS
        rows.append(row)
    return rows


def new_domain_section(
    facts: dict[str, dict[str, Any]], rows: list[dict[str, Any]], experts: Path
) -> list[str]:
    """The candidates and why each is kept or dropped, then the kept domains' BC table; the
    pretrained start's wins there go into ``facts[NEW_DOMAIN]``."""
    candidates = new_domain_candidates(experts)
    lines = [
        f"Domains no pretraining data holds and the paper's grid never touched. A candidate is "
        f"kept when its state SAC expert (`build_zoo.py --stages experts`) returns at least "
        f"{NEW_DOMAIN_EXPERT_FRACTION:.0%} of a published score; the first {NEW_DOMAINS} kept "
        "are the comparison's new domains.",
        "",
        "| task | published score | our SAC expert | fraction | SAC steps (hours) | kept | "
        "published by |",
        "|---|---:|---:|---:|---:|---|---|",
    ]
    for c in candidates:
        if c["kept"] is None:
            lines.append(
                f"| {c['task']} | {c['published']:g} | - | - | - | no expert yet | {c['source']} |"
            )
            continue
        verdict = (
            "kept"
            if c["kept"]
            else (
                "dropped: under the bar" if c["fraction"] < NEW_DOMAIN_EXPERT_FRACTION else "spare"
            )
        )
        lines.append(
            f"| {c['task']} | {c['published']:g} | {c['expert']:.1f} | {c['fraction']:.2f} | "
            f"{c['steps']:,} ({c['hours']:.1f}) | {verdict} | {c['source']} |"
        )
    kept = [c["task"] for c in candidates if c["kept"]]
    ours, base = "bc-smart-exploratory", "bc-scratch"
    cell = {(r["task"], r["method"]): r for r in rows}
    whole = [
        t
        for t in kept
        if all(len(cell.get((t, m), {}).get("seeds", ())) == len(GRID_SEEDS) for m in (ours, base))
    ]
    wins = [t for t in whole if cell[(t, ours)]["mean"] > cell[(t, base)]["mean"]]
    facts[NEW_DOMAIN] = {"kept": kept, "whole": whole, "wins": wins}
    kept_rows = [r for r in rows if r["task"] in kept]
    if kept_rows:
        columns = _ordered((r["method"] for r in kept_rows), list(METHODS))
        lines += ["", "BC at 1,000 steps, the grid's recipe:", "", *_table(kept_rows, columns)]
    return lines


BC_LABEL = "BC: bc-smart-exploratory against bc-scratch"
OWN_BUDGET_LABEL = "BC, each start at its own budget"
PROVISIONAL_OWN_BUDGET = "provisional own budget"  # facts: the same on the seeds in so far
SLOW = "slow"  # facts: on how many tasks Scratch needs more than twice the steps
SLOW_TASKS_NEEDED = 7  # of the 13 tasks (the paper's ten and three new unseen domains)
ALL_TASKS = 13
NEW_DOMAIN_WINS_NEEDED = 2  # of the NEW_DOMAINS


def _verdict_line(what: str, met: bool | None, figure: str) -> str:
    state = "not measured yet" if met is None else "met" if met else "missed"
    return f"- {what}: {figure} (**{state}**)"


def review_targets(
    facts: dict[str, dict[str, Any]], results: list[dict[str, Any]], curves: list[dict[str, Any]]
) -> list[str]:
    """The targets of the reviewer's comparison, each with its figure and whether it is met;
    one whose cells are not in yet says so."""
    lines = []
    own = facts.get(OWN_BUDGET_LABEL)
    if own is None or own["tasks"] < ALL_TASKS:  # over all 13 tasks, or not yet
        early = facts.get(PROVISIONAL_OWN_BUDGET)
        so_far = ""
        if early is not None:
            poi, poi_t = early["poi"]
            so_far = (
                f"; on {early['seeds']} seed{'s' * (early['seeds'] > 1)} of {early['tasks']} "
                f"tasks so far {poi}, tasks resampled [{poi_t.low:.3f}, {poi_t.high:.3f}]"
            )
        lines.append(
            _verdict_line(
                "at each start's own budget, smart-exploratory's probability of improvement over "
                "Scratch above 0.5 with its 95% interval's lower bound above 0.5",
                None,
                f"{len(curves)} learning-curve runs are in, "
                f"{0 if own is None else own['tasks']} of {ALL_TASKS} tasks with both budgets"
                + so_far,
            )
        )
    else:
        poi, poi_t = own["poi"]
        lines.append(
            _verdict_line(
                "at each start's own budget, probability of improvement > 0.5, lower bound > 0.5",
                min(poi.low, poi_t.low) > NO_IMPROVEMENT,
                f"{poi}, tasks resampled [{poi_t.low:.3f}, {poi_t.high:.3f}]",
            )
        )
    bc = facts.get(BC_LABEL)
    if bc is not None:
        diff, diff_t = bc["iqm"]
        lines.append(
            _verdict_line(
                "at 1,000 steps, the IQM difference's 95% interval excludes 0",
                diff.excludes(0.0) and diff_t.excludes(0.0),
                f"{diff}, tasks resampled [{diff_t.low:.3f}, {diff_t.high:.3f}]",
            )
        )
    slow = facts.get(SLOW)
    lines.append(
        _verdict_line(
            f"Scratch needs more than twice the pretrained start's steps on at least "
            f"{SLOW_TASKS_NEEDED} of {ALL_TASKS} tasks",
            # Judged on three-seed curves only: a task with fewer seeds is not in yet.
            None
            if slow is None or slow["whole"] < ALL_TASKS
            else slow["tasks"] >= SLOW_TASKS_NEEDED,
            "no curves yet"
            if slow is None
            else f"{slow['tasks']} of {slow['of']} tasks with curves, {slow['whole']} with "
            "every seed",
        )
    )
    new = facts.get(NEW_DOMAIN, {"kept": [], "whole": [], "wins": []})
    if len(new["whole"]) == NEW_DOMAINS:
        figure = (
            f"beats it on {len(new['wins'])} of {NEW_DOMAINS} ({', '.join(new['wins']) or 'none'})"
        )
    else:
        figure = (
            f"{len(new['kept'])} of {NEW_DOMAINS} domains kept so far, "
            f"{len(new['whole'])} with every seed of both starts"
        )
    lines.append(
        _verdict_line(
            f"at 1,000 steps the pretrained start beats Scratch on at least "
            f"{NEW_DOMAIN_WINS_NEEDED} of {NEW_DOMAINS} new unseen domains",
            len(new["wins"]) >= NEW_DOMAIN_WINS_NEEDED
            if len(new["whole"]) == NEW_DOMAINS
            else None,
            figure,
        )
    )
    differ = sum(same is False for *_, same in pair_checks(results))
    lines.append(
        _verdict_line(
            "every pair a verdict uses ran the same way", differ == 0, f"{differ} pairs differ"
        )
    )
    return lines

"""The comparison's statistics, through ``rliable`` (Agarwal et al., 2021): aggregates over tasks
that few seeds and small denominators cannot dominate, each with a stratified-bootstrap 95%
interval, and the verdicts those intervals support.

A score matrix is ``(seeds, tasks)`` of normalised scores, as ``rliable`` takes it. Its
bootstrap resamples each arm's seeds within each task (the question: these tasks, other
seeds); with ``over_tasks`` it resamples the tasks too, one draw for both arms (other tasks
like these), the wider interval when a few tasks carry the effect. Beside rliable's IQM, mean and probability
of improvement: the ratio of means, the median per-task change, and the share of failed
episodes, since a start can help mostly by failing less.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

BOOTSTRAP_REPS = 2000  # rliable's examples use 2,000 to 50,000; the intervals settle by 2,000
BOOTSTRAP_SEED = 0  # the intervals are a function of the results: the same every report
CONFIDENCE = 0.95
FAILURE_FRACTION = 0.2  # an episode fails when its return is under this fraction of the expert's
PROFILE_POINTS = 81  # thresholds a performance profile is drawn at


@dataclass(frozen=True)
class Estimate:
    """A point estimate and its 95% interval."""

    value: float
    low: float
    high: float

    def excludes(self, no_effect: float) -> bool:
        """Whether the interval lies wholly on one side of ``no_effect``."""
        return self.low > no_effect or self.high < no_effect

    def __str__(self) -> str:
        return f"{self.value:.3f} [95%: {self.low:.3f}, {self.high:.3f}]"


def _interval(
    matrices: Sequence[np.ndarray],
    statistic: Callable[..., float],
    reps: int,
    over_tasks: bool = False,
) -> Estimate:
    """``statistic(*matrices)`` and its stratified-bootstrap interval, seeds resampled within
    each task (``over_tasks``: tasks resampled too), the same draws for every matrix."""
    rly = _rliable()
    if len(matrices) == 1:
        data, func = matrices[0], lambda m: np.array([statistic(m)])
    elif over_tasks:
        # rliable's task bootstrap takes one array: the arms side by side on a last axis, so
        # that one draw of tasks serves both (their seeds are still drawn apart).
        data = np.stack(matrices, axis=-1)
        func = lambda m: np.array([statistic(*np.moveaxis(m, -1, 0))])  # noqa: E731
    else:  # each arm's seeds resampled apart within each task (rliable's form for two arms)
        data, func = tuple(matrices), lambda *m: np.array([statistic(*m)])
    with _seeded():
        point, interval = rly.get_interval_estimates(
            {"x": data},
            func,
            reps=reps,
            confidence_interval_size=CONFIDENCE,
            task_bootstrap=over_tasks,
        )
    return Estimate(float(point["x"][0]), float(interval["x"][0, 0]), float(interval["x"][1, 0]))


@contextlib.contextmanager
def _seeded():
    """rliable draws its resamples from NumPy's global generator (``np.random.choice``), not
    the one it is given: seed that, for this call only."""
    state = np.random.get_state()
    np.random.seed(BOOTSTRAP_SEED)
    try:
        yield
    finally:
        np.random.set_state(state)


def _rliable():
    """rliable's library module, or a one-line error naming the extra that brings it."""
    from smart_agents.extras import require

    return require("rliable.library", "paper", "The comparison's statistics")


def iqm(matrix: np.ndarray) -> float:
    _rliable()
    from rliable import metrics

    return float(metrics.aggregate_iqm(matrix))


def mean(matrix: np.ndarray) -> float:
    return float(np.mean(matrix))


def iqm_estimate(matrix: np.ndarray, reps: int = BOOTSTRAP_REPS) -> Estimate:
    return _interval([matrix], iqm, reps)


def mean_estimate(matrix: np.ndarray, reps: int = BOOTSTRAP_REPS) -> Estimate:
    return _interval([matrix], mean, reps)


def iqm_difference(
    ours: np.ndarray, base: np.ndarray, reps: int = BOOTSTRAP_REPS, over_tasks: bool = False
) -> Estimate:
    """IQM(ours) - IQM(base), with its interval: no effect is 0."""
    return _interval([ours, base], lambda a, b: iqm(a) - iqm(b), reps, over_tasks)


def mean_difference(
    ours: np.ndarray, base: np.ndarray, reps: int = BOOTSTRAP_REPS, over_tasks: bool = False
) -> Estimate:
    """mean(ours) - mean(base), with its interval: no effect is 0."""
    return _interval([ours, base], lambda a, b: mean(a) - mean(b), reps, over_tasks)


def poi(ours: np.ndarray, base: np.ndarray) -> float:
    """rliable's ``metrics.probability_of_improvement`` (the Mann-Whitney U statistic over
    every pair of runs, ties counting half, averaged over tasks), vectorised over tasks: it
    calls scipy's ``mannwhitneyu`` once per task, 100 times slower inside a bootstrap of
    thousands of resamples. A test holds the two equal."""
    above = (ours[:, None, :] > base[None, :, :]).mean(axis=(0, 1))
    tied = (ours[:, None, :] == base[None, :, :]).mean(axis=(0, 1))
    return float(np.mean(above + 0.5 * tied))


def probability_of_improvement(
    ours: np.ndarray, base: np.ndarray, reps: int = BOOTSTRAP_REPS, over_tasks: bool = False
) -> Estimate:
    """P(a run of ``ours`` scores above a run of ``base`` on a task drawn at random): no effect
    is 0.5."""
    return _interval([ours, base], poi, reps, over_tasks)


def ratio_of_means(ours: np.ndarray, base: np.ndarray) -> float:
    """mean(ours) / mean(base) - 1: a relative change no single small task can dominate."""
    return float(np.mean(ours) / np.mean(base) - 1) if np.mean(base) else float("nan")


def median_change(ours: np.ndarray, base: np.ndarray) -> float:
    """The median over tasks of the change in seed-mean score."""
    return float(np.median(ours.mean(axis=0) - base.mean(axis=0)))


def failure_share(
    returns: Sequence[Sequence[float] | None], expert_scores: Sequence[float]
) -> float:
    """The share of episodes whose return is under :data:`FAILURE_FRACTION` of the task's expert
    score; ``returns[i]`` are one cell's episodes on the task of ``expert_scores[i]`` (nan when
    a cell did not keep them)."""
    if any(r is None for r in returns):
        return float("nan")
    failed = [
        np.asarray(r, dtype=float) < FAILURE_FRACTION * expert
        for r, expert in zip(returns, expert_scores)
    ]
    episodes = sum(f.size for f in failed)
    return float(sum(f.sum() for f in failed) / episodes) if episodes else float("nan")


def verdict(estimate: Estimate, no_effect: float, *more: Estimate) -> str:
    """What intervals support: "shown" when every one excludes no effect, else "not shown"."""
    return "shown" if all(e.excludes(no_effect) for e in (estimate, *more)) else "not shown"


def performance_profile_figure(panels: dict[str, dict[str, np.ndarray]], path):
    """rliable's performance profiles: per panel (its title: its starts' score matrices), the
    share of runs scoring above each normalised score, with stratified-bootstrap bands; one
    figure at ``path``."""
    from matplotlib.figure import Figure

    rly = _rliable()
    fig = Figure(figsize=(4.2 * len(panels), 3.2), layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (title, matrices) in zip(axes, panels.items()):
        top = max(1.0, max(float(m.max()) for m in matrices.values()))
        taus = np.linspace(0.0, top, PROFILE_POINTS)
        with _seeded():
            profiles, bands = rly.create_performance_profile(matrices, taus, reps=BOOTSTRAP_REPS)
        for name, profile in profiles.items():
            (line,) = ax.plot(taus, profile, label=name)
            low, high = bands[name]
            ax.fill_between(taus, low, high, color=line.get_color(), alpha=0.2)
        ax.set_xlabel("normalised score τ", fontsize=8)
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("fraction of runs with score > τ", fontsize=8)
    fig.savefig(path, dpi=120)
    return path

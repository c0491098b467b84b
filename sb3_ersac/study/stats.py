"""Statistics of a study's final performance (DESIGN.md section 8): rliable's aggregates over the paper's tasks
and, per task, the difference of two variants with Welch's t-test and a permutation test.

Every number here is of final performance (:attr:`~sb3_ersac.study.report.StudyRun.final`, the mean over the
evaluations in the last 10% of training). rliable wants one ``(n_runs, n_tasks)`` matrix per variant, so the
aggregates are taken over a *pool*: the tasks that every pooled variant has run, and the seeds that every one of
them has on every such task. Scores are min-max normalised per task over the pool's runs (worst run 0, best 1): the tasks'
rewards have unrelated scales, and no reference score (random, expert) is defined for all six.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

try:
    from rliable import library as rly
    from rliable import metrics
    from scipy import stats
except ImportError as error:  # the study extra
    raise ImportError(f"The study's report needs rliable and scipy ({error}): pip install 'sb3-ersac[study]'.") from error

# The paper's Table 1 (DESIGN.md section 4); Pendulum-v1's runs stay in the study but out of the headline.
PAPER_TASKS = (
    "HalfCheetah-v5", "Hopper-v5", "InvertedPendulum-v5", "LunarLanderContinuous-v3", "Pusher-v5", "Walker2d-v5",
)  # fmt: skip
# The variants pooled for the headline aggregates, and the pairs compared (first minus second): ERSAC against
# SAC and the control, and each other expanded algorithm against its base.
POOLED_VARIANTS = ("ersac", "sac", "sac-rscale")
COMPARISONS = (("ersac", "sac"), ("ersac", "sac-rscale"), ("ertd3", "td3"), ("ertqc", "tqc"), ("ercrossq", "crossq"))
CONFIDENCE = 0.95


@dataclass
class ScorePool:
    """Normalised final performance of the pooled variants on the same tasks and seeds."""

    envs: list[str]
    seeds: list[int]
    scores: dict[str, np.ndarray]  # variant -> (n_seeds, n_envs)
    low: np.ndarray  # (n_envs,) the raw score that maps to 0
    high: np.ndarray  # (n_envs,) and to 1


def score_pool(finals: dict[tuple[str, str, int], float], variants: Sequence[str], envs: Sequence[str]) -> ScorePool | None:
    """The pool of ``variants``: the tasks of ``envs`` that all of them have run, and the seeds that every one of
    them has on every pooled task; ``finals`` maps ``(env, variant, seed)`` to a run's final performance.

    While a study is under way the tasks have different seeds: tasks are taken in order of most shared seeds
    (then in ``envs`` order) as long as the pool keeps at least 2 seeds. ``None`` where no task has 2."""
    shared: dict[str, set[int]] = {}
    for env in envs:
        seed_sets = [{seed for (e, v, seed) in finals if (e, v) == (env, variant)} for variant in variants]
        if variants and all(seed_sets):
            shared[env] = set.intersection(*seed_sets)
    kept: list[str] = []
    seeds: set[int] = set()
    for env in sorted(shared, key=lambda env: -len(shared[env])):  # stable: envs order among ties
        together = shared[env] if not kept else seeds & shared[env]
        if len(together) >= 2:  # one seed gives no interval, and min-max over it ranks the variants 0 and 1
            kept.append(env)
            seeds = together
    if not kept:
        return None
    kept = [env for env in envs if env in kept]
    seeds_list = sorted(seeds)
    raw = {variant: np.array([[finals[env, variant, seed] for env in kept] for seed in seeds_list]) for variant in variants}
    every = np.stack(list(raw.values()))  # (n_variants, n_seeds, n_envs)
    low, high = every.min(axis=(0, 1)), every.max(axis=(0, 1))
    spread = np.where(high > low, high - low, 1.0)
    # a task where every run scored the same ranks nobody: all at one half
    scores = {variant: np.where(high > low, (values - low) / spread, 0.5) for variant, values in raw.items()}
    return ScorePool(kept, seeds_list, scores, low, high)


def _estimates(
    score_dict: dict, function: Callable[..., np.ndarray], reps: int, seed: int
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """rliable's point estimates and stratified-bootstrap percentile CIs (runs resampled within each task)."""
    # rliable 1.2's bootstrap of pairs (probability of improvement) draws from NumPy's global generator, not from
    # random_state: seed that too, for this call only, so the same study gives the same intervals in every run.
    global_state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():
            # rliable 1.2 hands arch the RandomState that arch now asks for under another keyword; same draws
            warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
            return rly.get_interval_estimates(
                score_dict, function, reps=reps, confidence_interval_size=CONFIDENCE, random_state=np.random.RandomState(seed)
            )
    finally:
        np.random.set_state(global_state)


def iqm_rows(pool: ScorePool, reps: int = 2000, seed: int = 0) -> list[dict]:
    """Per pooled variant: rliable's IQM over every run and task of the pool, with its stratified bootstrap CI."""
    point, interval = _estimates(pool.scores, lambda scores: np.array([metrics.aggregate_iqm(scores)]), reps, seed)
    return [
        {
            "variant": variant,
            "n_tasks": len(pool.envs),
            "n_seeds": len(pool.seeds),
            "iqm": float(point[variant][0]),
            "ci_low": float(interval[variant][0, 0]),
            "ci_high": float(interval[variant][1, 0]),
        }
        for variant in pool.scores
    ]


def improvement_rows(
    pool: ScorePool, pairs: Sequence[tuple[str, str]] = COMPARISONS, reps: int = 2000, seed: int = 0
) -> list[dict]:
    """rliable's probability of improvement ``P(X > Y)`` (Mann-Whitney's U per task, averaged over tasks) of each
    pair present in the pool, with its stratified bootstrap CI."""
    present = [(x, y) for x, y in pairs if x in pool.scores and y in pool.scores]
    if not present:
        return []
    pair_scores = {f"{x},{y}": (pool.scores[x], pool.scores[y]) for x, y in present}
    point, interval = _estimates(pair_scores, lambda x, y: np.array([metrics.probability_of_improvement(x, y)]), reps, seed)
    return [
        {
            "x": x,
            "y": y,
            "n_tasks": len(pool.envs),
            "n_seeds": len(pool.seeds),
            "probability": float(point[f"{x},{y}"][0]),
            "ci_low": float(interval[f"{x},{y}"][0, 0]),
            "ci_high": float(interval[f"{x},{y}"][1, 0]),
        }
        for x, y in present
    ]


def profile_rows(pool: ScorePool, taus: np.ndarray | None = None, reps: int = 2000, seed: int = 0) -> list[dict]:
    """Performance profiles (rliable's score distributions): per variant and threshold tau, the fraction of the
    pool's runs whose normalised score exceeds tau, with a stratified bootstrap CI."""
    taus = np.linspace(0.0, 1.0, 21) if taus is None else np.asarray(taus)
    point, interval = _estimates(pool.scores, lambda scores: np.array([np.mean(scores > tau) for tau in taus]), reps, seed)
    return [
        {
            "variant": variant,
            "tau": float(tau),
            "fraction": float(point[variant][i]),
            "ci_low": float(interval[variant][0, i]),
            "ci_high": float(interval[variant][1, i]),
        }
        for variant in pool.scores
        for i, tau in enumerate(taus)
    ]


def difference_row(env: str, x: str, y: str, x_scores: np.ndarray, y_scores: np.ndarray) -> dict:
    """``mean(x) - mean(y)`` of final performance on one task, with the 95% CI and two-sided p-value of Welch's
    t-test (unequal variances; the runs of the two variants are independent), and beside it the two-sided p-value
    of a permutation test of the same difference, which assumes no normality: exact (every split of the pooled runs)
    up to 100 000 splits, 100 000 random splits (seed 0) beyond; scipy's convention of twice the smaller one-sided
    p. NaN with fewer than 2 runs a side."""
    x_scores, y_scores = np.asarray(x_scores, dtype=float), np.asarray(y_scores, dtype=float)
    row = {"env": env, "x": x, "y": y, "n_x": len(x_scores), "n_y": len(y_scores)}
    row["difference"] = float(x_scores.mean() - y_scores.mean())
    low = high = p_value = p_permutation = float("nan")
    if len(x_scores) >= 2 and len(y_scores) >= 2:
        result = stats.ttest_ind(x_scores, y_scores, equal_var=False)
        interval = result.confidence_interval(CONFIDENCE)
        low, high, p_value = float(interval.low), float(interval.high), float(result.pvalue)
        permutation = stats.permutation_test(
            (x_scores, y_scores), _mean_difference, vectorized=True, n_resamples=100_000, rng=0
        )
        p_permutation = float(permutation.pvalue)
    return {
        **row, "ci_low": low, "ci_high": high, "p_value": p_value, "test": "Welch's t-test, two-sided",
        "p_permutation": p_permutation,
    }  # fmt: skip


def _mean_difference(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
    return x.mean(axis=axis) - y.mean(axis=axis)


def difference_rows(
    finals: dict[tuple[str, str, int], float], envs: Sequence[str], pairs: Sequence[tuple[str, str]] = COMPARISONS
) -> list[dict]:
    """:func:`difference_row` for each task of ``envs`` and each pair with runs of both variants on it (all their
    seeds: Welch's test does not pair them)."""
    rows = []
    for env in envs:
        for x, y in pairs:
            x_scores = [value for (e, v, _), value in sorted(finals.items()) if (e, v) == (env, x)]
            y_scores = [value for (e, v, _), value in sorted(finals.items()) if (e, v) == (env, y)]
            if x_scores and y_scores:
                rows.append(difference_row(env, x, y, np.array(x_scores), np.array(y_scores)))
    return rows

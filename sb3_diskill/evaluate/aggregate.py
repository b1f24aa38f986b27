"""Aggregating runs: IQM over seeds with stratified bootstrap CIs per (algorithm, task, checkpoint); tables, curves."""

from __future__ import annotations

import csv
import itertools
import json
import math
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_diskill.analysis.evaluation import load_evaluations
from sb3_diskill.evaluate.aggregation import iqm_interval_estimates, rliable_available
from sb3_diskill.evaluate.specs import ALGOS

#: Diversity metrics of :func:`~sb3_diskill.analysis.evaluation.load_evaluations` (per checkpoint, averaged over the
#: diversity contexts; NaN where a run has none): key (column prefix in results.csv) -> header in results.md
DIVERSITY_METRICS = {
    "successful_skills": "successful skills per context",
    "multi_skill_contexts": "contexts with >= 2 successful skills",
    "solution_modes": "solution modes per context",
    "active_experts": "active experts per context",
}


def permutation_test(
    a: Sequence[float], b: Sequence[float], max_exact: int = 100_000, samples: int = 100_000, seed: int = 0
) -> float:
    """One-sided permutation test of "A > B" on two algorithms' per-seed values (e.g. final returns).

    The statistic is the difference of the means; under the null hypothesis (the same distribution) every split of
    the pooled values into groups of A's and B's sizes is equally likely. p is the share of splits whose difference
    is at least the observed one (the observed split counts, so p >= 1 / splits): exact over all
    ``C(n_a + n_b, n_a)`` splits where they are at most ``max_exact`` (3 + 3 seeds: 20 splits, the smallest p is
    1/20), otherwise estimated from ``samples`` random splits (``(1 + hits) / (1 + samples)``, seeded).

    :param a: A's values, one per seed
    :param b: B's values, one per seed
    :param max_exact: at most this many splits are enumerated
    :param samples: random splits otherwise
    :param seed: seed of the random splits
    :return: p
    """
    x, y = np.asarray(a, dtype=np.float64).ravel(), np.asarray(b, dtype=np.float64).ravel()
    if not len(x) or not len(y):
        raise ValueError(f"permutation_test needs values of both groups, got {len(x)} and {len(y)}")
    pooled, n_a = np.concatenate([x, y]), len(x)
    total = pooled.sum()

    def differences(sums_a: np.ndarray) -> np.ndarray:  # mean(A) - mean(B) from A's sums
        return sums_a / n_a - (total - sums_a) / len(y)

    observed = differences(np.asarray(x.sum()))
    tolerance = 1e-12 * max(1.0, float(np.abs(pooled).max()))  # equal sums in another order count as ties
    if math.comb(len(pooled), n_a) <= max_exact:
        splits = np.asarray(list(itertools.combinations(range(len(pooled)), n_a)))
        return float(np.mean(differences(pooled[splits].sum(axis=1)) >= observed - tolerance))
    rng = np.random.default_rng(seed)
    sums = np.asarray([pooled[rng.permutation(len(pooled))[:n_a]].sum() for _ in range(samples)])
    return float((1 + np.sum(differences(sums) >= observed - tolerance)) / (1 + samples))


def collect_runs(
    out: Path, finished_only: bool = False
) -> dict[tuple[str, str], list[tuple[int, dict[str, np.ndarray]]]]:
    """Every run's evaluations under ``out``: (algo, env id) -> [(seed, load_evaluations(...))] by seed.

    :param out: the results folder
    :param finished_only: only runs with a ``summary.json`` (unfinished runs of a campaign left out)
    """
    runs: dict[tuple[str, str], list[tuple[int, dict[str, np.ndarray]]]] = {}
    for npz in sorted(out.rglob("evaluations.npz")):
        run_dir = npz.parent
        if finished_only and not (run_dir / "summary.json").is_file():
            continue
        config = run_dir / "config.json"
        if config.is_file():
            data = json.loads(config.read_text())
            algo, env_id, seed = data["algo"], data["env_id"], int(data["seed"])
        else:  # <out>/<algo>/<env id...>/seed_<k>/evaluations.npz
            parts = run_dir.relative_to(out).parts
            if len(parts) < 3 or not parts[-1].startswith("seed_"):
                continue
            algo, env_id, seed = parts[0], "/".join(parts[1:-1]), int(parts[-1][len("seed_") :])
        runs.setdefault((algo, env_id), []).append((seed, load_evaluations(npz)))
    for value in runs.values():
        value.sort(key=lambda item: item[0])
    return runs


def run_budgets(out: Path, finished_only: bool = False) -> dict[tuple[str, str], set[int]]:
    """The budgets (episodes) of the runs under ``out`` by their ``config.json``: (algo, env id) -> budgets.

    :param out: the results folder
    :param finished_only: only runs with a ``summary.json`` (as :func:`collect_runs`)
    :return: (algo, env id) -> the set of budgets of its seeds (runs without a ``config.json`` are left out)
    """
    budgets: dict[tuple[str, str], set[int]] = {}
    for config in sorted(out.rglob("config.json")):
        run_dir = config.parent
        if not (run_dir / "evaluations.npz").is_file() or (finished_only and not (run_dir / "summary.json").is_file()):
            continue
        data = json.loads(config.read_text())
        if data.get("budget") is not None:
            budgets.setdefault((data["algo"], data["env_id"]), set()).add(int(data["budget"]))
    return budgets


def budget_marks(out: Path, finished_only: bool = False) -> dict[str, list[tuple[float, str]]]:
    """Episode counts to mark in each task's learning curves: a quarter of the largest budget, and the budgets
    at which runs were finished before an extension (their ``summary_<episodes>.json``, kept by ``--extend``).

    A campaign that extends a quarter- or half-budget verdict to the full budget thus shows where the earlier
    verdict was taken. A quarter mark within 1% of an earlier budget is drawn once, as the earlier budget.

    :param out: the results folder
    :param finished_only: only runs with a ``summary.json`` (as :func:`collect_runs`)
    :return: env id -> [(episodes, label)] sorted by episodes (tasks without a budget are left out)
    """
    largest: dict[str, int] = {}
    for (_, env_id), budgets in run_budgets(out, finished_only).items():
        largest[env_id] = max(largest.get(env_id, 0), *budgets)
    earlier: dict[str, set[int]] = {}
    for config in sorted(out.rglob("config.json")):
        run_dir = config.parent
        if finished_only and not (run_dir / "summary.json").is_file():
            continue
        env_id = json.loads(config.read_text()).get("env_id")
        for summary in run_dir.glob("summary_*.json"):
            match = re.fullmatch(r"summary_(\d+)\.json", summary.name)
            if match and env_id is not None:
                earlier.setdefault(env_id, set()).add(int(match.group(1)))
    marks: dict[str, list[tuple[float, str]]] = {}
    for env_id, budget in largest.items():
        found = sorted(earlier.get(env_id, set()))
        env_marks = [(float(n), f"earlier verdict ({n:,})") for n in found]
        quarter = budget / 4
        if not any(abs(n - quarter) <= 0.01 * quarter for n in found):
            env_marks.append((quarter, "a quarter of the budget"))
        marks[env_id] = sorted(env_marks)
    return marks


def budget_notes(finals: dict[str, dict[str, int]], budgets: dict[tuple[str, str], set[int]]) -> list[str]:
    """Notes on comparisons whose final values were not all taken at the budget.

    A black-box algorithm stops after the iteration that reaches its budget, so its final checkpoint may lie past
    it (BBRL's 240-episode iterations end at 2160 of 2000 episodes, Di-SkilL's 500 at 2000): per task where the
    algorithms' final checkpoints differ, or one lies past its budget, a note of the episode counts.

    :param finals: env id -> algo -> episodes of its final checkpoint
    :param budgets: (algo, env id) -> budgets (:func:`run_budgets`)
    :return: one sentence per such task
    """
    notes = []
    for env_id in sorted(finals):
        by_algo = finals[env_id]
        task_budgets = sorted(set().union(*(budgets.get((algo, env_id), set()) for algo in by_algo)))
        past = [
            algo for algo, episodes in by_algo.items() if any(episodes > b for b in budgets.get((algo, env_id), ()))
        ]
        if len(set(by_algo.values())) < 2 and not past:
            continue
        where = ", ".join(f"{algo} at {episodes}" for algo, episodes in by_algo.items())
        budget = " / ".join(str(b) for b in task_budgets) if task_budgets else "?"
        why = f" ({', '.join(past)}: whole iterations end past the budget)" if past else ""
        notes.append(
            f"{env_id}: the final values were taken at {where} episodes{why}; they are "
            f"compared as the algorithms' values at the budget of {budget} episodes."
        )
    return notes


def few_seeds_sentence(seed_counts: Sequence[int], confidence: float = 0.95) -> str:
    """The caveat on intervals of 3 seeds or fewer ("" where every (algorithm, task) has more).

    rliable's IQM trims ``int(0.25 n)`` values from each end: none for n <= 3, so the IQM is the seeds' mean, and
    every bootstrap resample's mean lies between the smallest and the largest seed while the resample of the
    smallest (or largest) seed alone has probability ``n^-n`` (1/27 for 3 seeds), above each tail's
    ``(1 - confidence) / 2`` (2.5% for 95%): the interval is exactly the seeds' range (for 1 seed, the value itself).
    Below a confidence of 1 - 2/27 (about 92.6%) that holds for 1 and 2 seeds only, and the sentence says so.

    :param seed_counts: the number of seeds of each (algorithm, task)
    :param confidence: size of the confidence intervals
    :return: the sentence, or ""
    """
    tail = (1 - confidence) / 2
    few = sorted({int(n) for n in seed_counts if 1 <= n <= 3 and (n == 1 or float(n) ** -n >= tail)})
    if not few:
        return ""
    counts = " or ".join(str(n) for n in few)
    head = "With 3 seeds or fewer" if float(3) ** -3 >= tail else "With 2 seeds or fewer"
    return (
        f"{head} (here {counts}), the IQM is the seeds' mean and the {100 * confidence:g}% CI is the seeds' range "
        "(smallest to largest seed: every bootstrap resample's mean lies between them), not a bootstrap CI in the "
        "usual sense."
    )


def _seed_scores(
    runs: dict[tuple[str, str], list[tuple[int, dict[str, np.ndarray]]]], log: Callable[[str], None] = print
) -> dict[str, dict[str, dict[str, Any]]]:
    """The runs' values stacked over seeds: env id -> algo -> ``timesteps``, ``seeds``, ``contexts`` and per metric
    (return, success, :data:`DIVERSITY_METRICS`) an array (n_seeds, T), the seeds cut to their common number of
    checkpoints (a warning says so).

    :param runs: :func:`collect_runs`'s
    :param log: where warnings go
    """
    scores: dict[str, dict[str, dict[str, Any]]] = {}  # env -> algo -> arrays
    for (algo, env_id), seeds in runs.items():
        lengths = [len(data["timesteps"]) for _, data in seeds]
        n = min(lengths)
        if len(set(lengths)) > 1:
            log(f"warning: {algo} on {env_id}: seeds have {lengths} checkpoints; using the first {n}")
        timesteps = np.asarray(seeds[0][1]["timesteps"][:n])
        if any(not np.array_equal(data["timesteps"][:n], timesteps) for _, data in seeds):
            log(f"warning: {algo} on {env_id}: checkpoint episodes differ between seeds; x = seed {seeds[0][0]}'s")
        scores.setdefault(env_id, {})[algo] = {
            "timesteps": timesteps,
            "seeds": [s for s, _ in seeds],
            "contexts": sorted({int(np.shape(data["results"])[1]) for _, data in seeds}),  # per evaluation
            "return": np.stack([data["mean_reward"][:n] for _, data in seeds]),  # (n_seeds, T)
            "success": np.stack([data["success_rate"][:n] for _, data in seeds]),
            **{
                metric: np.stack([data.get(metric, np.full(n, np.nan))[:n] for _, data in seeds])
                for metric in DIVERSITY_METRICS
            },
        }
    return scores


def _task_estimates(
    by_algo: dict[str, dict[str, Any]], reps: int, confidence: float, seed: int, backend: str
) -> dict[str, tuple[dict[str, np.ndarray], dict[str, np.ndarray]]]:
    """IQM and bootstrap CI per checkpoint of one task's algorithms: metric -> (algo -> (T,), algo -> (2, T)); the
    diversity metrics only at checkpoints where every seed has a value (NaN elsewhere).

    :param by_algo: algo -> :func:`_seed_scores`'s arrays of one task
    :param reps: bootstrap replications
    :param confidence: size of the confidence intervals
    :param seed: seed of the bootstrap
    :param backend: ``"rliable"`` or ``"numpy"``
    """
    estimates = {
        metric: iqm_interval_estimates(
            {a: v[metric] for a, v in by_algo.items()}, reps, confidence, seed, backend=backend
        )
        for metric in ("return", "success")
    }
    for metric in DIVERSITY_METRICS:  # per checkpoint, where every seed has a value (NaN elsewhere)
        point, interval = {}, {}
        for algo, v in by_algo.items():
            columns = np.all(np.isfinite(v[metric]), axis=0)  # (T,)
            t = v[metric].shape[1]
            point[algo], interval[algo] = np.full(t, np.nan), np.full((2, t), np.nan)
            if columns.any():
                subset = {algo: v[metric][:, columns]}
                p, i = iqm_interval_estimates(subset, reps, confidence, seed, backend=backend)
                point[algo][columns], interval[algo][:, columns] = p[algo], i[algo]
        estimates[metric] = (point, interval)
    return estimates


def _curve_rows(env_id: str, algo: str, v: dict[str, Any], curve: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    """The rows of results.csv of one (task, algorithm): one per checkpoint, each metric's IQM, CI, mean and std.

    :param env_id: the task
    :param algo: the algorithm
    :param v: its :func:`_seed_scores` arrays
    :param curve: metric -> (3, T) IQM, CI low, CI high; ``timesteps``
    """
    rows = []
    for t, episodes in enumerate(v["timesteps"]):
        row = {
            "env": env_id,
            "algo": algo,
            "checkpoint": t,
            "episodes": int(episodes),
            "seeds": len(v["seeds"]),
            "eval_contexts": "/".join(str(n) for n in v["contexts"]),
        }
        for metric in ("return", "success", *DIVERSITY_METRICS):
            row[f"{metric}_iqm"] = float(curve[metric][0, t])
            row[f"{metric}_ci_low"] = float(curve[metric][1, t])
            row[f"{metric}_ci_high"] = float(curve[metric][2, t])
            row[f"{metric}_mean"] = float(v[metric][:, t].mean())
            row[f"{metric}_std"] = float(v[metric][:, t].std())
        rows.append(row)
    return rows


def _pair_tests(scores: dict[str, dict[str, dict[str, Any]]]) -> list[dict[str, Any]]:
    """Per task, per ordered pair of algorithms: p of "A > B" (:func:`permutation_test`) on the seeds' values at
    their final checkpoint, for return and success."""
    tests = []
    for env_id in sorted(scores):
        names = sorted(scores[env_id], key=_algo_order)
        for a in names:
            for b in names:
                if a != b:
                    va, vb = scores[env_id][a], scores[env_id][b]
                    p = {m: permutation_test(va[m][:, -1], vb[m][:, -1]) for m in ("return", "success")}
                    tests.append({"env": env_id, "a": a, "b": b, "seeds": (len(va["seeds"]), len(vb["seeds"])), **p})
    return tests


def aggregate(
    out: Path,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
    algos: Sequence[str] | None = None,
    envs: Sequence[str] | None = None,
    log: Callable[[str], None] = print,
    backend: str = "auto",
    finished_only: bool = False,
) -> list[dict[str, Any]]:
    """IQM and bootstrap CIs over seeds per (algorithm, task, checkpoint): ``results.md``, ``results.csv``, PNG.

    Seeds of one (algorithm, task) are cut to their common number of checkpoints (a warning says so). Besides
    return and success rate, the diversity metrics (:data:`DIVERSITY_METRICS`, see
    :mod:`sb3_diskill.analysis.diversity`) get the same IQM and bootstrap CIs; they are NaN for an (algorithm, task)
    where a seed has no value (runs without diversity arrays; ``solution_modes`` of tasks without mode labels).

    :param out: the results folder
    :param reps: bootstrap replications
    :param confidence: size of the confidence intervals
    :param seed: seed of the bootstrap
    :param algos: only these algorithms (None: all found)
    :param envs: only these tasks (None: all found)
    :param log: where messages go
    :param backend: bootstrap of :func:`~sb3_diskill.evaluate.aggregation.iqm_interval_estimates`: ``"auto"``
        (rliable where it imports), ``"rliable"`` or ``"numpy"`` (the same bootstrap, vectorised: much faster)
    :param finished_only: aggregate only finished runs (with a ``summary.json``)
    :return: one row per (task, algorithm, checkpoint)
    """
    from sb3_diskill.plots import plot_learning_curves  # matplotlib: ~1 s, not for the CLI's start

    runs = {
        key: value
        for key, value in collect_runs(out, finished_only).items()
        if (algos is None or key[0] in algos) and (envs is None or key[1] in envs)
    }
    if not runs:
        raise SystemExit(f"no evaluations.npz under {out}")
    if backend == "auto":
        backend = "rliable" if rliable_available() else "numpy"
    scores = _seed_scores(runs, log)
    rows: list[dict[str, Any]] = []
    curves: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    for env_id in sorted(scores):
        by_algo = scores[env_id]
        estimates = _task_estimates(by_algo, reps, confidence, seed, backend)
        for algo in sorted(by_algo, key=_algo_order):
            curve: dict[str, np.ndarray] = {"timesteps": by_algo[algo]["timesteps"]}
            for metric, (point, interval) in estimates.items():
                curve[metric] = np.stack([point[algo], interval[algo][0], interval[algo][1]])  # (3, T)
            curves.setdefault(env_id, {})[algo] = curve
            rows += _curve_rows(env_id, algo, by_algo[algo], curve)
    tests = _pair_tests(scores)
    finals = {
        env_id: {a: int(by_algo[a]["timesteps"][-1]) for a in sorted(by_algo, key=_algo_order)}
        for env_id, by_algo in scores.items()
    }
    notes = budget_notes(finals, run_budgets(out, finished_only))
    seeds_sentence = few_seeds_sentence([len(v["seeds"]) for by in scores.values() for v in by.values()], confidence)
    _write_csv(out / "results.csv", rows)
    (out / "results.md").write_text(
        _markdown(out, rows, reps, confidence, backend, tests, notes=notes, seeds_sentence=seeds_sentence)
    )
    plot_learning_curves(
        curves,
        metrics=(("return", "IQM return"), ("success", "IQM success rate")),
        path=out / "learning_curves.png",
        title=f"IQM over seeds, {100 * confidence:g}% stratified bootstrap CI",
        marks=budget_marks(out, finished_only),
    )
    files = ", ".join(str(out / name) for name in ("results.md", "results.csv", "learning_curves.png"))
    log(f"aggregated {len(runs)} (algo, task) pairs ({backend} bootstrap, {reps} reps): {files}")
    _log_finals(rows, notes, seeds_sentence, confidence, log)
    return rows


def _log_finals(
    rows: list[dict[str, Any]],
    notes: Sequence[str],
    seeds_sentence: str,
    confidence: float,
    log: Callable[[str], None],
) -> None:
    """Log each (task, algorithm)'s final evaluation IQM, then the notes."""
    final: dict[tuple[str, str], dict[str, Any]] = {(row["env"], row["algo"]): row for row in rows}  # the last ones
    for (env_id, algo), row in final.items():
        log(
            f"{algo} on {env_id}: evaluation ({row['eval_contexts']} contexts) at the final checkpoint, "
            f"{row['episodes']} episodes, IQM over {row['seeds']} seeds [{100 * confidence:g}% CI]: return "
            f"{_fmt(row, 'return')}, success {_fmt(row, 'success')}"
        )
    for note in notes:
        log(f"note: {note}")
    if seeds_sentence:
        log(f"note: {seeds_sentence}")


def _algo_order(algo: str) -> tuple[int, str]:
    names = list(ALGOS)
    return (names.index(algo) if algo in names else len(names), algo)


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _fmt(row: dict[str, Any], metric: str) -> str:
    if not np.isfinite(row[f"{metric}_iqm"]):
        return "n/a"
    return f"{row[f'{metric}_iqm']:.4g} [{row[f'{metric}_ci_low']:.4g}, {row[f'{metric}_ci_high']:.4g}]"


def _markdown(
    out: Path,
    rows: list[dict[str, Any]],
    reps: int,
    confidence: float,
    backend: str,
    tests: Sequence[dict[str, Any]] = (),
    notes: Sequence[str] = (),
    seeds_sentence: str = "",
) -> str:
    ci = f"{100 * confidence:g}% CI"
    lines = [
        f"# Evaluation: {out}",
        "",
        f"IQM over seeds with {ci}s (stratified percentile bootstrap, {reps} reps, {backend}). Every value is of the "
        "evaluation protocol, not of the training batches: each checkpoint evaluates contexts from p(c) (their number "
        "per checkpoint in the column `eval contexts`), the expert sampled from the gating pi(o|c), its mean executed."
        + (f" {seeds_sentence}" if seeds_sentence else ""),
        "",
        "## Final checkpoint",
        "",
        f"| task | algorithm | seeds | episodes | eval contexts | evaluation return IQM [{ci}] "
        f"| evaluation success rate IQM [{ci}] |",
        "|---|---|---:|---:|---:|---|---|",
    ]
    final: dict[tuple[str, str], dict[str, Any]] = {}
    for row in rows:
        final[(row["env"], row["algo"])] = row  # rows are in checkpoint order: the last one stays
    for (env_id, algo), row in final.items():
        cells: tuple[Any, ...] = (
            *(env_id, algo, row["seeds"], row["episodes"], row.get("eval_contexts", "?")),
            *(_fmt(row, "return"), _fmt(row, "success")),
        )
        lines.append("| " + " | ".join(str(cell) for cell in cells) + " |")
    if notes:  # final checkpoints at different episode counts (whole iterations past the budget)
        lines += ["", *(f"Note: {note}" for note in notes)]
    if tests:
        lines += [
            "",
            "One-sided permutation tests of \"A > B\" on the seeds' values at each algorithm's final checkpoint "
            "(difference of the means; exact over all splits of the seeds, e.g. 20 for 3 + 3 seeds, whose smallest "
            "p is 1/20; sampled beyond 100,000 splits):",
            "",
            "| task | A | B | seeds (A + B) | p(return A > B) | p(success A > B) |",
            "|---|---|---|---:|---:|---:|",
        ]
        for test in tests:
            cells = (test["env"], test["a"], test["b"], "{} + {}".format(*test["seeds"]))
            lines.append("| " + " | ".join(cells) + f" | {test['return']:.3g} | {test['success']:.3g} |")
    lines += [
        "",
        "## Diversity at the final checkpoint",
        "",
        "Per evaluation context (the first `n_diversity_contexts` of the checkpoint's): active experts have gating "
        "pi(o|c) >= 1/(2K); successful skills are active experts whose mean succeeds in the context; solution modes "
        "are the distinct task mode labels among them (n/a: the task has no labels, or runs without diversity). "
        "IQM over seeds of the per-run averages over contexts, with the same bootstrap.",
        "",
        "| task | algorithm | " + " | ".join(f"{name} IQM [{ci}]" for name in DIVERSITY_METRICS.values()) + " |",
        "|---|---|" + "---|" * len(DIVERSITY_METRICS),
    ]
    for (env_id, algo), row in final.items():
        cells = (env_id, algo, *(_fmt(row, metric) for metric in DIVERSITY_METRICS))
        lines.append("| " + " | ".join(str(cell) for cell in cells) + " |")
    lines += ["", "## Every checkpoint"]
    for env_id, algo in final:
        lines += [
            "",
            f"### {env_id}: {algo}",
            "",
            f"| checkpoint | episodes | evaluation return IQM [{ci}] | evaluation success rate IQM [{ci}] |",
            "|---:|---:|---|---|",
        ]
        lines += [
            f"| {row['checkpoint']} | {row['episodes']} | {_fmt(row, 'return')} | {_fmt(row, 'success')} |"
            for row in rows
            if row["env"] == env_id and row["algo"] == algo
        ]
    return "\n".join(lines) + "\n"

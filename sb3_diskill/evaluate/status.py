"""``evaluate ... --status``: where each run of a command (or of a campaign file's lines) stands; nothing is run.

Read from the run folders only: ``attempts.jsonl`` (one line per start and end of an attempt, with the episodes and
the wall time), ``summary.json`` (a finished run) and ``evaluations.npz`` (the latest evaluation). The rate of a run
is that of its last ended attempt that trained (episodes per second of wall time), so the hours left hold for the
machine and the company that attempt had; a run that has not ended an attempt yet has none, and its hours are
estimated from the mean rate of the runs of the same algorithm and task that have one. The hours of the whole set at
N workers follow from giving each run, in order, to the worker that is free first.
"""

from __future__ import annotations

import heapq
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sb3_diskill.evaluate.specs import RunSpec


@dataclass
class RunStatus:
    """Where one run stands.

    :param name: algorithm, task and seed
    :param group: algorithm and task (runs whose rates estimate each other's)
    :param state: ``finished``, ``paused``, ``started`` (an attempt began and has not ended: running now, or killed),
        ``to extend`` (finished at a smaller budget) or ``not started``
    :param episodes: episodes trained (at the last recorded start or end, or the latest evaluation if later)
    :param budget: the command's budget for it
    :param latest: (episodes, mean return, success rate) of the latest evaluation, if any
    :param rate: episodes per second of the last ended attempt that trained, if any
    :param rate_from: when that attempt ended and on which commit (``attempts.jsonl``'s time and commit), if any
    """

    name: str
    group: str
    state: str
    episodes: int
    budget: int
    latest: tuple[int, float, float] | None
    rate: float | None
    rate_from: str | None = None

    @property
    def hours_left(self) -> float | None:
        """Hours to the budget at :attr:`rate` (0 when finished; None without a rate)."""
        if self.state == "finished":
            return 0.0
        if self.rate is None or self.rate <= 0:
            return None
        return max(self.budget - self.episodes, 0) / self.rate / 3600


def _attempts(run_dir: Path) -> list[dict]:
    path = run_dir / "attempts.jsonl"
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _last_rate(attempts: Sequence[dict]) -> tuple[float | None, str | None]:
    """Episodes per second of the last attempt that ended after training (its start and end entries), and when and
    on which commit it ended."""
    start = None
    rate, rate_from = None, None
    for entry in attempts:
        if entry.get("event") == "start":
            start = entry
        elif entry.get("event") == "end" and start is not None:
            trained = entry.get("num_timesteps", 0) - start.get("num_timesteps", 0)
            if trained > 0 and entry.get("wall_s", 0) > 0:
                rate = trained / entry["wall_s"]
                rate_from = f"{entry.get('time', '?')[:16]}, {entry.get('commit', '?')[:7]}"
            start = None
    return rate, rate_from


def run_status(spec: RunSpec) -> RunStatus:
    """Where the run of ``spec`` stands, read from its folder.

    :param spec: the run (its folder and the command's budget)
    :return: its status
    """
    run_dir = Path(spec.run_dir)
    name = f"{spec.algo} on {spec.env_id} seed {spec.seed}"
    attempts = _attempts(run_dir)
    latest = None
    if (run_dir / "evaluations.npz").is_file():
        with np.load(run_dir / "evaluations.npz") as data:
            if len(data["timesteps"]):
                success = float(np.mean(data["successes"][-1])) if "successes" in data.files else float("nan")
                latest = (int(data["timesteps"][-1]), float(np.mean(data["results"][-1])), success)
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else None
    episodes = int(attempts[-1].get("num_timesteps", 0)) if attempts else 0
    if latest is not None:  # a running attempt has evaluated past where it started
        episodes = max(episodes, latest[0])
    if summary is not None:
        episodes = int(summary.get("episodes", summary.get("num_timesteps", episodes)))
        state = "finished" if int(summary["budget"]) >= spec.budget else "to extend"
    elif not attempts:
        state = "not started"
    elif attempts[-1].get("event") == "end":
        state = "paused"
    else:
        state = "started"
    group = f"{spec.algo} on {spec.env_id}"
    return RunStatus(name, group, state, episodes, spec.budget, latest, *_last_rate(attempts))


def estimated_hours(statuses: Sequence[RunStatus]) -> list[float | None]:
    """Each run's hours left: at its own rate, else at the mean rate of its group's runs that have one (None: no run
    of its group has a rate)."""
    rates: dict[str, list[float]] = {}
    for s in statuses:
        if s.rate is not None and s.rate > 0:
            rates.setdefault(s.group, []).append(s.rate)
    hours: list[float | None] = []
    for s in statuses:
        if s.hours_left is not None:
            hours.append(s.hours_left)
        elif s.group in rates:
            hours.append(max(s.budget - s.episodes, 0) / (sum(rates[s.group]) / len(rates[s.group])) / 3600)
        else:
            hours.append(None)
    return hours


def hours_at_workers(hours: Sequence[float], workers: int) -> float:
    """Wall hours for runs of these lengths, in this order, each given to the worker that is free first.

    :param hours: the runs' hours, in the order they start
    :param workers: parallel workers (>= 1)
    """
    free = [0.0] * max(1, workers)
    for length in hours:
        heapq.heappush(free, heapq.heappop(free) + length)
    return max(free)


def totals_line(statuses: Sequence[RunStatus], workers: int | None = None) -> str:
    """The runs per state, the hours of one core left (measured and estimated) and, given ``workers``, the wall hours.

    :param statuses: the runs, in the order they run
    :param workers: parallel workers (None: no wall hours)
    """
    counts = {state: sum(s.state == state for s in statuses) for state in dict.fromkeys(s.state for s in statuses)}
    hours = estimated_hours(statuses)
    known = [h for h in hours if h is not None]
    own = sum(s.hours_left for s in statuses if s.hours_left is not None)
    parts = [", ".join(f"{n} {state}" for state, n in counts.items())]
    if not known:
        parts.append("no run has a rate yet")
    else:
        left = f"{sum(known):.1f} h of one core left"
        if sum(known) - own > 0.05:
            left += f" ({sum(known) - own:.1f} h of it at the rate of the same algorithm and task's other runs)"
        parts.append(left)
        missing = len(hours) - len(known)
        if missing:
            parts.append(f"{missing} runs without an estimate")
        elif workers is not None:
            parts.append(f"about {hours_at_workers(known, workers):.1f} h at {workers} workers, in this order")
    return "; ".join(parts)


def _hours(hours: float | None) -> str:
    return "-" if hours is None else f"{hours:.1f}"


def format_status(statuses: Sequence[RunStatus], title: str, workers: int | None = None) -> str:
    """A Markdown table of the runs and a line of totals (:func:`totals_line`).

    :param statuses: the runs, in the order they run
    :param title: the line above the table (the command or the campaign file's line)
    :param workers: parallel workers for the wall hours (None: none given)
    :return: the text
    """
    rows = [
        title,
        "",
        "| run | state | episodes | latest evaluation (episodes: return, success) | episodes/s (attempt ended, commit) "
        "| hours left |",
        "|---|---|---|---|---|---|",
    ]
    for s in statuses:
        latest = "-" if s.latest is None else f"{s.latest[0]:,}: {s.latest[1]:.3g}, {s.latest[2]:.3f}"
        rate = "-" if s.rate is None else f"{s.rate:.0f} ({s.rate_from})"
        rows.append(
            f"| {s.name} | {s.state} | {s.episodes:,} of {s.budget:,} | {latest} | {rate} | {_hours(s.hours_left)} |"
        )
    rows += ["", totals_line(statuses, workers)]
    return "\n".join(rows)

"""Wall time of the README example per torch thread setting, on an idle machine and next to busy cores.

Each measurement is a fresh process that runs the README example,
``DiSkilL("MPPolicy", "diskill/Reacher5L-v0", num_experts=5, samples_per_expert=25, torch_threads=T).learn(N)``,
and reports the time of ``learn`` alone (imports and construction excluded). "Busy" starts that many
``python -c "while True: pass"`` processes first (another user's job on the same cores) and ends them after.
The 1-minute load average (``os.getloadavg``) is printed beside every number: on a shared machine "idle" is
only as idle as that says.

Run: ``python benchmarks/threads.py [--episodes 2000] [--threads 1 2] [--busy 0 1] [--repeats 2]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

CHILD = """
import json, sys, time
from sb3_diskill import DiSkilL
model = DiSkilL("MPPolicy", {env!r}, num_experts=5, samples_per_expert=25, torch_threads={threads}, seed={seed})
start = time.perf_counter()
model.learn({episodes})
print(json.dumps({{"learn_s": time.perf_counter() - start, "episodes": model.num_timesteps}}))
"""


def measure(env_id: str, threads: int, episodes: int, busy: int, seed: int) -> dict[str, float]:
    """One fresh process running the README example next to ``busy`` busy loops.

    :param env_id: black-box env id
    :param threads: ``torch_threads`` of the model
    :param episodes: ``learn`` budget
    :param busy: number of busy-loop processes running meanwhile
    :param seed: model seed
    :return: ``learn_s``, ``episodes``, ``load_before`` and ``load_after`` (1-minute load averages)
    """
    loops = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(busy)]
    try:
        if busy:
            time.sleep(2.0)  # let the loops take their cores
        load_before = os.getloadavg()[0]
        code = CHILD.format(env=env_id, threads=threads, seed=seed, episodes=episodes)
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        load_after = os.getloadavg()[0]
    finally:
        for loop in loops:
            loop.kill()
            loop.wait()
    row = json.loads(result.stdout.strip().splitlines()[-1])
    row.update(load_before=load_before, load_after=load_after)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="diskill/Reacher5L-v0")
    parser.add_argument("--episodes", type=int, default=2000, help="learn budget per measurement")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch_threads values")
    parser.add_argument("--busy", type=int, nargs="+", default=[0, 1], help="numbers of busy cores")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    print(f"README example, {args.episodes} episodes, {os.cpu_count()} cores; load = 1-min load average before/after")
    print("| busy cores | torch_threads | learn (s), each repeat | median (s) | load before -> after |")
    print("|---|---|---|---|---|")
    medians: dict[tuple[int, int], float] = {}
    for busy in args.busy:
        for threads in args.threads:
            rows = [measure(args.env, threads, args.episodes, busy, seed) for seed in range(args.repeats)]
            times = [r["learn_s"] for r in rows]
            medians[busy, threads] = float(np.median(times))
            loads = ", ".join(f"{r['load_before']:.2f} -> {r['load_after']:.2f}" for r in rows)
            print(
                f"| {busy} | {threads} | {', '.join(f'{t:.1f}' for t in times)} | {medians[busy, threads]:.1f} | "
                f"{loads} |",
                flush=True,
            )
    idle = min(args.busy)
    for busy in args.busy:
        if busy != idle:
            for threads in args.threads:
                ratio = medians[busy, threads] / medians[idle, threads]
                print(f"torch_threads={threads}: {busy} busy core(s) / {idle} = {ratio:.2f}x")


if __name__ == "__main__":
    main()

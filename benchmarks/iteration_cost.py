"""Cost of one Di-SkilL (or LinDi-SkilL, or BBRL) iteration, split into its phases, at the paper's sizes.

Phases: context sampling (env batch + per-expert sampling + parameter sampling), execution (one batched
``execute``), expert update, critic update, context update. Sizes and hyperparameters are the package's
rl-zoo3 YAML (``sb3_diskill/hyperparams/diskill.yml``: the paper's tables), e.g. the reacher's 10 experts x 25
samples and TT-H's 10 x 50, env batch 5000 and 100 epochs each. The last column extrapolates one whole run
(``n_timesteps`` of the YAML) on this machine.

Threads: ``--threads-torch N`` sets torch's threads and, unless ``--sim-threads`` says otherwise, the simulation
threads of the env's batched execution too, as ``python -m sb3_diskill.evaluate --threads N`` does for every run of a
campaign. Without either, torch and the simulation use every core (their defaults), which is not how a campaign runs:
execution on 2 threads takes about half the time it takes on the one core a campaign run has.

Sample reuse (issue 37): ``--reuse-iterations M`` runs the model with ``reuse_iterations=M`` (the expert and context
updates on the fresh samples and each expert's kept ones of the last M iterations); the warm-up then runs M
iterations, so that every timed iteration reads a full buffer.

Replanning (issue 38): ``--replan-every S`` makes the env with ``replan={"every": S, "max_plans": M}``
(``--max-plans M``, default: as many as fit in the horizon), so that an iteration runs m plans per episode (m + 2
batched env calls; the expert and critic updates on K n m plan samples). ``--max-plans`` may list several values
(``--max-plans 1 2 4``): one row per m, the same ``every``. ``execute`` then includes drawing every plan's
parameters (the plan loop runs them between the env calls).

BBRL (``--algo bbrl``): the same phases from ``sb3_diskill/hyperparams/bbrl.yml`` (one expert of
``samples_per_iteration`` episodes; no context update, its column is 0), so that a campaign's BBRL hours come from a
measured iteration too; BBRL runs many more, smaller iterations than Di-SkilL for the same episodes (TT-H: 10766 of
209 against 4500 of 500). LinDi-SkilL (``--algo lindiskill``): Di-SkilL with linear experts, from
``sb3_diskill/hyperparams/lindiskill.yml``.

Run: ``python benchmarks/iteration_cost.py [--algo diskill] [--iterations 3] [--threads-torch 1]
[--reuse-iterations 0] [--replan-every 50 --max-plans 1 2 4] [--ids diskill/Reacher5L-v0 ...]``
"""

from __future__ import annotations

import argparse
import os

import gymnasium as gym
import numpy as np
import torch as th
from machine import describe_machine  # benchmarks/machine.py (the script's folder is on sys.path)

from sb3_diskill import BBRL, DiSkilL
from sb3_diskill.evaluate.runs import make_env
from sb3_diskill.zoo import load_hyperparams

PHASES = ("sample_contexts", "execute", "expert_update", "critic_update", "context_update")
DEFAULT_IDS = ("diskill/Reacher5L-v0", "diskill/TableTennisHard-v0")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=3, help="timed iterations (after one warm-up)")
    parser.add_argument(
        "--threads-torch", type=int, default=None, help="torch threads (default: torch's own, all cores)"
    )
    parser.add_argument(
        "--sim-threads",
        type=int,
        default=None,
        help="simulation threads of the env's execute (default: --threads-torch if given, else every core)",
    )
    parser.add_argument(
        "--reuse-iterations", type=int, default=0, help="DiSkilL's reuse_iterations M (default 0: the paper's update)"
    )
    parser.add_argument(
        "--replan-every", type=int, default=None, help="replan every this many control steps (default: no replanning)"
    )
    parser.add_argument(
        "--max-plans",
        type=int,
        nargs="*",
        default=None,
        help="with --replan-every: the most plans per episode, one row per value (default: as many as fit)",
    )
    parser.add_argument(
        "--algo", choices=("diskill", "lindiskill", "bbrl"), default="diskill", help="the algorithm (its YAML)"
    )
    parser.add_argument("--ids", nargs="*", default=list(DEFAULT_IDS))
    args = parser.parse_args()
    if args.max_plans is not None and args.replan_every is None:
        parser.error("--max-plans needs --replan-every")
    schedules: list[dict | None] = [None]
    if args.replan_every is not None:
        schedules = [{"every": args.replan_every, "max_plans": m} for m in (args.max_plans or [None])]
    if args.threads_torch is not None:
        th.set_num_threads(args.threads_torch)
    sim_threads = args.sim_threads if args.sim_threads is not None else args.threads_torch
    if sim_threads is not None and sim_threads < 1:
        parser.error(f"--sim-threads must be >= 1, got {sim_threads}")
    table = load_hyperparams(args.algo)
    sim = sim_threads if sim_threads is not None else f"every core ({os.cpu_count()})"
    threads = f"torch threads {th.get_num_threads()} (expert and critic updates: 1), simulation threads {sim}"
    print(describe_machine())
    warm_up = max(1, args.reuse_iterations)
    reuse = f"; reuse_iterations {args.reuse_iterations}" if args.reuse_iterations else ""
    print(f"{args.algo}: seconds per iteration (mean of {args.iterations}, after {warm_up} warm-up); {threads}{reuse}")
    print("| task | K x n | plans | " + " | ".join(PHASES) + " | iteration | updates share | whole run (h) |")
    print("|---" * (len(PHASES) + 6) + "|")
    for env_id, replan in [(env_id, replan) for env_id in args.ids for replan in schedules]:
        if env_id not in gym.registry:
            print(f"| {env_id} | (not registered: skipped) |")
            continue
        cfg = {k: v for k, v in table[env_id].items() if k not in ("n_timesteps", "policy")}
        env_kwargs = {} if replan is None else {"replan": replan}
        env = gym.make(env_id, **env_kwargs) if sim_threads is None else make_env(env_id, env_kwargs, sim_threads)
        plans = env.unwrapped.num_plans if replan is not None else 1
        cfg["reuse_iterations"] = args.reuse_iterations
        if args.algo == "bbrl":
            model = BBRL(table[env_id]["policy"], env, seed=0, **cfg)
            experts, per_expert = 1, cfg["samples_per_iteration"]
        else:
            model = DiSkilL(
                table[env_id]["policy"], env, seed=0, num_reference_contexts=cfg["context_batch_size"], **cfg
            )
            experts, per_expert = cfg["num_experts"], cfg["samples_per_expert"]
        per_it = experts * per_expert
        model.learn(warm_up * per_it)  # warm-up (thread pools, caches; with reuse: a full buffer)
        rows = []
        for _ in range(args.iterations):
            model.learn(per_it, reset_num_timesteps=False)
            # BBRL has no context update (its phase is absent: 0)
            rows.append([model._timings.get(p, 0.0) for p in PHASES] + [model._timings["iteration"]])
        mean = np.mean(rows, axis=0)
        share = sum(mean[2:5]) / mean[-1]
        hours = mean[-1] * table[env_id]["n_timesteps"] / per_it / 3600
        print(
            f"| {env_id} | {experts} x {per_expert} | {plans if replan else 'off'} | "
            + " | ".join(f"{v:.3f}" for v in mean)
            + f" | {share:.0%} | {hours:.1f} |"
        )


if __name__ == "__main__":
    main()

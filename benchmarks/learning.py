"""Learning curves of DiSkilL, LinDi-SkilL and BBRL: IQM over seeds of evaluation return and success.

Each run trains for ``--budget`` episodes with the paper's hyperparameters for the task (5LR table for the
reacher) and evaluates at every ``--eval-every`` episodes on ``--eval-contexts`` fresh contexts with the
paper's protocol (expert sampled from the gating, its mean executed; BBRL: its mean). Runs execute in
parallel processes (one simulation thread and one torch thread each). Prints one Markdown table per metric:
IQM (interquartile mean over seeds) at each checkpoint, and the final tip distance on the reacher, and the
training statistics of the last iteration (``train/context_entropy``, ``train/active_experts``, ...).

Every finished run writes ``<out>/<algo>_seed<k>.json`` (its curve, final statistics and time) at once; a later
call with the same ``--out`` skips the runs whose file exists, so a stopped benchmark resumes (an unfinished run
starts again from its beginning: a run takes minutes) and ``--report`` prints the tables from the files alone.

Run: ``python benchmarks/learning.py --env diskill/Reacher5L-v0 --budget 45000 --seeds 3 --workers 2``; the algorithm
``diskill_autograd`` is Di-SkilL with the reference (autograd) context update, to set beside ``diskill`` (the fused
default): ``--algos diskill diskill_autograd --compare diskill diskill_autograd``; ``diskill_expert_autograd`` the same
for the expert update (``expert_update_backend="autograd"``).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

# paper, table tab:Reacher_bbrl_ours: Di-SkilL's column
_DISKILL_5LR = dict(
    policy="MPPolicy",
    num_experts=10,
    samples_per_expert=25,
    context_batch_size=5000,
    alpha=1e-2,
    beta=8.0,
    expert_hidden_sizes=[32, 32],
    critic_hidden_sizes=[32, 32],
    context_hidden_sizes=[16, 16],
    cov_bound=1e-3,
    mean_bound=0.05,
    trust_region_coeff=100.0,
)
REACHER_5LR = {
    "diskill": _DISKILL_5LR,
    # LinDi-SkilL's column: Di-SkilL's but for linear experts (no hidden sizes) and a tighter covariance bound
    "lindiskill": {
        **{key: value for key, value in _DISKILL_5LR.items() if key != "expert_hidden_sizes"},
        "policy": "LinearMPPolicy",
        "cov_bound": 5e-4,
    },
    "bbrl": dict(
        policy="MPPolicy",
        samples_per_iteration=240,
        expert_hidden_sizes=[64, 64],
        critic_hidden_sizes=[32, 32],
        cov_bound=5e-3,
        mean_bound=0.05,
        trust_region_coeff=25.0,
    ),
}


# the reference context update (autograd), to check at campaign length that the fused default learns the same
REACHER_5LR["diskill_autograd"] = {**REACHER_5LR["diskill"], "context_update_backend": "autograd"}
# the reference expert update (autograd through the KL-projected objective), for the same check of the fused one
REACHER_5LR["diskill_expert_autograd"] = {**REACHER_5LR["diskill"], "expert_update_backend": "autograd"}


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% (rliable's IQM for one task)."""
    values = np.sort(np.asarray(values, dtype=np.float64))
    n = len(values)
    lo, hi = int(np.floor(0.25 * n)), int(np.ceil(0.75 * n))
    return float(values[lo:hi].mean()) if hi > lo else float(values.mean())


def evaluate(model, env, n_contexts: int, seed: int) -> dict[str, float]:
    import torch as th

    contexts = env.sample_contexts(n_contexts, np.random.default_rng(10_000 + seed))
    with th.no_grad():
        ctx = th.as_tensor(contexts, dtype=model.policy.dtype)
        experts = model.policy.select_experts(ctx, deterministic=False)
        params = model.policy.expert_params(ctx, experts, sample=False).numpy()
    returns, infos = env.execute(contexts, params)
    out = {"return": float(returns.mean()), "success": float(np.mean(infos["success"]))}
    if "distance" in infos:
        out["distance"] = float(np.mean(infos["distance"]))
    return out


# training statistics of the last iteration that the report prints (those an algorithm does not log are left out)
FINAL_STATS = ("context_entropy", "active_experts", "expert_entropy")


def run(algo: str, env_id: str, seed: int, budget: int, eval_every: int, eval_contexts: int, out: str) -> dict:
    import gymnasium as gym
    import torch as th

    from sb3_diskill import BBRL, DiSkilL

    th.set_num_threads(1)
    kwargs = dict(REACHER_5LR[algo])
    policy = kwargs.pop("policy")
    env = gym.make(env_id, num_threads=1)
    cls = BBRL if algo == "bbrl" else DiSkilL
    if cls is DiSkilL:
        kwargs["num_reference_contexts"] = kwargs["context_batch_size"]
    model = cls(policy, env, seed=seed, **kwargs)
    base = env.unwrapped
    curve = [(0, evaluate(model, base, eval_contexts, seed))]
    start = time.perf_counter()
    for target in range(eval_every, budget + 1, eval_every):
        # whole iterations: the checkpoint is the first iteration boundary at or after the target
        model.learn(max(target - model.num_timesteps, 0), reset_num_timesteps=False)  # learn refuses < 0
        curve.append((model.num_timesteps, evaluate(model, base, eval_contexts, seed)))
    final = {k: float(v) for k, v in model._train_stats.items() if k in FINAL_STATS}
    result = {"algo": algo, "seed": seed, "curve": curve, "final_stats": final, "seconds": time.perf_counter() - start}
    path = Path(out) / f"{algo}_seed{seed}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=1))
    os.replace(tmp, path)  # atomic: a stop never leaves half a result
    return result


def report(results: list[dict], algos: list[str], budget: int, eval_every: int, eval_contexts: int) -> None:
    """Print the Markdown tables (IQM over seeds) of the given runs."""
    for metric in ("return", "success", "distance"):
        print(f"\nIQM evaluation {metric} ({eval_contexts} contexts; gating-sampled expert, mean parameters)")
        print("columns: checkpoint targets in episodes (each run checkpoints at its first iteration boundary after)")
        steps = list(range(0, budget + 1, eval_every))
        print("| algo | " + " | ".join(str(t) for t in steps) + " | seconds/run |")
        print("|---" * (len(steps) + 2) + "|")
        for algo in algos:
            runs = [r for r in results if r["algo"] == algo]
            if not runs:
                continue
            cells = []
            for i in range(len(steps)):
                vals = [r["curve"][i][1].get(metric, np.nan) for r in runs if i < len(r["curve"])]
                cells.append(f"{iqm(vals):.3f}" if metric != "return" else f"{iqm(vals):.1f}")
            secs = np.mean([r["seconds"] for r in runs])
            print(f"| {algo} | " + " | ".join(cells) + f" | {secs:.0f} |")
    print(f"\nTraining statistics of the last iteration (IQM over seeds; train/<name> in TensorBoard), at {budget}")
    print("| algo | seeds | " + " | ".join(FINAL_STATS) + " |")
    print("|---" * (len(FINAL_STATS) + 2) + "|")
    for algo in algos:
        runs = [r for r in results if r["algo"] == algo]
        if runs:
            cells = [
                f"{iqm([r['final_stats'][k] for r in runs]):.3f}" if k in runs[0].get("final_stats", {}) else "-"
                for k in FINAL_STATS
            ]
            print(f"| {algo} | {len(runs)} | " + " | ".join(cells) + " |")


def compare(results: list[dict], first: str, second: str, budget: int, eval_every: int) -> bool:
    """Print, at every checkpoint, each algorithm's IQM and whether it lies inside the other's range over seeds.

    The campaign-length check of a fast path against its reference (``--compare diskill diskill_autograd``): the two
    learn the same if, at every checkpoint and for every metric, each one's IQM lies within the other's seeds.

    :return: whether that holds everywhere
    """
    steps = list(range(0, budget + 1, eval_every))
    ok = True
    for metric in ("return", "success", "distance"):
        print(f"\n{metric}: IQM [min, max over seeds]; 'yes' where each IQM lies in the other's range")
        print(f"| checkpoint | {first} | {second} | within |")
        print("|---|---|---|---|")
        for i, step in enumerate(steps):
            stats = []
            for algo in (first, second):
                vals = [r["curve"][i][1][metric] for r in results if r["algo"] == algo and i < len(r["curve"])]
                stats.append((iqm(vals), min(vals), max(vals)) if vals else (np.nan, np.nan, np.nan))
            (a, a_lo, a_hi), (b, b_lo, b_hi) = stats
            inside = bool(b_lo <= a <= b_hi and a_lo <= b <= a_hi)
            ok &= inside
            cells = [f"{m:.3f} [{lo:.3f}, {hi:.3f}]" for m, lo, hi in stats]
            print(f"| {step} | {cells[0]} | {cells[1]} | {'yes' if inside else 'no'} |")
    print(f"\n{first} and {second}: {'the same at every checkpoint' if ok else 'NOT the same at every checkpoint'}")
    return ok


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="diskill/Reacher5L-v0")
    parser.add_argument("--algos", nargs="*", default=["diskill", "lindiskill", "bbrl"])
    parser.add_argument("--budget", type=int, default=20_000, help="episodes per run")
    parser.add_argument("--eval-every", type=int, default=5_000, help="episodes between checkpoints")
    parser.add_argument("--eval-contexts", type=int, default=500)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="benchmarks/results/learning", help="folder of the per-run result files")
    parser.add_argument("--report", action="store_true", help="only print the tables of the runs in --out")
    parser.add_argument(
        "--compare", nargs=2, metavar=("A", "B"), help="also check, per checkpoint, each IQM against the other's seeds"
    )
    args = parser.parse_args()
    if args.env != "diskill/Reacher5L-v0":
        raise SystemExit("only the reacher's hyperparameters are wired in here; use python -m sb3_diskill.evaluate")
    out = Path(args.out)
    if args.report and not any(out.glob("*_seed*.json")):
        raise SystemExit(f"--report: no result files (<algo>_seed<k>.json) in --out {out}")
    out.mkdir(parents=True, exist_ok=True)
    wanted = [(a, s) for a in args.algos for s in range(args.seeds)]
    done = {(a, s): out / f"{a}_seed{s}.json" for a, s in wanted if (out / f"{a}_seed{s}.json").exists()}
    jobs = [
        (a, args.env, s, args.budget, args.eval_every, args.eval_contexts, str(out))
        for a, s in wanted
        if (a, s) not in done
    ]
    start = time.perf_counter()
    if jobs and not args.report:
        print(f"{len(jobs)} runs to do, {len(done)} already in {out}", flush=True)
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            list(pool.map(run, *zip(*jobs, strict=True)))
    results = [
        json.loads((out / f"{a}_seed{s}.json").read_text()) for a, s in wanted if (out / f"{a}_seed{s}.json").exists()
    ]
    print(f"{args.env}: {args.seeds} seeds, budget {args.budget} episodes, wall {time.perf_counter() - start:.0f} s")
    report(results, args.algos, args.budget, args.eval_every, args.eval_contexts)
    if args.compare:
        compare(results, *args.compare, args.budget, args.eval_every)


if __name__ == "__main__":
    main()

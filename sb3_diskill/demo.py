"""The README's main command: train Di-SkilL on the 5-link reacher with a small budget.

``python -m sb3_diskill.demo [--episodes 6000] [--experts 5] [--tensorboard-log runs]`` trains with a progress
bar, writes TensorBoard logs (``tensorboard --logdir runs``: scalars, per-expert scalars, the Figure 2 plots and
the hyperparameters), saves the model, evaluates it on fresh goals (expert sampled from the gating, its mean
executed, as in the paper's evaluation) and prints the result beside what to expect at the default budget.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_diskill import DiSkilL

#: iterations between the Figure 2 plots in TensorBoard (the default budget has 48 iterations: 3 sets of plots)
ANALYSIS_FREQ = 16
DEFAULT_EPISODES = 6000
#: the demo's task: its hyperparameters (below) and its printed evaluation (tip distance, success) are the reacher's
ENV_ID = "diskill/Reacher5L-v0"
#: the demo's evaluation at its defaults (6000 episodes, seed 0), measured on the 2-core development machine with
#: torch 2.13 (CPU); another machine's floating point may shift it a little
REFERENCE = {"return": -77.1, "distance": 0.385, "success": 0.07}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, help="training budget in episodes")
    parser.add_argument("--experts", type=int, default=5)
    parser.add_argument("--samples-per-expert", type=int, default=25)
    parser.add_argument("--tensorboard-log", default="runs")
    parser.add_argument("--save", default="runs/diskill_reacher.zip")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--verbose", type=int, default=0, help="1: SB3's table after every iteration")
    parser.add_argument("--no-progress-bar", action="store_true", help="no progress bar (e.g. in a log file)")
    args = parser.parse_args(argv)

    # The paper's 5LR table (tab:Reacher_bbrl_ours), with fewer experts and a smaller context batch.
    model = DiSkilL(
        "MPPolicy",
        ENV_ID,
        num_experts=args.experts,
        samples_per_expert=args.samples_per_expert,
        context_batch_size=1000,
        num_reference_contexts=1000,
        alpha=1e-2,
        beta=8.0,
        expert_hidden_sizes=[32, 32],
        critic_hidden_sizes=[32, 32],
        cov_bound=1e-3,
        mean_bound=0.05,
        tensorboard_log=args.tensorboard_log,
        tensorboard_analysis_freq=ANALYSIS_FREQ,
        verbose=args.verbose,
        seed=args.seed,
    )
    iterations = -(-args.episodes // (args.experts * args.samples_per_expert))
    print(
        f"training Di-SkilL on {ENV_ID}: {args.episodes} episodes ({iterations} iterations of {args.experts} "
        f"experts x {args.samples_per_expert}); TensorBoard: {args.tensorboard_log}/diskill_reacher_<n>",
        flush=True,
    )
    start = time.perf_counter()
    model.learn(args.episodes, tb_log_name="diskill_reacher", progress_bar=not args.no_progress_bar)
    elapsed = time.perf_counter() - start
    model.save(args.save)

    vec_env = model.get_env()
    assert isinstance(vec_env, DummyVecEnv)  # SB3 wraps the env id in a DummyVecEnv
    env: Any = vec_env.envs[0].unwrapped  # the black-box env (sample_contexts, execute)
    contexts = env.sample_contexts(500, np.random.default_rng(args.seed + 1))
    with th.no_grad():
        ctx = th.as_tensor(contexts, dtype=model.policy.dtype)
        experts = model.policy.select_experts(ctx, deterministic=False)
        params = model.policy.expert_params(ctx, experts, sample=False).numpy()
    returns, infos = env.execute(contexts, params)
    print(
        f"\ntrained {model.num_timesteps} episodes in {elapsed:.0f} s ({model.num_timesteps / elapsed:.0f} episodes/s)"
        f"\nevaluation on 500 new goals: mean return {returns.mean():.1f}, "
        f"final tip distance {infos['distance'].mean():.3f} m (median {np.median(infos['distance']):.3f} m), "
        f"success (< 5 cm) {infos['success'].mean():.0%}"
        f"\nexperts used: {np.bincount(experts.numpy(), minlength=args.experts).tolist()}"
        f"\nmodel saved to {args.save}; TensorBoard: tensorboard --logdir {args.tensorboard_log}"
    )
    at_defaults = args.episodes == DEFAULT_EPISODES and args.seed == 0 and args.experts == 5
    print(
        f"to expect {'here' if at_defaults else f'at the defaults ({DEFAULT_EPISODES} episodes, seed 0, 5 experts)'}: "
        f"mean return about {REFERENCE['return']:.0f}, tip distance about {REFERENCE['distance']:.2f} m, success about "
        f"{REFERENCE['success']:.0%}. This budget is 0.5% of the paper's 5LR runs (1.1M episodes): the experts have "
        "only begun to reach; `--episodes` buys more."
    )


if __name__ == "__main__":
    main()

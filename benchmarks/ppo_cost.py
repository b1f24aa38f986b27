"""Cost of SB3's PPO on the step-based tasks at the paper's PPO settings (``hyperparams/ppo.yml``).

PPO is the step-based baseline of the paper's 5LR and BPO claims. One PPO iteration collects ``n_envs x n_steps``
simulator steps (16 x 1024 in both tables) and runs ``n_epochs`` over them. This times whole iterations (after one
warm-up) with the YAML's settings, built as rl-zoo3 builds them (``make_vec_env`` with ``n_envs`` envs and, with
``normalize: true``, ``VecNormalize``), and extrapolates the YAML's ``n_timesteps`` (the simulated episodes of
Di-SkilL's budget on the black-box twin) and a quarter of it. One process, ``--threads-torch`` torch threads.
``--vec-env batched`` (default) steps the envs as ``evaluate`` and ``sb3_diskill.train`` do (``BatchedStepVecEnv``, one
``step_batch`` call for all envs); ``--vec-env dummy`` as plain rl-zoo3 does (``DummyVecEnv`` of ``Monitor``-wrapped
envs): the same numbers bit for bit, at different speeds.

Run: ``python benchmarks/ppo_cost.py [--iterations 2] [--threads-torch 1] [--vec-env batched|dummy]
[--ids diskill/Reacher5LStep-v0 ...]``
"""

from __future__ import annotations

import argparse
import time

import torch as th
from machine import describe_machine  # benchmarks/machine.py (the script's folder is on sys.path)
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

import sb3_diskill_envs  # noqa: F401  (registers the ids)
from sb3_diskill.common.batched_vec_env import BatchedStepVecEnv
from sb3_diskill.evaluate.policy_kwargs import eval_policy_kwargs
from sb3_diskill.zoo import load_hyperparams
from sb3_diskill_envs import STEP_BASED_IDS

ZOO_KEYS = ("policy", "n_timesteps", "n_envs", "normalize")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=2, help="timed iterations (after one warm-up)")
    parser.add_argument("--threads-torch", type=int, default=1, help="torch threads")
    parser.add_argument("--vec-env", choices=("batched", "dummy"), default="batched", help="how the envs are stepped")
    parser.add_argument("--ids", nargs="*", default=list(STEP_BASED_IDS))
    args = parser.parse_args()
    th.set_num_threads(args.threads_torch)
    table = load_hyperparams("ppo")
    print(describe_machine())
    print(
        f"PPO, seconds per iteration (mean of {args.iterations} after a warm-up); torch threads {args.threads_torch}; "
        f"vec env {args.vec_env}"
    )
    print("| task | steps per iteration | iteration (s) | steps/s | quarter budget (steps, h) | full (steps, h) |")
    print("|---|---|---|---|---|---|")
    for env_id in args.ids:
        cfg = dict(table[env_id])
        vec_env_cls = BatchedStepVecEnv if args.vec_env == "batched" else None  # None: DummyVecEnv
        venv = make_vec_env(env_id, n_envs=cfg["n_envs"], seed=0, vec_env_cls=vec_env_cls)
        if cfg.get("normalize"):
            venv = VecNormalize(venv, gamma=cfg.get("gamma", 0.99))
        kwargs = {k: v for k, v in cfg.items() if k not in ZOO_KEYS}
        kwargs["policy_kwargs"] = eval_policy_kwargs(kwargs.get("policy_kwargs", "{}"))
        model = PPO(cfg["policy"], venv, seed=0, device="cpu", **kwargs)
        per_it = model.n_envs * model.n_steps
        model.learn(per_it)  # warm-up
        start = time.perf_counter()
        model.learn(args.iterations * per_it, reset_num_timesteps=False)
        seconds = (time.perf_counter() - start) / args.iterations
        rate = per_it / seconds
        full = int(cfg["n_timesteps"])
        print(
            f"| {env_id} | {per_it} | {seconds:.2f} | {rate:.0f} | {full // 4:.3g}, {full / 4 / rate / 3600:.1f} | "
            f"{full:.3g}, {full / rate / 3600:.1f} |",
            flush=True,
        )
        venv.close()


if __name__ == "__main__":
    main()

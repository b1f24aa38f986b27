"""Milliseconds per episode of every registered MuJoCo black-box task.

Columns: (a) physics alone: a plain ``mj_step`` loop at zero control for the episode's number of
physics steps; (b) one black-box ``step``; (c) ``execute`` on a batch of 256 episodes with 1 and with
2 threads; then batched(1 thread) / physics and the speed-up of 2 threads over 1; (d) the peak memory
of one ``execute`` of ``--memory-batch`` (5000) episodes with 2 threads, per episode: the rise of the
peak resident set size (``ru_maxrss``, which counts NumPy, torch and MuJoCo allocations alike) over the
resident size before the batch, measured in a fresh subprocess per task.

Run: ``python benchmarks/episodes.py [--batch 256] [--repeats 3] [--memory-batch 5000] [--ids ...]``
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import time

import gymnasium as gym
import mujoco
import numpy as np
from machine import describe_machine  # benchmarks/machine.py (the script's folder is on sys.path)

import sb3_diskill_envs
from sb3_diskill_envs.mp.mujoco_black_box import MuJoCoBlackBoxEnv, load_asset


def _best_of(fn, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def physics_ms(env: MuJoCoBlackBoxEnv, episodes: int, repeats: int) -> float:
    model = load_asset(env.model_file)
    data = mujoco.MjData(model)
    nstep = env.horizon * env.frame_skip

    def run():
        for _ in range(episodes):
            mujoco.mj_resetData(model, data)
            for _ in range(nstep):
                mujoco.mj_step(model, data)

    return 1e3 * _best_of(run, repeats) / episodes


def bench(env_id: str, batch: int, repeats: int) -> dict[str, float]:
    rng = np.random.default_rng(0)
    env1 = gym.make(env_id, num_threads=1).unwrapped
    env2 = gym.make(env_id, num_threads=2).unwrapped
    contexts = env1.sample_contexts(batch, rng)
    # Small random parameters: executed (valid) trajectories, as during learning.
    params = np.clip(
        rng.normal(size=(batch, env1.action_space.shape[0])) * 0.3, env1.action_space.low, env1.action_space.high
    )
    singles = min(20, batch)  # episodes of the per-episode timings
    row = {"physics": physics_ms(env1, singles, repeats)}

    def steps():
        for i in range(singles):
            env1.reset(options={"context": contexts[i]})
            env1.step(params[i])

    row["step"] = 1e3 * _best_of(steps, repeats) / singles
    for name, env in (("batch_1t", env1), ("batch_2t", env2)):
        env.execute(contexts, params)  # warm-up: thread pool and caches
        row[name] = 1e3 * _best_of(lambda env=env: env.execute(contexts, params), repeats) / batch
    row["executed"] = float(np.mean(env1.execute(contexts, params)[1]["executed"]))
    env1.close()
    env2.close()
    return row


def _resident_bytes() -> int:
    with open("/proc/self/statm") as f:  # Linux: resident pages are the second field
        return int(f.read().split()[1]) * resource.getpagesize()


def probe_memory(env_id: str, batch: int) -> float:
    """Peak memory of one ``execute`` of ``batch`` episodes, MB per episode (run in a fresh process).

    :param env_id: a MuJoCo black-box id
    :param batch: episodes of the batch
    :return: (peak resident size during the batch - resident size before it) / batch, in MB
    """
    rng = np.random.default_rng(0)
    env = gym.make(env_id, num_threads=2).unwrapped
    contexts = env.sample_contexts(batch, rng)
    params = np.clip(
        rng.normal(size=(batch, env.action_space.shape[0])) * 0.3, env.action_space.low, env.action_space.high
    )
    env.execute(contexts[:4], params[:4])  # warm-up: thread pool, torch and NumPy caches
    before = _resident_bytes()
    env.execute(contexts, params)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux
    env.close()
    return max(peak - before, 0) / batch / 1e6


def peak_memory_mb(env_id: str, batch: int) -> float:
    """:func:`probe_memory` in a subprocess, so that earlier tasks' peaks do not hide this one's."""
    cmd = [sys.executable, __file__, "--probe-memory", env_id, "--memory-batch", str(batch)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return float(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--memory-batch", type=int, default=5000, help="episodes of the peak-memory batch (0: skip)")
    parser.add_argument("--ids", nargs="*", default=None)
    parser.add_argument("--probe-memory", default=None, help=argparse.SUPPRESS)  # the subprocess of peak_memory_mb
    args = parser.parse_args()
    if args.probe_memory is not None:
        print(probe_memory(args.probe_memory, args.memory_batch))
        return
    ids = args.ids or [
        i for i in sorted(sb3_diskill_envs.BLACK_BOX_IDS) if isinstance(gym.make(i).unwrapped, MuJoCoBlackBoxEnv)
    ]
    print(describe_machine())
    print(f"batch {args.batch}, best of {args.repeats}; ms per episode; peak MB per episode of {args.memory_batch}")
    print(
        "| task | physics alone | one step | batch 1 thread | batch 2 threads | batch1/physics | 2t speed-up "
        "| executed | peak MB/episode |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for env_id in ids:
        r = bench(env_id, args.batch, args.repeats)
        memory = f"{peak_memory_mb(env_id, args.memory_batch):.3f}" if args.memory_batch > 0 else "-"
        print(
            f"| {env_id} | {r['physics']:.2f} | {r['step']:.2f} | {r['batch_1t']:.2f} | {r['batch_2t']:.2f} "
            f"| {r['batch_1t'] / r['physics']:.2f} | {r['batch_1t'] / r['batch_2t']:.2f} | {r['executed']:.0%} "
            f"| {memory} |"
        )


if __name__ == "__main__":
    main()

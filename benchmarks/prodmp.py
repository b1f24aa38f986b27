"""Milliseconds per call of the batched ProDMP for 1000 trajectories (5 DoF, 201 time steps, float32).

Two configurations are timed: fixed tau and learned tau + delay. When ``mp_pytorch`` is installed its
ProDMP (``update_inputs`` + ``get_trajs``, object built once) is timed interleaved with ours on the same
inputs, so the machine's load affects both alike. Minimum and median over ``--repeats`` calls after 5
warm-up calls are printed.

Run: ``python benchmarks/prodmp.py [--repeats 40] [--batch 1000]``
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import time
from collections.abc import Callable

import torch
from machine import describe_machine  # benchmarks/machine.py (the script's folder is on sys.path)

from sb3_diskill_envs.mp.prodmp import ProDMPConfig, prodmp_trajectory


def _inputs(config: ProDMPConfig, batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random params (tau/delay inside their bounds), init_pos and init_vel (zero when the delay is learned)."""
    gen = torch.Generator().manual_seed(seed)
    params = torch.randn(batch, config.num_params, generator=gen)  # (B, P)
    layout = config.param_layout()
    for learned, index, bound in (
        (config.learn_tau, layout.tau_index, config.tau_bound),
        (config.learn_delay, layout.delay_index, config.delay_bound),
    ):
        if learned:
            params[:, index] = bound[0] + (bound[1] - bound[0]) * torch.rand(batch, generator=gen)
    init_pos = torch.randn(batch, config.num_dof, generator=gen)  # (B, D)
    init_vel = torch.zeros(batch, config.num_dof) if config.learn_delay else torch.randn(batch, config.num_dof)
    return params, init_pos, init_vel


def _mp_pytorch_reference(config: ProDMPConfig, inputs, times: torch.Tensor) -> Callable[[], object] | None:
    """mp_pytorch's ProDMP on the same inputs, or None when it is not installed (it is GPL: never a dependency)."""
    try:
        from mp_pytorch.mp import MPFactory
    except ImportError:
        return None
    params, init_pos, init_vel = inputs
    batch = params.shape[0]
    root_logger = logging.getLogger()
    old_level = root_logger.level
    root_logger.setLevel(logging.ERROR)  # mp_pytorch logs its configuration at INFO
    mp_args = dict(
        num_basis=config.num_basis, basis_bandwidth_factor=3.0, num_basis_outside=0, alpha=25.0, alpha_phase=2.0,
        dt=0.01, weights_scale=1.0, goal_scale=1.0, auto_scale_basis=True, relative_goal=True, disable_goal=False,
    )  # fmt: skip
    mp = MPFactory.init_mp(
        "prodmp", mp_args, num_dof=config.num_dof, tau=config.duration, learn_tau=config.learn_tau,
        learn_delay=config.learn_delay,
    )  # fmt: skip
    root_logger.setLevel(old_level)

    def reference():
        mp.update_inputs(times.expand(batch, -1), params, None, torch.zeros(batch), init_pos, init_vel)
        return mp.get_trajs(get_pos_cov=False, get_pos_std=False, get_vel_cov=False, get_vel_std=False)

    return reference


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=40, help="timed calls per implementation")
    parser.add_argument("--batch", type=int, default=1000, help="trajectories per call")
    args = parser.parse_args()
    print(describe_machine())
    times = 0.01 * torch.arange(201, dtype=torch.float32)
    fixed = ProDMPConfig(num_dof=5, duration=2.0, num_basis=5, relative_goal=True, auto_scale_basis=True)
    learned = dataclasses.replace(fixed, learn_tau=True, tau_bound=(0.5, 2.0), learn_delay=True, delay_bound=(0.0, 0.5))
    for name, config in (("fixed tau", fixed), ("learned tau+delay", learned)):
        inputs = _inputs(config, args.batch)
        candidates = {"sb3_diskill": lambda c=config, a=inputs: prodmp_trajectory(c, *a, times)}
        reference = _mp_pytorch_reference(config, inputs, times)
        if reference is not None:
            candidates["mp_pytorch"] = reference
        for _ in range(5):  # warm-up
            for fn in candidates.values():
                fn()
        samples = {key: [] for key in candidates}
        for _ in range(args.repeats):
            for key, fn in candidates.items():
                start = time.perf_counter()
                fn()
                samples[key].append((time.perf_counter() - start) * 1e3)
        for key, values in samples.items():
            values.sort()
            print(
                f"{key:>11}: {args.batch} x (5 DoF, 201 steps), float32, {name}: "
                f"min {values[0]:.2f} ms, median {values[len(values) // 2]:.2f} ms"
            )


if __name__ == "__main__":
    main()

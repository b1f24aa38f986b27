"""Milliseconds of one KL trust-region projection, forward and backward, at K experts and d parameters.

Two timings per (threads, dtype): ``project_cov_kl`` alone (the covariance part of Otto et al.'s KL projection),
and the whole layer ``TrustRegionProjection("kl")`` (mean + covariance) with its
``trust_region_loss`` on ``--samples`` contexts per expert. Defaults are 5LR's sizes: K = 10, d = 35.
Median and minimum over 20 timed repeats after 5 warm-up repeats.

Run: ``python benchmarks/projections.py [--experts 10] [--dim 35] [--samples 50]``
"""

from __future__ import annotations

import argparse
import time

import torch
from machine import describe_machine  # benchmarks/machine.py (the script's folder is on sys.path)

from sb3_diskill.moe.projections import TrustRegionProjection, project_cov_kl, trust_region_loss


def _random_factors(k: int, d: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """An old Cholesky factor (K, d, d) and a new one ``L_old (I + 0.05 tril noise)`` near it."""
    a = torch.randn(k, d, d, generator=gen, dtype=torch.float64)
    chol_old = torch.linalg.cholesky(a @ a.mT / d + 0.5 * torch.eye(d, dtype=torch.float64))
    factor = torch.eye(d, dtype=torch.float64) + 0.05 * torch.randn(k, d, d, generator=gen, dtype=torch.float64).tril()
    factor = factor.tril(-1) + torch.diag_embed(torch.diagonal(factor, dim1=-2, dim2=-1).abs().clamp_min(0.05))
    return chol_old, chol_old @ factor


def _time_layer(k: int, n: int, d: int, dtype: torch.dtype, repeats: int = 20) -> dict[str, list[float]]:
    """Sorted seconds of ``repeats`` forward+backward calls of each timed function, after 5 warm-up calls."""
    gen = torch.Generator().manual_seed(0)
    chol_old, chol_new = _random_factors(k, d, gen)
    chol_old = chol_old.to(dtype)
    chol = chol_new.to(dtype).requires_grad_()  # (K, d, d)
    noise = torch.randn(k, n, d, generator=gen, dtype=torch.float64)
    mean_old = torch.randn(k, n, d, generator=gen, dtype=torch.float64).to(dtype)  # (K, n, d)
    mean = (mean_old + 0.1 * noise.to(dtype)).requires_grad_()
    layer = TrustRegionProjection("kl", 0.05, 0.005)

    def layer_and_loss() -> None:
        trust_region_loss(mean, chol, *layer(mean, chol, mean_old, chol_old)).backward()

    runs = {
        "project_cov_kl": lambda: project_cov_kl(chol, chol_old, 0.005).square().sum().backward(),
        f"TrustRegionProjection('kl') + trust_region_loss (n={n})": layer_and_loss,
    }
    times = {key: [] for key in runs}
    for repeat in range(5 + repeats):
        for key, fn in runs.items():
            start = time.perf_counter()
            fn()
            if repeat >= 5:  # warm-up
                times[key].append(time.perf_counter() - start)
    return {key: sorted(values) for key, values in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experts", type=int, default=10, help="K")
    parser.add_argument("--dim", type=int, default=35, help="d, the number of ProDMP parameters")
    parser.add_argument("--samples", type=int, default=50, help="contexts per expert for the layer's mean part")
    args = parser.parse_args()
    k, d, n = args.experts, args.dim, args.samples
    print(describe_machine())
    for threads in sorted({1, torch.get_num_threads()}):
        torch.set_num_threads(threads)
        for dtype in (torch.float64, torch.float32):
            for key, values in _time_layer(k, n, d, dtype).items():
                print(
                    f"{dtype}, K={k}, d={d}: {key} forward+backward: median {1e3 * values[len(values) // 2]:.2f} ms, "
                    f"min {1e3 * values[0]:.2f} ms ({threads} threads)"
                )


if __name__ == "__main__":
    main()

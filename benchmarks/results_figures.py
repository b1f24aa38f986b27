"""Figures of docs/RESULTS.md from a results folder of ``python -m sb3_diskill.evaluate``.

For one task: the Figure 2 analysis of the best finished seed of each mixture algorithm (``plot_analysis``: context
regions, active experts, trajectories at solved and at unsolved contexts), and the map of successful skills per
context of every algorithm's best finished seed side by side (``plot_successful_skills``). The learning curves
are ``evaluate``'s own ``learning_curves.png``, copied beside them (step-based runs, PPO, appear only there: the
maps are of black-box policies).

Run: ``MUJOCO_GL=egl python benchmarks/results_figures.py --out results/5lr --env diskill/Reacher5L-v0
--figures docs/results --prefix 5lr``
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from matplotlib.figure import Figure

from sb3_diskill import plots
from sb3_diskill.evaluate.export import finished_runs
from sb3_diskill.evaluate.specs import ALGOS, load_algo_class
from sb3_diskill.evaluate.step_based import STEP_BASED_ALGOS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="results folder of evaluate")
    parser.add_argument("--env", required=True, help="the task's env id")
    parser.add_argument("--figures", required=True, help="folder of the PNGs")
    parser.add_argument("--prefix", required=True, help="file name prefix, e.g. 5lr")
    parser.add_argument("--resolution", type=int, default=40, help="grid points per axis of the maps")
    args = parser.parse_args()
    import gymnasium as gym

    import sb3_diskill_envs  # noqa: F401  (registers the diskill/ envs)

    out, figures = Path(args.out), Path(args.figures)
    figures.mkdir(parents=True, exist_ok=True)
    if (out / "learning_curves.png").is_file():
        shutil.copyfile(out / "learning_curves.png", figures / f"{args.prefix}_learning_curves.png")
    runs = {
        algo: seeds
        for (algo, env_id), seeds in finished_runs(out).items()
        if env_id == args.env and algo not in STEP_BASED_ALGOS
    }
    if not runs:
        raise SystemExit(f"no finished run of {args.env} under {out}")
    best, envs = {}, {}
    for algo, seeds in runs.items():
        run = max(seeds, key=lambda r: r["final_return"])
        best[algo] = (load_algo_class(algo).load(run["run_dir"] / "model.zip", safe=True, device="cpu"), run)
        config = json.loads((run["run_dir"] / "config.json").read_text())
        envs[algo] = gym.make(args.env, **config.get("env_kwargs", {}))  # the run's own task settings
    algos = sorted(best, key=lambda a: (list(ALGOS).index(a) if a in ALGOS else len(ALGOS), a))
    fig = Figure(figsize=(4.6 * len(algos), 4.2), layout="constrained")
    for ax, algo in zip(fig.subplots(1, len(algos), squeeze=False)[0], algos, strict=True):
        model, run = best[algo]
        plots.plot_successful_skills(model, envs[algo], ax=ax, resolution=args.resolution)
        ax.set_title(f"{algo}, seed {run['summary']['seed']}\n" + ax.get_title(), fontsize=9)
    fig.savefig(figures / f"{args.prefix}_successful_skills.png", dpi=110)
    print(f"wrote {figures / f'{args.prefix}_successful_skills.png'}")
    for algo in algos:
        model, run = best[algo]
        if getattr(model.policy, "log_gating", None) is None:  # one expert (BBRL): no mixture to analyse
            continue
        fig = plots.plot_analysis(model, envs[algo], resolution=60)
        fig.suptitle(f"{algo} on {args.env}, seed {run['summary']['seed']}, {run['summary']['num_timesteps']} episodes")
        path = figures / f"{args.prefix}_{algo}_analysis.png"
        fig.savefig(path, dpi=100)
        print(f"wrote {path}")


if __name__ == "__main__":
    main()

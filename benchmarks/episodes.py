"""Milliseconds per episode of every registered MuJoCo black-box task.

Columns: (a) physics alone: a plain ``mj_step`` loop at zero control for the episode's number of
physics steps; (b) one black-box ``step``; (c) ``execute`` on a batch of 256 episodes with 1 and with
2 threads; then batched(1 thread) / physics and the speed-up of 2 threads over 1; (d) the peak memory
of one ``execute`` of ``--memory-batch`` (5000) episodes with 2 threads, per episode: the rise of the
peak resident set size (``ru_maxrss``, which counts NumPy, torch and MuJoCo allocations alike) over the
resident size before the batch, measured in a fresh subprocess per task.

A second table times the episodes that matter: for every task with a shipped Di-SkilL model
(``trained/diskill/<env>_1/``), one batched ``execute`` at 1 thread on samples of that model on fresh contexts
(an expert drawn from the gating, its parameters drawn from the expert's Gaussian: ``predict(deterministic=False)``)
beside the same batch size on the small random parameters of the first table.

``--profile`` splits ``mj_step`` on those trained samples with MuJoCo's own timers (``data.timer``; a plain Python
loop of ``mj_step`` on the controls ``execute`` would apply, ``--profile-episodes`` episodes): collision detection
(broadphase, narrowphase and midphase), constraints (making, projecting and solving them), integration (``mj_step``
outside ``mj_forward``: the integrator and the state checks) and the rest of ``mj_forward`` (kinematics, inertia,
velocities, actuation, sensors), and lists the geom pairs in contact per physics step.

``--exclusions`` times ``execute`` on the trained samples with each shipped model and with the model without its
contact cuts (the ``<exclude name="nocontact_...">`` entries deleted and the collision pass enabled, as
``tests/test_contact_exclusions.py`` builds it), interleaved, best of ``--repeats``.

``--stops`` times ``execute`` on the trained samples of every task with ``end_checks`` (table tennis) with the
ended episodes stopped and with the whole horizon simulated, interleaved, and checks that both give the same returns
and infos byte for byte. ``--model ENV_ID=PATH`` takes a task's samples from another Di-SkilL model (e.g. a
campaign run's ``model.zip``, for a task without a shipped model).

Run: ``python benchmarks/episodes.py [--batch 256] [--repeats 3] [--memory-batch 5000] [--ids ...] [--no-trained]
[--profile] [--profile-episodes 16] [--exclusions] [--stops] [--model ENV_ID=PATH ...]``
"""

from __future__ import annotations

import argparse
import contextlib
import resource
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import torch
from machine import describe_machine  # benchmarks/machine.py (the script's folder is on sys.path)

import sb3_diskill_envs
from sb3_diskill_envs.contact_cuts import (
    models_without_contact_cuts,
)
from sb3_diskill_envs.execution import STATE_SPEC
from sb3_diskill_envs.mp.mujoco_black_box import MuJoCoBlackBoxEnv, load_asset

TRAINED = Path(__file__).resolve().parents[1] / "trained" / "diskill"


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


#: ``--model ENV_ID=PATH``: Di-SkilL models that replace (or stand in for missing) shipped ones
MODEL_FILES: dict[str, Path] = {}


def trained_model_file(env_id: str) -> Path | None:
    """The Di-SkilL model of a task: ``--model``'s, else the shipped one, ``None`` if there is none."""
    if env_id in MODEL_FILES:
        return MODEL_FILES[env_id]
    name = env_id.replace("/", "-")
    path = TRAINED / f"{name}_1" / f"{name}.zip"
    return path if path.is_file() else None


def trained_samples(env: MuJoCoBlackBoxEnv, env_id: str, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` fresh contexts of ``env`` and parameters sampled for them by the shipped Di-SkilL model: an expert
    drawn from the gating, its parameters drawn from the expert's Gaussian (``predict(deterministic=False)``)."""
    from sb3_diskill import DiSkilL

    model_file = trained_model_file(env_id)
    if model_file is None:
        raise FileNotFoundError(f"no trained Di-SkilL model for {env_id} under {TRAINED}")
    model = DiSkilL.load(model_file, device="cpu")
    contexts = np.asarray(env.sample_contexts(n, np.random.default_rng(seed)), dtype=np.float64)
    torch.manual_seed(seed)
    params, _ = model.predict(contexts, deterministic=False)
    return contexts, np.asarray(params, dtype=np.float64)


def random_params(env: MuJoCoBlackBoxEnv, batch: int, rng: np.random.Generator) -> np.ndarray:
    """Small random parameters, 0.3 N(0, 1) clipped to the parameter box: executed (valid) trajectories, as
    during learning."""
    low, high = env.action_space.low, env.action_space.high
    return np.clip(rng.normal(size=(batch, low.shape[0])) * 0.3, low, high)


def bench(env_id: str, batch: int, repeats: int, trained: bool = True) -> dict[str, float]:
    rng = np.random.default_rng(0)
    env1 = gym.make(env_id, num_threads=1).unwrapped
    env2 = gym.make(env_id, num_threads=2).unwrapped
    contexts = env1.sample_contexts(batch, rng)
    params = random_params(env1, batch, rng)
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
    if trained and trained_model_file(env_id) is not None:
        t_contexts, t_params = trained_samples(env1, env_id, batch)
        env1.execute(t_contexts, t_params)  # warm-up
        row["trained_1t"] = 1e3 * _best_of(lambda: env1.execute(t_contexts, t_params), repeats) / batch
        row["trained_executed"] = float(np.mean(env1.execute(t_contexts, t_params)[1]["executed"]))
    env1.close()
    env2.close()
    return row


# MuJoCo's timers of one mj_step, split into the parts the profile reports
_TIMER = mujoco.mjtTimer


def profile_steps(
    env_id: str, episodes: int, repeats: int = 3, seed: int = 0, uncut: bool = False
) -> tuple[dict[str, float], dict[tuple[str, str], float]]:
    """``mj_step`` split by MuJoCo's timers on trained samples, and the geom pairs in contact.

    A plain Python loop of ``mj_step`` from each episode's initial state with the servo controls ``execute``
    applies (a benchmark, not a hot path), ``repeats`` times; the timers of the fastest pass are reported (the
    machine is shared). A separate pass counts the contacts. Rejected samples are skipped. ``uncut``: the model
    without its contact cuts (:func:`sb3_diskill_envs.contact_cuts.without_contact_cuts`).

    :return: microseconds per physics step of each part (``step``, ``broadphase``, ``narrowphase``, ``collision``,
        ``constraint``, ``integration``, ``other``), and contacts per physics step of each geom pair
    """
    with models_without_contact_cuts() if uncut else contextlib.nullcontext():
        env = gym.make(env_id, num_threads=1).unwrapped
    contexts, params = trained_samples(env, env_id, episodes, seed)
    servo, violation = env._servo_controls(contexts, params)
    valid = violation <= 0.0
    controls = env._hold_for_frame_skip(servo[valid])  # (B, nstep, nu)
    states = env.initial_states(contexts[valid])
    model = env.model
    nstep = max(controls.shape[0] * controls.shape[1], 1)

    def simulate(count_contacts: bool) -> tuple[mujoco.MjData, dict[tuple[str, str], float]]:
        data = mujoco.MjData(model)
        pairs: dict[tuple[str, str], float] = {}
        for state, control in zip(states, controls, strict=True):
            mujoco.mj_setState(model, data, state, STATE_SPEC)
            for ctrl in control:
                data.ctrl[:] = ctrl
                mujoco.mj_step(model, data)
                if count_contacts:
                    for k in range(data.ncon):
                        g1, g2 = sorted((int(data.contact.geom1[k]), int(data.contact.geom2[k])))
                        key = (model.geom(g1).name or f"geom {g1}", model.geom(g2).name or f"geom {g2}")
                        pairs[key] = pairs.get(key, 0.0) + 1.0
        return data, pairs

    passes = [simulate(False)[0] for _ in range(max(repeats, 1))]
    data = min(passes, key=lambda d: d.timer[_TIMER.mjTIMER_STEP].duration)
    pairs = simulate(True)[1]

    def us(timer: str) -> float:
        return 1e6 * float(data.timer[getattr(_TIMER, timer)].duration) / nstep

    parts = {
        "step": us("mjTIMER_STEP"),
        "broadphase": us("mjTIMER_COL_BROAD"),
        "narrowphase": us("mjTIMER_COL_NARROW"),
        "collision": us("mjTIMER_POS_COLLISION"),
        "constraint": us("mjTIMER_POS_MAKE") + us("mjTIMER_POS_PROJECT") + us("mjTIMER_CONSTRAINT"),
        "integration": us("mjTIMER_STEP") - us("mjTIMER_FORWARD"),
        "episodes": float(controls.shape[0]),
        "contacts": sum(pairs.values()) / nstep,
    }
    parts["other"] = us("mjTIMER_FORWARD") - parts["collision"] - parts["constraint"]
    env.close()
    return parts, {key: count / nstep for key, count in pairs.items()}


def describe_cuts(env_id: str) -> str:
    """The contact cuts of a task's shipped model, in words ("-" for none)."""
    model = load_asset(gym.make(env_id).unwrapped.model_file)
    cuts = [f"{model.nexclude} exclusions"] if model.nexclude else []
    if model.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_CONTACT):
        cuts.append("collision pass off")
    return ", ".join(cuts) or "-"


def short(env_id: str) -> str:
    """A task's id without its namespace: the rows of the tables after the first (whose rows are the full ids)."""
    return env_id.split("/")[-1]


def has_cuts(env_id: str) -> bool:
    return describe_cuts(env_id) != "-"


def bench_exclusions(env_id: str, batch: int, repeats: int) -> dict[str, float]:
    """``execute`` ms per episode (1 thread) on trained samples with the shipped model and without its cuts."""
    shipped = gym.make(env_id, num_threads=1).unwrapped
    with models_without_contact_cuts():
        uncut = gym.make(env_id, num_threads=1).unwrapped
    contexts, params = trained_samples(shipped, env_id, batch)
    ret_shipped, ret_uncut = shipped.execute(contexts, params)[0], uncut.execute(contexts, params)[0]  # warm-up
    best = {"shipped": np.inf, "uncut": np.inf}
    for _ in range(repeats):  # interleaved, so that a change of the machine's load hits both alike
        for name, env in (("uncut", uncut), ("shipped", shipped)):
            t0 = time.perf_counter()
            env.execute(contexts, params)
            best[name] = min(best[name], time.perf_counter() - t0)
    shipped.close()
    uncut.close()
    return {
        "uncut": 1e3 * best["uncut"] / batch,
        "shipped": 1e3 * best["shipped"] / batch,
        "identical": float(ret_shipped.tobytes() == ret_uncut.tobytes()),
    }


def bench_stops(env_id: str, batch: int, repeats: int) -> dict[str, float]:
    """``execute`` ms per episode (1 thread) on trained samples with the task's end checks (the ended episodes
    stopped) and with the whole horizon simulated, and the share of physics steps the stops leave."""
    env = gym.make(env_id, num_threads=1).unwrapped
    contexts, params = trained_samples(env, env_id, batch)
    results, simulated = {}, {}
    for stop in (False, True):  # warm-up, and the results and simulated steps of each
        env.stop_at_end = stop
        before = env._rollout.steps_simulated
        results[stop] = env.execute(contexts, params)
        simulated[stop] = env._rollout.steps_simulated - before
    best = {False: np.inf, True: np.inf}
    for _ in range(repeats):  # interleaved, so that a change of the machine's load hits both alike
        for stop in (False, True):
            env.stop_at_end = stop
            t0 = time.perf_counter()
            env.execute(contexts, params)
            best[stop] = min(best[stop], time.perf_counter() - t0)
    (ret_full, infos_full), (ret_stop, infos_stop) = results[False], results[True]
    identical = ret_full.tobytes() == ret_stop.tobytes() and all(
        np.asarray(infos_full[k]).tobytes() == np.asarray(infos_stop[k]).tobytes() for k in infos_full
    )
    env.close()
    return {
        "full": 1e3 * best[False] / batch,
        "stops": 1e3 * best[True] / batch,
        "simulated": simulated[True] / simulated[False],
        "executed": float(np.mean(infos_full["executed"])),
        "identical": float(identical),
    }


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
    parser.add_argument("--no-trained", action="store_true", help="skip the table of the trained models' samples")
    parser.add_argument("--profile", action="store_true", help="mj_step timers and contacts on trained samples")
    parser.add_argument("--profile-episodes", type=int, default=16)
    parser.add_argument("--exclusions", action="store_true", help="execute with and without the contact cuts")
    parser.add_argument(
        "--stops", action="store_true", help="execute with the tasks' end checks and over the whole horizon"
    )
    parser.add_argument(
        "--model",
        action="append",
        default=[],
        metavar="ENV_ID=PATH",
        help="a Di-SkilL model for a task's trained samples instead of trained/diskill/'s (repeatable)",
    )
    parser.add_argument("--probe-memory", default=None, help=argparse.SUPPRESS)  # the subprocess of peak_memory_mb
    args = parser.parse_args()
    for entry in args.model:
        env_id, sep, path = entry.partition("=")
        if not sep or not Path(path).is_file():
            parser.error(f"--model expects ENV_ID=PATH to a model file, got {entry!r}")
        MODEL_FILES[env_id] = Path(path)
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
    rows = {}
    for env_id in ids:
        r = rows[env_id] = bench(env_id, args.batch, args.repeats, trained=not args.no_trained)
        memory = f"{peak_memory_mb(env_id, args.memory_batch):.3f}" if args.memory_batch > 0 else "-"
        print(
            f"| {env_id} | {r['physics']:.2f} | {r['step']:.2f} | {r['batch_1t']:.2f} | {r['batch_2t']:.2f} "
            f"| {r['batch_1t'] / r['physics']:.2f} | {r['batch_1t'] / r['batch_2t']:.2f} | {r['executed']:.0%} "
            f"| {memory} |"
        )
    trained = [env_id for env_id in ids if "trained_1t" in rows[env_id]]
    if trained:
        print(
            f"\nSamples of the shipped Di-SkilL models (trained/diskill/; expert from the gating, parameters from its "
            f"Gaussian, fresh contexts); batch {args.batch}, 1 thread, best of {args.repeats}; ms per episode"
        )
        print("| task | random parameters (0.3 N(0,1)) | trained samples | trained / random | executed (trained) |")
        print("|---|---|---|---|---|")
        for env_id in trained:
            r = rows[env_id]
            print(
                f"| {short(env_id)} | {r['batch_1t']:.2f} | {r['trained_1t']:.2f} "
                f"| {r['trained_1t'] / r['batch_1t']:.2f} | {r['trained_executed']:.0%} |"
            )
    with_model = [env_id for env_id in ids if trained_model_file(env_id) is not None]
    if args.profile and with_model:
        print(
            f"\nmj_step on {args.profile_episodes} trained samples per task (MuJoCo's timers, a Python mj_step loop, "
            f"fastest of {args.repeats} passes; us per physics step and share of the step)"
        )
        print(
            "| task | us/step | collision (broad + narrow) | constraints (make, project, solve) | integration | other "
            "| contacts/step |"
        )
        print("|---|---|---|---|---|---|---|")
        contacts = {}
        for env_id in with_model:
            for uncut in (False, True) if has_cuts(env_id) else (False,):
                parts, pairs = profile_steps(env_id, args.profile_episodes, args.repeats, uncut=uncut)
                if not uncut:
                    contacts[env_id] = pairs
                step = parts["step"]

                def share(name: str, parts=parts, step=step) -> str:
                    return f"{parts[name]:.2f} ({parts[name] / step:.0%})"

                print(
                    f"| {short(env_id)}{' without cuts' if uncut else ''} | {step:.2f} | {share('collision')}: "
                    f"{parts['broadphase']:.2f} + {parts['narrowphase']:.2f} | {share('constraint')} "
                    f"| {share('integration')} | {share('other')} | {parts['contacts']:.2f} |"
                )
        print("\nGeom pairs in contact (contacts per physics step, the 8 most frequent)")
        for env_id, pairs in contacts.items():
            top = sorted(pairs.items(), key=lambda item: -item[1])[:8]
            listed = ", ".join(f"{a}-{b} {n:.3f}" for (a, b), n in top) or "none"
            print(f"- {env_id}: {listed}")
    with_stops = [env_id for env_id in with_model if gym.make(env_id).unwrapped.end_checks]
    if args.stops and with_stops:
        print(
            f"\nEnd checks: execute on {args.batch} trained samples, 1 thread, best of {args.repeats} (interleaved); "
            "ms per episode"
        )
        print(
            "| task | model | executed | whole horizon | with the stops | stops / whole | physics steps left "
            "| identical |"
        )
        print("|---|---|---|---|---|---|---|---|")
        for env_id in with_stops:
            r = bench_stops(env_id, args.batch, args.repeats)
            print(
                f"| {short(env_id)} | {trained_model_file(env_id)} | {r['executed']:.0%} | {r['full']:.2f} "
                f"| {r['stops']:.2f} | {r['stops'] / r['full']:.2f} | {r['simulated']:.0%} "
                f"| {'yes' if r['identical'] else 'NO'} |"
            )
    if args.exclusions and with_model:
        print(
            f"\nContact cuts: execute on {args.batch} trained samples, 1 thread, best of {args.repeats} (interleaved); "
            "ms per episode"
        )
        print("| task | cuts | without cuts | with cuts (shipped) | shipped / without | returns identical |")
        print("|---|---|---|---|---|---|")
        for env_id in with_model:
            r = bench_exclusions(env_id, args.batch, args.repeats)
            cuts = describe_cuts(env_id)
            print(
                f"| {short(env_id)} | {cuts} | {r['uncut']:.2f} | {r['shipped']:.2f} | {r['shipped'] / r['uncut']:.2f} "
                f"| {'yes' if r['identical'] else 'NO'} |"
            )


if __name__ == "__main__":
    main()

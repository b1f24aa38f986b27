"""Resumable runs (``evaluate --resume``): a paused and resumed run gives the evaluations of an uninterrupted one."""

from __future__ import annotations

import csv
import json
import time
import zipfile
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from sb3_diskill import evaluate as cli
from sb3_diskill.evaluate.checkpoints import CHECKPOINT_NAME, read_checkpoint, trim_progress_csv
from sb3_diskill.evaluate.runs import run_one
from tests.sizes import TINY, TINY_BBRL

BANDIT = "diskill/MultimodalBandit-v0"
REACHER = "diskill/Reacher5L-v0"


def _campaign(
    tmp_path: Path,
    budget: int,
    eval_freq: int,
    seeds: int = 1,
    workers: int = 0,
    env: str = BANDIT,
    hyperparams: dict | None = None,
) -> tuple[list[str], Path]:
    """evaluate's arguments for a small Di-SkilL campaign under ``tmp_path`` and its results folder."""
    hp = tmp_path / "hp"
    hp.mkdir()
    (hp / "diskill.yml").write_text(json.dumps({env: hyperparams or TINY}))  # JSON is YAML
    out = tmp_path / "out"
    argv = ["--algos", "diskill", "--envs", env, "--seeds", str(seeds), "--budget", str(budget)]
    argv += ["--eval-freq", str(eval_freq), "--n-eval-contexts", "10", "--out", str(out), "--hyperparams-dir", str(hp)]
    argv += ["--workers", str(workers), "--no-tensorboard", "--analysis-freq", "0", "--reps", "200"]
    return argv, out


def _spec(run_dir: Path, algo: str, env_id: str, budget: int, eval_freq: int, hyperparams: dict, **extra) -> dict:
    policy = {"diskill": "MPPolicy", "bbrl": "MPPolicy", "lindiskill": "LinearMPPolicy", "svsl": "MlpPolicy"}[algo]
    spec = cli.RunSpec(algo, env_id, 3, budget, eval_freq, 16, str(run_dir), policy, dict(hyperparams), **extra)
    spec.analysis_freq = 0
    return asdict(spec)


def _evaluations(run_dir: Path) -> dict[str, np.ndarray]:
    with np.load(run_dir / "evaluations.npz") as data:
        return {key: data[key] for key in data.files}


def _progress_steps(run_dir: Path) -> list[int]:
    with open(run_dir / "tb" / "progress.csv") as f:
        # the row without a count (the HPARAMS record of the first start) is left out
        return [int(float(row["time/total_timesteps"])) for row in csv.DictReader(f) if row["time/total_timesteps"]]


def _progress_column(run_dir: Path, column: str) -> list[str]:
    with open(run_dir / "tb" / "progress.csv") as f:
        return [row[column] for row in csv.DictReader(f) if row.get(column)]


def _paused_then_resumed(tmp_path: Path, algo: str, env_id: str, budget: int, freq: int, hp: dict, pause_at: int):
    straight = run_one(_spec(tmp_path / "straight", algo, env_id, budget, freq, hp))
    assert straight["status"] == "ok", straight
    paused_dir = tmp_path / "paused"
    first = run_one(_spec(paused_dir, algo, env_id, budget, freq, hp, pause_at=pause_at))
    assert first["status"] == "paused" and first["num_timesteps"] >= pause_at, first
    assert (paused_dir / CHECKPOINT_NAME).is_file() and not (paused_dir / "summary.json").exists()
    second = run_one(_spec(paused_dir, algo, env_id, budget, freq, hp, resume=True))
    assert second["status"] == "ok" and second["resumed_at"] == first["num_timesteps"], second
    assert not (paused_dir / CHECKPOINT_NAME).exists()  # finished: only the final model and evaluations stay
    return tmp_path / "straight", paused_dir


@pytest.mark.parametrize(
    ("algo", "hp", "budget", "freq", "pause_at"),
    [
        ("diskill", TINY, 24 * 6, 24 * 2, 24 * 3),  # paused between two evaluations
        ("diskill", TINY, 24 * 6, 24 * 2, 24 * 2),  # paused right after one
        ("bbrl", TINY_BBRL, 20 * 6, 20 * 2, 20 * 3),
        ("diskill", {**TINY, "learning_rate": "lin_0.001"}, 24 * 6, 24 * 2, 24 * 3),  # a schedule of the progress
    ],
)
def test_resumed_bandit_run_equals_uninterrupted(tmp_path, algo, hp, budget, freq, pause_at):
    straight, resumed = _paused_then_resumed(tmp_path, algo, BANDIT, budget, freq, hp, pause_at)
    a, b = _evaluations(straight), _evaluations(resumed)
    assert set(a) == set(b)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert len(a["timesteps"]) == budget // freq + 1
    # progress.csv: one row per iteration, each once, as in the uninterrupted run, with the same counters
    assert _progress_steps(resumed) == _progress_steps(straight)
    for column in ("train/n_updates", "train/learning_rate"):
        assert _progress_column(resumed, column) == _progress_column(straight, column), column
    # the final models are the same too
    from sb3_diskill.evaluate.specs import load_algo_class

    cls = load_algo_class(algo)
    m1, m2 = cls.load(straight / "model.zip"), cls.load(resumed / "model.zip")
    for (name, p1), p2 in zip(m1.policy.state_dict().items(), m2.policy.state_dict().values(), strict=True):
        assert np.array_equal(p1.numpy(), p2.numpy()), name


def test_resumed_reacher_run_equals_uninterrupted(tmp_path):
    hp = {**TINY, "num_experts": 2, "samples_per_expert": 6, "context_batch_size": 32}  # 12 episodes per iteration
    straight, resumed = _paused_then_resumed(tmp_path, "diskill", REACHER, 12 * 4, 12 * 2, hp, 12)
    a, b = _evaluations(straight), _evaluations(resumed)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert not np.all(a["results"][0] == a["results"][-1])  # it learned something, so equality is not trivial


def test_checkpoint_holds_model_and_states_and_is_written_atomically(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    summary = run_one(_spec(run_dir, "diskill", BANDIT, 24 * 4, 24 * 2, TINY, pause_at=24))
    assert summary["status"] == "paused"
    model_bytes, state = read_checkpoint(run_dir / CHECKPOINT_NAME)
    assert state["num_timesteps"] == 24 and state["eval_callback"]["evaluations_timesteps"] == [0]
    assert {"torch", "numpy", "python", "envs", "model_rng"} <= set(state["random"])
    with zipfile.ZipFile(run_dir / CHECKPOINT_NAME) as zf:
        assert sorted(zf.namelist()) == ["model.zip", "state.json"]
    # a write that dies half-way leaves the previous checkpoint as it was
    import sb3_diskill.saving.atomic as safe_io

    before = (run_dir / CHECKPOINT_NAME).read_bytes()

    def broken_replace(src, dst):
        raise OSError("disk gone")

    monkeypatch.setattr(safe_io.os, "replace", broken_replace)
    summary = run_one(_spec(run_dir, "diskill", BANDIT, 24 * 4, 24 * 2, TINY, resume=True, pause_at=48))
    assert summary["status"] == "error" and "disk gone" in summary["error"]
    assert (run_dir / CHECKPOINT_NAME).read_bytes() == before
    assert not [p for p in run_dir.iterdir() if p.name.startswith(".") or p.suffix == ".tmp"]


def test_read_checkpoint_names_the_layout_of_a_file_that_is_not_one(tmp_path):
    path = tmp_path / CHECKPOINT_NAME
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("model.zip", b"")  # no state.json
    with pytest.raises(ValueError, match=r"not a run checkpoint \(model.zip \+ state.json\)"):
        read_checkpoint(path)
    path.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a run checkpoint"):
        read_checkpoint(path)


def test_checkpoints_at_least_every_interval(tmp_path, monkeypatch):
    import sb3_diskill.evaluate.checkpoints as checkpoints

    clock = iter(float(t) for t in range(0, 10_000, 7))  # every call: 7 s later
    monkeypatch.setattr(checkpoints, "_clock", lambda: next(clock))
    saves: list[int] = []
    original = checkpoints.RunCheckpoint.save

    def counting_save(self):
        saves.append(self.model.num_timesteps)
        original(self)

    monkeypatch.setattr(checkpoints.RunCheckpoint, "save", counting_save)
    spec = _spec(tmp_path / "run", "diskill", BANDIT, 24 * 4, 10_000, TINY, checkpoint_interval=10.0)
    assert run_one(spec)["status"] == "ok"
    # no evaluation in between (eval_freq > budget): saved once 10 s had passed: the clock reads 7 s later at each
    # iteration end (7, 14: save at 48 episodes, reset at 21; 28, 35: save at 96)
    assert saves == [48, 96]


def test_cli_resume_skips_finished_refuses_without_flag_and_checks_settings(tmp_path):
    base, out = _campaign(tmp_path, 96, 48, seeds=2)
    # seed 0 finishes; seed 1 is left with a checkpoint as a stopped machine would leave it
    assert cli.main([*base, "--seeds", "1"]) == 0
    seed1 = cli.run_dir_of(out, "diskill", BANDIT, 1)
    spec = json.loads((cli.run_dir_of(out, "diskill", BANDIT, 0) / "config.json").read_text())
    spec.update(seed=1, run_dir=str(seed1), pause_at=48)
    assert run_one(spec)["status"] == "paused"
    assert cli.main(base) == 2  # unfinished run, neither --resume nor --overwrite: refused, nothing run
    assert (seed1 / CHECKPOINT_NAME).is_file()
    assert cli.main([*base, "--budget", "120", "--resume"]) == 2  # other settings than the checkpoint's
    assert "budget: 96 -> 120" in (out / "evaluate.log").read_text()
    assert cli.main([*base, "--resume"]) == 0
    log = (out / "evaluate.log").read_text()
    assert "seed 0: done before (summary.json), skipped" in log and "resuming from" in log
    assert (seed1 / "summary.json").is_file() and not (seed1 / CHECKPOINT_NAME).exists()
    assert _evaluations(seed1)["timesteps"].tolist() == [0, 48, 96]


def test_time_limit_pauses_runs_and_leaves_queued_ones(tmp_path):
    argv, out = _campaign(tmp_path, 2400, 240)
    argv += ["--time-limit", "1e-6"]
    assert cli.main(argv) == 0  # past the limit before it started: left as it was, nothing to aggregate yet
    log = (out / "evaluate.log").read_text()
    assert "0 runs done, 1 paused" in log and "paused before it started" in log
    # a limit reached during the run (2400 episodes = 100 iterations: well over 0.5 s): checkpoint, then pause
    spec = _spec(tmp_path / "run", "diskill", BANDIT, 2400, 240, TINY)
    spec["deadline"] = time.time() + 0.5
    summary = run_one(spec)
    assert summary["status"] == "paused" and summary["reason"] == "time limit", summary
    assert 0 < summary["num_timesteps"] < 2400
    assert read_checkpoint(tmp_path / "run" / CHECKPOINT_NAME)[1]["num_timesteps"] == summary["num_timesteps"]


def test_resume_after_a_kill_shows_each_iteration_once(tmp_path):
    """A kill after the last checkpoint: the iterations it ran are run again on resume. TensorBoard must show them
    once (the writer purges the steps after the checkpoint), and progress.csv gets no blank (HPARAMS, image) row."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir = tmp_path / "run"
    assert run_one(_spec(run_dir, "diskill", BANDIT, 24 * 6, 24 * 2, TINY, pause_at=24))["status"] == "paused"
    early = (run_dir / CHECKPOINT_NAME).read_bytes()
    assert run_one(_spec(run_dir, "diskill", BANDIT, 24 * 6, 24 * 2, TINY, resume=True, pause_at=72))["status"] == (
        "paused"
    )
    (run_dir / CHECKPOINT_NAME).write_bytes(early)  # as if killed at 72 with the checkpoint of 24 the last one
    assert run_one(_spec(run_dir, "diskill", BANDIT, 24 * 6, 24 * 2, TINY, resume=True))["status"] == "ok"
    with open(run_dir / "tb" / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert all(row["time/total_timesteps"] for row in rows)  # hparams and images go to TensorBoard only: no blank row
    straight = tmp_path / "straight"
    assert run_one(_spec(straight, "diskill", BANDIT, 24 * 6, 24 * 2, TINY))["status"] == "ok"
    assert _progress_steps(run_dir) == _progress_steps(straight)
    accumulator = EventAccumulator(str(run_dir / "tb"))  # reads the folder's event files in order, as TensorBoard
    accumulator.Reload()
    steps = [event.step for event in accumulator.Scalars("rollout/ep_rew_mean")]
    assert steps == [24 * k for k in range(1, 7)]  # without the purge: 24, 48, 72, 48, 72, 96, ...


def test_trim_progress_csv(tmp_path):
    path = tmp_path / "progress.csv"
    path.write_text("a,time/total_timesteps\n1,24\n2,48\n3,72\n")
    assert trim_progress_csv(path, 48) == "a,time/total_timesteps\n1,24\n2,48\n"
    assert trim_progress_csv(tmp_path / "missing.csv", 48) == ""


def test_sigterm_checkpoints_and_pauses_a_local_process_campaign(tmp_path):
    """SIGTERM to ``evaluate`` (local processes): the running run checkpoints at its iteration end and pauses, the
    queued one is not started; ``--resume`` then finishes both."""
    import signal
    import subprocess
    import sys

    argv, out = _campaign(tmp_path, 1200, 240, seeds=2, workers=1)
    process = subprocess.Popen([sys.executable, "-m", "sb3_diskill.evaluate", *argv], cwd=Path(__file__).parents[1])
    first = cli.run_dir_of(out, "diskill", BANDIT, 0)
    try:
        deadline = time.time() + 120
        while not (first / CHECKPOINT_NAME).is_file():  # the first checkpoint (after the evaluation at 0... at 240)
            assert time.time() < deadline and process.poll() is None, "no checkpoint within 120 s"
            time.sleep(0.05)
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=120) == 0
    finally:  # a failed wait must not leave the campaign running beside the rest of the suite
        if process.poll() is None:
            process.kill()
            process.wait()
    log = (out / "evaluate.log").read_text()
    assert "0 runs done, 2 paused" in log, log
    assert not (first / "summary.json").exists() and (first / CHECKPOINT_NAME).is_file()
    assert not (cli.run_dir_of(out, "diskill", BANDIT, 1) / "config.json").exists()  # never started
    assert cli.main([*argv, "--workers", "0", "--resume"]) == 0
    assert _evaluations(first)["timesteps"].tolist() == [0, 240, 480, 720, 960, 1200]
    # started in a worker process, resumed in this one: the same evaluations as a run that was never stopped
    straight = tmp_path / "straight"
    assert cli.main([*argv, "--workers", "0", "--seeds", "1", "--out", str(straight)]) == 0
    a, b = _evaluations(cli.run_dir_of(straight, "diskill", BANDIT, 0)), _evaluations(first)
    assert set(a) == set(b)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_export_trained_best_seed_loads_and_enjoys(tmp_path):
    """--export-trained: the best finished seed per (algorithm, task) in rl-zoo3's layout, loadable, with a card."""
    import os
    import subprocess
    import sys

    from sb3_diskill import DiSkilL

    tiny = {**TINY, "num_experts": 2, "samples_per_expert": 6, "context_batch_size": 32}
    argv, out = _campaign(tmp_path, 24, 12, seeds=2, env=REACHER, hyperparams=tiny)
    trained = tmp_path / "trained"
    argv += ["--export-trained", str(trained)]
    assert cli.main(argv) == 0
    folder = trained / "diskill" / "diskill-Reacher5L-v0_1"
    card = json.loads((folder / "card.json").read_text())
    finals = {
        seed: _evaluations(cli.run_dir_of(out, "diskill", REACHER, seed))["results"][-1].mean() for seed in (0, 1)
    }
    assert card["seed"] == max(finals, key=finals.get) and card["seeds_compared"] == [0, 1]
    assert card["final_mean_return"] == pytest.approx(finals[card["seed"]])
    assert card["commits"] and all(isinstance(c, str) for c in card["commits"])
    assert (folder / "episode.gif").stat().st_size > 1000 and card["gif"]["frames"] > 1  # conftest: MUJOCO_GL=egl
    model = DiSkilL.load(folder / "diskill-Reacher5L-v0.zip", safe=True)
    assert model.num_timesteps == 24
    # rl-zoo3's enjoy finds and runs it
    env = {**os.environ, "MUJOCO_GL": "egl"}
    enjoy = [sys.executable, "-m", "sb3_diskill.enjoy", "--algo", "diskill", "--env", REACHER, "-f", str(trained)]
    enjoy += ["--exp-id", "1", "--no-render", "-n", "3"]
    done = subprocess.run(enjoy, capture_output=True, text=True, timeout=300, env=env, cwd=Path(__file__).parents[1])
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]


def _finished_run(out: Path, algo: str, env_id: str, seed: int, final_return: float) -> None:
    """A finished run's folder as ``evaluate`` leaves it (summary, model, evaluations, config), made by hand."""
    run_dir = cli.run_dir_of(out, algo, env_id, seed)
    run_dir.mkdir(parents=True)
    summary = {"status": "ok", "algo": algo, "env_id": env_id, "seed": seed, "budget": 10, "num_timesteps": 10}
    (run_dir / "summary.json").write_text(json.dumps(summary))
    (run_dir / "config.json").write_text(json.dumps({"hyperparams": {}, "env_kwargs": {}}))
    (run_dir / "model.zip").write_bytes(f"{algo} {seed}".encode())
    np.savez(run_dir / "evaluations.npz", timesteps=[10], results=[[final_return - 1.0, final_return + 1.0]])


def test_export_trained_only_the_algos_and_envs_asked_for(tmp_path):
    """--aggregate-only --algos A --export-trained: only A's models (a campaign's finished algorithm goes out first)."""
    from sb3_diskill.evaluate.export import export_trained

    out, bandit = tmp_path / "out", "diskill/MultimodalBandit-v0"
    for algo, env_id, seed, final in [("diskill", REACHER, 0, -2.0), ("diskill", REACHER, 1, -1.0),
                                      ("bbrl", REACHER, 0, -0.5), ("diskill", bandit, 0, 3.0)]:  # fmt: skip
        _finished_run(out, algo, env_id, seed, final)
    lines: list[str] = []
    (card,) = export_trained(out, tmp_path / "trained", gif=False, log=lines.append, algos=["diskill"], envs=[REACHER])
    assert (card["algo"], card["env_id"], card["seed"], card["seeds_compared"]) == ("diskill", REACHER, 1, [0, 1])
    assert card["final_mean_return"] == pytest.approx(-1.0)
    assert sorted(p.name for p in (tmp_path / "trained").rglob("*.zip")) == ["diskill-Reacher5L-v0.zip"]
    assert (
        tmp_path / "trained" / "diskill" / "diskill-Reacher5L-v0_1" / "diskill-Reacher5L-v0.zip"
    ).read_bytes() == b"diskill 1"
    assert [c["algo"] for c in export_trained(out, tmp_path / "all", gif=False, log=lines.append)] == [
        "bbrl",
        "diskill",
        "diskill",
    ]
    assert export_trained(out, tmp_path / "none", gif=False, log=lines.append, algos=["lindiskill"]) == []
    assert "no finished run of --algos ['lindiskill']" in lines[-1]


@pytest.mark.parametrize("n_skills", [3, pytest.param(5, marks=pytest.mark.slow)])  # rendering: ~20 s each
def test_skills_gif_tiles_fill_its_width(tmp_path, n_skills):
    """skills.gif: one square tile per skill, side by side within SKILLS_GIF_WIDTH, at every other frame."""
    import gymnasium as gym
    from PIL import Image

    from sb3_diskill.evaluate.export import SKILLS_GIF_WIDTH, save_skills_gif

    env = gym.make(REACHER).unwrapped
    rng = np.random.default_rng(0)
    contexts = env.sample_contexts(n_skills, rng)  # (S, 2)
    params = rng.normal(0.0, 1.0, (n_skills, env.action_space.shape[-1]))  # moving arms (Pillow merges equal frames)
    frames = save_skills_gif(tmp_path / "skills.gif", REACHER, {}, contexts, params)
    side = min(480, (SKILLS_GIF_WIDTH - 4 * (n_skills - 1)) // n_skills)
    with Image.open(tmp_path / "skills.gif") as gif:
        assert gif.size == (n_skills * side + 4 * (n_skills - 1), side) and gif.size[0] <= SKILLS_GIF_WIDTH
        assert gif.n_frames == frames
    episode_frames = env.horizon * env.frame_skip // env.render_every + 1
    assert frames == pytest.approx(episode_frames / 2, abs=1)


def test_diverse_episodes_pick_the_context_with_most_modes():
    import gymnasium as gym

    from sb3_diskill import DiSkilL
    from sb3_diskill.analysis.diversity import evaluate_diversity
    from sb3_diskill.evaluate.export import diverse_episodes

    env = gym.make(BANDIT, success_radius=1.2)
    model = DiSkilL("MPPolicy", env, seed=0, **TINY)
    picked = diverse_episodes(model, env, n_candidates=32, seed=1)
    assert picked is not None
    contexts, params, description = picked
    candidates = env.unwrapped.sample_contexts(32, np.random.default_rng(1))
    result = evaluate_diversity(model, env, candidates)
    assert len(description["experts"]) == len(params) == len(contexts) >= 2
    assert np.all(contexts == contexts[0])
    index = int(np.flatnonzero(np.all(np.isclose(candidates, contexts[0]), axis=1))[0])
    assert result.n_modes[index] == np.nanmax(result.n_modes)  # the most distinct modes of all candidates
    assert all(result.successful[index, o] for o in description["experts"])
    first = description["modes"][: int(result.n_modes[index])]
    assert len(set(first)) == len(first)  # one skill per mode first
    tiny_radius = gym.make(BANDIT, success_radius=1e-9)
    assert diverse_episodes(model, tiny_radius, n_candidates=8) is None  # nothing succeeds: no GIF


def test_aggregate_finished_only_leaves_unfinished_runs_out(tmp_path):
    argv, out = _campaign(tmp_path, 96, 48)
    assert cli.main(argv) == 0
    spec = json.loads((cli.run_dir_of(out, "diskill", BANDIT, 0) / "config.json").read_text())
    spec.update(seed=1, run_dir=str(cli.run_dir_of(out, "diskill", BANDIT, 1)), pause_at=24)
    assert run_one(spec)["status"] == "paused"
    assert cli.main([*argv, "--aggregate-only"]) == 0
    assert "seeds have [3, 1] checkpoints" in (out / "evaluate.log").read_text()  # the unfinished one cuts the curve
    assert cli.main([*argv, "--aggregate-only", "--finished-only"]) == 0
    final = [row for row in csv.DictReader(open(out / "results.csv")) if row["algo"] == "diskill"][-1]
    assert final["seeds"] == "1" and final["episodes"] == "96"


def test_stop_requested_before_the_handler_pauses_at_the_first_iteration_end(tmp_path, monkeypatch):
    """A campaign's SIGTERM that came while the run was being set up (before its own handler) still pauses it."""
    from sb3_diskill.evaluate import runs

    class LateStop:  # not set when the run starts, set from then on
        calls = 0

        def is_set(self) -> bool:
            LateStop.calls += 1
            return LateStop.calls > 1

    monkeypatch.setattr(runs, "_stop_event", LateStop())
    summary = run_one(_spec(tmp_path / "run", "diskill", BANDIT, 24 * 10, 24 * 5, TINY))
    assert summary["status"] == "paused" and summary["reason"] == "SIGTERM" and summary["num_timesteps"] == 24
    assert read_checkpoint(tmp_path / "run" / CHECKPOINT_NAME)[1]["num_timesteps"] == 24


def test_aggregate_diversity_per_checkpoint_where_every_seed_has_a_value(tmp_path):
    """A checkpoint without diversity (NaN, e.g. from before the metric existed) leaves the others' CIs alone."""
    out = tmp_path / "out"
    for seed in (0, 1, 2):
        run_dir = cli.run_dir_of(out, "diskill", BANDIT, seed)
        run_dir.mkdir(parents=True)
        (run_dir / "config.json").write_text(json.dumps({"algo": "diskill", "env_id": BANDIT, "seed": seed}))
        successful = np.array([[0, 1], [1, 2], [2, 3]]) + seed  # (checkpoints, contexts)
        modes = np.ones((3, 2))
        if seed == 0:
            modes[0] = np.nan  # seed 0's first checkpoint has no modes
        np.savez(
            run_dir / "evaluations.npz",
            timesteps=np.array([0, 10, 20]),
            results=np.zeros((3, 2)),
            successes=np.zeros((3, 2), dtype=bool),
            ep_lengths=np.zeros((3, 2), dtype=np.int64),
            diversity_active=np.full((3, 2), 3),
            diversity_successful=successful,
            diversity_modes=modes,
        )
    rows = cli.aggregate(out, reps=200, log=lambda message: None)
    by_checkpoint = {row["checkpoint"]: row for row in rows}
    assert np.isnan(by_checkpoint[0]["solution_modes_iqm"]) and by_checkpoint[2]["solution_modes_iqm"] == 1.0
    assert by_checkpoint[2]["successful_skills_iqm"] == pytest.approx(3.5)  # the middle seed's mean of 2+1, 3+1


def test_a_run_folder_from_before_a_new_setting_stays_resumable(tmp_path):
    from sb3_diskill.evaluate.runs import resume_mismatch

    spec = _spec(tmp_path, "diskill", BANDIT, 48, 24, TINY)
    saved = {key: value for key, value in spec.items() if key != "vec_env"}  # config.json of an older version
    (tmp_path / "config.json").write_text(json.dumps(saved))
    assert resume_mismatch(spec, tmp_path) == []  # the missing key is the field's default
    assert resume_mismatch({**spec, "vec_env": {"n_envs": 2}}, tmp_path) == ["vec_env: {} -> {'n_envs': 2}"]

"""Evaluation protocol callback, IQM/bootstrap aggregation and ``python -m sb3_diskill.evaluate`` (tiny budgets)."""

from __future__ import annotations

import csv
import importlib.util
import json
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import yaml
from scipy.stats import trim_mean
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.logger import configure

from sb3_diskill import BBRL, DiSkilL
from sb3_diskill import evaluate as cli
from sb3_diskill.analysis.evaluation import BlackBoxEvalCallback, evaluate_black_box
from sb3_diskill.evaluate.aggregation import iqm, iqm_interval_estimates, rliable_available
from tests.sizes import TINY, TINY_BBRL

BANDIT = "diskill/MultimodalBandit-v0"


def _progress(path: Path) -> list[dict[str, str]]:
    with open(path / "progress.csv") as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------------------------- protocol
def test_callback_records_checkpoints_at_iteration_boundaries(tmp_path):
    model = DiSkilL("MPPolicy", BANDIT, seed=0, **TINY)  # 24 episodes per iteration
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    callback = BlackBoxEvalCallback(gym.make(BANDIT), n_eval_contexts=30, eval_freq=48, log_path=tmp_path, verbose=0)
    model.learn(120, callback=callback)
    data = np.load(tmp_path / "evaluations.npz")
    np.testing.assert_array_equal(data["timesteps"], [0, 48, 96, 120])  # start, every 48 episodes, end
    with zipfile.ZipFile(tmp_path / "evaluations.npz") as archive:  # compressed: campaigns commit these files
        assert {info.compress_type for info in archive.infolist()} == {zipfile.ZIP_DEFLATED}
    assert data["results"].shape == data["successes"].shape == data["ep_lengths"].shape == (4, 30)
    assert data["successes"].dtype == bool
    rows = [row for row in _progress(tmp_path / "log") if row.get("eval/mean_reward")]
    assert len(rows) == 4
    np.testing.assert_allclose([float(r["eval/mean_reward"]) for r in rows], data["results"].mean(axis=1))
    np.testing.assert_allclose([float(r["eval/success_rate"]) for r in rows], data["successes"].mean(axis=1))


def test_callback_eval_freq_not_a_multiple_of_the_iteration(tmp_path):
    model = BBRL("MPPolicy", BANDIT, seed=0, **TINY_BBRL)  # iterations end at 20, 40, ..., 100
    callback = BlackBoxEvalCallback(BANDIT, n_eval_contexts=10, eval_freq=30, log_path=tmp_path, verbose=0)
    model.learn(100, callback=callback)
    # evaluated after the iterations that pass 30, 60, 90 (and at the start); the end was just evaluated
    np.testing.assert_array_equal(np.load(tmp_path / "evaluations.npz")["timesteps"], [0, 40, 60, 100])


def test_protocol_samples_the_expert_and_executes_its_mean():
    model = DiSkilL("MPPolicy", BANDIT, seed=0, **TINY)
    model.learn(48)
    env = gym.make(BANDIT)
    torch_state = th.get_rng_state()
    result = evaluate_black_box(model, env, n_contexts=400, rng=1)
    assert th.equal(th.get_rng_state(), torch_state)  # evaluation leaves the training's torch RNG alone
    again = evaluate_black_box(model, env, n_contexts=400, rng=1)
    np.testing.assert_array_equal(result.experts, again.experts)
    np.testing.assert_array_equal(result.returns, again.returns)
    policy = model.policy
    contexts = policy._as_contexts(result.contexts)
    with th.no_grad():
        argmax = policy.log_gating(contexts).argmax(dim=0).numpy()
        means = policy.expert_params(contexts, th.as_tensor(result.experts), sample=False).numpy()
    assert 0 < np.mean(result.experts != argmax) < 1  # sampled from the gating, not its argmax
    returns, infos = env.unwrapped.execute(result.contexts, means)  # the chosen experts' means
    np.testing.assert_allclose(result.returns, returns)
    np.testing.assert_array_equal(result.successes, infos["success"])
    assert result.mean_reward == pytest.approx(returns.mean()) and result.success_rate == infos["success"].mean()
    deterministic = evaluate_black_box(model, env, n_contexts=400, rng=1, deterministic=True)
    np.testing.assert_array_equal(deterministic.experts, argmax)  # what predict(deterministic=True) picks
    single = evaluate_black_box(BBRL("MPPolicy", BANDIT, seed=0, **TINY_BBRL), env, n_contexts=20, rng=0)
    assert np.all(single.experts == 0)
    with pytest.raises(ValueError, match="n_contexts"):
        evaluate_black_box(model, env, n_contexts=0)
    with pytest.raises(ValueError, match="black-box env"):
        evaluate_black_box(model, gym.make("CartPole-v1"))


def test_protocol_with_an_svsl_policy():
    svsl = pytest.importorskip("sb3_diskill.svsl")
    model = svsl.SVSL("MPPolicy", BANDIT, seed=0)
    model.learn(100)
    result = evaluate_black_box(model, BANDIT, n_contexts=50, rng=0)  # SVSL's policy has expert_means only
    means = model.policy.expert_means(model.policy._as_contexts(result.contexts))[result.experts, np.arange(50)]
    np.testing.assert_allclose(result.returns, gym.make(BANDIT).unwrapped.execute(result.contexts, means.numpy())[0])


def test_sb3_eval_callback_also_works(tmp_path):
    model = DiSkilL("MPPolicy", BANDIT, seed=0, **TINY)
    callback = EvalCallback(gym.make(BANDIT), n_eval_episodes=5, eval_freq=24, log_path=str(tmp_path), verbose=0)
    model.learn(48, callback=callback)
    data = np.load(tmp_path / "evaluations.npz")
    np.testing.assert_array_equal(data["timesteps"], [24, 48])  # fired from on_step, once per episode
    assert data["results"].shape == data["successes"].shape == (2, 5)  # the black-box step sets is_success


# ------------------------------------------------------------------------------- aggregation
def test_iqm_and_bootstrap_intervals():
    rng = np.random.default_rng(0)
    scores = rng.normal(size=(12, 6))
    np.testing.assert_allclose(iqm(scores), trim_mean(scores, 0.25, axis=0))
    point, interval = iqm_interval_estimates({"a": scores, "b": scores[:4, :3] + 5}, reps=2000, backend="numpy")
    np.testing.assert_allclose(point["a"], iqm(scores))
    assert interval["a"].shape == (2, 6) and interval["b"].shape == (2, 3)
    assert np.all(interval["a"][0] <= point["a"]) and np.all(point["a"] <= interval["a"][1])
    again = iqm_interval_estimates({"a": scores}, reps=2000, backend="numpy")[1]["a"]
    np.testing.assert_array_equal(again, interval["a"])  # seeded
    many = rng.normal(size=(200, 6))
    wide, narrow = (np.ptp(iqm_interval_estimates({"a": s}, backend="numpy")[1]["a"], axis=0) for s in (scores, many))
    assert np.all(narrow < wide)
    with pytest.raises(ValueError, match="n_runs, T"):
        iqm_interval_estimates({"a": np.zeros(3)})


def test_numpy_bootstrap_matches_rliable():
    if not rliable_available():
        pytest.skip("rliable.library does not import here (arch/pandas versions); numpy bootstrap only")
    rng = np.random.default_rng(0)
    scores = {"a": rng.normal(size=(10, 4))}
    p_r, ci_r = iqm_interval_estimates(scores, reps=5000, backend="rliable")
    p_n, ci_n = iqm_interval_estimates(scores, reps=5000, backend="numpy")
    np.testing.assert_allclose(p_r["a"], p_n["a"])
    np.testing.assert_allclose(ci_r["a"], ci_n["a"], atol=0.05)


# --------------------------------------------------------------------------- hyperparameters
def test_hyperparams_yaml_entry_default_and_overrides(tmp_path):
    (tmp_path / "diskill.yml").write_text(
        yaml.safe_dump({BANDIT: {"num_experts": 2, "n_timesteps": 96, "n_envs": 1}, "default": {"num_experts": 7}})
    )
    assert cli.read_hyperparams("diskill", BANDIT, tmp_path)[0] == {"num_experts": 2, "n_timesteps": 96, "n_envs": 1}
    assert cli.read_hyperparams("diskill", "diskill/Reacher5L-v0", tmp_path)[0] == {"num_experts": 7}
    hp, source = cli.read_hyperparams("lindiskill", BANDIT, tmp_path)  # falls back to diskill.yml
    assert hp["num_experts"] == 2 and "diskill.yml" in source
    hp, source = cli.read_hyperparams("bbrl", BANDIT, tmp_path)
    assert hp == {} and "constructor defaults" in source
    overrides = cli.parse_overrides(["a=1", "bbrl.b:[1, 2]", "c=lin_0.1"])
    assert overrides == {None: {"a": 1, "c": "lin_0.1"}, "bbrl": {"b": [1, 2]}}
    with pytest.raises(ValueError, match="unknown algorithm"):
        cli.parse_overrides(["ppo2.a=1"])

    def specs(*extra):
        argv = ["--algos", "diskill", "lindiskill", "bbrl", "--envs", BANDIT, "--seeds", "2", "--out", str(tmp_path)]
        args = cli.parse_args([*argv, "--hyperparams-dir", str(tmp_path), *extra])
        return cli.build_specs(args, log=lambda message: None)

    runs = specs("--hyperparams-overrides", "expert_epochs=3", "bbrl.samples_per_iteration=10", "bbrl.n_timesteps=50")
    assert len(runs) == 6 and {r.seed for r in runs} == {0, 1}
    by_algo = {r.algo: r for r in runs}
    assert (
        by_algo["diskill"].budget == 96
        and by_algo["bbrl"].budget == 50
        and "n_envs" not in by_algo["diskill"].hyperparams
    )  # zoo-only key dropped
    assert by_algo["lindiskill"].policy == "LinearMPPolicy" and by_algo["diskill"].policy == "MPPolicy"
    assert by_algo["bbrl"].hyperparams == {"expert_epochs": 3, "samples_per_iteration": 10}
    assert by_algo["diskill"].eval_freq == 9  # budget / 10
    assert Path(by_algo["bbrl"].run_dir).parts[-4:] == ("bbrl", "diskill", "MultimodalBandit-v0", "seed_1")
    with pytest.raises(ValueError, match="give --budget"):
        specs()  # bbrl has no n_timesteps
    with pytest.raises(ValueError, match="accepted by none"):
        specs("--budget", "10", "--hyperparams-overrides", "not_a_parameter=1")
    with pytest.raises(ValueError, match="unknown hyperparameters"):
        specs("--budget", "10", "--hyperparams-overrides", "bbrl.num_experts=3")


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--seeds", "0"], "--seeds must be >= 1, got 0"),
        (["--budget", "0"], "--budget must be >= 1, got 0"),
        (["--eval-freq", "0"], "--eval-freq must be >= 1, got 0"),  # SB3's EvalCallback would never evaluate
        (["--eval-freq", "-25"], "--eval-freq must be >= 1, got -25"),
        (["--workers", "-1"], "--workers must be >= 0 (0: in this process), got -1"),
        (["--time-limit", "0"], "--time-limit must be > 0 seconds, got 0.0"),
        (["--confidence", "1"], "--confidence must be in (0, 1), got 1.0"),
        (["--resume", "--overwrite"], "--resume continues runs and --overwrite starts them anew"),
    ],
)
def test_cli_rejects_bad_arguments_naming_them(tmp_path, capsys, extra, message):
    argv = ["--algos", "diskill", "--envs", "diskill/MultimodalBandit-v0", "--out", str(tmp_path / "out"), *extra]
    with pytest.raises(SystemExit) as error:
        cli.parse_args(argv)
    assert error.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # nothing started, nothing written


def test_cli_aggregate_only_needs_an_existing_out(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli.parse_args(["--aggregate-only", "--out", str(tmp_path / "missing")])
    assert f"--out {tmp_path / 'missing'}: no such folder" in capsys.readouterr().err
    assert not (tmp_path / "missing").exists()


def test_cli_workers_zero_is_allowed(tmp_path):
    args = cli.parse_args(
        ["--algos", "bbrl", "--envs", "diskill/MultimodalBandit-v0", "--out", str(tmp_path), "--workers", "0"]
    )
    assert args.workers == 0


def test_failed_run_is_reported_not_raised(tmp_path):
    spec = cli.RunSpec("diskill", BANDIT, 0, 10, 5, 5, str(tmp_path / "run"), "MPPolicy", {"num_experts": 0})
    (summary,) = cli.run_experiments([spec], workers=0, log=lambda message: None)
    assert summary["status"] == "error" and "num_experts" in summary["error"]
    assert (tmp_path / "run" / "error.txt").is_file() and not (tmp_path / "run" / "summary.json").exists()


def test_a_reused_worker_process_gives_the_numbers_of_a_fresh_one(tmp_path):
    """By default a worker process runs one run after another (its start paid once): the second run's numbers are
    those of the same run in a fresh process."""

    def spec(seed: int, name: str) -> cli.RunSpec:
        run = cli.RunSpec("diskill", BANDIT, seed, 48, 24, 10, str(tmp_path / name), "MPPolicy", dict(TINY))
        run.tensorboard, run.analysis_freq = False, 0
        return run

    quiet = lambda message: None  # noqa: E731
    reused = cli.run_experiments([spec(0, "first"), spec(1, "second")], workers=1, log=quiet)
    fresh = cli.run_experiments([spec(1, "fresh")], workers=1, log=quiet, runs_per_process=1)
    assert [s["status"] for s in reused + fresh] == ["ok"] * 3
    with np.load(tmp_path / "second" / "evaluations.npz") as a, np.load(tmp_path / "fresh" / "evaluations.npz") as b:
        assert a.files == b.files
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    second, alone = DiSkilL.load(tmp_path / "second" / "model.zip"), DiSkilL.load(tmp_path / "fresh" / "model.zip")
    for (name, p1), p2 in zip(second.policy.state_dict().items(), alone.policy.state_dict().values(), strict=True):
        assert th.equal(p1, p2), name


# ----------------------------------------------------------------------------------------- CLI
def test_cli_two_algos_two_seeds_local_processes(tmp_path):
    hp = tmp_path / "hp"
    hp.mkdir()
    (hp / "diskill.yml").write_text(yaml.safe_dump({BANDIT: {k: v for k, v in TINY.items() if k != "num_experts"}}))
    (hp / "bbrl.yml").write_text(yaml.safe_dump({"default": {**TINY_BBRL, "samples_per_iteration": 16}}))
    out = tmp_path / "results"
    argv = ["--algos", "diskill", "bbrl", "--envs", BANDIT, "--seeds", "2", "--budget", "48", "--eval-freq", "16"]
    argv += ["--n-eval-contexts", "20", "--out", str(out), "--hyperparams-dir", str(hp), "--workers", "2"]
    argv += ["--hyperparams-overrides", "diskill.num_experts=2", "--reps", "500"]
    assert cli.main(argv) == 0
    for algo, checkpoints in (("diskill", [0, 16, 32, 48]), ("bbrl", [0, 16, 32, 48])):
        for seed in (0, 1):
            run = cli.run_dir_of(out, algo, BANDIT, seed)
            np.testing.assert_array_equal(np.load(run / "evaluations.npz")["timesteps"], checkpoints)
            assert json.loads((run / "summary.json").read_text())["status"] == "ok"
            assert (run / "model.zip").is_file() and list((run / "tb").glob("events.out.tfevents.*"))
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert {(r["algo"], r["checkpoint"]) for r in rows} == {(a, str(c)) for a in ("diskill", "bbrl") for c in range(4)}
    assert all(float(r["return_ci_low"]) <= float(r["return_iqm"]) <= float(r["return_ci_high"]) for r in rows)
    assert all(r["seeds"] == "2" for r in rows)
    markdown = (out / "results.md").read_text()
    assert "## Final checkpoint" in markdown and f"| {BANDIT} | diskill | 2 | 48 |" in markdown
    assert (out / "learning_curves.png").stat().st_size > 10_000
    assert "constructor defaults" not in (out / "evaluate.log").read_text()
    # re-aggregation alone, and the finished runs are skipped when the command is run again
    (out / "results.csv").unlink()
    assert cli.main(["--aggregate-only", "--out", str(out), "--reps", "200"]) == 0
    assert (out / "results.csv").is_file()
    assert cli.main(argv) == 0
    assert (out / "evaluate.log").read_text().count("skipped") == 4
    # a command that runs one of the algorithms again aggregates the whole folder: bbrl stays in the table
    assert cli.main([*argv[:1], "diskill", *argv[3:]]) == 0
    with open(out / "results.csv") as f:
        assert {r["algo"] for r in csv.DictReader(f)} == {"diskill", "bbrl"}
    assert cli.main(["--aggregate-only", "--algos", "bbrl", "--out", str(out), "--reps", "200"]) == 0
    with open(out / "results.csv") as f:
        assert {r["algo"] for r in csv.DictReader(f)} == {"bbrl"}  # --aggregate-only selects


@pytest.mark.slow  # the optional ray extra starts a local cluster: ~7 s quiet (make test-all runs it)
def test_ray_backend(tmp_path):
    if importlib.util.find_spec("ray") is None:
        with pytest.raises(SystemExit, match=r"sb3-diskill\[ray\]"):
            cli.run_experiments(
                [cli.RunSpec("bbrl", BANDIT, 0, 20, 20, 5, str(tmp_path), "MPPolicy")], ray_address="auto"
            )
        pytest.skip("ray not installed (optional extra [ray])")
    import ray

    ray.init(num_cpus=1, include_dashboard=False)
    try:
        spec = cli.RunSpec("bbrl", BANDIT, 0, 40, 20, 5, str(tmp_path / "run"), "MPPolicy", dict(TINY_BBRL))
        (summary,) = cli.run_experiments([spec], ray_address="auto", log=lambda message: None)
    finally:
        ray.shutdown()
    assert summary["status"] == "ok"
    np.testing.assert_array_equal(np.load(tmp_path / "run" / "evaluations.npz")["timesteps"], [0, 20, 40])
    assert json.loads((tmp_path / "run" / "config.json").read_text())["run_dir"] == str(tmp_path / "run")


def test_ablation_algorithms_read_diskill_yaml_and_apply_the_ablation():
    """diskill_v2/v3 (the paper's TT ablations): Di-SkilL's entry, the ablation's settings on top, same budget."""
    from sb3_diskill.zoo import ABLATIONS

    args = cli.parse_args(
        ["--algos", "diskill", "diskill_v2", "diskill_v3", "--envs", "diskill/TableTennis-v0"]
        + ["--seeds", "1", "--out", "/tmp/unused"]
    )
    specs = {spec.algo: spec for spec in cli.build_specs(args, lambda message: None)}
    base = specs["diskill"].hyperparams
    for algo in ("diskill_v2", "diskill_v3"):
        spec = specs[algo]
        assert spec.budget == specs["diskill"].budget and spec.policy == "MPPolicy"
        assert {k: spec.hyperparams[k] for k in ABLATIONS[algo]} == ABLATIONS[algo]
        assert {k: v for k, v in spec.hyperparams.items() if k not in ABLATIONS[algo]} == {
            k: v for k, v in base.items() if k not in ABLATIONS[algo]
        }
    assert specs["diskill_v3"].hyperparams["samples_per_expert"] == 260 and base["samples_per_expert"] == 50


def test_sample_reuse_variants_read_their_algorithms_yaml_and_only_add_the_reuse_settings():
    """diskill_reuse / bbrl_reuse (issue 37's evidence): the plain entry with M and c_max on top, same budget."""
    from sb3_diskill.zoo import SAMPLE_REUSE

    args = cli.parse_args(
        ["--algos", "diskill", "diskill_reuse", "bbrl", "bbrl_reuse", "--envs", "diskill/Reacher5L-v0"]
        + ["--seeds", "1", "--out", "/tmp/unused"]
    )
    specs = {spec.algo: spec for spec in cli.build_specs(args, lambda message: None)}
    for plain in ("diskill", "bbrl"):
        spec, base = specs[f"{plain}_reuse"], specs[plain]
        assert SAMPLE_REUSE[spec.algo] == {"reuse_iterations": 2, "reuse_weight_clip": 1.0}
        assert spec.hyperparams == {**base.hyperparams, **SAMPLE_REUSE[spec.algo]}
        assert (spec.budget, spec.policy) == (base.budget, base.policy)
        assert base.hyperparams.get("reuse_iterations", 0) == 0  # the plain runs are the paper's algorithm

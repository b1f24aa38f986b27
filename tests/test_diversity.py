"""Diversity metrics: active experts, successful skills, solution modes (hand-checked counts, the tasks' mode labels
on constructed states and paths, the evaluation callback, the aggregation), and that none of it draws random
numbers."""

from __future__ import annotations

import csv
import json

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import configure

import sb3_diskill_envs  # noqa: F401  (registers the ids)
from sb3_diskill import BBRL, DiSkilL
from sb3_diskill.analysis.diversity import (
    THRESHOLD_RTOL,
    active_threshold,
    diversity_from_outcomes,
    evaluate_diversity,
)
from sb3_diskill.analysis.evaluation import BlackBoxEvalCallback, load_evaluations
from sb3_diskill.evaluate.aggregate import aggregate
from sb3_diskill_envs.execution import EpisodeRecord
from sb3_diskill_envs.tasks.box_pushing_rules import BOX_START
from sb3_diskill_envs.tasks.mini_golf import MODE_NAMES as MINI_GOLF_MODES
from sb3_diskill_envs.tasks.passing_side import passing_side
from sb3_diskill_envs.tasks.reacher import reacher_modes
from sb3_diskill_envs.tasks.table_tennis import ROBOT_INIT_QPOS
from sb3_diskill_envs.tasks.table_tennis_rules import stroke_modes, table_tennis_return
from tests.sizes import TINY, TINY_BBRL
from tests.test_table_tennis import _held_pose, _hold_params, _racket_ik

BANDIT = "diskill/MultimodalBandit-v0"


# ------------------------------------------------------------------------------------ the counts
def test_threshold_scales_with_the_number_of_experts_and_a_gating_at_it_is_active():
    assert active_threshold(1) == 0.5 and active_threshold(2) == 0.25 and active_threshold(10) == 0.05
    with pytest.raises(ValueError, match="num_experts"):
        active_threshold(0)
    below = 0.25 * (1 - 1e3 * THRESHOLD_RTOL)  # clearly below, not rounding
    gating = np.array([[0.25, 0.75], [below, 1 - below], [0.5, 0.5]])  # K = 2: threshold 1/4
    result = diversity_from_outcomes(np.zeros((3, 1)), gating, np.ones((3, 2), dtype=bool))
    np.testing.assert_array_equal(result.n_active, [2, 1, 2])
    np.testing.assert_array_equal(result.n_successful, [2, 1, 2])  # only active experts count
    assert result.threshold == 0.25 and result.multi_skill_contexts == pytest.approx(2 / 3)
    # K = 4: threshold 1/8; three experts exactly at it
    quarter = diversity_from_outcomes(np.zeros((1, 1)), [[0.125, 0.125, 0.125, 0.625]], np.zeros((1, 4), dtype=bool))
    assert quarter.n_active.tolist() == [4] and quarter.n_successful.tolist() == [0]
    # a float32 gating of 1/(2K) is active too (rounding)
    rounded = np.float64(np.float32(1 / 6))
    assert diversity_from_outcomes(np.zeros((1, 1)), [[rounded, 1 - rounded, 0.0]], np.zeros((1, 3), bool)).n_active[0]


def test_modes_are_distinct_labels_among_successful_active_experts():
    gating = np.array([[0.25, 0.25, 0.25, 0.25], [0.4, 0.4, 0.15, 0.05], [1.0, 0.0, 0.0, 0.0]])  # threshold 1/8
    successes = np.array([[True, True, True, False], [True, True, True, True], [False, True, True, True]])
    modes = np.array([[0, 0, 1, 2], [1, 1, 1, 0], [0, 1, 1, 1]])
    result = diversity_from_outcomes(np.zeros((3, 2)), gating, successes, modes=modes, mode_names=("a", "b", "c"))
    np.testing.assert_array_equal(result.n_active, [4, 3, 1])
    np.testing.assert_array_equal(result.n_successful, [3, 3, 0])
    # row 0: labels {0, 1} (expert 3's 2 failed); row 1: {1} (expert 3's 0 is inactive); row 2: nothing succeeds
    np.testing.assert_array_equal(result.n_modes, [2, 1, 0])
    assert result.solution_modes == pytest.approx(1.0) and result.has_modes
    assert result.active_experts == pytest.approx(8 / 3) and result.successful_skills == pytest.approx(2.0)
    assert result.multi_skill_contexts == pytest.approx(2 / 3)
    np.testing.assert_array_equal(result.modes[1], [1, 1, 1, -1])  # inactive: no label
    # a successful skill without a label (-1) adds no mode; a task without labels has NaN modes
    labelled = diversity_from_outcomes(np.zeros((1, 1)), [[0.5, 0.5]], np.ones((1, 2), bool), modes=np.array([[-1, 3]]))
    assert labelled.n_modes.tolist() == [1.0]
    unlabelled = diversity_from_outcomes(np.zeros((3, 2)), gating, successes)
    assert np.all(np.isnan(unlabelled.n_modes)) and np.isnan(unlabelled.solution_modes) and not unlabelled.has_modes


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(gating=[[0.5, 0.6]]), "gating"),
        (dict(gating=[[np.nan, 1.0]]), "gating"),
        (dict(successes=np.ones((1, 3), bool)), "successes"),
        (dict(successes=np.ones((1, 2))), "successes"),
        (dict(modes=np.zeros((1, 2))), "modes"),
        (dict(contexts=np.zeros((2, 1))), "contexts"),
    ],
)
def test_bad_outcomes_raise(kwargs, match):
    args = dict(contexts=np.zeros((1, 1)), gating=[[0.5, 0.5]], successes=np.ones((1, 2), bool))
    with pytest.raises(ValueError, match=match):
        diversity_from_outcomes(**{**args, **kwargs})


# ------------------------------------------------------------------------------ policies (bandit)
def _set_linear_expert(policy, expert: int, weight: np.ndarray, bias: np.ndarray) -> None:
    """Expert ``expert``'s mean = contexts @ weight + bias (the bandit's context Box is [-1, 1]: no normalising)."""
    net = policy.experts.mean_net
    assert net.num_layers == 1
    with th.no_grad():
        net.weights[0][expert] = th.as_tensor(weight)
        net.biases[0][expert, 0] = th.as_tensor(bias)


def _lindiskill_two_experts():
    model = DiSkilL("LinearMPPolicy", BANDIT, seed=0, **{**TINY, "num_experts": 2, "expert_hidden_sizes": []})
    with th.no_grad():  # constant energies: uniform gating 1/2 >= 1/4, both experts active everywhere
        model.policy.context_dist.energy_net.weights[-1].zero_()
    return model


def test_two_linear_experts_one_succeeds_the_other_does_not(monkeypatch):
    """LinDi-SkilL: expert 0 sits on the bandit's mode m_1(c) = (1.5, 0) + 0.5 c, expert 1 first far from both
    modes, then on m_2(c) = (-1.5, 0) + 0.5 c."""
    model = _lindiskill_two_experts()
    policy, env = model.policy, gym.make(BANDIT)
    contexts = env.unwrapped.sample_contexts(12, np.random.default_rng(0))
    _set_linear_expert(policy, 0, 0.5 * np.eye(2), [1.5, 0.0])
    _set_linear_expert(policy, 1, np.zeros((2, 2)), [0.0, 2.9])  # >= 1.5 from both modes: fails
    result = evaluate_diversity(model, env, contexts)
    np.testing.assert_allclose(result.gating, 0.5)
    np.testing.assert_array_equal(result.n_active, 2)
    np.testing.assert_array_equal(result.successful, np.tile([True, False], (12, 1)))
    np.testing.assert_array_equal(result.n_modes, 1)
    np.testing.assert_array_equal(result.modes[:, 0], 0)  # m_1
    np.testing.assert_allclose(result.returns[:, 0], 0.0, atol=1e-12)  # exactly on the mode: return 0
    assert (
        result.successful_skills == 1.0 and result.multi_skill_contexts == 0.0 and result.mode_names == ("m_1", "m_2")
    )
    _set_linear_expert(policy, 1, 0.5 * np.eye(2), [-1.5, 0.0])
    both = evaluate_diversity(policy, env, contexts)  # the policy works as well as the model
    np.testing.assert_array_equal(both.n_successful, 2)
    np.testing.assert_array_equal(both.n_modes, 2)
    assert both.multi_skill_contexts == 1.0 and both.solution_modes == 2.0
    # two successful experts on the same mode: two skills, one mode
    _set_linear_expert(policy, 1, 0.5 * np.eye(2), [1.55, 0.0])
    same = evaluate_diversity(policy, env, contexts)
    np.testing.assert_array_equal(same.n_successful, 2)
    np.testing.assert_array_equal(same.n_modes, 1)
    # an inactive expert is not executed and does not count, even where its mean would succeed
    log_gating = th.log(th.tensor([[0.8], [0.2]], dtype=th.float64)).expand(2, 12)  # (K, n): 0.2 < 1/4
    monkeypatch.setattr(policy, "log_gating", lambda c: log_gating[:, : c.shape[0]])
    gated = evaluate_diversity(policy, env, contexts)
    np.testing.assert_array_equal(gated.n_active, 1)
    np.testing.assert_array_equal(gated.n_successful, 1)
    assert np.all(np.isnan(gated.returns[:, 1])) and np.all(gated.modes[:, 1] == -1)


def test_bbrl_has_at_most_one_successful_skill():
    env = gym.make(BANDIT)
    contexts = env.unwrapped.sample_contexts(20, np.random.default_rng(1))
    linear = BBRL("MPPolicy", BANDIT, seed=0, **{**TINY_BBRL, "expert_hidden_sizes": []})
    _set_linear_expert(linear.policy, 0, 0.5 * np.eye(2), [-1.5, 0.0])  # on m_2: succeeds everywhere
    result = evaluate_diversity(linear, env, contexts)
    assert result.gating.shape == (20, 1) and result.threshold == 0.5
    np.testing.assert_array_equal(result.n_active, 1)
    np.testing.assert_array_equal(result.n_successful, 1)
    np.testing.assert_array_equal(result.modes[:, 0], 1)
    assert result.multi_skill_contexts == 0.0
    trained = BBRL("MPPolicy", BANDIT, seed=0, **TINY_BBRL).learn(60)
    assert evaluate_diversity(trained, env, contexts).n_successful.max() <= 1


def test_diversity_draws_no_random_numbers():
    model = DiSkilL("MPPolicy", BANDIT, seed=0, **TINY).learn(48)
    env = gym.make(BANDIT)
    env.reset(seed=3)
    contexts = env.unwrapped.sample_contexts(30, np.random.default_rng(0))
    torch_state, numpy_state = th.get_rng_state(), np.random.get_state()
    env_state = env.unwrapped.np_random.bit_generator.state
    first = evaluate_diversity(model, env, contexts)
    assert th.equal(th.get_rng_state(), torch_state)
    assert env.unwrapped.np_random.bit_generator.state == env_state
    after = np.random.get_state()
    assert after[0] == numpy_state[0] and np.array_equal(after[1], numpy_state[1]) and after[2:] == numpy_state[2:]
    second = evaluate_diversity(model, env, contexts)
    np.testing.assert_array_equal(first.returns, second.returns)  # deterministic
    with pytest.raises(ValueError, match="contexts"):
        evaluate_diversity(model, env, np.zeros((0, 2)))


# --------------------------------------------------------------------------------------- callback
def _progress(path):
    with open(path / "progress.csv") as f:
        return [row for row in csv.DictReader(f) if row.get("eval/mean_reward")]


def test_callback_logs_and_saves_diversity(tmp_path):
    model = DiSkilL("MPPolicy", BANDIT, seed=0, **TINY)  # 24 episodes per iteration
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    callback = BlackBoxEvalCallback(
        BANDIT, n_eval_contexts=30, eval_freq=48, log_path=tmp_path, n_diversity_contexts=10, verbose=0
    )
    model.learn(96, callback=callback)
    data = np.load(tmp_path / "evaluations.npz")
    assert data["diversity_active"].shape == data["diversity_successful"].shape == data["diversity_modes"].shape
    assert data["diversity_active"].shape == (3, 10) and data["diversity_active"].dtype == np.int64
    assert np.all(data["diversity_active"] >= 1) and np.all(data["diversity_successful"] <= data["diversity_active"])
    # the diversity contexts are the first 10 of the evaluation's: recomputing on them gives the last row
    last = evaluate_diversity(model, BANDIT, callback.last_result.contexts[:10])
    np.testing.assert_array_equal(data["diversity_successful"][-1], last.n_successful)
    np.testing.assert_array_equal(callback.last_diversity.n_modes, last.n_modes)
    rows = _progress(tmp_path / "log")
    assert len(rows) == 3
    np.testing.assert_allclose([float(r["eval/successful_skills"]) for r in rows], data["diversity_successful"].mean(1))
    np.testing.assert_allclose(
        [float(r["eval/multi_skill_contexts"]) for r in rows], (data["diversity_successful"] >= 2).mean(1)
    )
    np.testing.assert_allclose([float(r["eval/mean_active_experts"]) for r in rows], data["diversity_active"].mean(1))
    np.testing.assert_allclose([float(r["eval/solution_modes"]) for r in rows], data["diversity_modes"].mean(1))
    summary = load_evaluations(tmp_path / "evaluations.npz")
    np.testing.assert_allclose(summary["successful_skills"], data["diversity_successful"].mean(1))
    np.testing.assert_allclose(summary["active_experts"], data["diversity_active"].mean(1))
    # the checkpoint state round-trips through JSON (as the run checkpoints store it), NaN-free here
    state = json.loads(json.dumps(callback.state_dict()))
    (tmp_path / "resumed").mkdir()
    resumed = BlackBoxEvalCallback(BANDIT, n_eval_contexts=30, log_path=tmp_path / "resumed", verbose=0)
    resumed.load_state_dict(state)
    assert resumed.evaluations_diversity_active[0].dtype == np.int64
    again = np.load(tmp_path / "resumed" / "evaluations.npz")
    for key in ("diversity_active", "diversity_successful", "diversity_modes"):
        np.testing.assert_array_equal(again[key], data[key])
    # resumed from a checkpoint without diversity histories: its checkpoints get NaN rows, the new ones values
    old_state = {k: v for k, v in state.items() if not k.startswith("evaluations_diversity_")}
    (tmp_path / "old").mkdir()
    older = BlackBoxEvalCallback(BANDIT, n_eval_contexts=30, log_path=tmp_path / "old", n_diversity_contexts=10)
    older.load_state_dict(old_state)
    assert not any(k.startswith("diversity_") for k in np.load(tmp_path / "old" / "evaluations.npz").files)
    older.init_callback(model)
    older.verbose, older.num_timesteps = 0, model.num_timesteps + 1
    older.evaluate()
    padded = np.load(tmp_path / "old" / "evaluations.npz")["diversity_successful"]  # (4, 10) float
    assert padded.shape == (4, 10) and np.all(np.isnan(padded[:3])) and np.all(np.isfinite(padded[3]))
    summary = load_evaluations(tmp_path / "old" / "evaluations.npz")
    for key in ("successful_skills", "multi_skill_contexts", "active_experts", "solution_modes"):
        assert np.all(np.isnan(summary[key][:3])) and np.isfinite(summary[key][3]), key


def test_callback_without_diversity_and_old_files(tmp_path):
    model = BBRL("MPPolicy", BANDIT, seed=0, **TINY_BBRL)
    callback = BlackBoxEvalCallback(
        BANDIT, n_eval_contexts=10, eval_freq=20, log_path=tmp_path, n_diversity_contexts=0, verbose=0
    )
    model.learn(40, callback=callback)
    data = np.load(tmp_path / "evaluations.npz")
    assert not any(key.startswith("diversity_") for key in data.files)  # what older runs wrote, too
    summary = load_evaluations(tmp_path / "evaluations.npz")
    for key in ("successful_skills", "multi_skill_contexts", "active_experts", "solution_modes"):
        assert summary[key].shape == (3,) and np.all(np.isnan(summary[key]))
    with pytest.raises(ValueError, match="n_diversity_contexts"):
        BlackBoxEvalCallback(BANDIT, n_diversity_contexts=-1)
    assert BlackBoxEvalCallback(BANDIT, n_eval_contexts=7).n_diversity_contexts == 7  # at most the evaluation's


def test_diversity_leaves_the_training_run_unchanged(tmp_path):
    """The same seed with and without diversity: the same evaluations, policy and evaluation generator."""
    runs = []
    for n_div in (0, 20):
        model = DiSkilL("MPPolicy", BANDIT, seed=0, **TINY)
        callback = BlackBoxEvalCallback(BANDIT, n_eval_contexts=20, eval_freq=24, n_diversity_contexts=n_div, verbose=0)
        model.learn(72, callback=callback)
        runs.append((model, callback))
    (model_a, cb_a), (model_b, cb_b) = runs
    assert cb_b.evaluations_diversity_active and not cb_a.evaluations_diversity_active
    assert cb_a._rng.bit_generator.state == cb_b._rng.bit_generator.state
    for a, b in zip(cb_a.evaluations_results, cb_b.evaluations_results, strict=True):
        np.testing.assert_array_equal(a, b)
    state_a, state_b = model_a.policy.state_dict(), model_b.policy.state_dict()
    assert all(th.equal(state_a[key], state_b[key]) for key in state_a)


# ------------------------------------------------------------------------------------ mode labels
def test_reacher_modes_on_constructed_final_configurations():
    angles = np.array(
        [
            [0.3, 0.3, 0.3, 0.3],  # curled counter-clockwise: net bend 1.2
            [-0.3, -0.3, -0.3, -0.3],  # clockwise: -1.2
            [1.0, -0.5, -0.4, 0.0],  # S-shape, net bend +0.1
            [-1.0, 0.5, 0.4, 0.0],  # its mirror image, -0.1
            [2.0, 2.0, -0.5, 0.0],  # wound past pi (3.5 rad, unwrapped): still counter-clockwise
            [0.0, 0.0, 0.0, 0.0],  # straight: 0 counts as counter-clockwise
        ]
    )
    np.testing.assert_array_equal(reacher_modes(angles), [0, 1, 0, 1, 0, 0])
    np.testing.assert_array_equal(reacher_modes(-angles[:5]), [1, 0, 1, 0, 1])  # mirror: the other side
    with pytest.raises(ValueError, match="relative_angles"):
        reacher_modes(np.zeros((2, 5)))


def test_reacher_mode_from_the_simulated_final_pose():
    env = gym.make("diskill/Reacher5L-v0", num_threads=1).unwrapped
    params = np.zeros((3, 30))  # joint-major: 5 weights + the relative goal (0.3 g rad) per joint
    params[0, [11, 17, 23, 29]] = 1.0  # joints 2..5 to +0.3 rad
    params[1, [11, 17, 23, 29]] = -1.0  # to -0.3 rad
    params[2, [5, 11, 17]] = [3.0, -2.0, 1.0]  # base +0.9, joint 2 -0.6, joint 3 +0.3: net bend -0.3
    contexts = np.tile([0.2, 0.1], (3, 1))
    returns, infos = env.execute(contexts, params)
    np.testing.assert_array_equal(infos["mode"], [0, 1, 1])
    final = env.record_sensors(contexts, params, "qpos1", "qpos2", "qpos3", "qpos4")[:, -1]  # (3, 4)
    np.testing.assert_allclose(final.sum(axis=1), [1.2, -1.2, -0.3], atol=1e-3)
    env.close()


def test_passing_side_on_constructed_paths():
    t = np.linspace(0.0, 1.0, 11)[:, None]  # (T + 1, 1)
    start, goal, obstacle = np.array([0.4, 0.3]), np.array([0.4, -0.3]), np.array([0.4, 0.0])

    def around(x: float) -> np.ndarray:  # start -> (x, 0) -> goal, piecewise linear
        mid = np.array([x, 0.0])
        first, second = start + 2 * t[:6] * (mid - start), mid + (2 * t[6:] - 1) * (goal - mid)
        return np.concatenate([first, second])  # (11, 2)

    paths = np.stack([around(0.55), around(0.25), around(0.4), start + t * (goal - start), around(0.55)])
    goals = np.stack([goal] * 5)
    obstacles = np.stack([obstacle, obstacle, obstacle + [0.1, 0.0], obstacle - [0.1, 0.0], obstacle])
    goals[4] = [0.4, 0.8]  # the other direction of travel: +x is now on the right
    # travelling -y, +x is the box's left: 0: passes at x = 0.55 (left), 1: at 0.25 (right), 2: straight with
    # the obstacle at +x (the box passes right of it), 3: straight with the obstacle at -x (left), 4: left of the
    # obstacle for -y travel, but the goal behind the start reverses the reference direction: right
    labels = passing_side(paths, goals, obstacles)
    np.testing.assert_array_equal(labels, [0, 1, 1, 0, 1])
    with pytest.raises(ValueError, match="path must"):
        passing_side(paths[..., :1], goals, obstacles)
    with pytest.raises(ValueError, match="goal and obstacle"):
        passing_side(paths, goals[:2], obstacles)


def test_box_pushing_mode_from_the_recorded_box_path():
    env = gym.make("diskill/BoxPushingObstacle-v0", num_threads=1).unwrapped
    contexts = np.array([[0.4, -0.4, 0.0, 0.4, 0.05], [0.4, -0.4, 0.0, 0.4, 0.05]])  # valid: >= 0.15 m clearance
    assert np.all(env.contexts_valid(contexts))
    rows = env.horizon * env.frame_skip + 1
    sensordata = np.zeros((2, rows, env.model.nsensordata))
    s = np.linspace(0.0, 1.0, rows)[:, None]
    bulge = 0.2 * np.sin(np.pi * s)  # (rows, 1): sideways excursion half-way
    for b, side in enumerate((1.0, -1.0)):  # box sideways to +x (left of -y travel), then to -x
        xy = BOX_START[:2] + s * (contexts[b, :2] - BOX_START[:2]) + side * bulge * np.array([1.0, 0.0])
        sensordata[b, :, env._sensors["box_pos"]] = np.column_stack([xy, np.full(rows, -0.01)])
    _, terms = env.episode_returns(contexts, EpisodeRecord(sensordata, env._sensors, env.frame_skip))
    np.testing.assert_array_equal(terms["mode"], [0, 1])
    # executed episodes get a label, a trajectory MuJoCo would not execute gets -1
    params = np.zeros((2, 35))
    params[1, 4] = 1e12
    _, infos = env.execute(contexts, params)
    assert infos["executed"].tolist() == [True, False] and infos["mode"][0] in (0, 1) and infos["mode"][1] == -1
    env.close()


def test_stroke_modes_on_constructed_hits():
    b, rows = 4, 5
    racket = np.zeros((b, rows, 3))
    normal = np.tile([1.0, 0.0, 0.0], (b, rows, 1))
    normal[3] = [0.0, 1.0, 0.0]  # blade turned: its normal along +y
    ball = np.ones((b, rows, 3))
    ball[0, 2] = [0.04, 0.0, 0.0]  # on the +x (red) face at the hit row 2: forehand
    ball[1, 1] = [-0.04, 0.01, 0.0]  # on the -x (black) face at row 1: backhand
    ball[3, 3] = [0.5, -0.04, 0.0]  # -y of a +y normal at row 3: backhand, whatever x
    hit, hit_row = np.array([True, True, False, True]), np.array([2, 1, rows, 3])
    np.testing.assert_array_equal(stroke_modes(ball, racket, normal, hit, hit_row), [0, 1, -1, 1])
    # through the return: the first racket contact (before any floor contact) is the hit; no hit: -1
    contact = np.zeros((b, rows), dtype=bool)
    contact[0, 2], contact[1, 1], contact[3, 3] = True, True, True
    floor = np.zeros((b, rows), dtype=bool)
    floor[3, 2] = True  # row 3's contact comes after the floor: no hit
    returns, terms = table_tennis_return(
        ball, racket, contact, np.zeros_like(contact), floor, np.zeros((b, 2)), racket_normal=normal
    )
    np.testing.assert_array_equal(terms["mode"], [0, 1, -1, -1])
    plain_returns, plain = table_tennis_return(ball, racket, contact, np.zeros_like(contact), floor, np.zeros((b, 2)))
    assert "mode" not in plain
    np.testing.assert_array_equal(returns, plain_returns)  # the label does not enter the return


def test_stroke_mode_of_scripted_blocks_with_either_face():
    """The red face (normal -x, towards the incoming ball) and the black face (normal +x) held in the served
    ball's path: forehand and backhand, read from the racket_normal sensor."""
    env = gym.make("diskill/TableTennisHard-v0", num_threads=1).unwrapped
    context = np.array([[-0.8, -0.2, 3.0, -0.5, 0.0]])
    ball = env.record_episodes(context, _hold_params(1)).physics("ball_pos")[0]
    target = ball[np.argmax(ball[:, 0] > 1.4)]  # on the way to the robot, after the bounce
    for normal, label in (([-1.0, 0.0, 0.0], 0), ([1.0, 0.0, 0.0], 1)):
        q_goal = _racket_ik(env.model, target, np.array(normal), ROBOT_INIT_QPOS)
        q_cmd = q_goal.copy()
        for _ in range(5):
            q_cmd = q_cmd + (q_goal - _held_pose(env, q_cmd))
        record = env.record_episodes(context, _hold_params(1), arm_qpos=q_cmd[None])
        _, terms = env.episode_returns(context, record)
        assert terms["hit_ball"][0] and terms["mode"][0] == label, normal
    # no hit: -1
    _, infos = env.execute(context, _hold_params(1))
    assert not infos["hit_ball"][0] and infos["mode"][0] == -1
    env.close()


@pytest.mark.parametrize(
    "env_id, names",
    [
        ("diskill/HopperJump-v0", ()),
        ("diskill/MiniGolf-v0", MINI_GOLF_MODES),
        ("diskill/MultimodalBandit-v0", ("m_1", "m_2")),
        ("diskill/Reacher5L-v0", ("bends counter-clockwise", "bends clockwise")),
    ],
)
def test_which_tasks_label_modes(env_id, names):
    env = gym.make(env_id, **({} if "Bandit" in env_id else {"num_threads": 1})).unwrapped
    assert env.mode_names == names
    contexts = env.sample_contexts(2, np.random.default_rng(0))
    _, infos = env.execute(contexts, np.zeros((2, env.action_space.shape[0])))
    assert ("mode" in infos) == bool(names)
    if names:
        assert infos["mode"].dtype == np.int64 and np.all((-1 <= infos["mode"]) & (infos["mode"] < len(names)))
    env.close()


# ------------------------------------------------------------------------------------ aggregation
def test_aggregate_reports_diversity(tmp_path):
    out = tmp_path / "results"
    successful = np.array([[2, 2, 1, 0], [3, 1, 1, 0]])  # (N = 2 checkpoints, 4 contexts)
    active = np.array([[3, 2, 2, 1], [3, 3, 2, 2]])
    modes = np.array([[1.0, 2.0, 1.0, 0.0], [2.0, 1.0, 1.0, 0.0]])
    for algo, diversity in (("diskill", True), ("bbrl", False)):
        for seed in range(3):
            run = out / algo / "diskill" / "MultimodalBandit-v0" / f"seed_{seed}"
            run.mkdir(parents=True)
            arrays = dict(
                timesteps=np.array([0, 10]),
                results=np.full((2, 4), -1.0),
                successes=np.zeros((2, 4), bool),
                ep_lengths=np.zeros((2, 4), np.int64),
            )
            if diversity:  # the same in every seed: the IQM and both CI ends are the value
                arrays.update(diversity_active=active, diversity_successful=successful, diversity_modes=modes)
            np.savez(run / "evaluations.npz", **arrays)
    rows = aggregate(out, reps=200, backend="numpy", log=lambda message: None)
    final = {row["algo"]: row for row in rows if row["checkpoint"] == 1}
    d = final["diskill"]
    assert d["successful_skills_iqm"] == pytest.approx(1.25) and d["successful_skills_ci_low"] == pytest.approx(1.25)
    assert d["multi_skill_contexts_iqm"] == pytest.approx(0.25) and d["solution_modes_iqm"] == pytest.approx(1.0)
    assert d["active_experts_iqm"] == pytest.approx(2.5)
    assert np.isnan(final["bbrl"]["successful_skills_iqm"]) and np.isnan(final["bbrl"]["solution_modes_ci_high"])
    with open(out / "results.csv") as f:
        header = next(csv.reader(f))
    assert {"successful_skills_iqm", "multi_skill_contexts_ci_low", "solution_modes_ci_high"} <= set(header)
    markdown = (out / "results.md").read_text()
    assert "## Diversity at the final checkpoint" in markdown
    assert "| diskill/MultimodalBandit-v0 | diskill | 1.25 [1.25, 1.25] | 0.25 [0.25, 0.25] | 1 [1, 1] |" in markdown
    assert "| diskill/MultimodalBandit-v0 | bbrl | n/a | n/a | n/a | n/a |" in markdown

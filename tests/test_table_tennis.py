"""Table tennis (TT, TT-H): the release's ball, contacts, serve and serve test, the reward branches and the
rejection penalty of both variants on constructed inputs, the sampler, the physics, a scripted strike and
rendering."""

from __future__ import annotations

import pickle

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import sb3_diskill_envs  # noqa: F401  (registers the ids)
from sb3_diskill_envs.execution import EpisodeRecord, pd_controls
from sb3_diskill_envs.tasks.table_tennis import ROBOT_INIT_QPOS
from sb3_diskill_envs.tasks.table_tennis_rules import (
    SERVE_LANDING_X,
    TABLE_HALF_LENGTH,
    TABLE_HALF_WIDTH,
    TABLE_SURFACE_Z,
    episode_events,
    rejection_return,
    release_serve_is_valid,
    serve_is_valid,
    serve_landing_points,
    table_tennis_return,
)

T_ROWS = 6
TT, TTH = "diskill/TableTennis-v0", "diskill/TableTennisHard-v0"


def _hold_params(batch: int, tau: float = 1.0, delay: float = 0.1) -> np.ndarray:
    """Zero weights: the desired trajectory stays at the initial pose."""
    params = np.zeros((batch, 23))
    params[:, 0], params[:, 1] = tau, delay
    return params


def _ball_qpos(model: mujoco.MjModel) -> np.ndarray:
    """qpos indices of the ball's position (free joint or three slide joints), (3,)."""
    return model.jnt_qposadr[model.body_jntadr[model.body("ball").id]] + np.arange(3)


def _ball_qvel(model: mujoco.MjModel) -> np.ndarray:
    """qvel indices of the ball's linear velocity, (3,)."""
    return model.jnt_dofadr[model.body_jntadr[model.body("ball").id]] + np.arange(3)


@pytest.fixture(scope="module")
def tt():
    env = gym.make(TT).unwrapped
    yield env
    env.close()


@pytest.fixture(scope="module")
def tth():
    env = gym.make(TTH).unwrapped
    yield env
    env.close()


@pytest.fixture(scope="module")
def tt_regulation():
    env = gym.make(TT, ball="regulation").unwrapped
    yield env
    env.close()


@pytest.fixture(scope="module")
def tth_paper():
    env = gym.make(TTH, variant="paper").unwrapped
    yield env
    env.close()


# ------------------------------------------------------------------------------------ the ball and contacts
def test_release_ball_and_contacts(tt):
    """T4: the release's ball (include_target_ball.xml): radius 25 mm, 100 g, three slide joints (no spin), and
    the ball's contact settings on every ball pair (its geom has priority 1), no margin."""
    model = tt.model
    ball = model.body("ball").id
    assert model.geom_size[model.geom("ball").id, 0] == pytest.approx(0.025)
    assert model.body_mass[ball] == pytest.approx(0.1)
    joints = model.body_jntadr[ball] + np.arange(model.body_jntnum[ball])
    np.testing.assert_array_equal(model.jnt_type[joints], [mujoco.mjtJoint.mjJNT_SLIDE] * 3)
    np.testing.assert_allclose(model.jnt_axis[joints], np.eye(3))
    assert model.body_dofnum[ball] == 3  # no rotational freedom
    ball_geom = model.geom("ball").id
    pairs = np.flatnonzero((model.pair_geom1 == ball_geom) | (model.pair_geom2 == ball_geom))
    partners = {model.geom(int(g)).name for g in np.concatenate([model.pair_geom1, model.pair_geom2])[pairs]}
    assert {"table_top", "net", "floor", "blade"} <= partners
    np.testing.assert_allclose(model.pair_solref[pairs], np.tile([0.1, 0.03], (len(pairs), 1)))
    np.testing.assert_allclose(model.pair_solimp[pairs], np.tile([0.9, 0.95, 0.001, 0.5, 2.0], (len(pairs), 1)))
    np.testing.assert_allclose(model.pair_friction[pairs], 0.1)
    np.testing.assert_array_equal(model.pair_dim[pairs], 4)
    np.testing.assert_array_equal(model.pair_margin[pairs], 0.0)
    assert tt.ball_radius == pytest.approx(0.025)


def test_regulation_ball_option(tt_regulation):
    model = tt_regulation.model
    ball = model.body("ball").id
    assert model.geom_size[model.geom("ball").id, 0] == pytest.approx(0.02)
    assert model.body_mass[ball] == pytest.approx(0.0027)
    assert tt_regulation.ball_radius == pytest.approx(0.02)
    assert model.jnt_type[model.body_jntadr[ball]] == mujoco.mjtJoint.mjJNT_FREE
    assert model.pair_margin[model.pair("ball_blade").id] == pytest.approx(0.02)
    # the two models share the scene: same arm, actuators and sensors
    ref = gym.make(TT).unwrapped
    np.testing.assert_array_equal(ref.model.actuator_gear, model.actuator_gear)
    np.testing.assert_array_equal(ref.model.jnt_range[:7], model.jnt_range[:7])
    assert ref._sensors == tt_regulation._sensors
    ref.close()


@pytest.mark.parametrize("kwargs", [{"variant": "papers"}, {"ball": "ittf"}])
def test_bad_options_raise(kwargs):
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=name):
        gym.make(TT, **kwargs)


def test_options_survive_pickling():
    env = gym.make(TTH, variant="paper", ball="regulation").unwrapped
    clone = pickle.loads(pickle.dumps(env))
    assert (clone.variant, clone.ball, clone.model_file) == ("paper", "regulation", "table_tennis_regulation.xml")
    env.close()
    clone.close()


# ------------------------------------------------------------------------------------------------ serve
@pytest.mark.parametrize("env_name", ["tt", "tth", "tt_regulation"])
def test_serve_starts_at_1_85_m(env_name, request):
    """T5: the ball starts at z = 1.85 m (the release's body at z = 0.1 plus tar_z = 1.75) with (v_x, 0, 0.5)."""
    env = request.getfixturevalue(env_name)
    contexts = env.sample_contexts(3, np.random.default_rng(0))
    start = env.record_sensors(contexts, _hold_params(3), "ball_pos")[:, 0]  # (B, 3)
    ball_xy, vel_x, _ = env._split(contexts)
    np.testing.assert_allclose(start, np.column_stack([ball_xy, np.full(3, 1.85)]), atol=1e-12)
    state = env.initial_states(contexts)
    np.testing.assert_allclose(state[:, env._ball_qvel], np.column_stack([vel_x, np.zeros(3), np.full(3, 0.5)]))


def _release_formula(init_states: np.ndarray) -> np.ndarray:
    """The release's is_init_state_valid_batch written out with its own constants (table_tennis_utils.py)."""
    x, y, v_x = init_states.T
    g, table_height, net_height, x_max, y_max = 9.81, 0.77, 0.1, 1.1, 0.6
    z, v_z = 1.75 - table_height + 0.1, 0.5
    t_n = (2.0 * v_z / g + np.sqrt(4 * v_z**2 / g**2 - 8 * (net_height - z) / g)) / 2.0
    t_l = (2.0 * v_z / g + np.sqrt(4 * v_z**2 / g**2 + 8 * z / g)) / 2.0
    return (x <= -0.2) & (v_x >= 0) & (x + v_x * t_n >= 0.05) & (x + v_x * t_l <= x_max) & (np.abs(y) <= y_max)


def test_release_serve_test_matches_the_release_formula():
    rng = np.random.default_rng(0)
    states = rng.uniform([-1.1, -0.7, 1.0], [-0.1, 0.7, 4.5], size=(20000, 3))
    np.testing.assert_array_equal(release_serve_is_valid(states[:, :2], states[:, 2]), _release_formula(states))
    # hand-made serves: (x, y, v_x) -> valid
    cases = {
        (-0.5, 0.0, 2.5): True,
        (-0.5, 0.61, 2.5): False,  # |y| > 0.6
        (-1.0, 0.0, 1.5): False,  # too slow: still at x = -0.25 when 0.1 m above the table
        (-0.3, 0.0, 4.0): False,  # too fast: beyond x = 1.1 at the table's height
        (-0.205, 0.0, 2.5): False,  # TT's v_x from too far forward (x + 2.5 t_l = 1.102)
        (-0.15, 0.0, 2.0): False,  # starts past x = -0.2
    }
    serves = np.array(list(cases))
    np.testing.assert_array_equal(release_serve_is_valid(serves[:, :2], serves[:, 2]), list(cases.values()))


def test_tt_sampler_resamples_the_release_invalid_serves(tt):
    """T6: TT's sampled serves have |y| <= 0.6 (the release resamples the others); the goal keeps the
    release's y-range [-0.65, 0.65]; 91.5% of the Box is valid."""
    rng = np.random.default_rng(0)
    contexts = tt.sample_contexts(20000, rng)
    assert contexts.shape == (20000, 4)
    assert np.all(np.abs(contexts[:, 1]) <= 0.6) and np.abs(contexts[:, 1]).max() > 0.59
    assert np.all(contexts[:, 0] <= -0.2074)
    assert np.all(release_serve_is_valid(contexts[:, :2], 2.5))
    assert np.abs(contexts[:, 3]).max() > 0.64  # goal y beyond the paper's 0.6
    np.testing.assert_allclose(tt.observation_space.high, [-0.2, 0.65, -0.2, 0.65])
    box = rng.uniform(tt.observation_space.low, tt.observation_space.high, size=(100000, 4))
    assert tt.contexts_valid(box).mean() == pytest.approx(0.915, abs=0.005)
    with pytest.raises(ValueError, match="contexts"):
        tt.execute(np.array([[-0.5, 0.62, -0.5, 0.0]]), _hold_params(1))
    # every serve bounces on the robot's half
    landing, _ = serve_landing_points(contexts[:, :2], 2.5, tt.ball_radius)
    assert np.all((landing[:, 0] > 0.2) & (landing[:, 0] < 1.1))


def test_tth_sampler_returns_only_release_valid_serves(tth):
    """T9: every sampled TT-H serve passes the release's is_init_state_valid_batch; 60.5% of the Box does."""
    rng = np.random.default_rng(0)
    contexts = tth.sample_contexts(20000, rng)
    assert contexts.shape == (20000, 5)
    low, high = tth.observation_space.low, tth.observation_space.high
    np.testing.assert_allclose(low, [-1.0, -0.65, 1.5, -1.0, -0.65])
    np.testing.assert_allclose(high, [-0.2, 0.65, 4.0, -0.2, 0.65])
    assert np.all((contexts >= low) & (contexts <= high))
    assert np.all(_release_formula(contexts[:, :3]))
    assert contexts[:, 2].min() < 1.6 and contexts[:, 2].max() > 3.9  # the whole velocity range is used
    box = rng.uniform(low, high, size=(200000, 5))
    assert tth.contexts_valid(box).mean() == pytest.approx(0.605, abs=0.004)
    # the sampler is uniform on the valid set: the valid part of a uniform Box sample has the same mean
    np.testing.assert_allclose(contexts.mean(axis=0), box[tth.contexts_valid(box)].mean(axis=0), atol=0.02)
    unservable = np.array([[-1.0, 0.0, 1.5, -0.5, 0.0]])  # too slow: fails the release's net test
    assert not tth.contexts_valid(unservable)[0]
    with pytest.raises(ValueError, match="contexts"):
        tth.execute(unservable, _hold_params(1))
    with pytest.raises(ValueError, match=r"options\['context'\]"):
        tth.reset(options={"context": unservable[0]})
    # sample_contexts depends on (n, rng) only
    np.testing.assert_array_equal(
        tth.sample_contexts(7, np.random.default_rng(5)), tth.sample_contexts(7, np.random.default_rng(5))
    )


def test_paper_variant_ranges_and_serve_test(tth_paper):
    tt_paper = gym.make(TT, variant="paper").unwrapped
    np.testing.assert_allclose(tt_paper.observation_space.high, [-0.2, 0.65, -0.2, 0.6])
    contexts = tt_paper.sample_contexts(5000, np.random.default_rng(0))
    assert np.abs(contexts[:, 1]).max() > 0.64  # every serve of the Box is valid
    tt_paper.close()
    contexts = tth_paper.sample_contexts(5000, np.random.default_rng(0))
    np.testing.assert_allclose(tth_paper.observation_space.high, [-0.2, 0.65, 4.0, -0.2, 0.6])
    assert np.all(serve_is_valid(contexts[:, :2], contexts[:, 2], tth_paper.ball_radius))
    landing, _ = serve_landing_points(contexts[:, :2], contexts[:, 2], tth_paper.ball_radius)
    assert np.all((landing[:, 0] >= SERVE_LANDING_X[0]) & (landing[:, 0] <= SERVE_LANDING_X[1]))


# ------------------------------------------------------------------------------ constructed trajectories
def _constructed_episodes():
    """Eight hand-made episodes of 6 rows each, covering every branch of both variants.

    The racket sits 0.5 m from the ball except where noted; the goal is (-0.5, 0.1) everywhere.
    """
    b = 8
    ball = np.zeros((b, T_ROWS, 3))
    ball[..., 2] = 1.0
    ball[..., 0] = 3.0  # far from the goal unless set below
    racket = ball + np.array([0.5, 0.0, 0.0])
    rc = np.zeros((b, T_ROWS), dtype=bool)
    tc = np.zeros((b, T_ROWS), dtype=bool)
    fc = np.zeros((b, T_ROWS), dtype=bool)
    goal = np.tile([-0.5, 0.1], (b, 1))
    # 0: cond. 2, no hit, lands on the floor at row 3; a closer racket after the end (row 4) is ignored.
    fc[0, 3] = True
    racket[0, 4] = ball[0, 4]
    # 1: cond. 3, hit at row 1 (racket 0.1 m away), lands on the floor beyond the net at row 3 at (-2, 0.6).
    rc[1, 1] = True
    racket[1, 1] = ball[1, 1] + [0.1, 0, 0]
    fc[1, 3] = True
    ball[1, 3, :2] = [-2.0, 0.6]
    # 2: cond. 3, hit at row 2 (racket 0.2 m away), never lands: closest approach 0.3 m from the goal at row 4.
    rc[2, 2] = True
    racket[2, 2] = ball[2, 2] + [0, 0.2, 0]
    ball[2, 4, :2] = [-0.5, 0.4]
    # 3: cond. 4, the serve's bounce at row 0 (before the hit) does not count; hit at row 1 (0.1 m), lands on
    # the robot's half at row 3 at (0.5, 0.1).
    tc[3, 0] = True
    rc[3, 1] = True
    racket[3, 1] = ball[3, 1] + [0, 0, 0.1]
    tc[3, 3] = True
    ball[3, 3, :2] = [0.5, 0.1]
    # 4: cond. 5, hit at row 1 (0.05 m), lands on the opponent's half at row 2 at (-0.6, 0.2): success.
    rc[4, 1] = True
    racket[4, 1] = ball[4, 1] + [0.05, 0, 0]
    tc[4, 2] = True
    ball[4, 2, :2] = [-0.6, 0.2]
    # 5: floor first (row 2), racket contact later (row 4): no hit, cond. 2, ends at row 2.
    fc[5, 2] = True
    rc[5, 4] = True
    racket[5, 4] = ball[5, 4]
    # 6: cond. 3, hit at row 1 (0.1 m), lands on the floor behind the robot at row 4 at (1.5, 0.1): no bonus.
    rc[6, 1] = True
    racket[6, 1] = ball[6, 1] + [0.1, 0, 0]
    fc[6, 4] = True
    ball[6, 4, :2] = [1.5, 0.1]
    # 7: racket and floor in the same row 2 (racket 0.3 m): the release checks the racket first, so a hit that
    # lands on the floor there, at (0, 0.1).
    rc[7, 2] = fc[7, 2] = True
    ball[7, 2, :2] = [0.0, 0.1]
    racket[7, 2] = ball[7, 2] + [0, 0.3, 0]
    return ball, racket, rc, tc, fc, goal


def _expected_returns(variant: str) -> list[float]:
    """The returns of the constructed episodes, by hand: the release's _get_reward or the paper's f_2..f_5."""
    t = np.tanh
    if variant == "release":  # a floor landing after a hit: 2 (1 - g) + 4 (1 - h) + [x < 0]
        floor_1 = 2 * (1 - t(0.1**2)) + 4 * (1 - t(1.5**2 + 0.5**2)) + 1
        floor_6 = 2 * (1 - t(0.1**2)) + 4 * (1 - t(2.0**2))
        floor_7 = 2 * (1 - t(0.3**2)) + 4 * (1 - t(0.5**2))
    else:  # f_3 = 3 - 2 g - h
        floor_1 = 3 - 2 * t(0.1**2) - t(1.5**2 + 0.5**2)
        floor_6 = 3 - 2 * t(0.1**2) - t(2.0**2)
        floor_7 = 3 - 2 * t(0.3**2) - t(0.5**2)
    return [
        0.2 * (1 - t(0.5**2)),  # cond. 2
        floor_1,
        2 * (1 - t(0.2**2)) + (1 - t(0.3**2)),  # no landing: h at the closest approach, both variants
        6 - 2 * t(0.1**2) - 4 * t(1.0**2),  # cond. 4
        7 - 2 * t(0.05**2) - 4 * t(0.1**2 + 0.1**2),  # cond. 5
        0.2 * (1 - t(0.5**2)),  # cond. 2 (the later racket contact is after the end)
        floor_6,
        floor_7,
    ]


def test_episode_events_on_constructed_contacts():
    _, _, rc, tc, fc, _ = _constructed_episodes()
    ev = episode_events(rc, tc, fc)
    np.testing.assert_array_equal(ev["hit"], [False, True, True, True, True, False, True, True])
    np.testing.assert_array_equal(ev["landed"], [False, True, False, True, True, False, True, True])
    np.testing.assert_array_equal(ev["landed_on_table"], [False, False, False, True, True, False, False, False])
    np.testing.assert_array_equal(ev["end_row"], [3, 3, T_ROWS - 1, 3, 2, 2, 4, 2])


@pytest.mark.parametrize("variant", ["release", "paper"])
def test_reward_branches_on_constructed_trajectories(variant):
    """T8: the release's hit-then-floor reward (default) and the paper's f_3, every branch by hand."""
    ball, racket, rc, tc, fc, goal = _constructed_episodes()
    returns, terms = table_tennis_return(ball, racket, rc, tc, fc, goal, variant=variant)
    np.testing.assert_allclose(returns, _expected_returns(variant), rtol=1e-12)
    np.testing.assert_array_equal(terms["reward_branch"], [2, 3, 3, 4, 5, 2, 3, 3])
    np.testing.assert_allclose(terms["reward_base"] + terms["reward_racket"] + terms["reward_landing"], returns)
    np.testing.assert_allclose(terms["min_racket_ball_distance"], [0.5, 0.1, 0.2, 0.1, 0.05, 0.5, 0.1, 0.3])
    np.testing.assert_allclose(terms["landing_distance"][[1, 3, 4, 6]], [np.sqrt(2.5), 1.0, np.sqrt(0.02), 2.0])
    np.testing.assert_array_equal(terms["returned"], [False, False, False, False, True, False, False, False])
    # cond. 1: a record that does not reach the episode's end gives 0
    returns_open, terms_open = table_tennis_return(
        ball, racket, rc, tc, fc, goal, ended=np.zeros(8, dtype=bool), variant=variant
    )
    np.testing.assert_array_equal(returns_open, 0.0)
    np.testing.assert_array_equal(terms_open["reward_branch"], 1)


@pytest.mark.parametrize("variant", ["release", "paper"])
def test_episode_returns_from_sensors(variant, tt, request):
    """The env's sensor plumbing: the constructed episodes written into a fake sensor record."""
    env = tt if variant == "release" else gym.make(TT, variant=variant).unwrapped
    ball, racket, rc, tc, fc, goal = _constructed_episodes()
    sl = env._sensors
    sensordata = np.zeros((8, T_ROWS, env.model.nsensordata))
    sensordata[..., sl["ball_pos"]] = ball
    sensordata[..., sl["racket_pos"]] = racket
    for name, flags in (("ball_racket_contact", rc), ("ball_table_contact", tc), ("ball_floor_contact", fc)):
        sensordata[..., sl[name]] = flags[..., None]
    contexts = np.column_stack([np.tile([-0.5, 0.0], (8, 1)), goal])
    returns, terms = env.episode_returns(contexts, EpisodeRecord(sensordata, sl, env.frame_skip))
    np.testing.assert_allclose(returns, _expected_returns(variant), rtol=1e-12)
    np.testing.assert_array_equal(terms["success"], [False, False, False, False, True, False, False, False])
    np.testing.assert_array_equal(terms["trajectory_length"], [3, 3, T_ROWS - 1, 3, 2, 2, 4, 2])
    if env is not tt:
        env.close()


# ------------------------------------------------------------------------------------ validity penalty
def _violating_params() -> np.ndarray:
    params = _hold_params(5)
    params[0, 2 + 3 * 3 + 1] = 5.0  # middle weight of joint 4 (elbow, limit 3.1 rad from 1.5 rad)
    params[1, 0] = 1.7  # tau beyond its bound of 1.5 s
    params[2, 1] = 0.0  # delay below its bound of 0.05 s
    params[3, 0], params[3, 2 + 1] = 0.3, -6.0  # tau below 0.56 s and joint 1 beyond -2.6 rad
    return params  # row 4 is valid


def _release_penalty(desired: np.ndarray, params: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The release's _get_traj_invalid_penalty, written out (np.mean over the whole (350, 7) trajectory)."""
    out = []
    for pos, (tau, delay) in zip(desired, params[:, :2], strict=True):
        tau_pen = 3 * (max(0.0, tau - 1.5) + max(0.0, 0.56 - tau))
        delay_pen = 3 * (max(0.0, delay - 0.6) + max(0.0, 0.05 - delay))
        out.append(-(tau_pen + delay_pen + np.mean(np.maximum(pos - high, 0)) + np.mean(np.maximum(low - pos, 0))))
    return np.array(out)


@pytest.mark.parametrize("variant", ["release", "paper"])
def test_rejected_trajectories_get_the_variant_penalty(variant, tt):
    """T7: the release's penalty (default) and the paper's summed r_traj on constructed violations."""
    env = tt if variant == "release" else gym.make(TT, variant=variant).unwrapped
    contexts = np.tile([-0.5, 0.0, -0.5, 0.0], (5, 1))
    params = _violating_params()
    gen = params.copy()  # rejected trajectories are generated with tau / delay clipped into their bounds
    gen[:, :2] = np.clip(params[:, :2], env.action_space.low[:2], env.action_space.high[:2])
    desired, _ = env.desired_trajectories(contexts, gen)
    assert desired.shape == (5, 350, 7)
    low, high = env.joint_low, env.joint_high
    excess = (np.maximum(desired - high, 0) + np.maximum(low - desired, 0)).sum(axis=(1, 2))  # (5,)
    duration = np.array([0.0, 0.2, 0.05, 0.26, 0.0])
    assert excess[0] > 0 and excess[3] > 0 and excess[1] == excess[2] == excess[4] == 0
    returns, infos = env.execute(contexts, params)
    np.testing.assert_array_equal(infos["executed"], [False, False, False, False, True])
    if variant == "release":
        expected = _release_penalty(desired[:4], params[:4], low, high)
        np.testing.assert_allclose(expected[1:3], [-0.6, -0.15], atol=1e-12)
    else:
        expected = -(excess[:4] + duration[:4])  # r_traj = -sum(|tau_d| - |q_b|) (+ the tau / delay excess)
    np.testing.assert_allclose(returns[:4], expected, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(returns[:4], rejection_return(excess[:4], duration[:4], 350 * 7, variant), rtol=1e-10)
    np.testing.assert_allclose(infos["trajectory_violation"][:4], excess[:4] + duration[:4], rtol=1e-12)
    assert np.all(infos["trajectory_length"][:4] == 0) and np.all(infos["reward_branch"][:4] == 0)
    assert returns[4] > 0
    # every diagnostic is present even when nothing is executed
    _, infos_none = env.execute(contexts[:2], params[:2])
    for key in ("hit_ball", "reward_branch", "landing_distance", "reward_base", "success"):
        assert infos_none[key].shape == (2,)
    if env is not tt:
        env.close()


def test_mp_layout_and_held_pose(tt):
    assert tt.action_space.shape == (23,)
    np.testing.assert_allclose(tt.action_space.low[:2], [0.56, 0.05])
    np.testing.assert_allclose(tt.action_space.high[:2], [1.5, 0.6])
    np.testing.assert_allclose(tt.joint_low, [-2.6, -2.0, -2.8, -0.9, -4.8, -1.6, -2.2])
    np.testing.assert_allclose(tt.joint_high, [2.6, 2.0, 2.8, 3.1, 1.3, 1.6, 2.2])
    np.testing.assert_allclose(tt.model.actuator_gear[:, 0], [150, 125, 40, 60, 5, 5, 2])
    assert tt.horizon * tt.dt == pytest.approx(2.8)  # T10: 350 control steps of 8 ms
    contexts = np.array([[-0.5, 0.0, -0.5, 0.0]])
    desired, desired_vel = tt.desired_trajectories(contexts, _hold_params(1))
    np.testing.assert_allclose(desired, np.broadcast_to(ROBOT_INIT_QPOS, desired.shape), atol=1e-12)
    np.testing.assert_allclose(desired_vel, 0.0, atol=1e-12)
    # a movement starts after the learned delay
    params = _hold_params(1, tau=1.0, delay=0.4)
    params[0, 2:] = 1.0
    desired, _ = tt.desired_trajectories(contexts, params)
    start = round(0.4 / tt.dt)
    np.testing.assert_allclose(desired[0, : start - 1], np.broadcast_to(ROBOT_INIT_QPOS, (start - 1, 7)), atol=1e-12)
    assert np.abs(desired[0, start + 10] - ROBOT_INIT_QPOS).max() > 1e-3


# ------------------------------------------------------------------------------------------- physics
@pytest.mark.parametrize(
    ("env_name", "restitution"), [("tt", (0.9, 0.97)), ("tth", (0.9, 0.97)), ("tt_regulation", (0.8, 0.95))]
)
def test_served_ball_lands_at_the_analytic_point(env_name, restitution, request):
    env = request.getfixturevalue(env_name)
    contexts = env.sample_contexts(8, np.random.default_rng(1))
    record = env.record_episodes(contexts, _hold_params(8))
    ball = record.physics("ball_pos")  # (B, N + 1, 3)
    dt = env.model.opt.timestep
    vel_z = np.diff(ball[..., 2], axis=1) / dt  # (B, N)
    # first bounce: the first row where the falling ball turns upwards
    bounce = np.argmax((vel_z[:, :-1] < 0) & (vel_z[:, 1:] > 0), axis=1) + 1  # (B,)
    assert np.all(bounce > 0)
    # the point where the ball first touches the table: its centre one radius above the surface
    touch = np.argmax(ball[..., 2] <= TABLE_SURFACE_Z + env.ball_radius, axis=1)
    assert np.all(touch <= bounce) and np.all(bounce - touch < 10)  # a few steps of soft contact
    ball_xy, vel_x, _ = env._split(contexts)
    expected, t_land = serve_landing_points(ball_xy, vel_x, env.ball_radius)
    rows = np.arange(8)
    np.testing.assert_allclose(ball[rows, touch, :2], expected, atol=0.05)
    np.testing.assert_allclose(touch * dt, t_land, atol=2 * dt)
    # the contact sensor fires at the same row
    table = record.physics("ball_table_contact")[..., 0] > 0
    np.testing.assert_array_equal(np.argmax(table, axis=1), touch)
    # restitution of the bounce (vertical speeds just before and after the contact)
    ratio = -vel_z[rows, bounce + 5] / vel_z[rows, touch - 2]
    assert np.all((ratio > restitution[0]) & (ratio < restitution[1])), ratio
    # the arm held still does not touch the ball; the episode ends when the ball reaches the floor
    returns, infos = env.execute(contexts, _hold_params(8))
    assert np.all(infos["executed"]) and not np.any(infos["hit_ball"])
    np.testing.assert_array_equal(infos["reward_branch"], 2)
    floor = np.argmax(record.physics("ball_floor_contact")[..., 0] > 0, axis=1)
    np.testing.assert_array_equal(infos["trajectory_length"], floor)
    np.testing.assert_allclose(returns, 0.2 - 0.2 * np.tanh(infos["min_racket_ball_distance"] ** 2))


@pytest.mark.parametrize(
    ("env_name", "speeds", "restitution"),
    [("tt", (2.0, 5.0, 8.0), (1.0, 1.5)), ("tt_regulation", (2.0, 5.0, 8.0, 12.0), (0.65, 0.9))],
)
def test_ball_bounces_off_a_still_racket(env_name, speeds, restitution, request):
    """The release's contacts return the ball faster than it came and hold it up to about 9 m/s (documented);
    the regulation ball's margin holds it up to 12 m/s with restitution 0.65-0.9."""
    env = request.getfixturevalue(env_name)
    model = env.model
    data = mujoco.MjData(model)
    damping, gravity = model.dof_damping.copy(), model.opt.gravity.copy()
    model.dof_damping[:7] = 1e6  # a racket that does not move
    model.opt.gravity[:] = 0.0
    pos, vel = _ball_qpos(model), _ball_qvel(model)
    try:
        for speed in speeds:
            mujoco.mj_resetData(model, data)
            data.qpos[:7] = [0.0, 0.0, 0.0, 1.5, 0.0, 0.0, 0.0]
            mujoco.mj_forward(model, data)
            centre = data.site("racket_center").xpos.copy()
            normal = data.body("racket").xmat.reshape(3, 3)[:, 0].copy()
            data.qpos[pos] = centre + 0.1 * normal  # the ball's position (both joints' qpos is the world's)
            data.qvel[vel] = -speed * normal
            ahead = []
            for _ in range(150):
                mujoco.mj_step(model, data)
                ahead.append(np.dot(data.qpos[pos] - centre, normal))
            assert min(ahead) > 0.0, f"ball passed the blade's mid-plane at {speed} m/s"
            ratio = np.dot(data.qvel[vel], normal) / speed
            assert restitution[0] < ratio < restitution[1], (speed, ratio)
    finally:
        model.dof_damping[:] = damping
        model.opt.gravity[:] = gravity


def _racket_ik(model: mujoco.MjModel, target: np.ndarray, normal: np.ndarray, q0: np.ndarray) -> np.ndarray:
    """Joint angles that put the racket centre at ``target`` with the blade facing ``normal`` (damped least
    squares on position and normal direction)."""
    data = mujoco.MjData(model)
    site, body = model.site("racket_center").id, model.body("racket").id
    low, high = model.jnt_range[:7, 0] + 1e-3, model.jnt_range[:7, 1] - 1e-3
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    q = q0.copy()
    for _ in range(200):
        data.qpos[:7] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        n = data.xmat[body].reshape(3, 3)[:, 0]
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        skew = np.array([[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]])
        jac = np.vstack([jacp[:, :7], -skew @ jacr[:, :7]])  # d(normal)/dq = -[n]x J_rot
        err = np.concatenate([target - data.site_xpos[site], 0.3 * (normal - n)])
        q = np.clip(q + jac.T @ np.linalg.solve(jac @ jac.T + 1e-2 * np.eye(6), err), low, high)
    return q


def _held_pose(env, q_cmd: np.ndarray) -> np.ndarray:
    """Where the PD servos holding ``q_cmd`` settle under gravity (no gravity compensation), ball far away."""
    data = mujoco.MjData(env.model)
    data.qpos[:7] = q_cmd
    data.qpos[_ball_qpos(env.model)] = [-5.0, 0.0, 3.0]
    data.ctrl[:] = pd_controls(env.model, q_cmd[None, None], np.zeros((1, 1, 7)), env.p_gains, env.d_gains)[0, 0]
    for _ in range(300):
        mujoco.mj_step(env.model, data)
    return data.qpos[:7].copy()


def test_scripted_strike_takes_the_hit_branch(tth):
    """Block the serve: hold the racket in the ball's path (found by IK on the served ball's recorded flight,
    corrected for the servos' sag under gravity) and check that the reward takes the hit branch."""
    context = np.array([[-0.8, -0.2, 3.0, -0.5, 0.0]])
    ball = tth.record_episodes(context, _hold_params(1)).physics("ball_pos")[0]
    target = ball[np.argmax(ball[:, 0] > 1.4)]  # on the way to the robot, after the bounce
    q_goal = _racket_ik(tth.model, target, np.array([-1.0, 0.0, 0.0]), ROBOT_INIT_QPOS)
    q_cmd = q_goal.copy()
    for _ in range(5):
        q_cmd = q_cmd + (q_goal - _held_pose(tth, q_cmd))
    record = tth.record_episodes(context, _hold_params(1), arm_qpos=q_cmd[None])
    returns, terms = tth.episode_returns(context, record)
    assert terms["hit_ball"][0] and terms["reward_branch"][0] >= 3
    assert terms["min_racket_ball_distance"][0] < 0.075  # the blade's radius
    assert returns[0] > 1.0  # above any no-hit return (<= 0.2)
    # the blocked ball flies back towards the opponent: it moves in -x after the contact
    struck = record.physics("ball_pos")[0]
    hit_row = np.argmax(record.physics("ball_racket_contact")[0, :, 0] > 0)
    assert struck[hit_row, 0] > 1.3
    after = struck[hit_row + 20 : hit_row + 30, 0]
    assert np.all(np.diff(after) < 0)


def test_ball_paths_for_analysis_plots(tt):
    """The top view of the ball for the analysis plots: from the serve start to the episode's end (here the
    floor: the arm is held still), then held."""
    from sb3_diskill.plots import plot_trajectories, task_paths

    contexts = tt.sample_contexts(4, np.random.default_rng(2))
    params = _hold_params(4)
    tp = task_paths(tt, contexts, params)
    assert tp.paths.shape == (4, tt.horizon + 1, 2)
    np.testing.assert_allclose(tp.paths[:, 0], contexts[:, :2])  # the serve starts above the context's (x, y)
    np.testing.assert_allclose(tp.targets, contexts[:, 2:4])
    _, infos = tt.execute(contexts, params)
    ball = tt.record_episodes(contexts, params).physics("ball_pos")[..., :2]  # (B, N + 1, 2)
    end = infos["trajectory_length"]  # physics rows up to the floor
    np.testing.assert_allclose(tp.paths[:, -1], ball[np.arange(4), end])  # held at the end
    last_moving = end // tt.frame_skip  # the last control row at or before the end
    np.testing.assert_allclose(tp.paths[np.arange(4), last_moving], ball[np.arange(4), last_moving * tt.frame_skip])
    assert np.all(np.abs(tp.boundary).max(axis=0) == [TABLE_HALF_LENGTH, TABLE_HALF_WIDTH])
    # a trajectory rejected before simulation (tau outside its bounds has no ProDMP) leaves the arm still
    rejected = _hold_params(1, tau=5.0)
    assert not tt.execute(contexts[:1], rejected)[1]["executed"][0]
    np.testing.assert_allclose(task_paths(tt, contexts[:1], rejected).paths, tp.paths[:1], atol=1e-6)
    # the analysis callback's trajectory panels draw TT (the paths of a model's experts)
    from sb3_diskill import DiSkilL
    from tests.sizes import TINY

    model = DiSkilL("MPPolicy", gym.make(TT), seed=0, **TINY)
    ax = plot_trajectories(model, gym.make(TT), contexts[:2], n_samples=2).axes[0]
    assert ax.get_xlabel() == "x (m)" and ax.lines


# ------------------------------------------------------------------------------------------- rendering
def test_render_frame(offscreen_gl):
    env = gym.make(TTH, render_mode="rgb_array", width=160, height=120).unwrapped
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8
    assert frame.std() > 10  # not a blank image
    env.close()

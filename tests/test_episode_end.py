"""``execute`` stops the episodes that have ended (``end_checks``), and nothing it returns changes, bit for bit.

Table tennis episodes end when the ball lands after a hit (or on the floor without one), at about half the horizon.
``BatchRollout.run_to_end`` simulates a batch piece by piece between the checks and continues only the episodes that
have not ended, from the states the piece ended in; where the constraint solver has something to solve at a check
(its warm start is not part of the state), the episode is simulated again from its piece's start instead. Here the
recorded rows, the returns and every info are compared with the whole-horizon simulation byte for byte, on samples
of the shipped TT model (hits, landings, misses), and the stops are shown to happen.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import sb3_diskill_envs  # noqa: F401  (registers the diskill/ envs)
from sb3_diskill_envs.execution import EpisodeRecord
from sb3_diskill_envs.tasks.table_tennis import SERVE_VEL_X, TableTennisEnv

REPO = Path(__file__).resolve().parents[1]
TT_MODEL = REPO / "trained" / "diskill" / "diskill-TableTennis-v0_1" / "diskill-TableTennis-v0.zip"


@pytest.fixture(scope="module")
def tt_samples() -> tuple[np.ndarray, np.ndarray]:
    """48 fresh TT contexts and the shipped Di-SkilL model's parameters for them (expert from the gating,
    parameters from its Gaussian), and 16 small random parameters."""
    from sb3_diskill import DiSkilL

    env = gym.make("diskill/TableTennis-v0", num_threads=1).unwrapped
    contexts = np.asarray(env.sample_contexts(64, np.random.default_rng(3)), dtype=np.float64)
    torch.manual_seed(3)
    params, _ = DiSkilL.load(TT_MODEL, device="cpu").predict(contexts, deterministic=False)
    params = np.asarray(params, dtype=np.float64)
    rng = np.random.default_rng(4)
    params[48:] = np.clip(params[48:] + 0.3 * rng.normal(size=params[48:].shape), -5.0, 5.0)
    return contexts, params


def _tth_samples(tt_samples: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """TT-H contexts with the TT serve's velocity and a faster and a slower one, where valid, and TT's parameters."""
    contexts, params = tt_samples
    env = gym.make("diskill/TableTennisHard-v0", num_threads=1).unwrapped
    rows = []
    for vel_x in (SERVE_VEL_X, SERVE_VEL_X - 0.3, SERVE_VEL_X + 0.3):
        rows.append(np.column_stack([contexts[:, :2], np.full(len(contexts), vel_x), contexts[:, 2:]]))
    tth_contexts = np.concatenate(rows)
    valid = env.contexts_valid(tth_contexts)
    return tth_contexts[valid], np.tile(params, (3, 1))[valid]


@pytest.mark.parametrize("env_id", ["diskill/TableTennis-v0", "diskill/TableTennisHard-v0"])
def test_execute_with_stops_is_bit_identical(env_id, tt_samples):
    contexts, params = tt_samples if env_id == "diskill/TableTennis-v0" else _tth_samples(tt_samples)
    env = gym.make(env_id, num_threads=1).unwrapped
    assert env.end_checks and env.stop_at_end
    ret_stop, infos_stop = env.execute(contexts, params)
    stopped_steps = env._rollout.steps_simulated
    env.stop_at_end = False
    ret_full, infos_full = env.execute(contexts, params)
    full_steps = env._rollout.steps_simulated - stopped_steps

    assert infos_full["executed"].mean() > 0.7 and infos_full["hit_ball"].mean() > 0.3  # hits, landings, misses
    assert ret_stop.tobytes() == ret_full.tobytes()
    assert sorted(infos_stop) == sorted(infos_full)
    for key in infos_full:
        assert np.asarray(infos_stop[key]).tobytes() == np.asarray(infos_full[key]).tobytes(), key
    # the trained samples end at about half the horizon: the stops skip a third of the physics at least
    assert stopped_steps < 0.7 * full_steps


def test_run_to_end_without_ends_equals_run(tt_samples):
    """Checks every 12 physics steps and no episode ever ended: every row equals the unsegmented rollout's, also
    where a contact or a joint limit is active at a check (those episodes are simulated again)."""
    contexts, params = tt_samples
    env = gym.make("diskill/TableTennis-v0", num_threads=1).unwrapped
    contexts, params = contexts[:24], params[:24]
    servo, violation = env._servo_controls(contexts, params)
    keep = violation <= 0
    control = env._hold_for_frame_skip(servo[keep])
    states = env.initial_states(contexts[keep])
    full, trajectory = env._rollout.run(states, control, with_states=True)
    checks = tuple(range(12, control.shape[1], 12))
    at_checks = trajectory[:, np.array(checks) - 1].reshape(-1, trajectory.shape[-1])  # states at the checks
    assert not env._rollout.constraint_free(at_checks).all(), "the case must include checks with constraints"
    assert env._rollout.constraint_free(at_checks).any()

    segmented = env._rollout.run_to_end(states, control, checks, lambda rows: np.zeros(rows.shape[0], dtype=bool))
    assert segmented.tobytes() == full.tobytes()


def test_run_to_end_stops_ended_episodes(tt_samples):
    """Episodes that report an end stop at the first check after it; rows up to the stop equal the full rollout's,
    later rows are NaN; the others run to the horizon."""
    contexts, params = tt_samples
    env = gym.make("diskill/TableTennis-v0", num_threads=1).unwrapped
    servo, violation = env._servo_controls(contexts[:8], params[:8])
    control = env._hold_for_frame_skip(servo[violation <= 0])
    states = env.initial_states(contexts[:8][violation <= 0])
    full = env._rollout.run(states, control)
    batch, nstep = control.shape[:2]
    stop_after = np.where(np.arange(batch) % 2 == 0, 600, nstep)  # even episodes end at row 599

    def ended(rows: np.ndarray) -> np.ndarray:
        return stop_after < rows.shape[1]

    out = env._rollout.run_to_end(states, control, (500, 700, 900), ended)
    even, odd = np.arange(0, batch, 2), np.arange(1, batch, 2)
    assert out[even, :700].tobytes() == full[even, :700].tobytes()
    assert np.isnan(out[even, 700:]).all()
    assert out[odd].tobytes() == full[odd].tobytes()


@pytest.mark.parametrize("checks", [(0, 10), (20, 10), (10, 10), (5, 10**6)])
def test_run_to_end_refuses_bad_checks(checks, tt_samples):
    env = gym.make("diskill/TableTennis-v0", num_threads=1).unwrapped
    states = env.initial_states(tt_samples[0][:2])
    control = np.zeros((2, 100, env.model.nu))
    with pytest.raises(ValueError, match="checks must be increasing physics steps"):
        env._rollout.run_to_end(states, control, checks, lambda rows: np.zeros(rows.shape[0], dtype=bool))


@pytest.mark.parametrize("end_checks", [(350,), (200, 100), (0, 100)])
def test_bad_end_checks_are_refused(end_checks):
    class BadChecks(TableTennisEnv):
        pass

    BadChecks.end_checks = end_checks
    with pytest.raises(ValueError, match="end_checks must"):
        BadChecks()


def test_table_tennis_episodes_ended_on_constructed_contacts():
    """The end is the landing after a hit, else the ball on the floor; a record up to the end row holds it, one
    that stops before does not; NaN rows (episodes stopped earlier) read as no contact."""
    env = gym.make("diskill/TableTennis-v0", num_threads=1).unwrapped
    slices = env._sensors
    sensordata = np.zeros((5, 20, env.model.nsensordata))

    def touch(episode: int, name: str, row: int) -> None:
        sensordata[episode, row, slices[f"ball_{name}_contact"].start] = 1.0

    touch(0, "racket", 5)  # hit at 5, lands on the table at 10
    touch(0, "table", 10)
    touch(1, "floor", 3)  # a miss: on the floor at 3, the racket touched later
    touch(1, "racket", 6)
    touch(2, "racket", 4)  # a hit that has not landed yet
    touch(3, "table", 2)  # the serve's own bounce, not yet hit: not an end
    sensordata[4] = np.nan  # stopped before

    def ended(rows: int) -> list[bool]:
        return env.episodes_ended(EpisodeRecord(sensordata[:, :rows], slices, env.frame_skip)).tolist()

    assert ended(20) == [True, True, False, False, False]
    assert ended(11) == [True, True, False, False, False]
    assert ended(10) == [False, True, False, False, False]
    assert ended(3) == [False, False, False, False, False]
    assert ended(4) == [False, True, False, False, False]

"""The 5-link reacher whose goal switches mid-episode (issue 38): a task that open-loop execution must fail."""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_diskill_envs.tasks.goal_switch import GoalSwitch
from sb3_diskill_envs.tasks.reacher import GOAL_RADIUS, SUCCESS_DISTANCE, Reacher5LEnv

#: Control step of the switch: 1.0 s into the 4 s episode (50 of 200 steps of 0.02 s).
SWITCH_STEP = 50
#: Probability that an episode's goal switches.
SWITCH_PROBABILITY = 0.5


def mirrored_goals(goals: np.ndarray) -> np.ndarray:
    """The switched goals: (x, y) -> (x, -y).

    :param goals: (B, 2)
    :return: (B, 2)
    """
    return goals * np.array([1.0, -1.0])


def open_loop_success_cap(
    probability: float = SWITCH_PROBABILITY, distance: float = SUCCESS_DISTANCE, radius: float = GOAL_RADIUS
) -> float:
    """The highest success rate any open-loop plan can have on :class:`Reacher5LGoalSwitchEnv` (goals uniform on
    the disk).

    An open-loop episode ends at one tip position e whatever the switch, and succeeds if e lies within ``distance``
    of the final goal. Where the goal and its mirror image are at least 2 ``distance`` apart (|y| >= ``distance``)
    no e is near both, so at most the likelier of the two goals is reached; closer to the x axis both can be. With
    p the switch probability and A(a) the fraction of the disk with |y| < a:
    ``cap = max(p, 1 - p) + min(p, 1 - p) A(distance)``, 0.5636 for p = 0.5, 0.05 m and the 0.5 m disk.

    :param probability: p
    :param distance: the success distance (m)
    :param radius: the goal disk's radius (m)
    :return: the cap in [0.5, 1]
    """
    a = min(distance, radius)
    strip = 2.0 * (a * np.sqrt(radius**2 - a**2) + radius**2 * np.arcsin(a / radius)) / (np.pi * radius**2)
    return float(max(probability, 1.0 - probability) + min(probability, 1.0 - probability) * strip)


class Reacher5LGoalSwitchEnv(GoalSwitch, Reacher5LEnv):
    """
    ## Description
    :class:`~sb3_diskill_envs.tasks.reacher.Reacher5LEnv` (the 5-link planar reacher) whose goal switches partway
    through the episode: with probability 0.5, drawn per episode from the env's ``np_random``, the goal is mirrored
    to (x, -y) at 1.0 s (control step 50 of 200). The reward is computed with the goal in effect at the end, and the
    goal marker moves in the simulation at the switch (so frames and videos show it). The arm, its controller, the
    ProDMP and the costs are the 5LR's.

    An open-loop plan (no replanning) has one endpoint for two goals, so its success rate is capped near 50%: at
    0.5636 (:func:`open_loop_success_cap`; above 0.5 by the goals so near the x axis that goal and mirror image are
    both within the success distance of one endpoint). With replanning (``replan=ReplanSchedule(every=50)``,
    :mod:`sb3_diskill_envs.mp.replanning`) the plan observation of a plan that starts at or after the switch holds
    the goal in effect, so the switched goal is observed at the next replanning point and the plans from there on
    can reach it.

    Why the switch at 1.0 s: the 5LR's ProDMP has tau = 1.5 s, so at 1.0 s the first plan is two thirds through its
    movement (an open-loop plan has committed to its endpoint), while a plan that starts at the switch still has
    3 s, twice tau, to reach the new goal and come to rest before the episode ends at 4 s (over the remaining 2 units
    of phase the ProDMP's homogeneous part decays by e^-10 (1 + 10), to 5e-4 of the start mismatch). It is a plan
    start of the natural schedules (every 50 steps: 4 plans; every 25: 8); with a schedule whose plans do not start
    at step 50 the switch is observed at the first plan start after it.

    ## Context space
    As 5LR: ``Box(-0.5, 0.5, (2,), float64)``, the start goal (x, y); valid contexts have norm <= 0.5 (the mirror
    image of a valid goal is valid). ``sample_contexts`` draws uniformly on the disk.

    ## Parameter space
    As 5LR: 30 parameters (5 basis weights and the relative goal per joint; ``num_params=25``: without the goal),
    the Box ``[-10, 10]^P``. With replanning every plan has these parameters; a relative goal stays relative to
    the episode's initial (straight) pose in every plan.

    ## Rewards
    As 5LR: ``-tau_t`` every control step and at the end ``-200 ||p_tip - p_goal|| - 10 sum_i qd_i^2`` with
    p_goal the goal in effect at the end (the switched one if the goal switched). ``info`` holds the 5LR's terms
    and ``goal_switched`` (bool).

    ## Success
    Final tip distance to the goal in effect at the end below 0.05 m.

    ## Episode end
    After 200 control steps of 0.02 s; ``terminated`` is always True (with replanning: after the last plan).
    ``step`` (open loop) and ``execute`` draw each episode's switch from ``np_random`` (seed it with
    ``reset(seed=...)`` for reproducible episodes); with replanning ``start_plans`` (and ``reset``) draw them.

    ## Version history
    - v0: first version.

    :param num_params: 30 (default) or 25, as 5LR
    :param num_threads: simulation threads for ``execute``; ``None`` uses every core
    :param kwargs: options of :class:`~sb3_diskill_envs.mp.mujoco_black_box.MuJoCoBlackBoxEnv`: ``replan``,
        ``render_mode``, ``width``, ``height``, ``camera`` (default ``"top"``)
    """

    switch_step = SWITCH_STEP
    switch_probability = SWITCH_PROBABILITY
    event_steps = (SWITCH_STEP,)

    def __init__(self, num_params: int = 30, num_threads: int | None = None, **kwargs: Any) -> None:
        super().__init__(num_params=num_params, num_threads=num_threads, **kwargs)

    def switched_contexts(self, contexts: np.ndarray) -> np.ndarray:
        """The mirrored goals (:func:`mirrored_goals`)."""
        return mirrored_goals(contexts)

    def boundary_states(self, states: np.ndarray, contexts: np.ndarray) -> np.ndarray:
        """The goal marker at the goal in effect (it has no contact and no mass effect on the arm)."""
        states[:, self._target_adr] = contexts
        return states

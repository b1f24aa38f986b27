"""Box pushing with obstacle whose goal turns mid-episode (issue 38): a second task that open loop must fail."""

from __future__ import annotations

import math

import numpy as np

from sb3_diskill_envs.tasks.box_pushing import BoxPushingObstacleEnv
from sb3_diskill_envs.tasks.box_pushing_rules import SUCCESS_ROTATION
from sb3_diskill_envs.tasks.goal_switch import GoalSwitch

#: Control step of the switch: 0.5 s into the 2 s episode (25 of 100 steps of 0.02 s).
SWITCH_STEP = 25
#: Probability that an episode's goal switches.
SWITCH_PROBABILITY = 0.5
#: The switch turns the goal by this yaw (rad, counter-clockwise about z); its position stays.
GOAL_TURN = np.pi / 2


def turned_goals(contexts: np.ndarray, turn: float = GOAL_TURN) -> np.ndarray:
    """The switched contexts: the goal yaw turned by ``turn`` (modulo 2 pi), goal position and obstacle unchanged.

    Every valid context stays valid: the valid set's conditions (the Box, the obstacle's clearance to the box start
    and to the goal centre) do not involve the yaw except through its Box [0, 2 pi], and the turned yaw lies in
    [0, 2 pi). The map is a bijection of the valid set that keeps both context distributions (the authors' and the
    uniform one: their densities do not depend on the yaw, which is uniform on [0, 2 pi]), so a switched goal is
    distributed as a start goal.

    :param contexts: (B, 5) [goal x, goal y, goal yaw, obstacle x, obstacle y]
    :param turn: the yaw added (rad)
    :return: (B, 5)
    """
    turned = np.array(contexts, dtype=np.float64, copy=True)
    turned[:, 2] = np.mod(turned[:, 2] + turn, 2.0 * np.pi)
    return turned


def open_loop_success_cap(
    probability: float = SWITCH_PROBABILITY, turn: float = GOAL_TURN, rotation: float = SUCCESS_ROTATION
) -> float:
    """The highest success rate any open-loop plan can have on :class:`BoxPushingObstacleGoalSwitchEnv`, for every
    context distribution.

    An open-loop episode ends in one box pose whatever the switch. The rotation angle between two orientations is a
    metric on SO(3), so a final box orientation r has ``angle(r, g) + angle(r, g') >= angle(g, g') = turn`` for the
    goal g and its turned image g' (both at the same position). Success needs ``angle < rotation`` to the final goal,
    so where ``turn >= 2 rotation`` no pose succeeds for both and at most the likelier of the two goals is reached:
    ``cap = max(p, 1 - p)``, 0.5 for p = 0.5, a quarter turn and 0.5 rad. With a smaller turn the orientation halfway
    between g and g' is within ``turn / 2 < rotation`` of both, and the cap is 1.

    :param probability: p, the switch probability
    :param turn: the goal's turn (rad)
    :param rotation: the success rotation (rad)
    :return: the cap in [0.5, 1]
    """
    between = abs(math.remainder(turn, 2.0 * math.pi))  # the rotation angle of the turn, in [0, pi] (exact)
    if between >= 2.0 * rotation:
        return float(max(probability, 1.0 - probability))
    return 1.0


class BoxPushingObstacleGoalSwitchEnv(GoalSwitch, BoxPushingObstacleEnv):
    """
    ## Description
    :class:`~sb3_diskill_envs.tasks.box_pushing.BoxPushingObstacleEnv` (BPO: the Franka Panda pushes a box past an
    obstacle to a goal pose) whose goal turns partway through the episode: with probability 0.5, drawn per episode
    from the env's ``np_random``, the goal yaw is turned by a quarter turn (+pi / 2, modulo 2 pi) at 0.5 s (control
    step 25 of 100); the goal position and the obstacle stay. The reward and the success use the goal in effect at
    the end, and the goal marker turns in the simulation at the switch (so frames and videos show it). The arm, its
    controller, the ProDMP and the costs are BPO's.

    Why the goal turns rather than the box: moving the box mid-episode would teleport it while the rod stands in it,
    and the contact solver would answer the penetration with an explosive impulse; turning the goal changes the
    world as much (an open-loop plan commits to one final pose) and is physically sound. Why a turn rather than a
    shift of the goal position: the turn keeps every valid context valid (:func:`turned_goals`), while a shift such
    as mirroring the goal's x about the Box centre brings the goal within the obstacle's 0.15 m clearance on 8.9% of
    the uniformly drawn contexts; a quarter turn is more than twice the 0.5 rad success rotation, so no final pose
    succeeds for both goals (the cap below), where the mirror leaves a third of the goals within 0.1 m of their
    image (an open-loop cap of 2/3 on the authors' distribution); and it was the most reachable of the candidates
    from the switch (measured below).

    An open-loop plan (no replanning) has one final box pose for two goals, so its success rate is capped at 0.5
    (:func:`open_loop_success_cap`: exactly, for every context distribution). With replanning
    (``replan=ReplanSchedule(every=25)``, :mod:`sb3_diskill_envs.mp.replanning`) the plan observation of a plan that
    starts at or after the switch holds the turned goal, so it is observed at the next replanning point and the
    plans from there on can turn the box to it. Measured on the shipped BBRL and Di-SkilL models of BPO (the
    likeliest expert's mean plan, 400 contexts of the authors' distribution, 190 switched): open loop succeeds on
    0.292 / 0.263 of the episodes (kept goals 0.524 / 0.481, turned goals 0.037 / 0.021); replanning every 25 steps
    with the model's own plan for the observed goal (the ProDMP's phase continues) on 0.338 / 0.297 (turned goals
    0.132 / 0.095): a replanner never trained on a switch, so no bound on what training with replanning reaches.

    Why the switch at 0.5 s: BPO's ProDMP has tau = 1.5 s, so at 0.5 s the first plan is a third through its phase,
    and the pushes have committed. Under those models' mean plans (the successful episodes' medians) the box starts
    to move after about 0.25 s and by 0.5 s has moved 0.11 / 0.12 m (14% / 17% of its path), at 0.6 m/s, and
    turned 0.6 rad of its 1.3 - 1.5 rad; it is at the goal (96% of its path) by 1.5 s. A plan that starts at the
    switch has 1.5 s, one tau, where those pushes take about 1.25 s from rest to the goal. Measured reachability
    (16 contexts; plan 0 the BBRL model's plan for the start goal, from the switch on one plan found by a
    cross-entropy search of 8 x 48 episodes per context, started at the model's plan for the new goal): the turned
    goal is reached on 9 of 16 with the switch at 0.5 s and on 6 of 16 at 1.0 s (the box has then moved 65% of its
    path and its turn is over); at 0.5 s the mirrored goal x, and the mirror with the turn, on 6 of 16 each; the same
    search reaches the unchanged goal on 14 of 16. Step 25 is a plan start of the natural schedule (every 25 steps: 4
    plans); with a schedule whose plans do not start there the switch is observed at the first plan start after it.

    ## Context space
    As BPO: ``Box([0.3, -0.7, 0, 0.3, -0.3], [0.6, 0.45, 2 pi, 0.6, 0.15], (5,), float64)``, the start goal (x, y,
    yaw) and the obstacle (x, y); valid contexts keep the obstacle at least 0.15 m from the box start and the goal
    (the turned goal of a valid context is valid). ``sample_contexts`` follows BPO's ``context_distribution``.

    ## Parameter space
    As BPO: 35 parameters (4 basis weights and the absolute goal per joint; ``num_params=28``: without the goal),
    the Box ``[-10, 10]^P``. With replanning every plan has these parameters.

    ## Rewards
    As BPO (``variant`` included) with the goal in effect at the end (the turned one if the goal switched) in the
    final terms: ``-350 ||p - p_goal|| - 200 (1 / pi) arccos |r . r_goal| (- 50 ||qd_T||)``; the step terms do not
    involve the goal. ``info`` holds BPO's terms (``box_goal_rotation`` to the final goal; ``mode`` is BPO's, the
    goal position being the same) and ``goal_switched`` (bool).

    ## Success
    At the end the box is less than 0.05 m from the goal position and less than 0.5 rad from the orientation in
    effect at the end.

    ## Episode end
    After 100 control steps of 0.02 s; ``terminated`` is always True (with replanning: after the last plan).
    ``step`` (open loop) and ``execute`` draw each episode's switch from ``np_random`` (seed it with
    ``reset(seed=...)`` for reproducible episodes); with replanning ``start_plans`` (and ``reset``) draw them. The
    switch changes only the goal that is scored and observed and the contact-free marker
    (``events_change_physics = False``): the simulation is not split at the switch, so the physics of every episode
    is BPO's bit for bit (a kept episode is BPO's episode), and the marker is turned in the recorded states that
    ``episode_states`` and ``render_episode`` show.

    ## Version history
    - v0: first version.

    :param num_params: 35 (default) or 28, as BPO
    :param context_distribution: ``"authors"`` (default) or ``"uniform"``, as BPO
    :param variant: ``"release"`` (default) or ``"paper"``, BPO's reward
    :param num_threads: simulation threads for ``execute``; ``None`` uses every core
    :param kwargs: options of :class:`~sb3_diskill_envs.mp.mujoco_black_box.MuJoCoBlackBoxEnv`: ``replan``,
        ``render_mode``, ``width``, ``height``, ``camera`` (default ``"overview"``)
    """

    switch_step = SWITCH_STEP
    switch_probability = SWITCH_PROBABILITY
    event_steps = (SWITCH_STEP,)

    def switched_contexts(self, contexts: np.ndarray) -> np.ndarray:
        """The turned goals (:func:`turned_goals`)."""
        return turned_goals(contexts)

    def boundary_states(self, states: np.ndarray, contexts: np.ndarray) -> np.ndarray:
        """The goal marker at the goal in effect (its x, y and yaw joints; it has no contact and no effect on the arm
        or the box). The obstacle's joints are left as simulated."""
        goal = slice(0, 3)
        states[:, self._context_adr[goal]] = contexts[:, goal] - self._context_offset[goal]
        return states

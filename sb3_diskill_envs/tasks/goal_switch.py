"""A goal that switches mid-episode (issue 38): what the goal-switch tasks share.

A goal-switch task draws per episode, from the env's ``np_random``, whether its goal switches at one control step;
from that step on the context in effect is the switched one. The plan observations of the plans that start there
hold it (so a replanning agent can react), and the returns are scored against the goal in effect at the end (the
segmented pipeline's ``plan_contexts(..., horizon)``, :mod:`sb3_diskill_envs.mp.replanning`).
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

#: The info key that says whether an episode's goal switched: (B,) bool.
SWITCH_INFO = "goal_switched"


class GoalSwitch:
    """The per-task hooks of :class:`~sb3_diskill_envs.mp.mujoco_black_box.MuJoCoBlackBoxEnv`'s segmented pipeline
    for a goal that switches with probability :attr:`switch_probability` at control step :attr:`switch_step`.

    A task mixes it in before its MuJoCo env class, sets ``switch_step`` and ``event_steps = (switch_step,)`` and
    implements :meth:`switched_contexts` (and ``boundary_states``, which moves its goal marker).
    """

    #: Control step of the switch.
    switch_step: ClassVar[int]
    #: Probability that an episode's goal switches.
    switch_probability: ClassVar[float] = 0.5
    #: The switch changes what is scored and observed, and a contact-free marker: the physics runs unsplit, exactly
    #: the task's without the switch (MuJoCoBlackBoxEnv.events_change_physics).
    events_change_physics: ClassVar[bool] = False

    def switched_contexts(self, contexts: np.ndarray) -> np.ndarray:
        """The contexts after the switch.

        :param contexts: (B, dc) the start contexts
        :return: (B, dc)
        """
        raise NotImplementedError

    def draw_episodes(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Whether each episode's goal switches: (n,) bool, probability :attr:`switch_probability`."""
        return rng.random(n) < self.switch_probability

    def plan_contexts(self, contexts: np.ndarray, episodes: np.ndarray | None, step: int) -> np.ndarray:
        """The contexts in effect at control step ``step``: the switched ones from :attr:`switch_step` on where the
        goal switches.

        :param contexts: (B, dc) the start contexts
        :param episodes: (B,) bool, :meth:`draw_episodes`' draws (None: no switch)
        :param step: the control step
        :return: (B, dc)
        """
        if episodes is None or step < self.switch_step:
            return contexts
        return np.where(np.asarray(episodes, dtype=bool)[:, None], self.switched_contexts(contexts), contexts)

    def episode_infos(self, episodes: np.ndarray | None, batch: int) -> dict[str, np.ndarray]:
        """``goal_switched``: (batch,) bool."""
        switched = np.zeros(batch, dtype=bool) if episodes is None else np.asarray(episodes, dtype=bool).copy()
        return {SWITCH_INFO: switched}

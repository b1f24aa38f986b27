"""A synthetic, multimodal contextual black-box task: two equally good solutions for every context."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_diskill_envs.mp.black_box import ContextualBlackBoxEnv

__all__ = ["MultimodalBanditEnv"]


class MultimodalBanditEnv(ContextualBlackBoxEnv):
    """
    ## Description

    A contextual bandit with two equally good solutions per context, for fast tests of the Mixture of Experts and
    a ten-second demo. There is no simulator: one ``step`` is one black-box "episode" that maps a context ``c`` and
    a parameter vector ``theta`` directly to a return. The two optimal parameters (the *modes*) move with the
    context,

    ``m_1(c) = (+1.5, 0) + 0.5 c``  and  ``m_2(c) = (-1.5, 0) + 0.5 c``,

    so they are always ``3`` apart. A single Gaussian policy has to commit to one mode (or average them and fail);
    a mixture can represent both.

    The environment follows the black-box interface of this package
    (:class:`~sb3_diskill_envs.mp.black_box.ContextualBlackBoxEnv`): ``reset(options={"context": c})`` sets the
    context, ``step(theta)`` runs one episode, ``sample_contexts`` draws valid contexts without simulating and
    ``execute`` evaluates a batch of (context, parameter) pairs in one vectorised call (``step`` is a batch of
    one through it, so both give identical returns). ``mode_centers`` gives the optimal parameters.

    ## Context space (observation space)

    ``Box(-1, 1, (2,), float64)``; contexts are drawn uniformly.

    ## Parameter space (action space)

    ``Box(-3, 3, (2,), float64)``. The modes always lie inside (``|x| <= 2``, ``|y| <= 0.5``). Parameters outside
    the box are executed as given (the return is defined on all of R^2), not clipped, up to ``|theta_i| <=
    PARAM_LIMIT = 1e10`` (the bound beyond which MuJoCo refuses controls, so every task rejects parameters of such
    size); beyond it an episode is rejected (``executed=False``) with the finite return
    ``-(PARAM_LIMIT + max_i |theta_i|)``, below the return of every executed episode (``> -1.5e10``), where the
    distances would otherwise overflow to ``-inf``. Non-finite parameters or a wrong shape raise ``ValueError``.

    ## Rewards

    With ``d_k = ||theta - m_k(c)||`` and ``d = min_k d_k``, the return is the sum of two terms (both in ``info``):

    - ``reward_distance = -d``: a dense shaping term, pointing towards the nearest mode from everywhere;
    - ``reward_bump = max_k exp(-d_k^2 / (2 w^2)) - 1`` with width ``w = bump_width``: a sharp bump in ``[-1, 0]``.

    The return is ``0`` exactly at either mode (the optimum, equal for both modes) and negative elsewhere, about
    ``-(d + 1)`` far from both (``-2.5`` half-way between the modes).

    ## Episode end

    Every ``step`` is a complete episode: ``terminated=True``, ``truncated=False``; the observation it returns is
    the episode's context (the terminal observation): call ``reset`` for the next context. ``info`` holds
    ``success`` (``d <= success_radius``), ``mode`` (index of the nearest mode, 0 for m_1 and 1 for m_2: the
    task's solution mode; there is no simulation, so it is read off the parameters), ``distance`` (``d``),
    ``reward_distance``, ``reward_bump``, ``trajectory_length`` (``0``: no simulator steps) and ``executed``
    (``False`` only for parameters beyond ``PARAM_LIMIT``, whose other entries are 0).

    ## Arguments

    :param success_radius: An episode is successful when ``theta`` is within this distance of either mode.
    :param bump_width: Width ``w`` of the Gaussian bump around each mode.

    ## Version history

    - v0: initial version.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    #: Number of optimal parameter vectors per context.
    num_modes: int = 2
    #: Labels of ``info["mode"]``: the nearest optimum, m_1(c) (+x) or m_2(c) (-x).
    mode_names: tuple[str, ...] = ("m_1", "m_2")
    #: Centres of the modes at c = 0, shape (num_modes, 2).
    MODE_OFFSETS = np.array([[1.5, 0.0], [-1.5, 0.0]])
    #: Gain of the modes' (linear) dependence on the context.
    CONTEXT_GAIN = 0.5
    CONTEXT_DIM = 2
    PARAM_DIM = 2
    PARAM_BOUND = 3.0
    #: Largest |theta_i| that is executed: MuJoCo's mjMAXVAL, the control bound of the simulated tasks.
    PARAM_LIMIT = 1e10

    def __init__(self, success_radius: float = 0.25, bump_width: float = 0.3) -> None:
        super().__init__()
        if not (np.isfinite(success_radius) and success_radius > 0):
            raise ValueError(f"success_radius must be a positive number, got {success_radius!r}")
        if not (np.isfinite(bump_width) and bump_width > 0):
            raise ValueError(f"bump_width must be a positive number, got {bump_width!r}")
        self.success_radius = float(success_radius)
        self.bump_width = float(bump_width)
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(self.CONTEXT_DIM,), dtype=np.float64)
        self.action_space = spaces.Box(-self.PARAM_BOUND, self.PARAM_BOUND, shape=(self.PARAM_DIM,), dtype=np.float64)

    def sample_contexts(self, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """
        Draw valid contexts without simulating.

        :param n: Number of contexts.
        :param rng: Random generator; ``None`` uses the environment's ``np_random`` (seeded by ``reset(seed=...)``).
        :return: Contexts of shape ``(n, 2)``, uniform in ``[-1, 1]^2``.
        """
        # n and rng are checked (and None replaced by np_random) by the base class's wrapper
        assert rng is not None
        low, high = self.observation_space.low, self.observation_space.high
        return rng.uniform(low, high, size=(int(n), self.CONTEXT_DIM))  # (n, 2)

    def mode_centers(self, contexts: np.ndarray) -> np.ndarray:
        """
        The optimal parameters of every context.

        :param contexts: Contexts of shape ``(B, 2)`` in the context space.
        :return: Mode centres of shape ``(B, num_modes, 2)``; ``[b, k]`` is ``m_k(c_b)``.
        """
        contexts = self._check_contexts(contexts, "contexts")
        return self._mode_centers(contexts)

    def _mode_centers(self, contexts: np.ndarray) -> np.ndarray:
        return self.MODE_OFFSETS[None, :, :] + self.CONTEXT_GAIN * contexts[:, None, :]  # (B, 2, 2)

    def _execute(self, contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """
        Evaluate a validated batch of episodes (called by ``execute`` and ``step``), vectorised.

        :param contexts: Contexts of shape ``(B, 2)``, float64, in the context space.
        :param params: Finite parameters of shape ``(B, 2)``, float64 (executed as given, not clipped, up to
            ``PARAM_LIMIT``).
        :return: Returns of shape ``(B,)`` and a dict of per-episode arrays of shape ``(B,)``: ``success`` (bool),
            ``mode`` (int64), ``distance``, ``reward_distance``, ``reward_bump`` (float64), ``trajectory_length``
            (int64, zeros) and ``executed`` (bool, ``False`` beyond ``PARAM_LIMIT``).
        """
        magnitude = np.abs(params).max(axis=-1)  # (B,)
        executed = magnitude <= self.PARAM_LIMIT  # (B,)
        params = np.where(executed[:, None], params, 0.0)  # rejected rows: placeholders, overwritten below
        centers = self._mode_centers(contexts)  # (B, 2, 2)
        dists = np.linalg.norm(params[:, None, :] - centers, axis=-1)  # (B, 2)
        distance = np.min(dists, axis=-1)  # (B,)
        reward_distance = -distance  # (B,)
        reward_bump = np.max(np.exp(-np.square(dists) / (2.0 * self.bump_width**2)), axis=-1) - 1.0  # (B,)
        returns = reward_distance + reward_bump  # (B,)
        batch = contexts.shape[0]
        infos = {
            "success": distance <= self.success_radius,
            "mode": np.argmin(dists, axis=-1).astype(np.int64),
            "distance": distance,
            "reward_distance": reward_distance,
            "reward_bump": reward_bump,
            "trajectory_length": np.zeros(batch, dtype=np.int64),
            "executed": executed,
        }
        if not np.all(executed):
            for value in infos.values():
                value[~executed] = 0
            returns[~executed] = -(self.PARAM_LIMIT + magnitude[~executed])
        return returns, infos

    def render(self) -> None:
        """This environment does not render."""
        return None

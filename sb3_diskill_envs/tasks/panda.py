"""Franka Emika Panda facts and helpers shared by the Panda tasks (box pushing, mini golf).

The arm model is ``assets/panda.xml``: Franka's published kinematics and joint limits, joint motors with
gear 10 on a normalised action in [-1, 1] plus gravity compensation, the authors' torque mapping.
"""

from __future__ import annotations

import numpy as np

from sb3_diskill_envs.execution import EpisodeRecord
from sb3_diskill_envs.mp.mujoco_black_box import MuJoCoBlackBoxEnv

# Franka's published joint position limits (rad) and velocity limits (rad/s); the position limits are the
# arm's joint ranges in panda.xml and the bounds of the tasks' err(q, qd) terms and validity checks.
PANDA_Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
PANDA_Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
PANDA_QD_MAX = np.array([2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100])
# Joint torque limits (Nm): the joints' actuator force ranges (PD torque plus gravity compensation).
PANDA_TORQUE_LIMIT = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
# Nm per unit of normalised action: the authors' step applies 10 * clip(a, -1, 1) (+ bias force).
PANDA_GEAR = 10.0
# PD gains of the authors' Panda tasks, on the normalised action: a = Kp (q_d - q) + Kd (qd_d - qd).
PANDA_P_GAINS = 0.01 * np.array([120.0, 120.0, 120.0, 120.0, 50.0, 30.0, 10.0])
PANDA_D_GAINS = 0.01 * np.array([10.0, 10.0, 10.0, 10.0, 6.0, 5.0, 3.0])
PANDA_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
ACTION_SENSORS = tuple(f"a{i}" for i in range(1, 8))


def torque_cost(actions: np.ndarray) -> np.ndarray:
    """The per-step action cost tau_t = sum_i (10 a_i)^2 of the authors' Panda tasks.

    The authors' reward uses the action after scaling to Nm (10 * clip(a, -1, 1)), without the gravity
    compensation, so the cost is the squared PD motor torque.

    :param actions: clipped normalised actions, (..., 7)
    :return: (...)
    """
    return np.square(PANDA_GEAR * actions).sum(axis=-1)


def joint_bound_error(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """err(q, qd): summed violation of the joint position and velocity bounds (paper appendix, BPO).

    err = sum_i max(q_i - q_max_i, 0) + max(q_min_i - q_i, 0) + sum_j max(|qd_j| - qd_max_j, 0); the
    appendix writes the position part as |q_i| - |q_i^b| for symmetric bounds, the authors' code uses the
    (asymmetric) interval as here.

    :param qpos: joint positions, (..., 7)
    :param qvel: joint velocities, (..., 7)
    :return: (...) >= 0
    """
    pos = np.maximum(qpos - PANDA_Q_MAX, 0.0) + np.maximum(PANDA_Q_MIN - qpos, 0.0)
    vel = np.maximum(np.abs(qvel) - PANDA_QD_MAX, 0.0)
    return pos.sum(axis=-1) + vel.sum(axis=-1)


def quat_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """arccos |q1 . q2| of unit quaternions: half the rotation angle between them, in [0, pi / 2].

    :param q1: (..., 4)
    :param q2: (..., 4), broadcast against ``q1``
    :return: (...)
    """
    dot = np.abs(np.sum(q1 * q2, axis=-1))
    return np.arccos(np.clip(dot, 0.0, 1.0))


def yaw_quat(yaw: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) of rotations by ``yaw`` about the world z axis.

    :param yaw: (...)
    :return: (..., 4)
    """
    yaw = np.asarray(yaw, dtype=np.float64)
    zeros = np.zeros_like(yaw)
    return np.stack([np.cos(0.5 * yaw), zeros, zeros, np.sin(0.5 * yaw)], axis=-1)


class PandaBlackBoxEnv(MuJoCoBlackBoxEnv):
    """Base of the black-box Panda tasks (box pushing, mini golf): the arm of ``panda.xml`` tracked with the
    authors' PD gains (:data:`PANDA_P_GAINS`, :data:`PANDA_D_GAINS`), seen from the MJCF camera ``overview``.

    A task declares the rest of :class:`~sb3_diskill_envs.mp.mujoco_black_box.MuJoCoBlackBoxEnv`'s attributes.
    """

    render_camera = "overview"
    p_gains = PANDA_P_GAINS
    d_gains = PANDA_D_GAINS

    def action_costs(self, record: EpisodeRecord) -> np.ndarray:
        """tau_t of :func:`torque_cost` for each control step, averaged over its physics steps: (B, T)."""
        return record.per_control_step_mean(torque_cost(record.physics(*ACTION_SENSORS)))

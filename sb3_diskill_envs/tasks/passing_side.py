"""The side on which an object passes an obstacle: the solution-mode label of BPO and MG (docs/DIVERSITY.md)."""

from __future__ import annotations

import numpy as np


def passing_side(path: np.ndarray, goal: np.ndarray, obstacle: np.ndarray) -> np.ndarray:
    """The side on which a moving object (BPO's box, MG's ball) passes an obstacle, per episode.

    With ``d = goal - start`` (start = the path's first point) and ``v = obstacle - p*`` at the object's closest
    approach ``p*`` to the obstacle centre (first such row), ``s = d_x v_y - d_y v_x``: ``s < 0`` means the
    obstacle lies to the right of the direction of travel, i.e. the object passes it on the left (label 0);
    ``s > 0`` on the right (label 1). ``s = 0`` (object and obstacle centres on a line parallel to ``d`` at the
    closest approach, e.g. an object that never moves) gets 0.

    :param path: the object's centre (x, y) at every control step, (B, T + 1, 2)
    :param goal: goal centre (x, y), (B, 2)
    :param obstacle: obstacle centre (x, y), (B, 2)
    :return: labels (B,) int64 in {0, 1}
    """
    path, goal, obstacle = (np.asarray(a, dtype=np.float64) for a in (path, goal, obstacle))
    if path.ndim != 3 or path.shape[2] != 2 or path.shape[1] < 1:
        raise ValueError(f"path must have shape (B, T + 1, 2), got {path.shape}")
    batch = path.shape[0]
    if goal.shape != (batch, 2) or obstacle.shape != (batch, 2):
        raise ValueError(f"goal and obstacle must have shape ({batch}, 2), got {goal.shape} and {obstacle.shape}")
    to_obstacle = obstacle[:, None] - path  # (B, T + 1, 2)
    closest = np.einsum("btk,btk->bt", to_obstacle, to_obstacle).argmin(axis=1)  # (B,)
    v = to_obstacle[np.arange(batch), closest]  # (B, 2)
    d = goal - path[:, 0]  # (B, 2)
    side = d[:, 0] * v[:, 1] - d[:, 1] * v[:, 0]  # (B,) > 0: obstacle on the left of the travel direction
    return (side > 0.0).astype(np.int64)

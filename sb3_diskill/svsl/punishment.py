"""Punishments of SVSL for contexts outside the valid context region (Di-SkilL paper, appendix, "SVSL").

SVSL's per-expert context distributions are Gaussians, so they sample contexts the environment cannot set.
Such contexts are not executed; their episode gets the return ``R_c(c) = -scale * d_c^2`` with ``d_c`` the
distance of ``c`` to the valid region (``scale = 20`` on table tennis, as proposed by Celik et al.). A punishment
is any callable mapping invalid contexts (B, dc) to returns (B,) <= 0; the algorithm calls it only on the contexts
that the env's ``contexts_valid`` rejects. All classes here are picklable (they are saved with the model), and
each registers a plain-JSON description (:func:`~sb3_diskill.saving.codec.register_kind`), so that a model holding
one loads with ``safe=True``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_diskill.saving.codec import Spec, register_kind

__all__ = ["BallDistancePunishment", "BoxDistancePunishment", "NearestValidPunishment"]


class _DistancePunishment:
    """``-scale * d(c)^2`` for a distance ``d`` to the valid region defined by the subclass."""

    def __init__(self, scale: float = 20.0) -> None:
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be a positive number, got {scale!r}")
        self.scale = float(scale)

    def distance(self, contexts: np.ndarray) -> np.ndarray:
        """Distance of every context (B, dc) to the valid region: (B,), 0 inside."""
        raise NotImplementedError

    def __call__(self, contexts: np.ndarray) -> np.ndarray:
        """The punishment ``-scale * d^2`` of every context (B, dc): (B,)."""
        return -self.scale * np.square(self.distance(np.asarray(contexts, dtype=np.float64)))


class BoxDistancePunishment(_DistancePunishment):
    """Euclidean distance to the Box ``[low, high]``: ``d = ||c - clip(c, low, high)||``.

    :param low: lower bounds (dc,)
    :param high: upper bounds (dc,)
    :param scale: the factor of ``d^2`` (20 in the paper)
    """

    def __init__(self, low: np.ndarray, high: np.ndarray, scale: float = 20.0) -> None:
        super().__init__(scale)
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        if self.low.shape != self.high.shape or self.low.ndim != 1 or not np.all(self.low <= self.high):
            raise ValueError(f"low and high must be (dc,) arrays with low <= high, got {self.low} and {self.high}")

    def distance(self, contexts: np.ndarray) -> np.ndarray:
        return np.linalg.norm(contexts - np.clip(contexts, self.low, self.high), axis=-1)  # (B,)


class BallDistancePunishment(_DistancePunishment):
    """Euclidean distance to the ball ``||c - center|| <= radius`` (e.g. the 5-link reacher's disk of goals).

    :param radius: radius of the valid ball
    :param center: its centre (dc,), or None for the origin
    :param scale: the factor of ``d^2``
    """

    def __init__(self, radius: float, center: np.ndarray | None = None, scale: float = 20.0) -> None:
        super().__init__(scale)
        if not (np.isfinite(radius) and radius >= 0):
            raise ValueError(f"radius must be a non-negative number, got {radius!r}")
        self.radius = float(radius)
        self.center = None if center is None else np.asarray(center, dtype=np.float64)

    def distance(self, contexts: np.ndarray) -> np.ndarray:
        offset = contexts if self.center is None else contexts - self.center
        return np.maximum(np.linalg.norm(offset, axis=-1) - self.radius, 0.0)  # (B,)


class NearestValidPunishment(_DistancePunishment):
    """Distance to the nearest of a reference batch of valid contexts (any valid region, approximately).

    For a context outside the valid region this over-estimates the true distance by at most the covering radius
    of the reference batch; use it when the valid set is not a Box or a ball (e.g. a disk of goals without an
    exposed radius, or table tennis hard's servable combinations).

    :param reference_contexts: valid contexts (N, dc), e.g. drawn with the env's ``sample_contexts``
    :param scale: the factor of ``d^2``
    :param chunk_size: contexts per chunk of the (chunk, N) distance matrix
    """

    def __init__(self, reference_contexts: np.ndarray, scale: float = 20.0, chunk_size: int = 1024) -> None:
        super().__init__(scale)
        reference = np.asarray(reference_contexts, dtype=np.float64)
        if reference.ndim != 2 or reference.shape[0] < 1:
            raise ValueError(f"reference_contexts must have shape (N, dc) with N >= 1, got {reference.shape}")
        self.reference_contexts = reference
        self.chunk_size = int(chunk_size)

    def distance(self, contexts: np.ndarray) -> np.ndarray:
        ref = self.reference_contexts
        ref_sq = np.square(ref).sum(-1)  # (N,)
        out = np.empty(contexts.shape[0])
        for start in range(0, contexts.shape[0], self.chunk_size):
            c = contexts[start : start + self.chunk_size]  # (b, dc)
            sq = np.square(c).sum(-1)[:, None] - 2.0 * c @ ref.T + ref_sq  # (b, N)
            out[start : start + len(c)] = np.sqrt(np.maximum(sq.min(axis=1), 0.0))
        return out  # (B,)


# ------------------------------------------------------------------------------------- plain-JSON descriptions
# The kind names are written into the model files: never rename them.
def _describe_box(punishment: BoxDistancePunishment, _: Any) -> dict[str, Any]:
    return {"low": punishment.low.tolist(), "high": punishment.high.tolist(), "scale": punishment.scale}


def _rebuild_box(spec: Spec) -> BoxDistancePunishment:
    return BoxDistancePunishment(spec.float_array("low"), spec.float_array("high"), spec.number("scale"))


def _describe_ball(punishment: BallDistancePunishment, _: Any) -> dict[str, Any]:
    center = None if punishment.center is None else punishment.center.tolist()
    return {"radius": punishment.radius, "center": center, "scale": punishment.scale}


def _rebuild_ball(spec: Spec) -> BallDistancePunishment:
    center = None if spec.get("center") is None else spec.float_array("center")
    return BallDistancePunishment(spec.number("radius"), center, spec.number("scale"))


def _describe_nearest(punishment: NearestValidPunishment, _: Any) -> dict[str, Any]:
    return {
        "reference_contexts": punishment.reference_contexts.tolist(),
        "scale": punishment.scale,
        "chunk_size": punishment.chunk_size,
    }


def _rebuild_nearest(spec: Spec) -> NearestValidPunishment:
    reference = spec.float_array("reference_contexts")
    chunk = spec.integer("chunk_size")
    return NearestValidPunishment(reference, spec.number("scale"), chunk)


register_kind("BoxDistancePunishment", BoxDistancePunishment, _describe_box, _rebuild_box)
register_kind("BallDistancePunishment", BallDistancePunishment, _describe_ball, _rebuild_ball)
register_kind("NearestValidPunishment", NearestValidPunishment, _describe_nearest, _rebuild_nearest)

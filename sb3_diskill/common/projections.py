"""The old home of :class:`~sb3_diskill.moe.projections.TrustRegionProjection`, kept as an alias.

Models saved before the maths moved to :mod:`sb3_diskill.moe` pickle their projection as
``sb3_diskill.common.projections.TrustRegionProjection`` (SB3 pickles the algorithm's attributes), so the
shipped models in ``trained/`` and the campaign's checkpoints load through this name.
"""

from sb3_diskill.moe.projections import TrustRegionProjection

__all__ = ["TrustRegionProjection"]

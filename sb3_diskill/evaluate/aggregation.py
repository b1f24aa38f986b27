"""The aggregation of many seeds (paper Sec. 5, "IQM with a 95% stratified bootstrap confidence interval", Agarwal
et al. 2021): per (algorithm, task, checkpoint) the interquartile mean over seeds, with percentile bootstrap CIs
from :func:`rliable.library.get_interval_estimates` (runs resampled within each task: with one task per estimate
this is the stratified bootstrap).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

__all__ = ["iqm", "iqm_interval_estimates", "rliable_available"]


def iqm(scores: np.ndarray) -> np.ndarray:
    """Interquartile mean over runs (axis 0), per checkpoint: rliable's ``aggregate_iqm`` (25% trimmed mean).

    :param scores: (n_runs, T)
    :return: (T,)
    """
    from rliable import metrics  # heavy (~1.6 s, scipy): not for the evaluate CLI's start

    scores = np.asarray(scores, dtype=np.float64)
    return np.array([metrics.aggregate_iqm(scores[:, t]) for t in range(scores.shape[1])])


_RLIABLE_LIBRARY: list[Any] = []  # [rliable.library or None], filled on first use


def _rliable_library() -> Any | None:
    """``rliable.library``, or None where it cannot be imported (warns once).

    rliable 1.2's bootstrap needs ``arch`` < 8 (arch 8 dropped the ``random_state`` argument rliable
    passes), and arch 7 does not import with pandas >= 3 (``deprecate_kwarg``): it needs pandas < 3.
    """
    if not _RLIABLE_LIBRARY:
        try:
            from rliable import library  # may fail (arch under pandas 3); heavy (~4 s)

            _RLIABLE_LIBRARY.append(library)
        except Exception as error:  # noqa: BLE001  (ImportError, or arch's TypeError under pandas 3)
            warnings.warn(
                f"rliable.library cannot be imported ({type(error).__name__}: {error}); using the same stratified "
                "percentile bootstrap in numpy instead (rliable 1.2 needs arch<8, and arch 7 needs pandas<3)",
                stacklevel=3,
            )
            _RLIABLE_LIBRARY.append(None)
    return _RLIABLE_LIBRARY[0]


def rliable_available() -> bool:
    """Whether ``rliable.library`` imports here (else the bootstrap runs in numpy; see :func:`_rliable_library`)."""
    return _rliable_library() is not None


def _numpy_interval_estimates(
    scores: np.ndarray, reps: int, confidence: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Percentile bootstrap of the IQM over runs, vectorised (rliable's method for one task)."""
    from scipy.stats import trim_mean  # heavy (~2 s): not for the evaluate CLI's start

    n_runs = scores.shape[0]
    idx = rng.integers(0, n_runs, size=(reps, n_runs))  # (reps, n_runs)
    boot = trim_mean(scores[idx], proportiontocut=0.25, axis=1)  # (reps, T)
    tail = 100 * (1 - confidence) / 2
    return iqm(scores), np.percentile(boot, [tail, 100 - tail], axis=0)  # (T,), (2, T)


def iqm_interval_estimates(
    score_dict: dict[str, np.ndarray],
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
    backend: str = "auto",
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """IQM over runs with stratified bootstrap confidence intervals, per checkpoint.

    Uses ``rliable.library.get_interval_estimates`` with ``rliable.metrics.aggregate_iqm`` (percentile
    method); each entry is one task, so the strata are that task's runs. rliable draws its resamples from
    numpy's global generator: it is seeded from ``seed`` and restored afterwards.

    :param score_dict: name -> scores (n_runs, T) (T checkpoints; T may differ between names)
    :param reps: bootstrap replications (rliable's default is 50000; 2000 gives CI ends to about 1% of
        the IQM's spread)
    :param confidence: size of the confidence interval
    :param seed: seed of the bootstrap
    :param backend: ``"rliable"``, ``"numpy"`` (the same bootstrap, vectorised) or ``"auto"`` (rliable
        if it imports)
    :return: (point estimates name -> (T,), intervals name -> (2, T) lower and upper)
    """
    if backend not in ("auto", "rliable", "numpy"):
        raise ValueError(f"backend must be 'auto', 'rliable' or 'numpy', got {backend!r}")
    scores = {name: np.asarray(s, dtype=np.float64) for name, s in score_dict.items()}
    for name, s in scores.items():
        if s.ndim != 2 or s.shape[0] < 1 or s.shape[1] < 1:
            raise ValueError(f"score_dict[{name!r}] must have shape (n_runs, T), got {s.shape}")
    library = None if backend == "numpy" else _rliable_library()
    if library is None and backend == "rliable":
        raise ImportError("rliable.library cannot be imported (rliable 1.2 needs arch<8, and arch 7 needs pandas<3)")
    if library is None:
        rng = np.random.default_rng(seed)
        results = {name: _numpy_interval_estimates(s, reps, confidence, rng) for name, s in scores.items()}
        return {k: v[0] for k, v in results.items()}, {k: v[1] for k, v in results.items()}

    from scipy.stats import trim_mean  # heavy (~2 s): not for the evaluate CLI's start

    def per_checkpoint_iqm(s: np.ndarray) -> np.ndarray:  # (n_runs, 1, T) -> (T,)
        # = [rliable.metrics.aggregate_iqm(s[..., t]) for t in range(T)], one vectorised call per resample
        return trim_mean(s.reshape(-1, s.shape[-1]), proportiontocut=0.25, axis=0)

    state = np.random.get_state()
    np.random.seed(seed)
    try:
        point, interval = library.get_interval_estimates(
            {name: s[:, None, :] for name, s in scores.items()},
            per_checkpoint_iqm,
            reps=reps,
            confidence_interval_size=confidence,
        )
    finally:
        np.random.set_state(state)
    return {k: np.asarray(v) for k, v in point.items()}, {k: np.asarray(v) for k, v in interval.items()}

"""Tests of the energy-based per-expert context distribution pi(c|o) (paper Eq. 6)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch as th

from sb3_diskill.moe.context_dist import EnergyContextDistribution

K, DC = 3, 2


@pytest.fixture
def ebm() -> EnergyContextDistribution:
    th.manual_seed(0)
    return EnergyContextDistribution(K, DC, context_low=[-1.0, 0.0], context_high=[1.0, 2.0])


def test_shapes_and_normalisation_over_batch(ebm):
    contexts = th.rand(50, DC) * th.tensor([2.0, 2.0]) - th.tensor([1.0, 0.0])  # (N, dc)
    energies = ebm.energies(contexts)
    log_probs = ebm.log_probs(contexts)
    assert energies.shape == (K, 50) and log_probs.shape == (K, 50)
    th.testing.assert_close(th.logsumexp(log_probs, dim=1), th.zeros(K), atol=1e-6, rtol=0)
    th.testing.assert_close(log_probs.exp().sum(dim=1), th.ones(K), atol=1e-6, rtol=0)
    # the experts' energies differ at initialisation (independent orthogonal init)
    assert not th.allclose(energies[0], energies[1])
    # numpy float64 input is converted to the module's dtype
    th.testing.assert_close(ebm.log_probs(contexts.double().numpy()), log_probs)


def test_several_batches_are_normalised_separately(ebm):
    contexts = th.rand(4, 10, DC)  # (B, N, dc)
    log_probs = ebm.log_probs(contexts)
    assert log_probs.shape == (K, 4, 10)
    for b in range(4):
        th.testing.assert_close(log_probs[:, b], ebm.log_probs(contexts[b]))


def test_reference_batch_normaliser(ebm):
    reference = th.rand(30, DC)  # (R, dc)
    full = ebm.log_probs(reference)  # (K, R)
    th.testing.assert_close(ebm.log_probs(reference, reference_contexts=reference), full)
    # a single context gets the weight it has as a member of the reference batch, not probability one
    single = ebm.log_probs(reference[7:8], reference_contexts=reference)  # (K, 1)
    th.testing.assert_close(single[:, 0], full[:, 7])
    assert th.all(single < 0)
    with pytest.raises(ValueError, match="reference_contexts"):
        ebm.log_probs(reference, reference_contexts=th.rand(2, 5, DC))


def test_context_normalisation_with_bounds():
    th.manual_seed(3)
    bounded = EnergyContextDistribution(K, DC, context_low=[0.0, -5.0], context_high=[10.0, 5.0])
    raw = EnergyContextDistribution(K, DC)
    raw.energy_net.load_state_dict(bounded.energy_net.state_dict())
    contexts = th.tensor([[0.0, -5.0], [10.0, 5.0], [5.0, 0.0], [2.5, 1.0]])
    normalised = th.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0], [-0.5, 0.2]])
    th.testing.assert_close(bounded.energies(contexts), raw.energies(normalised))


def test_log_probs_invariant_to_constant_energy_shift(ebm):
    contexts = th.rand(40, DC)
    log_probs = ebm.log_probs(contexts)
    energies = ebm.energies(contexts)
    with th.no_grad():
        ebm.energy_net.biases[-1].add_(th.tensor([3.0, -7.0, 100.0]).reshape(K, 1, 1))  # a constant per expert
    th.testing.assert_close(ebm.energies(contexts), energies + th.tensor([[3.0], [-7.0], [100.0]]))
    th.testing.assert_close(ebm.log_probs(contexts), log_probs, atol=1e-5, rtol=1e-5)


def _chi_square_statistic(counts: np.ndarray, expected: np.ndarray) -> float:
    return float(np.sum((counts - expected) ** 2 / expected))


def test_sampling_frequencies_match_weights():
    probs = th.tensor(
        [
            [0.05, 0.10, 0.15, 0.20, 0.25, 0.25],
            [0.50, 0.10, 0.10, 0.10, 0.10, 0.10],
            [1 / 6] * 6,
        ],
        dtype=th.float64,
    )  # (K, N)
    log_probs = probs.log() + 4.0  # unnormalised log-weights are accepted
    n = 20_000
    generator = th.Generator().manual_seed(1234)
    idx = EnergyContextDistribution.sample(log_probs, n, generator=generator)
    assert idx.shape == (3, n) and idx.dtype == th.long
    assert int(idx.min()) >= 0 and int(idx.max()) < 6
    # reproducible under the same generator seed
    th.testing.assert_close(idx, EnergyContextDistribution.sample(log_probs, n, th.Generator().manual_seed(1234)))
    try:
        from scipy.stats import chisquare
    except ImportError:  # pragma: no cover - scipy is optional
        chisquare = None
    critical_value_df5_p001 = 20.515  # chi-square(df=5) quantile at 1 - 0.001
    for k in range(3):
        counts = np.bincount(idx[k].numpy(), minlength=6)
        expected = probs[k].numpy() * n
        statistic = _chi_square_statistic(counts, expected)
        assert statistic < critical_value_df5_p001, (k, counts, expected)
        if chisquare is not None:
            assert chisquare(counts, expected).pvalue > 1e-3


def test_sample_validates_inputs():
    with pytest.raises(ValueError, match=r"\(K, N\)"):
        EnergyContextDistribution.sample(th.zeros(5), 3)
    with pytest.raises(ValueError, match="n must be"):
        EnergyContextDistribution.sample(th.zeros(2, 5), 0)


def test_entropy_matches_hand_computation(ebm):
    log_probs = th.log(th.tensor([[0.5, 0.25, 0.25, 0.0], [0.25, 0.25, 0.25, 0.25]]))  # includes log(0) = -inf
    entropy = EnergyContextDistribution.entropy(log_probs)
    th.testing.assert_close(entropy, th.tensor([1.5 * math.log(2.0), math.log(4.0)]))
    # on the model's own distributions, against numpy
    contexts = th.rand(25, DC)
    log_probs = ebm.log_probs(contexts)
    p = log_probs.detach().exp().numpy()
    expected = -(p * np.log(p)).sum(axis=1)
    th.testing.assert_close(ebm.entropy(log_probs), th.as_tensor(expected, dtype=th.float32), rtol=1e-5, atol=1e-5)
    # differentiable, finite gradients even with a zero-probability entry
    logits = th.tensor([[0.0, 1.0, -float("inf")]], requires_grad=True)
    EnergyContextDistribution.entropy(th.log_softmax(logits, dim=-1)).sum().backward()
    assert th.all(th.isfinite(logits.grad[:, :2]))


def test_bad_context_shape(ebm):
    with pytest.raises(ValueError, match=r"contexts must have shape \(N, 2\)"):
        ebm.log_probs(th.rand(10, 3))
    with pytest.raises(ValueError, match="together"):
        EnergyContextDistribution(K, DC, context_low=[0.0, 0.0])

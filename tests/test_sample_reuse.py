"""Off-policy reuse of past iterations' samples (issue 37, ``sb3_diskill.moe.sample_reuse``): M = 0 is the paper's
update bit for bit, the weights on hand-checked cases, the bounded buffer, save/load and resume."""

from __future__ import annotations

import io
import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_diskill import BBRL, DiSkilL
from sb3_diskill.diskill.context_objective import ContextObjective
from sb3_diskill.evaluate.checkpoints import read_checkpoint, write_checkpoint
from sb3_diskill.moe import gaussian, sample_reuse
from sb3_diskill.moe.updates import normalize_per_expert
from tests.sizes import BANDIT, assert_same_state, per_iteration, policy_state, tiny_model

pytestmark = pytest.mark.filterwarnings("ignore::sb3_diskill.common.black_box_algorithm.PaperSettingsWarning")

REUSING = ("diskill", "lindiskill", "bbrl")


def assert_same_buffer(a: th.Tensor, b: th.Tensor) -> None:
    th.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True)


# ----------------------------------------------------------------------------------------- M = 0: the paper's update
@pytest.mark.parametrize("name", REUSING)
def test_defaults_are_the_update_without_the_arguments_bit_for_bit(name):
    runs = []
    for kwargs in ({}, {"reuse_iterations": 0, "reuse_weight_clip": sample_reuse.DEFAULT_WEIGHT_CLIP}):
        model = tiny_model(name, **kwargs)
        th.manual_seed(3)
        model.learn(3 * per_iteration(name))
        runs.append(model)
    assert_same_state(policy_state(runs[0]), policy_state(runs[1]))
    assert runs[0]._rng.bit_generator.state == runs[1]._rng.bit_generator.state
    assert "reuse_buffer" not in runs[0]._get_torch_save_params()[1]  # files without reuse are written as before
    assert "reuse_buffer" in runs[0]._excluded_save_params()
    assert not any(key.startswith("reuse") for key in runs[0]._train_stats)


# --------------------------------------------------------------------------------------------- weights by hand
def test_a_sample_of_the_current_policy_weighs_one_and_a_distant_one_is_truncated():
    chol = th.eye(2, dtype=th.float64)
    theta = th.zeros(2, dtype=th.float64)
    log_current = gaussian.log_prob(theta, th.zeros(2, dtype=th.float64), chol)
    log_distant = gaussian.log_prob(theta, th.full((2,), 5.0, dtype=th.float64), chol)  # b = N(5, I), rho = e^25
    w = sample_reuse.truncated_weights(th.stack([log_current, log_current]), th.stack([log_current, log_distant]), 2.0)
    assert w.tolist() == [1.0, 2.0]  # exactly 1; truncated at c_max = 2 (untruncated: e^25)
    # the other way round: pi_old far from b gives a weight near 0, never above c_max
    w = sample_reuse.truncated_weights(log_distant[None], log_current[None], 2.0)
    assert math.isclose(w.item(), math.exp(-25.0))


def test_reuse_weights_fresh_ones_then_truncated_then_self_normalised():
    n, clip = 2, 1.5
    log_b = th.zeros(1, 3, dtype=th.float64)
    log_target = th.log(th.tensor([[0.5, 1.0, 10.0]], dtype=th.float64))  # rho = 0.5, 1, 10 -> 0.5, 1, 1.5
    weights = sample_reuse.reuse_weights(n, log_target, log_b, clip)
    raw = th.tensor([[1.0, 1.0, 0.5, 1.0, 1.5]], dtype=th.float64)  # the two fresh samples: exactly 1
    th.testing.assert_close(weights, raw * 5 / raw.sum(), rtol=0, atol=1e-15)
    assert math.isclose(weights.sum().item(), 5.0)  # each expert's weights sum to its sample count
    # all samples from the current policy: every weight exactly 1
    same = sample_reuse.reuse_weights(4, th.full((3, 8), -1.25), th.full((3, 8), -1.25), clip)
    assert same.shape == (3, 12) and bool((same == 1).all())


def test_no_kept_sample_holds_more_than_c_max_over_n_plus_c_max_of_an_expert():
    n, clip = 5, 1.0
    log_target = th.tensor([[50.0, -50.0, -50.0]])  # one kept sample far more likely now than under b
    weights = sample_reuse.reuse_weights(n, log_target, th.zeros(1, 3), clip)
    share = weights[0, n] / weights.sum()
    assert share.item() <= clip / (n + clip) + 1e-7
    assert weights[0, n].item() == pytest.approx(weights[0, 0].item())  # c_max = 1: never above a fresh sample


def test_weighted_standardize_with_unit_weights_is_normalize_per_expert():
    values = th.randn(3, 7, generator=th.Generator().manual_seed(0), dtype=th.float64)
    th.testing.assert_close(
        sample_reuse.weighted_standardize(values, th.ones_like(values)), normalize_per_expert(values)
    )
    weights = sample_reuse.self_normalize(th.rand(3, 7, generator=th.Generator().manual_seed(1), dtype=th.float64))
    standardized = sample_reuse.weighted_standardize(values, weights)
    th.testing.assert_close((weights * standardized).sum(dim=1), th.zeros(3, dtype=th.float64), atol=1e-12, rtol=0)


# ------------------------------------------------------------------------------------------- the bounded buffer
def test_the_buffer_holds_at_most_m_iterations_newest_first():
    buffer = sample_reuse.empty_buffer(2, 3, 4, 2, 5)
    assert sample_reuse.filled_iterations(buffer) == 0
    for k in range(5):
        value = th.full((3, 4), float(k), dtype=th.float64)
        buffer = sample_reuse.push(buffer, th.zeros(3, 4, 2), th.ones(3, 4, 5), value, value - 1, value - 2)
        assert buffer.shape == (2, 3, 4, 2 + 5 + 3)
        assert sample_reuse.filled_iterations(buffer) == min(k + 1, 2)
    kept = sample_reuse.replay(buffer, 2, th.zeros((), dtype=th.float32))
    assert kept.contexts.shape == (3, 8, 2) and kept.params.shape == (3, 8, 5) and kept.returns.dtype == th.float32
    assert kept.returns[0].tolist() == [4.0] * 4 + [3.0] * 4  # the newest iteration first
    assert kept.log_b_theta[0, 0].item() == 3.0 and kept.log_b_context[0, 0].item() == 2.0
    assert sample_reuse.push(sample_reuse.empty_buffer(0, 3, 4, 2, 5), *kept[:2], *kept[2:]).numel() == 0


@pytest.mark.parametrize("name", REUSING)
def test_a_short_learn_with_m_2_keeps_the_last_two_iterations(name):
    model = tiny_model(name, reuse_iterations=2)
    th.manual_seed(0)
    model.learn(4 * per_iteration(name))
    groups, samples = model.reuse_buffer.shape[1:3]
    assert model.reuse_buffer.shape[0] == 2 and sample_reuse.filled_iterations(model.reuse_buffer) == 2
    # the newest row is the last iteration's samples, in execution order
    np.testing.assert_array_equal(model.reuse_buffer[0, :, :, -3].reshape(-1).numpy(), model._last_returns)
    stats = model._train_stats
    assert stats["reuse_samples"] == 2 * samples and 0 < stats["reuse_ess"] <= 3 * samples + 1e-9
    assert model._skipped_updates == 0
    assert all(bool(th.isfinite(v).all()) for v in model.policy.state_dict().values() if v.is_floating_point())
    assert groups == (1 if name == "bbrl" else 3)


def test_the_weights_enter_both_expert_backends_alike():
    states = []
    for backend in ("fused", "autograd"):
        model = tiny_model("bbrl", reuse_iterations=2, expert_update_backend=backend)
        th.manual_seed(0)
        model.learn(3 * per_iteration("bbrl"))
        states.append(policy_state(model))
    for key in states[0]:
        th.testing.assert_close(states[0][key], states[1][key], rtol=1e-6, atol=1e-8, msg=key)


# ------------------------------------------------------------------------------------------------- arguments
@pytest.mark.parametrize("cls", [DiSkilL, BBRL])
@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"reuse_iterations": -1}, "reuse_iterations"),
        ({"reuse_iterations": 1.5}, "reuse_iterations"),
        ({"reuse_iterations": True}, "reuse_iterations"),
        ({"reuse_weight_clip": 0.0}, "reuse_weight_clip"),
        ({"reuse_weight_clip": float("inf")}, "reuse_weight_clip"),
        ({"reuse_weight_clip": float("nan")}, "reuse_weight_clip"),
    ],
)
def test_bad_arguments_are_refused_by_name(cls, kwargs, named):
    with pytest.raises(ValueError, match=named):
        cls("MPPolicy", BANDIT, **kwargs)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"gating_normalization": "expert_samples"},
        {"context_ratio_normalization": "expert_samples"},
    ],
)
def test_diskill_refuses_reuse_with_what_it_cannot_weight(kwargs):
    (name,) = kwargs
    with pytest.raises(ValueError, match=rf"reuse_iterations.*{name}|{name}.*reuse_iterations"):
        DiSkilL("MPPolicy", BANDIT, reuse_iterations=1, **kwargs)
    DiSkilL("MPPolicy", BANDIT, **kwargs, _init_setup_model=False)  # fine without reuse


# ------------------------------------------------------------------------------------------------ save and load
@pytest.mark.parametrize("name", REUSING)
def test_save_load_keeps_the_buffer_and_training_goes_on_as_uninterrupted(name, tmp_path):
    model = tiny_model(name, reuse_iterations=2)
    th.manual_seed(1)
    model.learn(3 * per_iteration(name))
    model.save(tmp_path / "model.zip")
    for safe in (False, True):
        loaded = type(model).load(tmp_path / "model.zip", env=gym.make(BANDIT), safe=safe)
        assert loaded.reuse_iterations == 2 and loaded.reuse_weight_clip == model.reuse_weight_clip
        assert_same_buffer(loaded.reuse_buffer, model.reuse_buffer)
    for run in (model, loaded):
        th.manual_seed(7)
        run.learn(2 * per_iteration(name), reset_num_timesteps=False)
    assert_same_state(policy_state(loaded), policy_state(model))
    assert_same_buffer(loaded.reuse_buffer, model.reuse_buffer)


def test_the_evaluate_checkpoint_keeps_the_buffer(tmp_path):
    model = tiny_model("diskill", reuse_iterations=3)
    model.learn(2 * per_iteration("diskill"))
    write_checkpoint(tmp_path / "checkpoint.zip", model, {"num_timesteps": model.num_timesteps})
    model_bytes, _ = read_checkpoint(tmp_path / "checkpoint.zip")
    loaded = DiSkilL.load(io.BytesIO(model_bytes), safe=True)
    assert sample_reuse.filled_iterations(loaded.reuse_buffer) == 2
    assert_same_buffer(loaded.reuse_buffer, model.reuse_buffer)


def test_an_interrupted_iteration_leaves_the_buffer_as_before(tmp_path):
    model = tiny_model("bbrl", reuse_iterations=2)
    model.learn(per_iteration("bbrl"))
    before = model.reuse_buffer.clone()

    def interrupt(locals_, globals_):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        model.learn(per_iteration("bbrl"), callback=interrupt, reset_num_timesteps=False)
    assert_same_buffer(model.reuse_buffer, before)


# ---------------------------------------------------------------------------------- the weights inside the models
def _fresh_batch(model):
    """One sampled batch of the model with made-up returns (nothing executed, nothing updated)."""
    batch = model._sample_batch()
    batch = batch[1] if isinstance(batch, tuple) else batch  # BBRL also returns the env's contexts
    returns = th.randn(batch.contexts.shape[:2], generator=th.Generator().manual_seed(2), dtype=batch.params.dtype)
    return batch.with_returns(returns)


@pytest.mark.parametrize("name", ["diskill", "lindiskill"])
def test_kept_samples_of_the_current_policy_weigh_one_in_diskill(name):
    """The iteration's own samples, kept and read back before any update, get weight 1: pi_old(c|o) of a kept
    context (over the env batch) and pi_old(theta|c,o) match the behaviour densities stored with it."""
    model = tiny_model(name, reuse_iterations=1)
    th.manual_seed(0)
    model.learn(per_iteration(name))
    batch = _fresh_batch(model)
    first = model._reuse_terms(batch)  # the behaviour densities of the fresh samples
    model._push_samples(batch, first.log_b_theta, first.log_b_context)
    terms = model._reuse_terms(batch)  # the same samples fresh and kept
    th.testing.assert_close(terms.weights, th.ones_like(terms.weights), rtol=0, atol=1e-5)
    n = batch.samples_per_group
    th.testing.assert_close(terms.batch.contexts[:, n:], batch.contexts, rtol=0, atol=0)
    th.testing.assert_close(
        terms.log_gating_samples.reshape(3, 3, 2, n)[:, :, 1],
        batch.log_gating_samples.reshape(3, 3, n),
        rtol=0,
        atol=1e-5,
    )


@pytest.mark.parametrize(("clip", "kept_weight"), [(1.0, 1.0), (3.0, 3.0)])
def test_kept_samples_of_a_distant_policy_are_truncated_in_diskill(clip, kept_weight):
    model = tiny_model("diskill", reuse_iterations=1, reuse_weight_clip=clip)
    th.manual_seed(0)
    model.learn(per_iteration("diskill"))
    batch = _fresh_batch(model)
    model.reuse_buffer[..., -2] = -1e3  # log b(theta|c,o): the kept samples were very unlikely under their behaviour
    terms = model._reuse_terms(batch)
    n = batch.samples_per_group
    raw = th.cat([th.ones(3, n), th.full((3, n), kept_weight)], dim=1).to(terms.weights)
    th.testing.assert_close(terms.weights, raw * (2 * n) / raw.sum(dim=1, keepdim=True), rtol=0, atol=1e-12)


def test_kept_samples_of_the_current_policy_weigh_one_in_bbrl():
    model = tiny_model("bbrl", reuse_iterations=1)
    th.manual_seed(0)
    model.learn(per_iteration("bbrl"))
    batch = _fresh_batch(model)
    _, _, log_b_theta, _ = model._reuse_terms(batch)
    model._push_samples(batch, log_b_theta)  # M = 1: replaces the learned iteration's samples
    combined, advantages, _, stats = model._reuse_terms(batch)
    n = batch.samples_per_group
    assert stats["reuse_samples"] == n and stats["reuse_ess"] == pytest.approx(2 * n)  # all weights 1
    th.testing.assert_close(combined.contexts[:, n:], batch.contexts, rtol=0, atol=0)
    th.testing.assert_close(advantages[:, :n], advantages[:, n:], rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------- the weighted context objective
def _objective(weights, idx, num_batch, generator):
    k, n = idx.shape
    return ContextObjective(
        idx,
        th.randn(k, n, generator=generator, dtype=th.float64),
        -th.rand(k, n, generator=generator, dtype=th.float64) - 3.0,
        th.randn(k, num_batch, generator=generator, dtype=th.float64).log_softmax(dim=0),
        0.01,
        0.5,
        0.2,
        "env_batch",
        weights=weights,
    )


def test_the_weighted_context_objective_with_unit_weights_is_the_papers():
    generator = th.Generator().manual_seed(0)
    idx = th.randint(0, 20, (3, 6), generator=generator)
    plain = _objective(None, idx, 20, generator)
    weighted = ContextObjective(**{**plain.__dict__, "weights": th.ones(3, 6, dtype=th.float64)})
    energies = th.randn(3, 20, generator=generator, dtype=th.float64)
    for a, b in zip(plain.loss_and_grad(energies), weighted.loss_and_grad(energies), strict=True):
        th.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_the_weighted_context_gradient_is_the_autograd_one_with_kept_columns():
    generator = th.Generator().manual_seed(1)
    num_batch, kept = 20, 4
    fresh = th.randint(0, num_batch, (3, 5), generator=generator)
    columns = num_batch + th.arange(3 * kept).reshape(3, kept)
    idx = th.cat([fresh, columns], dim=1)
    weights = sample_reuse.self_normalize(th.rand(3, 9, generator=generator, dtype=th.float64) + 0.1)
    objective = _objective(weights, idx, num_batch, generator)
    energies = th.randn(3, num_batch + 3 * kept, generator=generator, dtype=th.float64, requires_grad=True)
    loss, grad, entropy = objective.loss_and_grad(energies.detach())
    # the reference, written out: Eq. 8 with the normaliser over the batch's columns and weighted samples
    log_z = th.logsumexp(energies[:, :num_batch], dim=1, keepdim=True)
    log_ctx = energies[:, :num_batch] - log_z
    ratio = th.exp(energies.gather(1, idx) - log_z - objective.log_p_old)
    reward = objective.reward
    surrogate = (weights * th.min(ratio * reward, ratio.clamp(0.8, 1.2) * reward)).mean(dim=1)
    probs = log_ctx.exp()
    reference_entropy = -(probs * log_ctx).sum(dim=1)
    gating = (probs * objective.gating_term).sum(dim=1)
    reference = -(surrogate + 0.5 * reference_entropy + (0.5 - 0.01) * gating).sum()
    reference.backward()
    th.testing.assert_close(loss, reference.detach(), rtol=1e-12, atol=1e-12)
    th.testing.assert_close(grad, energies.grad, rtol=1e-10, atol=1e-12)
    th.testing.assert_close(entropy, reference_entropy.detach(), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="env_batch"):
        ContextObjective(**{**objective.__dict__, "ratio_normalization": "expert_samples"})


def test_diskill_with_reuse_fused_and_autograd_context_updates_agree():
    """Whole runs: the experts and critics, and pi(c|o) over a batch (the energies' output bias is compared through
    it: its gradient is exactly zero, where autograd leaves rounding noise that Adam makes into steps,
    tests/test_energy_backprop.py)."""
    states, log_probs = [], []
    contexts = th.as_tensor(np.random.default_rng(0).uniform(-1, 1, size=(64, 2)))
    for backend in ("fused", "autograd"):
        model = tiny_model("diskill", reuse_iterations=2, context_update_backend=backend)
        th.manual_seed(0)
        model.learn(3 * per_iteration("diskill"))
        states.append({k: v for k, v in policy_state(model).items() if not k.startswith("context_dist")})
        log_probs.append(model.policy.batch_log_context_probs(contexts).detach())
    for key in states[0]:
        th.testing.assert_close(states[0][key], states[1][key], rtol=1e-4, atol=1e-6, msg=key)
    th.testing.assert_close(log_probs[0], log_probs[1], rtol=1e-4, atol=1e-4)


def test_a_changed_m_resizes_the_buffer_keeping_the_newest_iterations(tmp_path):
    model = tiny_model("bbrl", reuse_iterations=3)
    model.learn(3 * per_iteration("bbrl"))
    model.save(tmp_path / "model.zip")
    loaded = BBRL.load(tmp_path / "model.zip", env=gym.make(BANDIT), reuse_iterations=1)
    newest = model.reuse_buffer[:1].clone()
    assert_same_buffer(sample_reuse.resize(loaded.reuse_buffer, 1), newest)
    loaded.learn(per_iteration("bbrl"), reset_num_timesteps=False)
    assert loaded.reuse_buffer.shape[0] == 1 and loaded._train_stats["reuse_samples"] == per_iteration("bbrl")
    grown = sample_reuse.resize(newest, 3)
    assert grown.shape[0] == 3 and sample_reuse.filled_iterations(grown) == 1
    model = tiny_model("bbrl")  # M = 0, then switched on
    model.reuse_iterations = 2
    model.learn(2 * per_iteration("bbrl"))
    assert sample_reuse.filled_iterations(model.reuse_buffer) == 2

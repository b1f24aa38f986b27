"""The fused context update (closed-form backward, EnergyBackprop + ContextObjective) against autograd, the reference.

Losses and gradients agree within 1e-5 relative (per tensor, to its largest entry), and so do the updated parameters
(relative to the largest parameter) and the updated log pi(c|o), for every option of the context update, in float32
and float64, on small and paper-sized batches. Parameters are compared as one vector because Adam divides by the
gradient's running scale: where a bias's gradient is near zero, rounding differences become steps of up to the
learning rate, which is small against the parameters but not against that bias. The output layer's bias is the
exception by design: its gradient is exactly zero (pi(c|o) does not change with a constant offset of phi_o), where
autograd leaves rounding noise; its effect, the normalised log pi(c|o), is compared instead.
"""

from __future__ import annotations

import copy

import pytest
import torch as th

from sb3_diskill import DiSkilL
from sb3_diskill.diskill.context_objective import ContextObjective
from sb3_diskill.diskill.diskill import sampled_log_context_probs
from sb3_diskill.moe.energy_backprop import EnergyBackprop, supports_energy_backprop
from sb3_diskill.moe.networks import BatchedMLP
from tests.sizes import TINY

BANDIT = "diskill/MultimodalBandit-v0"
RTOL = 1e-5


def assert_rel_close(actual: th.Tensor, expected: th.Tensor, rtol: float = RTOL) -> None:
    """max |actual - expected| <= rtol * max |expected| (the tensor's scale, so near-zero entries do not decide)."""
    scale = expected.abs().max().clamp_min(th.finfo(expected.dtype).tiny)
    err = (actual - expected).abs().max()
    assert err <= rtol * scale, f"max abs error {err:.3e} > {rtol:g} x scale {scale:.3e}"


def energy_net(dtype: th.dtype, hidden: list[int], k: int = 4, dc: int = 3, seed: int = 0) -> BatchedMLP:
    th.manual_seed(seed)
    # gain 1 on the output (not the release's 0.01) so that every layer's gradient is far from rounding noise
    return BatchedMLP(k, dc, 1, hidden, activation="tanh", output_gain=1.0).to(dtype)


@pytest.mark.parametrize("dtype", [th.float32, th.float64])
@pytest.mark.parametrize("hidden", [[16, 16], [8], []])
def test_energies_and_gradients_equal_autograd(dtype, hidden):
    net = energy_net(dtype, hidden)
    x = th.rand(200, 3, dtype=dtype) * 2 - 1
    grad_e = th.randn(4, 200, dtype=dtype)
    grad_e -= grad_e.mean(dim=1, keepdim=True)  # as dL/dphi is: it sums to zero over the batch (shift invariance)
    backprop = EnergyBackprop(net, x)
    fused = backprop.energies().clone()
    reference = net(x).squeeze(-1)  # (K, N)
    assert_rel_close(fused, reference, 1e-6 if dtype == th.float32 else 1e-12)

    backprop.backward(grad_e)
    fused_grads = [p.grad.clone() for p in net.parameters()]
    net.zero_grad(set_to_none=True)
    (net(x).squeeze(-1) * grad_e).sum().backward()
    tol = RTOL if dtype == th.float32 else 1e-10
    for name, a, b in zip([n for n, _ in net.named_parameters()], fused_grads, net.parameters(), strict=True):
        if name == f"biases.{net.num_layers - 1}":
            assert th.equal(a, th.zeros_like(a))  # exact zero; autograd's is a rounding residue of sum(grad_e) = 0
            assert b.grad.abs().max() <= 1e-4 * grad_e.abs().sum(dim=1).max()
        else:
            assert a.shape == b.shape
            assert_rel_close(a, b.grad, tol)


def test_rejects_what_it_does_not_compute():
    relu = BatchedMLP(2, 3, 1, [8], activation="relu")
    assert not supports_energy_backprop(relu)
    with pytest.raises(ValueError, match="tanh"):
        EnergyBackprop(relu, th.zeros(5, 3))
    with pytest.raises(ValueError, match=r"inputs must have shape \(N, 3\)"):
        EnergyBackprop(energy_net(th.float32, [8]), th.zeros(5, 2))
    with pytest.raises(ValueError, match="context_update_backend"):
        DiSkilL("MPPolicy", BANDIT, context_update_backend="numpy", **TINY)


def autograd_loss(energies: th.Tensor, objective: ContextObjective) -> th.Tensor:
    """Eq. 8 written with autograd, as DiSkilL's reference path computes it."""
    log_ctx = energies.log_softmax(dim=1)
    log_p = sampled_log_context_probs(log_ctx, objective.idx, objective.ratio_normalization)
    ratio = th.exp(log_p - objective.log_p_old)
    clip = objective.clip_range
    surrogate = th.min(ratio * objective.reward, th.clamp(ratio, 1 - clip, 1 + clip) * objective.reward).mean(dim=1)
    probs = log_ctx.exp()
    entropy = -(probs * log_ctx).sum(dim=1)
    gating = (probs * objective.gating_term).sum(dim=1)
    return -(surrogate + objective.beta * entropy + (objective.beta - objective.alpha) * gating).sum()


@pytest.mark.parametrize("dtype", [th.float32, th.float64])
@pytest.mark.parametrize("normalization", ["env_batch", "expert_samples"])
@pytest.mark.parametrize("curriculum", [True, False])
def test_objective_loss_and_gradient_equal_autograd(dtype, normalization, curriculum):
    gen = th.Generator().manual_seed(1)
    k, big_n, n = 5, 300, 40
    old = th.randn(k, big_n, generator=gen, dtype=dtype)
    energies = old + 0.3 * th.randn(k, big_n, generator=gen, dtype=dtype)  # ratios on both sides of the clip range
    idx = th.randint(big_n, (k, n), generator=gen)
    gating = old.log_softmax(dim=1).log_softmax(dim=0) if curriculum else th.zeros(k, big_n, dtype=dtype)
    objective = ContextObjective(
        idx=idx,
        reward=th.randn(k, n, generator=gen, dtype=dtype),
        log_p_old=sampled_log_context_probs(old.log_softmax(dim=1), idx, normalization),
        gating_term=gating,
        alpha=0.01,
        beta=8.0,
        clip_range=0.2,
        ratio_normalization=normalization,
    )
    loss, grad, entropy = objective.loss_and_grad(energies)
    leaf = energies.clone().requires_grad_(True)
    reference = autograd_loss(leaf, objective)
    reference.backward()
    tol = RTOL if dtype == th.float32 else 1e-12
    assert_rel_close(loss, reference.detach(), tol)
    assert_rel_close(grad, leaf.grad, tol)
    log_ctx = energies.log_softmax(dim=1)
    assert_rel_close(entropy, -(log_ctx.exp() * log_ctx).sum(dim=1), tol)
    clipped = (objective.log_p_old - sampled_log_context_probs(log_ctx, idx, normalization)).abs() > 0.2
    assert bool(clipped.any()) and bool((~clipped).any())  # both branches of the clip were exercised


def capture_context_update(model: DiSkilL) -> tuple:
    """Run one iteration and keep the arguments of its context update and the state before it."""
    captured = {}
    update = model._context_update

    def keep(*args):
        captured["args"] = args
        captured["state"] = copy.deepcopy(model.policy.context_dist.state_dict())
        captured["optimizer"] = copy.deepcopy(model.policy.context_optimizer.state_dict())
        captured["history"] = model.return_history.clone()
        return update(*args)

    model._context_update = keep
    per_iteration = model.num_experts * model.samples_per_expert
    model.learn(2 * per_iteration)  # the second iteration's update: the Adam moments are not fresh
    model._context_update = update
    return captured


OUTPUT_BIAS = "energy_net.biases.2"  # the [16, 16] networks' output layer


def run_context_update(model: DiSkilL, captured: dict, backend: str) -> tuple[dict, th.Tensor, th.Tensor]:
    """One context update from the captured state, in the energy networks' current dtype.

    :return: its statistics, the moved parameters as one float64 vector (all but the output bias, which must not
        move) and log pi(c|o) over the env batch after the update (K, N)
    """
    context_dist = model.policy.context_dist
    context_dist.load_state_dict(captured["state"])  # copy_ casts to the parameters' dtype
    model.policy.context_optimizer.load_state_dict(copy.deepcopy(captured["optimizer"]))  # Adam casts its state too
    model.return_history = captured["history"].clone()
    model.context_update_backend = backend
    stats = model._context_update(*captured["args"])
    output_bias = context_dist.energy_net.biases[-1]
    if backend == "fused":  # its gradient is exactly zero: Adam leaves it where it was
        assert th.equal(output_bias, captured["state"][OUTPUT_BIAS].to(output_bias.dtype))
    moved = th.cat([p.detach().flatten().double() for p in context_dist.parameters() if p is not output_bias])
    (batch,) = captured["args"]  # the iteration's DiSkilLBatch
    log_probs = context_dist.log_probs(batch.env_contexts).detach().double()  # (K, N) over the env batch
    return stats, moved, log_probs


def assert_backends_agree(model: DiSkilL) -> None:
    """The fused update against autograd's: in float64 directly; in float32 against autograd in float64 (the oracle),
    and at least as close to it as float32 autograd is (float32 autograd is the noisier one where the update is
    ill-conditioned: a near-uniform pi(c|o) with beta = 2000 puts its entropy gradient at rounding level)."""
    captured = capture_context_update(model)
    before = th.cat([p.flatten().double() for k, p in captured["state"].items() if k.startswith("energy_net.")])
    before = before[: -captured["state"][OUTPUT_BIAS].numel()]  # parameters in order, the output bias last
    stats_f, moved_f, log_probs_f = run_context_update(model, captured, "fused")
    dtype = next(model.policy.context_dist.parameters()).dtype
    if dtype == th.float32:
        _, moved_a32, _ = run_context_update(model, captured, "autograd")
        model.policy.context_dist.double()  # the oracle: the same update in float64
    stats_a, moved_a, log_probs_a = run_context_update(model, captured, "autograd")
    assert moved_f.shape == before.shape and (moved_f - before).abs().max() > 100 * (moved_f - moved_a).abs().max()
    assert_rel_close(moved_f, moved_a)
    assert_rel_close(log_probs_f, log_probs_a)
    if dtype == th.float32:
        error, reference_error = (moved_f - moved_a).abs().max(), (moved_a32 - moved_a).abs().max()
        assert error <= reference_error + 1e-6 * moved_a.abs().max(), (error, reference_error)
    for key in ("context_loss", "context_entropy", "context_reward_mean", "context_baseline_mean"):
        assert abs(stats_f[key] - stats_a[key]) <= RTOL * max(abs(stats_a[key]), 1e-8), key
    # the KL is a small difference of log-probabilities: it agrees to their rounding, not to its own size
    assert abs(stats_f["context_kl"] - stats_a["context_kl"]) <= RTOL * log_probs_a.abs().max().item()


SMALL = {**TINY, "context_hidden_sizes": [16, 16], "context_epochs": 20, "context_batch_size": 256}


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"context_ratio_normalization": "expert_samples"},
        {"gating_normalization": "expert_samples"},
        {"curriculum": False, "beta": 2000.0},
        {"policy_kwargs": {"context_dtype": th.float64}},
        {"policy_kwargs": {"context_dtype": th.float64}, "context_ratio_normalization": "expert_samples"},
    ],
    ids=["default", "ratio-expert-samples", "gating-expert-samples", "no-curriculum", "float64", "float64-ratio"],
)
def test_fused_context_update_equals_autograd_small(options):
    model = DiSkilL("MPPolicy", BANDIT, seed=3, **{**SMALL, **options})
    assert model._fused_context_update()
    assert_backends_agree(model)


#: the paper's context update (K = 10, [16, 16], 5000 contexts, 100 epochs) on TINY's experts and critics
PAPER = {
    **TINY,
    "num_experts": 10,
    "samples_per_expert": 50,
    "context_batch_size": 5000,
    "num_reference_contexts": 5000,
    "context_hidden_sizes": [16, 16],
    "context_epochs": 100,
}


def test_fused_context_update_equals_autograd_paper_sized():
    """K = 10 energy networks [16, 16] on 5000 contexts, 100 epochs (the paper's context update), float32."""
    assert_backends_agree(DiSkilL("MPPolicy", BANDIT, seed=0, **PAPER))


@pytest.mark.slow
@pytest.mark.parametrize(
    "options",
    [
        {"context_ratio_normalization": "expert_samples", "gating_normalization": "expert_samples"},
        {"curriculum": False, "beta": 2000.0},
        {"policy_kwargs": {"context_dtype": th.float64}},
    ],
    ids=["release-normalizations", "no-curriculum", "float64"],
)
def test_fused_context_update_equals_autograd_paper_sized_options(options):
    assert_backends_agree(DiSkilL("MPPolicy", BANDIT, seed=0, **{**PAPER, **options}))


def test_auto_backend_falls_back_to_autograd_for_other_activations():
    model = DiSkilL("MPPolicy", BANDIT, seed=0, **{**TINY, "context_activation": "relu"})
    assert not model._fused_context_update()
    model.learn(48)  # trains on the autograd path
    model.context_update_backend = "fused"
    with pytest.raises(ValueError, match='context_update_backend="fused" needs tanh'):
        model._fused_context_update()

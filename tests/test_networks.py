"""Tests of the batched MLP, the box normaliser and the per-expert critics built from them."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch as th
from torch import nn

from sb3_diskill.moe.critics import ExpertCritics
from sb3_diskill.moe.networks import BatchedMLP, BoxNormalizer, Tanh, get_activation_class


def _member_as_sequential(net: BatchedMLP, k: int) -> nn.Sequential:
    """An ordinary nn.Sequential with the weights of member k copied in."""
    layers: list[nn.Module] = []
    for layer, (weight, bias) in enumerate(zip(net.weights, net.biases, strict=True)):
        linear = nn.Linear(weight.shape[1], weight.shape[2])
        with th.no_grad():
            linear.weight.copy_(weight[k].T)
            linear.bias.copy_(bias[k, 0])
        layers.append(linear)
        if layer < net.num_layers - 1:
            layers.append(net.activation_class())
    return nn.Sequential(*layers)


@pytest.mark.parametrize("activation", ["tanh", "relu", "elu", "leaky_relu", nn.SiLU])
@pytest.mark.parametrize("hidden_sizes", [(), (8,), (16, 8)])
def test_equals_separate_sequential_mlps(activation, hidden_sizes):
    th.manual_seed(0)
    num_members, in_dim, out_dim, n = 4, 3, 2, 7
    net = BatchedMLP(num_members, in_dim, out_dim, hidden_sizes, activation=activation)
    with th.no_grad():  # non-zero biases so that they are tested too
        for bias in net.biases:
            bias.normal_()
    x_per_member = th.randn(num_members, n, in_dim)  # (K, n, in)
    x_shared = th.randn(n, in_dim)  # (n, in)
    out_per_member = net(x_per_member)
    out_shared = net(x_shared)
    assert out_per_member.shape == (num_members, n, out_dim)
    assert out_shared.shape == (num_members, n, out_dim)
    for k in range(num_members):
        seq = _member_as_sequential(net, k)
        th.testing.assert_close(out_per_member[k], seq(x_per_member[k]), rtol=1e-5, atol=1e-6)
        th.testing.assert_close(out_shared[k], seq(x_shared), rtol=1e-5, atol=1e-6)


def test_tanh_equals_torch_tanh_in_value_and_gradient():
    assert get_activation_class("tanh") is Tanh
    x = th.cat([th.linspace(-30.0, 30.0, 100_001), th.tensor([0.0, -0.0, 1e-30, float("inf"), -float("inf")])])
    th.testing.assert_close(Tanh()(x), th.tanh(x), rtol=0, atol=2.5e-7)  # float32 rounding of 2 sigmoid(2x) - 1
    assert Tanh()(x).abs().max() <= 1 and th.isnan(Tanh()(th.tensor([float("nan")]))).all()
    xd = th.linspace(-8.0, 8.0, 2001, dtype=th.float64, requires_grad=True)
    y = Tanh()(xd)
    th.testing.assert_close(y, th.tanh(xd), rtol=0, atol=1e-15)
    (grad,) = th.autograd.grad(y.sum(), xd)
    th.testing.assert_close(grad, 1 - th.tanh(xd.detach()) ** 2, rtol=0, atol=1e-15)
    assert th.autograd.gradcheck(Tanh(), (th.randn(5, 3, dtype=th.float64, requires_grad=True),))


def test_linear_map_without_hidden_layers():
    net = BatchedMLP(3, 4, 2, hidden_sizes=[])
    assert net.num_layers == 1
    assert net.weights[0].shape == (3, 4, 2)
    x = th.randn(5, 4)
    th.testing.assert_close(net(x), th.matmul(x, net.weights[0]) + net.biases[0])


def test_initialisation_orthogonal_independent_zero_bias():
    th.manual_seed(1)
    net = BatchedMLP(5, 6, 3, hidden_sizes=(6, 10), output_gain=0.01, hidden_gain=math.sqrt(2))
    for layer, weight in enumerate(net.weights):
        gain = 0.01 if layer == net.num_layers - 1 else math.sqrt(2)
        for k in range(net.num_members):
            w = weight[k].detach()  # (in, out)
            # orthogonal_ gives orthonormal rows or columns (whichever is fewer), times the gain
            gram = w.T @ w if w.shape[0] >= w.shape[1] else w @ w.T
            th.testing.assert_close(gram, gain**2 * th.eye(gram.shape[0]), rtol=1e-4, atol=1e-5)
        # members differ from each other
        for k in range(1, net.num_members):
            assert not th.allclose(weight[0], weight[k])
    for bias in net.biases:
        assert th.count_nonzero(bias) == 0
    # ... hence so do their outputs
    out = net(th.randn(4, 6))
    assert not th.allclose(out[0], out[1])


def test_gradients_flow_to_every_member_and_double_precision():
    net = BatchedMLP(3, 2, 1, (4,)).double()
    out = net(th.randn(3, 5, 2, dtype=th.float64))
    assert out.dtype == th.float64
    out.sum().backward()
    for p in net.parameters():
        assert p.grad is not None
        assert th.all(p.grad.abs().sum(dim=tuple(range(1, p.ndim))) > 0)  # every member gets a gradient


def test_bad_inputs():
    net = BatchedMLP(2, 3, 1, (4,))
    with pytest.raises(ValueError, match=r"\(2, n, 3\)"):
        net(th.randn(3, 5, 3))  # wrong number of members
    with pytest.raises(ValueError, match="x must have shape"):
        net(th.randn(5, 4))  # wrong input dim
    with pytest.raises(ValueError, match="x must have shape"):
        net(th.randn(3))
    with pytest.raises(ValueError, match="Unknown activation"):
        BatchedMLP(2, 3, 1, (4,), activation="swishy")
    with pytest.raises(TypeError):
        get_activation_class(3)
    with pytest.raises(ValueError, match="num_members"):
        BatchedMLP(0, 3, 1, (4,))
    with pytest.raises(ValueError, match="hidden_sizes"):
        BatchedMLP(2, 3, 1, (0,))


def test_box_normalizer():
    norm = BoxNormalizer(2, low=[-1.0, 0.0], high=[3.0, 0.5])
    x = th.tensor([[-1.0, 0.0], [3.0, 0.5], [1.0, 0.25], [5.0, 1.0]])
    expected = th.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0], [2.0, 3.0]])  # outside the box: not clipped
    th.testing.assert_close(norm(x), expected)
    assert "shift" in norm.state_dict() and "scale" in norm.state_dict()
    identity = BoxNormalizer(2)
    th.testing.assert_close(identity(x), x)
    with pytest.raises(ValueError, match="together"):
        BoxNormalizer(2, low=[0.0, 0.0])
    with pytest.raises(ValueError, match="high > low"):
        BoxNormalizer(2, low=[0.0, 1.0], high=[1.0, 1.0])
    with pytest.raises(ValueError, match="finite"):
        BoxNormalizer(2, low=[0.0, -np.inf], high=[1.0, 1.0])
    with pytest.raises(ValueError, match="finite"):
        BoxNormalizer(2, low=[0.0, np.nan], high=[1.0, 1.0])
    # unbounded on both sides: that dimension passes unchanged (a replanning env's joint observations)
    half = BoxNormalizer(2, low=[-1.0, -np.inf], high=[3.0, np.inf])
    th.testing.assert_close(half(x), th.stack([expected[:, 0], x[:, 1]], dim=1))


# ---------------------------------------------------------------------------------------------------- ExpertCritics
# (the critics are one BatchedMLP with a context normaliser; their tests live here)


def test_critics_shapes_and_single_expert():
    critics = ExpertCritics(3, 2, hidden_sizes=(8, 8), context_low=[-1.0, -1.0], context_high=[1.0, 1.0])
    assert critics(th.rand(3, 10, 2)).shape == (3, 10)
    assert critics(th.rand(10, 2)).shape == (3, 10)  # one batch shared by all critics
    single = ExpertCritics(1, 4, hidden_sizes=(8,))
    values = single(np.random.default_rng(0).normal(size=(1, 6, 4)))  # numpy float64 input is converted
    assert values.shape == (1, 6) and values.dtype == th.float32
    assert single.loss(th.zeros(1, 6, 4), th.zeros(1, 6)).ndim == 0
    with pytest.raises(ValueError, match=r"contexts must have shape \(3, n, 2\)"):
        critics(th.rand(2, 10, 2))
    with pytest.raises(ValueError, match="returns must have shape"):
        critics.loss(th.rand(3, 10, 2), th.rand(3, 9))


@pytest.mark.parametrize("num_experts", [1, 2])
def test_critics_fit_simple_functions(num_experts):
    th.manual_seed(0)
    low, high = th.tensor([0.0, -2.0]), th.tensor([4.0, 2.0])
    critics = ExpertCritics(num_experts, 2, hidden_sizes=(32, 32), context_low=low, context_high=high)
    contexts = low + (high - low) * th.rand(num_experts, 256, 2)  # (K, n, dc)
    functions = [lambda c: th.sin(c[:, 0]) + 0.5 * c[:, 1], lambda c: c[:, 0] * c[:, 1] / 4.0]  # one per expert
    targets = th.stack([functions[k](contexts[k]) for k in range(num_experts)]) * 5.0 - 3.0  # (K, n)
    optimizer = th.optim.Adam(critics.parameters(), lr=1e-2)
    initial = critics.loss(contexts, targets).item()
    for _ in range(300):
        optimizer.zero_grad()
        loss = critics.loss(contexts, targets)
        loss.backward()
        optimizer.step()
    final = critics.loss(contexts, targets).item()
    assert final < 0.05 * targets.var().item() and final < 0.01 * initial, (initial, final)
    th.testing.assert_close(critics.loss(contexts, targets), ((critics(contexts) - targets) ** 2).mean())

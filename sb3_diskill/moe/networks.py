"""Batched neural network building blocks shared by the Di-SkilL components.

Every per-expert quantity of the Mixture of Experts (expert means, context energies, critics) is a small MLP,
one per expert. :class:`BatchedMLP` evaluates the K members in one batched pass (``torch.matmul`` over a stacked
weight tensor) instead of a Python loop over the experts. :class:`BoxNormalizer` maps a bounded context space onto
``[-1, 1]`` before it enters such a network.
"""

from __future__ import annotations

from collections.abc import Sequence
from math import sqrt
from typing import Any

import numpy as np
import torch as th
from torch import nn

__all__ = ["ACTIVATIONS", "BatchedMLP", "BoxNormalizer", "Tanh", "get_activation_class"]


class _SigmoidTanh(th.autograd.Function):
    """tanh(x) = 2 sigmoid(2x) - 1 forward, tanh's own backward ``grad * (1 - y^2)``."""

    @staticmethod
    def forward(ctx: Any, x: th.Tensor) -> th.Tensor:
        y = th.sigmoid(x * 2).mul_(2).sub_(1)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx: Any, grad: th.Tensor) -> th.Tensor:
        (y,) = ctx.saved_tensors
        return th.ops.aten.tanh_backward(grad, y)


class Tanh(nn.Module):
    """
    The hyperbolic tangent, computed as ``2 sigmoid(2x) - 1``: the activation of every network named ``"tanh"``.

    Why not ``nn.Tanh``: on the CPU builds this project runs on (torch 2.13, AVX2), torch's float32 ``tanh`` kernel
    takes about 3.4 times as long as its ``sigmoid`` (2.8 ms against 0.85 ms for 800,000 values, one thread). The
    context update's energy networks spend a third of their time in it; with this identity an MG iteration's context
    update takes 20-35% less time (``benchmarks/iteration_cost.py``). The values differ from ``torch.tanh`` by at most
    2e-7 in float32 (rounding; 1e-16 in float64), and the gradient is tanh's, ``1 - tanh(x)^2``, of the value
    computed. Not twice differentiable (nothing here needs it).
    """

    def forward(self, x: th.Tensor) -> th.Tensor:
        return _SigmoidTanh.apply(x)


#: Activation functions that can be chosen by name.
ACTIVATIONS: dict[str, type[nn.Module]] = {
    "tanh": Tanh,
    "relu": nn.ReLU,
    "elu": nn.ELU,
    "leaky_relu": nn.LeakyReLU,
}


def get_activation_class(activation: type[nn.Module] | str) -> type[nn.Module]:
    """
    Resolve an activation given by name or by class.

    :param activation: One of ``"tanh"``, ``"relu"``, ``"elu"``, ``"leaky_relu"`` (case-insensitive), or an
        ``nn.Module`` subclass that can be instantiated without arguments.
    :return: The activation class.
    """
    if isinstance(activation, str):
        try:
            return ACTIVATIONS[activation.lower()]
        except KeyError:
            raise ValueError(
                f"Unknown activation {activation!r}: expected one of {sorted(ACTIVATIONS)} or an nn.Module class"
            ) from None
    if isinstance(activation, type) and issubclass(activation, nn.Module):
        return activation
    raise TypeError(f"activation must be a name in {sorted(ACTIVATIONS)} or an nn.Module class, got {activation!r}")


class BatchedMLP(nn.Module):
    """
    ``K`` independent MLPs ("members") with identical architecture, evaluated in one batched pass.

    The weights of layer ``l`` are stored as one parameter of shape ``(K, in_l, out_l)`` and its biases as
    ``(K, 1, out_l)``, so a forward pass is one batched matrix product per layer, without a Python loop over
    the members. Member ``k`` computes ``x @ W[k] + b[k]``, i.e. the same function as an ``nn.Linear`` with
    ``weight = W[k].T`` and ``bias = b[k, 0]``.

    Initialisation (as in Stable-Baselines3): every member's weight slice is initialised independently with
    ``torch.nn.init.orthogonal_`` (gain ``hidden_gain`` for hidden layers, ``output_gain`` for the output layer),
    biases are zero. The members therefore start as different functions.

    With ``hidden_sizes=[]`` every member is an affine map ``x @ W[k] + b[k]`` (the linear experts of LinDi-SkilL).

    :param num_members: Number ``K`` of independent networks.
    :param in_dim: Input dimension.
    :param out_dim: Output dimension.
    :param hidden_sizes: Widths of the hidden layers, e.g. ``(64, 64)``; empty for an affine map.
    :param activation: Activation after every hidden layer (not after the output layer): a name
        (``"tanh"``, ``"relu"``, ``"elu"``, ``"leaky_relu"``) or an ``nn.Module`` class.
    :param output_gain: Gain of the orthogonal initialisation of the output layer.
    :param hidden_gain: Gain of the orthogonal initialisation of the hidden layers.
    """

    def __init__(
        self,
        num_members: int,
        in_dim: int,
        out_dim: int,
        hidden_sizes: Sequence[int],
        activation: type[nn.Module] | str = "tanh",
        output_gain: float = 1.0,
        hidden_gain: float = sqrt(2),
    ) -> None:
        super().__init__()
        for name, value in (("num_members", num_members), ("in_dim", in_dim), ("out_dim", out_dim)):
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        hidden_sizes = [int(h) for h in hidden_sizes]
        if any(h < 1 for h in hidden_sizes):
            raise ValueError(f"hidden_sizes must contain positive integers, got {hidden_sizes!r}")

        self.num_members = int(num_members)
        self.in_dim = int(in_dim)
        self.out_dim = int(out_dim)
        self.hidden_sizes = tuple(hidden_sizes)
        self.output_gain = float(output_gain)
        self.hidden_gain = float(hidden_gain)
        self.activation_class = get_activation_class(activation)
        # Activation modules are stateless for the supported choices; one instance is shared by all hidden layers.
        self.activation = self.activation_class()

        sizes = [self.in_dim, *self.hidden_sizes, self.out_dim]
        self.weights = nn.ParameterList(
            [
                nn.Parameter(th.empty(self.num_members, d_in, d_out))
                for d_in, d_out in zip(sizes[:-1], sizes[1:], strict=True)
            ]
        )
        self.biases = nn.ParameterList([nn.Parameter(th.zeros(self.num_members, 1, d_out)) for d_out in sizes[1:]])
        self.reset_parameters()

    @property
    def num_layers(self) -> int:
        """Number of affine layers (hidden layers + output layer)."""
        return len(self.weights)

    def reset_parameters(self) -> None:
        """Re-initialise all members: independent orthogonal weights per member, zero biases."""
        with th.no_grad():
            for layer, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
                gain = self.output_gain if layer == self.num_layers - 1 else self.hidden_gain
                for k in range(self.num_members):  # initialisation only, not on the forward path
                    nn.init.orthogonal_(weight[k], gain=gain)  # (in_l, out_l) slice of member k
                bias.zero_()

    def forward(self, x: th.Tensor) -> th.Tensor:
        """
        Evaluate all members.

        :param x: Either one input batch per member, shape ``(K, n, in_dim)``, or one batch shared by all
            members, shape ``(n, in_dim)``.
        :return: Outputs of shape ``(K, n, out_dim)``; ``[k]`` is member ``k`` applied to its input batch.
        """
        if x.ndim == 2:
            if x.shape[-1] != self.in_dim:
                raise ValueError(f"x must have shape (n, {self.in_dim}) or (K, n, {self.in_dim}), got {tuple(x.shape)}")
        elif x.ndim == 3:
            if x.shape[0] != self.num_members or x.shape[-1] != self.in_dim:
                raise ValueError(
                    f"x must have shape ({self.num_members}, n, {self.in_dim}) or (n, {self.in_dim}), "
                    f"got {tuple(x.shape)}"
                )
        else:
            raise ValueError(
                f"x must have shape ({self.num_members}, n, {self.in_dim}) or (n, {self.in_dim}), got {tuple(x.shape)}"
            )
        h = x  # (K, n, in) or (n, in): matmul broadcasts a shared (n, in) batch over the K members
        for layer, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            if h.ndim == 3:
                h = th.baddbmm(bias, h, weight)  # (K, n, out_l): the bias add inside the product, one pass less
            else:
                h = th.matmul(h, weight) + bias  # (K, n, out_l)
            if layer < self.num_layers - 1:
                h = self.activation(h)
        return h  # (K, n, out_dim)

    def extra_repr(self) -> str:
        return (
            f"num_members={self.num_members}, in_dim={self.in_dim}, out_dim={self.out_dim}, "
            f"hidden_sizes={list(self.hidden_sizes)}, activation={self.activation_class.__name__}, "
            f"output_gain={self.output_gain:g}, hidden_gain={self.hidden_gain:g}"
        )


class BoxNormalizer(nn.Module):
    """
    Affine map of a box ``[low, high]`` onto ``[-1, 1]`` (per dimension): ``2 (x - low) / (high - low) - 1``.

    Used to normalise contexts before they enter an energy or value network. Without bounds it is the identity,
    and so it is in a dimension unbounded on both sides (``(-inf, inf)``, as the joint parts of a replanning env's
    plan observations: Gymnasium's convention for observations with no true bound). The bounds are buffers, so
    they follow ``.to(device/dtype)`` and are stored in the ``state_dict``. Inputs outside the box are mapped
    affinely outside ``[-1, 1]`` (not clipped).

    :param dim: Dimension of the inputs.
    :param low: Lower bounds, shape ``(dim,)`` (a scalar is broadcast), or ``None`` for no normalisation.
    :param high: Upper bounds, shape ``(dim,)`` (a scalar is broadcast), or ``None`` for no normalisation.
        ``low`` and ``high`` must be given together; in every dimension both finite with ``high > low``, or
        ``-inf`` and ``inf``.
    """

    shift: th.Tensor  # buffer (dim,), registered in __init__
    scale: th.Tensor  # buffer (dim,), registered in __init__

    def __init__(
        self,
        dim: int,
        low: np.ndarray | th.Tensor | Sequence[float] | float | None = None,
        high: np.ndarray | th.Tensor | Sequence[float] | float | None = None,
    ) -> None:
        super().__init__()
        self.dim = int(dim)
        if (low is None) != (high is None):
            raise ValueError("context_low and context_high must be given together (or both None)")
        self.enabled = low is not None
        if low is None:
            shift, scale = th.zeros(self.dim), th.ones(self.dim)
        else:
            low_arr = np.broadcast_to(np.asarray(low, dtype=np.float64), (self.dim,))
            high_arr = np.broadcast_to(np.asarray(high, dtype=np.float64), (self.dim,))
            unbounded = np.isneginf(low_arr) & np.isposinf(high_arr)  # identity there
            bounded = np.isfinite(low_arr) & np.isfinite(high_arr)
            if not np.all(bounded | unbounded):
                raise ValueError(
                    f"context bounds must be finite (or -inf and inf together), got low={low_arr.tolist()}, "
                    f"high={high_arr.tolist()}"
                )
            if np.any(high_arr[bounded] <= low_arr[bounded]):
                raise ValueError(
                    f"context bounds must satisfy high > low in every dimension, "
                    f"got low={low_arr.tolist()}, high={high_arr.tolist()}"
                )
            # x_norm = (x - center) * scale with center = (low + high) / 2, scale = 2 / (high - low)
            low_arr, high_arr = np.where(bounded, low_arr, -1.0), np.where(bounded, high_arr, 1.0)  # identity there
            center = (low_arr + high_arr) / 2.0
            inverse_half_width = 2.0 / (high_arr - low_arr)
            shift = th.as_tensor(center, dtype=th.get_default_dtype())
            scale = th.as_tensor(inverse_half_width, dtype=th.get_default_dtype())
        self.register_buffer("shift", shift)  # (dim,)
        self.register_buffer("scale", scale)  # (dim,)

    def forward(self, x: th.Tensor) -> th.Tensor:
        """
        :param x: Inputs of shape ``(..., dim)``.
        :return: Normalised inputs of the same shape.
        """
        if x.shape[-1] != self.dim:
            raise ValueError(f"expected inputs of shape (..., {self.dim}), got {tuple(x.shape)}")
        if not self.enabled:
            return x
        return (x - self.shift) * self.scale

    def extra_repr(self) -> str:
        return f"dim={self.dim}, enabled={self.enabled}"

"""Closed-form forward and backward of K tanh energy networks on one shared context batch (no autograd graph).

The context update (paper Eq. 8) takes 100 full-batch Adam steps on K energy networks ``phi_o`` (MLP ``[16, 16]``
tanh, scalar output) over the whole env batch of 5000 contexts. Autograd spends most of that time on ops that a
hand-written backward of two tanh layers does not need: the output layer's matrix-vector products done as batched
matrix products (``(K, N, 16) @ (K, 16, 1)``, about 0.8 ms each on one core, against 0.1-0.2 ms for the same
product with the batch as the long side), the ``2x`` pass inside the tanh, reductions along the middle axis for the
bias gradients, and a fresh allocation for every intermediate. :class:`EnergyBackprop` computes the same values and
gradients with preallocated buffers, products laid out with ``N`` as the long side and the bias gradients as
products with a row of ones (``benchmarks/iteration_cost.py``: the reacher's context update in about 0.4x the time).

The forward pass reproduces :class:`~sb3_diskill.moe.networks.BatchedMLP` with the package's
:class:`~sb3_diskill.moe.networks.Tanh` (``2 sigmoid(2x) - 1``); the backward pass is tanh's, ``1 - h^2`` of the
computed value, as there. The values agree with the autograd path to rounding (``tests/test_energy_backprop.py``).
"""

from __future__ import annotations

import torch as th

from sb3_diskill.moe.networks import BatchedMLP, Tanh

__all__ = ["EnergyBackprop", "supports_energy_backprop"]


def supports_energy_backprop(net: BatchedMLP) -> bool:
    """Whether :class:`EnergyBackprop` computes ``net``: scalar output and the package's tanh (or no hidden layer).

    :param net: the energy networks
    """
    return net.out_dim == 1 and (not net.hidden_sizes or isinstance(net.activation, Tanh))


class EnergyBackprop:
    """Forward and backward of the K energy networks ``phi_o`` on one context batch, with the autograd graph replaced
    by the closed-form gradient of an MLP of tanh layers.

    Built once per update for that update's (normalised) context batch: the buffers for every layer's activations
    and gradients are allocated here and reused in every epoch. :meth:`energies` reads the networks' current
    parameters and keeps the activations; :meth:`backward` takes ``dL/dphi`` and writes every parameter's ``.grad``
    (as ``loss.backward()`` would after ``zero_grad(set_to_none=True)``), so that gradient clipping and the
    optimiser step are the same as on the autograd path.

    :param net: the K energy networks (scalar output, tanh hidden layers: :func:`supports_energy_backprop`)
    :param inputs: (N, dc) the (normalised) contexts shared by every network
    """

    def __init__(self, net: BatchedMLP, inputs: th.Tensor) -> None:
        if not supports_energy_backprop(net):
            raise ValueError(
                "EnergyBackprop needs energy networks with a scalar output and tanh hidden layers, got "
                f"out_dim={net.out_dim}, activation={net.activation_class.__name__}"
            )
        if inputs.ndim != 2 or inputs.shape[1] != net.in_dim:
            raise ValueError(f"inputs must have shape (N, {net.in_dim}), got {tuple(inputs.shape)}")
        self.net = net
        weight = net.weights[0]
        k, n = net.num_members, inputs.shape[0]
        kwargs = {"dtype": weight.dtype, "device": weight.device}
        # h[0] is the input batch, one copy per member so that every product is a plain batched product
        self._h = [inputs.detach().to(**kwargs).expand(k, n, net.in_dim).contiguous()]  # (K, N, dc)
        self._h += [th.empty(k, n, width, **kwargs) for width in net.hidden_sizes]  # (K, N, H_l)
        self._grad_h = [th.empty(k, n, width, **kwargs) for width in net.hidden_sizes]  # (K, N, H_l) dL/dh_l
        self._energies = th.empty(k, 1, n, **kwargs)  # (K, 1, N)
        self._ones = th.ones(k, 1, n, **kwargs)  # (K, 1, N): bias gradients as products with a row of ones
        self._minus_one = th.tensor(-1.0, **kwargs)
        # the hidden layers' (2W, 2b), refreshed from the parameters by every energies() call
        self._doubled = [
            (th.empty_like(w), th.empty_like(b)) for w, b in zip(net.weights[:-1], net.biases[:-1], strict=True)
        ]

    @th.no_grad()
    def energies(self) -> th.Tensor:
        """phi_o(c) of every network at every context of the batch, with the networks' current parameters.

        :return: (K, N), a view of an internal buffer that the next call overwrites
        """
        weights, biases, h = self.net.weights, self.net.biases, self._h
        for layer, (weight2, bias2) in enumerate(self._doubled):
            out = h[layer + 1]  # (K, N, H)
            # Tanh's 2 sigmoid(2z) - 1 with the factor 2 inside the product: (2W, 2b) give exactly 2z
            th.mul(weights[layer], 2.0, out=weight2)
            th.mul(biases[layer], 2.0, out=bias2)
            th.baddbmm(bias2, h[layer], weight2, out=out)
            th.sigmoid(out, out=out)
            th.add(self._minus_one, out, alpha=2.0, out=out)  # h = 2 s - 1, one pass
        # output layer with N as the long side: (K, 1, H) @ (K, H, N)
        th.baddbmm(biases[-1], weights[-1].mT, h[-1].mT, out=self._energies)  # (K, 1, N)
        return self._energies[:, 0]

    @th.no_grad()
    def backward(self, grad_energies: th.Tensor) -> None:
        """Write dL/dW and dL/db of every layer into the parameters' ``.grad``, from dL/dphi at the last
        :meth:`energies` call.

        :param grad_energies: (K, N) gradient of the loss with respect to the energies
        """
        weights, biases, h = self.net.weights, self.net.biases, self._h
        grad_out = grad_energies.to(self._energies.dtype)[:, None, :]  # (K, 1, N) dL/dz of the output layer
        layer = len(h) - 1
        weights[layer].grad = th.bmm(grad_out, h[layer]).mT  # (K, H, 1)
        # exactly zero: log pi(c|o) = phi_o - logsumexp(phi_o) does not change with a constant offset of phi_o, so
        # sum_c dL/dphi_o(c) = 0 (autograd leaves rounding noise there, which Adam would scale into steps of lr)
        biases[layer].grad = th.zeros_like(biases[layer])  # (K, 1, 1)
        if layer == 0:
            return
        grad_z = self._grad_h[layer - 1]  # (K, N, H)
        th.mul(grad_out.mT, weights[layer].mT, out=grad_z)  # (K, N, 1) * (K, 1, H): dL/dh of the last hidden layer
        for layer in range(len(h) - 2, -1, -1):
            th.ops.aten.tanh_backward(grad_z, h[layer + 1], grad_input=grad_z)  # dL/dz = dL/dh (1 - h^2)
            weights[layer].grad = th.bmm(h[layer].mT, grad_z)  # (K, H_in, H_out)
            biases[layer].grad = th.bmm(self._ones, grad_z)  # (K, 1, H_out)
            if layer > 0:
                grad_prev = self._grad_h[layer - 1]  # (K, N, H_in)
                th.bmm(grad_z, weights[layer].mT, out=grad_prev)
                grad_z = grad_prev

"""Closed-form forward and backward of the K Gaussian experts (tanh mean networks and Cholesky factors), no autograd.

The expert update (paper Eq. 7) takes 100 full-batch Adam steps on tensors of a few hundred rows, where every torch
operation costs microseconds of overhead and the autograd engine adds its own (graph nodes, gradient accumulation) to
each. With the objective's gradient in closed form
(:meth:`~sb3_diskill.moe.expert_objective.ExpertObjective.loss_and_grads`), :class:`ExpertBackprop` does the
rest by hand: the mean networks' forward pass keeps its activations, and the backward pass of tanh layers
(``1 - h^2`` of the computed value, as :class:`~sb3_diskill.moe.networks.Tanh`'s own backward) and of the
Cholesky parameterisation (``L = strict_lower(raw) + diag(softplus(diag(raw)) + min_std + offset)``) writes every
parameter's ``.grad``. Values and gradients equal autograd's (``tests/test_expert_backprop.py``).
"""

from __future__ import annotations

import torch as th

from sb3_diskill.moe.experts import GaussianExperts
from sb3_diskill.moe.networks import Tanh

__all__ = ["ExpertBackprop", "supports_expert_backprop"]


def supports_expert_backprop(experts: GaussianExperts) -> bool:
    """Whether :class:`ExpertBackprop` computes ``experts``: tanh mean networks (the package's :class:`Tanh`) or
    linear ones.

    :param experts: the experts
    """
    net = experts.mean_net
    return not net.hidden_sizes or isinstance(net.activation, Tanh)


class ExpertBackprop:
    """The experts' means at one update's (fixed) inputs and their Cholesky factors, with a hand-written backward.

    :param experts: the K experts (tanh or linear mean networks: :func:`supports_expert_backprop`)
    :param inputs: (K, n, dc) normalised contexts of each expert's samples
    """

    def __init__(self, experts: GaussianExperts, inputs: th.Tensor) -> None:
        if not supports_expert_backprop(experts):
            raise ValueError(
                "ExpertBackprop needs tanh or linear mean networks, got "
                f"activation={experts.mean_net.activation_class.__name__}"
            )
        net = experts.mean_net
        if inputs.ndim != 3 or inputs.shape[0] != net.num_members or inputs.shape[2] != net.in_dim:
            raise ValueError(f"inputs must have shape ({net.num_members}, n, {net.in_dim}), got {tuple(inputs.shape)}")
        self.experts = experts
        self._h = [inputs.detach()]  # layer inputs of the last forward pass: h[0] the contexts, then hidden outputs
        dim = experts.param_dim
        idx = th.arange(dim, device=inputs.device)
        self._strict_lower = idx.unsqueeze(-1) > idx  # (d, d) True strictly below the diagonal

    @th.no_grad()
    def forward(self) -> tuple[th.Tensor, th.Tensor]:
        """Means and Cholesky factors at the experts' current parameters (as ``experts.mean_net(inputs)`` and
        ``experts.cholesky()``), keeping what :meth:`backward` needs.

        :return: means (K, n, dtheta) and factors (K, dtheta, dtheta)
        """
        net = self.experts.mean_net
        h = self._h[0]
        self._h = [h]
        for layer, (weight, bias) in enumerate(zip(net.weights, net.biases, strict=True)):
            h = th.baddbmm(bias, h, weight)  # (K, n, out_l)
            if layer < net.num_layers - 1:
                h = net.activation(h)  # the module's own tanh: the same values as its forward
                self._h.append(h)
        return h, self.experts.cholesky()

    @th.no_grad()
    def backward(self, grad_mean: th.Tensor, grad_chol: th.Tensor) -> None:
        """Write dL/dparameter into every parameter's ``.grad`` (as ``backward()`` after
        ``zero_grad(set_to_none=True)``), from the gradients at the last :meth:`forward`.

        :param grad_mean: (K, n, dtheta) dL/dmean
        :param grad_chol: (K, dtheta, dtheta) dL/dL (its strictly upper part is ignored: it is no parameter)
        """
        net, h = self.experts.mean_net, self._h
        grad_z = grad_mean  # (K, n, out) dL/d(pre-activation) of the output layer
        for layer in range(net.num_layers - 1, -1, -1):
            weight = net.weights[layer]
            weight.grad = h[layer].mT @ grad_z  # (K, in_l, out_l)
            net.biases[layer].grad = grad_z.sum(dim=1, keepdim=True)  # (K, 1, out_l)
            if layer > 0:
                grad_h = grad_z @ weight.mT  # (K, n, in_l) dL/dh of the layer below
                grad_z = th.ops.aten.tanh_backward(grad_h, h[layer])  # dL/dz = dL/dh (1 - h^2)
        cholesky = self.experts.cholesky
        raw_diag = th.diagonal(cholesky.raw, dim1=-2, dim2=-1)  # (K, d)
        diag_grad = th.ops.aten.softplus_backward(th.diagonal(grad_chol, dim1=-2, dim2=-1), raw_diag, 1.0, 20.0)
        grad_raw = th.where(self._strict_lower, grad_chol, th.zeros((), dtype=grad_chol.dtype))  # (K, d, d)
        grad_raw.diagonal(dim1=-2, dim2=-1).copy_(diag_grad)
        cholesky.raw.grad = grad_raw

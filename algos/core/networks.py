"""MLPs and SB3's initialisation."""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import pairwise
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from algos.core.threads import held_threads

ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}
INPLACE_ACTIVATIONS = {"tanh": torch.tanh_, "relu": torch.relu_, "elu": F.elu_}
"""The same activations as in-place functions: a module call costs more than the op on these
small arrays, and writing over the layer's output (which its backward does not need; the
activation's backward reads its own result) saves an allocation and a pass over memory."""

COMPUTE_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}
"""A config's ``compute_dtype``: what a :class:`StackedMLP`'s products run in. The weights stay
float32 (Adam's master copy) either way; bfloat16 casts them, the input and the biases for the
products and returns float32, so every loss, target and optimiser step stays float32."""


def mlp(in_dim: int, hidden: Sequence[int], activation: str) -> tuple[nn.Sequential, int]:
    """Linear + activation for each hidden size; returns the trunk and its output width."""
    layers: list[nn.Module] = []
    width = in_dim
    for size in hidden:
        layers += [nn.Linear(width, size), ACTIVATIONS[activation]()]
        width = size
    return nn.Sequential(*layers), width


def orthogonal_(weight: torch.Tensor, gain: float) -> None:
    """``nn.init.orthogonal_`` on one thread: its QR (LAPACK) rounds differently at another
    thread count, and an agent's first weights must not depend on the machine's."""
    with held_threads(1):
        nn.init.orthogonal_(weight, gain=gain)


def orthogonal_init(module: nn.Module, gain: float) -> None:
    """SB3's ``init_weights``: orthogonal weights with ``gain``, zero biases, for every Linear."""
    for layer in module.modules():
        if isinstance(layer, nn.Linear):
            orthogonal_(layer.weight, gain)
            nn.init.zeros_(layer.bias)


HIDDEN_GAIN = math.sqrt(2.0)
"""SB3's orthogonal gain for hidden layers (and the features extractor)."""


class StackedMLP(nn.Module):
    """``n`` independent MLPs of the same shape evaluated together, one ``baddbmm`` per layer.

    Member i is exactly an MLP ``Linear(in, h1) -> act -> ... [-> Linear(., out_dim)]`` with its
    own parameters (slice i of each stacked weight); stacking only cuts the number of torch ops,
    which is what small networks on CPU pay for. PPO stacks its actor and critic trunks, SAC its
    twin critics.
    """

    def __init__(
        self,
        n: int,
        in_dim: int,
        hidden: Sequence[int],
        activation: str,
        out_dim: int | None = None,
        compute_dtype: str = "float32",
    ) -> None:
        super().__init__()
        sizes = [in_dim, *hidden] + ([out_dim] if out_dim is not None else [])
        self.weights = nn.ParameterList(
            nn.Parameter(torch.empty(n, fan_in, fan_out)) for fan_in, fan_out in pairwise(sizes)
        )
        self.biases = nn.ParameterList(
            nn.Parameter(torch.empty(n, 1, fan_out)) for fan_out in sizes[1:]
        )
        self.activation = INPLACE_ACTIVATIONS[activation]
        self.n, self.out_width = n, sizes[-1]
        self.dtype = COMPUTE_DTYPES[compute_dtype]
        # (weight, bias, activate) per layer, read once: ParameterList indexing is slow. The
        # Parameter objects stay the same through load_state_dict (it copies in place).
        self._layers = [
            (w, b, i < len(sizes) - 2 or out_dim is None)
            for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True))
        ]
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """PyTorch's ``nn.Linear`` default, per member (kaiming-uniform weights, uniform bias)."""
        for weight, bias in zip(self.weights, self.biases, strict=True):
            fan_in = weight.shape[1]
            bound = 1.0 / math.sqrt(fan_in)
            for i in range(self.n):
                linear_weight = torch.empty(weight.shape[2], fan_in)  # (out, in) as nn.Linear
                nn.init.kaiming_uniform_(linear_weight, a=math.sqrt(5))
                with torch.no_grad():
                    weight[i].copy_(linear_weight.T)
                    bias[i].uniform_(-bound, bound)

    def orthogonal_(self, gains: Sequence[float]) -> None:
        """SB3's orthogonal init: layer l of every member gets gain ``gains[l]``, zero biases."""
        for weight, bias, gain in zip(self.weights, self.biases, gains, strict=True):
            for i in range(self.n):
                linear_weight = torch.empty(weight.shape[2], weight.shape[1])
                orthogonal_(linear_weight, gain)
                with torch.no_grad():
                    weight[i].copy_(linear_weight.T)
            nn.init.zeros_(bias)

    def forward(self, x: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        """(B, in) shared by all members, or (n, B, in) per member -> (n, B, out).

        ``frozen``: the parameters as constants (gradients reach ``x`` only), for a loss that
        must not train this network, such as SAC's actor loss through the critics.

        In bfloat16 (``compute_dtype``) the casts are autograd's own: the gradients reach the
        float32 weights (and ``x``) cast back to float32.
        """
        if x.ndim == 2:
            x = x.expand(self.n, *x.shape)
        low = self.dtype is not torch.float32
        if low:
            x = x.to(self.dtype)
        for weight, bias, activate in self._layers:
            if frozen:
                weight, bias = weight.detach(), bias.detach()
            if low:
                weight, bias = weight.to(self.dtype), bias.to(self.dtype)
            if weight.shape[2] == 1 and torch.is_grad_enabled():  # its backward is the point
                x = ScalarOutput.apply(bias, x, weight)
            else:
                x = torch.baddbmm(bias, x, weight)
            if activate:
                x = self.activation(x)
        return x.float() if low else x


class ScalarOutput(torch.autograd.Function):
    """``baddbmm(bias, x, weight)`` for a layer of one output (a critic's Q or a value head),
    with the same forward and gradients as autograd's, bit for bit, computed faster.

    Autograd's backward takes the input's gradient as ``grad @ weight^T``, a product with an
    inner size of 1: each element is one multiplication, which a broadcast multiply gives
    exactly and far faster than MKL's ``bmm`` of that shape (``python -m algos.bench --algo
    sac``, docs/performance.md). The weight's and bias's gradients are
    autograd's own formulas.
    """

    @staticmethod
    def forward(bias: torch.Tensor, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(bias, x, weight)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        bias, x, weight = inputs
        ctx.save_for_backward(x, weight)
        ctx.bias_shape = bias.shape

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        need_bias, need_x, need_weight = ctx.needs_input_grad
        grad_bias = grad.sum_to_size(ctx.bias_shape) if need_bias else None
        grad_x = grad * weight.transpose(1, 2) if need_x else None
        grad_weight = x.transpose(1, 2).bmm(grad) if need_weight else None
        return grad_bias, grad_x, grad_weight


NUMPY_ACTIVATIONS = {
    "tanh": np.tanh,
    "relu": lambda x: np.maximum(x, 0.0),
    "elu": lambda x: np.where(x > 0.0, x, np.expm1(np.minimum(x, 0.0))),
}


def numpy_layers(
    weights: Sequence[torch.Tensor], biases: Sequence[torch.Tensor]
) -> list[tuple[np.ndarray, np.ndarray]]:
    """(in, out) weights and (out,) biases as float32 NumPy arrays for :func:`numpy_mlp`.

    On CPU these are views of the torch tensors, not copies: they follow the optimiser's
    in-place steps, so an agent that trains between env steps (SAC) takes them once.
    """
    return [
        (w.detach().cpu().numpy(), b.detach().cpu().numpy())
        for w, b in zip(weights, biases, strict=True)
    ]


def numpy_mlp(
    layers: Sequence[tuple[np.ndarray, np.ndarray]], x: np.ndarray, activation: str, n_hidden: int
) -> tuple[np.ndarray, np.ndarray]:
    """``x @ W + b`` through ``layers``, the activation after the first ``n_hidden``.

    Returns (output, last hidden features). Rollouts act through a NumPy snapshot of the actor
    because a NumPy call on a small array costs a fraction of a torch call: at one env this made
    the per-step policy severalfold cheaper. The weights are frozen during a rollout anyway.
    """
    act = NUMPY_ACTIVATIONS[activation]
    hidden = x
    for i, (w, b) in enumerate(layers):
        x = x @ w + b
        if i < n_hidden:
            x = act(x)
            hidden = x
    return x, hidden


class TwinCritics(nn.Module):
    """Two Q(s, a) MLPs evaluated as one ``StackedMLP``: (B, obs), (B, A) -> (2, B); the
    config's ``net_arch`` and ``activation`` (SAC's or TD3's), products in ``compute_dtype``."""

    def __init__(
        self, obs_dim: int, action_dim: int, config: Any, compute_dtype: str = "float32"
    ) -> None:
        super().__init__()
        self.q = StackedMLP(
            2, obs_dim + action_dim, config.net_arch, config.activation, 1, compute_dtype
        )

    def forward(self, obs: torch.Tensor, actions: torch.Tensor, frozen: bool = False):
        return self.q(torch.cat([obs, actions], dim=-1), frozen=frozen).squeeze(-1)

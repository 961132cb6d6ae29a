"""Optimisation on one flat buffer: parameters, gradients, global clipping and Adam.

Small networks on CPU pay per tensor op, not per number: stepping ten parameter tensors costs
ten times the Python and dispatch overhead of stepping one. ``FlatParameters`` moves a module's
parameters into one contiguous buffer (each stays a view, so modules and ``state_dict`` work as
before) and ``Adam`` updates that buffer with PyTorch's fused Adam kernel, one pass over memory
(tested against ``torch.optim.Adam``). ``StackedParameters`` lays several agents' copies of one
network out as one stacked buffer and keeps each agent's weights and moments bound to its part.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import nn
from torch.optim.adam import adam as functional_adam


class FlatParameters:
    """Parameters moved into one contiguous buffer, with their gradients in another.

    Every parameter keeps its identity (modules, ``state_dict`` and ``load_state_dict`` work as
    before) but becomes a view of ``self.param``, and its ``.grad`` a view of ``self.grad``. The
    optimiser then steps one tensor, the global gradient norm is one reduction and zeroing the
    gradients one fill: on the 5,000-parameter PPO net that cut the optimiser, clipping and
    zeroing about ninefold (docs/performance.md, "The figures behind the code").

    Gradients must be zeroed with :meth:`zero_grad` (in place), never ``set_to_none``, and the
    module must not be moved to another device afterwards (that would break the views).
    """

    def __init__(self, params: Sequence[nn.Parameter]) -> None:
        params = list(params)
        if not params:
            raise ValueError("no parameters to flatten")
        dtype, device = params[0].dtype, params[0].device
        total = sum(p.numel() for p in params)
        flat = torch.empty(total, dtype=dtype, device=device)
        grad = torch.zeros(total, dtype=dtype, device=device)
        self.params = params
        with torch.no_grad():
            for p, view, grad_view in zip(params, self.views(flat), self.views(grad), strict=True):
                view.copy_(p)
                p.data, p.grad = view, grad_view
        self.param = nn.Parameter(flat)
        self.param.grad = grad
        self.grad = grad

    def views(self, buffer: torch.Tensor) -> list[torch.Tensor]:
        """``buffer``, laid out as :attr:`param` (the parameters, their gradients, an optimiser's
        moments), as one view per parameter, shaped like it."""
        views, offset = [], 0
        for p in self.params:
            views.append(buffer[offset : offset + p.numel()].view_as(p))
            offset += p.numel()
        return views

    def zero_grad(self) -> None:
        self.grad.zero_()

    def clip_grad_norm_(self, max_norm: float) -> torch.Tensor:
        """Scale the gradients to a global L2 norm of at most ``max_norm`` (as
        ``torch.nn.utils.clip_grad_norm_``, same 1e-6); returns the norm before clipping."""
        norm = torch.linalg.vector_norm(self.grad)
        self.grad.mul_(torch.clamp(max_norm / (norm + 1e-6), max=1.0))
        return norm


class Adam:
    """Adam (Kingma and Ba, 2015) on a :class:`FlatParameters` buffer.

    The update of ``torch.optim.Adam`` without weight decay or amsgrad: ``m <- b1 m + (1 - b1)
    g``, ``v <- b2 v + (1 - b2) g^2``, ``p <- p - lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 -
    b2^t) + eps)``, computed by PyTorch's fused kernel (``torch.optim.adam.adam(fused=True)``,
    what ``torch.optim.Adam(fused=True)`` calls). The kernel reads and writes each of the four
    buffers once per step, where the same arithmetic as seven in-place ops made seven passes:
    over the 142,850 parameters of SAC's twin 256-256 critics, whose buffers outgrow the L2
    cache, our step takes about a quarter of ``torch.optim.Adam``'s over SB3's per-tensor layout
    (``python -m algos.bench --algo sac``, docs/performance.md). SB3
    builds its PPO optimiser with ``eps=1e-5`` and its SAC optimisers with PyTorch's default
    ``1e-8``.
    """

    def __init__(
        self,
        flat: FlatParameters,
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.flat, self.lr, self.betas, self.eps = flat, lr, betas, eps
        self.exp_avg = torch.zeros_like(flat.param)
        self.exp_avg_sq = torch.zeros_like(flat.param)
        # The step count: a float32 tensor the kernel increments, as torch.optim.Adam's state.
        self._step = torch.zeros((), dtype=torch.float32, device=flat.param.device)

    @property
    def steps(self) -> int:
        """Steps taken (``t`` of the bias corrections); set it to go on from another's count."""
        return int(self._step.item())

    @steps.setter
    def steps(self, value: int) -> None:
        self._step.fill_(int(value))

    @torch.no_grad()
    def step(self) -> None:
        beta1, beta2 = self.betas
        functional_adam(
            [self.flat.param], [self.flat.grad], [self.exp_avg], [self.exp_avg_sq], [],
            [self._step], fused=True, amsgrad=False, beta1=beta1, beta2=beta2, lr=self.lr,
            weight_decay=0.0, eps=self.eps, maximize=False,
        )  # fmt: skip

    def state_dict(self) -> dict[str, Any]:
        return {
            "exp_avg": self.exp_avg.clone(),
            "exp_avg_sq": self.exp_avg_sq.clone(),
            "steps": self.steps,
            "lr": self.lr,
            "betas": self.betas,
            "eps": self.eps,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["exp_avg"].shape != self.exp_avg.shape:
            raise RuntimeError(
                f"optimiser state of {tuple(state['exp_avg'].shape)} parameters, "
                f"expected {tuple(self.exp_avg.shape)}"
            )
        self.exp_avg.copy_(state["exp_avg"])
        self.exp_avg_sq.copy_(state["exp_avg_sq"])
        self._step.fill_(int(state["steps"]))
        self.lr, self.eps = float(state["lr"]), float(state["eps"])
        self.betas = (float(state["betas"][0]), float(state["betas"][1]))


@torch.no_grad()
def polyak_update(target: torch.Tensor, source: torch.Tensor, tau: float) -> None:
    """``target <- (1 - tau) target + tau source`` in place, op for op as SB3's
    ``polyak_update`` (here on whole flat buffers, so one call moves every parameter)."""
    target.mul_(1.0 - tau)
    target.add_(source, alpha=tau)


Select = Callable[[torch.Tensor], torch.Tensor]
"""Member k's part of a stacked tensor, in the shape of the member's own parameter."""


class StackedParameters:
    """One network's parameters for all members of a stack (``algos.sac.stacked``): stacked, flat,
    and bound to the members.

    ``pairs[k]`` lists member k's parameters with the :data:`Select` that cuts each out of the
    stacked parameter at the same position in ``params``. With ``bind``, each member parameter
    becomes a view of its slice; without, the member keeps its own storage and
    :meth:`store_params` copies the stacked values into it. ``index[k]`` maps the member's own
    flat layout (its weights, its optimiser's moments) to positions in the stacked flat buffer.
    """

    def __init__(
        self,
        params: Sequence[nn.Parameter],
        pairs: Sequence[Sequence[tuple[nn.Parameter, Select]]],
        members_flat: Sequence[FlatParameters],
        bind: bool = True,
    ) -> None:
        self.flat = FlatParameters(list(params))
        positions = self.flat.views(torch.arange(self.flat.param.numel()))
        self.index: list[torch.Tensor] = []
        with torch.no_grad():
            for member_pairs, member_flat in zip(pairs, members_flat, strict=True):
                where: dict[int, torch.Tensor] = {}
                for (member_param, select), stacked, position in zip(
                    member_pairs, self.flat.params, positions, strict=True
                ):
                    select(stacked).copy_(member_param)
                    if bind:
                        member_param.data = select(stacked.data)
                    where[id(member_param)] = select(position).reshape(-1)
                self.index.append(torch.cat([where[id(p)] for p in member_flat.params]))

    def store_params(self, k: int, member_flat: FlatParameters) -> None:
        """Member k's weights into its own flat buffer (for a stack made with ``bind=False``)."""
        member_flat.param.data.copy_(self.flat.param.data[self.index[k]])

    def load_moments(self, k: int, member: Adam, stacked: Adam) -> None:
        stacked.exp_avg[self.index[k]] = member.exp_avg
        stacked.exp_avg_sq[self.index[k]] = member.exp_avg_sq

    def store_moments(self, k: int, member: Adam, stacked: Adam) -> None:
        member.exp_avg.copy_(stacked.exp_avg[self.index[k]])
        member.exp_avg_sq.copy_(stacked.exp_avg_sq[self.index[k]])
        member._step.copy_(stacked._step)

"""StackedMLP against plain ``nn.Sequential`` MLPs, forward and backward."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from algos.core.networks import ACTIVATIONS, StackedMLP


def member_as_sequential(stack: StackedMLP, i: int, activation: str) -> nn.Sequential:
    """Member ``i`` of ``stack`` as an ``nn.Sequential`` of Linear layers holding copies of its
    weights (nn.Linear stores (out, in); the stack stores (in, out))."""
    layers: list[nn.Module] = []
    for weight, bias, activate in stack._layers:
        linear = nn.Linear(weight.shape[1], weight.shape[2])
        with torch.no_grad():
            linear.weight.copy_(weight[i].T)
            linear.bias.copy_(bias[i, 0])
        layers.append(linear)
        if activate:
            layers.append(ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
@pytest.mark.parametrize("out_dim", [None, 3])
def test_each_member_is_an_mlp_forward_and_backward(activation, out_dim):
    """The in-place activations and the stacked products give each member's outputs, weight
    gradients and input gradients as a plain MLP computes them."""
    torch.manual_seed(0)
    stack = StackedMLP(2, 5, (8, 6), activation, out_dim)
    references = [member_as_sequential(stack, i, activation) for i in range(2)]
    x = torch.randn(4, 5, requires_grad=True)
    x_ref = x.detach().clone().requires_grad_(True)
    out = stack(x)
    probe = torch.randn(out.shape)
    (out * probe).sum().backward()
    expected = [reference(x_ref) for reference in references]
    sum((e * probe[i]).sum() for i, e in enumerate(expected)).backward()
    for i, reference in enumerate(references):
        torch.testing.assert_close(out[i], expected[i])
        linears = [m for m in reference if isinstance(m, nn.Linear)]
        for (weight, bias, _), linear in zip(stack._layers, linears, strict=True):
            torch.testing.assert_close(weight.grad[i], linear.weight.grad.T)
            torch.testing.assert_close(bias.grad[i, 0], linear.bias.grad)
    torch.testing.assert_close(x.grad, x_ref.grad)


def test_frozen_passes_gradients_to_the_input_only():
    torch.manual_seed(0)
    stack = StackedMLP(2, 5, (8,), "relu", 1)
    x = torch.randn(4, 5, requires_grad=True)
    stack(x, frozen=True).sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    assert all(p.grad is None for p in stack.parameters())


@pytest.mark.parametrize("frozen", [False, True])
@pytest.mark.parametrize(("n", "batch"), [(2, 256), (6, 512), (2, 7)])
def test_a_one_output_layer_is_autograds_baddbmm_bit_for_bit(monkeypatch, n, batch, frozen):
    """``ScalarOutput`` (the critic's and value head's last layer) gives the outputs and every
    gradient that autograd's own ``baddbmm`` gives, exactly: the committed runs stay valid."""
    import algos.core.networks as networks

    torch.manual_seed(0)
    stack = StackedMLP(n, 20, (256, 256), "relu", 1)
    x = torch.randn(batch, 20, requires_grad=True)

    def run() -> list[torch.Tensor]:
        for p in [*stack.parameters(), x]:
            p.grad = None
        out = stack(x, frozen=frozen)
        out.square().sum().backward()
        grads = [p.grad for p in stack.parameters() if p.grad is not None]
        return [out.detach(), x.grad, *grads]

    ours = run()
    plain = staticmethod(lambda bias, h, weight: torch.baddbmm(bias, h, weight))
    monkeypatch.setattr(networks.ScalarOutput, "apply", plain)
    autograds = run()
    assert len(ours) == len(autograds) == (2 if frozen else 2 + 2 * 3)
    for a, b in zip(ours, autograds, strict=True):
        assert torch.equal(a, b)

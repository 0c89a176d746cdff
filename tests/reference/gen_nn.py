#!/usr/bin/python3
"""Golden files for the nn layers: torch modules built with torch.manual_seed, their state_dict, an
input, a cotangent, the output and the gradients of sum(out * cotangent) with respect to the input and
every parameter, in float32 and float64.

One file per module and dtype, nn_<name>_<f32|f64>.safetensors, with keys
  state.<param name>   the module's state_dict (PyTorch names)
  input, cotangent, output
  grad.input, grad.<param name>
tests/test_nn.cpp builds the same module, loads state.* by name (strict) and compares."""
import os
import sys

import torch
from torch import nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from golden import save_safetensors  # noqa: E402


def perturb_affine(module):
    """Norm layers start at weight 1, bias 0; move them so a wrong use of either shows."""
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, (nn.GroupNorm, nn.LayerNorm)):
                m.weight.add_(0.3 * torch.randn_like(m.weight))
                m.bias.add_(0.3 * torch.randn_like(m.bias))


def cases():
    """(name, module factory, input shape). Factories run under a fixed seed."""
    return [
        ("linear", lambda: nn.Linear(5, 7), (3, 4, 5)),
        ("linear_nobias", lambda: nn.Linear(5, 3, bias=False), (4, 5)),
        ("conv1d", lambda: nn.Conv1d(6, 4, 3, stride=2, padding=1, groups=2), (2, 6, 11)),
        ("conv1d_dilated", lambda: nn.Conv1d(3, 5, 3, padding=2, dilation=2), (2, 3, 9)),
        ("conv_transpose1d", lambda: nn.ConvTranspose1d(4, 6, 4, stride=2, padding=1, output_padding=1, groups=2),
         (2, 4, 7)),
        ("conv_transpose1d_plain", lambda: nn.ConvTranspose1d(3, 5, 3), (2, 3, 6)),
        ("group_norm", lambda: nn.GroupNorm(2, 6), (3, 6, 5)),
        ("layer_norm", lambda: nn.LayerNorm(8), (2, 3, 8)),
        ("mish", lambda: nn.Mish(), (4, 6)),
        ("relu", lambda: nn.ReLU(), (4, 6)),
        ("silu", lambda: nn.SiLU(), (4, 6)),
        ("sequential", lambda: nn.Sequential(
            nn.Conv1d(3, 8, 5, padding=2), nn.GroupNorm(2, 8), nn.Mish(),
            nn.ConvTranspose1d(8, 4, 4, stride=2, padding=1), nn.SiLU(),
            nn.Linear(12, 5), nn.ReLU(), nn.LayerNorm(5)), (2, 3, 6)),
    ]


def main():
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    for index, (name, factory, in_shape) in enumerate(cases()):
        for dtype, tag in ((torch.float32, "f32"), (torch.float64, "f64")):
            torch.manual_seed(1000 + index)
            module = factory()
            perturb_affine(module)
            module = module.to(dtype)
            x = torch.randn(*in_shape, dtype=dtype, requires_grad=True)
            y = module(x)
            cot = torch.randn_like(y)
            (y * cot).sum().backward()
            tensors = {"input": x, "cotangent": cot, "output": y, "grad.input": x.grad}
            for k, v in module.state_dict().items():
                tensors["state." + k] = v
            for k, p in module.named_parameters():
                tensors["grad." + k] = p.grad
            save_safetensors(os.path.join(out, f"nn_{name}_{tag}.safetensors"), tensors,
                             {"module": repr(module)})


if __name__ == "__main__":
    main()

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

from torch import nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from golden import write_layer_cases  # noqa: E402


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
    write_layer_cases(out, "nn", cases(), 1000)


if __name__ == "__main__":
    main()

#!/usr/bin/python3
"""Golden values for the network kernels (linear, conv1d, conv_transpose1d, group_norm, layer_norm,
mse_loss) from torch.nn.functional: per case the inputs, parameters, output, a random cotangent `cot`
and the gradients of sum(out * cot) w.r.t. every input, in float32 and float64.

Writes kernels_float32.safetensors and kernels_float64.safetensors into argv[1]. Tensors are named
"<case>.<name>"; the file metadata maps each case name to a JSON object with the op and its options,
so the C++ test is driven by this table alone."""
import json
import os
import sys
import warnings

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from golden import save_safetensors  # noqa: E402

# (name, op, options, shapes). Shapes: x, and w / b where the op has them (None = absent).
CASES = [
    # conv1d: x [B, Cin, L], w [Cout, Cin/groups, K]
    ("conv1d_basic", "conv1d", dict(stride=1, padding=0, dilation=1, groups=1), dict(x=[2, 4, 10], w=[6, 4, 3], b=[6])),
    ("conv1d_s2p1", "conv1d", dict(stride=2, padding=1, dilation=1, groups=1), dict(x=[2, 4, 11], w=[5, 4, 3], b=[5])),
    ("conv1d_dil2", "conv1d", dict(stride=1, padding=2, dilation=2, groups=1), dict(x=[2, 3, 9], w=[4, 3, 3], b=[4])),
    ("conv1d_g2", "conv1d", dict(stride=1, padding=1, dilation=1, groups=2), dict(x=[2, 4, 8], w=[6, 2, 3], b=[6])),
    ("conv1d_nobias", "conv1d", dict(stride=1, padding=1, dilation=1, groups=1), dict(x=[3, 4, 7], w=[2, 4, 3], b=None)),
    ("conv1d_k1", "conv1d", dict(stride=1, padding=0, dilation=1, groups=1), dict(x=[2, 8, 6], w=[5, 8, 1], b=[5])),
    ("conv1d_mixed", "conv1d", dict(stride=3, padding=2, dilation=2, groups=2), dict(x=[2, 4, 13], w=[6, 2, 3], b=[6])),
    # DP3 shapes: Conv1dBlock(64 -> 128, k 5, padding 2) at horizon 16, and the stride-2 downsample.
    ("conv1d_dp3", "conv1d", dict(stride=1, padding=2, dilation=1, groups=1), dict(x=[4, 64, 16], w=[128, 64, 5], b=[128])),
    ("conv1d_dp3_down", "conv1d", dict(stride=2, padding=1, dilation=1, groups=1),
     dict(x=[4, 64, 16], w=[64, 64, 3], b=[64])),
    # conv_transpose1d: x [B, Cin, L], w [Cin, Cout/groups, K]
    ("convt_basic", "conv_transpose1d", dict(stride=1, padding=0, output_padding=0, groups=1, dilation=1),
     dict(x=[2, 4, 5], w=[4, 6, 3], b=[6])),
    ("convt_s2p1", "conv_transpose1d", dict(stride=2, padding=1, output_padding=0, groups=1, dilation=1),
     dict(x=[2, 4, 6], w=[4, 3, 4], b=[3])),
    ("convt_op1", "conv_transpose1d", dict(stride=2, padding=1, output_padding=1, groups=1, dilation=1),
     dict(x=[2, 3, 5], w=[3, 4, 3], b=[4])),
    ("convt_g2", "conv_transpose1d", dict(stride=1, padding=1, output_padding=0, groups=2, dilation=1),
     dict(x=[2, 4, 6], w=[4, 3, 3], b=None)),
    ("convt_dil2", "conv_transpose1d", dict(stride=2, padding=1, output_padding=1, groups=1, dilation=2),
     dict(x=[2, 3, 5], w=[3, 2, 3], b=[2])),
    ("convt_dp3", "conv_transpose1d", dict(stride=2, padding=1, output_padding=0, groups=1, dilation=1),
     dict(x=[4, 128, 8], w=[128, 128, 4], b=[128])),
    # group_norm: x [B, C, ...], w/b [C]
    ("gn_g1", "group_norm", dict(groups=1, eps=1e-5), dict(x=[2, 6, 5], w=[6], b=[6])),
    ("gn_g2", "group_norm", dict(groups=2, eps=1e-5), dict(x=[2, 6, 5], w=[6], b=[6])),
    ("gn_gC", "group_norm", dict(groups=6, eps=1e-5), dict(x=[2, 6, 5], w=[6], b=[6])),
    ("gn_noaffine", "group_norm", dict(groups=2, eps=1e-5), dict(x=[3, 4, 7], w=None, b=None)),
    ("gn_4d", "group_norm", dict(groups=2, eps=1e-5), dict(x=[2, 4, 3, 2], w=[4], b=[4])),
    ("gn_dp3", "group_norm", dict(groups=8, eps=1e-5), dict(x=[4, 128, 16], w=[128], b=[128])),
    # layer_norm: normalized over the last `ndim` dims
    ("ln_1d", "layer_norm", dict(ndim=1, eps=1e-5), dict(x=[3, 4, 8], w=[8], b=[8])),
    ("ln_2d", "layer_norm", dict(ndim=2, eps=1e-5), dict(x=[3, 4, 8], w=[4, 8], b=[4, 8])),
    ("ln_noaffine", "layer_norm", dict(ndim=1, eps=1e-5), dict(x=[5, 6], w=None, b=None)),
    ("ln_big", "layer_norm", dict(ndim=1, eps=1e-5), dict(x=[16, 512], w=[512], b=[512])),
    # linear: x [..., in], w [out, in]
    ("linear_basic", "linear", dict(), dict(x=[5, 7], w=[3, 7], b=[3])),
    ("linear_3d_nobias", "linear", dict(), dict(x=[2, 4, 7], w=[6, 7], b=None)),
    ("linear_dp3", "linear", dict(), dict(x=[32, 384], w=[1024, 384], b=[1024])),
    # mse_loss: x and target (which may broadcast)
    ("mse_mean", "mse_loss", dict(reduction="mean"), dict(x=[4, 5], target=[4, 5])),
    ("mse_sum", "mse_loss", dict(reduction="sum"), dict(x=[4, 5], target=[4, 5])),
    ("mse_none", "mse_loss", dict(reduction="none"), dict(x=[3, 4], target=[3, 4])),
    ("mse_bcast", "mse_loss", dict(reduction="mean"), dict(x=[4, 3, 5], target=[3, 1])),
]


def run(op, opts, t):
    if op == "conv1d":
        return F.conv1d(t["x"], t["w"], t.get("b"), stride=opts["stride"], padding=opts["padding"],
                        dilation=opts["dilation"], groups=opts["groups"])
    if op == "conv_transpose1d":
        return F.conv_transpose1d(t["x"], t["w"], t.get("b"), stride=opts["stride"], padding=opts["padding"],
                                  output_padding=opts["output_padding"], groups=opts["groups"],
                                  dilation=opts["dilation"])
    if op == "group_norm":
        return F.group_norm(t["x"], opts["groups"], t.get("w"), t.get("b"), eps=opts["eps"])
    if op == "layer_norm":
        return F.layer_norm(t["x"], t["x"].shape[-opts["ndim"]:], t.get("w"), t.get("b"), eps=opts["eps"])
    if op == "linear":
        return F.linear(t["x"], t["w"], t.get("b"))
    if op == "mse_loss":
        # The broadcast case is deliberate; torch warns about it.
        warnings.filterwarnings("ignore", message="Using a target size")
        return F.mse_loss(t["x"], t["target"], reduction=opts["reduction"])
    raise ValueError(op)


def make_inputs(index, op, shapes):
    g = torch.Generator().manual_seed(1000 + index)
    t = {}
    for name, shape in shapes.items():
        if shape is None:
            continue
        v = torch.randn(shape, generator=g, dtype=torch.float64)
        if op in ("group_norm", "layer_norm") and name == "w":
            v = 1.0 + 0.5 * v  # norm weights live near 1
        if op in ("conv1d", "conv_transpose1d", "linear") and name == "w":
            v = v / (shape[1] * shape[2] if len(shape) == 3 else shape[1]) ** 0.5  # keep outputs O(1)
        t[name] = v
    if op in ("group_norm", "layer_norm"):
        t["x"] = 2.0 * t["x"] + 0.7  # non-zero mean and non-unit variance
    return t, g


def main():
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    torch.manual_seed(0)
    for dtype, tag in ((torch.float32, "float32"), (torch.float64, "float64")):
        tensors, meta = {}, {}
        for i, (name, op, opts, shapes) in enumerate(CASES):
            base, g = make_inputs(i, op, shapes)
            t = {k: v.to(dtype).requires_grad_(True) for k, v in base.items()}
            y = run(op, opts, t)
            cot = torch.randn(y.shape, generator=g, dtype=torch.float64).to(dtype)
            (y * cot).sum().backward()
            for k, v in t.items():
                tensors[f"{name}.{k}"] = v.detach()
                tensors[f"{name}.grad_{k}"] = v.grad
            tensors[f"{name}.out"] = y.detach()
            tensors[f"{name}.cot"] = cot
            meta[name] = json.dumps(dict(op=op, **opts), sort_keys=True)
        save_safetensors(os.path.join(out, f"kernels_{tag}.safetensors"), tensors, metadata=meta)


if __name__ == "__main__":
    main()

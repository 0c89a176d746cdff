#!/usr/bin/python3
"""Shared helpers for the golden-file generators: a minimal safetensors writer (Debian ships no
safetensors package for Python), so each generator can save torch/numpy arrays by name, the arrays
of the conversion-policy cases that every forediff reader is tested on, and the per-layer parity files
(write_layer_cases) of gen_nn.py and gen_image.py."""
import json
import os
import struct

import numpy as np

_DTYPES = {
    np.dtype("float32"): "F32", np.dtype("float64"): "F64", np.dtype("float16"): "F16",
    np.dtype("int64"): "I64", np.dtype("int32"): "I32", np.dtype("int16"): "I16",
    np.dtype("int8"): "I8", np.dtype("uint8"): "U8", np.dtype("bool"): "BOOL",
}


def to_numpy(value):
    """torch tensors and array-likes to a C-ordered numpy array."""
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    return np.asarray(value, order="C")


def save_safetensors(path, tensors, metadata=None):
    """Writes `tensors` (name -> array) as a safetensors file, atomically."""
    header = {}
    blobs = []
    offset = 0
    for name in sorted(tensors):
        arr = to_numpy(tensors[name])
        if arr.dtype not in _DTYPES:
            raise TypeError(f"{name}: unsupported dtype {arr.dtype}")
        data = arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes()
        header[name] = {"dtype": _DTYPES[arr.dtype], "shape": list(arr.shape),
                        "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * ((8 - len(text) % 8) % 8)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(text)))
        f.write(text)
        for b in blobs:
            f.write(b)
    os.replace(tmp, path)


def load_safetensors(path):
    """Reads a safetensors file into name -> numpy array (and returns the metadata too)."""
    rev = {v: k for k, v in _DTYPES.items()}
    with open(path, "rb") as f:
        raw = f.read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    meta = header.pop("__metadata__", {})
    out = {}
    for name, info in header.items():
        a, b = info["data_offsets"]
        out[name] = np.frombuffer(raw[8 + n + a:8 + n + b], dtype=rev[info["dtype"]]).reshape(info["shape"])
    return out, meta


def conversion_policy_arrays():
    """The values at the edges of forediff's conversion policy (include/forediff/io/dtype.hpp), one array
    a case; gen_io.py writes them as .npy, .npz and safetensors, gen_zarr.py as a zarr group, and
    tests/conversion_policy_cases.hpp expects every reader to refuse or accept the same elements."""
    return {
        "non_integral_f64": np.array([1.0, 2.5], dtype=np.float64),  # 2.5 into an integer
        "two_pow_63_f64": np.array([2.0**63], dtype=np.float64),  # one past INT64_MAX
        "below_two_pow_63_f64": np.array([2.0**63 - 1024, -2.0**63], dtype=np.float64),  # exact in int64
        "two_pow_63_f32": np.array([2.0**63], dtype=np.float32),
        "nan_f32": np.array([0.0, np.nan], dtype=np.float32),
        "inf_f64": np.array([-np.inf], dtype=np.float64),
        "negative_i64": np.array([3, -1], dtype=np.int64),  # into uint8 and bool
        "int64_extremes_i64": np.array([2**63 - 1, -2**63], dtype=np.int64),
        "huge_f64": np.array([1e300], dtype=np.float64),  # past float32's largest finite value
        "integral_f16": np.array([3.0, -2048.0], dtype=np.float16),  # exact in int16
    }


def perturb_affine(module):
    """Norm layers start at weight 1, bias 0; move them so a wrong use of either shows."""
    import torch
    from torch import nn
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, (nn.GroupNorm, nn.LayerNorm)):
                m.weight.add_(0.3 * torch.randn_like(m.weight))
                m.bias.add_(0.3 * torch.randn_like(m.bias))


def write_layer_cases(out, prefix, cases, seed_base):
    """For each (name, module factory, input shape) and dtype, <prefix>_<name>_<f32|f64>.safetensors with
    state.<name> (the state_dict), input, cotangent, output, grad.input and grad.<param name>: the module
    built under torch.manual_seed(seed_base + case index), its norm layers perturbed, run on a random input,
    and the gradients of sum(out * cotangent)."""
    import torch
    for index, (name, factory, in_shape) in enumerate(cases):
        for dtype, tag in ((torch.float32, "f32"), (torch.float64, "f64")):
            torch.manual_seed(seed_base + index)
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
            save_safetensors(os.path.join(out, f"{prefix}_{name}_{tag}.safetensors"), tensors,
                             {"module": repr(module)})

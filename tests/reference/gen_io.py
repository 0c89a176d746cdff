#!/usr/bin/python3
"""Golden files for the io/ tests (test_io_npy, test_io_safetensors), written by numpy (and torch for
bfloat16 rounding): .npy files of several dtypes and format versions, a fortran-ordered and a
big-endian array, .npz archives (stored and deflated), safetensors files of every dtype, the
conversion-policy cases in every format, and the expected values of all of them in io_expected.json."""
import json
import os
import struct
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import golden  # noqa: E402

out = sys.argv[1]
os.makedirs(out, exist_ok=True)
rng = np.random.default_rng(1234)
expected = {}


def path(name):
    return os.path.join(out, name)


def remember(key, arr):
    arr = np.asarray(arr)
    values = arr.astype(np.float64) if arr.dtype.kind == "f" else arr.astype(np.int64)
    expected[key] = {"shape": list(arr.shape), "values": [v.item() for v in values.reshape(-1)]}


def bf16_bits(x32):
    """float32 -> bfloat16 bit patterns, round to nearest even (torch when present, else numpy bits)."""
    try:
        import torch
        return torch.from_numpy(np.ascontiguousarray(x32)).to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16)
    except ImportError:
        bits = x32.view(np.uint32).astype(np.uint64)
        rounded = ((bits + 0x7FFF + ((bits >> 16) & 1)) >> 16).astype(np.uint16)
        nan = np.isnan(x32)
        rounded[nan] = ((bits[nan] >> 16) | 0x40).astype(np.uint16)
        return rounded


def bf16_decode(bits16):
    return (bits16.astype(np.uint32) << 16).view(np.float32)


# ---- arrays shared by the npy, npz and safetensors files ----
arrays = {
    "f32": rng.standard_normal((3, 4)).astype(np.float32),
    "f64": rng.standard_normal((2, 3, 2)),
    "f16": rng.standard_normal((5,)).astype(np.float16),
    "i64": np.array([0, 1, -1, 2**63 - 1, -2**63, 123456789012], dtype=np.int64),
    "i32": np.array([[0, -5, 7], [2**31 - 1, -2**31, 42]], dtype=np.int32),
    "i16": np.array([-32768, 32767, 3], dtype=np.int16),
    "i8": np.array([-128, 127, 0, -3], dtype=np.int8),
    "u8": np.array([[0, 255], [17, 128]], dtype=np.uint8),
    "bool": np.array([True, False, True, True, False]),
    "scalar": np.array(3.25, dtype=np.float64),
    "empty": np.zeros((0, 3), dtype=np.float32),
}
for k, a in arrays.items():
    remember(k, a)
    np.save(path(f"io_{k}.npy"), a)

# Format versions 2.0 and 3.0 (numpy writes them only when asked).
for version in [(2, 0), (3, 0)]:
    with open(path(f"io_v{version[0]}.npy"), "wb") as f:
        np.lib.format.write_array(f, arrays["f32"], version=version)

# Layouts the reader must refuse with a clear message.
np.save(path("io_fortran.npy"), np.asfortranarray(rng.standard_normal((3, 4)).astype(np.float32)))
np.save(path("io_bigendian.npy"), arrays["f32"].astype(">f4"))

# Archives: stored (np.savez) and deflated (np.savez_compressed), keyword and positional names.
big = np.arange(10000, dtype=np.float64) * 0.25 - 7.0  # compressible
remember("big", big)
np.savez(path("io_savez.npz"), f32=arrays["f32"], i64=arrays["i64"], u8=arrays["u8"])
np.savez_compressed(path("io_savez_compressed.npz"), big=big, f64=arrays["f64"], bool=arrays["bool"])
np.savez(path("io_savez_positional.npz"), arrays["i32"], arrays["f16"])

# ---- safetensors ----
# (golden.to_numpy makes 0-d arrays 1-d, so the 0-d tensor goes into the hand-written file below.)
st = {k: arrays[k] for k in ["f32", "f64", "f16", "i64", "i32", "i16", "i8", "u8", "bool", "empty"]}
golden.save_safetensors(path("io_golden.safetensors"), st, metadata={"format": "pt", "note": "golden io"})

# BF16 (numpy has no bfloat16): written by hand with an unpadded header, so the data buffer starts at
# an odd offset and every tensor is misaligned.
bf_src = rng.standard_normal((4, 3)).astype(np.float32)
bf = bf16_bits(bf_src)
remember("bf16", bf16_decode(bf))
odd = np.array([1.5, -2.25, 1e-3], dtype=np.float32)
remember("odd_f32", odd)
blobs = [("bf16", "BF16", [4, 3], bf.astype("<u2").tobytes()), ("odd_f32", "F32", [3], odd.astype("<f4").tobytes()),
         ("scalar", "F64", [], arrays["scalar"].astype("<f8").tobytes())]
header, offset = {}, 0
for name, dt, shape, data in blobs:
    header[name] = {"dtype": dt, "shape": shape, "data_offsets": [offset, offset + len(data)]}
    offset += len(data)
text = json.dumps(header, separators=(",", ":")).encode()
if (8 + len(text)) % 2 == 0:
    text += b" "
with open(path("io_bf16.safetensors"), "wb") as f:
    f.write(struct.pack("<Q", len(text)) + text + b"".join(b for *_, b in blobs))

# ---- the conversion policy's edge cases (golden.conversion_policy_arrays) ----
policy = golden.conversion_policy_arrays()
for k, a in policy.items():
    np.save(path(f"io_policy_{k}.npy"), a)
np.savez(path("io_policy.npz"), **policy)
golden.save_safetensors(path("io_policy.safetensors"), policy)

# ---- half and bfloat16 rounding tables ----
special = np.array([0.0, -0.0, 1.0, -1.0, 65504.0, 65519.0, 65520.0, 1e6, -1e6, 2.0**-24, 2.0**-25,
                    1.5 * 2.0**-25, 2.0**-26, 2.0**-14, 2.0**-14 - 2.0**-24, 3 * 2.0**-25,
                    1 + 2.0**-11, 1 + 3 * 2.0**-11, 1 + 2.0**-8, 1 + 3 * 2.0**-8, 3.4e38, -3.4e38,
                    1e-40, np.inf, -np.inf, np.nan], dtype=np.float32)
random = (rng.choice([-1.0, 1.0], 4000) * 2.0 ** rng.uniform(-30, 18, 4000)).astype(np.float32)
rnd = np.concatenate([special, random])
np.save(path("io_round_in.npy"), rnd)
with np.errstate(over="ignore"):
    f16 = rnd.astype(np.float16)
np.save(path("io_round_f16_bits.npy"), f16.view(np.uint16).astype(np.int32))
np.save(path("io_round_bf16_bits.npy"), bf16_bits(rnd).astype(np.int32))
# Every half bit pattern decoded by numpy.
all_half = np.arange(65536, dtype=np.uint32).astype(np.uint16)
np.save(path("io_half_decoded.npy"), all_half.view(np.float16).astype(np.float32))

with open(path("io_expected.json"), "w") as f:
    json.dump(expected, f)

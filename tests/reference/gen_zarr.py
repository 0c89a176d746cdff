#!/usr/bin/python3
"""Golden zarr stores for test_zarr and test_data, written by python zarr exactly as DP3 writes its
datasets, plus the expected arrays as raw little-endian .bin files described by expected.json
({"name": {"dtype": "<f4", "shape": [...]}}), an independent Python version of DP3's sequence sampler
windows (written from the rules of DP3's diffusion_policy_3d/common/sampler.py) and a numpy farthest
point sampling.

Usage: gen_zarr.py OUT_DIR   (writes OUT_DIR/zarr/...)"""
import json
import os
import shutil
import sys

import numcodecs
import numpy as np
import zarr

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import golden  # noqa: E402

out_root = os.path.join(sys.argv[1], "zarr")
if os.path.exists(out_root):
    shutil.rmtree(out_root)
os.makedirs(out_root)
expected = {}


def save_bin(name, arr):
    """Stores arr as OUT/zarr/<name>.bin (C order, little-endian) and records dtype and shape."""
    arr = np.ascontiguousarray(arr)
    if arr.dtype == np.bool_:
        typestr = "|b1"
    else:
        arr = arr.astype(arr.dtype.newbyteorder("<"))
        typestr = arr.dtype.str
    path = os.path.join(out_root, name + ".bin")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    arr.tofile(path)
    expected[name] = {"dtype": typestr, "shape": list(arr.shape)}


rng = np.random.default_rng(1234)
blosc = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=1)

# ---- a DP3 dataset, written the way DP3's demonstration scripts write it ----
episode_lengths = [80, 90, 80]  # 250 frames: chunks of 100 leave a partial edge chunk of 50
T = sum(episode_lengths)
episode_ends = np.cumsum(episode_lengths).astype(np.int64)
point_cloud = rng.normal(size=(T, 64, 6)).astype(np.float32)
point_cloud[..., 3:] = rng.integers(0, 256, size=(T, 64, 3)).astype(np.float32)
state = rng.normal(size=(T, 9)).astype(np.float32)
action = rng.uniform(-1, 1, size=(T, 4)).astype(np.float32)
img = rng.integers(0, 256, size=(T, 8, 8, 3)).astype(np.uint8)
depth = rng.uniform(0, 2, size=(T, 8, 8)).astype(np.float32)

for name, comp in (("dp3_blosc.zarr", blosc), ("dp3_raw.zarr", None)):
    root = zarr.group(os.path.join(out_root, name))
    data = root.create_group("data")
    meta = root.create_group("meta")
    data.create_dataset("point_cloud", data=point_cloud, chunks=(100, 64, 6), dtype="float32",
                        overwrite=True, compressor=comp)
    data.create_dataset("state", data=state, chunks=(100, 9), dtype="float32", overwrite=True,
                        compressor=comp)
    data.create_dataset("action", data=action, chunks=(100, 4), dtype="float32", overwrite=True,
                        compressor=comp)
    data.create_dataset("img", data=img, chunks=(100, 8, 8, 3), dtype="uint8", overwrite=True,
                        compressor=comp)
    data.create_dataset("depth", data=depth, chunks=(100, 8, 8), dtype="float32", overwrite=True,
                        compressor=comp)
    meta.create_dataset("episode_ends", data=episode_ends, dtype="int64", overwrite=True,
                        compressor=comp)
    root.attrs["task"] = "golden"
for key, arr in (("point_cloud", point_cloud), ("state", state), ("action", action), ("img", img),
                 ("depth", depth), ("episode_ends", episode_ends)):
    save_bin("dp3/" + key, arr)

# ---- every supported dtype, partial edge chunks on both axes, Blosc and uncompressed ----
dtype_values = {
    "f4": rng.normal(size=(23, 5)).astype(np.float32),
    "f8": rng.normal(size=(23, 5)).astype(np.float64),
    "i8": rng.integers(-2**62, 2**62, size=(23, 5)).astype(np.int64),
    "i4": rng.integers(-2**31, 2**31 - 1, size=(23, 5)).astype(np.int32),
    "u1": rng.integers(0, 256, size=(23, 5)).astype(np.uint8),
    "b1": rng.integers(0, 2, size=(23, 5)).astype(np.bool_),
    "f2": rng.normal(size=(23, 5)).astype(np.float16),
    "i2": rng.integers(-2**15, 2**15, size=(23, 5)).astype(np.int16),
    "i1": rng.integers(-2**7, 2**7, size=(23, 5)).astype(np.int8),
}
for store, comp in (("dtypes_blosc.zarr", numcodecs.Blosc(cname="zstd", clevel=5, shuffle=2)),
                    ("dtypes_raw.zarr", None)):
    root = zarr.group(os.path.join(out_root, store))
    for name, arr in dtype_values.items():
        root.create_dataset(name, data=arr, chunks=(10, 2), dtype=arr.dtype, compressor=comp)
for name, arr in dtype_values.items():
    # float16 values are compared as the float32 values numpy widens them to
    save_bin("dtypes/" + name, arr.astype(np.float32) if arr.dtype == np.float16 else arr)

# Other Blosc inner codecs DP3 users meet (zarr's default is lz4).
misc = zarr.group(os.path.join(out_root, "misc.zarr"))
arr3 = rng.normal(size=(7, 5, 3)).astype(np.float32)
misc.create_dataset("lz4", data=arr3, chunks=(4, 3, 2),
                    compressor=numcodecs.Blosc(cname="lz4", clevel=5, shuffle=1))
misc.create_dataset("zlib_inner", data=arr3, chunks=(4, 3, 2),
                    compressor=numcodecs.Blosc(cname="zlib", clevel=1, shuffle=0))
misc.create_dataset("default_chunks", data=arr3)  # zarr's own choice of chunks and compressor
misc.create_dataset("scalar", data=np.array(2.5, dtype=np.float64), shape=(), compressor=None)
misc.create_dataset("empty", shape=(0, 4), chunks=(10, 4), dtype="float32", compressor=blosc)
save_bin("misc/arr3", arr3)

# '/' dimension separator: chunk keys become nested folders.
nested = zarr.open_array(os.path.join(out_root, "nested.zarr"), mode="w", shape=(7, 5, 3),
                         chunks=(4, 3, 2), dtype="float32", dimension_separator="/",
                         compressor=blosc)
nested[...] = arr3

# ---- the conversion policy's edge cases (golden.conversion_policy_arrays), one array each ----
policy_root = zarr.group(os.path.join(out_root, "policy.zarr"))
for name, arr in golden.conversion_policy_arrays().items():
    policy_root.create_dataset(name, data=arr, chunks=arr.shape, dtype=arr.dtype, compressor=None)

# ---- missing chunks read as fill_value ----
fills = zarr.group(os.path.join(out_root, "fills.zarr"))
base = rng.normal(size=(25, 3)).astype(np.float32)
for name, fill, dtype, comp in (("neg", -7.5, "float32", blosc), ("nan", float("nan"), "float32", None),
                                ("inf", float("inf"), "float64", None), ("int", 42, "int32", blosc),
                                ("none", None, "float32", None), ("bool", True, "bool", None)):
    values = base.astype(dtype) if dtype != "bool" else base > 0
    a = fills.create_dataset(name, data=values, chunks=(10, 3), dtype=dtype, fill_value=fill,
                             compressor=comp)
    os.remove(os.path.join(out_root, "fills.zarr", name, "1.0"))
    if fill is not None:
        save_bin("fills/" + name, a[...])  # what zarr itself reads back
    else:
        # zarr leaves a missing chunk's values undefined when fill_value is null; forediff reads 0.
        expect = values.copy()
        expect[10:20] = 0
        save_bin("fills/" + name, expect)


# ---- DP3's SequenceSampler windows, written independently from its rule (common/sampler.py) ----
def sampler_frames(ends, mask, horizon, pad_before, pad_after):
    """Global frame index of every window row: starts run from -pad_before to L - horizon + pad_after,
    rows outside the episode repeat its first / last frame."""
    rows = []
    begin = 0
    for i, end in enumerate(ends):
        length = int(end) - begin
        if mask[i] and length > 0:
            for s in range(-pad_before, length - horizon + pad_after + 1):
                rows.append([begin + min(max(s + k, 0), length - 1) for k in range(horizon)])
        begin = int(end)
    return np.array(rows, dtype=np.int64).reshape(-1, horizon)


s_lengths = [5, 12, 20, 3, 9, 17]
s_ends = np.cumsum(s_lengths).astype(np.int64)
sT = int(s_ends[-1])
s_state = rng.normal(size=(sT, 3)).astype(np.float32)
s_action = rng.normal(size=(sT, 2)).astype(np.float32)
s_pc = rng.normal(size=(sT, 4, 3)).astype(np.float32)
sroot = zarr.group(os.path.join(out_root, "sampler.zarr"))
sroot.create_group("data")
sroot["data"].create_dataset("state", data=s_state, chunks=(100, 3), compressor=blosc)
sroot["data"].create_dataset("action", data=s_action, chunks=(100, 2), compressor=blosc)
sroot["data"].create_dataset("point_cloud", data=s_pc, chunks=(100, 4, 3), compressor=blosc)
sroot.create_group("meta").create_dataset("episode_ends", data=s_ends, compressor=blosc)
s_mask = [True, False, True, True, True, True]
sampler_cases = []
for case, (h, pb, pa) in enumerate([(16, 1, 7), (4, 0, 0), (6, 2, 3), (8, 7, 7)]):
    frames = sampler_frames(s_ends, s_mask, h, pb, pa)
    save_bin(f"sampler/frames_{case}", frames)
    sampler_cases.append({"horizon": h, "pad_before": pb, "pad_after": pa})
    if case == 0:
        save_bin("sampler/state_windows_0", s_state[frames])
        save_bin("sampler/action_windows_0", s_action[frames])

# n_val = min(max(1, round(n * ratio)), n - 1) with Python's round (half to even).
val_cases = []
for n, ratio in [(10, 0.1), (5, 0.5), (7, 0.5), (1, 0.5), (3, 0.02), (4, 0.9), (2, 0.25), (10, 0.0),
                 (10, 0.25), (9, 0.5), (100, 0.125), (6, 0.75)]:
    n_val = 0 if ratio <= 0 else min(max(1, round(n * ratio)), n - 1)
    val_cases.append({"n_episodes": n, "val_ratio": ratio, "n_val": n_val})


# ---- farthest point sampling, DP3's semantics, in float32 numpy ----
def fps_numpy(points, k):
    xyz = points[:, :3].astype(np.float32)
    dists = np.full(xyz.shape[0], np.inf, dtype=np.float32)
    chosen = [0]
    for _ in range(1, k):
        d = xyz - xyz[chosen[-1]]
        d2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
        dists = np.minimum(dists, d2)
        chosen.append(int(np.argmax(dists)))  # argmax gives the first maximum on ties
    return np.array(chosen, dtype=np.int64)


def dp3_point_cloud_sampling(points, k):
    if points.shape[0] <= k:
        pad = np.zeros((k - points.shape[0], points.shape[1]), dtype=points.dtype)
        return np.concatenate([points, pad], axis=0), None
    idx = fps_numpy(points, k)
    return points[idx], idx


grid = rng.integers(0, 4, size=(60, 3)).astype(np.float32)  # many exact ties and duplicates
fps_cases = {"random": (rng.normal(size=(500, 6)).astype(np.float32), 128),
             "ties": (grid, 20),
             "padded": (rng.normal(size=(10, 6)).astype(np.float32), 16),
             "exact": (rng.normal(size=(16, 3)).astype(np.float32), 16)}
fps_meta = {}
for name, (cloud, k) in fps_cases.items():
    sampled, idx = dp3_point_cloud_sampling(cloud, k)
    save_bin(f"fps/{name}_input", cloud)
    save_bin(f"fps/{name}_output", sampled)
    if idx is not None:
        save_bin(f"fps/{name}_indices", idx)
    fps_meta[name] = {"k": k, "has_indices": idx is not None}

with open(os.path.join(out_root, "expected.json"), "w") as f:
    json.dump({"arrays": expected, "sampler": {"episode_mask": s_mask, "cases": sampler_cases},
               "val_mask": val_cases, "fps": fps_meta}, f, indent=1)
print("gen_zarr: wrote", len(expected), "expected arrays")

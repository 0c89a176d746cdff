#!/usr/bin/python3
"""Checks that a zarr store written by forediff reads back in python zarr exactly as intended, and that
DP3's loader path (zarr.open + copy_store into memory, as ReplayBuffer.copy_from_path does) accepts it.

Usage: check_zarr_roundtrip.py STORE EXPECTED_JSON
EXPECTED_JSON: {"arrays": {"data/action": {"dtype": "<f4", "shape": [...], "chunks": [...],
                 "compressor": null | {"cname": "zstd", "clevel": 3, "shuffle": 1},
                 "values": [flat, C order], "attrs": {...}?}},
                "groups": ["data", "meta"], "root_attrs": {...}?}
Exits 0 when everything matches, 1 (printing each mismatch) otherwise."""
import json
import sys

import numpy as np
import zarr

store_path, expected_path = sys.argv[1], sys.argv[2]
with open(expected_path) as f:
    expected = json.load(f)
errors = []

root = zarr.open(store_path, mode="r")
for g in expected.get("groups", []):
    if not isinstance(root.get(g), zarr.hierarchy.Group):
        errors.append(f"group {g} missing")
if "root_attrs" in expected and dict(root.attrs) != expected["root_attrs"]:
    errors.append(f"root attrs {dict(root.attrs)} != {expected['root_attrs']}")

for name, spec in expected["arrays"].items():
    arr = root.get(name)
    if not isinstance(arr, zarr.core.Array):
        errors.append(f"array {name} missing")
        continue
    if arr.dtype != np.dtype(spec["dtype"]):
        errors.append(f"{name}: dtype {arr.dtype.str} != {spec['dtype']}")
    if list(arr.shape) != spec["shape"]:
        errors.append(f"{name}: shape {arr.shape} != {spec['shape']}")
    if list(arr.chunks) != spec["chunks"]:
        errors.append(f"{name}: chunks {arr.chunks} != {spec['chunks']}")
    comp = spec["compressor"]
    if comp is None:
        if arr.compressor is not None:
            errors.append(f"{name}: compressor {arr.compressor} != None")
    else:
        c = arr.compressor
        if c is None or c.codec_id != "blosc" or c.cname != comp["cname"] or c.clevel != comp["clevel"] \
                or c.shuffle != comp["shuffle"]:
            errors.append(f"{name}: compressor {c} != {comp}")
    want = np.array(spec["values"], dtype=np.dtype(spec["dtype"])).reshape(spec["shape"])
    got = arr[...]
    if not np.array_equal(got, want, equal_nan=arr.dtype.kind == "f"):
        errors.append(f"{name}: values differ (first got {got.ravel()[:5]}, want {want.ravel()[:5]})")
    if "attrs" in spec and dict(arr.attrs) != spec["attrs"]:
        errors.append(f"{name}: attrs {dict(arr.attrs)} != {spec['attrs']}")

# DP3's ReplayBuffer.copy_from_path: open read-only, copy chunks unchanged into a MemoryStore.
mem = zarr.MemoryStore()
src = zarr.open(store_path, mode="r").store
for name in expected["arrays"]:
    zarr.copy_store(src, mem, source_path="/" + name, dest_path="/" + name, if_exists="replace")
mem_root = zarr.group(store=mem)
for name, spec in expected["arrays"].items():
    try:
        got = mem_root[name][...]
        want = np.array(spec["values"], dtype=np.dtype(spec["dtype"])).reshape(spec["shape"])
        if not np.array_equal(got, want, equal_nan=got.dtype.kind == "f"):
            errors.append(f"{name}: values differ after copy_store")
    except Exception as e:  # noqa: BLE001 - report any loader failure
        errors.append(f"{name}: copy_store path failed: {e}")

for e in errors:
    print("check_zarr_roundtrip:", e)
sys.exit(1 if errors else 0)

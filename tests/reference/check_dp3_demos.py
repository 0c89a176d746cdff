#!/usr/bin/python3
"""Checks that a demonstration store reads with python3-zarr exactly like DP3's demonstrations:
usage: check_dp3_demos.py STORE EPISODES POINTS EPISODE_LENGTH. Exits non-zero with a message on any
difference (layout, dtypes, chunks, compressor, episode ends, finite values)."""
import sys

import numpy as np
import zarr


def fail(msg):
    print(f"check_dp3_demos: {msg}")
    sys.exit(1)


store, episodes, points, length = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
root = zarr.open(store, mode="r")
# DP3's ReplayBuffer.copy_from_path reads the store this way.
rb = zarr.group(zarr.MemoryStore())
zarr.copy_store(source=root.store, dest=rb.store, if_exists="replace")
expect = {"data/point_cloud": (np.float32, (points, 6)), "data/state": (np.float32, (9,)),
          "data/action": (np.float32, (4,)), "meta/episode_ends": (np.int64, ())}
frames = episodes * length
for key, (dtype, tail) in expect.items():
    if key not in rb:
        fail(f"{key} missing")
    a = root[key]
    if a.dtype != dtype:
        fail(f"{key} has dtype {a.dtype}, expected {np.dtype(dtype)}")
    n = episodes if key == "meta/episode_ends" else frames
    if a.shape != (n,) + tail:
        fail(f"{key} has shape {a.shape}, expected {(n,) + tail}")
    if a.chunks[0] != 100 or a.chunks[1:] != tail:
        fail(f"{key} has chunks {a.chunks}, expected (100,) + {tail}")
    c = a.compressor
    if c is None or c.codec_id != "blosc" or c.cname != "zstd" or c.clevel != 3 or c.shuffle != 1:
        fail(f"{key} compressor {c}, expected Blosc zstd level 3 with byte shuffle")
    if not np.all(np.isfinite(rb[key][:])):
        fail(f"{key} has non-finite values")
ends = rb["meta/episode_ends"][:]
if list(ends) != [length * (i + 1) for i in range(episodes)]:
    fail(f"episode_ends {list(ends)}, expected every {length} frames")
print("check_dp3_demos: ok")

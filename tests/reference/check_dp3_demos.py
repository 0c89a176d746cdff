#!/usr/bin/python3
"""Checks that a demonstration store reads with python3-zarr exactly like DP3's demonstrations:
usage: check_dp3_demos.py STORE EPISODES POINTS EPISODE_LENGTH [--frame-records] [--adroit ACTION_DIM].
Exits non-zero with a message on any difference (layout, dtypes, chunks, compressor, episode ends, finite
values). With --frame-records the store must also hold DP3's data/img (uint8, 128x128x3), data/depth
(float32, metres) and data/full_state (float32, 39 values). --adroit checks DP3's Adroit layout instead:
state 24, action ACTION_DIM (each in [-1, 1], the clipped action), and with --frame-records 84x84
images and depth and no full_state."""
import sys

import numpy as np
import zarr


def fail(msg):
    print(f"check_dp3_demos: {msg}")
    sys.exit(1)


store, episodes, points, length = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
frame_records = "--frame-records" in sys.argv[5:]
adroit_action = int(sys.argv[sys.argv.index("--adroit") + 1]) if "--adroit" in sys.argv[5:] else 0
state_dim, action_dim, image, full_state = (24, adroit_action, 84, 0) if adroit_action else (9, 4, 128, 39)
root = zarr.open(store, mode="r")
# DP3's ReplayBuffer.copy_from_path reads the store this way.
rb = zarr.group(zarr.MemoryStore())
zarr.copy_store(source=root.store, dest=rb.store, if_exists="replace")
expect = {"data/point_cloud": (np.float32, (points, 6)), "data/state": (np.float32, (state_dim,)),
          "data/action": (np.float32, (action_dim,)), "meta/episode_ends": (np.int64, ())}
if frame_records:
    expect.update({"data/img": (np.uint8, (image, image, 3)), "data/depth": (np.float32, (image, image))})
    if full_state:
        expect["data/full_state"] = (np.float32, (full_state,))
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
if frame_records:
    img, depth = rb["data/img"][:], rb["data/depth"][:]
    if img.max() == img.min():
        fail("data/img is uniform")
    if adroit_action:
        # Metres: the table and floor lie within a few metres of the camera (pen's background reaches the
        # far plane, about 90 m).
        if not (depth.min() > 0.3 and np.median(depth) < 5 and depth.max() < 100):
            fail(f"data/depth implausible: min {depth.min()} m, median {np.median(depth)} m, max {depth.max()} m")
        action = rb["data/action"][:]
        if action.min() < -1 or action.max() > 1:
            fail(f"data/action leaves [-1, 1]: {action.min()} .. {action.max()}")
    else:
        # Scene pixels lie within a few metres, and so does the background within DP3's far plane (zfar
        # 1.5 extents, about 3.35 m), not tens of metres away as with the scene files' own clip planes.
        if not (depth.min() > 0.05 and np.median(depth) < 5 and depth.max() < 4):
            fail(f"data/depth implausible: min {depth.min()} m, median {np.median(depth)} m, max {depth.max()} m")
        # The agent_pos is read off the full state: hand xyz = full_state[0:3].
        if not np.allclose(rb["data/full_state"][:, :3], rb["data/state"][:, :3], atol=1e-5):
            fail("data/full_state[:, :3] differs from the hand position in data/state")
ends = rb["meta/episode_ends"][:]
if list(ends) != [length * (i + 1) for i in range(episodes)]:
    fail(f"episode_ends {list(ends)}, expected every {length} frames")
print("check_dp3_demos: ok")

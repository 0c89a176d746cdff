#!/usr/bin/python3
"""Checks that a demonstration store reads with python3-zarr exactly like DP3's demonstrations:
usage: check_dp3_demos.py STORE EPISODES POINTS EPISODE_LENGTH [--frame-records] [--adroit ACTION_DIM].
Exits non-zero with a message on any difference (layout, dtypes, chunks, compressor, episode ends, finite
values). With --frame-records the store must also hold DP3's data/img (uint8, 128x128x3), data/depth
(float32, metres) and data/full_state (float32, 39 values). --adroit checks DP3's Adroit layout instead:
state 24, action ACTION_DIM (each in [-1, 1], the clipped action), and with --frame-records 84x84
images and depth and no full_state.

With --frame-records the store's "camera" attribute must state each array's row order as DP3 stores it
(MetaWorld: data/img and data/depth bottom-up; Adroit: data/img bottom-up, data/depth top-down), and the
recorded frames must give the recorded clouds: the first and last frames' depth, read in the row order
the attribute states and back-projected with its intrinsics and pose into its crop box, holds every
recorded point (within 0.1 mm) with the colour of the pixel data/img has there, and as many points as
the cloud keeps."""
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
if frame_records:
    cam = root.attrs.get("camera")
    if cam is None:
        fail("the store has no 'camera' attribute")
    want_rows = {"image_rows": "bottom-up", "depth_rows": "top-down" if adroit_action else "bottom-up"}
    for key, want in want_rows.items():
        if cam.get(key) != want:
            fail(f"camera attribute '{key}' is {cam.get(key)!r}, DP3 stores {want}")
    M = np.array(cam["camera_to_world"], dtype=np.float64).reshape(4, 4)
    lo, hi = np.array(cam["crop_min"]), np.array(cam["crop_max"])
    cloud = rb["data/point_cloud"]
    for t in (0, len(depth) - 1):
        d = depth[t][::-1] if cam["depth_rows"] == "bottom-up" else depth[t]
        rgb = img[t][::-1] if cam["image_rows"] == "bottom-up" else img[t]
        v, u = np.mgrid[0:d.shape[0], 0:d.shape[1]]
        z = d.astype(np.float64)
        opt = np.stack([(u - cam["cx"]) / cam["fx"] * z, (v - cam["cy"]) / cam["fy"] * z, z], -1).reshape(-1, 3)
        world = opt @ M[:3, :3].T + M[:3, 3]
        keep = (z.reshape(-1) > 0) & np.all((world > lo) & (world < hi), axis=1)
        pts, cols = world[keep], rgb.reshape(-1, 3)[keep].astype(np.float64)
        rec = cloud[t].astype(np.float64)
        rec = rec[np.any(rec != 0, axis=1)]
        if len(rec) != min(points, len(pts)):
            fail(f"frame {t}: the cloud keeps {len(rec)} points, its depth gives {len(pts)} inside the crop box")
        sq = (rec[:, :3] ** 2).sum(1)[:, None] + (pts ** 2).sum(1)[None, :] - 2 * rec[:, :3] @ pts.T
        near = sq.argmin(axis=1)
        worst = np.sqrt(max(sq[np.arange(len(rec)), near].max(), 0)) if len(rec) else 0
        if worst > 1e-4:
            fail(f"frame {t}: recorded points lie up to {worst} m from the depth's back-projection in the "
                 "attribute's row order")
        if not np.array_equal(rec[:, 3:], cols[near]):
            fail(f"frame {t}: recorded point colours differ from data/img in the attribute's row order")
ends = rb["meta/episode_ends"][:]
if list(ends) != [length * (i + 1) for i in range(episodes)]:
    fail(f"episode_ends {list(ends)}, expected every {length} frames")
print("check_dp3_demos: ok")

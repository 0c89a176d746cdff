#!/usr/bin/python3
"""Puts your own robot demonstrations into DP3's zarr layout, ready for DP3's training code and for
forediff's ReplayBuffer.

Input: a folder of episodes, one .npz file per episode (sorted by file name), each holding arrays with
a leading time axis T:
    point_cloud  float (T, N, 3 or 6)  xyz [+ rgb 0..255], in the robot base frame, metres
    state        float (T, Ds)         proprioception (joint positions, gripper, ...)
    action       float (T, Da)         the command sent at each step
    img          uint8 (T, H, W, 3)    optional
    depth        float (T, H, W)       optional
Any other array with a leading axis T is copied too (use --keys to choose).

Output: STORE.zarr with data/<key> (Blosc zstd level 3, byte shuffle, chunks of 100 frames, exactly as
DP3's demonstration scripts write them) and meta/episode_ends (int64, cumulative end of each episode).

Optional point-cloud preprocessing, as DP3 does at collection time: --crop xmin ymin zmin xmax ymax zmax
keeps xmin < x < xmax (per axis, strict as in DP3's env wrappers), then --num-points K applies farthest
point sampling on xyz (start at point 0; clouds with <= K points are zero-padded).

Examples:
    tools/convert_to_dp3_zarr.py --make-example /tmp/my_episodes       # writes 3 fake episodes to try
    tools/convert_to_dp3_zarr.py /tmp/my_episodes /tmp/my_task.zarr --num-points 512
"""
import argparse
import glob
import os
import shutil
import sys

import numcodecs
import numpy as np
import zarr

CHUNK_FRAMES = 100


def farthest_point_sampling(points, k):
    """DP3's point_cloud_sampling(points, k, 'fps') on one (N, C) cloud."""
    if points.shape[0] <= k:
        pad = np.zeros((k - points.shape[0], points.shape[1]), dtype=points.dtype)
        return np.concatenate([points, pad], axis=0)
    xyz = points[:, :3].astype(np.float32)
    dists = np.full(xyz.shape[0], np.inf, dtype=np.float32)
    chosen = [0]
    for _ in range(1, k):
        d = xyz - xyz[chosen[-1]]
        dists = np.minimum(dists, d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
        chosen.append(int(np.argmax(dists)))
    return points[np.array(chosen)]


def preprocess_cloud(cloud, crop, num_points):
    if crop is not None:
        lo, hi = np.array(crop[:3]), np.array(crop[3:])
        keep = np.all(cloud[:, :3] > lo, axis=1) & np.all(cloud[:, :3] < hi, axis=1)
        cloud = cloud[keep]
    if num_points is not None:
        cloud = farthest_point_sampling(cloud, num_points)
    return cloud


def load_episodes(folder, keys):
    files = sorted(glob.glob(os.path.join(folder, "*.npz")))
    if not files:
        sys.exit(f"convert_to_dp3_zarr: no .npz episodes in {folder}")
    episodes = []
    for f in files:
        with np.load(f) as z:
            ep = {k: z[k] for k in (keys or z.files)}
        lengths = {k: v.shape[0] for k, v in ep.items()}
        if len(set(lengths.values())) != 1:
            sys.exit(f"convert_to_dp3_zarr: {f}: arrays disagree on the number of frames: {lengths}")
        for required in ("point_cloud", "state", "action"):
            if required not in ep:
                print(f"convert_to_dp3_zarr: warning: {f} has no '{required}' (DP3 trains on it)")
        episodes.append(ep)
    names = set(episodes[0])
    for f, ep in zip(files, episodes):
        if set(ep) != names:
            sys.exit(f"convert_to_dp3_zarr: {f} holds {sorted(ep)}, the first episode {sorted(names)}")
    return files, episodes


def write_store(episodes, out, crop, num_points):
    if os.path.exists(out):
        shutil.rmtree(out)
    root = zarr.group(out)
    data = root.create_group("data")
    meta = root.create_group("meta")
    compressor = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=1)
    for key in sorted(episodes[0]):
        parts = []
        for ep in episodes:
            arr = ep[key]
            if key == "point_cloud" and (crop is not None or num_points is not None):
                arr = np.stack([preprocess_cloud(c, crop, num_points) for c in arr])
            parts.append(arr)
        full = np.concatenate(parts, axis=0)
        if full.dtype.kind == "f":
            full = full.astype(np.float32)  # DP3 stores float32 everywhere
        chunks = (CHUNK_FRAMES,) + full.shape[1:]
        data.create_dataset(key, data=full, chunks=chunks, dtype=full.dtype, overwrite=True,
                            compressor=compressor)
        print(f"  data/{key}: {full.shape} {full.dtype}")
    ends = np.cumsum([next(iter(ep.values())).shape[0] for ep in episodes]).astype(np.int64)
    meta.create_dataset("episode_ends", data=ends, dtype="int64", overwrite=True, compressor=compressor)
    print(f"  meta/episode_ends: {ends.tolist()}")


def make_example(folder, n_episodes=3):
    os.makedirs(folder, exist_ok=True)
    rng = np.random.default_rng(0)
    for e in range(n_episodes):
        t = int(rng.integers(40, 80))
        cloud = rng.uniform(-0.5, 0.5, size=(t, 2000, 6)).astype(np.float32)
        cloud[..., 3:] = rng.integers(0, 256, size=(t, 2000, 3))
        np.savez(os.path.join(folder, f"episode_{e:03d}.npz"), point_cloud=cloud,
                 state=rng.normal(size=(t, 9)).astype(np.float32),
                 action=rng.uniform(-1, 1, size=(t, 4)).astype(np.float32))
    print(f"wrote {n_episodes} example episodes to {folder}")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("episodes", nargs="?", help="folder of per-episode .npz files")
    p.add_argument("store", nargs="?", help="output .zarr folder (replaced if it exists)")
    p.add_argument("--keys", nargs="+", help="arrays to copy (default: all in the episode files)")
    p.add_argument("--num-points", type=int, help="farthest-point-sample each cloud to this many points")
    p.add_argument("--crop", type=float, nargs=6, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                   help="keep only points strictly inside this box (before sampling)")
    p.add_argument("--make-example", metavar="FOLDER", help="write a few synthetic episodes and exit")
    args = p.parse_args()
    if args.make_example:
        make_example(args.make_example)
        return
    if not args.episodes or not args.store:
        p.error("need EPISODES and STORE (or --make-example FOLDER)")
    files, episodes = load_episodes(args.episodes, args.keys)
    print(f"converting {len(files)} episodes from {args.episodes} to {args.store}")
    write_store(episodes, args.store, args.crop, args.num_points)


if __name__ == "__main__":
    main()

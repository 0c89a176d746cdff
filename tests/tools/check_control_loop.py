#!/usr/bin/python3
"""example_control_loop end to end on a MetaWorld demonstration store: every cloud the camera pipeline
rebuilds from the recorded depth and colour frames equals the store's data/point_cloud (the one the
environment produced) bit for bit, and with a checkpoint the runner makes one policy call per
n_action_steps frames with finite latencies. Standard library only.

    check_control_loop.py DEMOS_TOOL TRAIN_TOOL EXAMPLE SCRATCH_DIR [CONFIGURED_ASSETS_DIR]

Needs MetaWorld's scene files ($FOREDIFF_METAWORLD_ASSETS, else the folder CMake was configured with);
without them it exits 77 (skipped)."""
import json
import math
import os
import shutil
import subprocess
import sys

demos_tool, train_tool, example, scratch = sys.argv[1:5]
if not os.environ.get("FOREDIFF_METAWORLD_ASSETS") and len(sys.argv) > 5 and sys.argv[5]:
    os.environ["FOREDIFF_METAWORLD_ASSETS"] = sys.argv[5]
if not os.environ.get("FOREDIFF_METAWORLD_ASSETS"):
    print("skipped: FOREDIFF_METAWORLD_ASSETS does not name MetaWorld's scene files (docs/metaworld.md)")
    sys.exit(77)


def run(argv):
    p = subprocess.run(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, universal_newlines=True)
    if p.returncode != 0:
        sys.exit(f"{' '.join(argv)} exited {p.returncode}:\n{p.stdout}")
    return p.stdout


def summary(out):
    return json.loads(out.strip().splitlines()[-1])


shutil.rmtree(scratch, ignore_errors=True)
os.makedirs(scratch)
store = os.path.join(scratch, "reach.zarr")
run([demos_tool, "--task", "metaworld/reach", "--episodes", "1", "--points", "512", "--out", store])

s = summary(run([example, "--demos", store, "--check-clouds", "--threads", "1"]))
if s["frames_with_cloud_difference"] != 0 or s["max_cloud_difference"] != 0 or s["frames"] < 10:
    sys.exit(f"clouds differ from data/point_cloud: {s}")

config = {"policy": {"policy": "dp3", "horizon": 8, "n_obs_steps": 2, "n_action_steps": 4,
                     "encoder_output_dim": 16, "state_mlp_size": [16], "down_dims": [16, 32], "n_groups": 4,
                     "diffusion_step_embed_dim": 8, "num_inference_steps": 3},
          "training": {"seed": 1, "batch_size": 8, "num_epochs": 1, "max_steps": 2, "val_ratio": 0.0,
                       "checkpoint_every_epochs": 100000, "val_every_epochs": 100000},
          "data": {"num_points": 512}}
with open(os.path.join(scratch, "dp3.json"), "w") as f:
    json.dump(config, f)
run([train_tool, "--config", os.path.join(scratch, "dp3.json"), "--data", store, "--out",
     os.path.join(scratch, "dp3"), "--threads", "1"])
out = run([example, "--demos", store, "--checkpoint", os.path.join(scratch, "dp3", "checkpoint.safetensors"),
           "--threads", "1", "--check-clouds"])
s = summary(out)
calls = math.ceil(s["frames"] / 4)
if s["policy_calls"] != calls or out.count("frame ") != calls:
    sys.exit(f"expected {calls} policy calls over {s['frames']} frames: {s}")
for key in ("observe_ms_median", "act_ms_median", "mean_abs_action_error_vs_expert"):
    if not (math.isfinite(s[key]) and s[key] > 0):
        sys.exit(f"{key} is {s[key]}: {s}")
print(f"check_control_loop: {s['frames']} clouds equal the recorded ones; {calls} policy calls; {s}")

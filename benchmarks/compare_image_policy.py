#!/usr/bin/python3
"""PyTorch against forediff on the same full-size image Diffusion Policy and inputs, in one run: one whole
predict_action (robomimic's encoder on 2 frames of one 84 x 84 camera centre-cropped to 76, then 8 DDIM
steps of the U-Net 512/1024/2048; the issue's and upstream's defaults) per action.

usage: compare_image_policy.py FOREDIFF_INFER [--threads 2] [--repeats 3] [--batch 1]
                               [--weights f32,bf16] [--workdir DIR]

1. Builds the PyTorch twin of the hybrid image policy (tests/reference/gen_image_policy.py's full-size
   policy: robomimic's ObservationEncoder of tests/reference/torch_image_encoders.py and the U-Net of
   tests/reference/torch_policies.py, DDIM with epsilon) and writes its checkpoint, an observation file
   (pixel values, agent_pos, the initial noise) and its actions.
2. Times the twin's predict_action eager under no_grad: the median of --repeats after a warm-up.
3. Runs FOREDIFF_INFER on the same files in each --weights mode (the planned path; `zoo` the module
   forward) with --benchmark REPEATS, compares forediff's actions with PyTorch's and prints the
   speed-ups (compare_pytorch_inference.py's comparison, shared). Needs about 1.5 GB in the work folder
   (default: a temporary one, removed afterwards).
On a machine shared with other work, run with OMP_WAIT_POLICY=passive (set for forediff-infer here).
"""
import argparse
import json
import os
import sys

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "tests", "reference"))
import compare_pytorch_inference as cpi  # noqa: E402
import gen_image_policy  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("infer")
    ap.add_argument("--weights", default="f32,bf16",
                    help="comma-separated forediff-infer --weights modes (f32, bf16, bf16-avx512, int8-vnni, "
                         "bf16-amx, int8-amx where the CPU has them, zoo)")
    cpi.common_arguments(ap)
    a = ap.parse_args()
    workdir, tmp = cpi.work_folder(a, "forediff-compare-image-")
    cfg = gen_image_policy.full_config()
    policy, images, agent_pos, noise = gen_image_policy.write_policy(workdir, cfg, 23, a.batch)
    checkpoint = os.path.join(workdir, "image_policy_checkpoint.safetensors")
    obs_path = os.path.join(workdir, "image_policy_obs.safetensors")
    params = sum(p.numel() for p in policy.parameters())

    # ---- PyTorch
    torch_action, _ = policy.predict_action(images, agent_pos, noise)
    torch_action_ms = cpi.time_fn(lambda: policy.predict_action(images, agent_pos, noise), a.repeats)
    print(f"pytorch {torch.__version__}: image policy {params / 1e6:.1f} M parameters, batch {a.batch}, "
          f"{a.threads} threads, checkpoint {checkpoint}")
    print(f"  predict_action eager {torch_action_ms:9.1f} ms  (encoder + {cfg['num_inference_steps']} DDIM steps)")

    # ---- forediff: predict_action on the same checkpoint and observations
    result = {"torch_predict_action_ms": torch_action_ms}
    cpi.compare_predict_action(a.infer, checkpoint, obs_path, workdir, a.weights.split(","), a.threads, a.repeats,
                               torch_action, torch_action_ms, result)
    print(json.dumps(result))
    if tmp:
        tmp.cleanup()


if __name__ == "__main__":
    main()

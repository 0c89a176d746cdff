#!/usr/bin/python3
"""PyTorch twin of bench_train_step.cpp: one training step = compute_loss + backward + torch.optim.AdamW on a
fixed batch, of
- --model foresight (BM_TrainStep): the same small ForeDiffusion policy (tests/reference/torch_policies.py,
  policy "foresight", down_dims 64/128/256, horizon 16, n_obs_steps 2, 512 xyz points, state 9, action 4,
  default encoder), batch 128;
- --model image (BM_ImageTrainStep): the full-size image Diffusion Policy
  (tests/reference/gen_image_policy.py's full_config: robomimic's encoder on 2 frames of 84 x 84 cropped
  to 76, U-Net 512/1024/2048, epsilon loss), batch 64.
Prints one JSON line per thread count: {"threads", "median_s", "samples_per_s", "steps"}.

Usage: bench_train_step_torch.py [--model foresight|image] [--threads 1,2] [--steps 5] [--warmup 1]"""
import argparse
import json
import os
import statistics
import sys

import side_by_side as sbs
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "reference"))
import gen_image_policy  # noqa: E402
import torch_policies as tp  # noqa: E402

BATCH, POINTS, TO, H, DA, DS = 128, 512, 2, 16, 4, 9
IMAGE_BATCH = 64
FRAMES = TO + 1  # ForeDiffusion encodes frame TO as the foresight target

CONFIG = {
    "policy": "foresight", "horizon": H, "n_obs_steps": TO, "n_action_steps": 8, "action_dim": DA, "state_dim": DS,
    "use_pc_color": False, "encoder_output_dim": 64, "state_mlp_size": [64, 64], "down_dims": [64, 128, 256],
    "kernel_size": 5, "n_groups": 8, "diffusion_step_embed_dim": 128, "num_inference_steps": 10,
    "noise_scheduler": {"type": "ddim", "num_train_timesteps": 100, "prediction_type": "sample",
                        "clip_sample": True},
    "foresight": {"injection": "early", "beta": 0.1, "detach_target": False},
}


def foresight_step(gen):
    """The small ForeDiffusion policy's training loss on a fixed batch: (policy, loss function, batch)."""
    policy = tp.Policy(CONFIG)
    policy.train()
    pc = torch.rand(BATCH, FRAMES, POINTS, 3, generator=gen) - 0.5
    state = torch.randn(BATCH, FRAMES, DS, generator=gen)
    action = torch.rand(BATCH, H, DA, generator=gen) * 2 - 1
    policy.fit_normalizer(torch.rand(4096, 3, generator=gen) - 0.5, torch.randn(1024, DS, generator=gen),
                          torch.rand(1024, DA, generator=gen) * 2 - 1)

    def loss(noise, timesteps):
        return policy.compute_loss(pc, state, action, noise, timesteps)[2]
    return policy, loss, BATCH


def image_step(gen):
    """The full-size image policy's training loss on a fixed batch: (policy, loss function, batch)."""
    cfg = gen_image_policy.full_config()
    policy = gen_image_policy.ImagePolicy(cfg)
    policy.train()
    for crop in policy.obs_encoder.obs_randomizers.values():
        crop.eval()  # the twin's centre crop (a random one costs the same)
    policy.normalizer = {"agent_pos": tp.fit_limits(torch.randn(1024, DS, generator=gen)),
                         "action": tp.fit_limits(torch.rand(1024, DA, generator=gen) * 2 - 1)}
    c, ih, iw = cfg["image"]["shape"]
    images = {"image": torch.randint(0, 256, (IMAGE_BATCH, TO, c, ih, iw), generator=gen).float()}
    state = torch.randn(IMAGE_BATCH, TO, DS, generator=gen)
    action = torch.rand(IMAGE_BATCH, H, DA, generator=gen) * 2 - 1

    def loss(noise, timesteps):
        return policy.compute_loss(images, state, action, noise, timesteps)
    return policy, loss, IMAGE_BATCH


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", choices=["foresight", "image"], default="foresight")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    args = ap.parse_args()

    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    policy, loss_of, batch = (foresight_step if args.model == "foresight" else image_step)(gen)
    # DP3's optimiser settings (3D-Diffusion-Policy/diffusion_policy_3d/config/dp3.yaml; diffusion_policy's
    # are the same).
    optim = torch.optim.AdamW(policy.parameters(), lr=1e-4, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6)

    def step():
        optim.zero_grad()
        noise = torch.randn(batch, H, DA, generator=gen)
        timesteps = torch.randint(0, 100, (batch,), generator=gen)
        loss_of(noise, timesteps).backward()
        optim.step()

    for threads in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(threads)
        times = sbs.step_times(step, args.steps, args.warmup)
        med = statistics.median(times)
        print(json.dumps({"threads": threads, "median_s": med, "samples_per_s": batch / med, "steps": args.steps,
                          "times_s": times, "torch": torch.__version__}), flush=True)


if __name__ == "__main__":
    main()

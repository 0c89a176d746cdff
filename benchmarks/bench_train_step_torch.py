#!/usr/bin/python3
"""PyTorch twin of bench_train_step.cpp: the same small ForeDiffusion policy (tests/reference/torch_policies.py,
policy "foresight", down_dims 64/128/256, horizon 16, n_obs_steps 2, 512 xyz points, state 9, action 4,
default encoder), one training step = compute_loss + backward + torch.optim.AdamW on a fixed batch of 128.
Prints one JSON line per thread count: {"threads", "median_s", "samples_per_s", "steps"}.

Usage: bench_train_step_torch.py [--threads 1,2] [--steps 5] [--warmup 1]"""
import argparse
import json
import os
import statistics
import sys

import side_by_side as sbs
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "reference"))
import torch_policies as tp  # noqa: E402

BATCH, POINTS, TO, H, DA, DS = 128, 512, 2, 16, 4, 9
FRAMES = TO + 1  # ForeDiffusion encodes frame TO as the foresight target

CONFIG = {
    "policy": "foresight", "horizon": H, "n_obs_steps": TO, "n_action_steps": 8, "action_dim": DA, "state_dim": DS,
    "use_pc_color": False, "encoder_output_dim": 64, "state_mlp_size": [64, 64], "down_dims": [64, 128, 256],
    "kernel_size": 5, "n_groups": 8, "diffusion_step_embed_dim": 128, "num_inference_steps": 10,
    "noise_scheduler": {"type": "ddim", "num_train_timesteps": 100, "prediction_type": "sample",
                        "clip_sample": True},
    "foresight": {"injection": "early", "beta": 0.1, "detach_target": False},
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    args = ap.parse_args()

    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    policy = tp.Policy(CONFIG)
    policy.train()
    pc = torch.rand(BATCH, FRAMES, POINTS, 3, generator=gen) - 0.5
    state = torch.randn(BATCH, FRAMES, DS, generator=gen)
    action = torch.rand(BATCH, H, DA, generator=gen) * 2 - 1
    policy.fit_normalizer(torch.rand(4096, 3, generator=gen) - 0.5, torch.randn(1024, DS, generator=gen),
                          torch.rand(1024, DA, generator=gen) * 2 - 1)
    # DP3's optimiser settings (3D-Diffusion-Policy/diffusion_policy_3d/config/dp3.yaml).
    optim = torch.optim.AdamW(policy.parameters(), lr=1e-4, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6)

    def step():
        optim.zero_grad()
        noise = torch.randn(BATCH, H, DA, generator=gen)
        timesteps = torch.randint(0, 100, (BATCH,), generator=gen)
        _, _, loss = policy.compute_loss(pc, state, action, noise, timesteps)
        loss.backward()
        optim.step()

    for threads in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(threads)
        times = sbs.step_times(step, args.steps, args.warmup)
        med = statistics.median(times)
        print(json.dumps({"threads": threads, "median_s": med, "samples_per_s": BATCH / med, "steps": args.steps,
                          "times_s": times, "torch": torch.__version__}), flush=True)


if __name__ == "__main__":
    main()

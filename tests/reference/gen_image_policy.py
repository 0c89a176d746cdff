#!/usr/bin/python3
"""Golden files for the image policy, from a PyTorch twin of diffusion_policy's hybrid image policy: robomimic's
ObservationEncoder (tests/reference/torch_image_encoders.py: a centre crop, ResNet18Conv with GroupNorm,
SpatialSoftmax, Linear, ReLU; agent_pos appended after the normaliser) and the conditional U-Net
(tests/reference/torch_policies.py), sampled by DDIM with epsilon prediction, images mapped from [0, 255] to
[-1, 1] (the dataset's / 255, then the image range normaliser's * 2 - 1).

image_policy_checkpoint.safetensors: the twin's state dict as diffusion_policy names it (obs_encoder.obs_nets.image.*
with robomimic's pool. aliases, model.*), its normaliser (agent_pos and action fitted; the camera's
image range normaliser, scale 2 and offset -1, as diffusion_policy saves it), metadata format forediff-policy/1 and
the forediff config. image_policy_obs.safetensors: image [B, n_obs_steps, 3, H, W] of pixel values, agent_pos, noise.
image_policy_expected.safetensors: the twin's action and action_pred from that noise.

image_resize.safetensors: uint8 images [2, 128, 128, 3] (input) and their area resizes (torch's
interpolate(mode="area"), rounded half up) to 84 x 84 (out_84x84) and 60 x 100 (out_60x100).

With --full the policy is the full-size one (84 x 84 images cropped to 76, 32 keypoints, U-Net 512/1024/2048, 8
DDIM steps) and only the three policy files are written: a parity check too large for CI, run by hand
(docs/zoo.md)."""
import json
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from golden import perturb_affine, save_safetensors  # noqa: E402
import torch_image_encoders as tie  # noqa: E402
import torch_policies as tp  # noqa: E402


def small_config():
    return {"policy": "image", "horizon": 8, "n_obs_steps": 2, "n_action_steps": 4, "action_dim": 4, "state_dim": 5,
            "down_dims": [16, 32], "kernel_size": 3, "n_groups": 4, "diffusion_step_embed_dim": 16,
            "num_inference_steps": 4,
            "noise_scheduler": {"type": "ddim", "num_train_timesteps": 100, "prediction_type": "epsilon",
                                "clip_sample": True, "set_alpha_to_one": True},
            "image": {"keys": ["image"], "shape": [3, 40, 40], "crop_shape": [36, 36], "encoder": "robomimic",
                      "num_kp": 8, "feature_dim": 16}}


def full_config():
    return {"policy": "image", "horizon": 16, "n_obs_steps": 2, "n_action_steps": 8, "action_dim": 4, "state_dim": 9,
            "down_dims": [512, 1024, 2048], "kernel_size": 5, "n_groups": 8, "diffusion_step_embed_dim": 128,
            "num_inference_steps": 8,
            "noise_scheduler": {"type": "ddim", "num_train_timesteps": 100, "prediction_type": "epsilon",
                                "clip_sample": True, "set_alpha_to_one": True},
            "image": {"keys": ["image"], "shape": [3, 84, 84], "crop_shape": [76, 76], "encoder": "robomimic",
                      "num_kp": 32, "feature_dim": 64}}


class ImagePolicy(torch.nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        im = cfg["image"]
        c, h, w = im["shape"]
        self.obs_encoder = tie.ObservationEncoder(im["keys"] + ["agent_pos"], {k: (c, h, w) for k in im["keys"]},
                                                  tuple(im["crop_shape"]), im["num_kp"], im["feature_dim"])
        frame = len(im["keys"]) * im["feature_dim"] + cfg["state_dim"]
        self.model = tp.ConditionalUnet1D(cfg["action_dim"], cfg["n_obs_steps"] * frame,
                                          cfg["diffusion_step_embed_dim"], cfg["down_dims"], cfg["kernel_size"],
                                          cfg["n_groups"])
        self.normalizer = {}

    def condition(self, images, agent_pos):
        """The global condition [B, n_obs_steps * frame features] of pixel values and raw agent_pos."""
        to, b = self.cfg["n_obs_steps"], agent_pos.shape[0]
        obs = {k: (v[:, :to] / 255.0 * 2.0 - 1.0).reshape(b * to, *v.shape[2:]) for k, v in images.items()}
        obs["agent_pos"] = tp.normalize(self.normalizer["agent_pos"], agent_pos[:, :to]).reshape(b * to, -1)
        return self.obs_encoder(obs).reshape(b, -1)

    def compute_loss(self, images, agent_pos, action, noise, timesteps):
        """diffusion_policy's training loss: the U-Net's epsilon prediction against the noise (MSE). The
        twin crops at the centre (it models no random crop, which costs the same)."""
        traj = tp.normalize(self.normalizer["action"], action)
        noisy = tp.DDIM(self.cfg["noise_scheduler"]["num_train_timesteps"]).add_noise(traj, noise, timesteps)
        return F.mse_loss(self.model(noisy, timesteps, self.condition(images, agent_pos)), noise)

    def predict_action(self, images, agent_pos, noise):
        cfg = self.cfg
        to, b = cfg["n_obs_steps"], agent_pos.shape[0]
        with torch.no_grad():
            g = self.condition(images, agent_pos)
            ns = cfg["noise_scheduler"]
            sched = tp.DDIM(ns["num_train_timesteps"], False, ns["prediction_type"], ns["clip_sample"])
            sched.set_timesteps(cfg["num_inference_steps"])
            x = noise.clone()
            for t in sched.timesteps:
                ts = torch.full((b,), t, dtype=torch.int64)
                x = sched.step(self.model(x, ts, g), t, x)
            action_pred = tp.unnormalize(self.normalizer["action"], x)
            start = to - 1
            return action_pred[:, start:start + cfg["n_action_steps"]], action_pred


def image_range_field():
    # diffusion_policy's get_image_range_normalizer: [0, 1] -> [-1, 1].
    return {"scale": torch.tensor([2.0]), "offset": torch.tensor([-1.0]), "input_stats.min": torch.tensor([0.0]),
            "input_stats.max": torch.tensor([1.0]), "input_stats.mean": torch.tensor([0.5]),
            "input_stats.std": torch.tensor([np.sqrt(1 / 12)], dtype=torch.float32)}


def write_policy(out, cfg, seed, b=2):
    """Writes the twin's checkpoint, observations (batch b) and actions into `out`; returns the twin and its
    inputs (images, agent_pos, noise) for callers that run it again (benchmarks/compare_image_policy.py)."""
    torch.manual_seed(seed)
    policy = ImagePolicy(cfg)
    perturb_affine(policy)
    policy.eval()
    gen = torch.Generator().manual_seed(seed + 1)
    to, ds, da, h = cfg["n_obs_steps"], cfg["state_dim"], cfg["action_dim"], cfg["horizon"]
    policy.normalizer = {"agent_pos": tp.fit_limits(torch.randn(64, ds, generator=gen) * 0.5 + 0.2),
                         "action": tp.fit_limits(torch.rand(64, da, generator=gen) * 2.4 - 1.2)}
    c, ih, iw = cfg["image"]["shape"]
    images = {k: torch.randint(0, 256, (b, to, c, ih, iw), generator=gen).float() for k in cfg["image"]["keys"]}
    agent_pos = torch.randn(b, to, ds, generator=gen) * 0.5 + 0.2
    noise = torch.randn(b, h, da, generator=gen)
    action, action_pred = policy.predict_action(images, agent_pos, noise)

    # robomimic's backbone. aliases repeat all of nets.0. and are left out to keep the file small; the pool.
    # aliases stay, so a load that ignores them is tested.
    state = {f"obs_encoder.{k}": v for k, v in policy.obs_encoder.state_dict().items() if ".backbone." not in k}
    state.update({f"model.{k}": v for k, v in policy.model.state_dict().items()})
    fields = dict(policy.normalizer)
    for k in cfg["image"]["keys"]:
        fields[k] = image_range_field()
    state.update({f"normalizer.params_dict.{k}.{m}": v for k, f in fields.items() for m, v in f.items()})
    save_safetensors(os.path.join(out, "image_policy_checkpoint.safetensors"), {k: v.detach() for k, v in state.items()},
                     {"format": "forediff-policy/1", "config": json.dumps(cfg)})
    obs = dict(images)
    obs.update({"agent_pos": agent_pos, "noise": noise})
    save_safetensors(os.path.join(out, "image_policy_obs.safetensors"), obs)
    save_safetensors(os.path.join(out, "image_policy_expected.safetensors"),
                     {"action": action, "action_pred": action_pred})
    return policy, images, agent_pos, noise


def write_resize(out):
    gen = torch.Generator().manual_seed(11)
    x = torch.randint(0, 256, (2, 128, 128, 3), generator=gen, dtype=torch.uint8)
    planes = x.permute(0, 3, 1, 2).double()
    res = {"input": x}
    for h, w in ((84, 84), (60, 100)):
        y = torch.floor(F.interpolate(planes, size=(h, w), mode="area") + 0.5)
        res[f"out_{h}x{w}"] = y.to(torch.uint8).permute(0, 2, 3, 1).contiguous()
    save_safetensors(os.path.join(out, "image_resize.safetensors"), res)


def main():
    args = [a for a in sys.argv[1:] if a != "--full"]
    out = args[0]
    os.makedirs(out, exist_ok=True)
    if "--full" in sys.argv[1:]:
        write_policy(out, full_config(), 23)
        return
    write_policy(out, small_config(), 17)
    write_resize(out)


if __name__ == "__main__":
    main()

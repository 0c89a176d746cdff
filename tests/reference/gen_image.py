#!/usr/bin/python3
"""Golden files for the image layers and encoders, from torch 1.13 / torchvision 0.14 modules built under
torch.manual_seed: the module's state_dict, an input, a cotangent, the output and the gradients of
sum(out * cotangent) with respect to the input(s) and every parameter, in float32 and float64.

Layers: one file per case and dtype, image_<case>_<f32|f64>.safetensors, with keys
  state.<param or buffer name>, input, cotangent, output, grad.input, grad.<param name>
and, for the crop at explicit offsets, `offsets` ([B, 2] int64: top, left).

Encoders (tests/reference/torch_image_encoders.py): image_encoder_weights.safetensors holds the robomimic
encoder's float32 state dict (its `pool.` aliases included, the `backbone.` aliases left out: they repeat
all of `nets.0.`) and, in its metadata, the full state-dict names and shapes of both encoders
(`robomimic_names`, `multi_image_names`, JSON). Then per encoder and dtype,
image_encoder_<robomimic|multi>_<f32|f64>.safetensors: input.<key>, cotangent, output, grad.input.<key>,
and per parameter either grad.<name> (up to 4096 elements) or grad_sample.<name> (the elements at
(j * 7919) % numel for j < 512) and grad_norm.<name> (the float64 L2 norm of the whole gradient)."""
import json
import os
import sys

import numpy as np
import torch
from torch import nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from golden import perturb_affine, save_safetensors, write_layer_cases  # noqa: E402
import torch_image_encoders as tie  # noqa: E402


def layer_cases():
    """(name, module factory, input shape). Factories run under a fixed seed."""
    return [
        ("conv2d_s2p1", lambda: nn.Conv2d(3, 4, 3, stride=2, padding=1), (2, 3, 9, 8)),
        ("conv2d_7x7_nobias", lambda: nn.Conv2d(3, 6, 7, stride=2, padding=3, bias=False), (1, 3, 13, 11)),
        ("conv2d_1x1", lambda: nn.Conv2d(5, 4, 1), (2, 5, 3, 4)),
        ("conv2d_k2s3", lambda: nn.Conv2d(2, 3, 2, stride=3), (2, 2, 8, 7)),
        ("max_pool2d_k3s2p1", lambda: nn.MaxPool2d(3, 2, 1), (2, 3, 9, 8)),
        ("max_pool2d_k2", lambda: nn.MaxPool2d(2, 2), (1, 2, 7, 6)),
        ("group_norm_2d", lambda: nn.GroupNorm(2, 8), (2, 8, 5, 4)),
        ("adaptive_avg_pool2d_1", lambda: nn.AdaptiveAvgPool2d(1), (2, 3, 5, 4)),
        ("adaptive_avg_pool2d_2x3", lambda: nn.AdaptiveAvgPool2d((2, 3)), (2, 3, 5, 7)),
        ("spatial_softmax", lambda: tie.SpatialSoftmax((6, 3, 4), num_kp=5, temperature=0.7),
         (2, 6, 3, 4)),
        ("spatial_softmax_learnable",
         lambda: tie.SpatialSoftmax((6, 3, 4), num_kp=5, temperature=1.3, learnable_temperature=True),
         (2, 6, 3, 4)),
        ("spatial_softmax_no_kp", lambda: tie.SpatialSoftmax((4, 2, 5), num_kp=None), (2, 4, 2, 5)),
        ("center_crop", lambda: tie.CropRandomizer(6, 5).eval(), (2, 3, 9, 8)),
        ("center_crop_ties_even", lambda: tie.CropRandomizer(5, 4).eval(), (1, 2, 10, 9)),
        ("basic_block_down", lambda: tie.replace_batch_norm(tie.torchvision.models.resnet.BasicBlock(
            16, 32, stride=2, downsample=nn.Sequential(nn.Conv2d(16, 32, 1, stride=2, bias=False),
                                                       nn.BatchNorm2d(32)))), (2, 16, 7, 6)),
    ]


def write_layers(out):
    write_layer_cases(out, "image", layer_cases(), 2000)
    # A crop at explicit per-image offsets (what a random crop applies).
    for dtype, tag in ((torch.float32, "f32"), (torch.float64, "f64")):
        torch.manual_seed(2100)
        x = torch.randn(3, 2, 7, 9, dtype=dtype, requires_grad=True)
        offsets = torch.tensor([[0, 4], [2, 0], [3, 2]], dtype=torch.int64)
        y = torch.stack([x[b, :, t:t + 4, l:l + 5] for b, (t, l) in enumerate(offsets.tolist())])
        cot = torch.randn_like(y)
        (y * cot).sum().backward()
        save_safetensors(os.path.join(out, f"image_crop_offsets_{tag}.safetensors"),
                         {"input": x, "offsets": offsets, "cotangent": cot, "output": y,
                          "grad.input": x.grad})


SAMPLE_STRIDE, SAMPLES, FULL_LIMIT = 7919, 512, 4096


def gradient_record(tensors, name, g):
    if g.numel() <= FULL_LIMIT:
        tensors["grad." + name] = g
        return
    flat = g.detach().reshape(-1)
    idx = torch.from_numpy((np.arange(SAMPLES, dtype=np.int64) * SAMPLE_STRIDE) % flat.numel())
    tensors["grad_sample." + name] = flat[idx]
    tensors["grad_norm." + name] = flat.double().norm().reshape(1)


def run_encoder(enc, obs_shapes, batch, dtype, seed):
    enc.zero_grad(set_to_none=True)
    torch.manual_seed(seed)
    obs = {}
    for k, shape in obs_shapes.items():
        if len(shape) == 3:  # an image, already in [-1, 1]
            v = torch.rand(batch, *shape, dtype=dtype) * 2 - 1
        else:
            v = torch.randn(batch, *shape, dtype=dtype)
        obs[k] = v.requires_grad_(True)
    y = enc(obs)
    cot = torch.randn_like(y)
    (y * cot).sum().backward()
    tensors = {"cotangent": cot, "output": y}
    for k, v in obs.items():
        tensors["input." + k] = v
        tensors["grad.input." + k] = v.grad
    # By state-dict name: named_parameters() names VisualCore's weights by their first alias (backbone.*).
    for k, p in enc.state_dict(keep_vars=True).items():
        alias = ".backbone." in k or ".pool." in k
        if isinstance(p, nn.Parameter) and p.requires_grad and not alias:
            gradient_record(tensors, k, p.grad)
    return tensors


def names_json(module):
    return json.dumps([[k, list(v.shape)] for k, v in module.state_dict().items()])


def write_encoders(out):
    low_dim = {"agent_pos": (4,)}
    # The hybrid (robomimic) encoder at the paper's trunk size: 76 x 76 crops (of 80 x 80 here, 84 upstream).
    torch.manual_seed(3000)
    rgb = {"img": (3, 80, 80)}
    robo = tie.ObservationEncoder(["img", "agent_pos"], rgb, (76, 76))
    perturb_affine(robo)
    with torch.no_grad():
        robo.obs_nets["img"].pool.temperature.fill_(0.8)
    robo.eval()
    weights = {k: v for k, v in robo.state_dict().items() if ".backbone." not in k}
    # The average-pooling encoder on the same trunk weights, under torchvision's names.
    multi = tie.MultiImageObsEncoder({"img": (3, 40, 40)}, ["agent_pos"], (32, 32))
    mapped = {}
    for k, v in robo.obs_nets["img"].state_dict().items():
        if k.startswith("nets.0.nets."):
            mapped["key_model_map.img." + tie.robomimic_to_torchvision_name(k)] = v
    multi.load_state_dict(mapped, strict=True)
    multi.eval()
    save_safetensors(os.path.join(out, "image_encoder_weights.safetensors"), weights,
                     {"robomimic_names": names_json(robo), "multi_image_names": names_json(multi)})
    save_safetensors(os.path.join(out, "image_encoder_robomimic_f32.safetensors"),
                     run_encoder(robo, {**rgb, **low_dim}, 2, torch.float32, 3001))
    save_safetensors(os.path.join(out, "image_encoder_multi_f32.safetensors"),
                     run_encoder(multi, {"img": (3, 40, 40), **low_dim}, 2, torch.float32, 3002))
    # Double: the same weights on tiny images (the robomimic one 40 -> 36, a 2 x 2 keypoint map).
    small = tie.ObservationEncoder(["img", "agent_pos"], {"img": (3, 40, 40)}, (36, 36))
    sd = {k: v for k, v in robo.state_dict().items() if not k.endswith(("pos_x", "pos_y"))}
    missing, unexpected = small.load_state_dict(sd, strict=False)
    assert sorted(missing) == sorted(k for k in small.state_dict() if k.endswith(("pos_x", "pos_y"))), missing
    assert not unexpected, unexpected
    small = small.double().eval()
    t = run_encoder(small, {"img": (3, 40, 40), **low_dim}, 1, torch.float64, 3003)
    t["pos_x"] = small.obs_nets["img"].pool.pos_x
    t["pos_y"] = small.obs_nets["img"].pool.pos_y
    save_safetensors(os.path.join(out, "image_encoder_robomimic_f64.safetensors"), t)
    multi = multi.double().eval()
    save_safetensors(os.path.join(out, "image_encoder_multi_f64.safetensors"),
                     run_encoder(multi, {"img": (3, 40, 40), **low_dim}, 1, torch.float64, 3004))


def main():
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    torch.set_num_threads(2)
    write_layers(out)
    write_encoders(out)


if __name__ == "__main__":
    main()

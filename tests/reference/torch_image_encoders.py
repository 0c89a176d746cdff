#!/usr/bin/python3
"""An independent PyTorch twin of diffusion_policy's image encoders, written from the public code of
real-stanford/diffusion_policy (548a52b) and robomimic v0.2.0 with torch 1.13 and torchvision 0.14
modules. Attribute names give exactly the upstream state-dict names:

- ObservationEncoder (robomimic obs_nets.ObservationEncoder, as the hybrid image policy's obs_encoder):
  obs_nets.<key> = VisualCore, whose `nets` = Sequential(ResNet18Conv, SpatialSoftmax, Flatten, Linear)
  and which also holds `backbone` and `pool` as attributes (so the state dict names them twice);
  obs_randomizers.<key> = a crop (random in training, centre in evaluation: diffusion_policy's
  eval_fixed_crop); a ReLU after each VisualCore (robomimic's feature_activation).
- MultiImageObsEncoder (diffusion_policy model/vision/multi_image_obs_encoder.py): key_model_map.<key> =
  torchvision resnet18 with fc = Identity, key_transform_map.<key> = crop then ImageNet Normalize; rgb keys
  sorted, then low-dim keys sorted.
Every BatchNorm2d(C) is replaced by GroupNorm(C // 16, C), as diffusion_policy's replace_submodules does."""
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision


def replace_batch_norm(module):
    """GroupNorm(C // 16, C) in place of every BatchNorm2d(C), keeping the attribute names."""
    for name, child in list(module.named_children()):
        if isinstance(child, nn.BatchNorm2d):
            setattr(module, name, nn.GroupNorm(child.num_features // 16, child.num_features))
        else:
            replace_batch_norm(child)
    return module


def resnet18_group_norm():
    """torchvision resnet18 (weights None) with GroupNorm."""
    return replace_batch_norm(torchvision.models.resnet18(weights=None))


class ResNet18Conv(nn.Module):
    """robomimic base_nets.ResNet18Conv: the resnet18 children without avgpool and fc, as `nets`."""

    def __init__(self):
        super().__init__()
        self.nets = nn.Sequential(*list(resnet18_group_norm().children())[:-2])

    def forward(self, x):
        return self.nets(x)


class SpatialSoftmax(nn.Module):
    """robomimic base_nets.SpatialSoftmax (noise_std 0, no variance): a 1x1 keypoint conv `nets`, softmax of
    feature / temperature over H * W, expected (x, y) on numpy linspace(-1, 1) meshgrids stored as float32."""

    def __init__(self, input_shape, num_kp=32, temperature=1.0, learnable_temperature=False):
        super().__init__()
        c, self._h, self._w = input_shape
        if num_kp is not None:
            self.nets = nn.Conv2d(c, num_kp, kernel_size=1)
            self._num_kp = num_kp
        else:
            self.nets = None
            self._num_kp = c
        t = torch.nn.Parameter(torch.ones(1) * temperature, requires_grad=learnable_temperature)
        if learnable_temperature:
            self.register_parameter("temperature", t)
        else:
            self.register_buffer("temperature", t)
        pos_x, pos_y = np.meshgrid(np.linspace(-1.0, 1.0, self._w), np.linspace(-1.0, 1.0, self._h))
        self.register_buffer("pos_x", torch.from_numpy(pos_x.reshape(1, self._h * self._w)).float())
        self.register_buffer("pos_y", torch.from_numpy(pos_y.reshape(1, self._h * self._w)).float())

    def forward(self, feature):
        if self.nets is not None:
            feature = self.nets(feature)
        feature = feature.reshape(-1, self._h * self._w)
        attention = F.softmax(feature / self.temperature, dim=-1)
        expected_x = torch.sum(self.pos_x * attention, dim=1, keepdim=True)
        expected_y = torch.sum(self.pos_y * attention, dim=1, keepdim=True)
        return torch.cat([expected_x, expected_y], 1).view(-1, self._num_kp, 2)


def resnet18_feature_size(n):
    n = (n + 6 - 7) // 2 + 1
    n = (n + 2 - 3) // 2 + 1
    for _ in range(3):
        n = (n + 2 - 3) // 2 + 1
    return n


class VisualCore(nn.Module):
    """robomimic obs_core.VisualCore with backbone ResNet18Conv and pool SpatialSoftmax."""

    def __init__(self, input_shape, num_kp=32, feature_dimension=64):
        super().__init__()
        c, h, w = input_shape
        self.backbone = ResNet18Conv()
        self.pool = SpatialSoftmax((512, resnet18_feature_size(h), resnet18_feature_size(w)), num_kp=num_kp)
        self.nets = nn.Sequential(self.backbone, self.pool, nn.Flatten(start_dim=1, end_dim=-1),
                                  nn.Linear(2 * num_kp, feature_dimension))

    def forward(self, x):
        return self.nets(x)


def center_crop(x, h, w):
    """torchvision's center_crop offsets: round((L - l) / 2), Python's round."""
    top = int(round((x.shape[-2] - h) / 2.0))
    left = int(round((x.shape[-1] - w) / 2.0))
    return x[..., top:top + h, left:left + w]


class CropRandomizer(nn.Module):
    """Evaluation behaviour of diffusion_policy's CropRandomizer (a centre crop); training crops are random
    and are tested on the C++ side by their offsets."""

    def __init__(self, h, w):
        super().__init__()
        self.h, self.w = h, w

    def forward(self, x):
        assert not self.training, "the twin only models the evaluation crop"
        return center_crop(x, self.h, self.w)


class ObservationEncoder(nn.Module):
    """robomimic's ObservationEncoder over rgb keys (VisualCore after a crop, then ReLU) and low-dim keys
    (flattened), concatenated in the order of `keys`."""

    def __init__(self, keys, rgb_shapes, crop, num_kp=32, feature_dimension=64):
        super().__init__()
        self.keys = list(keys)
        self.obs_nets = nn.ModuleDict()
        self.obs_randomizers = nn.ModuleDict()
        for k in self.keys:
            if k in rgb_shapes:
                self.obs_randomizers[k] = CropRandomizer(*crop)
                self.obs_nets[k] = VisualCore((rgb_shapes[k][0], crop[0], crop[1]), num_kp, feature_dimension)
        self.activation = nn.ReLU()

    def forward(self, obs):
        feats = []
        for k in self.keys:
            x = obs[k]
            if k in self.obs_nets:
                x = self.activation(self.obs_nets[k](self.obs_randomizers[k](x)))
            feats.append(x.reshape(x.shape[0], -1))
        return torch.cat(feats, dim=-1)


class MultiImageObsEncoder(nn.Module):
    """diffusion_policy's MultiImageObsEncoder (share_rgb_model False, no resize, crop, imagenet_norm)."""

    def __init__(self, rgb_shapes, low_dim_keys, crop, imagenet_norm=True):
        super().__init__()
        self.rgb_keys = sorted(rgb_shapes)
        self.low_dim_keys = sorted(low_dim_keys)
        self.key_model_map = nn.ModuleDict()
        self.key_transform_map = nn.ModuleDict()
        for k in self.rgb_keys:
            m = resnet18_group_norm()
            m.fc = nn.Identity()
            self.key_model_map[k] = m
            norm = torchvision.transforms.Normalize(mean=[0.485, 0.456, 0.406], std=[0.229, 0.224, 0.225]) \
                if imagenet_norm else nn.Identity()
            self.key_transform_map[k] = nn.Sequential(nn.Identity(), CropRandomizer(*crop), norm)

    def forward(self, obs):
        feats = [self.key_model_map[k](self.key_transform_map[k](obs[k])) for k in self.rgb_keys]
        feats += [obs[k] for k in self.low_dim_keys]
        return torch.cat(feats, dim=-1)


def robomimic_to_torchvision_name(name):
    """`nets.0.nets.<i>.rest` of a VisualCore -> torchvision's `<child>.rest` (the same tensors)."""
    children = ["conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4"]
    parts = name.split(".")
    assert parts[:3] == ["nets", "0", "nets"], name
    return ".".join([children[int(parts[3])]] + parts[4:])

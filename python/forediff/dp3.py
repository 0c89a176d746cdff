"""DP3's policy interface on forediff: predict_action(obs_dict) as DP3's policies take and return it, so an
evaluation script switches to forediff's CPU inference by replacing the line that builds the policy:

    policy = forediff.dp3_policy("policy.safetensors", weights="f32")
    action_dict = policy.predict_action({"point_cloud": pc, "agent_pos": pos})  # as before

Inputs may be torch tensors (any device, floating dtype) or NumPy arrays. torch is never imported here: a
torch tensor can only be passed where torch is loaded already, so it is taken from sys.modules.
"""
import sys

import numpy as np

from ._forediff import Policy

_OBSERVATION_KEYS = ("agent_pos", "point_cloud")


def _torch():
    """The torch module when the caller has loaded it, else None."""
    return sys.modules.get("torch")


def _is_tensor(value):
    torch = _torch()
    return torch is not None and isinstance(value, torch.Tensor)


def _as_numpy(value):
    """A torch tensor as a NumPy array: a view of CPU float32 memory, a copy otherwise (another device,
    a dtype NumPy lacks such as bfloat16). Anything else is passed on for forediff to check."""
    if not _is_tensor(value):
        return value
    value = value.detach()
    if value.device.type != "cpu":
        value = value.cpu()
    if value.dtype == _torch().bfloat16:
        value = value.float()
    return value.numpy()


def _first_frames(value, frames):
    """Frames [0, frames) of a [B, To, ...] array, as DP3's predict_action takes them (x[:, :To])."""
    shape = getattr(value, "shape", ())
    return value[:, :frames] if len(shape) >= 2 and shape[1] > frames else value


class DP3Policy:
    """A forediff.Policy behind DP3's policy interface (predict_action, reset, device, dtype, eval, to)."""

    def __init__(self, policy):
        self.policy = policy

    # What DP3's env runners and workspaces read of a policy.
    n_obs_steps = property(lambda self: self.policy.n_obs_steps)
    n_action_steps = property(lambda self: self.policy.n_action_steps)
    horizon = property(lambda self: self.policy.horizon)
    action_dim = property(lambda self: self.policy.action_dim)

    @property
    def device(self):
        """The CPU (torch.device where torch is loaded): runners move their observations there."""
        torch = _torch()
        return torch.device("cpu") if torch is not None else "cpu"

    @property
    def dtype(self):
        torch = _torch()
        return torch.float32 if torch is not None else np.dtype(np.float32)

    def predict_action(self, obs_dict):
        """obs_dict: {'agent_pos': [B, To, D], 'point_cloud': [B, To, N, C]} (other keys ignored), torch
        tensors or NumPy arrays; as in DP3, frames beyond the first n_obs_steps are dropped. Returns
        {'action': [B, n_action_steps, A], 'action_pred': [B, horizon, A]}: torch tensors on agent_pos's
        device and floating dtype when it is a tensor, else float32 NumPy arrays. Each call draws a fresh
        initial sample from the policy's generator."""
        frames = self.n_obs_steps
        obs = {k: _first_frames(_as_numpy(obs_dict[k]), frames) for k in _OBSERVATION_KEYS if k in obs_dict}
        out = self.policy.predict(obs)
        like = obs_dict.get("agent_pos")
        if not _is_tensor(like):
            return out
        torch = _torch()
        dtype = like.dtype if like.is_floating_point() else torch.float32
        return {k: torch.from_numpy(v).to(device=like.device, dtype=dtype) for k, v in out.items()}

    def reset(self):
        """DP3's policies keep no state between calls; nor does this one."""

    def eval(self):
        return self

    def train(self, mode=True):
        if mode:
            raise NotImplementedError("forediff runs inference only; train the policy with forediff-train")
        return self

    def to(self, *args, **kwargs):
        """Inference stays on the CPU; outputs follow the inputs' device (see predict_action)."""
        return self

    def __repr__(self):
        return f"forediff.DP3Policy({self.policy!r})"


def dp3_policy(checkpoint, weights="f32", threads=0, seed=0):
    """DP3Policy(Policy(checkpoint, weights, threads, seed)): the one-line replacement for a DP3 policy."""
    return DP3Policy(Policy(checkpoint, weights=weights, threads=threads, seed=seed))

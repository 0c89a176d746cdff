"""forediff: DP3, ForeDiffusion and their family of diffusion policies on forediff's C++ CPU inference.

    import forediff
    policy = forediff.Policy("policy.safetensors", weights="f32")
    out = policy.predict({"agent_pos": agent_pos, "point_cloud": point_cloud})
    out["action"]  # [B, n_action_steps, action_dim], float32

    policy = forediff.dp3_policy("policy.safetensors")  # DP3's predict_action(obs_dict), torch or NumPy

docs/python.md describes the API, the numeric modes and what is copied.
"""
from ._forediff import Error, Policy, __version__, supported_weight_types
from .dp3 import DP3Policy, dp3_policy

__all__ = ["Error", "Policy", "DP3Policy", "dp3_policy", "supported_weight_types", "__version__"]

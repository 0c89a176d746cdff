"""forediff: DP3, ForeDiffusion and their family of diffusion policies on forediff's C++ CPU inference.

    import forediff
    policy = forediff.Policy("policy.safetensors", weights="f32")
    out = policy.predict({"agent_pos": agent_pos, "point_cloud": point_cloud})
    out["action"]  # [B, n_action_steps, action_dim], float32

    policy = forediff.dp3_policy("policy.safetensors")  # DP3's predict_action(obs_dict), torch or NumPy

    camera = forediff.Camera(depth, (fx, fy, cx, cy), camera_to_world, color=rgb)  # NumPy arrays, in place
    cloud = forediff.CloudPipeline(num_points=512, crop_min=lo, crop_max=hi).run([camera])  # [512, 3]
    runner = forediff.PolicyRunner("policy.safetensors", crop_min=lo, crop_max=hi)
    runner.observe([camera], state)
    actions = runner.act()  # [n_action_steps, action_dim]

docs/python.md describes the API, the numeric modes and what is copied.
"""
from ._forediff import Camera, CloudPipeline, Error, Policy, PolicyRunner, __version__, supported_weight_types
from .dp3 import DP3Policy, dp3_policy

__all__ = ["Error", "Policy", "DP3Policy", "dp3_policy", "Camera", "CloudPipeline", "PolicyRunner",
           "supported_weight_types", "__version__"]

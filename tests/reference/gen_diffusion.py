#!/usr/bin/python3
"""Golden data for the noise schedules, the DDIM / DDPM schedulers and the LinearNormalizer.

diffusers is not installed here, so the formulas of diffusers 0.11.1 (the version DP3 and
ForeDiffusion pin) are re-implemented below with torch, operation by operation and in the same
order and dtypes (tables float32, 0-d float32 coefficients, elementwise math in the sample's dtype,
torch type promotion doing the rest). The LinearNormalizer follows DP3's normalizer.py `_fit` and
`_normalize` (mode "limits", last_n_dims 1, output [-1, 1], range_eps 1e-4).

Output (argv[1]/diffusion/ and argv[1]/normalizer/): one raw little-endian .bin per array plus an
index.json sidecar naming each array's file, dtype and shape, and the test cases that use them.
"""
import json
import math
import os
import sys

import numpy as np
import torch

F32 = np.float32


# ---------------------------------------------------------------------------------------------
# writer


class GoldenDir:
    def __init__(self, root, name):
        self.dir = os.path.join(root, name)
        os.makedirs(self.dir, exist_ok=True)
        self.arrays = {}
        self.cases = []

    def add(self, name, value):
        if hasattr(value, "detach"):
            value = value.detach().cpu().numpy()
        arr = np.ascontiguousarray(np.asarray(value))
        kinds = {np.dtype("float32"): ("float32", "<f4"), np.dtype("float64"): ("float64", "<f8"),
                 np.dtype("int64"): ("int64", "<i8")}
        if arr.dtype not in kinds:
            raise TypeError(f"{name}: unsupported dtype {arr.dtype}")
        if name in self.arrays:
            raise KeyError(f"duplicate array {name}")
        label, code = kinds[arr.dtype]
        fname = name.replace("/", "__") + ".bin"
        path = os.path.join(self.dir, fname)
        with open(path + ".tmp", "wb") as f:
            f.write(arr.astype(code, copy=False).tobytes())
        os.replace(path + ".tmp", path)
        self.arrays[name] = {"file": fname, "dtype": label, "shape": list(arr.shape)}
        return name

    def finish(self):
        path = os.path.join(self.dir, "index.json")
        with open(path + ".tmp", "w") as f:
            json.dump({"arrays": self.arrays, "cases": self.cases}, f, indent=1)
        os.replace(path + ".tmp", path)


# ---------------------------------------------------------------------------------------------
# beta schedules (diffusers 0.11.1 __init__)


def linspace_formula_f32(start, end, steps):
    """torch.linspace's per-element rule in float32: start + step*i for the first half,
    end - step*(steps-1-i) for the second. torch's vectorised CPU kernel may differ by 1 ulp."""
    s, e = F32(start), F32(end)
    if steps == 1:
        return np.array([s], F32)
    step = F32((e - s) / F32(steps - 1))
    half = steps // 2
    out = np.empty(steps, F32)
    for i in range(steps):
        out[i] = F32(s + F32(step * F32(i))) if i < half else F32(e - F32(step * F32(steps - i - 1)))
    return out


def betas_squaredcos_cap_v2(n, max_beta=0.999):
    def alpha_bar(time_step):
        return math.cos((time_step + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = []
    for i in range(n):
        t1 = i / n
        t2 = (i + 1) / n
        betas.append(min(1 - alpha_bar(t2) / alpha_bar(t1), max_beta))
    return torch.tensor(betas, dtype=torch.float32)


def make_tables(schedule, n, beta_start, beta_end):
    if schedule == "linear":
        betas_torch = torch.linspace(beta_start, beta_end, n, dtype=torch.float32)
        betas = torch.from_numpy(linspace_formula_f32(beta_start, beta_end, n))
    elif schedule == "scaled_linear":
        betas_torch = torch.linspace(beta_start ** 0.5, beta_end ** 0.5, n, dtype=torch.float32) ** 2
        betas = torch.from_numpy(linspace_formula_f32(beta_start ** 0.5, beta_end ** 0.5, n)) ** 2
    elif schedule == "squaredcos_cap_v2":
        betas = betas_squaredcos_cap_v2(n)
        betas_torch = betas.clone()
    else:
        raise ValueError(schedule)
    alphas = 1.0 - betas
    # Sequential float32 product (which gives the alphas_cumprod values of DP3's schedule checked in
    # main). torch 1.13's CPU cumprod accumulates in double instead; that variant is written too.
    alphas_cumprod = torch.from_numpy(np.multiply.accumulate(alphas.numpy(), dtype=F32))
    return {"betas": betas, "betas_torch": betas_torch, "alphas": alphas, "alphas_cumprod": alphas_cumprod,
            "alphas_cumprod_torch_cumprod": torch.cumprod(alphas, dim=0)}


class Sched:
    """The state a diffusers 0.11.1 scheduler holds after __init__ and set_timesteps."""

    def __init__(self, cfg):
        self.cfg = cfg
        t = make_tables(cfg["beta_schedule"], cfg["num_train_timesteps"], cfg["beta_start"], cfg["beta_end"])
        self.betas, self.alphas, self.alphas_cumprod = t["betas"], t["alphas"], t["alphas_cumprod"]
        self.final_alpha_cumprod = torch.tensor(1.0) if cfg.get("set_alpha_to_one", True) else self.alphas_cumprod[0]
        self.one = torch.tensor(1.0)
        self.num_inference_steps = None


def ddim_set_timesteps(n_train, n, offset):
    step_ratio = n_train // n
    ts = (np.arange(0, n) * step_ratio).round()[::-1].copy().astype(np.int64)
    return ts + offset


def ddpm_set_timesteps(n_train, n):
    n = min(n_train, n)
    return np.arange(0, n_train, n_train // n)[::-1].copy().astype(np.int64)


def ddim_variance(s, timestep, prev_timestep):
    alpha_prod_t = s.alphas_cumprod[timestep]
    alpha_prod_t_prev = s.alphas_cumprod[prev_timestep] if prev_timestep >= 0 else s.final_alpha_cumprod
    beta_prod_t = 1 - alpha_prod_t
    beta_prod_t_prev = 1 - alpha_prod_t_prev
    return (beta_prod_t_prev / beta_prod_t) * (1 - alpha_prod_t / alpha_prod_t_prev)


def ddim_step(s, n_inf, model_output, timestep, sample, eta=0.0, noise=None):
    """diffusers 0.11.1 DDIMScheduler.step (use_clipped_model_output False); with
    legacy_sample_direction False, the direction term uses pred_epsilon as in diffusers >= 0.12
    (recomputed from the unclipped x0 for prediction_type sample)."""
    cfg = s.cfg
    prev_timestep = timestep - cfg["num_train_timesteps"] // n_inf
    alpha_prod_t = s.alphas_cumprod[timestep]
    alpha_prod_t_prev = s.alphas_cumprod[prev_timestep] if prev_timestep >= 0 else s.final_alpha_cumprod
    beta_prod_t = 1 - alpha_prod_t
    pt = cfg["prediction_type"]
    if pt == "epsilon":
        pred_original_sample = (sample - beta_prod_t ** (0.5) * model_output) / alpha_prod_t ** (0.5)
        pred_epsilon = model_output
    elif pt == "sample":
        pred_original_sample = model_output
        pred_epsilon = (sample - alpha_prod_t ** (0.5) * pred_original_sample) / beta_prod_t ** (0.5)
    elif pt == "v_prediction":
        pred_original_sample = (alpha_prod_t ** 0.5) * sample - (beta_prod_t ** 0.5) * model_output
        model_output = (alpha_prod_t ** 0.5) * model_output + (beta_prod_t ** 0.5) * sample
        pred_epsilon = model_output
    else:
        raise ValueError(pt)
    if cfg["clip_sample"]:
        pred_original_sample = torch.clamp(pred_original_sample, -1, 1)
    variance = ddim_variance(s, timestep, prev_timestep)
    std_dev_t = eta * variance ** (0.5)
    direction_source = model_output if cfg["legacy_sample_direction"] else pred_epsilon
    pred_sample_direction = (1 - alpha_prod_t_prev - std_dev_t ** 2) ** (0.5) * direction_source
    prev_sample = alpha_prod_t_prev ** (0.5) * pred_original_sample + pred_sample_direction
    if eta > 0:
        prev_sample = prev_sample + variance ** (0.5) * eta * noise
    return prev_sample, pred_original_sample, variance


def ddpm_variance_std(s, t, prev_t, variance_type):
    """The standard deviation the DDPM step multiplies the noise by (0.11.1 when prev_t == t - 1)."""
    alpha_prod_t = s.alphas_cumprod[t]
    alpha_prod_t_prev = s.alphas_cumprod[prev_t] if prev_t >= 0 else s.one
    if prev_t == t - 1:
        beta_t = s.betas[t]
    else:
        beta_t = 1 - alpha_prod_t / alpha_prod_t_prev
    variance = (1 - alpha_prod_t_prev) / (1 - alpha_prod_t) * beta_t
    if variance_type == "fixed_small":
        return torch.clamp(variance, min=1e-20) ** 0.5
    if variance_type == "fixed_small_log":
        return torch.exp(0.5 * torch.log(torch.clamp(variance, min=1e-20)))
    if variance_type == "fixed_large":
        return beta_t ** 0.5
    raise ValueError(variance_type)


def ddpm_step(s, n_inf, model_output, t, sample, noise):
    """diffusers 0.11.1 DDPMScheduler.step when every training step is used (prev = t - 1, betas[t],
    alphas[t]); with fewer inference steps, the later diffusers rule (prev = t - N // n, beta and
    alpha from the ratio of cumulative products), since 0.11.1 still stepped to t - 1 there."""
    cfg = s.cfg
    prev_t = t - cfg["num_train_timesteps"] // n_inf
    alpha_prod_t = s.alphas_cumprod[t]
    alpha_prod_t_prev = s.alphas_cumprod[prev_t] if prev_t >= 0 else s.one
    beta_prod_t = 1 - alpha_prod_t
    beta_prod_t_prev = 1 - alpha_prod_t_prev
    if prev_t == t - 1:
        beta_t, alpha_t = s.betas[t], s.alphas[t]
    else:
        alpha_t = alpha_prod_t / alpha_prod_t_prev
        beta_t = 1 - alpha_t
    pt = cfg["prediction_type"]
    if pt == "epsilon":
        pred_original_sample = (sample - beta_prod_t ** (0.5) * model_output) / alpha_prod_t ** (0.5)
    elif pt == "sample":
        pred_original_sample = model_output
    elif pt == "v_prediction":
        pred_original_sample = (alpha_prod_t ** 0.5) * sample - (beta_prod_t ** 0.5) * model_output
    else:
        raise ValueError(pt)
    if cfg["clip_sample"]:
        pred_original_sample = torch.clamp(pred_original_sample, -1, 1)
    pred_original_sample_coeff = (alpha_prod_t_prev ** (0.5) * beta_t) / beta_prod_t
    current_sample_coeff = alpha_t ** (0.5) * beta_prod_t_prev / beta_prod_t
    pred_prev_sample = pred_original_sample_coeff * pred_original_sample + current_sample_coeff * sample
    if t > 0:
        pred_prev_sample = pred_prev_sample + ddpm_variance_std(s, t, prev_t, cfg["variance_type"]) * noise
    return pred_prev_sample, pred_original_sample


def add_noise(s, original_samples, noise, timesteps):
    acp = s.alphas_cumprod.to(dtype=original_samples.dtype)
    sqrt_alpha_prod = (acp[timesteps] ** 0.5).flatten()
    while len(sqrt_alpha_prod.shape) < len(original_samples.shape):
        sqrt_alpha_prod = sqrt_alpha_prod.unsqueeze(-1)
    sqrt_one_minus_alpha_prod = ((1 - acp[timesteps]) ** 0.5).flatten()
    while len(sqrt_one_minus_alpha_prod.shape) < len(original_samples.shape):
        sqrt_one_minus_alpha_prod = sqrt_one_minus_alpha_prod.unsqueeze(-1)
    return sqrt_alpha_prod * original_samples + sqrt_one_minus_alpha_prod * noise


def get_velocity(s, sample, noise, timesteps):
    acp = s.alphas_cumprod.to(dtype=sample.dtype)
    sqrt_alpha_prod = (acp[timesteps] ** 0.5).flatten()
    while len(sqrt_alpha_prod.shape) < len(sample.shape):
        sqrt_alpha_prod = sqrt_alpha_prod.unsqueeze(-1)
    sqrt_one_minus_alpha_prod = ((1 - acp[timesteps]) ** 0.5).flatten()
    while len(sqrt_one_minus_alpha_prod.shape) < len(sample.shape):
        sqrt_one_minus_alpha_prod = sqrt_one_minus_alpha_prod.unsqueeze(-1)
    return sqrt_alpha_prod * noise - sqrt_one_minus_alpha_prod * sample


def base_config(**kw):
    cfg = {"type": "ddim", "num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2", "beta_start": 0.0001,
           "beta_end": 0.02, "clip_sample": True, "set_alpha_to_one": True, "steps_offset": 0,
           "prediction_type": "sample", "legacy_sample_direction": True, "eta": 0.0, "variance_type": "fixed_small"}
    cfg.update(kw)
    return cfg


DTYPES = {"float32": torch.float32, "float64": torch.float64}


def gen_diffusion(root):
    g = GoldenDir(root, "diffusion")
    torch.manual_seed(1234)

    # ---- tables ----
    for schedule, n, b0, b1 in [("squaredcos_cap_v2", 100, 0.0001, 0.02), ("squaredcos_cap_v2", 1000, 0.0001, 0.02),
                                ("linear", 100, 0.0001, 0.02), ("linear", 1000, 0.0001, 0.02),
                                ("linear", 7, 0.001, 0.3), ("scaled_linear", 1000, 0.00085, 0.012),
                                ("scaled_linear", 100, 0.0001, 0.02)]:
        t = make_tables(schedule, n, b0, b1)
        key = f"table_{schedule}_{n}_{b0}_{b1}"
        g.cases.append({"kind": "table", "beta_schedule": schedule, "num_train_timesteps": n, "beta_start": b0,
                        "beta_end": b1, **{k: g.add(f"{key}/{k}", v) for k, v in t.items()}})

    # ---- set_timesteps ----
    for n_train in (100, 1000):
        for n in (1, 3, 7, 10, 16, 50, 100):
            for offset in (0, 1):
                g.cases.append({"kind": "ddim_timesteps", "num_train_timesteps": n_train, "n": n, "steps_offset": offset,
                                "timesteps": ddim_set_timesteps(n_train, n, offset).tolist()})
            g.cases.append({"kind": "ddpm_timesteps", "num_train_timesteps": n_train, "n": n,
                            "timesteps": ddpm_set_timesteps(n_train, n).tolist()})

    # ---- shared step inputs: (2, 16, 4), scaled so clipping bites ----
    shape = (2, 16, 4)
    inputs = {}
    for dname, dt in DTYPES.items():
        mo = (torch.randn(shape, dtype=torch.float64) * 1.5).to(dt)
        x = (torch.randn(shape, dtype=torch.float64) * 1.2).to(dt)
        nz = torch.randn(shape, dtype=torch.float64).to(dt)
        inputs[dname] = (mo, x, nz)
        g.add(f"in_{dname}/model_output", mo)
        g.add(f"in_{dname}/sample", x)
        g.add(f"in_{dname}/noise", nz)

    # ---- DDIM single steps ----
    idx = 0
    for pt in ("epsilon", "sample", "v_prediction"):
        for clip in (True, False):
            for legacy in (True, False):
                for alpha_one in (True, False):
                    cfg = base_config(prediction_type=pt, clip_sample=clip, legacy_sample_direction=legacy,
                                      set_alpha_to_one=alpha_one)
                    s = Sched(cfg)
                    for (n_inf, t) in ((10, 90), (10, 40), (10, 0), (100, 57)):
                        for dname in DTYPES:
                            mo, x, _ = inputs[dname]
                            prev, x0, _ = ddim_step(s, n_inf, mo, t, x)
                            key = f"ddim_{idx}"
                            idx += 1
                            g.cases.append({"kind": "ddim_step", "config": cfg, "num_inference_steps": n_inf,
                                            "timestep": t, "dtype": dname, "prev_sample": g.add(key + "/prev", prev),
                                            "pred_original_sample": g.add(key + "/x0", x0)})
    # eta > 0 (noise given explicitly), also with steps_offset 1 and a linear schedule
    for cfg_kw, n_inf, t in ((dict(eta=0.5), 10, 50), (dict(eta=1.0), 10, 90), (dict(eta=1.0), 10, 0),
                             (dict(eta=0.3, prediction_type="epsilon", clip_sample=False), 10, 30),
                             (dict(eta=0.7, prediction_type="v_prediction", legacy_sample_direction=False), 20, 65),
                             (dict(eta=0.0, steps_offset=1, set_alpha_to_one=False, prediction_type="epsilon"), 10, 1),
                             (dict(eta=0.8, num_train_timesteps=1000, beta_schedule="linear", prediction_type="epsilon",
                                   clip_sample=False), 50, 980),
                             (dict(eta=0.2, num_train_timesteps=1000, beta_schedule="scaled_linear", beta_start=0.00085,
                                   beta_end=0.012, prediction_type="epsilon", clip_sample=False), 50, 500)):
        cfg = base_config(**cfg_kw)
        s = Sched(cfg)
        prev_t = t - cfg["num_train_timesteps"] // n_inf
        for dname in DTYPES:
            mo, x, nz = inputs[dname]
            prev, x0, var = ddim_step(s, n_inf, mo, t, x, eta=cfg["eta"], noise=nz)
            key = f"ddim_{idx}"
            idx += 1
            g.cases.append({"kind": "ddim_step", "config": cfg, "num_inference_steps": n_inf, "timestep": t,
                            "prev_timestep": prev_t, "dtype": dname, "uses_noise": True,
                            "variance": float(var.item()), "variance_f32_bits": int(np.float32(var.item()).view(np.uint32)),
                            "prev_sample": g.add(key + "/prev", prev), "pred_original_sample": g.add(key + "/x0", x0)})

    # ---- DDPM single steps ----
    idx = 0
    for cfg_kw, n_inf, ts in ((dict(prediction_type="epsilon", clip_sample=False), 100, (99, 50, 1, 0)),
                              (dict(prediction_type="sample"), 100, (99, 37, 0)),
                              (dict(prediction_type="v_prediction"), 100, (80, 3)),
                              (dict(prediction_type="epsilon", variance_type="fixed_small_log"), 100, (60, 1)),
                              (dict(prediction_type="epsilon", variance_type="fixed_large"), 100, (60, 1)),
                              (dict(prediction_type="epsilon", clip_sample=False, num_train_timesteps=1000,
                                    beta_schedule="linear"), 1000, (999, 500, 0)),
                              (dict(prediction_type="epsilon", clip_sample=False), 10, (90, 40, 0)),
                              (dict(prediction_type="sample", variance_type="fixed_large"), 25, (96, 4))):
        cfg = base_config(type="ddpm", **cfg_kw)
        s = Sched(cfg)
        for t in ts:
            for dname in DTYPES:
                mo, x, nz = inputs[dname]
                prev, x0 = ddpm_step(s, n_inf, mo, t, x, nz)
                key = f"ddpm_{idx}"
                idx += 1
                g.cases.append({"kind": "ddpm_step", "config": cfg, "num_inference_steps": n_inf, "timestep": t,
                                "dtype": dname, "prev_sample": g.add(key + "/prev", prev),
                                "pred_original_sample": g.add(key + "/x0", x0)})

    # ---- add_noise and get_velocity ----
    for cfg_kw in (dict(), dict(num_train_timesteps=1000, beta_schedule="linear")):
        cfg = base_config(**cfg_kw)
        s = Sched(cfg)
        n = cfg["num_train_timesteps"]
        timesteps = torch.tensor([0, 17, n // 2, n - 1], dtype=torch.int64)
        for dname, dt in DTYPES.items():
            x0 = torch.randn((4, 16, 4), dtype=torch.float64).to(dt)
            nz = torch.randn((4, 16, 4), dtype=torch.float64).to(dt)
            key = f"noise_{n}_{dname}"
            g.cases.append({"kind": "add_noise", "config": cfg, "dtype": dname, "timesteps": timesteps.tolist(),
                            "original": g.add(key + "/x0", x0), "noise": g.add(key + "/noise", nz),
                            "noisy": g.add(key + "/noisy", add_noise(s, x0, nz, timesteps)),
                            "velocity": g.add(key + "/velocity", get_velocity(s, x0, nz, timesteps))})

    # ---- full 10-step DDIM loops with a fake model (model_output = 0.5 * sample) ----
    for legacy in (True, False):
        for dname, dt in DTYPES.items():
            cfg = base_config(legacy_sample_direction=legacy)
            s = Sched(cfg)
            x = torch.randn((3, 16, 4), dtype=torch.float64).to(dt)
            key = f"loop_{legacy}_{dname}"
            g.add(key + "/init", x)
            for t in ddim_set_timesteps(100, 10, 0):
                x, _, _ = ddim_step(s, 10, 0.5 * x, int(t), x)
            g.cases.append({"kind": "ddim_loop", "config": cfg, "dtype": dname, "num_inference_steps": 10,
                            "init": key + "/init", "final": g.add(key + "/final", x)})
    # an epsilon-prediction loop with eta 1 and a fixed noise sequence (one (3,16,4) draw per step)
    cfg = base_config(prediction_type="epsilon", clip_sample=False, eta=1.0)
    s = Sched(cfg)
    for dname, dt in DTYPES.items():
        x = torch.randn((3, 16, 4), dtype=torch.float64).to(dt)
        noises = torch.randn((10, 3, 16, 4), dtype=torch.float64).to(dt)
        key = f"loop_eta_{dname}"
        g.add(key + "/init", x)
        g.add(key + "/noises", noises)
        for i, t in enumerate(ddim_set_timesteps(100, 10, 0)):
            x, _, _ = ddim_step(s, 10, 0.5 * x, int(t), x, eta=1.0, noise=noises[i])
        g.cases.append({"kind": "ddim_loop", "config": cfg, "dtype": dname, "num_inference_steps": 10,
                        "init": key + "/init", "noises": key + "/noises", "final": g.add(key + "/final", x)})
    g.finish()


# ---------------------------------------------------------------------------------------------
# DP3 LinearNormalizer, mode limits


def dp3_fit(data, dtype, output_max=1.0, output_min=-1.0, range_eps=1e-4):
    data = data.type(dtype)
    dim = int(np.prod(data.shape[-1:]))
    data = data.reshape(-1, dim)
    input_min, _ = data.min(axis=0)
    input_max, _ = data.max(axis=0)
    input_mean = data.mean(axis=0)
    input_std = data.std(axis=0)
    input_range = input_max - input_min
    ignore_dim = input_range < range_eps
    input_range[ignore_dim] = output_max - output_min
    scale = (output_max - output_min) / input_range
    offset = output_min - scale * input_min
    offset[ignore_dim] = (output_max + output_min) / 2 - input_min[ignore_dim]
    return {"scale": scale, "offset": offset, "min": input_min, "max": input_max, "mean": input_mean,
            "std": input_std}


def dp3_normalize(x, p, forward):
    scale, offset = p["scale"], p["offset"]
    src_shape = x.shape
    x = x.reshape(-1, scale.shape[0])
    x = x * scale + offset if forward else (x - offset) / scale
    return x.reshape(src_shape)


def gen_normalizer(root):
    g = GoldenDir(root, "normalizer")
    torch.manual_seed(99)
    for dname, dt in DTYPES.items():
        action = torch.rand((300, 4), dtype=torch.float64) * 2.0 - 0.5
        action[:, 2] = 0.25  # a constant channel: the degenerate branch
        action[:, 3] = action[:, 3] * 3e-5 + 0.1  # range below range_eps
        agent_pos = torch.randn((300, 9), dtype=torch.float64) * 0.3 + 0.7
        point_cloud = torch.rand((12, 2, 64, 6), dtype=torch.float64) * torch.tensor([1, 1, 1, 255, 255, 255.0])
        fields = {"action": action, "agent_pos": agent_pos, "point_cloud": point_cloud}
        for name, data in fields.items():
            data = data.to(dt)
            p = dp3_fit(data, dt)
            key = f"{dname}/{name}"
            probe_shape = (5,) + tuple(data.shape[1:]) if data.dim() > 2 else (7, data.shape[-1])
            probe = (torch.rand(probe_shape, dtype=torch.float64) * 3 - 1).to(dt)
            normalized = dp3_normalize(probe, p, True)
            case = {"kind": "fit", "dtype": dname, "field": name, "data": g.add(key + "/data", data),
                    "probe": g.add(key + "/probe", probe), "normalized": g.add(key + "/normalized", normalized),
                    "unnormalized": g.add(key + "/unnormalized", dp3_normalize(normalized, p, False))}
            for k, v in p.items():
                case[k] = g.add(f"{key}/{k}", v)
            g.cases.append(case)
    g.finish()


def main():
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    # alphas_cumprod of DP3's schedule (squaredcos_cap_v2, 100 steps; float32 sequential cumulative
    # product) at its ten inference timesteps.
    t = make_tables("squaredcos_cap_v2", 100, 0.0001, 0.02)
    acp = t["alphas_cumprod"].numpy()
    spec = {90: 0.0195443723, 80: 0.0851461813, 70: 0.190727443, 60: 0.326115131, 50: 0.478264421,
            40: 0.632515609, 30: 0.774006069, 20: 0.889102936, 10: 0.966716588, 0: 0.999368727}
    for k, v in spec.items():
        assert acp[k] == np.float32(v), (k, acp[k], v)
    assert t["betas"][0].item() == np.float32(0.000631281582) and t["betas"][99].item() == np.float32(0.999)
    gen_diffusion(out)
    gen_normalizer(out)


if __name__ == "__main__":
    main()

#!/usr/bin/python3
"""An independent PyTorch twin of the zoo's whole policies (DP3, ForeDiffusion, state-only Diffusion
Policy), written from the public code of DP3 (YanjieZe/3D-Diffusion-Policy at 47385d9d6f5b),
ForeDiffusion (xwz-z/ForeDiffusion at 5c3362e6a475) and diffusers 0.11.1, with torch 1.13 modules
only. Attribute names give exactly the PyTorch state-dict names (obs_encoder.*, model.*,
model.feature_predictor.model.{0,2,4}).

Pieces: DP3Encoder (PointNet on xyz or xyz+rgb, state MLP), ConditionalUnet1D (FiLM with plain
scale * h + bias), the foresight predictor and its three injection layouts (early / mid / none), the
limits-mode LinearNormalizer, diffusers 0.11.1's DDIM with the legacy and the corrected direction term,
and the policies' predict_action and compute_loss."""
import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


# ---------------------------------------------------------------- observation encoder (SPEC 1)
class PointNetEncoderXYZ(nn.Module):
    """Per-point Linear/LayerNorm/ReLU x3, max over points, Linear + LayerNorm. The coloured variant
    adds a plain Linear(256, 512) before the max."""

    def __init__(self, in_channels, out_channels, colour):
        super().__init__()
        layers = []
        prev = in_channels
        for w in (64, 128, 256):
            layers += [nn.Linear(prev, w), nn.LayerNorm(w), nn.ReLU()]
            prev = w
        if colour:
            layers.append(nn.Linear(256, 512))
            prev = 512
        self.mlp = nn.Sequential(*layers)
        self.final_projection = nn.Sequential(nn.Linear(prev, out_channels), nn.LayerNorm(out_channels))

    def forward(self, points):  # [B, N, C] -> [B, out]
        h = self.mlp(points)
        h = torch.max(h, dim=1)[0]
        return self.final_projection(h)


class DP3Encoder(nn.Module):
    def __init__(self, state_dim, use_pc_color=False, out_channels=64, state_mlp_size=(64, 64)):
        super().__init__()
        self.use_pc_color = use_pc_color
        self.extractor = PointNetEncoderXYZ(6 if use_pc_color else 3, out_channels, use_pc_color)
        layers = []
        prev = state_dim
        for i, s in enumerate(state_mlp_size):
            layers.append(nn.Linear(prev, s))
            if i + 1 < len(state_mlp_size):
                layers.append(nn.ReLU())
            prev = s
        self.state_mlp = nn.Sequential(*layers)
        self.out_dim = out_channels + state_mlp_size[-1]

    def forward(self, points, state):  # [B, N, C>=3], [B, Ds] -> [B, out + state feature]
        pts = points[..., :6] if self.use_pc_color else points[..., :3]
        return torch.cat([self.extractor(pts), self.state_mlp(state)], dim=-1)


# ---------------------------------------------------------------- conditional U-Net (SPEC 2)
class SinusoidalStepEmbedding(nn.Module):
    """[sin(t f_i), cos(t f_i)], f_i = exp(-i ln(10000) / (half - 1)); no parameters (index 0 of
    diffusion_step_encoder)."""

    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def forward(self, t):
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, dtype=t.dtype) * -(math.log(10000.0) / (half - 1)))
        e = t[:, None] * freq[None, :]
        return torch.cat([e.sin(), e.cos()], dim=-1)


class Conv1dBlock(nn.Module):
    def __init__(self, cin, cout, k, groups):
        super().__init__()
        self.block = nn.Sequential(nn.Conv1d(cin, cout, k, padding=k // 2), nn.GroupNorm(groups, cout), nn.Mish())

    def forward(self, x):
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    def __init__(self, cin, cout, cond_dim, k, groups):
        super().__init__()
        self.cout = cout
        self.blocks = nn.ModuleList([Conv1dBlock(cin, cout, k, groups), Conv1dBlock(cout, cout, k, groups)])
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.residual_conv = nn.Conv1d(cin, cout, 1) if cin != cout else None

    def forward(self, x, cond):  # x [B, cin, H], cond [B, cond_dim]
        h = self.blocks[0](x)
        e = self.cond_encoder(cond)
        scale, bias = e[:, :self.cout, None], e[:, self.cout:, None]
        h = scale * h + bias
        h = self.blocks[1](h)
        return h + (self.residual_conv(x) if self.residual_conv is not None else x)


class Downsample1d(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.conv = nn.Conv1d(d, d, 3, stride=2, padding=1)

    def forward(self, x):
        return self.conv(x)


class Upsample1d(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.conv = nn.ConvTranspose1d(d, d, 4, stride=2, padding=1)

    def forward(self, x):
        return self.conv(x)


class FeaturePredictor(nn.Module):
    """ForeDiffusion's future-view predictor: G -> G_hat (one frame feature)."""

    def __init__(self, g, f):
        super().__init__()
        self.model = nn.Sequential(nn.Linear(g, 2 * g), nn.ReLU(), nn.Linear(2 * g, g), nn.ReLU(), nn.Linear(g, f))

    def forward(self, g):
        return self.model(g)


class ConditionalUnet1D(nn.Module):
    """injection: None (plain), "early" (every block sees [t|G|G_hat]), "mid" (down blocks [t|G], mid
    and up blocks [t|G|G_hat]). With foresight_dim the module owns model.feature_predictor."""

    def __init__(self, input_dim, global_cond_dim, step_dim, down_dims, k, groups, injection=None,
                 foresight_dim=None, var_est_hidden=0):
        super().__init__()
        self.injection = injection
        self.diffusion_step_encoder = nn.Sequential(SinusoidalStepEmbedding(step_dim), nn.Linear(step_dim, 4 * step_dim),
                                                    nn.Mish(), nn.Linear(4 * step_dim, step_dim))
        base = step_dim + global_cond_dim
        extra = base + (foresight_dim or 0)
        c_down = extra if injection == "early" else base
        c_rest = extra if injection in ("early", "mid") else base
        dims = [input_dim] + list(down_dims)
        in_out = list(zip(dims[:-1], dims[1:]))
        self.down_modules = nn.ModuleList()
        for i, (di, do) in enumerate(in_out):
            stage = [ConditionalResidualBlock1D(di, do, c_down, k, groups),
                     ConditionalResidualBlock1D(do, do, c_down, k, groups)]
            if i + 1 < len(in_out):
                stage.append(Downsample1d(do))
            self.down_modules.append(nn.ModuleList(stage))
        mid = dims[-1]
        self.mid_modules = nn.ModuleList([ConditionalResidualBlock1D(mid, mid, c_rest, k, groups),
                                          ConditionalResidualBlock1D(mid, mid, c_rest, k, groups)])
        self.up_modules = nn.ModuleList()
        for di, do in reversed(in_out[1:]):
            self.up_modules.append(nn.ModuleList([ConditionalResidualBlock1D(2 * do, di, c_rest, k, groups),
                                                  ConditionalResidualBlock1D(di, di, c_rest, k, groups),
                                                  Upsample1d(di)]))
        self.final_conv = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], k, groups),
                                        nn.Conv1d(down_dims[0], input_dim, 1))
        if foresight_dim is not None:
            self.feature_predictor = FeaturePredictor(global_cond_dim, foresight_dim)
        if var_est_hidden:
            # FlowPolicy's variance head: saved with the model, never evaluated.
            h = var_est_hidden
            self.var_est = nn.Sequential(nn.Linear(input_dim, h), nn.SiLU(), nn.Linear(h, h), nn.SiLU(),
                                         nn.Linear(h, h), nn.SiLU(), nn.Linear(h, 1))

    def forward(self, sample, timesteps, global_cond, foresight=None):
        """sample [B, H, Da], timesteps [B] (any dtype), global_cond [B, G], foresight [B, F]."""
        x = sample.transpose(1, 2)
        temb = self.diffusion_step_encoder(timesteps.to(sample.dtype))
        c = torch.cat([temb, global_cond], dim=-1)
        c_ext = torch.cat([temb, global_cond, foresight], dim=-1) if self.injection else c
        c_down = c_ext if self.injection == "early" else c
        skips = []
        for stage in self.down_modules:
            x = stage[0](x, c_down)
            x = stage[1](x, c_down)
            skips.append(x)
            if len(stage) > 2:
                x = stage[2](x)
        for m in self.mid_modules:
            x = m(x, c_ext)
        for stage in self.up_modules:
            x = torch.cat([x, skips.pop()], dim=1)
            x = stage[0](x, c_ext)
            x = stage[1](x, c_ext)
            x = stage[2](x)
        x = self.final_conv(x)
        return x.transpose(1, 2)


# ---------------------------------------------------------------- normaliser (SPEC 5)
def fit_limits(data, range_eps=1e-4):
    """Limits mode to [-1, 1] per last-axis channel; returns the six state-dict tensors."""
    x = data.reshape(-1, data.shape[-1])
    mn, mx = x.min(dim=0)[0], x.max(dim=0)[0]
    rng = mx - mn
    ignore = rng < range_eps
    rng = torch.where(ignore, torch.full_like(rng, 2.0), rng)
    scale = 2.0 / rng
    offset = -1.0 - scale * mn
    offset = torch.where(ignore, -mn, offset)
    return {"scale": scale, "offset": offset, "input_stats.min": mn, "input_stats.max": mx,
            "input_stats.mean": x.mean(dim=0), "input_stats.std": x.std(dim=0)}


def normalize(field, x):
    return x * field["scale"] + field["offset"]


def unnormalize(field, x):
    return (x - field["offset"]) / field["scale"]


# ---------------------------------------------------------------- diffusion (SPEC 4), diffusers 0.11.1
def squaredcos_alphas_cumprod(n=100, max_beta=0.999):
    """Betas in double rounded to float32; abar the sequential float32 product (SPEC 4's values)."""
    def alpha_bar(t):
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = np.array([min(1 - alpha_bar((i + 1) / n) / alpha_bar(i / n), max_beta) for i in range(n)], dtype=np.float32)
    alphas = np.float32(1) - betas
    out = np.empty(n, dtype=np.float32)
    acc = np.float32(1)
    for i in range(n):
        acc = np.float32(acc * alphas[i])
        out[i] = acc
    return torch.from_numpy(out)


class DDIM:
    """prediction_type sample, epsilon or v_prediction; clip_sample on or off; set_alpha_to_one,
    steps_offset 0, eta 0. Coefficients are float32 0-d tensors as in diffusers; the update runs in the
    sample's dtype. `legacy` is diffusers 0.11.1's direction term, which uses the raw network output; it
    only differs from the corrected one (the predicted noise) for prediction_type sample."""

    def __init__(self, num_train_timesteps=100, legacy=True, prediction_type="sample", clip_sample=True):
        self.n = num_train_timesteps
        self.abar = squaredcos_alphas_cumprod(num_train_timesteps)
        self.legacy = legacy
        self.prediction_type = prediction_type
        self.clip_sample = clip_sample
        self.final = torch.tensor(1.0, dtype=torch.float32)

    def set_timesteps(self, k):
        self.k = k
        ratio = self.n // k
        self.timesteps = [i * ratio for i in reversed(range(k))]

    def step(self, model_output, t, sample):
        prev = t - self.n // self.k
        a_t = self.abar[t]
        a_prev = self.abar[prev] if prev >= 0 else self.final
        b_t = 1 - a_t
        sa, sb = a_t.sqrt().to(sample.dtype), b_t.sqrt().to(sample.dtype)
        if self.prediction_type == "sample":
            x0 = model_output
            eps = model_output if self.legacy else (sample - sa * x0) / sb
        elif self.prediction_type == "epsilon":
            eps = model_output
            x0 = (sample - sb * eps) / sa
        elif self.prediction_type == "v_prediction":
            x0 = sa * sample - sb * model_output
            eps = sa * model_output + sb * sample
        else:
            raise ValueError(self.prediction_type)
        if self.clip_sample:
            x0 = torch.clamp(x0, -1, 1)
        var = ((1 - a_prev) / b_t) * (1 - a_t / a_prev)
        std = 0.0 * var ** 0.5
        direction = ((1 - a_prev - std ** 2) ** 0.5).to(sample.dtype) * eps
        return a_prev.sqrt().to(sample.dtype) * x0 + direction

    def add_noise(self, x0, noise, timesteps):
        sa, sb = self._scales(x0.dtype, timesteps)
        return sa * x0 + sb * noise

    def velocity(self, x0, noise, timesteps):
        """The v_prediction target: sqrt(abar) noise - sqrt(1 - abar) x0."""
        sa, sb = self._scales(x0.dtype, timesteps)
        return sa * noise - sb * x0

    def _scales(self, dtype, timesteps):
        abar = self.abar.to(dtype)[timesteps]
        return (abar ** 0.5)[:, None, None], ((1 - abar) ** 0.5)[:, None, None]


# ---------------------------------------------------------------- policies
class Policy(nn.Module):
    """policy: "dp3", "foresight" (with injection early / mid / none), "lowdim" or "flowpolicy"; the
    generator "diffusion" (DDIM) or "flow" (FlowPolicy's consistency flow matching)."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.policy = cfg["policy"]
        to, da = cfg["n_obs_steps"], cfg["action_dim"]
        if self.policy == "lowdim":
            g = to * cfg["state_dim"]
            fdim = None
        else:
            self.obs_encoder = DP3Encoder(cfg["state_dim"], cfg["use_pc_color"], cfg["encoder_output_dim"],
                                          cfg["state_mlp_size"])
            fdim = self.obs_encoder.out_dim
            g = to * fdim
        injection = None
        foresight_dim = None
        if self.policy == "foresight":
            foresight_dim = fdim
            inj = cfg["foresight"]["injection"]
            injection = None if inj == "none" else inj
        self.generator = cfg.get("generator", "flow" if self.policy == "flowpolicy" else "diffusion")
        var_est = cfg["flow"].get("var_est_hidden_dim", 0) if self.generator == "flow" else 0
        self.model = ConditionalUnet1D(da, g, cfg["diffusion_step_embed_dim"], cfg["down_dims"], cfg["kernel_size"],
                                       cfg["n_groups"], injection, foresight_dim, var_est)
        self.normalizer = {}

    def fit_normalizer(self, point_cloud, agent_pos, action):
        self.normalizer = {"action": fit_limits(action), "agent_pos": fit_limits(agent_pos)}
        if point_cloud is not None:
            self.normalizer["point_cloud"] = fit_limits(point_cloud)

    def normalizer_state_dict(self):
        return {f"normalizer.params_dict.{k}.{m}": v for k, f in self.normalizer.items() for m, v in f.items()}

    def frame_features(self, point_cloud, agent_pos, frames):
        """Normalised per-frame features [B, frames, F] (lowdim: the normalised states)."""
        b = agent_pos.shape[0]
        st = normalize(self.normalizer["agent_pos"], agent_pos[:, :frames])
        if self.policy == "lowdim":
            return st
        pc = normalize(self.normalizer["point_cloud"], point_cloud[:, :frames])
        f = self.obs_encoder(pc.reshape(b * frames, *pc.shape[2:]), st.reshape(b * frames, -1))
        return f.reshape(b, frames, -1)

    def condition(self, point_cloud, agent_pos, with_future):
        to = self.cfg["n_obs_steps"]
        feats = self.frame_features(point_cloud, agent_pos, to + 1 if with_future else to)
        g = feats[:, :to].reshape(feats.shape[0], -1)
        g_hat = self.model.feature_predictor(g) if self.policy == "foresight" else None
        future = feats[:, to] if with_future else None
        return g, g_hat, future

    def denoise(self, trajectory, timesteps, g, g_hat):
        return self.model(trajectory, timesteps, g, g_hat if self.model.injection else None)

    def predict_action(self, point_cloud, agent_pos, noise, legacy, steps=None):
        with torch.no_grad():
            g, g_hat, _ = self.condition(point_cloud, agent_pos, False)
            ns = self.cfg["noise_scheduler"]
            sched = DDIM(ns["num_train_timesteps"], legacy, ns["prediction_type"], ns["clip_sample"])
            sched.set_timesteps(steps or self.cfg["num_inference_steps"])
            x = noise.clone()
            for t in sched.timesteps:
                ts = torch.full((x.shape[0],), t, dtype=torch.int64)
                out = self.denoise(x, ts, g, g_hat)
                x = sched.step(out, t, x)
            action_pred = unnormalize(self.normalizer["action"], x)
            start = self.cfg["n_obs_steps"] - 1
            return action_pred[:, start:start + self.cfg["n_action_steps"]], action_pred

    def compute_loss(self, point_cloud, agent_pos, action, noise, timesteps, beta=0.1):
        fore = self.policy == "foresight"
        g, g_hat, future = self.condition(point_cloud, agent_pos, fore)
        traj = normalize(self.normalizer["action"], action)
        pt = self.cfg["noise_scheduler"]["prediction_type"]
        sched = DDIM(self.cfg["noise_scheduler"]["num_train_timesteps"])
        noisy = sched.add_noise(traj, noise, timesteps)
        pred = self.denoise(noisy, timesteps, g, g_hat)
        target = {"sample": traj, "epsilon": noise, "v_prediction": sched.velocity(traj, noise, timesteps)}[pt]
        l_diff = F.mse_loss(pred, target)
        if not fore:
            return l_diff, torch.zeros((), dtype=l_diff.dtype), l_diff
        l_cons = F.mse_loss(g_hat, future)  # the future feature is not detached (released code)
        return l_diff, l_cons, l_diff + beta * l_cons

    # ---- the flow generator (FlowPolicy), written from its description: time 0 is noise, 1 is data
    def flow_predict_action(self, point_cloud, agent_pos, noise):
        """Euler steps z <- z + F(z, scale * t_i) / N at t_i = i / N * (1 - eps) + eps, no clamp."""
        fc = self.cfg["flow"]
        n = self.cfg["num_inference_steps"]
        with torch.no_grad():
            g, g_hat, _ = self.condition(point_cloud, agent_pos, False)
            z = noise.clone()
            for i in range(n):
                t = i / n * (1 - fc["eps"]) + fc["eps"]
                time = torch.full((z.shape[0],), t, dtype=z.dtype) * fc["time_scale"]
                z = z + self.denoise(z, time, g, g_hat) * (1.0 / n)
            action_pred = unnormalize(self.normalizer["action"], z)
            start = self.cfg["n_obs_steps"] - 1
            return action_pred[:, start:start + self.cfg["n_action_steps"]], action_pred

    def flow_compute_loss(self, point_cloud, agent_pos, action, noise, t, beta=0.1):
        """Segment-wise consistency flow matching at times t [B]; both branches carry gradients unless
        cfg.flow.stop_gradient."""
        fc = self.cfg["flow"]
        fore = self.policy == "foresight"
        g, g_hat, future = self.condition(point_cloud, agent_pos, fore)
        a1 = normalize(self.normalizer["action"], action)
        a0 = noise
        col = lambda v: v.reshape(-1, 1, 1)  # noqa: E731
        r = torch.clamp(t + fc["delta"], max=1.0)
        ends = torch.linspace(0, 1, fc["num_segments"] + 1, dtype=t.dtype)
        s = ends[torch.searchsorted(ends, t, side="left").clamp(min=1)]
        line = lambda u: col(u) * a1 + (1 - col(u)) * a0  # noqa: E731
        xt, xr, xs = line(t), line(r), line(s)
        vt = self.denoise(xt, t * fc["time_scale"], g, g_hat)
        if fc["stop_gradient"]:
            with torch.no_grad():
                vr = self.denoise(xr, r * fc["time_scale"], g, g_hat)
        else:
            vr = self.denoise(xr, r * fc["time_scale"], g, g_hat)
        ft = xt + col(s - t) * vt
        fr = torch.where(col(r < fc["boundary"]), xr + col(s - r) * vr, xs)
        m = ((t < fc["boundary"]) & (s - t > 1.01 * fc["delta"])).to(a1.dtype)
        per_f = ((ft - fr) ** 2).flatten(1).mean(1)
        per_v = (col(m) * (vt - vr) ** 2).flatten(1).mean(1)
        l_flow = (per_f + fc["alpha"] * per_v).mean()
        if not fore:
            return l_flow, torch.zeros((), dtype=l_flow.dtype), l_flow
        l_cons = F.mse_loss(g_hat, future)
        return l_flow, l_cons, l_flow + beta * l_cons


# ---------------------------------------------------------------- the consistency generator (ManiCM)
# Written from its description: consistency function f = c_skip(t) x + c_out(t) F(x, t) with prediction
# type "sample", distilled from a DDIM teacher over K solver steps, sampled by LCM.
def consistency_scalings(cc, t):
    """c_skip, c_out at integer timesteps t, in float32 as ManiCM and diffusers compute them."""
    st = torch.as_tensor(t).to(torch.float32) * cc["timestep_scaling"]
    sd = cc["sigma_data"]
    return sd ** 2 / (st ** 2 + sd ** 2), st / torch.sqrt(st ** 2 + sd ** 2)


def lcm_timesteps(num_train, original, steps):
    grid = [(i + 1) * (num_train // original) - 1 for i in range(original)][::-1]
    picks = np.floor(np.linspace(0, original, num=steps, endpoint=False)).astype(np.int64)
    return [grid[i] for i in picks]


def lcm_predict_action(policy, point_cloud, agent_pos, noise, step_noises):
    """LCM from noise: x0 = clamp(F(x, t)) (clip_sample), d = c_out x0 + c_skip x, then (but after the
    last step) x = sqrt(abar_next) d + sqrt(1 - abar_next) z with the given z's."""
    cfg, cc = policy.cfg, policy.cfg["consistency"]
    ns = cfg["noise_scheduler"]
    abar = squaredcos_alphas_cumprod(ns["num_train_timesteps"])
    ts = lcm_timesteps(ns["num_train_timesteps"], cc["original_inference_steps"], cfg["num_inference_steps"])
    with torch.no_grad():
        g, g_hat, _ = policy.condition(point_cloud, agent_pos, False)
        x = noise.clone()
        for i, t in enumerate(ts):
            tt = torch.full((x.shape[0],), t, dtype=x.dtype)
            x0 = policy.denoise(x, tt, g, g_hat)
            if ns["clip_sample"]:
                x0 = torch.clamp(x0, -1, 1)
            c_skip, c_out = consistency_scalings(cc, t)
            d = c_out.to(x.dtype) * x0 + c_skip.to(x.dtype) * x
            if i + 1 < len(ts):
                a_next = abar[ts[i + 1]]
                x = a_next.sqrt().to(x.dtype) * d + (1 - a_next).sqrt().to(x.dtype) * step_noises[i]
            else:
                x = d
        action_pred = unnormalize(policy.normalizer["action"], x)
        start = cfg["n_obs_steps"] - 1
        return action_pred[:, start:start + cfg["n_action_steps"]], action_pred


def distillation_loss(student, teacher, target, point_cloud, agent_pos, action, noise, index, beta=0.1):
    """ManiCM's loss for solver indices `index` [B]: the student at n = (k+1) T/K - 1 against the target
    at m = max(n - T/K, 0) after the teacher's DDIM step from n to m; encoder frozen."""
    cfg, cc = student.cfg, student.cfg["consistency"]
    num_train = cfg["noise_scheduler"]["num_train_timesteps"]
    stride = num_train // cc["solver_steps"]
    fore = student.policy == "foresight"
    with torch.no_grad():
        g, _, future = student.condition(point_cloud, agent_pos, fore)
    a = normalize(student.normalizer["action"], action)
    n = (index + 1) * stride - 1
    m = torch.clamp(n - stride, min=0)
    abar = squaredcos_alphas_cumprod(num_train)
    col = lambda v: v.reshape(-1, 1, 1).to(a.dtype)  # noqa: E731
    # add_noise takes its square roots in the sample's dtype, the solver step in float32 (its tables)
    abar_d = abar.to(a.dtype)
    x_n = col(abar_d[n].sqrt()) * a + col((1 - abar_d[n]).sqrt()) * noise
    with torch.no_grad():
        t_hat = teacher.model.feature_predictor(g) if fore else None
        x0_t = teacher.denoise(x_n, n, g, t_hat)  # prediction type "sample"
        if cc["solver_noise"] == "model_output":
            eps_t = x0_t  # the released solver step is given the raw output
        else:
            eps_t = (x_n - col(abar[n].sqrt()) * x0_t) / col((1 - abar[n]).sqrt())
        x_m = col(abar[m].sqrt()) * x0_t + col((1 - abar[m]).sqrt()) * eps_t
        g_hat_target = target.feature_predictor(g) if fore else None
        out_target = target(x_m, m, g, g_hat_target if target.injection else None)
        skip_m, cout_m = consistency_scalings(cc, m)
        f_target = col(skip_m) * x_m + col(cout_m) * out_target
    g_hat = student.model.feature_predictor(g) if fore else None
    out_s = student.denoise(x_n, n, g, g_hat)
    skip_n, cout_n = consistency_scalings(cc, n)
    f_student = col(skip_n) * x_n + col(cout_n) * out_s
    l_cd = F.mse_loss(f_student, f_target)
    if not fore:
        return l_cd, torch.zeros((), dtype=l_cd.dtype), l_cd
    l_cons = F.mse_loss(g_hat, future)
    return l_cd, l_cons, l_cd + beta * l_cons


# ---------------------------------------------------------------- the score-distilled generator (SDM Policy)
# Written from its description: a generator G (the student's U-Net, prediction type "sample") queried at
# one integer timestep, a trainable fake score D and the frozen teacher U-Net R as the real score.
def sdm_losses(student, fake, real, point_cloud, agent_pos, z, index, eps):
    """L_G and L_D for generator noise z, score indices `index` [B] and score noise eps; encoder frozen.
    Returns (L_G, L_D)."""
    cfg, sd = student.cfg, student.cfg["score_distillation"]
    num_train = cfg["noise_scheduler"]["num_train_timesteps"]
    stride = num_train // sd["solver_steps"]
    with torch.no_grad():
        g, _, _ = student.condition(point_cloud, agent_pos, False)
    b = z.shape[0]
    x_g = student.model(z, torch.full((b,), sd["generator_timestep"], dtype=torch.int64), g)
    t = (index + 1) * stride - 1
    abar = squaredcos_alphas_cumprod(num_train)
    col = lambda v: v.reshape(-1, 1, 1)  # noqa: E731
    abar_d = abar.to(z.dtype)[t]  # add_noise: abar in the sample's dtype, square roots in it
    x_t = col(abar_d.sqrt()) * x_g + col((1 - abar_d).sqrt()) * eps
    with torch.no_grad():
        out_r = real(x_t, t, g)
    isolated = sd["isolate_generator_gradients"]
    out_d = fake(x_t.detach() if isolated else x_t, t, g)
    alpha = col(abar[t].sqrt().to(z.dtype))  # the released alpha_schedule and sigma_schedule: float32
    sigma = col((1 - abar[t]).sqrt().to(z.dtype))

    def score(out):
        return -(x_t - alpha * out) / sigma ** 2
    with torch.no_grad():
        s_r = score(out_r)
        s_d = score(out_d)
        grad = torch.nan_to_num((s_d - s_r) / torch.abs(s_r).mean())
    l_g = 0.5 * F.mse_loss(x_g, (x_g - grad).detach())
    target = x_g.detach() if (sd["detach_fake_score_target"] or isolated) else x_g
    l_d = torch.mean((out_d - target) ** 2)
    return l_g, l_d


def sdm_batch_gradients(student, fake, real, point_cloud, agent_pos, z, index, eps, epoch):
    """One batch of the released training loop without the optimiser steps: the gradient G's step takes
    (None outside generator epochs), the gradients left in G afterwards and D's gradients. Isolated, G's
    gradients are zeroed before L_G and L_D does not reach G."""
    sd = student.cfg["score_distillation"]
    for p in list(student.model.parameters()) + list(fake.parameters()):
        p.grad = None
    l_g, l_d = sdm_losses(student, fake, real, point_cloud, agent_pos, z, index, eps)
    step = None
    if epoch % sd["generator_every_epochs"] == 0:
        l_g.backward(retain_graph=True)
        step = [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in student.model.parameters()]
        student.model.zero_grad()  # as released: right after G's step, before L_D's backward
    l_d.backward()
    left = [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in student.model.parameters()]
    if sd["isolate_generator_gradients"]:
        assert all(float(x.abs().max()) == 0 for x in left)
    fake_grads = [p.grad.clone() for p in fake.parameters()]
    return l_g, l_d, step, left, fake_grads


def sdm_one_step_predict_action(policy, point_cloud, agent_pos, noise):
    """The one-step sampler: clamp(G(z, generator_timestep)) (clip_sample), unnormalised."""
    cfg, sd = policy.cfg, policy.cfg["score_distillation"]
    with torch.no_grad():
        g, _, _ = policy.condition(point_cloud, agent_pos, False)
        x = policy.model(noise, torch.full((noise.shape[0],), sd["generator_timestep"], dtype=torch.int64), g)
        if cfg["noise_scheduler"]["clip_sample"]:
            x = torch.clamp(x, -1, 1)
        action_pred = unnormalize(policy.normalizer["action"], x)
        start = cfg["n_obs_steps"] - 1
        return action_pred[:, start:start + cfg["n_action_steps"]], action_pred

#!/usr/bin/python3
"""Golden trajectories for optim/: torch.optim.AdamW and SGD (single-tensor path) fed fixed gradients
for 50 steps, with clip_grad_norm_ and LambdaLR over diffusers' warm-up schedules, and an EMA written
as DP3's EMAModel (diffusion_policy/model/diffusion/ema_model.py) does it. float32 and float64.
Writes optim_<dtype>.safetensors into argv[1]."""
import copy
import math
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from golden import save_safetensors  # noqa: E402

STEPS = 50
SHAPES = [(4, 3), (5,), (2, 2, 2)]


# diffusers 0.11.1 optimization.py lr_lambdas, re-implemented.
def constant_with_warmup(warmup):
    def f(s):
        if s < warmup:
            return float(s) / float(max(1.0, warmup))
        return 1.0
    return f


def linear_with_warmup(warmup, total):
    def f(s):
        if s < warmup:
            return float(s) / float(max(1, warmup))
        return max(0.0, float(total - s) / float(max(1, total - warmup)))
    return f


def cosine_with_warmup(warmup, total, num_cycles=0.5):
    def f(s):
        if s < warmup:
            return float(s) / float(max(1, warmup))
        progress = float(s - warmup) / float(max(1, total - warmup))
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * float(num_cycles) * 2.0 * progress)))
    return f


class EMAModel:
    """DP3's EMAModel, trimmed to what the schedule and update need."""

    def __init__(self, model, update_after_step=0, inv_gamma=1.0, power=2 / 3, min_value=0.0, max_value=0.9999):
        self.averaged_model = copy.deepcopy(model)
        self.averaged_model.eval()
        self.averaged_model.requires_grad_(False)
        self.update_after_step = update_after_step
        self.inv_gamma = inv_gamma
        self.power = power
        self.min_value = min_value
        self.max_value = max_value
        self.decay = 0.0
        self.optimization_step = 0

    def get_decay(self, optimization_step):
        step = max(0, optimization_step - self.update_after_step - 1)
        value = 1 - (1 + step / self.inv_gamma) ** -self.power
        if step <= 0:
            return 0.0
        return max(self.min_value, min(value, self.max_value))

    @torch.no_grad()
    def step(self, new_model):
        self.decay = self.get_decay(self.optimization_step)
        for module, ema_module in zip(new_model.modules(), self.averaged_model.modules()):
            for param, ema_param in zip(module.parameters(recurse=False), ema_module.parameters(recurse=False)):
                if not param.requires_grad:
                    ema_param.copy_(param.to(dtype=ema_param.dtype).data)
                else:
                    ema_param.mul_(self.decay)
                    ema_param.add_(param.data.to(dtype=ema_param.dtype), alpha=1 - self.decay)
            # forediff copies buffers from the model each step (DP3's averaged model keeps its own
            # deep-copied buffers, which its policies never change).
            for buf, ema_buf in zip(module.buffers(recurse=False), ema_module.buffers(recurse=False)):
                ema_buf.copy_(buf)
        self.optimization_step += 1


class Tiny(torch.nn.Module):
    def __init__(self, params, buf):
        super().__init__()
        for i, p in enumerate(params):
            self.register_parameter(f"p{i}", torch.nn.Parameter(p.clone()))
        self.register_buffer("b", buf.clone())


def run(dtype, out):
    rng = np.random.default_rng(1234)
    init = [torch.tensor(rng.standard_normal(s), dtype=dtype) for s in SHAPES]
    grads = [[torch.tensor(rng.standard_normal(s) * (0.1 + 2 * (k % 7 == 3)), dtype=dtype) for s in SHAPES]
             for k in range(STEPS)]
    res = {}
    for i, p in enumerate(init):
        res[f"init.p{i}"] = p
        res[f"grads.p{i}"] = torch.stack([g[i] for g in grads])

    def optimize(name, make_opt, lam=None, clip=None):
        params = [torch.nn.Parameter(p.clone()) for p in init]
        opt = make_opt(params)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lam) if lam else None
        traj = [[] for _ in params]
        lrs, norms = [], []
        for k in range(STEPS):
            for p, g in zip(params, grads[k]):
                p.grad = g.clone()
            if k == 10:  # a parameter without a gradient is skipped for this step
                params[1].grad = None
            if clip is not None:
                norms.append(float(torch.nn.utils.clip_grad_norm_([p for p in params if p.grad is not None], clip)))
            lrs.append(opt.param_groups[0]["lr"])
            opt.step()
            if sched:
                sched.step()
            for i, p in enumerate(params):
                traj[i].append(p.detach().clone())
        for i in range(len(params)):
            res[f"{name}.p{i}"] = torch.stack(traj[i])
        res[f"{name}.lr"] = np.array(lrs, dtype=np.float64)
        if norms:
            res[f"{name}.norm"] = np.array(norms, dtype=np.float64)

    optimize("adamw", lambda ps: torch.optim.AdamW(ps, lr=1e-2, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6))
    optimize("adamw_cosine_clip",
             lambda ps: torch.optim.AdamW(ps, lr=3e-2, betas=(0.9, 0.99), eps=1e-6, weight_decay=0.05),
             lam=cosine_with_warmup(5, STEPS), clip=1.0)
    optimize("sgd_momentum", lambda ps: torch.optim.SGD(ps, lr=1e-2, momentum=0.9, dampening=0.1,
                                                        weight_decay=0.01), lam=linear_with_warmup(5, STEPS))
    optimize("sgd_nesterov", lambda ps: torch.optim.SGD(ps, lr=1e-2, momentum=0.8, nesterov=True, weight_decay=0.0),
             lam=constant_with_warmup(7), clip=2.0)
    optimize("sgd_plain", lambda ps: torch.optim.SGD(ps, lr=5e-2))

    # Schedules beyond their end (lambda clamps at 0) through LambdaLR.
    for name, lam in [("constant", constant_with_warmup(10)), ("linear", linear_with_warmup(10, 50)),
                      ("cosine", cosine_with_warmup(10, 50))]:
        opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=0.25)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lam)
        lrs = []
        for _ in range(60):
            lrs.append(opt.param_groups[0]["lr"])
            opt.step()
            sched.step()
        res[f"schedule.{name}"] = np.array(lrs, dtype=np.float64)

    # EMA over a model whose weights follow a random walk, buffer changing too.
    model = Tiny(init, torch.zeros(3, dtype=dtype))
    ema = EMAModel(model, update_after_step=3, inv_gamma=1.0, power=0.75, min_value=0.0, max_value=0.9999)
    ema_traj = {n: [] for n, _ in model.named_parameters()}
    ema_traj["b"] = []
    decays = []
    with torch.no_grad():
        for k in range(STEPS):
            for i, (n, p) in enumerate(model.named_parameters()):
                p.add_(grads[k][i])
            model.b.fill_(float(k))
            ema.step(model)
            decays.append(ema.decay)
            for n, p in ema.averaged_model.named_parameters():
                ema_traj[n].append(p.detach().clone())
            ema_traj["b"].append(ema.averaged_model.b.clone())
    for n, v in ema_traj.items():
        res[f"ema.{n}"] = torch.stack(v)
    res["ema.decay"] = np.array(decays, dtype=np.float64)

    save_safetensors(os.path.join(out, f"optim_{'float32' if dtype == torch.float32 else 'float64'}.safetensors"),
                     res)


if __name__ == "__main__":
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    for dt in (torch.float32, torch.float64):
        run(dt, out)

#!/usr/bin/python3
"""Golden files for whole policies (tests/test_policies.cpp): the PyTorch twin of torch_policies.py at a
small config, for dp3, dp3 with colour, foresight (injection early / mid / none) and lowdim (prediction type
sample, the DP3 / ForeDiffusion setting), dp3 with epsilon and foresight with v_prediction, in float32 and
float64. Each policies_<case>_<dtype>.safetensors holds every parameter by state-dict name, the normaliser,
the config JSON (metadata "config"), raw observations, encoder features, U-Net outputs, predict_action
from given noise (legacy and corrected DDIM direction) and compute_loss with its parameter gradients.
The flow cases (flowpolicy, as released and with the stop-gradient, and foresight with the flow generator)
hold predict_action by Euler steps and the consistency flow matching loss at given times instead.
The distillation cases (distill_<case>_<dtype>.safetensors: manicm as released and with the corrected
solver noise, and a foresight student of a foresight teacher) hold the teacher (its parameters, its
config as metadata "teacher_config"), the student's and the target's U-Nets moved away from it (under
student. and target.), the distillation loss at given noise and solver indices with the student's
gradients, and LCM sampling in 1 and 4 steps (the re-noising draws included).
The SDM cases (sdm_<case>_<dtype>.safetensors: as released, with x_g detached in the fake-score loss, and
corrected) hold the teacher, the generator's and the fake score's U-Nets, both losses and the gradients of
one batch in a generator epoch and in one without, and the generator sampled in one step and by DDIM."""
import json
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from golden import save_safetensors  # noqa: E402
import torch_policies as tp  # noqa: E402

B, N, TO, H, NA, DA, DS = 3, 64, 2, 16, 8, 4, 9
FRAMES = TO + 1  # ForeDiffusion reads frame TO as its target


def make_config(policy, injection="early", use_pc_color=False, step_dim=16, prediction_type="sample",
                clip_sample=True, horizon=H, n_action_steps=NA):
    cfg = {
        "policy": policy, "horizon": horizon, "n_obs_steps": TO, "n_action_steps": n_action_steps, "action_dim": DA,
        "state_dim": DS, "use_pc_color": use_pc_color, "encoder_output_dim": 64, "state_mlp_size": [64, 64],
        "down_dims": [32, 64, 128], "kernel_size": 5, "n_groups": 8, "diffusion_step_embed_dim": step_dim,
        "num_inference_steps": 10,
        "noise_scheduler": {"type": "ddim", "num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2",
                            "beta_start": 0.0001, "beta_end": 0.02, "clip_sample": clip_sample,
                            "set_alpha_to_one": True, "steps_offset": 0, "prediction_type": prediction_type,
                            "legacy_sample_direction": True},
    }
    if policy == "foresight":
        cfg["foresight"] = {"injection": injection, "beta": 0.1, "detach_target": False}
    return cfg


def make_flow_config(policy, stop_gradient=False, steps=1, var_est_hidden_dim=0, horizon=4, n_action_steps=3,
                     injection="early"):
    """FlowPolicy's lineage: horizon 4, 3 executed steps; FlowPolicy's consistency flow matching constants."""
    cfg = make_config(policy, injection, horizon=horizon, n_action_steps=n_action_steps)
    cfg["generator"] = "flow"
    cfg["num_inference_steps"] = steps
    cfg["flow"] = {"eps": 0.01, "num_segments": 2, "boundary": 1.0, "delta": 0.01, "alpha": 1e-5,
                   "time_scale": 99.0, "stop_gradient": stop_gradient, "var_est_hidden_dim": var_est_hidden_dim}
    return cfg


def perturb_norms(policy, gen):
    """Default init leaves norm weights at 1 and biases at 0; move them so that a swapped or ignored
    affine parameter shows."""
    with torch.no_grad():
        for m in policy.modules():
            if isinstance(m, (torch.nn.LayerNorm, torch.nn.GroupNorm)):
                m.weight.add_(0.2 * torch.randn(m.weight.shape, generator=gen))
                m.bias.add_(0.2 * torch.randn(m.bias.shape, generator=gen))


def raw_data(gen, frames, n):
    xyz = torch.rand(frames, N, 3, generator=gen) - 0.5
    rgb = torch.rand(frames, N, 3, generator=gen) * 255
    pc = torch.cat([xyz, rgb], dim=-1)
    state = torch.randn(frames, DS, generator=gen)
    state[:, 4] = 0.25  # a constant channel: scale 1, offset -min
    action = torch.rand(frames, DA, generator=gen) * 2 - 1
    return pc, state, action


def build_case(name, cfg, seed):
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed + 1)
    policy = tp.Policy(cfg)
    perturb_norms(policy, gen)
    # normaliser fitted on a "dataset" of 400 frames
    pc, state, action = raw_data(gen, 400, N)
    uses_pc = cfg["policy"] != "lowdim"
    policy.fit_normalizer(pc if uses_pc else None, state, action)
    # one batch of raw observations (slightly beyond the fitted range in places)
    obs_pc = torch.cat([torch.rand(B, FRAMES, N, 3, generator=gen) * 1.1 - 0.55,
                        torch.rand(B, FRAMES, N, 3, generator=gen) * 255], dim=-1)
    obs_state = torch.randn(B, FRAMES, DS, generator=gen)
    obs_state[:, :, 4] = 0.25 + 0.01 * torch.randn(B, FRAMES, generator=gen)
    h = cfg["horizon"]
    act = torch.rand(B, h, DA, generator=gen) * 2 - 1
    traj = torch.randn(B, h, DA, generator=gen)
    pred_noise = torch.randn(B, h, DA, generator=gen)
    loss_noise = torch.randn(B, h, DA, generator=gen)
    loss_t = torch.tensor([3, 55, 97], dtype=torch.int64)
    # flow times: an inner time, one whose r crosses its segment end (and masks the velocity term), and
    # one whose r clamps to 1 (the jump to the data point)
    flow_t = torch.tensor([0.3, 0.495, 0.995], dtype=torch.float64)
    return policy, dict(obs_pc=obs_pc, obs_state=obs_state, act=act, traj=traj, pred_noise=pred_noise,
                        loss_noise=loss_noise, loss_t=loss_t, flow_t=flow_t)


def write(out_dir, name, cfg, seed, dtype):
    policy, d = build_case(name, cfg, seed)
    policy = policy.to(dtype)
    for f in policy.normalizer.values():
        for k in f:
            f[k] = f[k].to(dtype)
    d = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in d.items()}
    uses_pc = cfg["policy"] != "lowdim"
    fore = cfg["policy"] == "foresight"
    t = {}
    for k, v in policy.state_dict().items():
        t[k] = v
    t.update(policy.normalizer_state_dict())
    t["obs.point_cloud"] = d["obs_pc"]
    t["obs.agent_pos"] = d["obs_state"]
    t["batch.action"] = d["act"]
    with torch.no_grad():
        feats = policy.frame_features(d["obs_pc"], d["obs_state"], FRAMES)
        t["encode.frame_features"] = feats
        g, g_hat, future = policy.condition(d["obs_pc"], d["obs_state"], fore)
        t["encode.global_cond"] = g
        if fore:
            t["encode.foresight"] = g_hat
            t["encode.future_feature"] = future
        t["unet.trajectory"] = d["traj"]
        for ts in (0, 37, 99):
            t[f"unet.out_t{ts}"] = policy.denoise(d["traj"], torch.full((B,), ts, dtype=torch.int64), g, g_hat)
        t["unet.mixed_timesteps"] = torch.tensor([5, 50, 95], dtype=torch.int64)
        t["unet.out_mixed"] = policy.denoise(d["traj"], t["unet.mixed_timesteps"], g, g_hat)
    t["predict.noise"] = d["pred_noise"]
    flow = policy.generator == "flow"
    if flow:
        a, ap = policy.flow_predict_action(d["obs_pc"], d["obs_state"], d["pred_noise"])
        t["predict.flow.action"] = a
        t["predict.flow.action_pred"] = ap
    else:
        for legacy, tag in ((True, "legacy"), (False, "corrected")):
            a, ap = policy.predict_action(d["obs_pc"], d["obs_state"], d["pred_noise"], legacy)
            t[f"predict.{tag}.action"] = a
            t[f"predict.{tag}.action_pred"] = ap
    t["loss.noise"] = d["loss_noise"]
    policy.zero_grad()
    if flow:
        t["loss.flow_times"] = d["flow_t"]
        l_diff, l_cons, total = policy.flow_compute_loss(d["obs_pc"], d["obs_state"], d["act"], d["loss_noise"],
                                                         d["flow_t"])
    else:
        t["loss.timesteps"] = d["loss_t"]
        l_diff, l_cons, total = policy.compute_loss(d["obs_pc"], d["obs_state"], d["act"], d["loss_noise"],
                                                    d["loss_t"])
    total.backward()
    t["loss.diffusion"] = l_diff.detach().reshape(1)
    t["loss.consistency"] = l_cons.detach().reshape(1)
    t["loss.total"] = total.detach().reshape(1)
    for k, p in policy.named_parameters():
        t["grad." + k] = p.grad if p.grad is not None else torch.zeros_like(p)
    if not uses_pc:
        del t["obs.point_cloud"]
    tag = "f32" if dtype == torch.float32 else "f64"
    save_safetensors(os.path.join(out_dir, f"policies_{name}_{tag}.safetensors"),
                     {k: v.detach() for k, v in t.items()},
                     {"format": "forediff-policy/1", "config": json.dumps(cfg)})


CASES = [
    ("dp3", make_config("dp3"), 11),
    ("dp3_color", make_config("dp3", use_pc_color=True, step_dim=32), 12),
    ("foresight_early", make_config("foresight", "early"), 13),
    ("foresight_mid", make_config("foresight", "mid", step_dim=32), 14),
    ("foresight_none", make_config("foresight", "none"), 15),
    ("lowdim", make_config("lowdim"), 16),
    # the other prediction types through a whole policy (DDIM sampling and the loss target)
    ("dp3_epsilon", make_config("dp3", prediction_type="epsilon", clip_sample=False), 17),
    ("foresight_vpred", make_config("foresight", "early", prediction_type="v_prediction"), 18),
    # the flow generator: FlowPolicy as released (both branches differentiated, the unused var_est head),
    # with the stop-gradient, and ForeDiffusion's foresight head on it (two Euler steps, mid injection)
    ("flowpolicy", make_flow_config("flowpolicy", var_est_hidden_dim=32), 19),
    ("flowpolicy_sg", make_flow_config("flowpolicy", stop_gradient=True), 20),
    ("foresight_flow", make_flow_config("foresight", steps=2, injection="mid", horizon=8, n_action_steps=4), 21),
]


def make_consistency_config(policy, solver_noise="model_output", injection="early"):
    cfg = make_config(policy, injection, horizon=4, n_action_steps=3)
    cfg["generator"] = "consistency"
    cfg["num_inference_steps"] = 1
    cfg["consistency"] = {"solver_steps": 10, "original_inference_steps": 50, "timestep_scaling": 10.0,
                          "sigma_data": 0.5, "target_ema_decay": 0.95, "solver_noise": solver_noise}
    return cfg


def perturbed_unet(unet, gen, scale):
    """A copy of a U-Net with every parameter moved by scale * N(0, 1) * its own spread."""
    import copy
    out = copy.deepcopy(unet)
    with torch.no_grad():
        for p in out.parameters():
            p.add_(scale * (p.std() if p.numel() > 1 else 1.0) * torch.randn(p.shape, generator=gen, dtype=p.dtype))
    return out


def write_distillation(out_dir, name, teacher_cfg, student_cfg, seed, dtype):
    teacher, d = build_case(name, teacher_cfg, seed)
    gen = torch.Generator().manual_seed(seed + 7)
    student = tp.Policy(student_cfg)
    student.load_state_dict(teacher.state_dict())
    student.normalizer = teacher.normalizer
    student.model = perturbed_unet(teacher.model, gen, 0.05)
    target = perturbed_unet(teacher.model, gen, 0.03)
    for m in (teacher, student, target):
        m.to(dtype)
    for f in teacher.normalizer.values():
        for k in f:
            f[k] = f[k].to(dtype)
    d = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in d.items()}
    fore = student_cfg["policy"] == "foresight"
    t = dict(teacher.state_dict())
    t.update(teacher.normalizer_state_dict())
    for k, v in student.model.state_dict().items():
        t["student.model." + k] = v
    for k, v in target.state_dict().items():
        t["target." + k] = v
    t["obs.point_cloud"] = d["obs_pc"]
    t["obs.agent_pos"] = d["obs_state"]
    t["batch.action"] = d["act"]
    index = torch.tensor([0, 4, 9], dtype=torch.int64)  # m = 0 (the boundary), an inner step, the noisiest
    t["loss.noise"] = d["loss_noise"]
    t["loss.solver_indices"] = index
    student.zero_grad()
    l_cd, l_cons, total = tp.distillation_loss(student, teacher, target, d["obs_pc"], d["obs_state"], d["act"],
                                               d["loss_noise"], index)
    total.backward()
    t["loss.distill"] = l_cd.detach().reshape(1)
    t["loss.consistency"] = l_cons.detach().reshape(1)
    t["loss.total"] = total.detach().reshape(1)
    for k, p in student.model.named_parameters():
        t["grad.model." + k] = p.grad if p.grad is not None else torch.zeros_like(p)
    t["predict.noise"] = d["pred_noise"]
    for steps in (1, 4):
        student.cfg = dict(student_cfg, num_inference_steps=steps)
        z = [torch.randn(d["pred_noise"].shape, generator=gen).to(dtype) for _ in range(steps - 1)]
        for i, zi in enumerate(z):
            t[f"predict.lcm{steps}.step_noise.{i}"] = zi
        a, ap = tp.lcm_predict_action(student, d["obs_pc"], d["obs_state"], d["pred_noise"], z)
        t[f"predict.lcm{steps}.action"] = a
        t[f"predict.lcm{steps}.action_pred"] = ap
    student.cfg = student_cfg
    assert fore == (teacher_cfg["policy"] == "foresight")
    tag = "f32" if dtype == torch.float32 else "f64"
    save_safetensors(os.path.join(out_dir, f"distill_{name}_{tag}.safetensors"), {k: v.detach() for k, v in t.items()},
                     {"format": "forediff-distillation/1", "config": json.dumps(student_cfg),
                      "teacher_config": json.dumps(teacher_cfg)})


DISTILL_CASES = [
    ("manicm", make_config("dp3", horizon=4, n_action_steps=3), make_consistency_config("manicm"), 31),
    ("manicm_eps", make_config("dp3", horizon=4, n_action_steps=3), make_consistency_config("manicm", "epsilon"), 32),
    ("foresight_cd", make_config("foresight", "mid", horizon=4, n_action_steps=3),
     make_consistency_config("foresight", injection="mid"), 33),
]


def make_sdm_config(detach=False, isolate=False, sampler="ddim"):
    cfg = make_config("sdm", horizon=4, n_action_steps=3)
    cfg["num_inference_steps"] = 10 if sampler == "ddim" else 1
    cfg["score_distillation"] = {"generator_timestep": 100, "solver_steps": 10, "generator_every_epochs": 5,
                                 "sampler": sampler, "detach_fake_score_target": detach,
                                 "isolate_generator_gradients": isolate}
    return cfg


def write_sdm(out_dir, name, teacher_cfg, student_cfg, seed, dtype):
    """SDM: the teacher (its U-Net is the real score), the generator's and the fake score's U-Nets moved
    away from it (student.model., fake.), L_G and L_D at given noises and score indices, the gradient G's
    step takes in a generator epoch (grad.step.), what is left in G's gradients after the batch
    (grad.left.) and D's gradients (grad.fake.); and the generator sampled in one step and by 10-step DDIM."""
    teacher, d = build_case(name, teacher_cfg, seed)
    gen = torch.Generator().manual_seed(seed + 7)
    student = tp.Policy(student_cfg)
    student.load_state_dict(teacher.state_dict())
    student.normalizer = teacher.normalizer
    student.model = perturbed_unet(teacher.model, gen, 0.05)
    fake = perturbed_unet(teacher.model, gen, 0.03)
    score_noise = torch.randn(d["loss_noise"].shape, generator=gen)
    for m in (teacher, student, fake):
        m.to(dtype)
    for f in teacher.normalizer.values():
        for k in f:
            f[k] = f[k].to(dtype)
    d = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in d.items()}
    score_noise = score_noise.to(dtype)
    t = dict(teacher.state_dict())
    t.update(teacher.normalizer_state_dict())
    for k, v in student.model.state_dict().items():
        t["student.model." + k] = v
    for k, v in fake.state_dict().items():
        t["fake." + k] = v
    t["obs.point_cloud"] = d["obs_pc"]
    t["obs.agent_pos"] = d["obs_state"]
    index = torch.tensor([0, 4, 9], dtype=torch.int64)  # t = 9, 49, 99
    t["loss.generator_noise"] = d["loss_noise"]
    t["loss.score_noise"] = score_noise
    t["loss.score_indices"] = index
    names = [k for k, _ in student.model.named_parameters()]
    fake_names = [k for k, _ in fake.named_parameters()]
    for epoch in (0, 1):  # a generator epoch and one without a generator update
        l_g, l_d, step, left, fake_grads = tp.sdm_batch_gradients(student, fake, teacher.model, d["obs_pc"],
                                                                  d["obs_state"], d["loss_noise"], index,
                                                                  score_noise, epoch)
        t[f"loss.epoch{epoch}.generator"] = l_g.detach().reshape(1)
        t[f"loss.epoch{epoch}.fake_score"] = l_d.detach().reshape(1)
        if step is not None:
            for k, v in zip(names, step):
                t[f"grad.epoch{epoch}.step.model.{k}"] = v
        for k, v in zip(names, left):
            t[f"grad.epoch{epoch}.left.model.{k}"] = v
        for k, v in zip(fake_names, fake_grads):
            t[f"grad.epoch{epoch}.fake.{k}"] = v
    t["predict.noise"] = d["pred_noise"]
    a, ap = tp.sdm_one_step_predict_action(student, d["obs_pc"], d["obs_state"], d["pred_noise"])
    t["predict.one_step.action"] = a
    t["predict.one_step.action_pred"] = ap
    a, ap = student.predict_action(d["obs_pc"], d["obs_state"], d["pred_noise"],
                                   student_cfg["noise_scheduler"]["legacy_sample_direction"], steps=10)
    t["predict.ddim.action"] = a
    t["predict.ddim.action_pred"] = ap
    tag = "f32" if dtype == torch.float32 else "f64"
    save_safetensors(os.path.join(out_dir, f"sdm_{name}_{tag}.safetensors"), {k: v.detach() for k, v in t.items()},
                     {"format": "forediff-sdm/1", "config": json.dumps(student_cfg),
                      "teacher_config": json.dumps(teacher_cfg)})


SDM_TEACHER = make_config("dp3", horizon=4, n_action_steps=3)
SDM_CASES = [
    ("released", SDM_TEACHER, make_sdm_config(), 41),
    ("detached", SDM_TEACHER, make_sdm_config(detach=True), 42),  # L_D still reaches G through x_t
    ("corrected", SDM_TEACHER, make_sdm_config(detach=True, isolate=True, sampler="one_step"), 43),
]


def main():
    out_dir = sys.argv[1] if len(sys.argv) > 1 else "."
    os.makedirs(out_dir, exist_ok=True)
    torch.set_num_threads(1)
    for name, cfg, seed in CASES:
        for dtype in (torch.float32, torch.float64):
            write(out_dir, name, cfg, seed, dtype)
    for name, teacher_cfg, student_cfg, seed in DISTILL_CASES:
        for dtype in (torch.float32, torch.float64):
            write_distillation(out_dir, name, teacher_cfg, student_cfg, seed, dtype)
    for name, teacher_cfg, student_cfg, seed in SDM_CASES:
        for dtype in (torch.float32, torch.float64):
            write_sdm(out_dir, name, teacher_cfg, student_cfg, seed, dtype)


if __name__ == "__main__":
    main()

#!/usr/bin/python3
"""PyTorch against forediff on the same checkpoint and inputs, in one run: one full-size DP3 U-Net
evaluation (down_dims 512/1024/2048, horizon 16) and one whole predict_action (encoder + 10 DDIM steps).

usage: compare_pytorch_inference.py BENCH_INFERENCE FOREDIFF_INFER [--threads 2] [--repeats 3]
                                    [--batch 1] [--policy dp3|foresight] [--workdir DIR]

1. Builds the policy in PyTorch (tests/reference/torch_policies.py, the independent twin the parity tests
   use; seed 0), fits its normaliser on random data and writes it as a forediff policy checkpoint, with
   an observation file (point clouds, states and the initial noise).
2. Times PyTorch: the U-Net eager and TorchScript-frozen (torch.jit.freeze(trace); the faster counts)
   and predict_action eager, each the median of --repeats after a warm-up.
3. Runs BENCH_INFERENCE --checkpoint=... (the U-Net, f32 and bf16 weights, and bf16-amx / int8-amx where the
   machine has AMX tiles, bf16-avx512 / int8-vnni where it has AVX512-BF16 / AVX512-VNNI) and FOREDIFF_INFER
   on the same files (predict_action, the same weight types), compares
   forediff's actions with PyTorch's and prints the speed-ups. Needs about 2 GB in the work folder (default: a temporary one, removed afterwards).
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

import side_by_side as sbs
import torch

REFERENCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "reference")
sys.path.insert(0, REFERENCE)
import gen_policies  # noqa: E402
import torch_policies as tp  # noqa: E402
from golden import load_safetensors, save_safetensors  # noqa: E402

POINTS = 512


def time_fn(fn, repeats):
    """Milliseconds, the median of `repeats` calls after one warm-up call."""
    return sbs.median_seconds(fn, repeats, warmup=1) * 1e3


def full_config(policy):
    cfg = gen_policies.make_config(policy, step_dim=128)
    cfg["down_dims"] = [512, 1024, 2048]
    return cfg


def write_inputs(workdir, policy_name, batch):
    """Builds the PyTorch policy, writes its checkpoint and an observation file; returns the policy and
    the observation tensors."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    cfg = full_config(policy_name)
    policy = tp.Policy(cfg).eval()
    frames = cfg["n_obs_steps"]
    policy.fit_normalizer(torch.rand(400, POINTS, 3, generator=gen) * 2 - 1,
                          torch.randn(400, cfg["state_dim"], generator=gen),
                          torch.rand(400, cfg["action_dim"], generator=gen) * 2 - 1)
    obs = {"point_cloud": torch.rand(batch, frames, POINTS, 3, generator=gen) * 2 - 1,
           "agent_pos": torch.randn(batch, frames, cfg["state_dim"], generator=gen),
           "noise": torch.randn(batch, cfg["horizon"], cfg["action_dim"], generator=gen)}
    tensors = dict(policy.state_dict())
    tensors.update(policy.normalizer_state_dict())
    checkpoint = os.path.join(workdir, "policy.safetensors")
    save_safetensors(checkpoint, {k: v.detach() for k, v in tensors.items()},
                     {"format": "forediff-policy/1", "config": json.dumps(cfg)})
    obs_path = os.path.join(workdir, "obs.safetensors")
    save_safetensors(obs_path, obs)
    params = sum(p.numel() for p in policy.model.parameters())
    return policy, cfg, obs, checkpoint, obs_path, params


def run_json(cmd):
    out = subprocess.run(cmd, check=True, capture_output=True, text=True,
                         env=dict(os.environ, OMP_WAIT_POLICY="passive"))
    return out.stdout


def compare_predict_action(infer, checkpoint, obs_path, workdir, weight_types, threads, repeats, torch_action,
                           torch_action_ms, result):
    """forediff-infer's predict_action (--benchmark REPEATS) on PyTorch's checkpoint and observations in each
    weight type: its median time and speed-up over PyTorch's torch_action_ms, and its largest action error
    against torch_action, printed and added to `result` (with action_scale, the largest |action|)."""
    scale = float(torch_action.abs().max())
    for wt in weight_types:
        out_path = os.path.join(workdir, f"actions_{wt}.safetensors")
        line = run_json([infer, "--checkpoint", checkpoint, "--obs", obs_path, "--out", out_path, "--weights", wt,
                         "--threads", str(threads), "--benchmark", str(repeats)]).strip().splitlines()[-1]
        timing = json.loads(line)
        actions, _ = load_safetensors(out_path)
        err = float((torch.from_numpy(actions["action"].copy()) - torch_action).abs().max())
        ms = timing["ms_per_action_median"]
        result[f"forediff_predict_action_{wt}_ms"] = ms
        result[f"max_abs_action_error_{wt}"] = err
        print(f"  forediff predict_action {wt:8s} {ms:9.1f} ms  speed-up over PyTorch "
              f"{torch_action_ms / ms:6.1f}x;  max |action - PyTorch's| {err:.2e} (actions up to {scale:.2f})")
    result["action_scale"] = scale


def common_arguments(ap):
    """The options both comparisons take (this one and compare_image_policy.py)."""
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--workdir")


def work_folder(a, prefix):
    """The work folder (--workdir, made if missing, else a temporary one) and its TemporaryDirectory (None
    for --workdir), after setting PyTorch's thread count to --threads."""
    torch.set_num_threads(a.threads)
    if a.workdir:
        os.makedirs(a.workdir, exist_ok=True)
        return a.workdir, None
    tmp = tempfile.TemporaryDirectory(prefix=prefix)
    return tmp.name, tmp


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("bench")
    ap.add_argument("infer")
    ap.add_argument("--policy", choices=["dp3", "foresight"], default="dp3")
    common_arguments(ap)
    a = ap.parse_args()
    workdir, tmp = work_folder(a, "forediff-compare-")
    policy, cfg, obs, checkpoint, obs_path, params = write_inputs(workdir, a.policy, a.batch)

    # ---- PyTorch
    with torch.no_grad():
        g, g_hat, _ = policy.condition(obs["point_cloud"], obs["agent_pos"], False)
        sample = obs["noise"]
        t = torch.full((a.batch,), 90, dtype=torch.long)
        unet = policy.model
        args = (sample, t, g) if g_hat is None or unet.injection is None else (sample, t, g, g_hat)
        eager_ms = time_fn(lambda: unet(*args), a.repeats)
        frozen = torch.jit.freeze(torch.jit.trace(unet, args, check_trace=False).eval())
        frozen_ms = time_fn(lambda: frozen(*args), a.repeats)
    torch_unet_ms = min(eager_ms, frozen_ms)
    torch_action, _ = policy.predict_action(obs["point_cloud"], obs["agent_pos"], obs["noise"], legacy=True)
    torch_action_ms = time_fn(
        lambda: policy.predict_action(obs["point_cloud"], obs["agent_pos"], obs["noise"], legacy=True), a.repeats)

    print(f"pytorch {torch.__version__}: {a.policy} U-Net {params / 1e6:.1f} M parameters, batch {a.batch}, "
          f"{a.threads} threads, checkpoint {checkpoint}")
    print(f"  U-Net eager          {eager_ms:9.1f} ms")
    print(f"  U-Net frozen         {frozen_ms:9.1f} ms  (torch.jit.freeze(trace))")
    print(f"  predict_action eager {torch_action_ms:9.1f} ms  ({cfg['num_inference_steps']} DDIM steps)")

    # ---- forediff: the U-Net on the same weights
    flt = f"full/unet/b{a.batch}/t{a.threads}/"
    text = run_json([a.bench, f"--checkpoint={checkpoint}", f"--benchmark_filter={flt}", "--benchmark_format=json",
                     f"--benchmark_repetitions={a.repeats}", "--benchmark_report_aggregates_only=true"])
    data = json.loads(text[text.index("{"):text.rindex("}") + 1])
    rows = {b["run_name"].split("/")[4]: b for b in data["benchmarks"] if b.get("aggregate_name") == "median"}
    result = {"torch_unet_eager_ms": eager_ms, "torch_unet_frozen_ms": frozen_ms,
              "torch_predict_action_ms": torch_action_ms}
    # Every weight type bench_inference timed on this machine (the -rows modes are its comparison of two
    # kernel families for one numeric mode, not a --weights value).
    weight_types = [wt for wt in ("f32", "bf16", "bf16-amx", "int8-amx", "bf16-avx512", "int8-vnni") if wt in rows]
    for wt in weight_types:
        r = rows[wt]
        result[f"forediff_unet_{wt}_ms"] = r["ms"]
        print(f"  forediff U-Net {wt:8s}  {r['ms']:9.1f} ms  (floor ratio {r['floor_ratio']:.2f}, "
              f"{r['weight_GBps']:.1f} GB/s, probe {r['bw_probe_GBps']:.1f} GB/s)  "
              f"speed-up over PyTorch {torch_unet_ms / r['ms']:6.1f}x")

    # ---- forediff: predict_action on the same checkpoint and observations
    compare_predict_action(a.infer, checkpoint, obs_path, workdir, weight_types, a.threads, a.repeats, torch_action,
                           torch_action_ms, result)
    print(json.dumps(result))
    if tmp:
        tmp.cleanup()


if __name__ == "__main__":
    main()

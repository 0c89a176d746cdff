#!/usr/bin/python3
"""Times one full-size DP3 U-Net evaluation (down_dims 512/1024/2048, horizon 16, batch 1) in PyTorch,
eager and TorchScript-frozen, takes the faster, then runs forediff's bench_inference on the same shapes
in the same run and prints the speed-up.

usage: compare_pytorch_inference.py BENCH_INFERENCE_BINARY [--threads 2] [--repeats 5] [--batch 1]

The PyTorch model is tests/reference/torch_policies.py's ConditionalUnet1D (the independent twin the
parity tests use), with PyTorch's own random initialisation: latency does not depend on weight values,
so both sides time the same architecture, shapes, dtype and thread count, not the same numbers.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "reference"))
import torch_policies as tp  # noqa: E402


def time_fn(fn, repeats):
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e3


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("bench")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batch", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    unet = tp.ConditionalUnet1D(4, 256, 128, [512, 1024, 2048], 5, 8).eval()
    params = sum(p.numel() for p in unet.parameters())
    sample = torch.randn(a.batch, 16, 4)
    t = torch.full((a.batch,), 90, dtype=torch.long)
    g = torch.randn(a.batch, 256)
    with torch.no_grad():
        eager_ms = time_fn(lambda: unet(sample, t, g), a.repeats)
        frozen = torch.jit.freeze(torch.jit.trace(unet, (sample, t, g), check_trace=False).eval())
        frozen_ms = time_fn(lambda: frozen(sample, t, g), a.repeats)
    torch_ms = min(eager_ms, frozen_ms)
    print(f"pytorch {torch.__version__}: {params / 1e6:.1f} M parameters, batch {a.batch}, {a.threads} threads")
    print(f"  eager  {eager_ms:9.1f} ms per U-Net evaluation")
    print(f"  frozen {frozen_ms:9.1f} ms per U-Net evaluation (torch.jit.freeze(trace))")

    flt = f"full/unet/b{a.batch}/t{a.threads}/"
    out = subprocess.run([a.bench, f"--benchmark_filter={flt}", "--benchmark_format=json",
                          f"--benchmark_repetitions={a.repeats}", "--benchmark_report_aggregates_only=true"],
                         check=True, capture_output=True, text=True, env=dict(os.environ, OMP_WAIT_POLICY="passive"))
    text = out.stdout
    data = json.loads(text[text.index("{"):])
    rows = {}
    for b in data["benchmarks"]:
        if b.get("aggregate_name") == "median":
            rows[b["run_name"].split("/")[4]] = b
    for wt in ("f32", "bf16"):
        if wt in rows:
            ms = rows[wt]["ms"]
            print(f"  forediff {wt:4s} {ms:9.1f} ms  (floor ratio {rows[wt]['floor_ratio']:.2f}, "
                  f"{rows[wt]['weight_GBps']:.1f} GB/s)  speed-up over PyTorch {torch_ms / ms:6.1f}x")
    print(json.dumps({"torch_eager_ms": eager_ms, "torch_frozen_ms": frozen_ms,
                      **{f"forediff_{k}_ms": v["ms"] for k, v in rows.items()}}))


if __name__ == "__main__":
    main()

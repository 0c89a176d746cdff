#!/usr/bin/python3
"""Side-by-side training-step throughput: forediff (bench_train_step) and PyTorch
(bench_train_step_torch.py) on the same policy and batch, in the same run: --model foresight (the default)
the small ForeDiffusion policy at batch 128 (BM_TrainStep), --model image the full-size image Diffusion
Policy at batch 64 (BM_ImageTrainStep). Rounds alternate forediff and PyTorch so both see the same machine
load; each prints its per-step median, and the summary is the median over rounds and the ratio forediff
samples/s / PyTorch samples/s per thread count.

  compare_training_step.py --bench BUILD/benchmarks/bench_train_step [--model foresight|image] [--rounds 3]
                           [--threads 1,2] [--torch-steps 3] [--cxx-repetitions 3] [--keep-heap]

--keep-heap also runs forediff with glibc told to keep freed memory (GLIBC_TUNABLES mmap_max=0 and a
large trim_threshold): forediff's large activations are otherwise fresh mmap pages each step, and the
page faults and zeroing then cost a fifth of the step."""
import json
import os
import statistics
import subprocess
import sys

import side_by_side as sbs

HERE = os.path.dirname(os.path.abspath(__file__))


# The forediff benchmark and batch of each --model.
MODELS = {"foresight": ("BM_TrainStep", 128), "image": ("BM_ImageTrainStep", 64)}


def run_cxx(bench, model, threads, reps, keep_heap):
    filt = MODELS[model][0] + "/threads:(" + "|".join(str(t) for t in threads) + ")/"
    res = {}
    for b in sbs.run_benchmark(bench, filt, reps, keep_heap):
        if b.get("aggregate_name") == "median":
            res[int(b["threads"])] = b["samples_per_s"]
    return res


def run_torch(model, threads, steps):
    out = subprocess.run([sys.executable, os.path.join(HERE, "bench_train_step_torch.py"), "--model", model,
                          "--threads", ",".join(str(t) for t in threads), "--steps", str(steps)],
                         check=True, capture_output=True, text=True).stdout
    return {r["threads"]: r["samples_per_s"] for r in map(json.loads, out.splitlines())}


def main():
    ap = sbs.comparison_parser(__doc__, "path of the bench_train_step program")
    ap.add_argument("--model", choices=sorted(MODELS), default="foresight")
    args = ap.parse_args()
    threads = sbs.thread_counts(args.threads)
    variants = ["forediff"] + (["forediff_keep_heap"] if args.keep_heap else [])
    samples = {v: {t: [] for t in threads} for v in variants + ["torch"]}
    for r in range(args.rounds):
        for v in variants:
            keep_heap = v != "forediff"
            for t, s in run_cxx(args.bench, args.model, threads, args.cxx_repetitions, keep_heap).items():
                samples[v][t].append(s)
        for t, s in run_torch(args.model, threads, args.torch_steps).items():
            samples["torch"][t].append(s)
        print("round %d: " % (r + 1) + json.dumps(samples), flush=True)
    print("\nsamples/s, median over %d rounds (%s, batch %d, forward + backward + AdamW)"
          % (args.rounds, args.model, MODELS[args.model][1]))
    print("%-8s %-20s %-12s %s" % ("threads", "variant", "samples/s", "ratio to PyTorch"))
    for t in threads:
        torch_s = statistics.median(samples["torch"][t])
        print("%-8d %-20s %-12.2f" % (t, "pytorch", torch_s))
        for v in variants:
            s = statistics.median(samples[v][t])
            print("%-8d %-20s %-12.2f %.2fx" % (t, v, s, s / torch_s))


if __name__ == "__main__":
    main()

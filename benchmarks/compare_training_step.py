#!/usr/bin/python3
"""Side-by-side training-step throughput: forediff (bench_train_step) and PyTorch
(bench_train_step_torch.py) on the same small ForeDiffusion policy and batch of 128, in the same run.
Rounds alternate forediff and PyTorch so both see the same machine load; each prints its per-step
median, and the summary is the median over rounds and the ratio forediff samples/s / PyTorch samples/s
per thread count.

  compare_training_step.py --bench BUILD/benchmarks/bench_train_step [--rounds 3] [--threads 1,2]
                           [--torch-steps 3] [--cxx-repetitions 3] [--keep-heap]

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


def run_cxx(bench, threads, reps, keep_heap):
    filt = "BM_TrainStep/threads:(" + "|".join(str(t) for t in threads) + ")/"
    res = {}
    for b in sbs.run_benchmark(bench, filt, reps, keep_heap):
        if b.get("aggregate_name") == "median":
            res[int(b["threads"])] = b["samples_per_s"]
    return res


def run_torch(threads, steps):
    out = subprocess.run([sys.executable, os.path.join(HERE, "bench_train_step_torch.py"), "--threads",
                          ",".join(str(t) for t in threads), "--steps", str(steps)],
                         check=True, capture_output=True, text=True).stdout
    return {r["threads"]: r["samples_per_s"] for r in map(json.loads, out.splitlines())}


def main():
    args = sbs.comparison_parser(__doc__, "path of the bench_train_step program").parse_args()
    threads = sbs.thread_counts(args.threads)
    variants = ["forediff"] + (["forediff_keep_heap"] if args.keep_heap else [])
    samples = {v: {t: [] for t in threads} for v in variants + ["torch"]}
    for r in range(args.rounds):
        for v in variants:
            for t, s in run_cxx(args.bench, threads, args.cxx_repetitions, v != "forediff").items():
                samples[v][t].append(s)
        for t, s in run_torch(threads, args.torch_steps).items():
            samples["torch"][t].append(s)
        print("round %d: " % (r + 1) + json.dumps(samples), flush=True)
    print("\nsamples/s, median over %d rounds (batch 128, forward + backward + AdamW)" % args.rounds)
    print("%-8s %-20s %-12s %s" % ("threads", "variant", "samples/s", "ratio to PyTorch"))
    for t in threads:
        torch_s = statistics.median(samples["torch"][t])
        print("%-8d %-20s %-12.2f" % (t, "pytorch", torch_s))
        for v in variants:
            s = statistics.median(samples[v][t])
            print("%-8d %-20s %-12.2f %.2fx" % (t, v, s, s / torch_s))


if __name__ == "__main__":
    main()

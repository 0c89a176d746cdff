#!/usr/bin/env python3
"""Data-parallel training throughput: forediff-train as 1 process x T threads against K processes x T/K
threads (mpirun), on the small and the full-size DP3 policy, with the same reduction groups so both runs
compute the same bits (checked on the checkpoints). Reads the trainer's log: per step `step_seconds` and
`allreduce_seconds`; reports samples per second (batch / median step time after the warm-up steps) and
the allreduce's share of a step (median of allreduce_seconds / step_seconds: the time a step waits for
the sum after its last backward pass). With --compare-overlap the K-process layout runs a second time
with --allreduce-after-backward (the sum started only after the backward pass, not during it).

    benchmarks/mpi_training_scaling.py --build build --data DATASET.zarr [--steps 20] [--policy small full]
        [--compare-overlap]

Standard library only. docs/training.md, "Training on several processes", states the method.
"""
import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile

POLICIES = {
    # apps/configs/main_dp3.json's policy
    "small": {"policy": "dp3", "down_dims": [32, 64, 128], "diffusion_step_embed_dim": 32},
    # DP3's MetaWorld network (its defaults)
    "full": {"policy": "dp3"},
}


def cpu_name():
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.CalledProcessError):
        pass
    return platform.processor() or "unknown CPU"


def config(policy, args):
    return {
        "policy": POLICIES[policy],
        "training": {
            "seed": 0,
            "batch_size": args.batch_size,
            "num_epochs": 100000,
            "max_steps": args.steps,
            "lr_warmup_steps": 0,
            "reduction_groups": args.groups,
            "checkpoint_every_epochs": 100000,
            "val_ratio": 0.0,
            "val_every_epochs": 100000,
            "log_every_steps": 1000000,
        },
        "data": {"num_points": args.num_points},
    }


def run(command, env):
    done = subprocess.run(command, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit("failed (%d): %s\n%s%s" % (done.returncode, " ".join(command), done.stdout, done.stderr))


def measure(run_dir, warmup, batch_size):
    step, share = [], []
    with open(os.path.join(run_dir, "log.jsonl")) as log:
        for line in log:
            j = json.loads(line)
            if "step_seconds" not in j or j["step"] < warmup:
                continue
            step.append(j["step_seconds"])
            share.append(j["allreduce_seconds"] / j["step_seconds"])
    if not step:
        sys.exit("%s: no timed steps after %d warm-up steps" % (run_dir, warmup))
    return {"samples_per_s": batch_size / statistics.median(step), "step_s": statistics.median(step),
            "allreduce_share": statistics.median(share), "timed_steps": len(step)}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--build", required=True, help="the build folder (apps/forediff-train inside)")
    p.add_argument("--data", required=True, help="DP3 zarr dataset")
    p.add_argument("--policy", nargs="+", choices=sorted(POLICIES), default=["small", "full"])
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3, help="steps left out of the medians")
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--num-points", type=int, default=512)
    p.add_argument("--threads", type=int, default=2, help="cores in all: 1 x THREADS against K x THREADS/K")
    p.add_argument("--processes", type=int, default=2, help="K, a power of two")
    p.add_argument("--groups", type=int, default=0, help="reduction groups (default: K)")
    p.add_argument("--mpirun", default="mpirun")
    p.add_argument("--keep", help="keep the run folders here")
    p.add_argument("--compare-overlap", action="store_true",
                   help="also run the K-process layout with the allreduce after the backward pass")
    args = p.parse_args()
    args.groups = args.groups or args.processes
    if args.threads % args.processes or args.warmup >= args.steps:
        sys.exit("--threads must be a multiple of --processes and --warmup below --steps")
    tool = os.path.join(args.build, "apps", "forediff-train")
    env = dict(os.environ, OMP_WAIT_POLICY="passive", OMPI_ALLOW_RUN_AS_ROOT="1",
               OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    scratch = args.keep or tempfile.mkdtemp(prefix="forediff_mpi_scaling_")
    os.makedirs(scratch, exist_ok=True)
    print("%s; %d steps of batch %d (%d warm-up), %d reduction groups, %d points" %
          (cpu_name(), args.steps, args.batch_size, args.warmup, args.groups, args.num_points))
    print("| policy | processes x threads | samples/s | step (s) | allreduce share |")
    print("| --- | --- | --- | --- | --- |")
    per_rank = args.threads // args.processes
    mpirun = [args.mpirun, "-n", str(args.processes), "--bind-to", "core", "--map-by", "core"]
    layouts = [("1 x %d" % args.threads, [], args.threads, []),
               ("%d x %d" % (args.processes, per_rank), mpirun, per_rank, [])]
    if args.compare_overlap:
        layouts.append(("%d x %d, allreduce after backward" % (args.processes, per_rank), mpirun, per_rank,
                        ["--allreduce-after-backward"]))
    try:
        for policy in args.policy:
            cfg = os.path.join(scratch, policy + ".json")
            with open(cfg, "w") as f:
                json.dump(config(policy, args), f)
            checkpoints = []
            for name, launcher, threads, flags in layouts:
                run_dir = os.path.join(scratch, "%s_%s" % (policy, "".join(c for c in name if c.isalnum())))
                shutil.rmtree(run_dir, ignore_errors=True)
                run(launcher + [tool, "--config", cfg, "--data", args.data, "--out", run_dir, "--threads",
                                str(threads)] + flags, env)
                m = measure(run_dir, args.warmup, args.batch_size)
                print("| %s | %s | %.2f | %.3f | %.1f %% |" %
                      (policy, name, m["samples_per_s"], m["step_s"], 100 * m["allreduce_share"]))
                with open(os.path.join(run_dir, "checkpoint.safetensors"), "rb") as f:
                    checkpoints.append(f.read())
            if any(c != checkpoints[0] for c in checkpoints):
                sys.exit("%s: the layouts' checkpoints differ" % policy)
    finally:
        if not args.keep:
            shutil.rmtree(scratch, ignore_errors=True)
    print("checkpoints bitwise equal across the layouts")


if __name__ == "__main__":
    main()

#!/usr/bin/python3
"""The study tools end to end on a tiny budget: tools/run_experiments.py runs one built-in-task run
(demonstrations, training, periodic and final evaluation), records its results and CPU and wall time
(an interrupted invocation's included), skips the
finished work on a second invocation, --collect-only writes the CSVs without starting anything, and
tools/plot_results.py draws the charts. Usage: check_run_experiments.py SOURCE_DIR TOOLS_DIR SCRATCH."""
import csv
import json
import os
import re
import shutil
import subprocess
import sys

source, tools, scratch = sys.argv[1:4]
shutil.rmtree(scratch, ignore_errors=True)
os.makedirs(scratch)
runner = [sys.executable, os.path.join(source, "tools", "run_experiments.py")]
common = ["--budget", "quick", "--tasks", "reach", "--variants", "dp3", "--seeds", "0", "--epochs", "3",
          "--eval-every", "2", "--eval-episodes", "2", "--final-episodes", "2", "--jobs", "1", "--nice", "0",
          "--tools", tools, "--out", os.path.join(scratch, "out"), "--name", "tiny"]


def fail(msg):
    print("check_run_experiments:", msg)
    sys.exit(1)


def run(argv):
    p = subprocess.run(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, universal_newlines=True)
    if p.returncode != 0:
        fail(f"{' '.join(argv)} exited {p.returncode}:\n{p.stdout}")
    return p.stdout


# An earlier, interrupted invocation of the run (as run_experiments records one): its CPU and wall seconds
# are carried into the run's totals.
run_dir = os.path.join(scratch, "out", "runs", "reach", "demos10", "dp3", "seed0")
os.makedirs(run_dir)
with open(os.path.join(run_dir, "train_cpu_seconds.partial.json"), "w") as f:
    json.dump({"cpu_seconds": 100.0, "wall_seconds": 1000.0}, f)
first = run(runner + common)
results = os.path.join(scratch, "out", "results")
rows = list(csv.DictReader(open(os.path.join(results, "experiments_tiny_runs.csv"))))
if len(rows) != 1:
    fail(f"expected one run row, got {rows}")
r = rows[0]
if int(r["periods"]) != 2 or int(r["final_episodes"]) != 2 or not 0 <= float(r["final_success"]) <= 1:
    fail(f"unexpected run row {r}")
if not float(r["train_cpu_seconds"]) > 100 or not float(r["train_seconds"]) > 1000:
    fail(f"the interrupted invocation's seconds were not carried over: {r}")
periods = list(csv.DictReader(open(os.path.join(results, "experiments_tiny_periods.csv"))))
# Fresh reset seeds per periodic evaluation: each period's evaluation names its own first seed.
seeds = set()
for epoch in (2, 3):
    path = os.path.join(scratch, "out", "runs", "reach", "demos10", "dp3", "seed0", "evals", f"epoch_{epoch}.json")
    with open(path) as f:
        seeds.add(json.load(f)["seed"])
if len(periods) != 2 or len(seeds) != 2:
    fail(f"expected two periods on different reset seeds, got {periods} and seeds {seeds}")
# A second invocation finds everything done: it starts no tool.
second = run(runner + common)
if re.search(r"^\d\d:\d\d:\d\d (train|demos) ", second, re.M):
    fail(f"the second invocation redid finished work:\n{second}")
os.remove(os.path.join(results, "experiments_tiny_runs.csv"))
# An evaluation off the schedule (epoch 1 of every-2; an interrupted run's checkpoint once made one) is
# not a period of the protocol: --collect-only leaves it out.
evals = os.path.join(scratch, "out", "runs", "reach", "demos10", "dp3", "seed0", "evals")
with open(os.path.join(evals, "epoch_2.json")) as f:
    stray = json.load(f)
stray["success_rate"] = 1.0
with open(os.path.join(evals, "epoch_1.json"), "w") as f:
    json.dump(stray, f)
run(runner + common + ["--collect-only"])
if not os.path.exists(os.path.join(results, "experiments_tiny_runs.csv")):
    fail("--collect-only wrote no CSV")
periods = list(csv.DictReader(open(os.path.join(results, "experiments_tiny_periods.csv"))))
if sorted(int(p["epoch"]) for p in periods) != [2, 3]:
    fail(f"an off-schedule evaluation was counted as a period: {periods}")
charts = os.path.join(scratch, "charts")
out = run([sys.executable, os.path.join(source, "tools", "plot_results.py"), "--results", results, "--out", charts,
           "--name", "tiny"])
if not os.path.exists(os.path.join(charts, "experiments_tiny_curves.svg")):
    fail(f"plot_results wrote no curves chart: {out}")
print("check_run_experiments: ok")

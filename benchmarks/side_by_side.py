"""What the side-by-side benchmark scripts share (compare_*.py and their PyTorch twins): the timing loop,
the forediff benchmark program's run, and the common command-line options. Standard library only, so a
script imports it before torch.

    import side_by_side as sbs

    seconds = sbs.step_times(fn, steps, warmup=1)        # wall seconds of each timed call of fn()
    median = sbs.median_seconds(fn, steps, warmup=1)     # their median
    rows = sbs.run_benchmark(bench, "BM_Name/.*", repetitions=3, keep_heap=False, env=None)
    ap = sbs.comparison_parser(__doc__, "path of the bench_x program")   # --bench --rounds --threads ...
    threads = sbs.thread_counts(args.threads)            # "1,2" -> [1, 2]

A script beside this one imports it by name (Python puts the script's own folder first on sys.path)."""
import argparse
import json
import os
import statistics
import subprocess
import time

# GLIBC_TUNABLES that keep freed memory in the process (no mmap for large blocks, no trimming): forediff's
# large activations are otherwise fresh, zero-filled pages every step.
KEEP_HEAP = "glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=68719476736"


def step_times(fn, steps, warmup=1):
    """Calls fn() `warmup` times untimed, then `steps` times; returns each timed call's wall seconds."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def median_seconds(fn, steps, warmup=1):
    """The median of step_times(fn, steps, warmup)."""
    return statistics.median(step_times(fn, steps, warmup))


def run_benchmark(bench, benchmark_filter, repetitions, keep_heap=False, env=None):
    """Runs the Google Benchmark program `bench` on the benchmarks matching `benchmark_filter`, each
    `repetitions` times, with the environment `env` (None: this process's) and, with keep_heap, KEEP_HEAP;
    returns the rows of its JSON output ("benchmarks": iterations and, with repetitions > 1, aggregates)."""
    env = dict(os.environ if env is None else env)
    if keep_heap:
        env["GLIBC_TUNABLES"] = KEEP_HEAP
    out = subprocess.run([bench, "--benchmark_filter=" + benchmark_filter, "--benchmark_format=json",
                          "--benchmark_repetitions=%d" % repetitions, "--benchmark_min_time=0.01"],
                         env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out)["benchmarks"]


def comparison_parser(description, bench_help):
    """An argument parser with the options every comparison takes: --bench (required, `bench_help`),
    --rounds, --threads (a comma-separated list), --torch-steps, --cxx-repetitions and --keep-heap."""
    ap = argparse.ArgumentParser(description=description,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bench", required=True, help=bench_help)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--torch-steps", type=int, default=3)
    ap.add_argument("--cxx-repetitions", type=int, default=3)
    ap.add_argument("--keep-heap", action="store_true")
    return ap


def thread_counts(text):
    """"1,2" -> [1, 2]; anything but positive whole numbers ends the script with a message."""
    try:
        counts = [int(t) for t in text.split(",")]
    except ValueError:
        counts = []
    if not counts or min(counts) < 1:
        raise SystemExit("--threads: a comma-separated list of positive counts, got %r" % text)
    return counts

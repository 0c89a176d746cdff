#!/usr/bin/python3
"""The results tables of docs/performance.md: benchmark output -> results/performance_*.csv -> markdown.

    performance_table.py collect --results results [--bench BENCH.json] [--pytorch PYTORCH.txt]
                                 [--training TRAINING.txt] [--run LABEL] [--cpu NAME] [--commit SHA]
    performance_table.py render --results results [--doc docs/performance.md]

collect reads fresh output and rewrites the CSV of each kind given, replacing the rows of the same CPU
and keeping the other CPUs' (one run per CPU per CSV: the current figures of each host kind; earlier
runs are in git and docs/perf-log.md):
  --bench     bench_inference's Google Benchmark JSON (--benchmark_out=FILE --benchmark_out_format=json,
              or its stdout with --benchmark_format=json); the "full/" benchmarks, medians when
              repeated                                          -> results/performance_inference.csv
  --pytorch   the output of compare_pytorch_inference.py (its last line is a JSON object)
                                                                -> results/performance_pytorch.csv
  --training  the output of compare_training_step.py (its final table)
                                                                -> results/performance_training.csv
Each row records the run label, the date, the commit (git rev-parse, or --commit), the CPU
(/proc/cpuinfo's model name and its AVX-512 / AMX flags, or --cpu) and the command it came from.

render writes results/performance.md from the CSVs present and, with --doc, replaces the text between
each `<!-- results:KIND -->` and `<!-- /results:KIND -->` marker pair of that page with the tables
of that kind, one per CPU. Standard library only.
"""
import argparse
import csv
import datetime
import json
import os
import re
import subprocess
import sys

# The -rows modes: f32 and bf16 on the row kernels, timed beside the panel kernels on AVX-512 CPUs.
WEIGHTS = ["f32", "bf16", "bf16-amx", "int8-amx", "bf16-avx512", "int8-vnni", "f32-rows", "bf16-rows"]
WHAT_LABEL = {"unet": "U-Net", "predict_action": "predict_action"}
COMMON = ["run", "date", "commit", "cpu", "command"]
COLUMNS = {
    "inference": COMMON + ["what", "batch", "threads", "weights", "ms", "floor_ratio", "bw_probe_GBps"],
    "pytorch": COMMON + ["what", "pytorch_ms", "pytorch_variant", "weights", "forediff_ms", "max_abs_action_error",
                         "action_scale"],
    "training": COMMON + ["threads", "variant", "samples_per_s"],
}
COMMANDS = {
    "inference": "build/benchmarks/bench_inference --benchmark_repetitions=3 --benchmark_report_aggregates_only=true "
                 "--benchmark_enable_random_interleaving=true --benchmark_filter='full/'",
    "pytorch": "benchmarks/compare_pytorch_inference.py build/benchmarks/bench_inference build/apps/forediff-infer "
               "--repeats 3",
    "training": "benchmarks/compare_training_step.py --bench build/benchmarks/bench_train_step --rounds 2 "
                "--torch-steps 3 --cxx-repetitions 3 --keep-heap",
}


class TableError(Exception):
    pass


# ---------------------------------------------------------------- machine and provenance

def cpu_description():
    """'<model name>, N logical CPUs (AVX-512, AMX-BF16, ...)' from /proc/cpuinfo."""
    try:
        text = open("/proc/cpuinfo").read()
    except OSError:
        return "unknown CPU"
    model = re.search(r"^model name\s*:\s*(.+)$", text, re.M)
    flags = re.search(r"^flags\s*:\s*(.+)$", text, re.M)
    have = set(flags.group(1).split()) if flags else set()
    named = [("avx512f", "AVX-512"), ("avx512_bf16", "AVX512-BF16"), ("amx_bf16", "AMX-BF16"), ("amx_int8", "AMX-INT8"),
             ("avx2", "AVX2")]
    features = [label for flag, label in named if flag in have]
    if "AVX-512" in features:
        features.remove("AVX2")
    cpus = len(re.findall(r"^processor\s*:", text, re.M))
    name = model.group(1).strip() if model else "unknown CPU"
    return f"{name}, {cpus} logical CPUs" + (f" ({', '.join(features)})" if features else "")


def git_commit():
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=os.path.dirname(os.path.abspath(__file__)), check=True)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


# ---------------------------------------------------------------- parsing benchmark output

def json_object_in(text, source):
    start, end = text.find("{"), text.rfind("}")
    if start < 0 or end < start:
        raise TableError(f"{source}: no JSON object found")
    try:
        return json.loads(text[start:end + 1])
    except json.JSONDecodeError as e:
        raise TableError(f"{source}: not Google Benchmark JSON ({e})") from e


def parse_bench(path):
    """bench_inference JSON -> inference rows (without provenance)."""
    data = json_object_in(open(path).read(), path)
    entries = data.get("benchmarks")
    if not isinstance(entries, list):
        raise TableError(f"{path}: no 'benchmarks' list")
    repeated = any(b.get("run_type") == "aggregate" for b in entries)
    rows = []
    for b in entries:
        if repeated and b.get("aggregate_name") != "median":
            continue
        parts = b.get("run_name", b.get("name", "")).split("/")
        # full/<unet|predict_action>/b<B>/t<T>/<weights>
        if len(parts) < 5 or parts[0] != "full" or parts[1] not in WHAT_LABEL:
            continue
        if "ms" not in b:
            continue
        rows.append({"what": parts[1], "batch": parts[2].lstrip("b"), "threads": parts[3].lstrip("t"),
                     "weights": parts[4], "ms": f"{b['ms']:.4g}",
                     "floor_ratio": f"{b['floor_ratio']:.2f}" if "floor_ratio" in b else "",
                     "bw_probe_GBps": f"{b['bw_probe_GBps']:.1f}" if "bw_probe_GBps" in b else ""})
    if not rows:
        raise TableError(f"{path}: no full-size bench_inference results (run it with --benchmark_filter='full/')")
    return rows


def parse_pytorch(path):
    """compare_pytorch_inference.py output -> pytorch rows."""
    lines = [l for l in open(path).read().splitlines() if l.strip().startswith("{")]
    if not lines:
        raise TableError(f"{path}: no result line (the JSON object compare_pytorch_inference.py prints last)")
    r = json.loads(lines[-1])
    rows = []
    eager, frozen = r["torch_unet_eager_ms"], r["torch_unet_frozen_ms"]
    unet_ms, unet_variant = (eager, "eager") if eager <= frozen else (frozen, "TorchScript frozen")
    for wt in WEIGHTS:
        if f"forediff_unet_{wt}_ms" in r:
            rows.append({"what": "unet", "pytorch_ms": f"{unet_ms:.4g}", "pytorch_variant": unet_variant,
                         "weights": wt, "forediff_ms": f"{r[f'forediff_unet_{wt}_ms']:.4g}",
                         "max_abs_action_error": "", "action_scale": ""})
    for wt in WEIGHTS:
        if f"forediff_predict_action_{wt}_ms" in r:
            rows.append({"what": "predict_action", "pytorch_ms": f"{r['torch_predict_action_ms']:.4g}",
                         "pytorch_variant": "eager", "weights": wt,
                         "forediff_ms": f"{r[f'forediff_predict_action_{wt}_ms']:.4g}",
                         "max_abs_action_error": f"{r[f'max_abs_action_error_{wt}']:.2g}",
                         "action_scale": f"{r['action_scale']:.3g}"})
    return rows


def parse_training(path):
    """compare_training_step.py output (its final table) -> training rows."""
    rows = []
    for line in open(path).read().splitlines():
        m = re.match(r"^(\d+)\s+(pytorch|forediff|forediff_keep_heap)\s+([0-9.]+)", line)
        if m:
            rows.append({"threads": m.group(1), "variant": m.group(2), "samples_per_s": m.group(3)})
    if not rows:
        raise TableError(f"{path}: no final table of compare_training_step.py found")
    return rows


# ---------------------------------------------------------------- CSV

def csv_path(results, kind):
    return os.path.join(results, f"performance_{kind}.csv")


def write_csv(path, columns, rows):
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns, lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({c: r.get(c, "") for c in columns})
    os.replace(tmp, path)


def read_csv(path):
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------- markdown

def provenance(rows):
    r = rows[0]
    return (f"Run {r['run']}, {r['date']}, commit {r['commit']}, on {r['cpu']}. "
            f"Command: `{r['command']}`.")


def fmt_ms(v):
    """A time as the CSV holds it (collect writes four significant digits: 8.86, 94.7, 114.8, 1694)."""
    float(v)  # a ValueError names a malformed cell
    return str(v)


def render_inference(rows):
    cells = {}
    order = []
    for r in rows:
        key = (r["what"], int(r["batch"]), int(r["threads"]))
        if key not in cells:
            cells[key] = {}
            order.append(key)
        cells[key][r["weights"]] = r
    present = [wt for wt in WEIGHTS if any(wt in c for c in cells.values())]
    order.sort(key=lambda k: (k[1], k[0] != "unet", k[2]))
    head = ["what", "batch", "threads"] + [f"{wt} ms" for wt in present]
    others = [wt for wt in present if wt != "f32"]
    if "f32" in present and others:
        head.append("speed-up over f32: " + " / ".join(others))
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key in order:
        c = cells[key]
        line = [WHAT_LABEL[key[0]], str(key[1]), str(key[2])]
        for wt in present:
            r = c.get(wt)
            if r is None:
                line.append("")
                continue
            ratio = f" ({float(r['floor_ratio']):.2f})" if r.get("floor_ratio") else ""
            line.append(fmt_ms(r["ms"]) + ratio)
        if len(head) > len(line):
            f32 = float(c["f32"]["ms"]) if "f32" in c else None
            line.append(" / ".join(f"{f32 / float(c[wt]['ms']):.2f}x" if f32 and wt in c else "-" for wt in others))
        out.append("| " + " | ".join(line) + " |")
    probes = sorted({r["bw_probe_GBps"] for r in rows if r.get("bw_probe_GBps")})
    note = ("Medians; in brackets the floor ratio, the time over the bandwidth floor (the weight bytes read "
            "at the bandwidth probe's rate")
    note += f", {' / '.join(probes)} GB/s in this run)." if probes else ")."
    return "\n".join([provenance(rows), "", *out, "", note])


def render_pytorch(rows):
    by_what = {}
    for r in rows:
        by_what.setdefault(r["what"], {})[r["weights"]] = r
    present = [wt for wt in WEIGHTS if any(wt in d for d in by_what.values())]
    head = ["", "PyTorch"] + [f"forediff {wt}" for wt in present]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    scale = ""
    for what in ("unet", "predict_action"):
        d = by_what.get(what)
        if not d:
            continue
        first = next(iter(d.values()))
        torch_ms = float(first["pytorch_ms"])
        label = "one U-Net evaluation" if what == "unet" else "predict_action (encoder + sampler steps)"
        line = [label, f"{fmt_ms(torch_ms)} ms ({first['pytorch_variant']})"]
        for wt in present:
            r = d.get(wt)
            line.append(f"{fmt_ms(r['forediff_ms'])} ms: {torch_ms / float(r['forediff_ms']):.1f}x" if r else "")
        out.append("| " + " | ".join(line) + " |")
        if what == "predict_action":
            scale = first.get("action_scale", "")
            err = ["max \\|action - PyTorch's\\|" + (f" (actions up to {scale})" if scale else ""), ""]
            err += [f"{float(d[wt]['max_abs_action_error']):.1e}" if wt in d else "" for wt in present]
            out.append("| " + " | ".join(err) + " |")
    return "\n".join([provenance(rows), "", *out, "",
                      "PyTorch: the faster of eager and TorchScript-frozen for the U-Net, eager for predict_action; "
                      "speed-ups are PyTorch's time over forediff's."])


def render_training(rows):
    by_threads = {}
    for r in rows:
        by_threads.setdefault(int(r["threads"]), {})[r["variant"]] = float(r["samples_per_s"])
    variants = [v for v in ("forediff", "forediff_keep_heap") if any(v in d for d in by_threads.values())]
    head = ["threads", "PyTorch samples/s"]
    for v in variants:
        head += ["forediff samples/s" if v == "forediff" else "forediff, keep-heap", "ratio"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for t in sorted(by_threads):
        d = by_threads[t]
        torch_s = d.get("pytorch")
        line = [str(t), f"{torch_s:.2f}" if torch_s else ""]
        for v in variants:
            s = d.get(v)
            line += [f"{s:.1f}" if s else "", f"{s / torch_s:.1f}x" if s and torch_s else ""]
        out.append("| " + " | ".join(line) + " |")
    return "\n".join([provenance(rows), "", *out, "",
                      "Samples per second of one training step (batch 128: forward, backward, AdamW), medians "
                      "over alternating rounds."])


RENDER = {"inference": render_inference, "pytorch": render_pytorch, "training": render_training}
TITLES = {"inference": "Inference, full-size DP3 policy (bench_inference)",
          "pytorch": "Inference against PyTorch on the same checkpoint (compare_pytorch_inference.py)",
          "training": "Training step against PyTorch (compare_training_step.py)"}


def by_cpu(rows):
    """Rows grouped by their CPU, in the order the CSV first names each."""
    groups = {}
    for r in rows:
        groups.setdefault(r["cpu"], []).append(r)
    return list(groups.values())


def render(results, doc):
    tables = {}
    for kind in COLUMNS:
        rows = read_csv(csv_path(results, kind))
        if rows:
            tables[kind] = "\n\n".join(RENDER[kind](group) for group in by_cpu(rows))
    if not tables:
        raise TableError(f"{results}: no performance_*.csv to render")
    md = ["<!-- Generated by benchmarks/performance_table.py from the performance_*.csv files beside it. -->", ""]
    for kind, text in tables.items():
        md += [f"## {TITLES[kind]}", "", text, ""]
    out = os.path.join(results, "performance.md")
    with open(out + ".tmp", "w") as f:
        f.write("\n".join(md))
    os.replace(out + ".tmp", out)
    written = [out]
    if doc:
        page = open(doc).read()
        for kind, text in tables.items():
            pattern = re.compile(rf"(<!-- results:{kind} -->\n).*?(<!-- /results:{kind} -->)", re.S)
            if not pattern.search(page):
                continue
            page = pattern.sub(lambda m: m.group(1) + text + "\n" + m.group(2), page)
        with open(doc + ".tmp", "w") as f:
            f.write(page)
        os.replace(doc + ".tmp", doc)
        written.append(doc)
    return written


def collect(a):
    parsed = {}
    if a.bench:
        parsed["inference"] = parse_bench(a.bench)
    if a.pytorch:
        parsed["pytorch"] = parse_pytorch(a.pytorch)
    if a.training:
        parsed["training"] = parse_training(a.training)
    if not parsed:
        raise TableError("collect: give at least one of --bench, --pytorch, --training")
    os.makedirs(a.results, exist_ok=True)
    meta = {"run": a.run, "date": a.date or datetime.date.today().isoformat(), "commit": a.commit or git_commit(),
            "cpu": a.cpu or cpu_description()}
    written = []
    for kind, rows in parsed.items():
        for r in rows:
            r.update(meta)
            r["command"] = COMMANDS[kind]
        path = csv_path(a.results, kind)
        kept = [r for r in read_csv(path) if r.get("cpu") != meta["cpu"]]
        write_csv(path, COLUMNS[kind], kept + rows)
        written.append(path)
    return written


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect", help="benchmark output -> results/performance_*.csv")
    c.add_argument("--results", required=True)
    c.add_argument("--bench")
    c.add_argument("--pytorch")
    c.add_argument("--training")
    c.add_argument("--run", default="latest", help="a label for the run (default: latest)")
    c.add_argument("--date", help="default: today")
    c.add_argument("--commit", help="default: git rev-parse --short HEAD")
    c.add_argument("--cpu", help="default: from /proc/cpuinfo")
    r = sub.add_parser("render", help="results/performance_*.csv -> results/performance.md (and the doc page)")
    r.add_argument("--results", required=True)
    r.add_argument("--doc", help="a page with <!-- results:KIND --> ... <!-- /results:KIND --> markers to fill")
    a = ap.parse_args()
    try:
        written = collect(a) if a.cmd == "collect" else render(a.results, a.doc)
    except (TableError, OSError, KeyError, ValueError) as e:
        print(f"performance_table: error: {e}", file=sys.stderr)
        return 2
    print("wrote", ", ".join(written))
    return 0


if __name__ == "__main__":
    sys.exit(main())

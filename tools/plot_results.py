#!/usr/bin/python3
"""SVG charts of tools/run_experiments.py's CSVs, written by a small pure-Python SVG writer.

    tools/plot_results.py --results RESULTS_DIR --out docs/images [--name NAME]

Writes, where the CSVs hold the runs each needs:
  experiments_curves.svg     success rate vs epoch per variant (mean over seeds, band = min..max), a panel per task
  experiments_protocol.svg   top-5 protocol vs plain final success per variant and task (bars = mean over
                             seeds, whiskers = std, dots = seeds)
  experiments_injection.svg  the injection ablation (DP3, ForeDiffusion injection none / early / mid)
  experiments_beta.svg       the beta ablation (fixed / dynamic / none, early injection)
  experiments_demos.svg      final success vs number of demonstrations per variant
Standard library only.
"""
import argparse
import csv
import math
import os
import sys
from xml.sax.saxutils import escape

# Okabe-Ito colours (distinguishable with colour-vision deficiencies), one per variant.
COLORS = {"dp3": "#0072B2", "fd-early": "#D55E00", "fd-mid": "#009E73", "fd-none": "#CC79A7",
          "fd-dynamic": "#E69F00", "fd-nobeta": "#56B4E9"}
LABELS = {"dp3": "DP3", "fd-early": "ForeDiff, early injection", "fd-mid": "ForeDiff, mid injection",
          "fd-none": "ForeDiff, no injection", "fd-dynamic": "ForeDiff, dynamic beta",
          "fd-nobeta": "ForeDiff, beta = 0 (no L_cons)"}
VARIANT_ORDER = ["dp3", "fd-none", "fd-early", "fd-mid", "fd-dynamic", "fd-nobeta"]
TASK_ORDER = ["reach", "push", "pick-place", "pick-place-shelf", "push-wall", "stack", "peg-insert",
              "metaworld/push-wall", "metaworld/hammer", "metaworld/pick-out-of-hole", "metaworld/pick-place-wall"]
FONT = "DejaVu Sans, Helvetica, Arial, sans-serif"


class Svg:
    def __init__(self, width, height):
        self.w, self.h, self.items = width, height, []
        self.rect(0, 0, width, height, fill="#ffffff")

    def add(self, s):
        self.items.append(s)

    def rect(self, x, y, w, h, fill, stroke="none", opacity=1.0, sw=1):
        self.add(f'<rect x="{x:.1f}" y="{y:.1f}" width="{max(w, 0):.1f}" height="{max(h, 0):.1f}" fill="{fill}" '
                 f'stroke="{stroke}" stroke-width="{sw}" fill-opacity="{opacity}"/>')

    def line(self, x1, y1, x2, y2, stroke="#000", sw=1, dash=None, opacity=1.0):
        d = f' stroke-dasharray="{dash}"' if dash else ""
        self.add(f'<line x1="{x1:.1f}" y1="{y1:.1f}" x2="{x2:.1f}" y2="{y2:.1f}" stroke="{stroke}" '
                 f'stroke-width="{sw}" stroke-opacity="{opacity}"{d}/>')

    def polyline(self, pts, stroke, sw=2.5):
        p = " ".join(f"{x:.1f},{y:.1f}" for x, y in pts)
        self.add(f'<polyline points="{p}" fill="none" stroke="{stroke}" stroke-width="{sw}" '
                 f'stroke-linejoin="round" stroke-linecap="round"/>')

    def polygon(self, pts, fill, opacity):
        p = " ".join(f"{x:.1f},{y:.1f}" for x, y in pts)
        self.add(f'<polygon points="{p}" fill="{fill}" fill-opacity="{opacity}" stroke="none"/>')

    def circle(self, x, y, r, fill, stroke="#fff", sw=1):
        self.add(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="{r}" fill="{fill}" stroke="{stroke}" stroke-width="{sw}"/>')

    def text(self, x, y, s, size=14, anchor="start", weight="normal", color="#222", rotate=None):
        tr = f' transform="rotate({rotate} {x:.1f} {y:.1f})"' if rotate is not None else ""
        self.add(f'<text x="{x:.1f}" y="{y:.1f}" font-family="{FONT}" font-size="{size}" text-anchor="{anchor}" '
                 f'font-weight="{weight}" fill="{color}"{tr}>{escape(str(s))}</text>')

    def write(self, path):
        body = "\n".join(self.items)
        svg = (f'<svg xmlns="http://www.w3.org/2000/svg" width="{self.w}" height="{self.h}" '
               f'viewBox="0 0 {self.w} {self.h}">\n{body}\n</svg>\n')
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            f.write(svg)
        os.replace(tmp, path)


def nice_ticks(lo, hi, n=5):
    if hi <= lo:
        hi = lo + 1
    raw = (hi - lo) / n
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=mag * 10)
    t = math.ceil(lo / step) * step
    out = []
    while t <= hi + 1e-9:
        out.append(round(t, 10))
        t += step
    return out


def read_csv(path):
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return list(csv.DictReader(f))


def mean(xs):
    return sum(xs) / len(xs) if xs else float("nan")


def std(xs):
    m = mean(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / len(xs)) if xs else float("nan")


def order(items, ref):
    return sorted(items, key=lambda x: (ref.index(x) if x in ref else len(ref), x))


def per_task(runs, key):
    """'100' when every task has the same value of key, else '100 on push, 50 on pick-place-shelf'."""
    vals = {}
    for r in runs:
        vals.setdefault(r["task"], r[key])
    if len(set(vals.values())) <= 1:
        return next(iter(vals.values()), "")
    return ", ".join(f"{v} on {t}" for t, v in sorted(vals.items(), key=lambda x: TASK_ORDER.index(x[0]) if x[0] in TASK_ORDER else 99))


def y_axis(svg, x0, y0, h, label, pct=True):
    """Success-rate axis 0..1 at x0, from y0 (top) over h pixels, with grid lines to the right."""
    for t in (0, 0.2, 0.4, 0.6, 0.8, 1.0):
        y = y0 + h * (1 - t)
        svg.text(x0 - 8, y + 5, f"{int(round(100 * t))}%" if pct else t, 13, "end", color="#444")
    svg.text(x0 - 50, y0 + h / 2, label, 14, "middle", rotate=-90, color="#333")


def grid(svg, x0, y0, w, h):
    for t in (0, 0.2, 0.4, 0.6, 0.8, 1.0):
        y = y0 + h * (1 - t)
        svg.line(x0, y, x0 + w, y, "#dddddd" if t > 0 else "#555", 1)


def legend(svg, x, y, entries, cols=None, colw=250):
    """entries: (kind, colour, label); kind 'line', 'bar', 'bar-light'."""
    cols = cols or len(entries)
    for i, (kind, color, label) in enumerate(entries):
        cx, cy = x + (i % cols) * colw, y + (i // cols) * 22
        if kind == "line":
            svg.line(cx, cy - 5, cx + 26, cy - 5, color, 3)
        elif kind == "bar":
            svg.rect(cx, cy - 13, 26, 14, color)
        elif kind == "bar-light":
            svg.rect(cx, cy - 13, 26, 14, color, stroke=color, opacity=0.35, sw=1.5)
        svg.text(cx + 34, cy, label, 13)


def plot_curves(periods, runs, path):
    tasks = order({r["task"] for r in periods}, TASK_ORDER)
    if not tasks:
        return False
    pw, ph, ml, mt = (420 if len(tasks) > 1 else 600), 280, 80, 95
    width = max(ml + len(tasks) * (pw + 80) + 20, 820)
    variants_all = order({r["variant"] for r in periods}, VARIANT_ORDER)
    cols = 3
    legend_rows = math.ceil(len(variants_all) / cols) + 1
    svg = Svg(width, mt + ph + 70 + 22 * legend_rows)
    svg.text(20, 30, "Success rate during training (periodic evaluation of the EMA policy)", 18, weight="bold")
    svg.text(20, 52, "line: mean over seeds; band: min to max over seeds; "
             f"{periods[0]['episodes']} episodes per point", 13, color="#555")
    for ti, task in enumerate(tasks):
        x0 = ml + ti * (pw + 80)
        rows = [r for r in periods if r["task"] == task]
        demos = main_demos(rows)
        rows = [r for r in rows if int(r["demos"]) == demos]
        emax = max(int(r["epoch"]) for r in rows)
        grid(svg, x0, mt, pw, ph)
        if ti == 0:
            y_axis(svg, x0, mt, ph, "success rate")
        else:
            y_axis(svg, x0, mt, ph, "")
        for t in nice_ticks(0, emax, 6):
            x = x0 + pw * t / emax
            svg.line(x, mt + ph, x, mt + ph + 5, "#555")
            svg.text(x, mt + ph + 20, int(t), 13, "middle", color="#444")
        svg.text(x0 + pw / 2, mt + ph + 42, "epoch", 14, "middle", color="#333")
        svg.text(x0 + pw / 2, mt - 8, f"{task} ({rows[0]['tier']}, {demos} demos)", 15, "middle", weight="bold")
        for vi, v in enumerate(order({r["variant"] for r in rows}, VARIANT_ORDER)):
            by_epoch = {}
            for r in rows:
                if r["variant"] == v:
                    by_epoch.setdefault(int(r["epoch"]), []).append(float(r["success_rate"]))
            es = sorted(by_epoch)
            px = lambda e: x0 + pw * e / emax
            py = lambda s: mt + ph * (1 - s)
            band = [(px(e), py(max(by_epoch[e]))) for e in es] + [(px(e), py(min(by_epoch[e]))) for e in reversed(es)]
            svg.polygon(band, COLORS.get(v, "#888"), 0.15)
            svg.polyline([(px(e), py(mean(by_epoch[e]))) for e in es], COLORS.get(v, "#888"))
            for e in es:
                svg.circle(px(e), py(mean(by_epoch[e])), 3.5, COLORS.get(v, "#888"))
            fin = [float(r["final_success"]) for r in runs
                   if r["task"] == task and r["variant"] == v and int(r["demos"]) == demos]
            if fin:  # the plain many-episode rate of the final policy, a hollow diamond right of the last point
                fx, fy = px(emax) + 12 + 10 * vi, py(mean(fin))
                svg.polygon([(fx, fy - 7), (fx + 7, fy), (fx, fy + 7), (fx - 7, fy)], "#ffffff", 1.0)
                svg.add(f'<polygon points="{fx:.1f},{fy - 7:.1f} {fx + 7:.1f},{fy:.1f} {fx:.1f},{fy + 7:.1f} '
                        f'{fx - 7:.1f},{fy:.1f}" fill="none" stroke="{COLORS.get(v, "#888")}" stroke-width="2.5"/>')
    ly = mt + ph + 72
    legend(svg, ml, ly, [("line", COLORS.get(v, "#888"), LABELS.get(v, v)) for v in variants_all], cols=cols)
    ly += 22 * math.ceil(len(variants_all) / cols)
    svg.add(f'<polygon points="{ml + 13},{ly - 13} {ml + 20},{ly - 6} {ml + 13},{ly + 1} {ml + 6},{ly - 6}" '
            'fill="none" stroke="#555" stroke-width="2.5"/>')
    svg.text(ml + 34, ly, f"final policy, plain rate over other episodes ({per_task(runs, 'final_episodes')}; "
             "mean over seeds)", 13)
    svg.write(path)
    return True


def main_demos(rows):
    """The demonstration count most variants of these rows ran with (ties: the larger count): a
    demonstration ablation adds counts that only a few variants ran."""
    counts = {}
    for r in rows:
        counts.setdefault(int(r["demos"]), set()).add(r["variant"])
    return max(counts, key=lambda d: (len(counts[d]), d))


def run_groups(runs, variants, demos=None):
    """{(task, variant): [run rows]} for each task's main demonstration count (or the given one)."""
    out = {}
    for task in order({r["task"] for r in runs}, TASK_ORDER):
        rows = [r for r in runs if r["task"] == task and r["variant"] in variants]
        if not rows:
            continue
        d = demos if demos is not None else main_demos(rows)
        for r in rows:
            if int(r["demos"]) == d:
                out.setdefault((task, r["variant"]), []).append(r)
    return out


def plot_bars(runs, variants, path, title, subtitle):
    groups = run_groups(runs, variants)
    present = order({v for _, v in groups}, VARIANT_ORDER)
    tasks = order({t for t, _ in groups}, TASK_ORDER)
    if len(present) < 2 or not tasks:
        return False
    bw, gap_v, gap_t = 26, 14, 60
    group_w = len(present) * (2 * bw + gap_v) - gap_v
    ml, mt, ph = 80, 115, 300
    width = max(ml + len(tasks) * (group_w + gap_t) + 20, 760)
    svg = Svg(width, mt + ph + 70 + 22 * (math.ceil(len(present) / 2) + 1))
    svg.text(20, 30, title, 18, weight="bold")
    for i, line in enumerate(subtitle.split("\n")):
        svg.text(20, 52 + 18 * i, line, 13, color="#555")
    plot_w = len(tasks) * (group_w + gap_t)
    grid(svg, ml, mt, plot_w, ph)
    y_axis(svg, ml, mt, ph, "success rate")
    py = lambda s: mt + ph * (1 - s)
    for ti, task in enumerate(tasks):
        gx = ml + gap_t / 2 + ti * (group_w + gap_t)
        tier = ""
        for (t, v), rs in groups.items():
            if t == task:
                tier = rs[0]["tier"]
        svg.text(gx + group_w / 2, mt + ph + 24, task, 15, "middle", weight="bold")
        seeds = max(len(rs) for (t, _), rs in groups.items() if t == task)
        svg.text(gx + group_w / 2, mt + ph + 42, f"{tier}, {seeds} seeds", 12, "middle", color="#555")
        for vi, v in enumerate(present):
            rs = groups.get((task, v))
            if not rs:
                continue
            color = COLORS.get(v, "#888")
            for mi, key in enumerate(("topk_success", "final_success")):
                vals = [float(r[key]) for r in rs if r[key] != ""]
                if not vals:
                    continue
                x = gx + vi * (2 * bw + gap_v) + mi * bw
                m, s = mean(vals), std(vals)
                if mi == 0:
                    svg.rect(x, py(m), bw - 2, py(0) - py(m), color)
                else:
                    svg.rect(x, py(m), bw - 2, py(0) - py(m), color, stroke=color, opacity=0.35, sw=1.5)
                cx = x + (bw - 2) / 2
                svg.line(cx, py(min(1, m + s)), cx, py(max(0, m - s)), "#222", 1.5)
                svg.line(cx - 5, py(min(1, m + s)), cx + 5, py(min(1, m + s)), "#222", 1.5)
                svg.line(cx - 5, py(max(0, m - s)), cx + 5, py(max(0, m - s)), "#222", 1.5)
                for j, val in enumerate(vals):
                    svg.circle(cx + (j - (len(vals) - 1) / 2) * 5, py(val), 2.6, "#222", "#fff", 0.8)
                top = min(1, m + s)
                if top < 0.94:
                    svg.text(cx, py(top) - 6, f"{round(100 * m)}", 11, "middle", color="#111")
                else:
                    svg.text(cx, py(m) + 14, f"{round(100 * m)}", 11, "middle", color="#fff" if mi == 0 else "#111")
    ly = mt + ph + 72
    legend(svg, ml, ly, [("bar", COLORS.get(v, "#888"), LABELS.get(v, v)) for v in present], cols=2, colw=300)
    ly += 22 * math.ceil(len(present) / 2)
    legend(svg, ml, ly, [("bar", "#777", "solid: top-k periodic (protocol)"),
                         ("bar-light", "#777", "light: final policy, plain rate")], cols=2, colw=300)
    svg.write(path)
    return True


def plot_demos(runs, path):
    tasks = order({r["task"] for r in runs}, TASK_ORDER)
    panels = [t for t in tasks if len({r["demos"] for r in runs if r["task"] == t}) > 1]
    if not panels:
        return False
    pw, ph, ml, mt = 380, 260, 80, 95
    variants_all = order({r["variant"] for r in runs}, VARIANT_ORDER)
    svg = Svg(max(ml + len(panels) * (pw + 40) + 20, ml + 3 * 250 + 20),  # room for a 3-column legend
              mt + ph + 70 + 22 * math.ceil(len(variants_all) / 3))
    svg.text(20, 30, "Final success rate vs number of demonstrations", 18, weight="bold")
    svg.text(20, 52, "mean over seeds, whiskers = std; plain rate of the final policy", 13, color="#555")
    for pi, task in enumerate(panels):
        x0 = ml + pi * (pw + 40)
        rows = [r for r in runs if r["task"] == task]
        ds = sorted({int(r["demos"]) for r in rows})
        grid(svg, x0, mt, pw, ph)
        y_axis(svg, x0, mt, ph, "success rate" if pi == 0 else "")
        px = lambda d: x0 + pw * (ds.index(d) + 0.5) / len(ds)
        py = lambda s: mt + ph * (1 - s)
        for d in ds:
            svg.text(px(d), mt + ph + 20, d, 13, "middle", color="#444")
        svg.text(x0 + pw / 2, mt + ph + 42, "number of demonstrations", 14, "middle", color="#333")
        svg.text(x0 + pw / 2, mt - 8, task, 15, "middle", weight="bold")
        for v in order({r["variant"] for r in rows}, VARIANT_ORDER):
            pts = []
            for d in ds:
                vals = [float(r["final_success"]) for r in rows if r["variant"] == v and int(r["demos"]) == d]
                if vals:
                    pts.append((d, mean(vals), std(vals)))
            c = COLORS.get(v, "#888")
            svg.polyline([(px(d), py(m)) for d, m, _ in pts], c)
            for d, m, s in pts:
                svg.line(px(d), py(min(1, m + s)), px(d), py(max(0, m - s)), c, 1.5)
                svg.circle(px(d), py(m), 4, c)
    legend(svg, ml, mt + ph + 72, [("line", COLORS.get(v, "#888"), LABELS.get(v, v)) for v in variants_all], cols=3)
    svg.write(path)
    return True


def plot_all(results, out, name=""):
    """Reads RESULTS/experiments[_NAME]_{periods,runs}.csv; writes experiments[_NAME]_<chart>.svg."""
    os.makedirs(out, exist_ok=True)
    stem = "experiments" + (f"_{name}" if name else "")
    periods = read_csv(os.path.join(results, stem + "_periods.csv"))
    runs = read_csv(os.path.join(results, stem + "_runs.csv"))
    written = []
    sub = (f"bars: mean over seeds; whiskers: std; dots: seeds\nsolid: mean of the top-k periodic evaluations "
           f"(k = {per_task(runs, 'topk')})\nlight: plain success rate of the final policy (episodes: {per_task(runs, 'final_episodes')})")
    jobs = [
        ("experiments_curves.svg", lambda p: plot_curves(periods, runs, p)),
        ("experiments_protocol.svg", lambda p: plot_bars(runs, VARIANT_ORDER, p,
                                                          "Top-k protocol (the papers' number) vs plain final success rate", sub)),
        ("experiments_injection.svg", lambda p: plot_bars(runs, ["dp3", "fd-none", "fd-early", "fd-mid"], p,
                                                           "Ablation: where G_hat is injected", sub)),
        ("experiments_beta.svg", lambda p: plot_bars(runs, ["fd-early", "fd-dynamic", "fd-nobeta"], p,
                                                      "Ablation: consistency weight beta (early injection)", sub)),
        ("experiments_demos.svg", lambda p: plot_demos(runs, p)),
    ]
    for chart, fn in jobs:
        file = chart.replace("experiments", stem, 1)
        if fn(os.path.join(out, file)):
            written.append(file)
    return written


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", required=True, help="folder with experiments_periods.csv and experiments_runs.csv")
    ap.add_argument("--out", required=True, help="folder for the SVG files")
    ap.add_argument("--name", default="", help="read experiments_NAME_*.csv and write experiments_NAME_*.svg")
    a = ap.parse_args()
    written = plot_all(a.results, a.out, a.name)
    print("wrote", ", ".join(written) if written else "nothing (no finished runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

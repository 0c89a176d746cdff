#!/usr/bin/python3
"""Writes the bar chart of docs/performance.md (section Inference) as SVG from figures given as
name=ms pairs: plot_inference_chart.py OUT.svg "label=ms" ... (no plotting library needed)."""
import sys


def main():
    out, pairs = sys.argv[1], [a.split("=") for a in sys.argv[2:]]
    rows = [(k, float(v)) for k, v in pairs]
    vmax = max(v for _, v in rows)
    w, bar_h, gap, left = 720, 24, 10, 300
    h = 40 + len(rows) * (bar_h + gap)
    svg = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="13">',
           f'<text x="10" y="20" font-weight="bold">Full-size DP3 U-Net, one evaluation, batch 1 (ms, lower is better)</text>']
    for i, (k, v) in enumerate(rows):
        y = 35 + i * (bar_h + gap)
        bw = (w - left - 80) * v / vmax
        colour = "#4477aa" if k.startswith("forediff") else ("#999999" if "floor" in k else "#cc6677")
        svg.append(f'<text x="10" y="{y + 17}">{k}</text>')
        svg.append(f'<rect x="{left}" y="{y}" width="{bw:.1f}" height="{bar_h}" fill="{colour}"/>')
        svg.append(f'<text x="{left + bw + 5:.1f}" y="{y + 17}">{v:.0f}</text>')
    svg.append("</svg>")
    with open(out, "w") as f:
        f.write("\n".join(svg) + "\n")


if __name__ == "__main__":
    main()

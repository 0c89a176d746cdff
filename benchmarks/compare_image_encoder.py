#!/usr/bin/python3
"""Side-by-side speed of robomimic's image encoder (the hybrid image policy's VisualCore: ResNet-18 with
GroupNorm, spatial softmax with 32 keypoints, Linear(64, 64), ReLU feature activation, 76 x 76 images)
in forediff (bench_image) and PyTorch on the same weights, in the same run:

- training: forward + backward through every parameter at 64 windows x 2 frames = 128 images (the loss
  is the sum of the features), 1 and 2 threads; forediff's module path (conv2d on the panel GEMM);
- inference at batch 1 (2 frames): forediff's planned forward (infer/image_lowering.hpp) against
  PyTorch's eager forward under no_grad and its TorchScript-frozen forward, 1 and 2 threads.

The PyTorch twin is tests/reference/torch_image_encoders.py; its weights go to a safetensors file that
bench_image loads (FOREDIFF_BENCH_IMAGE_WEIGHTS). Rounds alternate forediff and PyTorch so both see the
same machine load; the summary is the median over rounds and PyTorch's time over forediff's.

  compare_image_encoder.py --bench BUILD/benchmarks/bench_image [--rounds 3] [--threads 1,2]
                           [--torch-steps 3] [--cxx-repetitions 3] [--convs] [--keep-heap]

--keep-heap runs forediff with glibc told to keep freed memory (GLIBC_TUNABLES mmap_max=0 and a large
trim_threshold, as compare_training_step.py --keep-heap): the training step's large activations are
otherwise fresh, zero-filled pages every step, which on a loaded VM cost about as much as its GEMMs.

--convs also times every ResNet-18 convolution of bench_image's conv/train cases (batch 64, forward +
input and weight gradients, the process's default thread count: run with OMP_NUM_THREADS=1 or 2 to
pin it) in PyTorch beside forediff. On a machine shared with other work, run with
OMP_WAIT_POLICY=passive (OpenMP's spinning threads otherwise lose most of a 2-thread run)."""
import json
import os
import statistics
import sys
import tempfile

import side_by_side as sbs
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "reference"))
import torch_image_encoders as tie  # noqa: E402
from golden import save_safetensors  # noqa: E402

TRAIN_IMAGES, FRAMES, SIZE = 128, 2, 76
# bench_image's conv cases: (name, in, out, kernel, stride, padding, size).
CONVS = [("conv1_3x64_k7s2_76", 3, 64, 7, 2, 3, 76), ("layer1_64x64_k3_19", 64, 64, 3, 1, 1, 19),
         ("layer2.0_64x128_k3s2_19", 64, 128, 3, 2, 1, 19), ("layer2_128x128_k3_10", 128, 128, 3, 1, 1, 10),
         ("layer2.ds_64x128_k1s2_19", 64, 128, 1, 2, 0, 19), ("layer3.0_128x256_k3s2_10", 128, 256, 3, 2, 1, 10),
         ("layer3_256x256_k3_5", 256, 256, 3, 1, 1, 5), ("layer3.ds_128x256_k1s2_10", 128, 256, 1, 2, 0, 10),
         ("layer4.0_256x512_k3s2_5", 256, 512, 3, 2, 1, 5), ("layer4_512x512_k3_3", 512, 512, 3, 1, 1, 3),
         ("layer4.ds_256x512_k1s2_5", 256, 512, 1, 2, 0, 5)]


def run_cxx(bench, weights, threads, reps, convs, keep_heap):
    filt = "encoder/(train|plan)" + ("|conv/train" if convs else "")
    env = dict(os.environ, FOREDIFF_BENCH_IMAGE_WEIGHTS=weights)
    rows = sbs.run_benchmark(bench, filt, reps, keep_heap, env)
    res = {}
    for b in rows:
        if b.get("aggregate_name") != "median" and not (reps == 1 and b.get("run_type") == "iteration"):
            continue
        name, ms = b["run_name"], b["real_time"]  # milliseconds (the benchmarks' unit)
        if name.startswith("encoder/plan/"):
            t = int(name.split("/")[2])
            if t in threads:
                res["plan_t%d" % t] = ms
        elif name.startswith("encoder/train/%d/" % TRAIN_IMAGES):
            t = int(name.split("/")[3])
            if t in threads:
                res["train_t%d" % t] = ms
        elif name.startswith("conv/train/"):
            res["conv_" + CONVS[int(name.split("/")[2])][0]] = ms
    return res


def run_torch(core, threads, steps, convs):
    res = {}
    gen = torch.Generator().manual_seed(5)
    x_train = torch.rand(TRAIN_IMAGES, 3, SIZE, SIZE, generator=gen) * 2 - 1
    x_infer = torch.rand(FRAMES, 3, SIZE, SIZE, generator=gen) * 2 - 1

    def train_step():
        core.zero_grad()
        torch.relu(core(x_train)).sum().backward()

    core.train()
    for t in threads:
        torch.set_num_threads(t)
        res["train_t%d" % t] = 1e3 * sbs.median_seconds(train_step, steps)
    core.eval()
    with torch.no_grad():
        frozen = torch.jit.freeze(torch.jit.trace(core.eval(), x_infer))

        def eager():
            return torch.relu(core(x_infer))

        def frozen_forward():
            return torch.relu(frozen(x_infer))

        for t in threads:
            torch.set_num_threads(t)
            res["eager_t%d" % t] = 1e3 * sbs.median_seconds(eager, 5 * steps, warmup=2)
            res["frozen_t%d" % t] = 1e3 * sbs.median_seconds(frozen_forward, 5 * steps, warmup=3)
    if convs:
        torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", os.cpu_count())))  # as bench_image's team
        for name, cin, cout, k, s, p, n in CONVS:
            x = torch.randn(64, cin, n, n, requires_grad=True)
            w = torch.randn(cout, cin, k, k, requires_grad=True)
            y0 = F.conv2d(x, w, None, s, p)
            g = torch.randn_like(y0)

            def step():
                y = F.conv2d(x, w, None, s, p)
                torch.autograd.grad(y, (x, w), g)

            res["conv_" + name] = 1e3 * sbs.median_seconds(step, steps)
    return res


def main():
    ap = sbs.comparison_parser(__doc__, "path of the bench_image program")
    ap.add_argument("--convs", action="store_true")
    args = ap.parse_args()
    threads = sbs.thread_counts(args.threads)

    torch.manual_seed(0)
    core = tie.VisualCore((3, SIZE, SIZE))
    with tempfile.TemporaryDirectory() as tmp:
        weights = os.path.join(tmp, "visual_core.safetensors")
        save_safetensors(weights, {k: v.detach().numpy() for k, v in core.state_dict().items()})
        cxx, pt = [], []
        for r in range(args.rounds):
            cxx.append(run_cxx(args.bench, weights, threads, args.cxx_repetitions, args.convs, args.keep_heap))
            pt.append(run_torch(core, threads, args.torch_steps, args.convs))
            print("round %d: forediff %s, pytorch %s" % (r + 1, json.dumps(cxx[-1]), json.dumps(pt[-1])), flush=True)

    def med(rows, key):
        return statistics.median(row[key] for row in rows)

    print("\nmilliseconds, median over %d rounds; speed-up = PyTorch's time / forediff's%s"
          % (args.rounds, " (forediff with --keep-heap)" if args.keep_heap else ""))
    print("%-48s %-12s %-12s %s" % ("what", "pytorch", "forediff", "speed-up"))
    for t in threads:
        tr_t, tr_f = med(pt, "train_t%d" % t), med(cxx, "train_t%d" % t)
        print("%-48s %-12.1f %-12.1f %.2fx" % ("train fwd+bwd, %d images, %d threads" % (TRAIN_IMAGES, t),
                                               tr_t, tr_f, tr_t / tr_f))
    for t in threads:
        f = med(cxx, "plan_t%d" % t)
        for kind in ("eager", "frozen"):
            p = med(pt, "%s_t%d" % (kind, t))
            print("%-48s %-12.2f %-12.2f %.2fx" % ("forward %d frames, %d threads (pytorch %s)" % (FRAMES, t, kind),
                                                   p, f, p / f))
    if args.convs:
        for name, *_ in CONVS:
            p, f = med(pt, "conv_" + name), med(cxx, "conv_" + name)
            print("%-48s %-12.1f %-12.1f %.2fx" % ("conv " + name + " fwd+bwd b64", p, f, p / f))


if __name__ == "__main__":
    main()

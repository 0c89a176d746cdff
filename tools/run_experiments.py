#!/usr/bin/python3
"""The DP3 paper's evaluation protocol (seeds 0-2, 20 episodes every 200 epochs, the mean of the 5
best; docs/experiments.md) on the built-in task suite, on MetaWorld tasks (metaworld/<task>, with
forediff built with MuJoCo and the scenes in $FOREDIFF_METAWORLD_ASSETS or --assets) and on Adroit tasks
(adroit/<task>: scenes in $FOREDIFF_ADROIT_ASSETS or --adroit-assets; demonstrations at DP3's 512 points,
scored as DP3's Adroit runner scores, forediff-eval's default for them; docs/adroit.md).

For every (task, variant, number of demonstrations, seed): generate expert demonstrations (once per
task and demo count), train with a checkpoint kept every --eval-every epochs, evaluate each kept EMA
checkpoint with --eval-episodes closed-loop episodes (fresh reset seeds for every evaluation, as DP3's
runner draws fresh resets; --fixed-eval-seeds: the same ones each time), then the final policy with
--final-episodes episodes on reset seeds of their own. MetaWorld demonstrations are recorded at DP3's
1024 points and evaluated on its 512 (forediff-eval's default for MetaWorld); success is counted as
DP3's runner counts it. Per run: the mean of the top-5 periodic success rates (top-k when
there are fewer periods) and the plain final rate; per (task, variant, demos): mean and std over seeds.

A distilled variant (manicm, sdm, sdm-ddim, fd-cd) first runs its teacher variant (dp3-h4, fd-h4) for the same task,
demonstrations and seed, then distils that run's final checkpoint. Standard library only. Resumable: every finished step leaves a JSON file under --out and is skipped
on the next invocation; a run interrupted in training resumes from its resume state.

    tools/run_experiments.py --budget quick --tasks push --variants dp3,fd-early --seeds 0,1,2 \
        --tools build/apps --out /tmp/exp
    tools/run_experiments.py --budget cpu --tasks metaworld/push-wall --variants dp3,fd-early,fd-mid \
        --tools build/apps --out /tmp/exp-mw
"""
import argparse
import concurrent.futures
import copy
import csv
import glob
import json
import math
import os
import re
import subprocess
import sys
import threading
import time

TIERS = {"reach": "easy", "push": "easy", "pick-place": "medium", "pick-place-shelf": "hard",
         "push-wall": "hard", "stack": "hard", "peg-insert": "hard",
         # MetaWorld's difficulty tiers as DP3 groups its tasks (docs/metaworld.md).
         "metaworld/push-wall": "medium", "metaworld/hammer": "medium", "metaworld/pick-out-of-hole": "hard",
         "metaworld/pick-place-wall": "very hard",
         # The paper's Adroit tasks (docs/adroit.md); DP3 gives them no tiers.
         "adroit/hammer": "adroit", "adroit/door": "adroit", "adroit/pen": "adroit"}
METAWORLD_PREFIX = "metaworld/"
ADROIT_PREFIX = "adroit/"
# DP3 records Adroit demonstrations at 512 points (its Adroit point-cloud wrapper).
ADROIT_DEMO_POINTS = 512
# DP3 records MetaWorld demonstrations at 1024 points (its MetaWorldEnv's default).
METAWORLD_DEMO_POINTS = 1024

# Policy variants: the overrides applied to the base configuration's "policy" object. The beta
# ablation is run on the released layout (early injection); "fd-early" is its fixed-beta member.
VARIANTS = {
    "dp3": {"policy": "dp3"},
    "fd-early": {"policy": "foresight", "foresight": {"injection": "early", "beta_schedule": "fixed"}},
    "fd-mid": {"policy": "foresight", "foresight": {"injection": "mid", "beta_schedule": "fixed"}},
    "fd-none": {"policy": "foresight", "foresight": {"injection": "none", "beta_schedule": "fixed"}},
    "fd-dynamic": {"policy": "foresight", "foresight": {"injection": "early", "beta_schedule": "dynamic"}},
    "fd-nobeta": {"policy": "foresight", "foresight": {"injection": "early", "beta_schedule": "none"}},
    # One-step members on FlowPolicy's horizon 4: FlowPolicy as released, with the stop-gradient, and
    # ForeDiffusion's head and dual loss on the same flow generator.
    "flowpolicy": {"policy": "flowpolicy"},
    "flowpolicy-sg": {"policy": "flowpolicy", "flow": {"stop_gradient": True}},
    "fd-flow": {"policy": "foresight", "generator": "flow", "horizon": 4, "n_action_steps": 3,
                "foresight": {"injection": "early", "beta_schedule": "fixed"}},
    # The 10-step teachers at that horizon, and their one-step students distilled ManiCM's way.
    "dp3-h4": {"policy": "dp3", "horizon": 4, "n_action_steps": 3},
    "fd-h4": {"policy": "foresight", "horizon": 4, "n_action_steps": 3,
              "foresight": {"injection": "early", "beta_schedule": "fixed"}},
    "manicm": {"policy": "manicm"},
    # SDM Policy score-distilled from dp3-h4: the one-call generator, and the shipped config's 10-step
    # DDIM rollouts on it.
    "sdm": {"policy": "sdm", "score_distillation": {"sampler": "one_step"}},
    "sdm-ddim": {"policy": "sdm", "score_distillation": {"sampler": "ddim"}},
    "fd-cd": {"policy": "foresight", "generator": "consistency", "horizon": 4, "n_action_steps": 3,
              "foresight": {"injection": "early", "beta_schedule": "fixed"}},
    # The paper's image baseline: diffusion_policy's hybrid image policy (robomimic's encoder, 84 x 84 images
    # cropped to 76) sampled as its DDIM workspace samples (8 steps), the same with the average-pooling
    # encoder, and the hybrid workspace's own 100 DDPM steps.
    "image-dp": {"policy": "image", "noise_scheduler": {"type": "ddim"}},
    "image-dp-avgpool": {"policy": "image", "noise_scheduler": {"type": "ddim"},
                         "image": {"encoder": "multi_image"}},
    "image-dp-ddpm": {"policy": "image"},
}
# Distilled variants: their teacher variant, and what the distillation changes in "training" (ManiCM's
# recipe: the raw student evaluated, gradient clipping at 1).
TEACHERS = {"manicm": "dp3-h4", "sdm": "dp3-h4", "sdm-ddim": "dp3-h4", "fd-cd": "fd-h4"}
DISTILL_TRAINING = {"ema": {"enabled": False}, "grad_clip_norm": 1.0}
VARIANT_LABELS = {
    "dp3": "DP3", "fd-early": "ForeDiff early", "fd-mid": "ForeDiff mid", "fd-none": "ForeDiff inj. none",
    "fd-dynamic": "ForeDiff beta dynamic", "fd-nobeta": "ForeDiff beta none (no L_cons)",
    "flowpolicy": "FlowPolicy (1 step)", "flowpolicy-sg": "FlowPolicy stop-grad (1 step)",
    "fd-flow": "ForeDiff on flow (1 step)",
    "dp3-h4": "DP3 horizon 4", "fd-h4": "ForeDiff early horizon 4",
    "manicm": "ManiCM (1 step, from DP3 h4)", "sdm": "SDM (1 step, from DP3 h4)",
    "sdm-ddim": "SDM as shipped (10 DDIM steps, from DP3 h4)", "fd-cd": "ForeDiff distilled (1 step, from ForeDiff h4)",
    "image-dp": "Image DP (8 DDIM steps)", "image-dp-avgpool": "Image DP avg-pool (8 DDIM steps)",
    "image-dp-ddpm": "Image DP (100 DDPM steps)",
}

# --budget presets; any flag given on the command line wins over its preset value.
BUDGETS = {
    # A few minutes per run on one core: small U-Net, 128 points, a few hundred optimiser steps.
    "quick": {"config": "quick.json", "epochs": 40, "eval_every": 5, "eval_episodes": 20,
              "final_episodes": 100, "demos": "10", "topk": 5},
    # The paper's protocol: DP3's network and schedule, 3000 epochs, evaluation every 200 epochs.
    "full": {"config": "full.json", "epochs": 3000, "eval_every": 200, "eval_episodes": 20,
             "final_episodes": 100, "demos": "10", "topk": 5},
    # MetaWorld on a 2-core machine (docs/experiments.md measures it): a small U-Net, DP3's 1024-point
    # demonstrations reduced to 256 points for training (evaluation on DP3's 512), batch 32, 27 epochs
    # (about 1500 optimiser steps with 10 demonstrations), 6 periodic evaluations of 20 episodes, 50
    # final episodes.
    "cpu": {"config": "cpu.json", "epochs": 27, "eval_every": 4, "eval_episodes": 20,
            "final_episodes": 50, "demos": "10", "topk": 5},
    # The image variants beside DP3 on a 2-core machine: the cpu budget's U-Net, epochs and evaluations; the
    # images at robomimic's 84 x 84 (cropped to 76), batch 16 (a ResNet-18 per frame is most of a step's
    # cost).
    "image-cpu": {"config": "image_cpu.json", "epochs": 27, "eval_every": 4, "eval_episodes": 20,
                  "final_episodes": 50, "demos": "10", "topk": 5},
}

# Reset seeds: demonstrations use 0, 1, ...; periodic evaluation and the final evaluation use their
# own ranges so that the final rate is measured on episodes the checkpoint choice never saw.
PERIODIC_EVAL_SEED = 100000
FINAL_EVAL_SEED = 200000

_print_lock = threading.Lock()


def log(msg):
    with _print_lock:
        print(time.strftime("%H:%M:%S"), msg, flush=True)


def read_json(path):
    with open(path) as f:
        return json.load(f)


def write_json(path, obj):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.write("\n")
    os.replace(tmp, path)


def write_csv(path, header, rows):
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for r in rows:
            w.writerow([r.get(h, "") for h in header])
    os.replace(tmp, path)


def deep_merge(base, over):
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def mean(xs):
    return sum(xs) / len(xs) if xs else float("nan")


def std(xs):
    """Population standard deviation (numpy's default, ddof=0), as the papers' tables use."""
    if not xs:
        return float("nan")
    m = mean(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / len(xs))


def topk_mean(rates, k):
    best = sorted(rates, reverse=True)[:k]
    return mean(best)


class Runner:
    def __init__(self, a):
        self.a = a
        self.base = read_json(a.config)
        self.env = dict(os.environ, OMP_NUM_THREADS=str(a.threads))
        self.demo_locks = {}
        self.demo_lock_guard = threading.Lock()
        self.run_locks = {}  # one run at a time per run folder (a teacher may be asked for twice)
        self.run_lock_guard = threading.Lock()
        self.stopped = False  # set when a tool was interrupted (Ctrl-C): start nothing new

    def check_stop(self):
        if self.stopped:
            raise RuntimeError("interrupted")

    def finished(self, argv, code):
        # 130 / -SIGINT: the tool was interrupted (forediff-train has saved its resume state).
        if code in (130, -2):
            self.stopped = True

    def tool(self, name):
        return os.path.join(self.a.tools, name)

    def cmd(self, argv, log_path=None, timeout=None, cpu_seconds=None):
        """Runs argv (niced). With log_path, its output goes there; with cpu_seconds (a list), the
        process's user + system CPU seconds are appended to it, also when it fails."""
        full = (["nice", "-n", str(self.a.nice)] if self.a.nice else []) + argv
        if log_path:
            with open(log_path, "a") as lf:
                lf.write("$ " + " ".join(full) + "\n")
                lf.flush()
                p = subprocess.Popen(full, stdout=lf, stderr=subprocess.STDOUT, env=self.env)
                # wait4 reports the child's own resource use (robust to other load, or to pauses).
                _, status, usage = os.wait4(p.pid, 0)
                p.returncode = os.waitstatus_to_exitcode(status)
            if cpu_seconds is not None:
                cpu_seconds.append(usage.ru_utime + usage.ru_stime)
            self.finished(argv, p.returncode)
            if p.returncode != 0:
                raise RuntimeError(f"{argv[0]} failed (exit {p.returncode}); see {log_path}")
            return ""
        p = subprocess.run(full, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=self.env,
                           universal_newlines=True, timeout=timeout)
        self.finished(argv, p.returncode)
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(argv)} failed (exit {p.returncode}): {p.stderr.strip()}")
        return p.stdout

    # ---- demonstrations ----
    def demos_path(self, task, n):
        return os.path.join(self.a.out, "data", f"{task_folder(task)}_n{n}_p{self.demo_points(task)}.zarr")

    def demo_points(self, task):
        """Points per recorded cloud: DP3's 1024 on MetaWorld; on the built-in suite the training size
        (the configuration's data.num_points, else 512)."""
        if task.startswith(METAWORLD_PREFIX):
            return METAWORLD_DEMO_POINTS
        if task.startswith(ADROIT_PREFIX):
            return ADROIT_DEMO_POINTS
        return int(self.base.get("data", {}).get("num_points") or 512)

    def ensure_demos(self, task, n):
        key = (task, n)
        with self.demo_lock_guard:
            lock = self.demo_locks.setdefault(key, threading.Lock())
        with lock:
            path = self.demos_path(task, n)
            done = path + ".json"
            if os.path.exists(done) and os.path.isdir(path):
                return path
            os.makedirs(os.path.dirname(path), exist_ok=True)
            log(f"demos  {task} x{n}")
            out = self.cmd([self.tool("forediff-demos"), "--task", task, "--episodes", str(n), "--points",
                            str(self.demo_points(task)), "--out", path, "--seed", "0"] + self.assets_args(task))
            write_json(done, json.loads(out.strip().splitlines()[-1]))
            return path

    def assets_args(self, task):
        if task.startswith(ADROIT_PREFIX):
            return (["--assets", self.a.adroit_assets] if self.a.adroit_assets else []) + \
                   (["--experts", self.a.adroit_experts] if self.a.adroit_experts else [])
        return ["--assets", self.a.assets] if self.a.assets and task.startswith(METAWORLD_PREFIX) else []

    # ---- one run ----
    def run_dir(self, task, variant, n, seed):
        return os.path.join(self.a.out, "runs", task_folder(task), f"demos{n}", variant, f"seed{seed}")

    def train_config(self, variant, seed, teacher=None):
        cfg = deep_merge(self.base, {"policy": VARIANTS[variant]})
        if teacher:
            cfg = deep_merge(cfg, {"training": dict(DISTILL_TRAINING, distill={"teacher": teacher})})
        t = cfg.setdefault("training", {})
        t.update({"seed": seed, "num_epochs": self.a.epochs, "checkpoint_every_epochs": self.a.eval_every,
                  "keep_epoch_checkpoints": True, "val_every_epochs": self.a.eval_every})
        if self.a.max_steps:
            t["max_steps"] = self.a.max_steps
        if cfg["policy"].get("foresight", {}).get("beta_schedule") == "dynamic":
            # The paper ramps beta over the first third of training (1000 of 3000 epochs).
            cfg["policy"]["foresight"].setdefault("ramp_epochs", max(1, round(self.a.epochs / 3)))
        return cfg

    def train(self, task, variant, n, seed, data, teacher=None):
        d = self.run_dir(task, variant, n, seed)
        done = os.path.join(d, "train_done.json")
        if os.path.exists(done):
            return read_json(done)
        self.check_stop()
        os.makedirs(d, exist_ok=True)
        cfg_path = os.path.join(d, "train.json")
        write_json(cfg_path, self.train_config(variant, seed, teacher))
        argv = [self.tool("forediff-train"), "--config", cfg_path, "--data", data, "--out", d,
                "--threads", str(self.a.threads)]
        resumed = os.path.exists(os.path.join(d, "resume.safetensors"))
        if resumed:
            argv.append("--resume")
        log(f"train  {task} demos={n} {variant} seed={seed}{' (resume)' if resumed else ''}")
        t0 = time.time()
        # CPU and wall seconds of the interrupted invocations of this run, carried over to the one that
        # finishes.
        partial = os.path.join(d, "train_cpu_seconds.partial.json")
        before = read_json(partial) if os.path.exists(partial) else {}
        cpu = [before["cpu_seconds"]] if "cpu_seconds" in before else []
        wall_before = before.get("wall_seconds", 0.0)
        try:
            self.cmd(argv, log_path=os.path.join(d, "train.out"), cpu_seconds=cpu)
        except BaseException:
            write_json(partial, {"cpu_seconds": sum(cpu), "wall_seconds": wall_before + time.time() - t0})
            raise
        seconds = wall_before + time.time() - t0
        with open(os.path.join(d, "train.out")) as f:
            m = re.findall(r"finished: (\d+) steps, (\d+) epochs", f.read())
        steps, epochs = (int(m[-1][0]), int(m[-1][1])) if m else (-1, -1)
        info = {"train_seconds": round(seconds, 1), "train_cpu_seconds": round(sum(cpu), 1), "steps": steps,
                "epochs": epochs, "resumed": resumed}
        write_json(done, info)
        if os.path.exists(partial):
            os.remove(partial)
        log(f"trained {task} demos={n} {variant} seed={seed}: {steps} steps in {seconds:.0f} s")
        return info

    def evaluate(self, ckpt, task, episodes, seed, out_json, variant):
        if os.path.exists(out_json):
            return read_json(out_json)
        self.check_stop()
        out = self.cmd([self.tool("forediff-eval"), "--checkpoint", ckpt, "--task", task, "--episodes",
                        str(episodes), "--seed", str(seed), "--threads", str(self.a.threads)] +
                       self.assets_args(task))
        res = json.loads(out.strip().splitlines()[-1])
        write_json(out_json, res)
        return res

    def run_one(self, task, variant, n, seed):
        d = self.run_dir(task, variant, n, seed)
        with self.run_lock_guard:
            lock = self.run_locks.setdefault(d, threading.Lock())
        with lock:
            return self.run_one_locked(task, variant, n, seed)

    def run_one_locked(self, task, variant, n, seed):
        self.check_stop()
        data = self.ensure_demos(task, n)
        teacher = None
        if variant in TEACHERS:
            self.run_one(task, TEACHERS[variant], n, seed)
            teacher = os.path.join(self.run_dir(task, TEACHERS[variant], n, seed), "checkpoint.safetensors")
        info = self.train(task, variant, n, seed, data, teacher)
        d = self.run_dir(task, variant, n, seed)
        ev = os.path.join(d, "evals")
        os.makedirs(ev, exist_ok=True)
        ckpts = []
        for p in glob.glob(os.path.join(d, "checkpoint_epoch_*.safetensors")):
            m = re.search(r"checkpoint_epoch_(\d+)\.safetensors$", p)
            if m and scheduled_epoch(int(m.group(1)), info, self.a):
                ckpts.append((int(m.group(1)), p))
        t0 = time.time()
        periods = []
        for epoch, p in sorted(ckpts):
            r = self.evaluate(p, task, self.a.eval_episodes, periodic_eval_seed(epoch, self.a),
                              os.path.join(ev, f"epoch_{epoch}.json"), variant)
            periods.append((epoch, r))
        final = self.evaluate(os.path.join(d, "checkpoint.safetensors"), task, self.a.final_episodes,
                              FINAL_EVAL_SEED, os.path.join(ev, "final.json"), variant)
        if time.time() - t0 > 1:
            log(f"evaluated {task} demos={n} {variant} seed={seed}: final {final['success_rate']:.2f} "
                f"({time.time() - t0:.0f} s)")
        return info, periods, final


def task_folder(task):
    """A task's folder name under OUT: "metaworld/hammer" -> "metaworld.hammer" (task names hold no dots)."""
    return task.replace("/", ".")


def folder_task(folder):
    return folder.replace(".", "/")


def scheduled_epoch(epoch, info, a):
    """Whether `epoch` is one of the protocol's periodic evaluations: every --eval-every epochs and the run's
    last. An epoch checkpoint off that schedule (forediff-train before it stopped writing one when
    interrupted) is not a period: counting it would give the top-k more draws."""
    return epoch % a.eval_every == 0 or epoch == info.get("epochs")


def periodic_eval_seed(epoch, a):
    """The first reset seed of the evaluation after `epoch`: fresh episodes for every evaluation, as
    DP3's runner draws fresh resets, unless --fixed-eval-seeds asks for the same ones every time."""
    return PERIODIC_EVAL_SEED if a.fixed_eval_seeds else PERIODIC_EVAL_SEED + epoch * a.eval_episodes


def finished_runs(out):
    """Every run under OUT/runs, whichever invocation started it: (task, variant, demos, seed)."""
    found = []
    for d in glob.glob(os.path.join(out, "runs", "*", "demos*", "*", "seed*")):
        rest, seed = os.path.split(d)
        rest, variant = os.path.split(rest)
        rest, demos = os.path.split(rest)
        task = folder_task(os.path.basename(rest))
        if variant in VARIANTS and re.fullmatch(r"demos\d+", demos) and re.fullmatch(r"seed\d+", seed):
            found.append((task, variant, int(demos[5:]), int(seed[4:])))
    order = list(VARIANTS)
    found.sort(key=lambda c: (list(TIERS).index(c[0]) if c[0] in TIERS else 99, c[0], c[2], order.index(c[1]), c[3]))
    return found


def collect(a, runner, combos):
    """Reads the files of every finished run under --out (this invocation's and earlier ones') into CSV
    rows: periods, runs, summary."""
    period_rows, run_rows = [], []
    for task, variant, n, seed in finished_runs(a.out):
        d = runner.run_dir(task, variant, n, seed)
        done = os.path.join(d, "train_done.json")
        final_p = os.path.join(d, "evals", "final.json")
        if not (os.path.exists(done) and os.path.exists(final_p)):
            continue
        info, final = read_json(done), read_json(final_p)
        rates = []
        for p in glob.glob(os.path.join(d, "evals", "epoch_*.json")):
            epoch = int(re.search(r"epoch_(\d+)\.json$", p).group(1))
            if scheduled_epoch(epoch, info, a):
                rates.append((epoch, read_json(p)))
        rates.sort(key=lambda x: x[0])
        for epoch, r in rates:
            period_rows.append({"task": task, "tier": TIERS.get(task, ""), "variant": variant, "demos": n,
                                "seed": seed, "epoch": epoch, "success_rate": r["success_rate"],
                                "mean_episode_length": round(r["mean_episode_length"], 2),
                                "episodes": r["episodes"], "ms_per_predict_median":
                                round(r.get("ms_per_predict_median", float("nan")), 2)})
        srs = [r["success_rate"] for _, r in rates]
        k = min(a.topk, len(srs))
        run_rows.append({"task": task, "tier": TIERS.get(task, ""), "variant": variant, "demos": n, "seed": seed,
                         "periods": len(srs), "topk": k, "topk_success": round(topk_mean(srs, k), 4) if k else "",
                         "best_epoch": max(rates, key=lambda x: (x[1]["success_rate"], -x[0]))[0] if rates else "",
                         "final_success": final["success_rate"], "final_episodes": final["episodes"],
                         "final_mean_episode_length": round(final["mean_episode_length"], 2),
                         "ms_per_predict_median": round(final.get("ms_per_predict_median", float("nan")), 2),
                         "steps": info["steps"], "epochs": info["epochs"], "train_seconds": info["train_seconds"],
                         "train_cpu_seconds": info.get("train_cpu_seconds", "")})
    summary = []
    groups = {}
    for r in run_rows:
        groups.setdefault((r["task"], r["variant"], r["demos"]), []).append(r)
    for (task, variant, n), rs in groups.items():
        top = [r["topk_success"] for r in rs if r["topk_success"] != ""]
        fin = [r["final_success"] for r in rs]
        summary.append({"task": task, "tier": TIERS.get(task, ""), "variant": variant, "demos": n, "seeds": len(rs),
                        "topk": min(r["topk"] for r in rs), "topk_mean": round(mean(top), 4),
                        "topk_std": round(std(top), 4), "final_mean": round(mean(fin), 4),
                        "final_std": round(std(fin), 4), "final_episodes": rs[0]["final_episodes"],
                        "train_seconds_mean": round(mean([r["train_seconds"] for r in rs]), 1),
                        "train_cpu_seconds_mean": round(mean([r["train_cpu_seconds"] for r in rs]), 1)
                        if all(r["train_cpu_seconds"] != "" for r in rs) else "",
                        "steps": rs[0]["steps"]})
    return period_rows, run_rows, summary


def print_table(summary):
    if not summary:
        print("no finished runs yet")
        return
    hdr = f"{'task':18} {'variant':12} {'demos':>5} {'seeds':>5} {'top-k (mean +- std)':>22} " \
          f"{'final (mean +- std)':>22} {'train s':>8}"
    print(hdr)
    print("-" * len(hdr))
    for s in summary:
        print(f"{s['task']:18} {s['variant']:12} {s['demos']:>5} {s['seeds']:>5} "
              f"{100 * s['topk_mean']:>13.1f} +- {100 * s['topk_std']:4.1f}% "
              f"{100 * s['final_mean']:>13.1f} +- {100 * s['final_std']:4.1f}% {s['train_seconds_mean']:>8.0f}")


PERIOD_HEADER = ["task", "tier", "variant", "demos", "seed", "epoch", "success_rate", "mean_episode_length",
                 "episodes", "ms_per_predict_median"]
RUN_HEADER = ["task", "tier", "variant", "demos", "seed", "periods", "topk", "topk_success", "best_epoch",
              "final_success", "final_episodes", "final_mean_episode_length", "ms_per_predict_median", "steps",
              "epochs", "train_seconds", "train_cpu_seconds"]
SUMMARY_HEADER = ["task", "tier", "variant", "demos", "seeds", "topk", "topk_mean", "topk_std", "final_mean",
                  "final_std", "final_episodes", "train_seconds_mean", "train_cpu_seconds_mean", "steps"]


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget", choices=sorted(BUDGETS), default="quick", help="preset for the flags below")
    ap.add_argument("--tasks", default="push", help="comma-separated task names (docs/tasks.md)")
    ap.add_argument("--variants", default="dp3,fd-early,fd-mid",
                    help="comma-separated, from: " + ", ".join(VARIANTS))
    ap.add_argument("--demos", help="comma-separated numbers of demonstrations (default 10)")
    ap.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds")
    ap.add_argument("--epochs", type=int)
    ap.add_argument("--max-steps", type=int, help="cap on optimiser steps per run (training.max_steps)")
    ap.add_argument("--eval-every", type=int, help="epochs between kept checkpoints / evaluations")
    ap.add_argument("--eval-episodes", type=int, help="episodes per periodic evaluation (protocol: 20)")
    ap.add_argument("--final-episodes", type=int, help="episodes for the plain rate of the final policy")
    ap.add_argument("--topk", type=int, help="the protocol's k (5)")
    ap.add_argument("--fixed-eval-seeds", action="store_true",
                    help="every periodic evaluation on the same reset seeds (default: fresh ones each time, as DP3)")
    ap.add_argument("--assets", default=os.environ.get("FOREDIFF_METAWORLD_ASSETS", ""),
                    help="MetaWorld's metaworld/envs/assets_v2 folder, for metaworld/<task> tasks")
    ap.add_argument("--adroit-assets", default=os.environ.get("FOREDIFF_ADROIT_ASSETS", ""),
                    help="the Adroit scene folder (mj_envs/, dependencies/Adroit/), for adroit/<task> tasks")
    ap.add_argument("--adroit-experts", default=os.environ.get("FOREDIFF_ADROIT_EXPERTS", ""),
                    help="the DAPG experts' folder (default: experts beside the Adroit scene folder)")
    ap.add_argument("--config", help="base training configuration (default apps/configs/experiments/<budget>.json)")
    ap.add_argument("--tools", default=os.environ.get("FOREDIFF_TOOLS", "build/apps"),
                    help="folder with forediff-demos, forediff-train, forediff-eval")
    ap.add_argument("--out", default="experiments_out", help="work folder: data, runs, per-step JSON")
    ap.add_argument("--results", help="folder for the CSVs (default OUT/results)")
    ap.add_argument("--name", default="", help="the CSVs are experiments[_NAME]_{periods,runs,summary}.csv")
    ap.add_argument("--plots", help="also write the SVG charts into this folder (tools/plot_results.py)")
    ap.add_argument("--jobs", type=int, default=2, help="runs in parallel")
    ap.add_argument("--threads", type=int, default=1, help="threads per run (OMP_NUM_THREADS, --threads)")
    ap.add_argument("--nice", type=int, default=10, help="nice level of the child processes (0: none)")
    ap.add_argument("--dry-run", action="store_true", help="print the runs and exit")
    ap.add_argument("--collect-only", action="store_true",
                    help="write the CSVs (and charts) of the runs finished under --out so far and exit, starting "
                         "nothing (safe while another invocation is running)")
    a = ap.parse_args()

    b = BUDGETS[a.budget]
    for k in ("epochs", "eval_every", "eval_episodes", "final_episodes", "demos", "topk", "max_steps"):
        if getattr(a, k) is None:
            setattr(a, k, b.get(k))
    if a.config is None:
        a.config = os.path.join(here, "..", "apps", "configs", "experiments", b["config"])
    a.results = a.results or os.path.join(a.out, "results")
    tasks = [t for t in a.tasks.split(",") if t]
    variants = [v for v in a.variants.split(",") if v]
    for v in variants:
        if v not in VARIANTS:
            ap.error(f"--variants: unknown variant '{v}' (known: {', '.join(VARIANTS)})")
    demos = [int(x) for x in str(a.demos).split(",") if x]
    seeds = [int(x) for x in a.seeds.split(",") if x]
    for t in ("forediff-demos", "forediff-train", "forediff-eval"):
        if not os.access(os.path.join(a.tools, t), os.X_OK):
            ap.error(f"--tools: no executable {t} in '{a.tools}'")
    os.makedirs(a.out, exist_ok=True)

    # Seeds outermost, so that an interrupted study has complete seeds for every variant first.
    combos = [(t, v, n, s) for s in seeds for n in demos for t in tasks for v in variants]
    print(f"{len(combos)} runs: tasks {tasks}, variants {variants}, demos {demos}, seeds {seeds}; "
          f"{a.epochs} epochs, evaluation every {a.eval_every} with {a.eval_episodes} episodes, final "
          f"{a.final_episodes} episodes; config {os.path.relpath(a.config)}; {a.jobs} jobs x {a.threads} threads",
          flush=True)
    if a.dry_run:
        for c in combos:
            print("  ", *c)
        return 0

    runner = Runner(a)
    failures = []
    t0 = time.time()
    if a.collect_only:
        combos = []
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(1, a.jobs))
    futs = {pool.submit(runner.run_one, *c): c for c in combos}
    try:
        for f in concurrent.futures.as_completed(futs):
            try:
                f.result()
            except Exception as e:  # one failing run must not stop the others
                if runner.stopped:
                    continue
                failures.append((futs[f], str(e)))
                log(f"FAILED {futs[f]}: {e}")
    except KeyboardInterrupt:
        # The tools got the SIGINT too: forediff-train saves its resume state. Start nothing new.
        for f in futs:
            f.cancel()
        try:
            pool.shutdown(wait=True)
        except KeyboardInterrupt:
            pass
        print("\ninterrupted; run the same command again to resume", file=sys.stderr)
        return 130
    pool.shutdown(wait=True)
    if runner.stopped:
        print("\ninterrupted; run the same command again to resume", file=sys.stderr)
    periods, runs, summary = collect(a, runner, combos)
    stem = os.path.join(a.results, "experiments" + (f"_{a.name}" if a.name else ""))
    write_csv(stem + "_periods.csv", PERIOD_HEADER, periods)
    write_csv(stem + "_runs.csv", RUN_HEADER, runs)
    write_csv(stem + "_summary.csv", SUMMARY_HEADER, summary)
    print(f"\n{len(runs)} finished runs under {a.out} ({len(combos)} selected) ({time.time() - t0:.0f} s this invocation); "
          f"CSVs in {a.results}\n")
    print_table(summary)
    if a.plots:
        sys.path.insert(0, here)
        import plot_results
        plot_results.plot_all(a.results, a.plots, a.name)
        print(f"charts in {a.plots}")
    for c, e in failures:
        print("failed:", *c, "--", e, file=sys.stderr)
    return 130 if runner.stopped else 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env bash
# The main job: expert demonstrations of a built-in task, then a small ForeDiffusion and a small DP3
# trained on them (side by side, one thread each), both evaluated in closed loop; prints their success
# rates and inference latency. Installs what is missing and builds the tools (Release) first.
#
# Usage: scripts/run_main_job.sh [out-dir]     (default: out/main)
# Environment: FOREDIFF_MAIN_TASK (default push), FOREDIFF_MAIN_EPISODES (demonstrations, default 30),
#              FOREDIFF_MAIN_EVAL_EPISODES (default 50), FOREDIFF_BUILD_DIR (default build-main).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
out="${1:-$root/out/main}"
build="${FOREDIFF_BUILD_DIR:-$root/build-main}"
task="${FOREDIFF_MAIN_TASK:-push}"
demos="${FOREDIFF_MAIN_EPISODES:-30}"
eval_episodes="${FOREDIFF_MAIN_EVAL_EPISODES:-50}"

"$root/scripts/install_deps.sh"
# Built for this machine (-march=native): the job runs where it is built.
cmake -S "$root" -B "$build" -DCMAKE_BUILD_TYPE=Release -DFOREDIFF_NATIVE=ON -DFOREDIFF_BUILD_TESTS=OFF \
  -DFOREDIFF_BUILD_BENCHMARKS=OFF >/dev/null
cmake --build "$build" -j"$(nproc)" --target forediff-demos forediff-train forediff-eval forediff-infer
tools="$build/apps"
mkdir -p "$out"

echo "== demonstrations: $demos expert episodes of '$task'"
"$tools/forediff-demos" --task "$task" --episodes "$demos" --points 128 --seed 0 --out "$out/$task.zarr"

echo "== training ForeDiffusion and DP3 (side by side, one thread each)"
pids=()
for policy in foresight dp3; do
  rm -rf "$out/$policy"
  OMP_NUM_THREADS=1 "$tools/forediff-train" --config "$root/apps/configs/main_$policy.json" \
    --data "$out/$task.zarr" --out "$out/$policy" >"$out/$policy.train.txt" 2>&1 &
  pids+=($!)
done
for pid in "${pids[@]}"; do wait "$pid"; done
for policy in foresight dp3; do tail -n 1 "$out/$policy.train.txt"; done

echo "== closed-loop evaluation: $eval_episodes episodes each (seeds from 1000, unseen in training)"
for policy in foresight dp3; do
  "$tools/forediff-eval" --checkpoint "$out/$policy/checkpoint.safetensors" --task "$task" \
    --episodes "$eval_episodes" --seed 1000 --threads "$(nproc)" | tee "$out/$policy.eval.json"
  # One episode alone: the latency of a single observation (batch 1).
  "$tools/forediff-eval" --checkpoint "$out/$policy/checkpoint.safetensors" --task "$task" \
    --episodes 1 --seed 1000 --threads "$(nproc)" >"$out/$policy.latency.json"
done

/usr/bin/python3 - "$out" "$task" <<'PY'
import json, sys
out, task = sys.argv[1], sys.argv[2]
print(f"\n== results on '{task}'")
print(f"{'policy':<14}{'success rate':>14}{'mean length':>13}{'ms/action, batch 1':>20}{'ms/action, batched':>20}")
for policy, name in (("foresight", "ForeDiffusion"), ("dp3", "DP3")):
    r = json.load(open(f"{out}/{policy}.eval.json"))
    one = json.load(open(f"{out}/{policy}.latency.json"))
    print(f"{name:<14}{r['success_rate']:>14.2f}{r['mean_episode_length']:>13.1f}"
          f"{one['ms_per_predict_median']:>20.1f}{r['ms_per_predict_median']:>20.1f}")
print("(ms/action: one predict_action = encoder + 10 DDIM steps; batched = all running episodes at once)")
PY

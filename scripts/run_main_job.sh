#!/usr/bin/env bash
# The main job: installs what is missing, builds the examples (Release) and runs the default demo.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
build="${1:-$root/build}"
"$root/scripts/install_deps.sh"
cmake -S "$root" -B "$build" -DCMAKE_BUILD_TYPE=Release -DFOREDIFF_BUILD_TESTS=OFF -DFOREDIFF_BUILD_BENCHMARKS=OFF
cmake --build "$build" -j"$(nproc)" --target example_mlp
"$build/examples/example_mlp"

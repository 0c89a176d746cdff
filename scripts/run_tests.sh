#!/usr/bin/env bash
# The test command: installs what is missing, builds forediff (Release) and runs every test with CTest.
# Usage: scripts/run_tests.sh [build-dir]   (default: build)
#   FOREDIFF_CMAKE_ARGS  extra CMake arguments for the configure step, split on spaces (CI passes
#                        -DFOREDIFF_BENCHMARKS_COMPILE_CHECK=ON: it only checks that the benchmarks build)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
build="${1:-$root/build}"
"$root/scripts/install_deps.sh" --tests
# shellcheck disable=SC2086
cmake -S "$root" -B "$build" -DCMAKE_BUILD_TYPE=Release ${FOREDIFF_CMAKE_ARGS:-}
cmake --build "$build" -j"$(nproc)"
echo "run_tests: installed and built in ${SECONDS} s"
built_at=$SECONDS
cd "$build"
# Tests run side by side, one OpenMP thread each (the threading tests ask for their own thread counts).
status=0
OMP_NUM_THREADS=1 ctest --output-on-failure -j"$(nproc)" --timeout 900 || status=$?
echo "run_tests: tests ran in $((SECONDS - built_at)) s"
exit $status

#!/usr/bin/env bash
# Builds forediff's I/O, tensor, trainer and command-line tests (and the tools the latter run)
# with AddressSanitizer and UndefinedBehaviorSanitizer, runs them with CTest and fails on any failed test
# or any sanitizer report, the reports of the tools the tests start included.
# Usage: scripts/run_sanitized_tests.sh [build-dir] [golden-dir]
#   build-dir   default: build-sanitize
#   golden-dir  an existing folder of golden files (a Release build's tests/golden) to reuse instead of
#               generating them again with PyTorch
#   FOREDIFF_JOBS  parallel compile and test jobs (default: the number of cores)
#
# The subset, chosen to fit CI's time: every test that reads or writes files (test_io_json, test_io_npy,
# test_io_safetensors, test_zarr), the tensor layer under them (test_tensor), the trainer (test_trainer:
# the autograd graph, resuming, damaged resume files, non-finite stops) and the tests that run
# forediff-infer and forediff-train on good and bad input (test_cli_infer, test_cli_train; each builds
# only the tool it runs). Left to the Release build: the model, kernel, data and environment tests,
# mostly arithmetic on tensors whose bounds test_tensor covers, and whose instrumented build would take
# as long again; test_autograd (its graph code runs here through the trainer tests) and
# test_cli_options (every tool's option table: it needs all four tools built again); the MetaWorld
# tests (MuJoCo and Mesa are not instrumented). Left out of the subset's tests:
#   - the trainer's learning-quality tests (*LearnsSyntheticTask, *DistilsATeacherIntoOneStep): each is
#     minutes of arithmetic under the sanitizers, through the code the short trainer tests run;
#   - AlignedBuffer.MovesOwnershipAndRefusesImpossibleSizes: it checks that an impossible allocation
#     becomes a forediff::Error through std::bad_alloc, but AddressSanitizer's operator new reports
#     such a size and aborts instead of throwing.
#
# Compiler and flags: clang (it compiles these tests faster than g++, in half the memory), -O1 with line
# tables. OpenMP is off: the sanitizers look for memory and undefined-behaviour errors, which the serial
# build reaches through the same code (tests/no_openmp shows both builds compute the same results).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
build="${1:-$root/build-sanitize}"
mkdir -p "$build"
build="$(cd "$build" && pwd)"  # absolute: every test process, in its own folder, writes reports there
golden="${2:-}"
cxx="${FOREDIFF_SANITIZE_CXX:-clang++-14}"
jobs="${FOREDIFF_JOBS:-$(nproc)}"

tests=(test_io_json test_io_npy test_io_safetensors test_zarr test_tensor test_trainer test_cli_infer
       test_cli_train)
excluded='LearnsSyntheticTask|DistilsATeacherIntoOneStep|AlignedBuffer\.MovesOwnershipAndRefusesImpossibleSizes'

sanitize="-fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer"
config=(-S "$root" -B "$build"
        -DCMAKE_BUILD_TYPE=Sanitize
        -DCMAKE_CXX_COMPILER="$cxx"
        -DCMAKE_CXX_FLAGS_SANITIZE="${FOREDIFF_SANITIZE_OPT:--O1} -gline-tables-only $sanitize"
        -DCMAKE_EXE_LINKER_FLAGS_SANITIZE="$sanitize"
        -DFOREDIFF_USE_OPENMP=OFF
        -DFOREDIFF_WITH_METAWORLD=OFF
        -DFOREDIFF_BUILD_FUZZERS=OFF
        -DFOREDIFF_BUILD_EXAMPLES=OFF
        -DFOREDIFF_BUILD_BENCHMARKS=OFF)
if [ -n "$golden" ]; then
  config+=(-DFOREDIFF_GOLDEN_DIR="$(cd "$golden" && pwd)")
fi
cmake "${config[@]}"
cmake --build "$build" -j"$jobs" --target "${tests[@]}"
echo "run_sanitized_tests: built in ${SECONDS} s"
built_at=$SECONDS

# Every process writes its reports to its own file here; any file fails the run.
reports="$build/sanitizer-reports"
rm -rf "$reports"
mkdir -p "$reports"
export ASAN_OPTIONS="log_path=$reports/asan:detect_leaks=1:check_initialization_order=1:strict_init_order=1"
export UBSAN_OPTIONS="log_path=$reports/ubsan:print_stacktrace=1"

labels="^($(IFS='|'; echo "${tests[*]}"))\$"
ctest_args=(--output-on-failure -j"$jobs" --timeout 900 -L "$labels" -E "$excluded")
# Reused golden files need no generating: the fixture that writes them is left out.
if [ -n "$golden" ]; then
  ctest_args+=(-FS golden)
fi
status=0
(cd "$build" && OMP_NUM_THREADS=1 ctest "${ctest_args[@]}") || status=$?
echo "run_sanitized_tests: tests ran in $((SECONDS - built_at)) s"

if [ -n "$(ls -A "$reports")" ]; then
  for f in "$reports"/*; do
    echo "==== sanitizer report $(basename "$f")"
    cat "$f"
  done
  echo "run_sanitized_tests: sanitizer reports in $reports" >&2
  exit 1
fi
if [ "$status" -ne 0 ]; then
  echo "run_sanitized_tests: tests failed" >&2
fi
exit "$status"

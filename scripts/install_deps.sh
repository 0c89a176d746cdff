#!/usr/bin/env bash
# Installs forediff's dependencies from Debian's packages when they are missing, by purpose:
#   scripts/install_deps.sh           what the main job needs to build and run: the compiler, CMake,
#                                     Eigen, JSON, zlib, Blosc, MuJoCo with EGL (MetaWorld), Python's
#                                     standard library (the job's final table)
#   scripts/install_deps.sh --tests   that, plus what the tests compare against and build with: GoogleTest,
#                                     Google Benchmark, PyTorch, NumPy, zarr, dill, clang (fuzz targets,
#                                     sanitizers), pybind11 (the Python bindings), Open MPI (the MPI
#                                     tests of data-parallel training)
# Safe to run repeatedly; runs `apt-get update` only when something must be installed.
set -euo pipefail

packages=(
  g++ cmake make pkg-config
  libeigen3-dev nlohmann-json3-dev zlib1g-dev libblosc-dev
  python3
  # MetaWorld tasks: MuJoCo 2.2.2 and EGL with Mesa's software renderer (offscreen, no display)
  libmujoco-dev libegl-dev libegl1 libegl-mesa0 libgl1-mesa-dri libgles2
)
case "${1:-}" in
  "") ;;
  --tests)
    packages+=(
      libgtest-dev libgmock-dev libbenchmark-dev
      # the reference implementations the tests compare against
      python3-torch python3-torchvision python3-numpy python3-zarr python3-dill
      # the fuzz targets (libFuzzer) and the sanitized test build
      clang-14 libclang-rt-14-dev
      # the Python bindings (python/)
      python3-dev pybind11-dev python3-pybind11
      # data-parallel training (forediff::mpi) and its tests under mpirun
      libopenmpi-dev openmpi-bin
    )
    ;;
  *)
    echo "usage: $0 [--tests]" >&2
    exit 2
    ;;
esac
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "installing: ${missing[*]}"
  SUDO=""
  [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

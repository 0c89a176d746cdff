// What every forediff fuzz target shares: the exception contract each input is held to, and the seed
// mode that writes a target's starting corpus with forediff's own writers.
//
// The contract: a reader either accepts its input or refuses it with forediff::Error. Only that error is
// caught. Any other exception (std::bad_alloc, std::length_error, nlohmann::json::exception,
// std::filesystem::filesystem_error, ...) escapes LLVMFuzzerTestOneInput uncaught, so the process
// terminates at the throw site (the stack shows where it was thrown) and libFuzzer keeps the input as a
// crash. std::bad_alloc counts as a finding too: readers bound their allocations by what the input can
// supply, so running out of memory means a missing bound (the targets run with -malloc_limit_mb, which
// reports such an allocation before it is attempted).
#pragma once

#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <string>
#include <vector>

#include <unistd.h>

#include "forediff/core/error.hpp"

namespace forediff_fuzz {

// Runs `read` on one input; a forediff::Error is a clean refusal and ends the run normally.
template <class Read>
int run_input(Read&& read) {
  try {
    read();
  } catch (const forediff::Error&) {
  }
  return 0;
}

using Bytes = std::vector<uint8_t>;

inline Bytes to_bytes(const std::string& s) { return Bytes(s.begin(), s.end()); }

// Writes one seed file DIR/NAME.
inline void write_seed(const std::string& dir, const std::string& name, const Bytes& bytes) {
  std::ofstream out(std::filesystem::path(dir) / name, std::ios::binary);
  out.write(reinterpret_cast<const char*>(bytes.data()), static_cast<std::streamsize>(bytes.size()));
  if (!out) {
    std::fprintf(stderr, "cannot write seed %s/%s\n", dir.c_str(), name.c_str());
    std::exit(1);
  }
}

// Called from LLVMFuzzerInitialize, which runs before libFuzzer reads its flags: `TARGET --write-seeds DIR`
// creates DIR, fills it with `write_seeds(DIR)` and exits; any other command line goes on to libFuzzer.
inline void seed_mode(int* argc, char*** argv, void (*write_seeds)(const std::string& dir)) {
  if (*argc != 3 || std::strcmp((*argv)[1], "--write-seeds") != 0) return;
  const std::string dir = (*argv)[2];
  try {
    std::filesystem::create_directories(dir);
    write_seeds(dir);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "writing seeds into %s failed: %s\n", dir.c_str(), e.what());
    std::exit(1);
  }
  std::exit(0);
}

// A per-process scratch directory, removed at exit; in memory (/dev/shm) where there is one, since the
// file-based targets write every input into it.
inline const std::filesystem::path& scratch_dir() {
  struct Dir {
    std::filesystem::path path;
    Dir() {
      std::error_code ec;
      const std::filesystem::path base = std::filesystem::is_directory("/dev/shm", ec)
                                             ? std::filesystem::path("/dev/shm")
                                             : std::filesystem::temp_directory_path();
      path = base / ("forediff_fuzz_" + std::to_string(::getpid()));
      std::filesystem::create_directories(path);
    }
    ~Dir() {
      std::error_code ec;
      std::filesystem::remove_all(path, ec);
    }
  };
  static const Dir dir;
  return dir.path;
}

}  // namespace forediff_fuzz

// UndefinedBehaviorSanitizer prints the stack of each report unless UBSAN_OPTIONS says otherwise (it
// prints only the source line by default). Defined here once for the one source file of each target.
extern "C" const char* __ubsan_default_options() { return "print_stacktrace=1"; }

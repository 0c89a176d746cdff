// forediff's random number generator. The stream is a stated algorithm, identical on every platform
// and standard library: xoshiro256** (Blackman & Vigna) seeded through splitmix64; uniforms from the
// top bits; normals by the Box-Muller transform in double precision, both values of a pair used.
#pragma once

#include <array>
#include <cmath>
#include <cstdint>

#include "forediff/core/error.hpp"

namespace forediff {

class Generator {
 public:
  // The complete state; saving and restoring it resumes the stream exactly.
  struct State {
    std::array<uint64_t, 4> s{};
    bool has_spare_normal = false;
    double spare_normal = 0.0;
  };

  explicit Generator(uint64_t seed = 0) { manual_seed(seed); }

  void manual_seed(uint64_t seed) {
    uint64_t x = seed;
    for (auto& word : state_.s) word = splitmix64(x);
    state_.has_spare_normal = false;
    state_.spare_normal = 0.0;
  }

  const State& state() const { return state_; }
  void set_state(const State& st) { state_ = st; }

  // Next 64 random bits (xoshiro256**).
  uint64_t next_u64() {
    auto& s = state_.s;
    const uint64_t result = rotl(s[1] * 5, 7) * 9;
    const uint64_t t = s[1] << 17;
    s[2] ^= s[0];
    s[3] ^= s[1];
    s[1] ^= s[2];
    s[0] ^= s[3];
    s[2] ^= t;
    s[3] = rotl(s[3], 45);
    return result;
  }

  // Uniform in [0, 1) with 53 random bits.
  double uniform_double() { return static_cast<double>(next_u64() >> 11) * 0x1.0p-53; }
  // Uniform in [0, 1) with 24 random bits (every float in the grid is exactly representable).
  float uniform_float() { return static_cast<float>(next_u64() >> 40) * 0x1.0p-24f; }

  // Standard normal, Box-Muller in double.
  double normal() {
    if (state_.has_spare_normal) {
      state_.has_spare_normal = false;
      return state_.spare_normal;
    }
    const double u1 = 1.0 - uniform_double();  // (0, 1]: log is finite
    const double u2 = uniform_double();
    const double radius = std::sqrt(-2.0 * std::log(u1));
    const double angle = 6.283185307179586476925 * u2;
    state_.spare_normal = radius * std::sin(angle);
    state_.has_spare_normal = true;
    return radius * std::cos(angle);
  }

  // Uniform integer in [low, high), unbiased (rejection sampling).
  int64_t randint(int64_t low, int64_t high) {
    FOREDIFF_CHECK(high > low, "randint: high (", high, ") must be greater than low (", low, ")");
    const uint64_t range = static_cast<uint64_t>(high) - static_cast<uint64_t>(low);
    const uint64_t limit = UINT64_MAX - (UINT64_MAX % range);
    uint64_t x;
    do {
      x = next_u64();
    } while (x >= limit);
    return static_cast<int64_t>(static_cast<uint64_t>(low) + x % range);
  }

 private:
  static uint64_t rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }
  static uint64_t splitmix64(uint64_t& x) {
    uint64_t z = (x += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
  }

  State state_;
};

}  // namespace forediff

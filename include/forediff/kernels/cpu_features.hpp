// What the CPU offers the run-time-chosen kernels: whether AVX-512 code is compiled into this build at
// all (FOREDIFF_AVX512_PANELS_COMPILED: x86-64 with GCC or Clang, whatever the build's -m flags, since the
// kernels carry their own target attributes) and which AVX-512 features this CPU and OS offer. Shared by
// the training GEMM (ops/panel_gemm.hpp) and the inference plan (infer/).
#pragma once

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define FOREDIFF_AVX512_PANELS_COMPILED 1
#include <cpuid.h>
#endif

#include <cstdint>

namespace forediff {
namespace kernels {

// The AVX-512 features the panel kernels use, as this CPU and OS offer them (CPUID leaf 7; XCR0: the OS
// saves the ZMM and mask registers). Asked once.
struct Avx512Features {
  bool foundation = false;  // AVX512F and AVX512BW: the float32 and bfloat16-weight kernels
  bool vnni = false;        // and AVX512-VNNI: int8-vnni
  bool bf16 = false;        // and AVX512-BF16: bf16-avx512
};
inline const Avx512Features& avx512_features() {
  static const Avx512Features features = [] {
    Avx512Features f;
#if defined(FOREDIFF_AVX512_PANELS_COMPILED)
    unsigned a = 0, b = 0, c = 0, d = 0;
    if (!__get_cpuid(1, &a, &b, &c, &d) || !(c & (1u << 27))) return f;  // OSXSAVE: xgetbv works
    uint32_t xcr0_lo = 0, xcr0_hi = 0;
    __asm__ volatile("xgetbv" : "=a"(xcr0_lo), "=d"(xcr0_hi) : "c"(0));
    if ((xcr0_lo & 0xE6u) != 0xE6u) return f;  // SSE, AVX, opmask, ZMM_Hi256, Hi16_ZMM state
    if (!__get_cpuid_count(7, 0, &a, &b, &c, &d)) return f;
    if (!(b & (1u << 16)) || !(b & (1u << 30))) return f;  // AVX512F, AVX512BW
    f.foundation = true;
    f.vnni = c & (1u << 11);                                              // AVX512_VNNI
    if (__get_cpuid_count(7, 1, &a, &b, &c, &d)) f.bf16 = a & (1u << 5);  // AVX512_BF16
#endif
    return f;
  }();
  return features;
}

}  // namespace kernels
}  // namespace forediff

// The Blosc codec as zarr v2 (numcodecs) stores it: one self-describing Blosc frame per chunk file.
// Compiled against Debian's libblosc when CMake found it (FOREDIFF_HAVE_BLOSC); without it every call
// throws an Error that names the missing codec, so uncompressed stores still work.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"

#ifdef FOREDIFF_HAVE_BLOSC
#include <blosc.h>
#endif

namespace forediff {

// True when this build can read and write Blosc-compressed chunks.
inline constexpr bool blosc_available() {
#ifdef FOREDIFF_HAVE_BLOSC
  return true;
#else
  return false;
#endif
}

// Decompresses one Blosc frame that must expand to exactly `expected_bytes` bytes. `what` names the
// chunk file in error messages. Every header field is checked before anything is allocated.
inline std::vector<unsigned char> blosc_decompress_chunk(const std::vector<unsigned char>& frame,
                                                         size_t expected_bytes, const std::string& what) {
#ifdef FOREDIFF_HAVE_BLOSC
  size_t nbytes = 0;
  FOREDIFF_CHECK(frame.size() >= BLOSC_MIN_HEADER_LENGTH, "zarr: chunk ", what, " is ", frame.size(),
                 " bytes, shorter than a Blosc header (", BLOSC_MIN_HEADER_LENGTH, " bytes)");
  FOREDIFF_CHECK(blosc_cbuffer_validate(frame.data(), frame.size(), &nbytes) == 0, "zarr: chunk ", what,
                 " is not a valid Blosc frame (corrupt header or truncated file of ", frame.size(),
                 " bytes)");
  FOREDIFF_CHECK(nbytes == expected_bytes, "zarr: chunk ", what, " decompresses to ", nbytes,
                 " bytes but the chunk shape and dtype need ", expected_bytes, " bytes");
  std::vector<unsigned char> out(expected_bytes);
  if (expected_bytes == 0) return out;
  const int got = blosc_decompress_ctx(frame.data(), out.data(), out.size(), 1);
  FOREDIFF_CHECK(got >= 0, "zarr: chunk ", what, " holds corrupt Blosc data (blosc_decompress_ctx returned ",
                 got, ")");
  FOREDIFF_CHECK(static_cast<size_t>(got) == expected_bytes, "zarr: chunk ", what, " decompressed to ", got,
                 " bytes, expected ", expected_bytes);
  return out;
#else
  (void)frame;
  (void)expected_bytes;
  fail("zarr: chunk ", what,
       " is Blosc-compressed, but this build of forediff has no Blosc codec (libblosc was not found at "
       "configure "
       "time; install libblosc-dev and reconfigure)");
#endif
}

// Compresses `nbytes` bytes of elements of `typesize` bytes into one Blosc frame, as numcodecs.Blosc
// does (blocksize chosen by Blosc, one thread). shuffle: 0 none, 1 byte shuffle, 2 bit shuffle.
inline std::vector<unsigned char> blosc_compress_chunk(const void* data, size_t nbytes, size_t typesize,
                                                       const std::string& cname, int clevel, int shuffle) {
  FOREDIFF_CHECK(clevel >= 0 && clevel <= 9, "blosc_compress_chunk: clevel ", clevel, " is outside 0..9");
  FOREDIFF_CHECK(shuffle >= 0 && shuffle <= 2, "blosc_compress_chunk: shuffle ", shuffle,
                 " is not 0 (none), 1 (byte) or 2 (bit)");
#ifdef FOREDIFF_HAVE_BLOSC
  FOREDIFF_CHECK(nbytes <= static_cast<size_t>(BLOSC_MAX_BUFFERSIZE), "blosc_compress_chunk: chunk of ",
                 nbytes, " bytes exceeds Blosc's limit of ", BLOSC_MAX_BUFFERSIZE,
                 " bytes; use smaller chunks");
  std::vector<unsigned char> out(nbytes + BLOSC_MAX_OVERHEAD);
  const int got = blosc_compress_ctx(clevel, shuffle, typesize, nbytes, data, out.data(), out.size(),
                                     cname.c_str(), 0, 1);
  FOREDIFF_CHECK(got > 0, "blosc_compress_chunk: Blosc failed to compress with cname '", cname, "' (code ",
                 got, "); is this compressor built into libblosc?");
  out.resize(static_cast<size_t>(got));
  return out;
#else
  (void)data;
  (void)nbytes;
  (void)typesize;
  (void)cname;
  fail(
      "blosc_compress_chunk: this build of forediff has no Blosc codec (libblosc was not found at configure "
      "time); write the store uncompressed or install libblosc-dev and reconfigure");
#endif
}

}  // namespace forediff

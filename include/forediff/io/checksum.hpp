// CRC-32 (the IEEE polynomial of zlib, PNG and gzip: Python's zlib.crc32 gives the same value), for the
// integrity record of the files forediff writes. Table-driven, eight bytes per step.
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <cstring>

namespace forediff {

namespace detail {
// kCrc32Tables[k][b]: the CRC of byte b followed by k zero bytes (reflected polynomial 0xEDB88320).
inline const std::array<std::array<uint32_t, 256>, 8>& crc32_tables() {
  static const std::array<std::array<uint32_t, 256>, 8> tables = [] {
    std::array<std::array<uint32_t, 256>, 8> t{};
    for (uint32_t b = 0; b < 256; ++b) {
      uint32_t c = b;
      for (int k = 0; k < 8; ++k) c = (c & 1u) ? 0xEDB88320u ^ (c >> 1) : c >> 1;
      t[0][b] = c;
    }
    for (int k = 1; k < 8; ++k)
      for (uint32_t b = 0; b < 256; ++b) t[k][b] = (t[k - 1][b] >> 8) ^ t[0][t[k - 1][b] & 0xFFu];
    return t;
  }();
  return tables;
}
}  // namespace detail

// Continues a CRC-32 over `size` more bytes: crc32(b, n) of a whole buffer equals crc32 over its parts,
// each call given the previous result (start from 0).
inline uint32_t crc32(const void* data, size_t size, uint32_t crc = 0) {
  const auto& t = detail::crc32_tables();
  const auto* p = static_cast<const unsigned char*>(data);
  uint32_t c = ~crc;
  for (; size >= 8; size -= 8, p += 8) {
    uint32_t lo, hi;
    std::memcpy(&lo, p, 4);
    std::memcpy(&hi, p + 4, 4);
    lo ^= c;  // little-endian hosts only (io/dtype.hpp refuses others)
    c = t[7][lo & 0xFF] ^ t[6][(lo >> 8) & 0xFF] ^ t[5][(lo >> 16) & 0xFF] ^ t[4][lo >> 24] ^
        t[3][hi & 0xFF] ^ t[2][(hi >> 8) & 0xFF] ^ t[1][(hi >> 16) & 0xFF] ^ t[0][hi >> 24];
  }
  for (; size > 0; --size, ++p) c = t[0][(c ^ *p) & 0xFF] ^ (c >> 8);
  return ~c;
}

}  // namespace forediff

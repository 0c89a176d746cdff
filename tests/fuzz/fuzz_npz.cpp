// Fuzz target: the .npz reader. An input is a whole zip archive: NpzFile::parse walks the end record, the
// central directory and the local headers, inflates and CRC-checks every member and parses it as .npy;
// every array is then converted to float.
#include <cstdint>
#include <string>
#include <utility>
#include <vector>

#if defined(FOREDIFF_HAVE_ZLIB)
#include <zlib.h>
#endif

#include "forediff/io/npy.hpp"
#include "fuzz_target.hpp"

namespace {

using forediff_fuzz::Bytes;

void put16(Bytes& b, uint32_t v) {
  b.push_back(static_cast<uint8_t>(v));
  b.push_back(static_cast<uint8_t>(v >> 8));
}
void put32(Bytes& b, uint32_t v) {
  put16(b, v & 0xFFFFu);
  put16(b, v >> 16);
}

#if defined(FOREDIFF_HAVE_ZLIB)
// Raw deflate, as zip stores it (no zlib header).
Bytes deflate_raw(const Bytes& in) {
  z_stream zs{};
  if (deflateInit2(&zs, Z_BEST_COMPRESSION, Z_DEFLATED, -MAX_WBITS, 8, Z_DEFAULT_STRATEGY) != Z_OK)
    forediff::fail("deflateInit2 failed");
  Bytes out(deflateBound(&zs, static_cast<uLong>(in.size())));
  zs.next_in = const_cast<Bytef*>(in.data());
  zs.avail_in = static_cast<uInt>(in.size());
  zs.next_out = out.data();
  zs.avail_out = static_cast<uInt>(out.size());
  const int rc = deflate(&zs, Z_FINISH);
  out.resize(zs.total_out);
  deflateEnd(&zs);
  if (rc != Z_STREAM_END) forediff::fail("deflate failed");
  return out;
}
#endif

// A zip archive of .npy members the way np.savez (stored) and np.savez_compressed (deflated) lay it out:
// local headers with the data, then the central directory and its end record. forediff writes no .npz,
// so the seeds wrap forediff's .npy bytes in this minimal container.
Bytes zip_archive(const std::vector<std::pair<std::string, Bytes>>& members, bool deflated) {
  Bytes out, central;
  for (const auto& [name, data] : members) {
    const uint32_t crc = forediff::detail::crc32_bytes(data.data(), data.size());
    Bytes stored = data;
    uint16_t method = 0;
#if defined(FOREDIFF_HAVE_ZLIB)
    if (deflated) {
      stored = deflate_raw(data);
      method = 8;
    }
#else
    (void)deflated;
#endif
    const uint32_t local_offset = static_cast<uint32_t>(out.size());
    put32(out, 0x04034b50u);
    put16(out, 20);  // version needed
    put16(out, 0);   // flags
    put16(out, method);
    put32(out, 0);  // time and date
    put32(out, crc);
    put32(out, static_cast<uint32_t>(stored.size()));
    put32(out, static_cast<uint32_t>(data.size()));
    put16(out, static_cast<uint32_t>(name.size()));
    put16(out, 0);  // extra length
    out.insert(out.end(), name.begin(), name.end());
    out.insert(out.end(), stored.begin(), stored.end());

    put32(central, 0x02014b50u);
    put16(central, 20);  // version made by
    put16(central, 20);  // version needed
    put16(central, 0);
    put16(central, method);
    put32(central, 0);
    put32(central, crc);
    put32(central, static_cast<uint32_t>(stored.size()));
    put32(central, static_cast<uint32_t>(data.size()));
    put16(central, static_cast<uint32_t>(name.size()));
    put16(central, 0);  // extra
    put16(central, 0);  // comment
    put16(central, 0);  // disk
    put16(central, 0);  // internal attributes
    put32(central, 0);  // external attributes
    put32(central, local_offset);
    central.insert(central.end(), name.begin(), name.end());
  }
  const uint32_t central_offset = static_cast<uint32_t>(out.size());
  out.insert(out.end(), central.begin(), central.end());
  put32(out, 0x06054b50u);
  put16(out, 0);
  put16(out, 0);
  put16(out, static_cast<uint32_t>(members.size()));
  put16(out, static_cast<uint32_t>(members.size()));
  put32(out, static_cast<uint32_t>(central.size()));
  put32(out, central_offset);
  put16(out, 0);  // comment length
  return out;
}

void write_seeds(const std::string& dir) {
  using namespace forediff;
  Generator gen(3);
  const std::vector<std::pair<std::string, Bytes>> members{
      {"action.npy", npy_bytes(Tensor<float>::randn({4, 2}, gen))},
      {"episode_ends.npy", npy_bytes(Tensor<int64_t>::from_vector({2}, {1, 4}))},
      {"arr_0.npy", npy_bytes(Tensor<uint8_t>::from_vector({3}, {0, 1, 2}))}};
  forediff_fuzz::write_seed(dir, "stored.npz", zip_archive(members, false));
#if defined(FOREDIFF_HAVE_ZLIB)
  forediff_fuzz::write_seed(dir, "deflated.npz", zip_archive(members, true));
#endif
  forediff_fuzz::write_seed(dir, "empty.npz", zip_archive({}, false));
}

}  // namespace

extern "C" int LLVMFuzzerInitialize(int* argc, char*** argv) {
  forediff_fuzz::seed_mode(argc, argv, write_seeds);
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  return forediff_fuzz::run_input([&] {
    const forediff::NpzFile z = forediff::NpzFile::parse(std::vector<uint8_t>(data, data + size), "input.npz");
    for (const std::string& name : z.names()) z.get<float>(name);
  });
}

// Atomic file writes and whole-file reads for the io/ layer. A file is written to a temporary sibling
// (path.tmp.<pid>.<n>), flushed with fsync and renamed over the target, so a reader sees either the old
// file or the complete new one, never a torn write. POSIX only (open/write/fsync/rename).
#pragma once

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <atomic>
#include <cerrno>
#include <cstdint>
#include <cstring>
#include <limits>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"

namespace forediff {

namespace detail {
inline std::string errno_text() { return std::strerror(errno); }

inline std::string parent_directory(const std::string& path) {
  const size_t slash = path.find_last_of('/');
  if (slash == std::string::npos) return ".";
  if (slash == 0) return "/";
  return path.substr(0, slash);
}
}  // namespace detail

// Streams bytes into a temporary file beside `path`; commit() makes it visible under `path`. If the
// writer is destroyed (or a write fails) before commit(), the temporary file is removed and any
// existing file at `path` is left untouched.
class AtomicFileWriter {
 public:
  explicit AtomicFileWriter(std::string path) : path_(std::move(path)) {
    FOREDIFF_CHECK(!path_.empty(), "write_file_atomic: empty path");
    static std::atomic<uint64_t> counter{0};
    tmp_ = path_ + ".tmp." + std::to_string(static_cast<long long>(::getpid())) + "." +
           std::to_string(counter.fetch_add(1));
    fd_ = ::open(tmp_.c_str(), O_WRONLY | O_CREAT | O_EXCL | O_CLOEXEC, 0666);
    if (fd_ < 0)
      fail("write_file_atomic: cannot create temporary file for '", path_, "': ", detail::errno_text());
  }
  AtomicFileWriter(const AtomicFileWriter&) = delete;
  AtomicFileWriter& operator=(const AtomicFileWriter&) = delete;
  ~AtomicFileWriter() { abandon(); }

  const std::string& path() const { return path_; }

  void write(const void* data, size_t size) {
    FOREDIFF_CHECK(fd_ >= 0, "write_file_atomic: '", path_, "' is already committed or abandoned");
    const char* p = static_cast<const char*>(data);
    while (size > 0) {
      const ssize_t n = ::write(fd_, p, size);
      if (n < 0 && errno == EINTR) continue;
      if (n <= 0) {
        const std::string reason = n < 0 ? detail::errno_text() : std::string("no progress");
        abandon();
        fail("write_file_atomic: writing '", path_, "' failed: ", reason);
      }
      p += n;
      size -= static_cast<size_t>(n);
    }
  }
  void write(const std::string& bytes) { write(bytes.data(), bytes.size()); }
  void write(const std::vector<uint8_t>& bytes) { write(bytes.data(), bytes.size()); }

  // fsync, close, rename over the target, then fsync the directory so the rename itself is durable.
  void commit() {
    FOREDIFF_CHECK(fd_ >= 0, "write_file_atomic: '", path_, "' is already committed or abandoned");
    if (::fsync(fd_) != 0) {
      const std::string reason = detail::errno_text();
      abandon();
      fail("write_file_atomic: fsync of '", path_, "' failed: ", reason);
    }
    const int fd = fd_;
    fd_ = -1;
    if (::close(fd) != 0) {
      const std::string reason = detail::errno_text();
      ::unlink(tmp_.c_str());
      fail("write_file_atomic: closing '", path_, "' failed: ", reason);
    }
    if (::rename(tmp_.c_str(), path_.c_str()) != 0) {
      const std::string reason = detail::errno_text();
      ::unlink(tmp_.c_str());
      fail("write_file_atomic: renaming the temporary file onto '", path_, "' failed: ", reason);
    }
    const int dir = ::open(detail::parent_directory(path_).c_str(), O_RDONLY | O_CLOEXEC);
    if (dir >= 0) {
      ::fsync(dir);  // best effort: some file systems refuse fsync on directories
      ::close(dir);
    }
  }

 private:
  void abandon() {
    if (fd_ >= 0) {
      ::close(fd_);
      fd_ = -1;
      ::unlink(tmp_.c_str());
    }
  }

  std::string path_;
  std::string tmp_;
  int fd_ = -1;
};

// Writes `size` bytes to `path` atomically; throws forediff::Error naming the path on failure.
inline void write_file_atomic(const std::string& path, const void* data, size_t size) {
  AtomicFileWriter w(path);
  w.write(data, size);
  w.commit();
}
inline void write_file_atomic(const std::string& path, const std::string& bytes) {
  write_file_atomic(path, bytes.data(), bytes.size());
}
inline void write_file_atomic(const std::string& path, const std::vector<uint8_t>& bytes) {
  write_file_atomic(path, bytes.data(), bytes.size());
}

// Reads a whole regular file into memory; `op` names the caller in error messages. A file larger than
// `max_bytes` is refused before anything is allocated (for formats whose parts have a known size).
inline std::vector<uint8_t> read_file_bytes(const std::string& path, const char* op = "read_file",
                                            uint64_t max_bytes = std::numeric_limits<uint64_t>::max()) {
  // O_NONBLOCK: opening a FIFO (or a device) for reading would otherwise wait for a writer before the
  // check below could refuse it; on a regular file the flag has no effect.
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC | O_NONBLOCK);
  if (fd < 0) fail(op, ": cannot open '", path, "': ", detail::errno_text());
  struct stat st;
  if (::fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
    ::close(fd);
    fail(op, ": '", path, "' is not a regular file");
  }
  if (static_cast<uint64_t>(st.st_size) > max_bytes) {
    ::close(fd);
    fail(op, ": '", path, "' is ", static_cast<uint64_t>(st.st_size), " bytes, more than the ", max_bytes,
         " bytes it may hold");
  }
  std::vector<uint8_t> bytes(static_cast<size_t>(st.st_size));
  size_t done = 0;
  while (done < bytes.size()) {
    const ssize_t n = ::read(fd, bytes.data() + done, bytes.size() - done);
    if (n < 0 && errno == EINTR) continue;
    if (n < 0) {
      const std::string reason = detail::errno_text();
      ::close(fd);
      fail(op, ": reading '", path, "' failed: ", reason);
    }
    if (n == 0) break;  // the file shrank while we read it
    done += static_cast<size_t>(n);
  }
  ::close(fd);
  bytes.resize(done);
  return bytes;
}

}  // namespace forediff

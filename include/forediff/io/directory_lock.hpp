// DirectoryLock: one writer per directory. A process that holds a directory's lock keeps an exclusive
// flock(2) on <dir>/.lock and records who it is there (pid, host, start time); a second process asking
// for the lock is refused with that record, instead of both writing into the directory. The kernel
// releases a flock when its holder exits by any path (return, exception, signal, SIGKILL), so a crashed
// run never leaves a stale lock; the .lock file itself stays and is reused.
#pragma once

#include <fcntl.h>
#include <sys/file.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <chrono>
#include <string>

#include "forediff/core/error.hpp"
#include "forediff/io/atomic_file.hpp"

namespace forediff {

class DirectoryLock {
 public:
  // Takes the lock of the existing directory `dir`; `who` names the holder's role in the record and in a
  // refusal ("forediff-train"). Throws when another process holds it, naming that process.
  DirectoryLock(const std::string& dir, const std::string& who) : path_(dir + "/.lock") {
    fd_ = ::open(path_.c_str(), O_RDWR | O_CREAT | O_CLOEXEC | O_NOFOLLOW, 0644);
    if (fd_ < 0) fail(who, ": cannot open the lock file '", path_, "': ", detail::errno_text());
    if (::flock(fd_, LOCK_EX | LOCK_NB) != 0) {
      const int err = errno;
      const std::string holder = read_record();
      ::close(fd_);
      fd_ = -1;
      if (err == EWOULDBLOCK)
        fail(who, ": '", dir, "' is in use by another process (", holder.empty() ? "no record" : holder,
             "); wait for it to finish or choose another folder");
      fail(who, ": cannot lock '", path_, "': ", std::strerror(err));
    }
    write_record(who);
  }
  ~DirectoryLock() {
    if (fd_ >= 0) ::close(fd_);  // closing the descriptor releases the flock
  }
  DirectoryLock(const DirectoryLock&) = delete;
  DirectoryLock& operator=(const DirectoryLock&) = delete;

  const std::string& path() const { return path_; }

 private:
  std::string read_record() const {
    char buf[256];
    const ssize_t n = ::pread(fd_, buf, sizeof buf - 1, 0);
    if (n <= 0) return "";
    std::string s(buf, static_cast<size_t>(n));
    while (!s.empty() && (s.back() == '\n' || s.back() == '\0')) s.pop_back();
    return s;
  }
  // The record is informative only (the flock is the lock), so a failed write is not an error.
  void write_record(const std::string& who) const {
    char host[128] = "unknown host";
    (void)::gethostname(host, sizeof host - 1);
    host[sizeof host - 1] = '\0';
    const auto since = std::chrono::duration_cast<std::chrono::seconds>(
                           std::chrono::system_clock::now().time_since_epoch())
                           .count();
    const std::string record = who + " pid " + std::to_string(::getpid()) + " on " + host +
                               ", since unix time " + std::to_string(since) + "\n";
    if (::ftruncate(fd_, 0) == 0) (void)!::pwrite(fd_, record.data(), record.size(), 0);
  }

  std::string path_;
  int fd_ = -1;
};

}  // namespace forediff

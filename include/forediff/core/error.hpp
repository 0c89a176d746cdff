// forediff::Error, the one exception type the library throws, and the check macro used at every
// public boundary. Messages name the operation and the offending values so a user can act on them.
#pragma once

#include <sstream>
#include <stdexcept>
#include <string>
#include <utility>

namespace forediff {

class Error : public std::runtime_error {
 public:
  explicit Error(const std::string& what) : std::runtime_error(what) {}
};

namespace detail {
template <class... Args>
std::string concat_message(Args&&... args) {
  std::ostringstream os;
  (os << ... << std::forward<Args>(args));
  return os.str();
}
}  // namespace detail

// Throws forediff::Error with the message built from the arguments (streamed in order).
template <class... Args>
[[noreturn]] void fail(Args&&... args) {
  throw Error(detail::concat_message(std::forward<Args>(args)...));
}

}  // namespace forediff

// Checks a condition on user input; never compiled out (unlike assert).
#define FOREDIFF_CHECK(cond, ...)            \
  do {                                       \
    if (!(cond)) ::forediff::fail(__VA_ARGS__); \
  } while (0)

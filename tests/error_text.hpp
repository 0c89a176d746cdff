// The message of the forediff::Error a call throws, for tests that check what an error names.
#pragma once

#include <string>

#include "forediff/core/error.hpp"

namespace forediff_test {

// What `f()` throws as a forediff::Error; "" when it returns normally (any other exception propagates).
template <class F>
std::string error_of(F&& f) {
  try {
    f();
  } catch (const forediff::Error& e) {
    return e.what();
  }
  return "";
}

}  // namespace forediff_test

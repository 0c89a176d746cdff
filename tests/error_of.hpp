// The message of the forediff::Error a callable throws, for tests that check what an error names.
#pragma once

#include <string>

#include "forediff/core/error.hpp"

namespace forediff_test {

// f()'s forediff::Error message; empty when f returns without one.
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

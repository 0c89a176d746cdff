// Config names of enums: one table of (value, name) pairs per enum, read by name_of and parse_name so that
// writing and reading cannot disagree; an unknown name is an error listing the known ones.
#pragma once

#include <array>
#include <string>
#include <utility>

#include "forediff/core/error.hpp"

namespace forediff {

namespace detail {
// An enum's config names: name_of and parse_name over one table, so the two directions cannot disagree.
template <class E, size_t N>
using EnumNames = std::array<std::pair<E, const char*>, N>;
template <class E, size_t N>
const char* name_of(const EnumNames<E, N>& names, E value) {
  for (const auto& [v, n] : names)
    if (v == value) return n;
  fail("enum value ", static_cast<int>(value), " has no name");
}
template <class E, size_t N>
E parse_name(const EnumNames<E, N>& names, const std::string& s, const std::string& what) {
  std::string known;
  for (const auto& [v, n] : names) {
    if (s == n) return v;
    known += std::string(known.empty() ? "" : ", ") + n;
  }
  fail(what, ": unknown value \"", s.substr(0, 64), s.size() > 64 ? "...\"" : "\"", " (expected one of ", known, ")");
}
}  // namespace detail

}  // namespace forediff

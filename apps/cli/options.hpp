// A small command-line parser shared by the forediff tools: --key value options and --flag switches,
// with errors that name the option. Tools print errors as one line and exit with status 2.
#pragma once

#include <cstdlib>
#include <map>
#include <set>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"

namespace forediff::cli {

class Args {
 public:
  // `options` take a value, `flags` do not; anything else is an error.
  Args(int argc, char** argv, const std::set<std::string>& options, const std::set<std::string>& flags) {
    for (int i = 1; i < argc; ++i) {
      const std::string a = argv[i];
      if (a == "--help" || a == "-h") {
        help_ = true;
        continue;
      }
      FOREDIFF_CHECK(a.rfind("--", 0) == 0, "unexpected argument '", a, "'");
      const std::string key = a.substr(2);
      if (flags.count(key)) {
        flags_.insert(key);
      } else if (options.count(key)) {
        FOREDIFF_CHECK(i + 1 < argc, "option --", key, " needs a value");
        values_[key] = argv[++i];
      } else {
        fail("unknown option --", key);
      }
    }
  }
  bool help() const { return help_; }
  bool has(const std::string& key) const { return values_.count(key) != 0; }
  bool flag(const std::string& key) const { return flags_.count(key) != 0; }
  std::string required(const std::string& key) const {
    auto it = values_.find(key);
    FOREDIFF_CHECK(it != values_.end(), "missing required option --", key);
    return it->second;
  }
  std::string get(const std::string& key, const std::string& fallback) const {
    auto it = values_.find(key);
    return it == values_.end() ? fallback : it->second;
  }
  long long get_int(const std::string& key, long long fallback, long long min_value) const {
    if (!has(key)) return fallback;
    const std::string v = values_.at(key);
    char* end = nullptr;
    const long long x = std::strtoll(v.c_str(), &end, 10);
    FOREDIFF_CHECK(!v.empty() && end && *end == '\0', "option --", key, " expects an integer, got '", v, "'");
    FOREDIFF_CHECK(x >= min_value, "option --", key, " must be at least ", min_value, ", got ", x);
    return x;
  }

 private:
  std::map<std::string, std::string> values_;
  std::set<std::string> flags_;
  bool help_ = false;
};

}  // namespace forediff::cli

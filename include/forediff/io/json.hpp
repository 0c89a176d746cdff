// Small helpers over nlohmann::json for configuration files and metadata: the one parser for untrusted
// JSON (nesting depth and duplicate keys checked while parsing), bounded excerpts of values for error
// messages, typed look-ups whose errors name the context and the key (numbers converted under the policy
// of io/dtype.hpp), and atomic read/write of whole JSON files.
#pragma once

#include <cstdint>
#include <limits>
#include <set>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/core/error.hpp"
#include "forediff/io/atomic_file.hpp"
#include "forediff/io/dtype.hpp"

namespace forediff {

// The deepest nesting of arrays and objects parse_json_text accepts. Every document forediff reads (configs,
// checkpoint metadata, safetensors headers, zarr metadata) is a few levels deep; the limit keeps every
// later recursive walk of a parsed value (dump, comparison, copy) far from the stack's end.
inline constexpr int kJsonMaxDepth = 64;

// A short, bounded description of a JSON value for error messages: a small value (a few levels, a few
// hundred elements) as JSON cut after a few dozen characters, a larger one by its kind and size. The size
// is measured without recursion and only a small value is dumped, so a value built in code with any
// nesting is safe to describe.
inline std::string json_excerpt(const nlohmann::json& v) {
  constexpr size_t kMaxChars = 64, kMaxNodes = 256, kMaxDepth = 8;
  std::vector<std::pair<const nlohmann::json*, size_t>> pending{{&v, 0}};
  size_t nodes = 0;
  bool small = true;
  while (small && !pending.empty()) {
    const auto [node, depth] = pending.back();
    pending.pop_back();
    small = ++nodes <= kMaxNodes && depth <= kMaxDepth;
    if (small && node->is_structured())
      for (const auto& child : *node) pending.emplace_back(&child, depth + 1);
  }
  std::string text;
  if (small) {
    text = v.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace);
  } else {
    text = std::string(v.is_array() ? "an array of " : "an object of ") + std::to_string(v.size()) +
           (v.is_array() ? " elements" : " keys");
  }
  if (text.size() > kMaxChars) text = text.substr(0, kMaxChars) + "...";
  return text;
}

// Parses an untrusted JSON document held in [begin, end). Refused with an error starting "<what>: ": text
// that is not JSON, nesting deeper than kJsonMaxDepth (refused as soon as the parser reaches it, before
// the deep value exists), and a key repeated within one object (nlohmann would keep the last silently).
template <class InputIt>
nlohmann::json parse_json_text(InputIt begin, InputIt end, const std::string& what) {
  std::vector<std::set<std::string>> open_objects;
  auto check = [&](int depth, nlohmann::json::parse_event_t event, nlohmann::json& parsed) {
    using E = nlohmann::json::parse_event_t;
    if (event == E::object_start || event == E::array_start) {
      FOREDIFF_CHECK(depth < kJsonMaxDepth, what, ": JSON nested deeper than ", kJsonMaxDepth,
                     " levels is refused");
      if (event == E::object_start) open_objects.emplace_back();
    } else if (event == E::object_end) {
      if (!open_objects.empty()) open_objects.pop_back();
    } else if (event == E::key && !open_objects.empty()) {
      const std::string key = parsed.get<std::string>();
      FOREDIFF_CHECK(open_objects.back().insert(key).second, what, ": duplicate key '",
                     key.substr(0, 64), key.size() > 64 ? "...'" : "'");
    }
    return true;
  };
  try {
    return nlohmann::json::parse(begin, end, check);
  } catch (const nlohmann::json::exception& e) {
    fail(what, ": invalid JSON: ", e.what());
  }
}

inline nlohmann::json parse_json_text(const std::string& text, const std::string& what) {
  return parse_json_text(text.begin(), text.end(), what);
}

namespace detail {
template <class T>
struct is_std_vector : std::false_type {};
template <class T, class A>
struct is_std_vector<std::vector<T, A>> : std::true_type {};

// Converts one JSON value to T, or throws "<context>: key '<key>' must be <kind>, got <type>".
template <class T>
T json_convert(const nlohmann::json& v, const std::string& key, const std::string& context) {
  auto wrong = [&](const char* kind) -> T {
    fail(context, ": key '", key, "' must be ", kind, ", got ", v.type_name(), v.is_primitive() ? " " : "",
         v.is_primitive() ? json_excerpt(v) : "");
  };
  if constexpr (std::is_same_v<T, bool>) {
    if (!v.is_boolean()) return wrong("a boolean");
    return v.get<bool>();
  } else if constexpr (std::is_arithmetic_v<T>) {
    // The number as nlohmann parsed it (int64, uint64 or double), then the library's conversion policy
    // (io/dtype.hpp): 2.0 is an integer, 2.5 and out-of-range values are refused.
    if (!v.is_number()) return wrong(std::is_integral_v<T> ? "an integer" : "a number");
    ConversionRefusal why = ConversionRefusal::kNone;
    T out{};
    auto convert = [&](auto x) {
      why = conversion_refusal<T>(x);
      if (why == ConversionRefusal::kNone) out = static_cast<T>(x);
    };
    if (v.is_number_unsigned())
      convert(v.get<uint64_t>());
    else if (v.is_number_integer())
      convert(v.get<int64_t>());
    else
      convert(v.get<double>());
    if (why == ConversionRefusal::kNotAnInteger) return wrong("an integer");
    if (why == ConversionRefusal::kOutOfRange) {
      const std::string kind = std::string(std::is_integral_v<T> ? "an integer" : "a number") +
                               " in range of " + arithmetic_type_name<T>() + " (" + value_range_text<T>() +
                               ")";
      return wrong(kind.c_str());
    }
    return out;
  } else if constexpr (std::is_same_v<T, std::string>) {
    if (!v.is_string()) return wrong("a string");
    return v.get<std::string>();
  } else if constexpr (is_std_vector<T>::value) {
    if (!v.is_array()) return wrong("an array");
    T out;
    for (size_t i = 0; i < v.size(); ++i)
      out.push_back(json_convert<typename T::value_type>(v[i], key + "[" + std::to_string(i) + "]", context));
    return out;
  } else if constexpr (std::is_same_v<T, nlohmann::json>) {
    return v;
  } else {
    static_assert(sizeof(T) == 0, "json_get: unsupported value type");
  }
}
}  // namespace detail

// obj[key] converted to T, or default_value when the key is absent. T: bool, integers, float,
// double, std::string, std::vector of those, nlohmann::json. An explicit null counts as absent.
template <class T>
T json_get(const nlohmann::json& obj, const std::string& key, const T& default_value,
           const std::string& context) {
  FOREDIFF_CHECK(obj.is_object(), context, ": expected a JSON object, got ", obj.type_name());
  auto it = obj.find(key);
  if (it == obj.end() || it->is_null()) return default_value;
  return detail::json_convert<T>(*it, key, context);
}

// obj[key] converted to T; a missing key is an error naming it.
template <class T>
T json_require(const nlohmann::json& obj, const std::string& key, const std::string& context) {
  FOREDIFF_CHECK(obj.is_object(), context, ": expected a JSON object, got ", obj.type_name());
  auto it = obj.find(key);
  if (it == obj.end()) fail(context, ": missing required key '", key, "'");
  return detail::json_convert<T>(*it, key, context);
}

// Reads and parses a whole JSON file; a file larger than `max_bytes` is refused before it is read.
inline nlohmann::json read_json_file(const std::string& path,
                                     uint64_t max_bytes = std::numeric_limits<uint64_t>::max()) {
  const std::vector<uint8_t> bytes = read_file_bytes(path, "read_json_file", max_bytes);
  return parse_json_text(bytes.begin(), bytes.end(), "read_json_file: '" + path + "'");
}

// Writes `j` atomically, pretty-printed with `indent` spaces (negative: compact), ending in a newline.
inline void write_json_file(const std::string& path, const nlohmann::json& j, int indent = 2) {
  write_file_atomic(path, j.dump(indent) + "\n");
}

}  // namespace forediff

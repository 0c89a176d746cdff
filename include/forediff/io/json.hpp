// Small helpers over nlohmann::json for configuration files and metadata: typed look-ups whose errors
// name the context and the key (numbers converted under the policy of io/dtype.hpp), and atomic
// read/write of whole JSON files.
#pragma once

#include <cstdint>
#include <limits>
#include <string>
#include <type_traits>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/core/error.hpp"
#include "forediff/io/atomic_file.hpp"
#include "forediff/io/dtype.hpp"

namespace forediff {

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
         v.is_primitive() ? v.dump() : "");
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

inline nlohmann::json parse_json_text(const std::string& text, const std::string& source) {
  try {
    return nlohmann::json::parse(text);
  } catch (const nlohmann::json::exception& e) {
    fail("read_json_file: '", source, "': invalid JSON: ", e.what());
  }
}

// Reads and parses a whole JSON file; a file larger than `max_bytes` is refused before it is read.
inline nlohmann::json read_json_file(const std::string& path,
                                     uint64_t max_bytes = std::numeric_limits<uint64_t>::max()) {
  const std::vector<uint8_t> bytes = read_file_bytes(path, "read_json_file", max_bytes);
  return parse_json_text(std::string(bytes.begin(), bytes.end()), path);
}

// Writes `j` atomically, pretty-printed with `indent` spaces (negative: compact), ending in a newline.
inline void write_json_file(const std::string& path, const nlohmann::json& j, int indent = 2) {
  write_file_atomic(path, j.dump(indent) + "\n");
}

}  // namespace forediff

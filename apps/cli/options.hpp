// A tool's command-line options as one declarative table. Each row names the option, the value it takes
// (for the help), its help text, the check its value must pass and the variable it sets; the table parses
// argv into those variables and writes --help from the same rows, so an option is declared once and a
// value is never looked up by a name that could be misspelt. Every problem is a forediff::Error naming the
// option: `unknown option --x`, `missing required option --x`, `option --x needs a value`,
// `option --x expects an integer, got 'abc'`, `option --x must be at least 1, got 0`.
//
// Syntax: `--name value` and `--flag`; `--help` / `-h` prints the help. A repeated option keeps its last
// value.
#pragma once

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <functional>
#include <limits>
#include <memory>
#include <ostream>
#include <sstream>
#include <string>
#include <type_traits>
#include <vector>

#include "forediff/core/error.hpp"

namespace forediff::cli {

// A check on an option's parsed value: throws forediff::Error naming `option` when the value is refused.
template <class T>
using Check = std::function<void(const T& value, const std::string& option)>;

// Integers from `min_value` up.
inline Check<int64_t> at_least(int64_t min_value) {
  return [min_value](const int64_t& v, const std::string& option) {
    FOREDIFF_CHECK(v >= min_value, "option ", option, " must be at least ", min_value, ", got ", v);
  };
}

// Integers from `min_value` to `max_value`, both included.
inline Check<int64_t> in_range(int64_t min_value, int64_t max_value) {
  return [min_value, max_value](const int64_t& v, const std::string& option) {
    FOREDIFF_CHECK(v >= min_value && v <= max_value, "option ", option, " must be from ", min_value, " to ",
                   max_value, ", got ", v);
  };
}

// Numbers in [lo, hi).
inline Check<double> in_half_open_range(double lo, double hi) {
  return [lo, hi](const double& v, const std::string& option) {
    FOREDIFF_CHECK(v >= lo && v < hi, "option ", option, " must be in [", lo, ", ", hi, "), got ", v);
  };
}

namespace detail {

inline int64_t parse_integer(const std::string& text, const std::string& option) {
  char* end = nullptr;
  errno = 0;
  const long long v = std::strtoll(text.c_str(), &end, 10);
  FOREDIFF_CHECK(!text.empty() && end && *end == '\0' && errno != ERANGE, "option ", option,
                 " expects an integer, got '", text, "'");
  return static_cast<int64_t>(v);
}

inline double parse_number(const std::string& text, const std::string& option) {
  char* end = nullptr;
  const double v = std::strtod(text.c_str(), &end);
  FOREDIFF_CHECK(!text.empty() && end && *end == '\0' && std::isfinite(v), "option ", option,
                 " expects a number, got '", text, "'");
  return v;
}

template <class T>
T parse_value(const std::string& text, const std::string& option) {
  if constexpr (std::is_same_v<T, std::string>) {
    (void)option;
    return text;
  } else if constexpr (std::is_same_v<T, int64_t>) {
    return parse_integer(text, option);
  } else {
    static_assert(std::is_same_v<T, double>, "options bind std::string, int64_t, double or (flags) bool");
    return parse_number(text, option);
  }
}

template <class T>
std::string default_text_of(const T& value) {
  if constexpr (std::is_same_v<T, std::string>) {
    return value;
  } else {
    std::ostringstream os;
    os << value;
    return os.str();
  }
}

// Appends `text` to `out` as lines of at most `width` columns, each further line indented by `indent`.
inline void append_wrapped(std::string& out, const std::string& text, size_t first_column, size_t indent,
                           size_t width) {
  size_t column = first_column;
  std::istringstream words(text);
  std::string word;
  bool first = true;
  while (words >> word) {
    if (!first && column + 1 + word.size() > width) {
      out += "\n" + std::string(indent, ' ');
      column = indent;
    } else if (!first) {
      out += ' ';
      ++column;
    }
    out += word;
    column += word.size();
    first = false;
  }
}

}  // namespace detail

class OptionTable {
 public:
  // One row of the table. The setters return the row, so a declaration reads as one statement.
  class Option {
   public:
    // The tool refuses to run without this option.
    Option& required() {
      required_ = true;
      return *this;
    }
    // What the help names as the default, where the bound variable's initial value does not say it
    // (a 0 that means "all threads", a default taken from the checkpoint).
    Option& default_text(std::string text) {
      default_text_ = std::move(text);
      return *this;
    }

   private:
    friend class OptionTable;
    std::string name_, value_name_, help_, default_text_;
    bool required_ = false, seen_ = false;
    std::function<void(const std::string&)> assign_;  // empty for flags
    std::function<void()> set_flag_;
  };

  // `about`: what the tool does, printed under the usage line.
  OptionTable(std::string tool, std::string about) : tool_(std::move(tool)), about_(std::move(about)) {}
  OptionTable(const OptionTable&) = delete;
  OptionTable& operator=(const OptionTable&) = delete;

  const std::string& tool() const { return tool_; }

  // An option with a value, written to `target` once parsed and checked. `name` includes the dashes
  // ("--checkpoint"); `value_name` stands for the value in the help ("POLICY.safetensors").
  template <class T>
  Option& add(const std::string& name, const std::string& value_name, const std::string& help, T& target,
              Check<T> check = nullptr) {
    Option& o = new_row(name, help);
    o.value_name_ = value_name;
    o.default_text_ = detail::default_text_of(target);
    o.assign_ = [&target, check, name](const std::string& text) {
      T value = detail::parse_value<T>(text, name);
      if (check) check(value, name);
      target = std::move(value);
    };
    return o;
  }

  // A switch without a value: sets `target` to true when given.
  Option& flag(const std::string& name, const std::string& help, bool& target) {
    Option& o = new_row(name, help);
    o.set_flag_ = [&target] { target = true; };
    return o;
  }

  // Parses argv into the bound variables. Returns false, after printing the help to `help_out`, when
  // --help or -h is among the arguments; otherwise every argument was an option of the table, every
  // value passed its check and every required option was given.
  bool parse(int argc, const char* const* argv, std::ostream& help_out);

  // The usage line, `about` and one line per option (value, help, default), from the rows.
  std::string help() const;

 private:
  Option& new_row(const std::string& name, const std::string& help) {
    FOREDIFF_CHECK(name.size() > 2 && name.rfind("--", 0) == 0 && name != "--help", tool_, ": option name '", name,
                   "' must be --<name> and not --help");
    for (const auto& o : rows_) FOREDIFF_CHECK(o->name_ != name, tool_, ": option ", name, " is declared twice");
    rows_.push_back(std::make_unique<Option>());
    Option& o = *rows_.back();
    o.name_ = name;
    o.help_ = help;
    return o;
  }

  Option* find(const std::string& name) {
    for (auto& o : rows_)
      if (o->name_ == name) return o.get();
    return nullptr;
  }

  std::string tool_, about_;
  std::vector<std::unique_ptr<Option>> rows_;  // stable addresses: declarations hand out references
};

inline bool OptionTable::parse(int argc, const char* const* argv, std::ostream& help_out) {
  bool help_asked = false;
  for (int i = 1; i < argc; ++i) {
    const std::string arg = argv[i];
    if (arg == "--help" || arg == "-h") {
      help_asked = true;
      continue;
    }
    FOREDIFF_CHECK(arg.rfind("--", 0) == 0, "unexpected argument '", arg, "'");
    Option* o = find(arg);
    FOREDIFF_CHECK(o, "unknown option ", arg);
    if (o->set_flag_) {
      o->set_flag_();
    } else {
      FOREDIFF_CHECK(i + 1 < argc, "option ", arg, " needs a value");
      o->assign_(argv[++i]);
    }
    o->seen_ = true;
  }
  if (help_asked) {
    help_out << help();
    return false;
  }
  for (const auto& o : rows_) FOREDIFF_CHECK(!o->required_ || o->seen_, "missing required option ", o->name_);
  return true;
}

inline std::string OptionTable::help() const {
  constexpr size_t kWidth = 100;
  auto spelled = [](const Option& o) { return o.set_flag_ ? o.name_ : o.name_ + " " + o.value_name_; };
  std::string out = "usage: " + tool_;
  const size_t indent = out.size() + 1;
  // Wrapping must not split "--name VALUE" or "[--name VALUE]": their inner spaces wait as '\x1f'.
  std::string units;
  for (const auto& o : rows_) {
    std::string unit = o->required_ ? spelled(*o) : "[" + spelled(*o) + "]";
    for (char& c : unit) c = c == ' ' ? '\x1f' : c;
    units += " " + unit;
  }
  std::string wrapped;
  detail::append_wrapped(wrapped, units, indent, indent, kWidth);
  for (char& c : wrapped) c = c == '\x1f' ? ' ' : c;
  out += " " + wrapped + "\n";
  std::string about;
  detail::append_wrapped(about, about_, 0, 0, kWidth);
  out += about + "\n\noptions:\n";
  size_t column = 0;
  for (const auto& o : rows_) column = std::max(column, spelled(*o).size());
  column = std::min<size_t>(column, 36) + 4;
  std::vector<std::pair<std::string, std::string>> lines;
  for (const auto& o : rows_) {
    std::string text = o->help_;
    if (o->required_) text += " (required)";
    else if (!o->set_flag_ && !o->default_text_.empty()) text += " (default: " + o->default_text_ + ")";
    lines.emplace_back(spelled(*o), text);
  }
  lines.emplace_back("--help", "print this help and exit");
  for (const auto& [left, text] : lines) {
    std::string line = "  " + left;
    if (line.size() + 2 > column) line += "\n" + std::string(column, ' ');
    else line += std::string(column - line.size(), ' ');
    detail::append_wrapped(line, text, column, column, kWidth);
    out += line + "\n";
  }
  return out;
}

}  // namespace forediff::cli

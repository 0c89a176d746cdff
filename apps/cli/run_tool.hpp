// The tools' entry point and contract. A tool is its Settings struct, a function declaring its options
// into a table bound to the settings, and a function running on them. run_tool parses argv, prints the
// help for --help (exit 0), and turns whatever goes wrong (a bad option, a bad file, any forediff::Error)
// into one line `<tool>: error: <message>` on stderr with exit status 2. Results go to stdout as one JSON
// line (print_json_line).
#pragma once

#include <cstdio>
#include <exception>
#include <iostream>
#include <string>

#include <nlohmann/json.hpp>

#include "cli/options.hpp"

namespace forediff::cli {

// The message as one line: a multi-line error (a load_state_dict report) folds onto it.
inline std::string one_line(std::string message) {
  for (char& c : message)
    if (c == '\n' || c == '\r') c = ' ';
  return message;
}

template <class Settings>
int run_tool(const std::string& tool, const std::string& about, int argc, const char* const* argv,
             void (*declare_options)(OptionTable&, Settings&), int (*run)(const Settings&),
             std::ostream& err = std::cerr) {
  try {
    Settings settings;
    OptionTable options(tool, about);
    declare_options(options, settings);
    if (!options.parse(argc, argv, std::cout)) return 0;
    return run(settings);
  } catch (const std::exception& e) {
    err << tool << ": error: " << one_line(e.what()) << std::endl;
  } catch (...) {
    err << tool << ": error: unknown exception" << std::endl;
  }
  return 2;
}

inline void print_json_line(const nlohmann::json& result) { std::printf("%s\n", result.dump().c_str()); }

}  // namespace forediff::cli

// The command-line tools' shared pieces (apps/cli/): the option table (parsing into bound variables,
// the errors naming the option, the help generated from the rows), the run_tool error contract and
// median; and each tool's option contract run end to end: --help lists every option, an unknown
// option, a missing required option and a bad value each end in one error line and exit status 2.
#include <gtest/gtest.h>

#include <algorithm>
#include <sstream>
#include <string>
#include <utility>
#include <vector>

#include "cli/median.hpp"
#include "cli/options.hpp"
#include "cli/run_tool.hpp"
#include "tool_runner.hpp"

using forediff::cli::OptionTable;

namespace {

struct Bound {
  std::string name;
  int64_t count = 3;
  double ratio = 0.5;
  bool verbose = false;
};

void declare(OptionTable& t, Bound& b) {
  t.add("--name", "NAME", "a required name", b.name).required();
  t.add("--count", "N", "how many", b.count, forediff::cli::at_least(1));
  t.add("--ratio", "R", "a fraction", b.ratio, forediff::cli::in_half_open_range(0, 1));
  t.flag("--verbose", "say more", b.verbose);
}

// Parses `args` (argv[0] added) into a fresh Bound; the error message, or "" when parsing succeeded.
std::string parse(const std::vector<std::string>& args, Bound& b, bool* help = nullptr,
                  std::string* help_text = nullptr) {
  OptionTable t("tool", "Does things.");
  declare(t, b);
  std::vector<const char*> argv{"tool"};
  for (const auto& a : args) argv.push_back(a.c_str());
  std::ostringstream out;
  try {
    const bool run = t.parse(static_cast<int>(argv.size()), argv.data(), out);
    if (help) *help = !run;
    if (help_text) *help_text = out.str();
  } catch (const forediff::Error& e) {
    return e.what();
  }
  return "";
}

TEST(OptionTable, BindsValuesFlagsAndDefaults) {
  Bound b;
  EXPECT_EQ(parse({"--name", "x", "--count", "7", "--verbose"}, b), "");
  EXPECT_EQ(b.name, "x");
  EXPECT_EQ(b.count, 7);
  EXPECT_EQ(b.ratio, 0.5);  // absent: the initial value stays
  EXPECT_TRUE(b.verbose);
  Bound c;
  EXPECT_EQ(parse({"--ratio", "0.25", "--name", "y", "--name", "z"}, c), "");
  EXPECT_EQ(c.ratio, 0.25);
  EXPECT_EQ(c.name, "z");  // a repeated option keeps its last value
  EXPECT_FALSE(c.verbose);
}

TEST(OptionTable, ErrorsNameTheOption) {
  Bound b;
  EXPECT_EQ(parse({"--name", "x", "--bogus", "1"}, b), "unknown option --bogus");
  EXPECT_EQ(parse({"--count", "2"}, b), "missing required option --name");
  EXPECT_EQ(parse({"--name", "x", "--count", "many"}, b), "option --count expects an integer, got 'many'");
  EXPECT_EQ(parse({"--name", "x", "--count", "2.5"}, b), "option --count expects an integer, got '2.5'");
  EXPECT_EQ(parse({"--name", "x", "--count", "99999999999999999999"}, b),
            "option --count expects an integer, got '99999999999999999999'");
  EXPECT_EQ(parse({"--name", "x", "--count", "0"}, b), "option --count must be at least 1, got 0");
  EXPECT_EQ(parse({"--name", "x", "--ratio", "1"}, b), "option --ratio must be in [0, 1), got 1");
  EXPECT_EQ(parse({"--name", "x", "--ratio", "nan"}, b), "option --ratio expects a number, got 'nan'");
  EXPECT_EQ(parse({"--name", "x", "--ratio", ""}, b), "option --ratio expects a number, got ''");
  EXPECT_EQ(parse({"--name"}, b), "option --name needs a value");
  EXPECT_EQ(parse({"--name", "x", "stray"}, b), "unexpected argument 'stray'");
  EXPECT_EQ(parse({"--name", "x", "-v"}, b), "unexpected argument '-v'");
}

TEST(OptionTable, HelpListsEveryRowAndSkipsTheRequiredCheck) {
  Bound b;
  bool help = false;
  std::string text;
  EXPECT_EQ(parse({"--help"}, b, &help, &text), "");
  EXPECT_TRUE(help);
  EXPECT_EQ(text.rfind("usage: tool --name NAME [--count N] [--ratio R] [--verbose]\n", 0), 0u) << text;
  EXPECT_NE(text.find("Does things."), std::string::npos) << text;
  for (const char* line : {"--name NAME", "a required name (required)", "--count N", "how many (default: 3)",
                           "--ratio R", "a fraction (default: 0.5)", "--verbose", "say more", "--help"})
    EXPECT_NE(text.find(line), std::string::npos) << line << "\n" << text;
  EXPECT_EQ(parse({"-h", "--count", "4"}, b, &help), "");
  EXPECT_TRUE(help);
}

TEST(OptionTable, AnOptionIsDeclaredOnce) {
  OptionTable t("tool", "");
  std::string a, c;
  t.add("--a", "A", "first", a);
  EXPECT_THROW(t.add("--a", "A", "again", c), forediff::Error);
  EXPECT_THROW(t.add("a", "A", "no dashes", c), forediff::Error);
  EXPECT_THROW(t.add("--help", "H", "reserved", c), forediff::Error);
}

struct Count {
  int64_t n = 0;
};
void declare_count(OptionTable& t, Count& c) { t.add("--n", "N", "a number", c.n, forediff::cli::at_least(1)); }
int return_count(const Count& c) { return int(c.n); }
int fail_twice_over(const Count&) { forediff::fail("first line\nsecond line"); }

TEST(RunTool, ErrorsAreOneLineAndExitStatusTwo) {
  const char* argv[] = {"forediff-x", "--n", "4"};
  std::ostringstream err;
  EXPECT_EQ(forediff::cli::run_tool("forediff-x", "", 3, argv, declare_count, return_count, err), 4);
  EXPECT_EQ(err.str(), "");
  EXPECT_EQ(forediff::cli::run_tool("forediff-x", "", 3, argv, declare_count, fail_twice_over, err), 2);
  EXPECT_EQ(err.str(), "forediff-x: error: first line second line\n");
  const char* bad[] = {"forediff-x", "--n", "0"};
  std::ostringstream bad_err;
  EXPECT_EQ(forediff::cli::run_tool("forediff-x", "", 3, bad, declare_count, return_count, bad_err), 2);
  EXPECT_EQ(bad_err.str(), "forediff-x: error: option --n must be at least 1, got 0\n");
}

TEST(Median, OddEvenUnsortedAndEmpty) {
  EXPECT_EQ(forediff::cli::median({}), 0.0);
  EXPECT_EQ(forediff::cli::median({4.0}), 4.0);
  EXPECT_EQ(forediff::cli::median({3.0, 1.0, 2.0}), 2.0);
  EXPECT_EQ(forediff::cli::median({4.0, 1.0, 3.0, 2.0}), 2.5);
  EXPECT_EQ(forediff::cli::median({5.0, 5.0, 1.0, 9.0, 7.0, 2.0}), 5.0);
}

// Each tool's options, as docs/training.md, docs/tasks.md and the tools' --help name them.
struct ToolContract {
  std::string tool;
  std::vector<std::string> options;
  std::string first_required;  // what a call without arguments reports missing
  std::string bad_value;       // arguments with a refused value, and the error they give
  std::string bad_value_error;
};

const std::vector<ToolContract> kTools{
    {"forediff-infer",
     {"--checkpoint", "--obs", "--out", "--threads", "--benchmark", "--seed", "--weights"},
     "--checkpoint",
     "--checkpoint c --obs o --out a --threads many",
     "option --threads expects an integer, got 'many'"},
    {"forediff-train",
     {"--config", "--data", "--out", "--resume", "--allreduce-after-backward", "--threads"},
     "--config",
     "--config c --data d --out o --threads 0",
     "option --threads must be from 1 to 1024, got 0"},
    {"forediff-demos",
     {"--task", "--episodes", "--points", "--out", "--seed", "--noise", "--assets", "--experts",
      "--no-frame-records"},
     "--task",
     "--task reach --out o --noise 1.5",
     "option --noise must be in [0, 1), got 1.5"},
    {"forediff-eval",
     {"--checkpoint", "--task", "--episodes", "--seed", "--threads", "--points", "--noise", "--assets",
      "--experts", "--weights", "--success-counting", "--fresh-environments"},
     "--checkpoint",
     "--checkpoint c --task reach --weights int4",
     "option --weights (zoo or a weight type): expected f32, bf16, bf16-amx, int8-amx, bf16-avx512 or int8-vnni, "
     "got 'int4'"},
};

// stderr only, so the one-line contract can be counted.
forediff_test::CommandResult run_stderr(const std::string& tool, const std::string& args) {
  return forediff_test::run_command(forediff_test::tool_path(tool) + " " + args + " 2>&1 >/dev/null");
}

void expect_one_error_line(const forediff_test::CommandResult& r, const std::string& tool, const std::string& message) {
  EXPECT_EQ(r.status, 2) << r.output;
  EXPECT_EQ(r.output, tool + ": error: " + message + "\n");
}

TEST(ToolOptions, HelpListsEveryOption) {
  for (const auto& c : kTools) {
    SCOPED_TRACE(c.tool);
    const auto r = forediff_test::run_command(forediff_test::tool_path(c.tool) + " --help 2>&1");
    ASSERT_EQ(r.status, 0) << r.output;
    EXPECT_EQ(r.output.rfind("usage: " + c.tool + " ", 0), 0u) << r.output;
    std::vector<std::string> listed;  // the options section: one row per option, each starting "  --"
    std::istringstream lines(r.output.substr(r.output.find("\noptions:\n")));
    for (std::string line; std::getline(lines, line);)
      if (line.rfind("  --", 0) == 0) listed.push_back(line.substr(2, line.find(' ', 2) - 2));
    std::vector<std::string> expected = c.options;
    expected.push_back("--help");
    std::sort(listed.begin(), listed.end());
    std::sort(expected.begin(), expected.end());
    EXPECT_EQ(listed, expected) << r.output;
  }
}

TEST(ToolOptions, UnknownOptionMissingOptionAndBadValueExitTwo) {
  for (const auto& c : kTools) {
    SCOPED_TRACE(c.tool);
    expect_one_error_line(run_stderr(c.tool, "--bogus 1"), c.tool, "unknown option --bogus");
    expect_one_error_line(run_stderr(c.tool, ""), c.tool, "missing required option " + c.first_required);
    expect_one_error_line(run_stderr(c.tool, c.bad_value), c.tool, c.bad_value_error);
  }
}

// A thread count outside what the library can start is refused, not wrapped: 2^32 once became 0
// ("all cores") on its way to int, and a value beyond int64 once ran with the default.
TEST(ToolOptions, ThreadCountsOutOfRangeAreRefused) {
  const std::vector<std::pair<std::string, std::string>> tools{{"forediff-infer", "--checkpoint c --obs o --out a"},
                                                               {"forediff-train", "--config c --data d --out o"},
                                                               {"forediff-eval", "--checkpoint c --task reach"}};
  for (const auto& [tool, rest] : tools) {
    SCOPED_TRACE(tool);
    expect_one_error_line(run_stderr(tool, rest + " --threads 4294967296"), tool,
                          "option --threads must be from 1 to 1024, got 4294967296");
    expect_one_error_line(run_stderr(tool, rest + " --threads 99999999999999999999"), tool,
                          "option --threads expects an integer, got '99999999999999999999'");
  }
}

}  // namespace

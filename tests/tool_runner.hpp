// Running the command-line tools from tests: a shell command's exit status and output, and the
// demonstrations -> training -> evaluation run of the tools on one task.
#pragma once

#include <sys/wait.h>

#include <cstdio>
#include <fstream>
#include <string>

#include <nlohmann/json.hpp>

#include "scratch_dir.hpp"

namespace forediff_test {

struct CommandResult {
  int status = -1;  // the exit status; -1 when the command did not exit normally
  std::string output;
};

// Runs `command` with /bin/sh and captures its stdout (add "2>&1" to capture stderr too).
inline CommandResult run_command(const std::string& command) {
  CommandResult r;
  FILE* pipe = popen(command.c_str(), "r");
  if (!pipe) return r;
  char buf[4096];
  while (size_t n = fread(buf, 1, sizeof buf, pipe)) r.output.append(buf, n);
  const int raw = pclose(pipe);
  r.status = WIFEXITED(raw) ? WEXITSTATUS(raw) : -1;
  return r;
}

// Runs `command` with /bin/sh and captures its stdout and stderr together.
inline CommandResult run_with_stderr(const std::string& command) { return run_command(command + " 2>&1"); }

// The path of the built tool `name` ("forediff-infer").
inline std::string tool_path(const std::string& name) { return std::string(FOREDIFF_TOOLS_DIR) + "/" + name; }

// Whether a tool refused a task because it was built without `component` ("MetaWorld", "Adroit"): the
// reason a test skips.
inline bool built_without(const CommandResult& r, const std::string& component) {
  return r.status == 2 && r.output.find("needs the " + component + " component") != std::string::npos;
}

// The last JSON object a tool printed (its summary line).
inline nlohmann::json last_json(const CommandResult& r) {
  const size_t at = r.output.rfind('{');
  return nlohmann::json::parse(at == std::string::npos ? std::string("null") : r.output.substr(at));
}

// forediff-demos, forediff-train and forediff-eval on one task, in a scratch folder of their own (removed
// with the object): demos() writes store(), train() trains on it into run_dir(), eval() evaluates the
// run's checkpoint. Each runs on one thread and returns the tool's status and output (stderr included).
// A test source that uses it depends on those three tools (tests/CMakeLists.txt).
class ToolPipeline {
 public:
  ToolPipeline(const std::string& tag, std::string assets) : dir_(tag), assets_(std::move(assets)) {}

  // forediff-demos <args> --out store() --assets <assets>.
  CommandResult demos(const std::string& args) const {
    return run_with_stderr(tool_path("forediff-demos") + " " + args + " --out " + store() + " --assets " +
                           assets_);
  }
  // forediff-train on store() with `config` (the training config's JSON text) into run_dir().
  CommandResult train(const std::string& config) const {
    const std::string path = dir_ / "train.json";
    std::ofstream(path) << config;
    return run_with_stderr(tool_path("forediff-train") + " --config " + path + " --data " + store() +
                           " --out " + run_dir() + " --threads 1");
  }
  // The forediff-eval command line of the trained checkpoint with `args`, to run as it is or extended.
  std::string eval_command(const std::string& args) const {
    return tool_path("forediff-eval") + " --checkpoint " + run_dir() + "/checkpoint.safetensors " + args +
           " --threads 1 --assets " + assets_;
  }
  CommandResult eval(const std::string& args) const { return run_with_stderr(eval_command(args)); }

  std::string store() const { return dir_ / "demos.zarr"; }
  std::string run_dir() const { return dir_ / "run"; }

 private:
  ScratchDir dir_;
  std::string assets_;
};

}  // namespace forediff_test

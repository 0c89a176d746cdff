// Running the command-line tools from tests: a shell command's exit status and output.
#pragma once

#include <sys/wait.h>

#include <cstdio>
#include <string>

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

}  // namespace forediff_test

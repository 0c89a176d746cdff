// forediff-train end to end: configuration errors follow the tools' contract (one line, exit status 2),
// and the program's own SIGINT handler stops a run between steps with a resumable state (exit status
// 130) that --resume then continues.
#include <fcntl.h>
#include <sys/wait.h>
#include <unistd.h>

#include <gtest/gtest.h>

#include <algorithm>
#include <chrono>
#include <csignal>
#include <filesystem>
#include <fstream>
#include <string>
#include <thread>

#include <nlohmann/json.hpp>

#include "forediff/io/safetensors.hpp"
#include "scratch_dir.hpp"
#include "synthetic_dataset.hpp"
#include "tool_runner.hpp"

namespace fs = std::filesystem;

namespace {

nlohmann::json small_config(int64_t max_steps) {
  return {{"policy", forediff_test::tiny_policy("dp3")},
          {"training",
           {{"seed", 1},
            {"batch_size", 16},
            {"num_epochs", 100000},
            {"max_steps", max_steps},
            {"val_ratio", 0.25},
            {"checkpoint_every_epochs", 100000},
            {"val_every_epochs", 100000}}},
          {"data", {{"num_points", 16}}}};
}

std::string write_config(const forediff_test::ScratchDir& dir, const std::string& name, const nlohmann::json& j) {
  const std::string path = dir / name;
  std::ofstream(path) << j.dump();
  return path;
}

size_t count_lines(const std::string& path) {
  std::ifstream in(path);
  size_t n = 0;
  for (std::string line; std::getline(in, line);) ++n;
  return n;
}

const std::string kTool = forediff_test::tool_path("forediff-train");

// Starts forediff-train in the background (stdout and stderr into `output`) and returns its pid once
// training has started, i.e. the log holds `log_lines` lines (or after five minutes); -1 if fork fails.
pid_t start_training(const std::string& config, const std::string& data, const std::string& run,
                     const std::string& output, size_t log_lines) {
  const pid_t pid = fork();
  if (pid == 0) {
    const int fd = ::open(output.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    ::dup2(fd, STDOUT_FILENO);
    ::dup2(fd, STDERR_FILENO);
    ::execl(kTool.c_str(), kTool.c_str(), "--config", config.c_str(), "--data", data.c_str(), "--out", run.c_str(),
            "--threads", "1", static_cast<char*>(nullptr));
    ::_exit(127);
  }
  if (pid < 0) return pid;
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::minutes(5);
  while (count_lines(run + "/log.jsonl") < log_lines && std::chrono::steady_clock::now() < deadline)
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  return pid;
}

TEST(TrainCli, ConfigurationErrorsAreOneLine) {
  const forediff_test::ScratchDir dir("cli_train_config");
  forediff_test::write_circle_dataset(dir / "data.zarr", 4, 24);
  const std::string args = " --data " + (dir / "data.zarr") + " --out " + (dir / "run") + " 2>&1 >/dev/null";
  const std::string unknown_key = write_config(dir, "unknown.json", {{"trainig", nlohmann::json::object()}});
  auto r = forediff_test::run_command(kTool + " --config " + unknown_key + args);
  EXPECT_EQ(r.status, 2) << r.output;
  EXPECT_EQ(r.output.rfind("forediff-train: error: training config: trainig: unknown key", 0), 0u) << r.output;
  EXPECT_EQ(std::count(r.output.begin(), r.output.end(), '\n'), 1) << r.output;
  { std::ofstream(dir / "broken.json") << "{\"training\": {\n"; }
  r = forediff_test::run_command(kTool + " --config " + (dir / "broken.json") + args);
  EXPECT_EQ(r.status, 2) << r.output;
  EXPECT_EQ(r.output.rfind("forediff-train: error: option --config: read_json_file: '" + (dir / "broken.json") +
                               "': invalid JSON",
                           0),
            0u)
      << r.output;
  EXPECT_EQ(std::count(r.output.begin(), r.output.end(), '\n'), 1) << r.output;
  r = forediff_test::run_command(kTool + " --config " + (dir / "absent.json") + args);
  EXPECT_EQ(r.status, 2) << r.output;
  EXPECT_NE(r.output.find("option --config: read_json_file: cannot open '" + (dir / "absent.json") + "'"),
            std::string::npos)
      << r.output;
}

// A config nested 100000 deep (a few hundred KB) is refused while it is parsed; its error message once
// printed the value recursively and overflowed the stack.
TEST(TrainCli, DeeplyNestedConfigIsRefused) {
  const forediff_test::ScratchDir dir("cli_train_deep");
  forediff_test::write_circle_dataset(dir / "data.zarr", 4, 24);
  { std::ofstream(dir / "deep.json") << "{\"training\": {\"lr\": " << std::string(100000, '[') << std::string(100000, ']') << "}}"; }
  const auto r = forediff_test::run_command(kTool + " --config " + (dir / "deep.json") + " --data " + (dir / "data.zarr") +
                                            " --out " + (dir / "run") + " 2>&1 >/dev/null");
  EXPECT_EQ(r.status, 2) << r.output;
  EXPECT_NE(r.output.find("nested deeper than"), std::string::npos) << r.output;
}

// One trainer per run folder: a second one on the same --out is refused, naming the first, and the
// folder is free again once the first has exited (here by SIGKILL, which no handler sees).
TEST(TrainCli, ASecondTrainerOnTheSameRunFolderIsRefused) {
  const forediff_test::ScratchDir dir("cli_train_lock");
  const std::string data = dir / "data.zarr", run = dir / "run";
  forediff_test::write_circle_dataset(data, 4, 24);
  const std::string long_run = write_config(dir, "long.json", small_config(1000000));
  const pid_t pid = start_training(long_run, data, run, dir / "first.txt", 2);
  ASSERT_GE(pid, 0);
  nlohmann::json other = small_config(5);
  other["training"]["seed"] = 2;
  const std::string second = write_config(dir, "second.json", other);
  const auto refused = forediff_test::run_command(kTool + " --config " + second + " --data " + data + " --out " + run +
                                                  " --threads 1 2>&1 >/dev/null");
  EXPECT_EQ(refused.status, 2) << refused.output;
  EXPECT_NE(refused.output.find("is in use by another process (train pid " + std::to_string(pid)), std::string::npos)
      << refused.output;
  ASSERT_EQ(::kill(pid, SIGKILL), 0);
  int raw = 0;
  ASSERT_EQ(::waitpid(pid, &raw, 0), pid);
  const auto after = forediff_test::run_command(kTool + " --config " + second + " --data " + data + " --out " + run +
                                                " --threads 1 2>&1");
  EXPECT_EQ(after.status, 0) << after.output;
}

TEST(TrainCli, SigintSavesAResumableStateAndResumeFinishes) {
  const forediff_test::ScratchDir dir("cli_train_sigint");
  const std::string data = dir / "data.zarr", run = dir / "run", output = dir / "train.txt";
  forediff_test::write_circle_dataset(data, 4, 24);
  const std::string long_run = write_config(dir, "long.json", small_config(1000000));
  const pid_t pid = start_training(long_run, data, run, output, 3);
  ASSERT_GE(pid, 0);
  ASSERT_EQ(::kill(pid, SIGINT), 0);
  int raw = 0;
  ASSERT_EQ(::waitpid(pid, &raw, 0), pid);
  std::ifstream printed(output);
  const std::string text((std::istreambuf_iterator<char>(printed)), std::istreambuf_iterator<char>());
  ASSERT_TRUE(WIFEXITED(raw)) << text;
  EXPECT_EQ(WEXITSTATUS(raw), 130) << text;
  EXPECT_NE(text.find("interrupted at step "), std::string::npos) << text;
  const forediff::SafetensorsFile state = forediff::SafetensorsFile::read(run + "/resume.safetensors");
  const int64_t saved_step = state.get<int64_t>("counter.step").data()[0];
  EXPECT_GE(saved_step, 3);
  EXPECT_NE(text.find("interrupted at step " + std::to_string(saved_step) + ";"), std::string::npos) << text;

  // The same policy, a run now capped two steps further: --resume continues from the saved step.
  const std::string short_run = write_config(dir, "short.json", small_config(saved_step + 2));
  const auto resumed = forediff_test::run_command(kTool + " --config " + short_run + " --data " + data + " --out " +
                                                  run + " --threads 1 --resume 2>&1");
  EXPECT_EQ(resumed.status, 0) << resumed.output;
  EXPECT_NE(resumed.output.find("finished: " + std::to_string(saved_step + 2) + " steps"), std::string::npos)
      << resumed.output;
  std::ifstream log(run + "/log.jsonl");
  int64_t last_step = -1, lines = 0;
  for (std::string line; std::getline(log, line); ++lines) {
    const auto j = nlohmann::json::parse(line);
    if (j.contains("loss")) {
      EXPECT_EQ(j["step"].get<int64_t>(), last_step + 1) << "the log reads as one run: " << line;
      last_step = j["step"];
    }
  }
  EXPECT_EQ(last_step, saved_step + 1);
}

}  // namespace

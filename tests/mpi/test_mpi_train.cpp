// forediff-train as an MPI job (mpirun -n K): with training.reduction_groups the run does not depend on
// K: 2 and 4 ranks write checkpoints and resume states bitwise identical to one plain process's, whether
// the gradient is summed during the last backward pass or after it, and a run resumed with another K
// continues bit for bit. A failing rank ends the job and leaves the last checkpoint whole; Ctrl-C on
// mpirun stops every rank with a resumable state; a process count that is not a power of two, or several
// ranks without reduction groups, are refused with the reason.
#include <sys/wait.h>
#include <unistd.h>

#include <gtest/gtest.h>

#include <chrono>
#include <csignal>
#include <cstdlib>
#include <fstream>
#include <iterator>
#include <string>
#include <thread>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/io/safetensors.hpp"
#include "scratch_dir.hpp"
#include "synthetic_dataset.hpp"
#include "tool_runner.hpp"

namespace {

const std::string kTool = forediff_test::tool_path("forediff-train");

// The launcher with what it needs here: Open MPI refuses root (CI's user) without the two variables and
// more ranks than cores without --oversubscribe.
std::string mpirun(int ranks) {
  static const std::string version =
      forediff_test::run_command(std::string(FOREDIFF_MPIEXEC) + " --version 2>&1").output;
  static const bool open_mpi =
      version.find("Open MPI") != std::string::npos || version.find("OpenRTE") != std::string::npos;
  return "OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 " + std::string(FOREDIFF_MPIEXEC) +
         (open_mpi ? " --oversubscribe" : "") + " -n " + std::to_string(ranks) + " ";
}

nlohmann::json config(const std::string& policy, int64_t max_steps) {
  return {{"policy", forediff_test::tiny_policy(policy)},
          {"training",
           {{"seed", 5},
            {"batch_size", 12},
            {"num_epochs", 1000},
            {"max_steps", max_steps},
            {"lr", 1e-3},
            {"lr_scheduler", "constant"},
            {"lr_warmup_steps", 2},
            {"grad_clip_norm", 1.0},
            {"reduction_groups", 4},
            {"val_ratio", 0.25},
            {"checkpoint_every_epochs", 1000},
            {"val_every_epochs", 1000}}},
          {"data", {{"num_points", 16}}}};
}

std::string write_config(const forediff_test::ScratchDir& dir, const std::string& name,
                         const nlohmann::json& j) {
  const std::string path = dir / name;
  std::ofstream(path) << j.dump();
  return path;
}

std::string file_bytes(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  EXPECT_TRUE(in.good()) << path;
  return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}

// The log's training lines without the timings, which alone may differ between runs.
std::vector<nlohmann::json> training_lines(const std::string& path) {
  std::vector<nlohmann::json> out;
  std::ifstream in(path);
  for (std::string line; std::getline(in, line);) {
    nlohmann::json j = nlohmann::json::parse(line);
    if (!j.contains("loss")) continue;
    EXPECT_TRUE(j.contains("allreduce_seconds") && j.contains("step_seconds")) << line;
    j.erase("allreduce_seconds");
    j.erase("step_seconds");
    out.push_back(j);
  }
  return out;
}

std::string train_args(const std::string& cfg, const std::string& data, const std::string& run) {
  return kTool + " --config " + cfg + " --data " + data + " --out " + run + " --threads 1";
}

void expect_same_run(const std::string& a, const std::string& b) {
  EXPECT_EQ(file_bytes(a + "/checkpoint.safetensors"), file_bytes(b + "/checkpoint.safetensors"))
      << a << " vs " << b;
  EXPECT_EQ(file_bytes(a + "/resume.safetensors"), file_bytes(b + "/resume.safetensors")) << a << " vs " << b;
  EXPECT_EQ(training_lines(a + "/log.jsonl"), training_lines(b + "/log.jsonl")) << a << " vs " << b;
}

TEST(MpiTrain, TwoAndFourRanksMatchOneProcessBitwise) {
  const forediff_test::ScratchDir dir("mpi_train_k");
  const std::string data = dir / "data.zarr";
  forediff_test::write_circle_dataset(data, 4, 24);
  // 54 training windows in batches of 12: the epoch's last batch (6) splits 2, 2, 1, 1 over the groups.
  const std::string cfg = write_config(dir, "train.json", config("dp3", 7));
  const auto alone = forediff_test::run_command(train_args(cfg, data, dir / "alone") + " 2>&1");
  ASSERT_EQ(alone.status, 0) << alone.output;
  for (int k : {2, 4}) {
    const std::string run = dir / ("k" + std::to_string(k));
    const auto r = forediff_test::run_command(mpirun(k) + train_args(cfg, data, run) + " 2>&1");
    ASSERT_EQ(r.status, 0) << r.output;
    EXPECT_NE(r.output.find("finished: 7 steps"), std::string::npos) << r.output;
    expect_same_run(dir / "alone", run);
  }
}

// The gradient summed while the last group's backward pass runs (the default) against summed after it
// (--allreduce-after-backward), on 2 and 4 ranks: the same files. Batches of 13 leave a last batch of 2,
// whose groups 1 and 3 are empty (ranks whose last group has no backward pass).
TEST(MpiTrain, OverlappedAllreduceMatchesTheOneAfterBackwardBitwise) {
  const forediff_test::ScratchDir dir("mpi_train_overlap");
  const std::string data = dir / "data.zarr";
  forediff_test::write_circle_dataset(data, 4, 24);
  nlohmann::json j = config("foresight", 5);
  j["training"]["batch_size"] = 13;
  const std::string cfg = write_config(dir, "train.json", j);
  const auto alone = forediff_test::run_command(train_args(cfg, data, dir / "alone") + " 2>&1");
  ASSERT_EQ(alone.status, 0) << alone.output;
  for (int k : {2, 4}) {
    const std::string overlapped = dir / ("overlapped" + std::to_string(k)),
                      after = dir / ("after" + std::to_string(k));
    auto r = forediff_test::run_command(mpirun(k) + train_args(cfg, data, overlapped) + " 2>&1");
    ASSERT_EQ(r.status, 0) << r.output;
    r = forediff_test::run_command(mpirun(k) + train_args(cfg, data, after) +
                                   " --allreduce-after-backward 2>&1");
    ASSERT_EQ(r.status, 0) << r.output;
    EXPECT_NE(r.output.find("finished: 5 steps"), std::string::npos) << r.output;
    expect_same_run(overlapped, after);
    expect_same_run(dir / "alone", overlapped);
  }
}

// A ForeDiffusion run (foresight loss, EMA) of 6 steps on 4 ranks against 3 steps on 2 ranks resumed for
// 3 more on 4, and 3 steps in one process resumed on 2 ranks.
TEST(MpiTrain, ResumeWithAnotherRankCountContinuesBitwise) {
  const forediff_test::ScratchDir dir("mpi_train_resume");
  const std::string data = dir / "data.zarr";
  forediff_test::write_circle_dataset(data, 4, 24);
  const std::string full = write_config(dir, "full.json", config("foresight", 6));
  const std::string half = write_config(dir, "half.json", config("foresight", 3));
  auto r = forediff_test::run_command(mpirun(4) + train_args(full, data, dir / "straight") + " 2>&1");
  ASSERT_EQ(r.status, 0) << r.output;
  r = forediff_test::run_command(mpirun(2) + train_args(half, data, dir / "resumed") + " 2>&1");
  ASSERT_EQ(r.status, 0) << r.output;
  r = forediff_test::run_command(mpirun(4) + train_args(full, data, dir / "resumed") + " --resume 2>&1");
  ASSERT_EQ(r.status, 0) << r.output;
  EXPECT_NE(r.output.find("finished: 6 steps"), std::string::npos) << r.output;
  expect_same_run(dir / "straight", dir / "resumed");
  r = forediff_test::run_command(train_args(half, data, dir / "from_one") + " 2>&1");
  ASSERT_EQ(r.status, 0) << r.output;
  r = forediff_test::run_command(mpirun(2) + train_args(full, data, dir / "from_one") + " --resume 2>&1");
  ASSERT_EQ(r.status, 0) << r.output;
  expect_same_run(dir / "straight", dir / "from_one");
}

// Rank 1 cannot read its dataset while resuming: the job ends with the error, and the run folder keeps the
// checkpoint and resume state of the last good run.
TEST(MpiTrain, AFailingRankEndsTheJobAndKeepsTheLastCheckpoint) {
  const forediff_test::ScratchDir dir("mpi_train_fail");
  const std::string data = dir / "data.zarr", run = dir / "run";
  forediff_test::write_circle_dataset(data, 4, 24);
  const std::string cfg = write_config(dir, "train.json", config("dp3", 2));
  auto r = forediff_test::run_command(mpirun(2) + train_args(cfg, data, run) + " 2>&1");
  ASSERT_EQ(r.status, 0) << r.output;
  const std::string checkpoint = file_bytes(run + "/checkpoint.safetensors");
  const std::string resume = file_bytes(run + "/resume.safetensors");
  const std::string longer = write_config(dir, "longer.json", config("dp3", 4));
  r = forediff_test::run_command(mpirun(1) + train_args(longer, data, run) + " --resume : -n 1 " +
                                 train_args(longer, dir / "absent.zarr", run) + " --resume 2>&1");
  EXPECT_NE(r.status, 0) << r.output;
  EXPECT_NE(r.output.find("forediff-train: error: "), std::string::npos) << r.output;
  EXPECT_NE(r.output.find("absent.zarr"), std::string::npos) << r.output;
  EXPECT_EQ(file_bytes(run + "/checkpoint.safetensors"), checkpoint);
  EXPECT_EQ(file_bytes(run + "/resume.safetensors"), resume);
}

size_t count_lines(const std::string& path) {
  std::ifstream in(path);
  size_t n = 0;
  for (std::string line; std::getline(in, line);) ++n;
  return n;
}

// SIGINT to mpirun (what Ctrl-C sends it) reaches every rank; they stop at the same step, rank 0 saves the
// resumable state, and a resume on another rank count finishes.
TEST(MpiTrain, SigintOnMpirunStopsEveryRankWithAResumableState) {
  const forediff_test::ScratchDir dir("mpi_train_sigint");
  const std::string data = dir / "data.zarr", run = dir / "run", output = dir / "train.txt";
  forediff_test::write_circle_dataset(data, 4, 24);
  const std::string long_run = write_config(dir, "long.json", config("dp3", 1000000));
  const std::string command =
      "exec env " + mpirun(2) + train_args(long_run, data, run) + " >" + output + " 2>&1";
  const pid_t pid = fork();
  if (pid == 0) {
    ::execl("/bin/sh", "sh", "-c", command.c_str(), static_cast<char*>(nullptr));
    ::_exit(127);
  }
  ASSERT_GE(pid, 0);
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::minutes(3);
  int raw = 0;
  while (count_lines(run + "/log.jsonl") < 3 && std::chrono::steady_clock::now() < deadline) {
    ASSERT_EQ(::waitpid(pid, &raw, WNOHANG), 0)
        << "mpirun ended before training started: " << file_bytes(output);
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  ASSERT_EQ(::kill(pid, SIGINT), 0);
  ASSERT_EQ(::waitpid(pid, &raw, 0), pid);
  const std::string text = file_bytes(output);
  EXPECT_NE(text.find("interrupted at step "), std::string::npos) << text;
  const forediff::SafetensorsFile state = forediff::SafetensorsFile::read(run + "/resume.safetensors");
  const int64_t saved_step = state.get<int64_t>("counter.step").data()[0];
  EXPECT_GE(saved_step, 3);
  const std::string short_run = write_config(dir, "short.json", config("dp3", saved_step + 2));
  const auto resumed =
      forediff_test::run_command(mpirun(4) + train_args(short_run, data, run) + " --resume 2>&1");
  EXPECT_EQ(resumed.status, 0) << resumed.output;
  EXPECT_NE(resumed.output.find("finished: " + std::to_string(saved_step + 2) + " steps"), std::string::npos)
      << resumed.output;
}

TEST(MpiTrain, RefusesWhatCannotBeDeterministic) {
  const forediff_test::ScratchDir dir("mpi_train_refused");
  const std::string data = dir / "data.zarr";
  forediff_test::write_circle_dataset(data, 4, 24);
  const std::string cfg = write_config(dir, "train.json", config("dp3", 2));
  auto r = forediff_test::run_command(mpirun(3) + train_args(cfg, data, dir / "three") + " 2>&1");
  EXPECT_NE(r.status, 0) << r.output;
  EXPECT_NE(r.output.find("3 processes; the deterministic reduction needs a power of two"), std::string::npos)
      << r.output;
  nlohmann::json ungrouped = config("dp3", 2);
  ungrouped["training"].erase("reduction_groups");
  const std::string plain = write_config(dir, "plain.json", ungrouped);
  r = forediff_test::run_command(mpirun(2) + train_args(plain, data, dir / "plain") + " 2>&1");
  EXPECT_NE(r.status, 0) << r.output;
  EXPECT_NE(r.output.find("2 processes need training.reduction_groups"), std::string::npos) << r.output;
  nlohmann::json few = config("dp3", 2);
  few["training"]["reduction_groups"] = 2;
  const std::string two_groups = write_config(dir, "two_groups.json", few);
  r = forediff_test::run_command(mpirun(4) + train_args(two_groups, data, dir / "few") + " 2>&1");
  EXPECT_NE(r.status, 0) << r.output;
  EXPECT_NE(r.output.find("4 processes for training.reduction_groups 2"), std::string::npos) << r.output;
}

}  // namespace

// forediff-demos: runs a built-in (or registered) task's scripted expert and writes the successful
// episodes as a DP3 zarr dataset (data/point_cloud, data/state, data/action, meta/episode_ends; for
// MetaWorld tasks also data/img, data/depth and data/full_state, as DP3's script writes them).
// Prints one JSON line; errors follow the tools' contract (cli/run_tool.hpp).
#include <chrono>
#include <string>

#include <nlohmann/json.hpp>

#include "cli/run_tool.hpp"
#include "cli/task_setup.hpp"
#include "forediff/envs/rollout.hpp"

namespace {

const char* kAbout =
    "Runs the task's scripted expert from reset seeds S, S+1, ... and keeps the first N episodes it solves, "
    "with P-point clouds (xyz + rgb). MetaWorld stores also hold DP3's data/img (uint8 [T, 128, 128, 3]), "
    "data/depth and data/full_state (39 values).";

struct Settings {
  forediff::cli::TaskSelection task;
  std::string out;
  int64_t episodes = 10, points = 1024, seed = 0;
  bool no_frame_records = false;
};

void declare_options(forediff::cli::OptionTable& options, Settings& s) {
  forediff::cli::add_task_options(options, s.task);
  options.add("--episodes", "N", "solved episodes to keep", s.episodes, forediff::cli::at_least(1));
  options.add("--points", "P", "points per cloud", s.points, forediff::cli::at_least(1));
  options.add("--out", "DATA.zarr", "zarr store to write", s.out).required();
  options.add("--seed", "S", "reset seed of the first attempt", s.seed, forediff::cli::at_least(0));
  options.flag("--no-frame-records",
               "leave out MetaWorld's data/img, data/depth and data/full_state (smaller stores; DP3's training reads "
               "none of them)",
               s.no_frame_records);
}

int run(const Settings& s) {
  forediff::cli::prepare_task(s.task);  // unknown task names fail before any work
  const auto t0 = std::chrono::steady_clock::now();
  const forediff::DemoSet d = forediff::collect_demonstrations(s.task.task, s.episodes, s.points, uint64_t(s.seed),
                                                                 s.task.noise_std, !s.no_frame_records);
  forediff::write_dp3_zarr(s.out, d,
                           nlohmann::json{{"task", s.task.task},
                                          {"seed", s.seed},
                                          {"num_points", s.points},
                                          {"noise_std", s.task.noise_std},
                                          {"generator", "forediff-demos"}});
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  const nlohmann::json j{
      {"task", s.task.task},    {"episodes", int64_t(d.episode_ends.size())},
      {"attempts", d.attempts}, {"expert_success_rate", double(d.episode_ends.size()) / double(d.attempts)},
      {"frames", d.frames()},   {"mean_episode_length", double(d.frames()) / double(d.episode_ends.size())},
      {"points", s.points},     {"out", s.out},
      {"seconds", seconds}};
  forediff::cli::print_json_line(j);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  return forediff::cli::run_tool("forediff-demos", kAbout, argc, argv, declare_options, run);
}

// forediff-demos: runs a built-in (or registered) task's scripted expert and writes the successful
// episodes as a DP3 zarr dataset (data/point_cloud, data/state, data/action, meta/episode_ends; for
// MetaWorld tasks also data/img, data/depth and data/full_state, as DP3's script writes them).
// Prints one JSON line; any problem: one line on stderr, exit status 2.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <string>

#include <nlohmann/json.hpp>

#include "cli/options.hpp"
#include "cli/task_setup.hpp"
#include "forediff/envs/rollout.hpp"

namespace {

const char* kUsage =
    "usage: forediff-demos --task T --episodes N --points P --out DATA.zarr [--seed S] [--noise STD]\n"
    "                      [--assets METAWORLD_ASSETS_DIR] [--no-frame-records]\n"
    "Runs the task's scripted expert from reset seeds S, S+1, ... (default 0) and keeps the first N "
    "episodes\n"
    "it solves, with P-point clouds (xyz + rgb). --noise adds Gaussian noise (metres) to cloud xyz.\n"
    "MetaWorld stores also hold DP3's data/img (uint8 [T, 128, 128, 3]), data/depth and data/full_state\n"
    "(39 values); --no-frame-records leaves them out (smaller stores; DP3's training reads none of them).\n"
    "Tasks: reach push pick-place pick-place-shelf push-wall stack peg-insert, and metaworld/<name> (MetaWorld\n"
    "on MuJoCo; scenes from --assets or $FOREDIFF_METAWORLD_ASSETS, the metaworld/envs/assets_v2 folder).\n";

int run(int argc, char** argv) {
  forediff::cli::Args args(argc, argv, {"task", "episodes", "points", "out", "seed", "noise", "assets"},
                           {"no-frame-records"});
  if (args.help()) {
    std::fputs(kUsage, stdout);
    return 0;
  }
  const std::string task = args.required("task"), out = args.required("out");
  const long long episodes = args.get_int("episodes", 10, 1);
  const long long points = args.get_int("points", 1024, 1);
  const long long seed = args.get_int("seed", 0, 0);
  double noise = 0;
  if (args.has("noise")) {
    const std::string v = args.get("noise", "0");
    char* end = nullptr;
    noise = std::strtod(v.c_str(), &end);
    FOREDIFF_CHECK(!v.empty() && end && *end == '\0' && noise >= 0 && noise < 1,
                   "option --noise expects a number in [0, 1), got '", v, "'");
  }
  forediff::cli::prepare_task(task, args.get("assets", ""));  // unknown task names fail before any work
  const auto t0 = std::chrono::steady_clock::now();
  const forediff::DemoSet d = forediff::collect_demonstrations(task, episodes, points, uint64_t(seed), noise,
                                                                 !args.flag("no-frame-records"));
  forediff::write_dp3_zarr(out, d,
                           nlohmann::json{{"task", task},
                                          {"seed", seed},
                                          {"num_points", points},
                                          {"noise_std", noise},
                                          {"generator", "forediff-demos"}});
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  const nlohmann::json j{
      {"task", task},           {"episodes", int64_t(d.episode_ends.size())},
      {"attempts", d.attempts}, {"expert_success_rate", double(d.episode_ends.size()) / double(d.attempts)},
      {"frames", d.frames()},   {"mean_episode_length", double(d.frames()) / double(d.episode_ends.size())},
      {"points", points},       {"out", out},
      {"seconds", seconds}};
  std::printf("%s\n", j.dump().c_str());
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  try {
    return run(argc, argv);
  } catch (const std::exception& e) {
    std::string msg = e.what();
    std::replace(msg.begin(), msg.end(), '\n', ' ');
    std::fprintf(stderr, "forediff-demos: error: %s\n", msg.c_str());
    return 2;
  }
}

// forediff-eval: closed-loop evaluation of a policy checkpoint on a built-in (or registered) task, as
// DP3's MultiStepWrapper runs it (n_obs_steps observations stacked, n_action_steps executed per call),
// all episodes batched into one predict_action call per round. Prints one JSON line; any problem: one
// line on stderr, exit status 2.
#include <algorithm>
#include <cstdio>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "cli/options.hpp"
#include "cli/task_setup.hpp"
#include "forediff/infer/plan.hpp"
#include "forediff/envs/rollout.hpp"
#include "forediff/models/checkpoint.hpp"

namespace {

const char* kUsage =
    "usage: forediff-eval --checkpoint POLICY.safetensors --task T --episodes N --seed S [--threads N]\n"
    "                     [--points P] [--noise STD] [--assets METAWORLD_ASSETS_DIR]\n"
    "                     [--weights f32|bf16|bf16-amx|int8-amx|zoo]\n"
    "Episode i resets with seed S + i. Clouds have the number of points the checkpoint's metadata names\n"
    "(num_points, or data.num_points of an embedded training config), else --points (default 512).\n"
    "All running episodes share one predict_action call; --weights f32 (the default), bf16, bf16-amx or\n"
    "int8-amx runs the planned inference path (docs/performance.md), zoo the ordinary module forward.\n";

double median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

// The cloud size the policy was trained with, where the checkpoint records it.
// Rows [0, B) of t followed by copies of row B-1, to `batch` rows (an undefined tensor stays undefined).
forediff::Tensor<float> pad_batch(const forediff::Tensor<float>& t, int64_t batch) {
  if (!t.defined()) return t;
  forediff::Shape shape = t.shape();
  const int64_t b = shape[0];
  shape[0] = batch;
  forediff::Tensor<float> out(shape);
  out.narrow(0, 0, b).copy_(t);
  for (int64_t i = b; i < batch; ++i) out.narrow(0, i, 1).copy_(t.narrow(0, b - 1, 1));
  return out;
}

long long checkpoint_num_points(const forediff::SafetensorsFile& f) {
  const auto& meta = f.metadata();
  auto as_int = [](const nlohmann::json& v) -> long long {
    return v.is_number_integer() ? v.get<long long>() : 0;
  };
  if (auto it = meta.find("num_points"); it != meta.end()) {
    const auto j = nlohmann::json::parse(it->second, nullptr, false);
    if (as_int(j) > 0) return as_int(j);
  }
  for (const auto& [key, value] : meta) {
    const auto j = nlohmann::json::parse(value, nullptr, false);
    if (j.is_object() && j.contains("data") && j["data"].is_object() && j["data"].contains("num_points") &&
        as_int(j["data"]["num_points"]) > 0)
      return as_int(j["data"]["num_points"]);
  }
  return 0;
}

int run(int argc, char** argv) {
  forediff::cli::Args args(argc, argv,
                           {"checkpoint", "task", "episodes", "seed", "threads", "points", "noise", "assets", "weights"}, {});
  if (args.help()) {
    std::fputs(kUsage, stdout);
    return 0;
  }
  const std::string checkpoint = args.required("checkpoint"), task = args.required("task");
  const long long episodes = args.get_int("episodes", 20, 1);
  const long long seed = args.get_int("seed", 0, 0);
  const long long threads = args.get_int("threads", 0, 1);
  double noise = 0;
  if (args.has("noise")) {
    const std::string v = args.get("noise", "0");
    char* end = nullptr;
    noise = std::strtod(v.c_str(), &end);
    FOREDIFF_CHECK(!v.empty() && end && *end == '\0' && noise >= 0 && noise < 1,
                   "option --noise expects a number in [0, 1), got '", v, "'");
  }
  if (threads > 0) forediff::set_num_threads(int(threads));
  forediff::cli::prepare_task(task, args.get("assets", ""));

  const auto file = forediff::SafetensorsFile::read(checkpoint);
  auto loaded = forediff::load_policy_checkpoint<float>(file);
  const auto& policy = *loaded.policy;
  const auto& cfg = policy.config();
  forediff::EvalOptions o;
  o.episodes = episodes;
  o.seed = uint64_t(seed);
  o.noise_std = noise;
  const long long from_file = checkpoint_num_points(file);
  o.num_points = from_file > 0 ? from_file : args.get_int("points", 512, 1);
  o.cloud_channels = policy.point_cloud_channels();
  FOREDIFF_CHECK(o.cloud_channels == 3 || o.cloud_channels == 6, checkpoint, ": the point-cloud normaliser has ",
                 o.cloud_channels, " channels, expected 3 or 6");
  // The planned inference path, built once for the full batch of episodes; while episodes finish, the
  // batch is padded with copies of the last running one (their actions are dropped).
  const std::string weights = args.get("weights", "f32");
  std::unique_ptr<forediff::infer::InferencePlan> plan;
  forediff::ActionPredictor<float> predictor;
  if (weights != "zoo") {
    forediff::infer::PlanOptions po;
    po.batch = episodes;
    po.num_points = cfg.uses_point_cloud() ? o.num_points : 0;
    po.weights = forediff::infer::parse_weight_type(weights, "--weights (zoo or a weight type)");
    plan = std::make_unique<forediff::infer::InferencePlan>(policy, po);
    predictor = [&plan, episodes](const forediff::Observation<float>& obs, const forediff::SampleOptions<float>& so) {
      const int64_t b = obs.agent_pos.size(0);
      if (b == episodes) return plan->predict(obs, so);
      const forediff::Observation<float> padded{pad_batch(obs.point_cloud, episodes), pad_batch(obs.agent_pos, episodes)};
      const auto& full = plan->predict(padded, so);
      return forediff::PolicyOutput<float>{full.action.narrow(0, 0, b).contiguous(),
                                           full.action_pred.narrow(0, 0, b).contiguous()};
    };
  }
  const forediff::EvalResult r = forediff::evaluate_policy(policy, task, o, predictor);
  const nlohmann::json j{{"task", task},
                         {"policy", cfg.policy},
                         {"success_rate", r.success_rate},
                         {"mean_episode_length", r.mean_episode_length},
                         {"episodes", r.episodes},
                         {"successes", int64_t(std::count(r.successes.begin(), r.successes.end(), 1))},
                         {"seed", seed},
                         {"num_points", o.num_points},
                         {"n_obs_steps", cfg.n_obs_steps},
                         {"n_action_steps", cfg.n_action_steps},
                         {"predict_calls", int64_t(r.predict_ms.size())},
                         {"ms_per_predict_median", median(r.predict_ms)},
                         {"threads", forediff::get_num_threads()},
                         {"weights", weights}};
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
    std::fprintf(stderr, "forediff-eval: error: %s\n", msg.c_str());
    return 2;
  }
}

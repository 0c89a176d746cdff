// forediff-infer: loads a policy checkpoint, runs predict_action on an observation file and writes the
// action file (CHECKPOINT.md). With --benchmark R it also times R calls after a warm-up and prints one
// JSON line. Any problem: one line on stderr, exit status 2, and no output file.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "cli/options.hpp"
#include "forediff/forediff.hpp"
#include "forediff/infer/plan.hpp"
#include "forediff/models/checkpoint.hpp"

namespace {

const char* kUsage =
    "usage: forediff-infer --checkpoint POLICY.safetensors --obs OBS.safetensors --out ACTIONS.safetensors\n"
    "                      [--threads N] [--benchmark R] [--seed S]\n"
    "                      [--weights zoo|f32|bf16|bf16-amx|int8-amx]\n"
    "Runs the policy on the observations (point_cloud [B, n_obs_steps, N, C],\n"
    "agent_pos [B, n_obs_steps, D], optional noise [B, horizon, action_dim]) and writes action and\n"
    "action_pred. Without noise the initial sample is drawn from --seed (default 0). --benchmark R times\n"
    "R further calls and prints JSON.\n"
    "--weights f32 (the default) or bf16 runs the planned inference path (prepacked float32 / bfloat16\n"
    "weights); bf16-amx also rounds the U-Net's activations to bfloat16, int8-amx quantises its weights and\n"
    "activations to int8, and both run its GEMMs on AMX tiles (Sapphire Rapids or later); zoo runs the\n"
    "ordinary module forward. docs/performance.md gives each mode's speed and error.\n";

using forediff::Tensor;

// Reads an observation tensor, checks its rank and that every value is finite.
Tensor<float> read_observation(const forediff::SafetensorsFile& f, const std::string& name, int64_t rank,
                               bool required) {
  if (!f.contains(name)) {
    FOREDIFF_CHECK(!required, f.source(), ": observation file has no '", name, "' tensor");
    return Tensor<float>();
  }
  Tensor<float> t = f.get<float>(name);
  FOREDIFF_CHECK(t.dim() == rank, f.source(), ": '", name, "' has shape ", forediff::to_string(t.shape()), ", expected ",
                 rank, " dimensions");
  const float* p = t.data();
  for (int64_t i = 0; i < t.numel(); ++i)
    FOREDIFF_CHECK(std::isfinite(p[i]), f.source(), ": '", name, "' holds a non-finite value (", p[i], ") at flat index ",
                   i);
  return t;
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  const size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

int run(int argc, char** argv) {
  forediff::cli::Args args(argc, argv, {"checkpoint", "obs", "out", "threads", "benchmark", "seed", "weights"}, {});
  if (args.help()) {
    std::fputs(kUsage, stdout);
    return 0;
  }
  const std::string checkpoint = args.required("checkpoint"), obs_path = args.required("obs"),
                    out_path = args.required("out");
  const long long threads = args.get_int("threads", 0, 1);
  const long long repeats = args.get_int("benchmark", 0, 1);
  const long long seed = args.get_int("seed", 0, 0);
  if (threads > 0) forediff::set_num_threads(static_cast<int>(threads));
  if (args.has("weights")) {
    const std::string w = args.get("weights", "");
    if (w != "zoo")
      (void)forediff::infer::parse_weight_type(w, "--weights (zoo or a weight type)");  // before loading
  }

  auto loaded = forediff::load_policy_checkpoint<float>(checkpoint);
  const auto& policy = *loaded.policy;
  const auto& cfg = policy.config();
  for (const auto& name : loaded.report.ignored)
    std::fprintf(stderr, "forediff-infer: note: unused tensor '%s' in the checkpoint was ignored\n", name.c_str());

  const auto obs_file = forediff::SafetensorsFile::read(obs_path);
  forediff::Observation<float> obs;
  obs.agent_pos = read_observation(obs_file, "agent_pos", 3, true);
  obs.point_cloud = read_observation(obs_file, "point_cloud", 4, cfg.uses_point_cloud());
  const Tensor<float> noise = read_observation(obs_file, "noise", 3, false);
  const int64_t batch = obs.agent_pos.size(0);
  FOREDIFF_CHECK(obs.agent_pos.size(1) == cfg.n_obs_steps, obs_path, ": agent_pos has ", obs.agent_pos.size(1),
                 " frames, the policy observes n_obs_steps = ", cfg.n_obs_steps);
  if (cfg.uses_point_cloud())
    FOREDIFF_CHECK(obs.point_cloud.size(0) == batch && obs.point_cloud.size(1) == cfg.n_obs_steps, obs_path,
                   ": point_cloud ", forediff::to_string(obs.point_cloud.shape()), " must be [", batch, ", ",
                   cfg.n_obs_steps, ", N, C]");
  if (noise.defined())
    FOREDIFF_CHECK(noise.shape() == forediff::Shape({batch, cfg.horizon, cfg.action_dim}), obs_path, ": noise ",
                   forediff::to_string(noise.shape()), " must be [", batch, ", ", cfg.horizon, ", ", cfg.action_dim, "]");

  forediff::Generator gen(static_cast<uint64_t>(seed));
  const std::string weights = args.get("weights", "f32");
  std::unique_ptr<forediff::infer::InferencePlan> plan;
  if (weights != "zoo") {
    forediff::infer::PlanOptions po;
    po.batch = batch;
    po.num_points = cfg.uses_point_cloud() ? obs.point_cloud.size(2) : 0;
    po.weights = forediff::infer::parse_weight_type(weights, "--weights");
    plan = std::make_unique<forediff::infer::InferencePlan>(policy, po);
  }
  auto predict = [&]() {
    forediff::SampleOptions<float> so;
    if (noise.defined()) so.initial_noise = &noise;
    so.generator = &gen;
    return plan ? plan->predict(obs, so) : policy.predict_action(obs, so);
  };
  const auto result = predict();
  forediff::SafetensorsWriter writer;
  writer.add("action", result.action);
  writer.add("action_pred", result.action_pred);
  writer.write(out_path, {{"format", "forediff-actions/1"}});

  if (repeats > 0) {
    std::vector<double> ms;
    for (long long r = 0; r < repeats; ++r) {
      const auto t0 = std::chrono::steady_clock::now();
      (void)predict();
      ms.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
    }
    const double med = median(ms), mn = *std::min_element(ms.begin(), ms.end());
    const double steps = static_cast<double>(cfg.num_inference_steps);
    nlohmann::json j{{"ms_per_action_median", med},
                     {"ms_per_action_min", mn},
                     {"ms_per_step_median", med / steps},
                     {"ms_per_step_min", mn / steps},
                     {"weights", weights},
                     {"batch", batch},
                     {"denoising_steps", cfg.num_inference_steps},
                     {"threads", forediff::get_num_threads()},
                     {"repeats", repeats}};
    std::printf("%s\n", j.dump().c_str());
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  try {
    return run(argc, argv);
  } catch (const std::exception& e) {
    std::string msg = e.what();
    std::replace(msg.begin(), msg.end(), '\n', ' ');
    std::fprintf(stderr, "forediff-infer: error: %s\n", msg.c_str());
    return 2;
  }
}

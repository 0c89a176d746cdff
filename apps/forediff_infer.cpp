// forediff-infer: loads a policy checkpoint, runs predict_action on an observation file and writes the
// action file (action, action_pred; metadata format forediff-actions/1). With --benchmark R it also times
// R further calls and prints one JSON line. Errors follow the tools' contract (cli/run_tool.hpp) and leave
// no output file.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "cli/median.hpp"
#include "cli/run_tool.hpp"
#include "cli/threads_option.hpp"
#include "cli/weights_option.hpp"
#include "forediff/forediff.hpp"
#include "forediff/infer/plan.hpp"
#include "forediff/models/checkpoint.hpp"
#include "forediff/models/predict_checks.hpp"

namespace {

const char* kAbout =
    "Runs the policy on the observations (point_cloud [B, n_obs_steps, N, C], agent_pos [B, n_obs_steps, D], "
    "for the image policy one tensor per camera key [B, n_obs_steps, C, H, W] of pixel values in [0, 255], "
    "optional noise [B, horizon, action_dim]) and writes action and action_pred. Without noise the initial "
    "sample is drawn from --seed.";

struct Settings {
  std::string checkpoint, obs, out;
  int64_t threads = 0, benchmark = 0, seed = 0;
  std::string weights = "f32";
};

void declare_options(forediff::cli::OptionTable& options, Settings& s) {
  options.add("--checkpoint", "POLICY.safetensors", "policy checkpoint", s.checkpoint).required();
  options.add("--obs", "OBS.safetensors", "observation file", s.obs).required();
  options.add("--out", "ACTIONS.safetensors", "action file to write", s.out).required();
  forediff::cli::add_threads_option(options, s.threads);
  options
      .add("--benchmark", "R", "also time R further calls and print one JSON line", s.benchmark,
           forediff::cli::at_least(1))
      .default_text("no timing");
  options.add("--seed", "S", "seed of the initial sample when the file has no noise", s.seed,
              forediff::cli::at_least(0));
  forediff::cli::add_weights_option(options, s.weights);
}

using forediff::Tensor;

// An observation tensor of the file; a missing one is an error when `required` (else undefined).
Tensor<float> read_observation(const forediff::SafetensorsFile& f, const std::string& name, bool required) {
  if (!f.contains(name)) {
    FOREDIFF_CHECK(!required, f.source(), ": observation file has no '", name, "' tensor");
    return Tensor<float>();
  }
  return f.get<float>(name);
}

int run(const Settings& s) {
  forediff::cli::apply_threads_option(s.threads);
  const std::optional<forediff::infer::WeightType> planned = forediff::cli::planned_weight_type(s.weights);

  auto loaded = forediff::load_policy_checkpoint<float>(s.checkpoint);
  const auto& policy = *loaded.policy;
  const auto& cfg = policy.config();
  for (const auto& name : loaded.report.ignored)
    std::fprintf(stderr, "forediff-infer: note: unused tensor '%s' in the checkpoint was ignored\n", name.c_str());

  const auto obs_file = forediff::SafetensorsFile::read(s.obs);
  forediff::Observation<float> obs;
  obs.agent_pos = read_observation(obs_file, "agent_pos", true);
  obs.point_cloud = read_observation(obs_file, "point_cloud", cfg.uses_point_cloud());
  if (cfg.uses_images())
    for (const std::string& key : cfg.image.keys) obs.images[key] = read_observation(obs_file, key, true);
  const Tensor<float> noise = read_observation(obs_file, "noise", false);
  forediff::check_observation(policy, obs, &noise, obs_file.source());
  const int64_t batch = obs.agent_pos.size(0);

  forediff::Generator gen(static_cast<uint64_t>(s.seed));
  std::unique_ptr<forediff::infer::InferencePlan> plan;
  if (planned) {
    forediff::infer::PlanOptions po;
    po.batch = batch;
    po.num_points = cfg.uses_point_cloud() ? obs.point_cloud.size(2) : 0;
    po.weights = *planned;
    plan = std::make_unique<forediff::infer::InferencePlan>(policy, po);
  }
  auto predict = [&]() {
    forediff::SampleOptions<float> so;
    if (noise.defined()) so.initial_noise = &noise;
    so.generator = &gen;
    return plan ? plan->predict(obs, so) : policy.predict_action(obs, so);
  };
  const auto result = predict();
  // A non-finite action is never written: a robot reading the file would execute it.
  forediff::check_policy_output(result, s.checkpoint);
  forediff::SafetensorsWriter writer;
  writer.add("action", result.action);
  writer.add("action_pred", result.action_pred);
  writer.write(s.out, {{"format", "forediff-actions/1"}});

  if (s.benchmark > 0) {
    std::vector<double> ms;
    for (int64_t r = 0; r < s.benchmark; ++r) {
      const auto t0 = std::chrono::steady_clock::now();
      (void)predict();
      ms.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
    }
    const double med = forediff::cli::median(ms), mn = *std::min_element(ms.begin(), ms.end());
    const double steps = static_cast<double>(cfg.num_inference_steps);
    nlohmann::json j{{"ms_per_action_median", med},
                     {"ms_per_action_min", mn},
                     {"ms_per_step_median", med / steps},
                     {"ms_per_step_min", mn / steps},
                     {"weights", s.weights},
                     {"kernels", planned ? forediff::infer::plan_kernels_name(*planned) : "module forward"},
                     {"batch", batch},
                     {"denoising_steps", cfg.num_inference_steps},
                     {"threads", forediff::get_num_threads()},
                     {"repeats", s.benchmark}};
    forediff::cli::print_json_line(j);
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  return forediff::cli::run_tool("forediff-infer", kAbout, argc, argv, declare_options, run);
}

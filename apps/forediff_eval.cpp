// forediff-eval: closed-loop evaluation of a policy checkpoint on a built-in (or registered) task, as
// DP3's MultiStepWrapper runs it (n_obs_steps observations stacked, n_action_steps executed per call),
// all episodes batched into one predict_action call per round. Prints one JSON line; errors follow the
// tools' contract (cli/run_tool.hpp).
#include <algorithm>
#include <memory>
#include <optional>
#include <string>

#include <nlohmann/json.hpp>

#include "cli/median.hpp"
#include "cli/run_tool.hpp"
#include "cli/task_setup.hpp"
#include "cli/threads_option.hpp"
#include "cli/weights_option.hpp"
#include "forediff/envs/rollout.hpp"
#include "forediff/infer/plan.hpp"
#include "forediff/models/checkpoint.hpp"

namespace {

const char* kAbout =
    "Episode i resets with seed S + i, on an environment that has run i episodes (DP3's runner reuses one), "
    "and succeeds as DP3's runner counts it: the success rule holds in one of the last n_obs_steps steps of "
    "an "
    "executed chunk (Adroit tasks as DP3's Adroit runner scores them: each episode runs until done and "
    "scores the "
    "mean of its last n_obs_steps steps' flags; success_rate is the mean score). Clouds have --points "
    "points, else the checkpoint's eval_num_points, else the task's "
    "evaluation size (MetaWorld: DP3's 512), else the checkpoint's training size. All running episodes share "
    "one predict_action call.";

struct Settings {
  std::string checkpoint;
  forediff::cli::TaskSelection task;
  int64_t episodes = 20, seed = 0, threads = 0, points = 0;  // points 0: not given
  std::string weights = "f32";
  std::string success_counting;  // empty: the task's (EnvEntry::evaluation_success_counting)
  bool fresh_environments = false;
};

void declare_options(forediff::cli::OptionTable& options, Settings& s) {
  options.add("--checkpoint", "POLICY.safetensors", "policy checkpoint", s.checkpoint).required();
  forediff::cli::add_task_options(options, s.task);
  options.add("--episodes", "N", "episodes to run", s.episodes, forediff::cli::at_least(1));
  options.add("--seed", "S", "reset seed of the first episode", s.seed, forediff::cli::at_least(0));
  forediff::cli::add_threads_option(options, s.threads);
  options.add("--points", "P", "points per cloud", s.points, forediff::cli::at_least(1))
      .default_text("eval_num_points of the checkpoint, the task's evaluation size, the training size");
  options
      .add(
          "--success-counting", "RULE",
          "last_observed_steps (DP3's runner: the last n_obs_steps steps of each executed chunk), any_step, "
          "or final_steps (DP3's Adroit runner: each episode runs until done and scores the mean of its last "
          "n_obs_steps steps)",
          s.success_counting)
      .default_text("the task's: final_steps for adroit/<name>, else last_observed_steps");
  options.flag("--fresh-environments",
               "run every episode on a new environment (DP3's runner reuses one: MetaWorld reach's goal grid "
               "advances per episode)",
               s.fresh_environments);
  forediff::cli::add_weights_option(options, s.weights);
}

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

// The evaluation cloud size, in the order kAbout states.
int64_t evaluation_points(const Settings& s, const forediff::SafetensorsFile& f) {
  if (s.points > 0) return s.points;
  if (const int64_t n = forediff::checkpoint_metadata_count(f, "eval_num_points")) return n;
  if (const auto n = forediff::env_entry(s.task.task).evaluation_num_points) return *n;
  if (const int64_t n = forediff::checkpoint_train_points(f)) return n;
  return 512;
}

int run(const Settings& s) {
  forediff::cli::apply_threads_option(s.threads);
  const std::optional<forediff::infer::WeightType> planned = forediff::cli::planned_weight_type(s.weights);
  forediff::cli::prepare_task(s.task);
  const forediff::SuccessCounting counting =
      s.success_counting.empty()
          ? forediff::env_entry(s.task.task)
                .evaluation_success_counting.value_or(forediff::SuccessCounting::kLastObservedSteps)
          : forediff::detail::parse_name(forediff::kSuccessCountingNames, s.success_counting,
                                         "--success-counting");

  const auto file = forediff::SafetensorsFile::read(s.checkpoint);
  auto loaded = forediff::load_policy_checkpoint<float>(file);
  const auto& policy = *loaded.policy;
  const auto& cfg = policy.config();
  forediff::EvalOptions o;
  o.episodes = s.episodes;
  o.seed = uint64_t(s.seed);
  o.noise_std = s.task.noise_std;
  o.num_points = evaluation_points(s, file);
  o.success_counting = counting;
  o.reuse_environment = !s.fresh_environments;
  o.cloud_channels = policy.point_cloud_channels();
  FOREDIFF_CHECK(o.cloud_channels == 3 || o.cloud_channels == 6, s.checkpoint,
                 ": the point-cloud normaliser has ", o.cloud_channels, " channels, expected 3 or 6");
  // The planned inference path, built once for the full batch of episodes; while episodes finish, the
  // batch is padded with copies of the last running one (their actions are dropped).
  const int64_t episodes = s.episodes;
  std::unique_ptr<forediff::infer::InferencePlan> plan;
  forediff::ActionPredictor<float> predictor;
  if (planned) {
    forediff::infer::PlanOptions po;
    po.batch = episodes;
    po.num_points = cfg.uses_point_cloud() ? o.num_points : 0;
    po.weights = *planned;
    plan = std::make_unique<forediff::infer::InferencePlan>(policy, po);
    predictor = [&plan, episodes](const forediff::Observation<float>& obs,
                                  const forediff::SampleOptions<float>& so) {
      const int64_t b = obs.agent_pos.size(0);
      if (b == episodes) return plan->predict(obs, so);
      forediff::Observation<float> padded;
      padded.point_cloud = pad_batch(obs.point_cloud, episodes);
      padded.agent_pos = pad_batch(obs.agent_pos, episodes);
      for (const auto& [key, images] : obs.images) padded.images[key] = pad_batch(images, episodes);
      const auto& full = plan->predict(padded, so);
      return forediff::PolicyOutput<float>{full.action.narrow(0, 0, b).contiguous(),
                                           full.action_pred.narrow(0, 0, b).contiguous()};
    };
  }
  const forediff::EvalResult r = forediff::evaluate_policy(policy, s.task.task, o, predictor);
  const nlohmann::json j{
      {"task", s.task.task},
      {"policy", cfg.to_json().at("policy")},
      {"success_rate", r.success_rate},
      {"mean_episode_length", r.mean_episode_length},
      {"episodes", r.episodes},
      {"successes", int64_t(std::count(r.successes.begin(), r.successes.end(), 1))},
      {"seed", s.seed},
      {"num_points", o.num_points},
      {"train_num_points", forediff::checkpoint_train_points(file)},
      {"success_counting", forediff::detail::name_of(forediff::kSuccessCountingNames, counting)},
      {"fresh_environments", s.fresh_environments},
      {"n_obs_steps", cfg.n_obs_steps},
      {"n_action_steps", cfg.n_action_steps},
      {"predict_calls", int64_t(r.predict_ms.size())},
      {"ms_per_predict_median", forediff::cli::median(r.predict_ms)},
      {"threads", forediff::get_num_threads()},
      {"weights", s.weights}};
  forediff::cli::print_json_line(j);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  return forediff::cli::run_tool("forediff-eval", kAbout, argc, argv, declare_options, run);
}

// The PyTorch export path end to end: tests/reference/make_fake_training_checkpoint.py writes a DP3 /
// ForeDiffusion / FlowPolicy / ManiCM / SDM workspace checkpoint (torch.save with dill), tools/export_pytorch_checkpoint.py turns it
// into a forediff policy checkpoint, and the C++ side reads it: SafetensorsFile, PolicyConfig::from_json,
// DiffusionPolicy, strict load_state_dict. The loaded tensors must equal the EMA ones (or the model's
// with --no-ema) and the release's unused modules must be reported and left out.
#include <gtest/gtest.h>

#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <set>
#include <sstream>
#include <string>

#include <nlohmann/json.hpp>

#include "forediff/io/safetensors.hpp"
#include "forediff/models/checkpoint.hpp"
#include "forediff/models/diffusion_policy.hpp"
#include "forediff/models/policy_config.hpp"
#include "forediff/nn/safetensors_source.hpp"

namespace forediff {
namespace {

namespace fs = std::filesystem;

const std::string kSource = FOREDIFF_SOURCE_DIR;

std::string work_dir() {
  const fs::path dir = fs::path(FOREDIFF_GOLDEN_DIR).parent_path() / "export_tmp";
  fs::create_directories(dir);
  return dir.string();
}

// Runs a Python script with tests/reference on PYTHONPATH (the fake config classes live there), output
// to `log`. Returns the exit status.
int run_python(const std::string& script_and_args, const std::string& log) {
  const std::string cmd = "PYTHONPATH='" + kSource + "/tests/reference' '" + std::string(FOREDIFF_PYTHON) + "' " +
                          script_and_args + " > '" + log + "' 2>&1";
  const int rc = std::system(cmd.c_str());
  return rc == -1 ? -1 : WEXITSTATUS(rc);
}

std::string read_text(const std::string& path) {
  std::ifstream f(path);
  std::stringstream ss;
  ss << f.rdbuf();
  return ss.str();
}

std::string make_fake(const std::string& name, const std::string& extra_args) {
  const std::string prefix = work_dir() + "/" + name;
  const std::string log = prefix + "_make.log";
  const int rc = run_python("'" + kSource + "/tests/reference/make_fake_training_checkpoint.py' '" + prefix + "' " +
                                extra_args,
                            log);
  EXPECT_EQ(rc, 0) << read_text(log);
  return prefix;
}

// Runs the exporter; returns its exit status and fills `log` with what it printed.
int export_checkpoint(const std::string& ckpt, const std::string& out, const std::string& extra_args,
                      std::string* log) {
  const std::string log_path = out + ".log";
  fs::remove(out);  // a file from an earlier run must not pass for this one's
  const int rc =
      run_python("'" + kSource + "/tools/export_pytorch_checkpoint.py' '" + ckpt + "' '" + out + "' " + extra_args,
                 log_path);
  *log = read_text(log_path);
  return rc;
}

struct Case {
  std::string policy, cfg_style;
};

void check_export(const Case& c, bool use_ema) {
  const std::string name = c.policy + "_" + c.cfg_style;
  const std::string prefix = make_fake(name, "--policy " + c.policy + " --cfg-style " + c.cfg_style);
  const std::string out = prefix + (use_ema ? "_ema" : "_raw") + ".policy.safetensors";
  std::string log;
  ASSERT_EQ(export_checkpoint(prefix + ".ckpt", out, use_ema ? "" : "--no-ema", &log), 0) << log;

  // The unused modules are reported, by prefix.
  EXPECT_NE(log.find("_dummy_variable"), std::string::npos) << log;
  if (c.policy == "foresight") {
    EXPECT_NE(log.find("model.decs."), std::string::npos) << log;
    EXPECT_NE(log.find("model.pose_predictor."), std::string::npos) << log;
  }

  const SafetensorsFile file = SafetensorsFile::read(out);
  ASSERT_EQ(file.metadata().count("format"), 1u);
  EXPECT_EQ(file.metadata().at("format"), "forediff-policy/1");
  ASSERT_EQ(file.metadata().count("config"), 1u);
  const nlohmann::json j = nlohmann::json::parse(file.metadata().at("config"));
  const PolicyConfig cfg = PolicyConfig::from_json(j);  // strict: an unknown key would throw
  EXPECT_EQ(cfg.policy, parse_policy_kind(c.policy));
  const bool flow = c.policy == "flowpolicy", sdm = c.policy == "sdm";
  const bool distilled = c.policy == "manicm" || sdm;  // their students: state_dicts['model']
  // FlowPolicy, ManiCM and SDM: horizon 4 with n_action_steps 4 executes the 3 steps after the observed ones.
  EXPECT_EQ(cfg.horizon, flow || distilled ? 4 : 8);
  EXPECT_EQ(cfg.n_obs_steps, 2);
  EXPECT_EQ(cfg.n_action_steps, flow || distilled ? 3 : 4);
  EXPECT_EQ(cfg.action_dim, 3);
  EXPECT_EQ(cfg.state_dim, 5);
  EXPECT_EQ(cfg.encoder_output_dim, 16);
  EXPECT_EQ(cfg.state_mlp_size, (std::vector<int64_t>{64, 64}));
  EXPECT_EQ(cfg.down_dims, (std::vector<int64_t>{16, 32}));
  EXPECT_EQ(cfg.kernel_size, 3);
  EXPECT_EQ(cfg.n_groups, 4);
  EXPECT_EQ(cfg.diffusion_step_embed_dim, 8);
  EXPECT_TRUE(cfg.cond_predict_scale);
  EXPECT_FALSE(cfg.use_pc_color);
  if (flow) {
    EXPECT_EQ(cfg.generator, GeneratorKind::kFlow);
    EXPECT_EQ(cfg.num_inference_steps, 1);
    EXPECT_DOUBLE_EQ(cfg.flow.eps, 0.01);
    EXPECT_EQ(cfg.flow.num_segments, 2);
    EXPECT_DOUBLE_EQ(cfg.flow.alpha, 1e-5);
    EXPECT_FALSE(cfg.flow.stop_gradient);  // as released
    EXPECT_EQ(cfg.flow.var_est_hidden_dim, 12);  // read from the kept var_est head
  } else if (distilled) {
    if (sdm) {
      EXPECT_EQ(cfg.generator, GeneratorKind::kScoreDistilled);
      EXPECT_EQ(cfg.num_inference_steps, 1);  // one generator call
      EXPECT_EQ(cfg.score_distillation.generator_timestep, 100);
      EXPECT_EQ(cfg.score_distillation.sampler, ScoreDistilledSampler::kOneStep);
    } else {
      EXPECT_EQ(cfg.generator, GeneratorKind::kConsistency);
      EXPECT_EQ(cfg.num_inference_steps, 1);  // num_inference_timesteps, the LCM steps
      EXPECT_EQ(cfg.consistency.original_inference_steps, 50);
      EXPECT_EQ(cfg.consistency.solver_noise, SolverNoise::kModelOutput);
    }
    // The student is state_dicts['model'], exported so without --no-ema too.
    std::string log2;
    const std::string out2 = prefix + "_default.policy.safetensors";
    ASSERT_EQ(export_checkpoint(prefix + ".ckpt", out2, "", &log2), 0) << log2;
    EXPECT_NE(log2.find("state_dicts['model']"), std::string::npos) << log2;
    EXPECT_EQ(read_text(out2), read_text(out));
  } else {
    EXPECT_EQ(cfg.num_inference_steps, 10);
    EXPECT_EQ(cfg.generator, GeneratorKind::kDiffusion);
  }
  if (!flow) {
    EXPECT_EQ(cfg.noise_scheduler.type, SchedulerType::DDIM);
    EXPECT_EQ(cfg.noise_scheduler.num_train_timesteps, 100);
    EXPECT_EQ(cfg.noise_scheduler.prediction_type, PredictionType::Sample);
    EXPECT_TRUE(cfg.noise_scheduler.clip_sample);
    EXPECT_TRUE(cfg.noise_scheduler.set_alpha_to_one);
    EXPECT_TRUE(cfg.noise_scheduler.legacy_sample_direction);
  }
  if (c.policy == "foresight") {
    EXPECT_EQ(cfg.foresight.injection, ForesightInjection::kEarly);
  }

  for (const auto& n : file.names()) {
    EXPECT_EQ(n.rfind("model.decs.", 0), std::string::npos) << n;
    EXPECT_EQ(n.rfind("model.pose_predictor.", 0), std::string::npos) << n;
    EXPECT_EQ(n.find("_dummy_variable"), std::string::npos) << n;
    EXPECT_EQ(file.dtype(n), DType::F32) << n;
  }

  Generator gen(0);
  DiffusionPolicy<float> policy(cfg, gen);
  LoadOptions opt;  // strict: every parameter present with its shape, nothing unexpected
  opt.ignore_prefixes = {"normalizer."};
  const LoadStateDictReport r = load_state_dict(policy, safetensors_source<float>(file), opt);
  EXPECT_TRUE(r.ok()) << r.summary();
  StateDict<float> normalizer_tensors;
  for (const auto& n : file.names())
    if (n.rfind("normalizer.", 0) == 0) normalizer_tensors.emplace(n, file.get<float>(n));
  policy.normalizer().load_state_dict(normalizer_tensors, "normalizer.", {"action", "agent_pos", "point_cloud"});

  // Every tensor equals the chosen source exactly, and the policy holds exactly those names.
  const auto want = load_safetensors<float>(prefix + (use_ema ? "_ema" : "_model") + ".safetensors");
  const StateDict<float> have = policy.full_state_dict();
  std::set<std::string> want_names, have_names;
  for (const auto& kv : want) want_names.insert(kv.first);
  for (const auto& kv : have) have_names.insert(kv.first);
  EXPECT_EQ(have_names, want_names);
  for (const auto& [n, t] : want) {
    auto it = have.find(n);
    if (it == have.end()) continue;
    EXPECT_EQ(it->second.shape(), t.shape()) << n;
    EXPECT_EQ(it->second.to_vector(), t.to_vector()) << n;
  }
  // The library's own loader reads the exported file the same way.
  const LoadedPolicy<float> loaded = load_policy_checkpoint<float>(out);
  EXPECT_TRUE(loaded.report.ok()) << loaded.report.summary();
  for (const auto& [n, t] : loaded.policy->full_state_dict()) {
    auto it = want.find(n);
    ASSERT_NE(it, want.end()) << n;
    EXPECT_EQ(t.to_vector(), it->second.to_vector()) << n;
  }
}

TEST(ExportPytorchCheckpoint, Dp3PlainDictConfigEma) { check_export({"dp3", "dict"}, true); }
TEST(ExportPytorchCheckpoint, ForeDiffusionAttributeConfigEma) { check_export({"foresight", "attr"}, true); }
TEST(ExportPytorchCheckpoint, FlowPolicyPlainDictConfigEma) { check_export({"flowpolicy", "dict"}, true); }
TEST(ExportPytorchCheckpoint, ManiCMAttributeConfigStudentWeights) { check_export({"manicm", "attr"}, false); }
TEST(ExportPytorchCheckpoint, SdmPlainDictConfigGeneratorWeights) { check_export({"sdm", "dict"}, false); }
TEST(ExportPytorchCheckpoint, ForeDiffusionMappingConfigModelWeights) {
  check_export({"foresight", "mapping"}, false);
}

TEST(ExportPytorchCheckpoint, MissingConfigKeyFailsNamingIt) {
  const std::string prefix = make_fake("dp3_nokey", "--policy dp3 --drop-cfg-key policy.encoder_output_dim");
  std::string log;
  const std::string out = prefix + ".policy.safetensors";
  EXPECT_NE(export_checkpoint(prefix + ".ckpt", out, "", &log), 0);
  EXPECT_NE(log.find("cfg.policy.encoder_output_dim"), std::string::npos) << log;
  EXPECT_FALSE(fs::exists(out));
}

TEST(ExportPytorchCheckpoint, MissingEmaFailsWithHint) {
  const std::string prefix = make_fake("dp3_noema", "--policy dp3 --no-ema");
  std::string log;
  const std::string out = prefix + ".policy.safetensors";
  EXPECT_NE(export_checkpoint(prefix + ".ckpt", out, "", &log), 0);
  EXPECT_NE(log.find("ema_model"), std::string::npos) << log;
  EXPECT_NE(log.find("--no-ema"), std::string::npos) << log;
  EXPECT_FALSE(fs::exists(out));
  EXPECT_EQ(export_checkpoint(prefix + ".ckpt", out, "--no-ema", &log), 0) << log;
  EXPECT_TRUE(fs::exists(out));
}

TEST(ExportPytorchCheckpoint, MissingFileFails) {
  std::string log;
  EXPECT_NE(export_checkpoint(work_dir() + "/does_not_exist.ckpt", work_dir() + "/x.safetensors", "", &log), 0);
  EXPECT_NE(log.find("does_not_exist.ckpt"), std::string::npos) << log;
}

}  // namespace
}  // namespace forediff

// The trainer: configuration parsing and errors, bit-identical resume after SIGINT, the NaN stop, and
// small DP3 / ForeDiffusion / FlowPolicy policies learning a synthetic zarr dataset (actions a smooth
// function of the state) well enough to beat the mean action on held-out episodes by far; ManiCM
// distilled from a trained DP3 teacher the same way, resumed bit-identically, and its errors; SDM Policy
// score-distilled from the same teacher, and resumed bit-identically with its fake score, its optimiser
// and the gradients its generator carries between steps.
#include <gtest/gtest.h>

#include <cmath>
#include <csignal>
#include <cstring>
#include <algorithm>
#include <filesystem>
#include <fstream>
#include <limits>
#include <map>
#include <optional>
#include <set>

#include "error_text.hpp"
#include "forediff/models/checkpoint.hpp"
#include "forediff/train/gradient_reduction.hpp"
#include "forediff/train/trainer.hpp"
#include "scratch_dir.hpp"
#include "synthetic_dataset.hpp"

using namespace forediff;
namespace fs = std::filesystem;

namespace {

using forediff_test::error_of;

// A path `name` inside this process's scratch folder, which is removed when the process exits.
std::string temp_dir(const std::string& name) {
  static const forediff_test::ScratchDir root("test_trainer");
  const fs::path p = root / name;
  fs::remove_all(p);
  return p.string();
}

// The synthetic dataset (synthetic_dataset.hpp) in this process's scratch folder.
std::string write_dataset(const std::string& name, int episodes = 6, int length = 40) {
  const std::string dir = temp_dir(name);
  forediff_test::write_circle_dataset(dir, episodes, length);
  return dir;
}

nlohmann::json small_config(const std::string& policy, int64_t max_steps) {
  nlohmann::json p{{"policy", policy},     {"horizon", 8},         {"n_obs_steps", 2},
                   {"n_action_steps", 4},  {"encoder_output_dim", 32}, {"state_mlp_size", {32}},
                   {"down_dims", {16, 32, 64}}, {"kernel_size", 3}, {"n_groups", 4},
                   {"diffusion_step_embed_dim", 16}};
  return {{"policy", p},
          {"training",
           {{"seed", 3}, {"batch_size", 32}, {"num_epochs", 1000}, {"max_steps", max_steps}, {"lr", 2e-3},
            {"lr_warmup_steps", 10}, {"val_ratio", 0.2}, {"checkpoint_every_epochs", 1000}, {"val_every_epochs", 25},
            {"grad_clip_norm", 10.0}}},
          {"data", {{"num_points", 32}}}};
}

// One thread: results do not depend on the thread count, and on a loaded 2-core machine OpenMP's
// barriers cost more than they give at these model sizes.
struct SingleThread : ::testing::Test {
  ThreadCountGuard guard{1};
};

volatile std::sig_atomic_t g_sigint_seen = 0;
void on_sigint(int) { g_sigint_seen = 1; }

std::vector<nlohmann::json> read_log(const std::string& path) {
  std::ifstream in(path);
  std::vector<nlohmann::json> out;
  std::string line;
  while (std::getline(in, line)) out.push_back(nlohmann::json::parse(line));
  return out;
}

// The resume states and checkpoints of run folders `a` and `b` hold the same tensors, bit for bit.
void expect_same_state_files(const std::string& a, const std::string& b) {
  for (const char* file : {"/resume.safetensors", "/checkpoint.safetensors"}) {
    const SafetensorsFile fa = SafetensorsFile::read(a + file), fb = SafetensorsFile::read(b + file);
    ASSERT_EQ(fa.names(), fb.names()) << file;
    for (const auto& n : fa.names()) {
      ASSERT_EQ(fa.entry(n).end - fa.entry(n).begin, fb.entry(n).end - fb.entry(n).begin) << n;
      EXPECT_EQ(0, std::memcmp(fa.raw_data(n), fb.raw_data(n), fa.entry(n).end - fa.entry(n).begin))
          << file << ": tensor " << n << " differs";
    }
  }
}

TEST(TrainConfig, EmptyObjectTakesDp3Defaults) {
  const TrainConfig c = TrainConfig::from_json(nlohmann::json::object());
  EXPECT_EQ(c.training.batch_size, 128);
  EXPECT_EQ(c.training.num_epochs, 3000);
  EXPECT_EQ(c.training.lr, 1e-4);
  EXPECT_EQ(c.training.beta1, 0.95);
  EXPECT_EQ(c.training.beta2, 0.999);
  EXPECT_EQ(c.training.weight_decay, 1e-6);
  EXPECT_EQ(c.training.lr_scheduler, "cosine");
  EXPECT_EQ(c.training.lr_warmup_steps, 500);
  EXPECT_TRUE(c.training.ema_enabled);
  EXPECT_EQ(c.training.ema.power, 0.75);
  EXPECT_EQ(c.training.ema.max_value, 0.9999);
  EXPECT_EQ(c.training.val_ratio, 0.02);
  EXPECT_EQ(c.training.checkpoint_every_epochs, 200);
  EXPECT_FALSE(c.training.max_steps);
  EXPECT_FALSE(c.training.grad_clip_norm);
  EXPECT_FALSE(c.data.num_points);  // DP3 trains on the clouds as stored
  EXPECT_FALSE(c.evaluation.num_points);
  EXPECT_EQ(c.data.point_cloud_key, "point_cloud");
  EXPECT_EQ(c.policy.down_dims, (std::vector<int64_t>{512, 1024, 2048}));
  // to_json round-trips.
  const TrainConfig d = TrainConfig::from_json(small_config("foresight", 7));
  EXPECT_EQ(TrainConfig::from_json(d.to_json()).to_json(), d.to_json());
}

TEST(TrainConfig, ErrorsNameTheKey) {
  auto message = [](const nlohmann::json& j) { return error_of([&] { TrainConfig::from_json(j); }); };
  EXPECT_NE(message({{"trainig", nlohmann::json::object()}}).find("trainig"), std::string::npos);
  EXPECT_NE(message({{"training", {{"lr", "fast"}}}}).find("training.lr"), std::string::npos);
  EXPECT_NE(message({{"training", {{"batch_size", 0}}}}).find("training.batch_size"), std::string::npos);
  EXPECT_NE(message({{"training", {{"betas", {0.9}}}}}).find("training.betas"), std::string::npos);
  EXPECT_NE(message({{"training", {{"lr_scheduler", "step"}}}}).find("training.lr_scheduler"), std::string::npos);
  EXPECT_NE(message({{"training", {{"ema", {{"decay", 0.9}}}}}}).find("training.ema.decay"), std::string::npos);
  EXPECT_NE(message({{"training", {{"ema", {{"enabled", 1}}}}}}).find("training.ema.enabled"), std::string::npos);
  EXPECT_NE(message({{"data", {{"num_points", -3}}}}).find("data.num_points"), std::string::npos);
  EXPECT_NE(message({{"data", {{"colour", true}}}}).find("data.colour"), std::string::npos);
  EXPECT_NE(message({{"evaluation", {{"num_points", 0}}}}).find("evaluation.num_points"), std::string::npos);
  EXPECT_NE(message({{"evaluation", {{"episodes", 3}}}}).find("evaluation.episodes"), std::string::npos);
  EXPECT_NE(message({{"policy", {{"down_dim", {1}}}}}).find("down_dim"), std::string::npos);
  EXPECT_NE(message(nlohmann::json::array()).find("JSON object"), std::string::npos);
  EXPECT_NE(message({{"training", {{"reduction_groups", 3}}}})
                .find("training.reduction_groups: must be a power of two"),
            std::string::npos);
  EXPECT_NE(
      message({{"training", {{"batch_size", 4}, {"reduction_groups", 8}}}}).find("batch_size of at least"),
      std::string::npos);
  EXPECT_EQ(TrainConfig::from_json({{"training", {{"reduction_groups", 4}}}}).training.reduction_groups, 4);
}

// Leaves summed as the balanced tree in push order, with their weights, back into the gradients; a
// parameter no leaf gave a gradient keeps none.
TEST(GradientReduction, LeavesSumAsTheBalancedTreeIntoTheGradients) {
  Variable<float> a(Tensor<float>::from_vector({2}, {1, 2}), true),
      b(Tensor<float>::from_vector({1}, {3}), true);
  NamedParameters<float> params{{"a", a}, {"b", b}};
  const FlatGradientLayout layout(params, 1);
  EXPECT_EQ(layout.length(), 2u + 1u + 2u + 1u);
  PairwiseTreeSum tree(layout.length());
  const std::vector<std::vector<float>> grads{{1e8f, 1}, {-1e8f, 3}, {1, 5}, {2, 7}};
  for (size_t g = 0; g < grads.size(); ++g) {
    params[0].second.grad() = Tensor<float>::from_vector({2}, grads[g]);
    std::vector<double>& leaf = tree.next_leaf();
    layout.write_leaf(params, 0.5, leaf);
    leaf[layout.extras_offset()] = static_cast<double>(g);
    tree.push();
  }
  std::vector<double>& sum = tree.sum();
  // (1e8 / 2 - 1e8 / 2) + (1 / 2 + 2 / 2): each leaf weighted by one half.
  EXPECT_EQ(sum[0], 0.5 * 1e8 + -0.5 * 1e8 + (0.5 + 1.0));
  EXPECT_EQ(sum[1], 8.0);
  EXPECT_EQ(sum[layout.extras_offset()], 6.0);
  params[0].second.zero_grad();
  layout.read_gradients(sum, params);
  EXPECT_EQ(params[0].second.grad().to_vector(), (std::vector<float>{1.5f, 8.0f}));
  EXPECT_FALSE(params[1].second.grad().defined());
  tree.reset();
  tree.next_leaf();
  tree.push();
  tree.next_leaf();
  tree.push();
  tree.next_leaf();
  tree.push();
  EXPECT_THROW(tree.sum(), Error);               // three leaves: not a balanced tree
  EXPECT_EQ(reduction_group_begin(1, 6, 4), 2);  // a batch of 6 over 4 groups: 2, 2, 1, 1
  EXPECT_EQ(reduction_group_begin(3, 6, 4), 5);
  EXPECT_EQ(rank_reduction_groups(1, 2, 8), (std::pair<int64_t, int64_t>{4, 8}));
  EXPECT_THROW(rank_reduction_groups(0, 4, 2), Error);
}

// A communicator of two ranks that only answers its size: the trainer's checks come before any
// collective.
struct TwoRanksForChecks final : Communicator {
  int rank() const override { return 0; }
  int size() const override { return 2; }
  void broadcast(std::vector<uint8_t>&, int) override { ADD_FAILURE() << "no collective expected"; }
  void allreduce_sum(double*, size_t) override { ADD_FAILURE() << "no collective expected"; }
  bool any(bool flag) override { return flag; }
  void barrier() override {}
};

TEST(Trainer, PreparesDatasetWithSplitAndFarthestPointSampling) {
  const std::string data = write_dataset("prep");
  TrainConfig cfg = TrainConfig::from_json(small_config("dp3", 1));
  const PreparedDataset d = prepare_dataset(data, cfg.dataset_spec());
  EXPECT_EQ(d.state_dim(), 3);  // taken from the dataset
  EXPECT_EQ(d.action_dim(), 2);
  EXPECT_EQ(d.buffer["point_cloud"].shape(), (Shape{240, 32, 6}));
  EXPECT_EQ(d.n_val_episodes, 1);
  // Windows per episode: L - horizon + pad_before + pad_after + 1 = 40 - 8 + 1 + 3 + 1.
  EXPECT_EQ(d.train_windows.size(), 5u * 37u);
  EXPECT_EQ(d.val_windows.size(), 37u);
  cfg.policy.state_dim = 4;
  cfg.state_dim_given = true;
  EXPECT_THROW(prepare_dataset(data, cfg.dataset_spec()), Error);
}

// DP3 trains on the stored clouds (its MetaWorld demonstrations have 1024 points, its runner renders
// 512): without data.num_points nothing is reduced and the normaliser sees every stored point; the
// checkpoint records the training and the evaluation cloud sizes separately.
TEST_F(SingleThread, TrainsOnStoredCloudsAndRecordsBothCloudSizes) {
  const std::string data = write_dataset("stored_clouds", 4, 24);
  nlohmann::json j = small_config("dp3", 2);
  j.erase("data");
  j["evaluation"] = {{"num_points", 16}};
  const TrainConfig cfg = TrainConfig::from_json(j);
  const PreparedDataset d = prepare_dataset(data, cfg.dataset_spec());
  EXPECT_EQ(d.buffer["point_cloud"].size(1), 48);
  TrainerOptions o;
  o.progress = ProgressMode::kNone;
  const std::string run = temp_dir("stored_clouds_run");
  Trainer trainer(cfg, data, run, o);
  trainer.run();
  const SafetensorsFile f = SafetensorsFile::read(run + "/checkpoint.safetensors");
  EXPECT_EQ(f.metadata().at("train_num_points"), "48");
  EXPECT_EQ(f.metadata().at("eval_num_points"), "16");
  // The normaliser's cloud range is that of all 48 points of every frame.
  const ReplayBuffer<float> raw = ReplayBuffer<float>::load(data, {"point_cloud"});
  const Tensor<float> pc = raw["point_cloud"].contiguous();
  float lo = pc.data()[0], hi = pc.data()[0];
  for (int64_t i = 0; i < pc.numel() / 6; ++i) lo = std::min(lo, pc.data()[i * 6]), hi = std::max(hi, pc.data()[i * 6]);
  const auto loaded = load_policy_checkpoint<float>(f);
  const auto& stats = loaded.policy->normalizer().field("point_cloud");
  EXPECT_FLOAT_EQ(stats.min.data()[0], lo);
  EXPECT_FLOAT_EQ(stats.max.data()[0], hi);
}

TrainerOptions quiet_options() {
  TrainerOptions o;
  o.progress = ProgressMode::kNone;
  return o;
}

// Trains `j` in `run` with `options` until a SIGINT raised before step `at` (a program's handler sets the
// flag the trainer polls), which saves a resumable state; returns the interrupted run's result.
TrainResult interrupt_at(const nlohmann::json& j, const std::string& data, const std::string& run, int64_t at,
                         TrainerOptions options = quiet_options()) {
  std::signal(SIGINT, on_sigint);
  g_sigint_seen = 0;
  options.interrupt_flag = &g_sigint_seen;
  options.before_step = [at](int64_t step, DiffusionPolicy<float>&) {
    if (step == at) std::raise(SIGINT);
  };
  const TrainResult r = Trainer(TrainConfig::from_json(j), data, run, options).run();
  EXPECT_TRUE(r.interrupted);
  std::signal(SIGINT, SIG_DFL);
  g_sigint_seen = 0;
  return r;
}

// interrupt_at, then the run resumed to its end; returns the resumed run's steps.
int64_t interrupt_then_resume(const nlohmann::json& j, const std::string& data, const std::string& run,
                              int64_t at, TrainerOptions options = quiet_options()) {
  interrupt_at(j, data, run, at, std::move(options));
  return Trainer(TrainConfig::from_json(j), data, run, quiet_options()).run(true).steps;
}

// A short run of `steps` steps: a small dataset (4 episodes of 24 frames), batches of 16, the run folder.
struct ShortRun {
  std::string data, run;
  nlohmann::json config;
};
ShortRun short_run(const std::string& tag, const std::string& policy, int64_t steps) {
  ShortRun r{write_dataset(tag + "_data", 4, 24), temp_dir(tag + "_run"), small_config(policy, steps)};
  r.config["training"]["batch_size"] = 16;
  return r;
}

// A short ForeDiffusion run to interrupt and resume: one of its 4 episodes held out for validation.
ShortRun resumable_run(const std::string& tag, int64_t steps) {
  ShortRun r = short_run(tag, "foresight", steps);
  r.config["training"]["val_ratio"] = 0.25;
  return r;
}

// N steps straight == N/2 steps, SIGINT, resume, N/2 steps: every tensor of the resume state bitwise.
TEST_F(SingleThread, ResumeAfterSigintIsBitIdentical) {
  ShortRun r = resumable_run("resume", 14);
  nlohmann::json& j = r.config;
  j["training"]["checkpoint_every_epochs"] = 2;
  j["training"]["keep_epoch_checkpoints"] = true;
  const std::string& data = r.data;
  const std::string a = r.run, b = temp_dir("resume_b");
  const TrainResult ra = Trainer(TrainConfig::from_json(j), data, a, quiet_options()).run();
  EXPECT_EQ(ra.steps, 14);
  EXPECT_FALSE(ra.interrupted);

  // The step running when the signal came finishes, then the state is saved.
  EXPECT_EQ(interrupt_at(j, data, b, 6).steps, 7);
  EXPECT_EQ(Trainer(TrainConfig::from_json(j), data, b, quiet_options()).run(/*resume=*/true).steps, 14);

  expect_same_state_files(a, b);
  // The periodic checkpoints are the same files: the interruption, inside an epoch, kept none of its own.
  const auto epoch_checkpoints = [](const std::string& dir) {
    std::vector<std::string> names;
    for (const auto& e : std::filesystem::directory_iterator(dir))
      if (e.path().filename().string().rfind("checkpoint_epoch_", 0) == 0) names.push_back(e.path().filename());
    std::sort(names.begin(), names.end());
    return names;
  };
  EXPECT_FALSE(epoch_checkpoints(a).empty());
  EXPECT_EQ(epoch_checkpoints(a), epoch_checkpoints(b));
  const auto la = read_log(a + "/log.jsonl"), lb = read_log(b + "/log.jsonl");
  ASSERT_EQ(la.size(), lb.size());
  for (size_t i = 0; i < la.size(); ++i) EXPECT_EQ(la[i], lb[i]) << "log line " << i;
  // The checkpoint is the EMA policy and loads as an inference checkpoint.
  const LoadedPolicy<float> loaded = load_policy_checkpoint<float>(a + "/checkpoint.safetensors");
  EXPECT_EQ(loaded.policy->config().policy, PolicyKind::kForeDiffusion);
  EXPECT_THROW(Trainer(TrainConfig::from_json(j), data, temp_dir("resume_c"), quiet_options()).run(true),
               Error);
}

// One process with reduction groups: a run resumed after SIGINT is bit-identical to the straight run, the
// log records the allreduce's and the step's seconds, and several ranks need the groups.
TEST_F(SingleThread, ReductionGroupsResumeBitIdenticallyAndAreNeededAcrossRanks) {
  ShortRun r = resumable_run("grouped", 8);
  nlohmann::json& j = r.config;
  j["training"]["reduction_groups"] = 4;
  const std::string& data = r.data;
  const std::string a = r.run, b = temp_dir("grouped_b");
  const TrainResult ra = Trainer(TrainConfig::from_json(j), data, a, quiet_options()).run();
  EXPECT_EQ(ra.steps, 8);
  EXPECT_TRUE(std::isfinite(ra.last_loss));
  TrainerOptions alone_options = quiet_options();
  SingleProcessCommunicator alone;
  alone_options.communicator = &alone;
  EXPECT_EQ(interrupt_then_resume(j, data, b, 3, alone_options), 8);
  expect_same_state_files(a, b);
  for (const auto& line : read_log(a + "/log.jsonl")) {
    if (line.contains("loss")) {
      EXPECT_TRUE(line.contains("allreduce_seconds") && line.contains("step_seconds")) << line;
    }
  }

  TwoRanksForChecks two;
  TrainerOptions across = quiet_options();
  across.communicator = &two;
  nlohmann::json ungrouped = j;
  ungrouped["training"].erase("reduction_groups");
  try {
    Trainer(TrainConfig::from_json(ungrouped), data, temp_dir("grouped_c"), across).run();
    ADD_FAILURE() << "no error";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("2 processes need training.reduction_groups"), std::string::npos)
        << e.what();
  }
}

// The resume file's layout, spelled here independently of train/resume_state.hpp (docs/training.md): a
// change that renamed a tensor would stop the resume files already written from loading.
TEST_F(SingleThread, ResumeFileKeepsItsLayout) {
  const ShortRun r = short_run("layout", "foresight", 3);
  Trainer trainer(TrainConfig::from_json(r.config), r.data, r.run, quiet_options());
  trainer.run();
  const SafetensorsFile f = SafetensorsFile::read(r.run + "/resume.safetensors");
  EXPECT_EQ(f.metadata().at("format"), "forediff-train-resume/1");
  EXPECT_EQ(nlohmann::json::parse(f.metadata().at("policy_config")), trainer.config().policy.to_json());
  EXPECT_EQ(nlohmann::json::parse(f.metadata().at("train_config")), trainer.config().to_json());
  auto starts = [](const std::string& name, const std::string& prefix) { return name.rfind(prefix, 0) == 0; };
  std::map<std::string, size_t> groups;
  std::set<std::string> singles;
  for (const std::string& n : f.names()) {
    const char* group = starts(n, "model.")           ? "model."
                        : starts(n, "optim.")         ? "optim."
                        : starts(n, "counter.optim.") ? "counter.optim."
                        : starts(n, "ema.")           ? "ema."
                        : starts(n, "counter.ema.")   ? "counter.ema."
                                                      : nullptr;
    if (!group) {
      singles.insert(n);
      continue;
    }
    ++groups[group];
    EXPECT_EQ(f.dtype(n), starts(group, "counter.") ? DType::I64 : DType::F32) << n;
    if (starts(group, "counter.")) {
      EXPECT_EQ(f.shape(n), Shape{1}) << n;
    }
  }
  const size_t params = trainer.policy().named_parameters().size();
  EXPECT_EQ(groups["model."], trainer.policy().full_state_dict().size());
  EXPECT_EQ(groups["optim."], 2 * params);  // exp_avg and exp_avg_sq
  EXPECT_TRUE(f.contains("optim." + trainer.policy().named_parameters().front().first + ".exp_avg_sq"));
  EXPECT_EQ(groups["counter.optim."], params);
  EXPECT_EQ(groups["ema."], trainer.ema_policy().state_dict().size());
  EXPECT_EQ(groups["counter.ema."], 1u);
  EXPECT_EQ(singles, (std::set<std::string>{"counter.batch_in_epoch", "counter.epoch", "counter.step",
                                             "rng.train.has_spare", "rng.train.s", "rng.train.spare",
                                             "sampler.order"}));
  EXPECT_EQ(f.shape("rng.train.s"), Shape{4});
  EXPECT_EQ(f.dtype("rng.train.s"), DType::I64);
  EXPECT_EQ(f.dtype("rng.train.spare"), DType::F64);
  EXPECT_EQ(f.dtype("rng.train.has_spare"), DType::I64);
  EXPECT_EQ(f.get<int64_t>("counter.step").to_vector(), std::vector<int64_t>{3});
  EXPECT_EQ(f.shape("sampler.order"), Shape{int64_t(trainer.dataset().train_windows.size())});
}

// A resume file missing a counter, holding a tensor of another layout, or of another format is refused
// with its name.
TEST_F(SingleThread, DamagedResumeFilesAreNamed) {
  const ShortRun r = short_run("damaged", "dp3", 2);
  Trainer(TrainConfig::from_json(r.config), r.data, r.run, quiet_options()).run();
  const std::string resume = r.run + "/resume.safetensors";
  const SafetensorsFile good = SafetensorsFile::read(resume);
  // Rewrites the resume file from the good one, leaving out `drop`, adding `extra`, with `format`.
  auto rewrite = [&](const std::string& drop, const std::string& extra, const std::string& format) {
    SafetensorsWriter w;
    for (const auto& n : good.names())
      if (n == drop) continue;
      else if (good.dtype(n) == DType::I64) w.add(n, good.get<int64_t>(n));
      else w.add(n, good.get<double>(n), good.dtype(n));
    if (!extra.empty()) w.add(extra, Tensor<int64_t>::from_vector({1}, {0}));
    auto meta = good.metadata();
    meta["format"] = format;
    w.write(resume, meta);
  };
  auto resume_error = [&] {
    return error_of([&] {
      Trainer(TrainConfig::from_json(r.config), r.data, r.run, quiet_options()).run(/*resume=*/true);
    });
  };
  rewrite("counter.epoch", "", kResumeFormat);
  EXPECT_NE(resume_error().find("missing counter 'counter.epoch'"), std::string::npos) << resume_error();
  rewrite("", "counter.learning_rate", kResumeFormat);
  EXPECT_NE(resume_error().find("unknown tensor 'counter.learning_rate'"), std::string::npos) << resume_error();
  rewrite("rng.train.spare", "", kResumeFormat);
  EXPECT_NE(resume_error().find("missing the RNG state"), std::string::npos) << resume_error();
  rewrite("", "", "forediff-train-resume/0");
  EXPECT_NE(resume_error().find("not a forediff resume file"), std::string::npos) << resume_error();
  rewrite("", "", kResumeFormat);  // the same tensors again: resumes
  EXPECT_EQ(resume_error(), "");
}

// Runs a small DP3 training whose options `o` make step 5 non-finite (2 steps per epoch, a checkpoint
// every epoch; gradients clipped if asked), and checks it stops there with the message `expected`, naming the
// step-4 checkpoint, which still holds finite weights. Returns the message.
std::string expect_stop_at_step_5(const std::string& tag, TrainerOptions o, const std::string& expected,
                                  std::optional<double> grad_clip_norm = std::nullopt) {
  const std::string data = write_dataset(tag + "_data", 4, 24);
  nlohmann::json j = small_config("dp3", 40);
  if (grad_clip_norm) j["training"]["grad_clip_norm"] = *grad_clip_norm;
  j["training"]["batch_size"] = 32;  // 3 training episodes x 21 windows: 2 steps per epoch
  j["training"]["val_ratio"] = 0.25;
  j["training"]["checkpoint_every_epochs"] = 1;
  o.progress = ProgressMode::kNone;
  const std::string run = temp_dir(tag + "_run");
  std::string msg;
  try {
    Trainer(TrainConfig::from_json(j), data, run, o).run();
  } catch (const Error& e) {
    msg = e.what();
  }
  EXPECT_NE(msg.find(expected), std::string::npos) << msg;
  EXPECT_NE(msg.find("at step 5"), std::string::npos) << msg;
  EXPECT_NE(msg.find("step 4"), std::string::npos) << msg;  // the last checkpoint
  const SafetensorsFile f = SafetensorsFile::read(run + "/checkpoint.safetensors");
  EXPECT_EQ(f.metadata().at("train_step"), "4");
  std::string non_finite;  // the first checkpoint tensor with a NaN or an infinity
  for (const auto& [n, t] : load_policy_checkpoint<float>(f).policy->state_dict()) {
    const Tensor<float> values = t.contiguous();
    for (int64_t k = 0; k < values.numel() && non_finite.empty(); ++k)
      if (!std::isfinite(values.data()[k])) non_finite = n;
  }
  EXPECT_EQ(non_finite, "");
  return msg;
}

TEST_F(SingleThread, NonFiniteLossStopsAndKeepsLastGoodCheckpoint) {
  TrainerOptions o;
  o.before_step = [](int64_t step, DiffusionPolicy<float>& p) {
    if (step == 5) p.named_parameters().back().second.value().fill_(std::nanf(""));
  };
  expect_stop_at_step_5("nan_loss", o, "the loss is nan");
}

// A finite loss with a non-finite gradient (as an overflow in backward gives) stops the run too, before
// the update, naming the parameter.
TEST_F(SingleThread, NonFiniteGradientStopsAndKeepsLastGoodCheckpoint) {
  std::string poisoned;
  TrainerOptions o;
  o.after_backward = [&poisoned](int64_t step, DiffusionPolicy<float>& p) {
    if (step != 5) return;
    auto params = p.named_parameters();
    auto& [name, v] = params[params.size() / 2];
    poisoned = name;
    ASSERT_TRUE(v.grad().defined()) << name;
    v.grad().data()[0] = std::numeric_limits<float>::infinity();
  };
  for (const std::optional<double> clip : {std::optional<double>(), std::optional<double>(1.0)}) {
    const std::string msg =
        expect_stop_at_step_5(clip ? "inf_grad_clipped" : "inf_grad", o, "is not finite (the loss is ", clip);
    EXPECT_NE(msg.find("the gradient of " + poisoned + " is not finite"), std::string::npos) << msg;
  }
}

// The held-out error of a policy's whole predicted trajectory against that of the mean action.
double heldout_error_ratio(const PreparedDataset& d, const DiffusionPolicy<float>& policy) {
  std::vector<int64_t> idx;
  for (size_t i = 0; i < d.val_windows.size(); ++i) idx.push_back(int64_t(i));
  const PolicyBatch<float> batch = policy_batch(gather_batch(d, d.val_windows, idx.data(), int64_t(idx.size())));
  Generator gen(11);
  SampleOptions<float> so;
  so.generator = &gen;
  const PolicyOutput<float> out = policy.predict_action(batch.obs, so);
  const Tensor<float>& all = d.buffer["action"];
  std::vector<double> mean(2, 0.0);
  for (int64_t f = 0; f < all.size(0); ++f)
    for (int c = 0; c < 2; ++c) mean[c] += all.data()[f * 2 + c] / double(all.size(0));
  double err = 0, base = 0;
  const Tensor<float> pred = out.action_pred.contiguous();
  for (int64_t k = 0; k < pred.numel(); ++k) {
    const double truth = batch.action.data()[k];
    err += std::pow(pred.data()[k] - truth, 2);
    base += std::pow(mean[k % 2] - truth, 2);
  }
  return err / base;
}

// The mean logged loss over the first 5 steps and over the last 20.
std::pair<double, double> first_and_last_loss(const std::string& log_path, int64_t steps) {
  double first = 0, last = 0;
  int nf = 0, nl = 0;
  for (const auto& l : read_log(log_path)) {
    if (!l.contains("loss")) continue;
    const int64_t s = l["step"];
    if (s < 5) first += l["loss"].get<double>(), ++nf;
    if (s >= steps - 20) last += l["loss"].get<double>(), ++nl;
    EXPECT_TRUE(l.contains("diffusion_loss") && l.contains("consistency_loss") && l.contains("beta") &&
                l.contains("lr"));
  }
  return {first / nf, last / nl};
}

// Trains a small policy and checks the loss falls and held-out actions beat the mean action by far
// (their error below max_ratio of the mean action's).
void train_and_check(const std::string& policy, const std::string& tag, double max_ratio = 0.1) {
  const std::string data = write_dataset(tag + "_data");
  TrainerOptions o;
  o.progress = ProgressMode::kNone;
  Trainer trainer(TrainConfig::from_json(small_config(policy, 300)), data, temp_dir(tag + "_run"), o);
  const TrainResult r = trainer.run();
  ASSERT_EQ(r.steps, 300);
  const auto [first, last] = first_and_last_loss(trainer.log_path(), 300);
  EXPECT_LT(last, 0.25 * first) << policy << ": loss " << first << " -> " << last;
  ASSERT_TRUE(r.val_loss);
  // Held-out episodes: the EMA policy's whole predicted trajectory against the truth.
  const double ratio = heldout_error_ratio(trainer.dataset(), trainer.ema_policy());
  std::cout << "  " << policy << ": held-out error " << ratio << " of the mean action's\n";
  EXPECT_LT(ratio, max_ratio) << policy;
}

TEST_F(SingleThread, SmallDp3LearnsSyntheticTask) { train_and_check("dp3", "dp3"); }
TEST_F(SingleThread, SmallForeDiffusionLearnsSyntheticTask) { train_and_check("foresight", "fd"); }
// One Euler step of consistency flow matching learns this task more slowly than 10 DDIM steps: at the
// same 300 steps its held-out error is a little above a tenth of the mean action's.
TEST_F(SingleThread, SmallFlowPolicyLearnsSyntheticTask) { train_and_check("flowpolicy", "fp", 0.25); }

// A small DP3 teacher trained for `steps` steps: its checkpoint path. The tests of the distillation's
// mechanics (resume, errors) need a teacher of the right shape, not a good one.
std::string dp3_teacher(const std::string& data, int64_t steps) {
  const std::string run = temp_dir("teacher_run_" + std::to_string(steps));
  Trainer(TrainConfig::from_json(small_config("dp3", steps)), data, run, quiet_options()).run();
  return run + "/checkpoint.safetensors";
}

nlohmann::json manicm_config(const std::string& teacher, int64_t steps) {
  nlohmann::json j = small_config("manicm", steps);
  j["training"]["distill"] = {{"teacher", teacher}};
  j["training"]["ema"] = {{"enabled", false}};  // ManiCM evaluates the raw student
  j["training"]["lr"] = 5e-4;
  j["training"]["grad_clip_norm"] = 1.0;
  return j;
}

TEST_F(SingleThread, ManiCMDistilsATeacherIntoOneStep) {
  const std::string data = write_dataset("distill_data");
  const std::string teacher = dp3_teacher(data, 300);
  Trainer trainer(TrainConfig::from_json(manicm_config(teacher, 200)), data, temp_dir("manicm_run"), quiet_options());
  const TrainResult r = trainer.run();
  ASSERT_EQ(r.steps, 200);
  const LoadedPolicy<float> t = load_policy_checkpoint<float>(teacher);
  const double teacher_ratio = heldout_error_ratio(trainer.dataset(), *t.policy);
  const double student_ratio = heldout_error_ratio(trainer.dataset(), trainer.policy());
  std::cout << "  held-out error of the mean action's: teacher (10 DDIM steps) " << teacher_ratio
            << ", manicm student (1 LCM step) " << student_ratio << "\n";
  EXPECT_LT(student_ratio, 0.1);
  // The encoder is the teacher's, untouched; the U-Net moved.
  const StateDict<float> ts = t.policy->state_dict(), ss = trainer.policy().state_dict();
  bool unet_moved = false;
  for (const auto& [n, v] : ss) {
    if (n.rfind("obs_encoder.", 0) == 0) {
      EXPECT_EQ(v.to_vector(), ts.at(n).to_vector()) << n;
    }
    if (n.rfind("model.", 0) == 0 && v.to_vector() != ts.at(n).to_vector()) unet_moved = true;
  }
  EXPECT_TRUE(unet_moved);
  // The checkpoint is a one-step policy that loads by itself.
  const LoadedPolicy<float> student = load_policy_checkpoint<float>(trainer.checkpoint_path());
  EXPECT_EQ(student.policy->config().policy, PolicyKind::kManiCM);
  EXPECT_EQ(student.policy->sampling_schedule().size(), 1u);
}

TEST_F(SingleThread, DistillationResumesBitIdentically) {
  const std::string data = write_dataset("distill_data");
  const std::string teacher = dp3_teacher(data, 5);
  const nlohmann::json j = manicm_config(teacher, 12);
  const std::string a = temp_dir("distill_a"), b = temp_dir("distill_b");
  Trainer(TrainConfig::from_json(j), data, a, quiet_options()).run();
  EXPECT_EQ(interrupt_then_resume(j, data, b, 5), 12);
  expect_same_state_files(a, b);
  EXPECT_TRUE(SafetensorsFile::read(a + "/resume.safetensors").contains("target.final_conv.1.weight"));
}

nlohmann::json sdm_config(const std::string& teacher, int64_t steps) {
  nlohmann::json j = manicm_config(teacher, steps);  // ManiCM's recipe: the raw generator, clipping at 1
  j["policy"]["policy"] = "sdm";
  j["policy"]["score_distillation"] = {{"sampler", "one_step"}};
  return j;
}

// Distils with the gradient switches as released, or with both corrections.
void sdm_distils(bool corrected) {
  const std::string data = write_dataset("distill_data");
  const std::string teacher = dp3_teacher(data, 300);
  nlohmann::json j = sdm_config(teacher, 200);
  j["policy"]["score_distillation"]["detach_fake_score_target"] = corrected;
  j["policy"]["score_distillation"]["isolate_generator_gradients"] = corrected;
  Trainer trainer(TrainConfig::from_json(j), data, temp_dir(corrected ? "sdm_corrected_run" : "sdm_run"), quiet_options());
  const TrainResult r = trainer.run();
  ASSERT_EQ(r.steps, 200);
  const LoadedPolicy<float> t = load_policy_checkpoint<float>(teacher);
  const double teacher_ratio = heldout_error_ratio(trainer.dataset(), *t.policy);
  const double student_ratio = heldout_error_ratio(trainer.dataset(), trainer.policy());
  // The generator before distillation: the teacher's U-Net called once at the generator timestep.
  Generator unused(0);
  DiffusionPolicy<float> undistilled(trainer.policy().config(), unused);
  undistilled.copy_state_from(*t.policy);
  undistilled.normalizer() = t.policy->normalizer();
  const double undistilled_ratio = heldout_error_ratio(trainer.dataset(), undistilled);
  std::cout << "  held-out error of the mean action's: teacher (10 DDIM steps) " << teacher_ratio
            << ", its U-Net in one call " << undistilled_ratio << ", sdm generator (1 call, "
            << (corrected ? "corrected" : "as released") << ") " << student_ratio << "\n";
  // The measured run is well below this (see docs/zoo.md); the margin leaves room for other compilers.
  EXPECT_LT(student_ratio, 0.05);
  // The generator stepped in generator epochs only; the fake score every batch; both LRs every batch.
  const int64_t every = trainer.policy().config().score_distillation.generator_every_epochs;
  int64_t generator_steps = 0;
  for (const auto& l : read_log(trainer.log_path())) {
    if (!l.contains("fake_score_loss")) continue;
    EXPECT_EQ(l["generator_update"].get<bool>(), l["epoch"].get<int64_t>() % every == 0);
    EXPECT_EQ(l.contains("grad_norm"), l["generator_update"].get<bool>());
    EXPECT_TRUE(l.contains("fake_score_grad_norm") && l.contains("fake_score_lr"));
    generator_steps += l["generator_update"].get<bool>();
  }
  EXPECT_GT(generator_steps, 0);
  // The encoder is the teacher's, untouched; the generator moved.
  const StateDict<float> ts = t.policy->state_dict(), ss = trainer.policy().state_dict();
  bool unet_moved = false;
  for (const auto& [n, v] : ss) {
    if (n.rfind("obs_encoder.", 0) == 0) {
      EXPECT_EQ(v.to_vector(), ts.at(n).to_vector()) << n;
    }
    if (n.rfind("model.", 0) == 0 && v.to_vector() != ts.at(n).to_vector()) unet_moved = true;
  }
  EXPECT_TRUE(unet_moved);
  // The checkpoint is a one-call policy that loads by itself.
  const LoadedPolicy<float> student = load_policy_checkpoint<float>(trainer.checkpoint_path());
  EXPECT_EQ(student.policy->config().policy, PolicyKind::kSdm);
  EXPECT_EQ(student.policy->sampling_schedule().size(), 1u);
}

TEST_F(SingleThread, SdmDistilsATeacherIntoOneStep) { sdm_distils(false); }
TEST_F(SingleThread, SdmCorrectedDistilsATeacherIntoOneStep) { sdm_distils(true); }

// As released (the generator carrying the fake-score loss's gradients between its steps), interrupted in
// an epoch without generator updates and resumed into one with them.
TEST_F(SingleThread, SdmResumesBitIdentically) {
  const std::string data = write_dataset("distill_data");
  const std::string teacher = dp3_teacher(data, 5);
  nlohmann::json j = sdm_config(teacher, 0);
  j["policy"]["score_distillation"]["generator_every_epochs"] = 2;
  j["training"]["distill"]["fake_score_lr"] = 1e-3;
  const std::string a = temp_dir("sdm_a"), b = temp_dir("sdm_b");
  int64_t per_epoch = 0;
  {
    j["training"]["max_steps"] = 1;
    Trainer probe(TrainConfig::from_json(j), data, temp_dir("sdm_probe"), quiet_options());
    probe.run();
    const int64_t windows = static_cast<int64_t>(probe.dataset().train_windows.size());
    per_epoch = (windows + 31) / 32;
  }
  const int64_t stop_at = per_epoch + per_epoch / 2;  // inside epoch 1: no generator step
  j["training"]["max_steps"] = 2 * per_epoch + 2;     // into epoch 2: the generator steps again
  Trainer(TrainConfig::from_json(j), data, a, quiet_options()).run();
  interrupt_at(j, data, b, stop_at);
  const SafetensorsFile paused = SafetensorsFile::read(b + "/resume.safetensors");
  EXPECT_TRUE(paused.contains("carried_grad.model.final_conv.1.weight"));
  EXPECT_TRUE(paused.contains("fake.final_conv.1.weight"));
  EXPECT_TRUE(paused.contains("fake_optim.final_conv.1.weight.exp_avg"));
  EXPECT_EQ(Trainer(TrainConfig::from_json(j), data, b, quiet_options()).run(true).steps, 2 * per_epoch + 2);
  expect_same_state_files(a, b);
}

TEST_F(SingleThread, DistillationErrorsNameTheTeacher) {
  const std::string data = write_dataset("distill_data");
  auto expect_error = [&](const nlohmann::json& j, const std::vector<std::string>& needles) {
    try {
      Trainer(TrainConfig::from_json(j), data, temp_dir("distill_err"), quiet_options()).run();
      ADD_FAILURE() << "no error";
    } catch (const Error& e) {
      for (const auto& n : needles) EXPECT_NE(std::string(e.what()).find(n), std::string::npos) << e.what();
    }
  };
  nlohmann::json j = small_config("manicm", 5);
  expect_error(j, {"training.distill.teacher", "manicm"});  // no teacher
  j["training"]["distill"] = {{"teacher", temp_dir("nowhere") + "/missing.safetensors"}};
  expect_error(j, {"training.distill.teacher", "missing.safetensors"});
  const std::string teacher = dp3_teacher(data, 5);
  j["training"]["distill"] = {{"teacher", teacher}};
  j["policy"]["down_dims"] = {16, 32, 48};  // not the teacher's U-Net
  expect_error(j, {"down_dims", "teacher", "student"});
  nlohmann::json dp3 = small_config("dp3", 5);
  dp3["training"]["distill"] = {{"teacher", teacher}};
  expect_error(dp3, {"training.distill.teacher", "dp3"});  // a teacher for a policy trained from scratch
  nlohmann::json sdm = sdm_config(teacher, 5);
  sdm["training"].erase("distill");
  expect_error(sdm, {"training.distill.teacher", "sdm"});  // no teacher
  nlohmann::json fake_lr = manicm_config(teacher, 5);
  fake_lr["training"]["distill"]["fake_score_lr"] = 1e-4;
  expect_error(fake_lr, {"training.distill.fake_score_lr", "manicm"});  // no fake score to train
}

}  // namespace

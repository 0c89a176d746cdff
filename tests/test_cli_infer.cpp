// forediff-infer end to end: a checkpoint written by forediff, observation files good and bad, the
// action file it writes (compared with predict_action in-process), its benchmark line, and its error
// contract (one line, exit status 2, no output file).
#include <gtest/gtest.h>
#include <sys/stat.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <limits>
#include <sstream>
#include <string>
#include <utility>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/infer/avx512_panels.hpp"
#include "forediff/models/checkpoint.hpp"
#include "tool_runner.hpp"

namespace fs = std::filesystem;
using namespace forediff;

namespace {

forediff_test::CommandResult run_tool(const std::string& args) {
  return forediff_test::run_with_stderr(forediff_test::tool_path("forediff-infer") + " " + args);
}

class InferCli : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = fs::temp_directory_path() / ("forediff_cli_infer_" + std::to_string(::getpid()));
    fs::create_directories(dir_);
    config_.policy = PolicyKind::kForeDiffusion;
    config_.down_dims = {16, 32, 64};
    config_.diffusion_step_embed_dim = 16;
    config_.num_inference_steps = 4;
    Generator gen(7);
    policy_ = std::make_shared<DiffusionPolicy<float>>(config_, gen);
    policy_->normalizer().fit("point_cloud", Tensor<float>::randn({64, 32, 6}, gen));
    policy_->normalizer().fit("agent_pos", Tensor<float>::randn({64, 9}, gen));
    policy_->normalizer().fit("action", Tensor<float>::randn({64, 4}, gen));
    save_policy_checkpoint(path("policy.safetensors"), *policy_);
    point_cloud_ = Tensor<float>::randn({2, 2, 32, 6}, gen);
    agent_pos_ = Tensor<float>::randn({2, 2, 9}, gen);
    noise_ = Tensor<float>::randn({2, 16, 4}, gen);
  }
  void TearDown() override { fs::remove_all(dir_); }
  std::string path(const std::string& name) const { return (dir_ / name).string(); }
  void write_obs(const std::string& name, const Tensor<float>& pc, const Tensor<float>& ap, const Tensor<float>& noise) {
    SafetensorsWriter w;
    if (pc.defined()) w.add("point_cloud", pc);
    if (ap.defined()) w.add("agent_pos", ap);
    if (noise.defined()) w.add("noise", noise);
    w.write(path(name));
  }
  std::string args(const std::string& obs, const std::string& out) const {
    return "--checkpoint " + path("policy.safetensors") + " --obs " + path(obs) + " --out " + path(out);
  }
  void expect_error(const std::string& obs, const std::string& needle) {
    const auto r = run_tool(args(obs, "bad_out.safetensors"));
    EXPECT_EQ(r.status, 2) << r.output;
    EXPECT_NE(r.output.find("forediff-infer: error:"), std::string::npos) << r.output;
    EXPECT_NE(r.output.find(needle), std::string::npos) << r.output;
    EXPECT_EQ(std::count(r.output.begin(), r.output.end(), '\n'), 1) << "one line expected: " << r.output;
    EXPECT_FALSE(fs::exists(path("bad_out.safetensors")));
  }

  fs::path dir_;
  PolicyConfig config_;
  std::shared_ptr<DiffusionPolicy<float>> policy_;
  Tensor<float> point_cloud_, agent_pos_, noise_;
};

TEST_F(InferCli, WritesTheActionsPredictActionGives) {
  write_obs("obs.safetensors", point_cloud_, agent_pos_, noise_);
  SampleOptions<float> so;
  so.initial_noise = &noise_;
  const auto expected = policy_->predict_action({point_cloud_, agent_pos_}, so);
  // zoo: the same module forward on the same F32 weights, bit for bit; f32 (the default): the planned
  // path, equal up to float rounding; bf16: reduced-precision weights, bf16-amx / bf16-avx512 also
  // activations, int8-amx / int8-vnni int8 weights and activations (docs/performance.md), where this
  // machine has their instructions.
  std::vector<std::pair<std::string, double>> modes{{"zoo", 0.0}, {"", 1e-4}, {"f32", 1e-4}, {"bf16", 5e-2}};
  using forediff::infer::WeightType;
  for (WeightType t : {WeightType::kBFloat16Amx, WeightType::kInt8Amx, WeightType::kBFloat16Avx512,
                       WeightType::kInt8Vnni})
    if (forediff::infer::weight_type_supported(t))
      modes.push_back({forediff::infer::weight_type_name(t), forediff::infer::int8_columns(t) ? 1e-1 : 5e-2});
  for (const auto& [weights, tolerance] : modes) {
    SCOPED_TRACE("weights '" + weights + "'");
    const std::string extra = weights.empty() ? "" : " --weights " + weights;
    const auto r = run_tool(args("obs.safetensors", "act.safetensors") + extra);
    ASSERT_EQ(r.status, 0) << r.output;
    const auto file = SafetensorsFile::read(path("act.safetensors"));
    const Tensor<float> action = file.get<float>("action"), pred = file.get<float>("action_pred");
    EXPECT_EQ(action.shape(), Shape({2, 8, 4}));
    EXPECT_EQ(pred.shape(), Shape({2, 16, 4}));
    const auto a = pred.to_vector(), b = expected.action_pred.to_vector();
    ASSERT_EQ(a.size(), b.size());
    double scale = 0, worst = 0;
    for (size_t i = 0; i < a.size(); ++i) {
      scale = std::max(scale, std::abs(double(b[i])));
      worst = std::max(worst, std::abs(double(a[i]) - double(b[i])));
    }
    EXPECT_LE(worst, tolerance * scale) << "max difference " << worst << " at action scale " << scale;
    // The executed steps are the slice n_obs_steps-1 .. of the trajectory.
    EXPECT_EQ(action.to_vector(), pred.narrow(1, 1, 8).contiguous().to_vector());
  }
}

TEST_F(InferCli, BenchmarkPrintsOneJsonLine) {
  write_obs("obs.safetensors", point_cloud_, agent_pos_, noise_);
  const auto r = run_tool(args("obs.safetensors", "act.safetensors") + " --benchmark 3 --threads 1");
  ASSERT_EQ(r.status, 0) << r.output;
  const auto j = nlohmann::json::parse(r.output);
  EXPECT_GT(j.at("ms_per_action_median").get<double>(), 0.0);
  EXPECT_LE(j.at("ms_per_action_min").get<double>(), j.at("ms_per_action_median").get<double>());
  EXPECT_GT(j.at("ms_per_step_median").get<double>(), 0.0);
  EXPECT_EQ(j.at("denoising_steps").get<int>(), 4);
  EXPECT_EQ(j.at("weights").get<std::string>(), "f32");
  // Which kernels ran (the AVX-512 panels on AVX-512 CPUs, else the row kernels of the build's ISA).
  EXPECT_EQ(j.at("kernels").get<std::string>(),
            forediff::infer::plan_kernels_name(forediff::infer::WeightType::kFloat32));
}

TEST_F(InferCli, WithoutNoiseTheSeedDecides) {
  write_obs("obs.safetensors", point_cloud_, agent_pos_, Tensor<float>());
  ASSERT_EQ(run_tool(args("obs.safetensors", "a.safetensors") + " --seed 3").status, 0);
  ASSERT_EQ(run_tool(args("obs.safetensors", "b.safetensors") + " --seed 3").status, 0);
  ASSERT_EQ(run_tool(args("obs.safetensors", "c.safetensors") + " --seed 4").status, 0);
  const auto a = SafetensorsFile::read(path("a.safetensors")).get<float>("action").to_vector();
  EXPECT_EQ(a, SafetensorsFile::read(path("b.safetensors")).get<float>("action").to_vector());
  EXPECT_NE(a, SafetensorsFile::read(path("c.safetensors")).get<float>("action").to_vector());
}

TEST_F(InferCli, NonFiniteObservationIsRejected) {
  Tensor<float> ap = agent_pos_.clone();
  ap.at({1, 0, 3}) = std::numeric_limits<float>::quiet_NaN();
  write_obs("nan.safetensors", point_cloud_, ap, noise_);
  expect_error("nan.safetensors", "non-finite");
  Tensor<float> pc = point_cloud_.clone();
  pc.at({0, 1, 2, 0}) = std::numeric_limits<float>::infinity();
  write_obs("inf.safetensors", pc, agent_pos_, noise_);
  expect_error("inf.safetensors", "non-finite");
}

TEST_F(InferCli, WrongShapesAreRejected) {
  write_obs("frames.safetensors", point_cloud_, Tensor<float>::zeros({2, 3, 9}), noise_);
  expect_error("frames.safetensors", "n_obs_steps");
  write_obs("state.safetensors", point_cloud_, Tensor<float>::zeros({2, 2, 7}), noise_);
  expect_error("state.safetensors", "agent_pos");
  write_obs("noise.safetensors", point_cloud_, agent_pos_, Tensor<float>::zeros({2, 8, 4}));
  expect_error("noise.safetensors", "noise");
  write_obs("missing.safetensors", Tensor<float>(), agent_pos_, noise_);
  expect_error("missing.safetensors", "point_cloud");
}

TEST_F(InferCli, BadFilesAndConfigsAreRejected) {
  { std::ofstream(path("garbage.safetensors")) << "not a safetensors file"; }
  expect_error("garbage.safetensors", "garbage.safetensors");
  expect_error("does_not_exist.safetensors", "does_not_exist");
  // A checkpoint whose config has an unknown key.
  SafetensorsWriter w;
  for (const auto& [name, t] : policy_->full_state_dict()) w.add(name, t);
  nlohmann::json cfg = config_.to_json();
  cfg["mystery_key"] = 1;
  w.write(path("policy.safetensors"), {{"format", kPolicyFormat}, {"config", cfg.dump()}});
  write_obs("obs.safetensors", point_cloud_, agent_pos_, noise_);
  expect_error("obs.safetensors", "mystery_key");
}

// A FIFO (or any file that is not a regular one) is refused at once: opening it for reading once
// waited for a writer that never came.
TEST_F(InferCli, AFifoIsRefusedWithoutBlocking) {
  write_obs("obs.safetensors", point_cloud_, agent_pos_, noise_);
  ASSERT_EQ(::mkfifo(path("fifo").c_str(), 0644), 0);
  const auto r = forediff_test::run_command("timeout 60 " + forediff_test::tool_path("forediff-infer") +
                                            " --checkpoint " + path("fifo") + " --obs " + path("obs.safetensors") +
                                            " --out " + path("out.safetensors") + " 2>&1");
  EXPECT_EQ(r.status, 2) << r.output;
  EXPECT_NE(r.output.find("is not a regular file"), std::string::npos) << r.output;
  EXPECT_FALSE(fs::exists(path("out.safetensors")));
}

// Changed weight bytes fail the checkpoint's checksum: exit 2, no actions written.
TEST_F(InferCli, CorruptWeightsAreRejected) {
  std::vector<uint8_t> bytes = read_file_bytes(path("policy.safetensors"));
  for (size_t i = bytes.size() - 400; i < bytes.size() - 100; ++i) bytes[i] = 0xFF;
  write_file_atomic(path("policy.safetensors"), bytes);
  write_obs("obs.safetensors", point_cloud_, agent_pos_, noise_);
  expect_error("obs.safetensors", "corrupt");
}

// Actions that are not finite (here: finite weights whose action scale divides to infinity) are an
// error, never an action file a robot could execute.
TEST_F(InferCli, NonFiniteActionsAreNeverWritten) {
  SafetensorsWriter w;
  for (auto [name, t] : policy_->full_state_dict()) {
    if (name == "normalizer.params_dict.action.scale") t = Tensor<float>::full(t.shape(), 1e-44f);
    w.add(name, t);
  }
  w.write(path("policy.safetensors"), {{"format", kPolicyFormat}, {"config", config_.to_json().dump()}});
  write_obs("obs.safetensors", point_cloud_, agent_pos_, noise_);
  expect_error("obs.safetensors", "the policy's action");
}

TEST_F(InferCli, UsageErrors) {
  const auto r = run_tool("--checkpoint x --bogus 1");
  EXPECT_EQ(r.status, 2);
  EXPECT_NE(r.output.find("unknown option --bogus"), std::string::npos) << r.output;
  const auto w = run_tool(args("x", "y") + " --weights int4");
  EXPECT_EQ(w.status, 2);
  EXPECT_NE(w.output.find("--weights"), std::string::npos) << w.output;
  const auto m = run_tool("--obs x --out y");
  EXPECT_EQ(m.status, 2);
  EXPECT_NE(m.output.find("--checkpoint"), std::string::npos) << m.output;
}

}  // namespace

namespace {

// tests/reference/gen_image_policy.py: a PyTorch twin of diffusion_policy's hybrid image policy wrote its
// checkpoint, observations (a camera tensor named by its key) and actions.
std::string image_golden(const std::string& name) {
  return std::string(FOREDIFF_GOLDEN_DIR) + "/image_policy_" + name + ".safetensors";
}

}  // namespace

// The image policy gives the twin's actions within 1e-4 of the action scale on the planned path (the
// default, f32) and on its module forward (--weights zoo); a missing camera and a NaN pixel are named.
TEST(InferCliImagePolicy, ReproducesThePyTorchTwin) {
  const fs::path dir = fs::temp_directory_path() / ("forediff_cli_infer_image_" + std::to_string(::getpid()));
  fs::create_directories(dir);
  const std::string out = (dir / "actions.safetensors").string();
  const std::string base =
      "--checkpoint " + image_golden("checkpoint") + " --obs " + image_golden("obs") + " --out " + out;
  const SafetensorsFile want = SafetensorsFile::read(image_golden("expected"));
  for (const std::string weights : {"", " --weights f32", " --weights zoo"}) {
    SCOPED_TRACE(weights);
    const auto r = run_tool(base + weights);
    ASSERT_EQ(r.status, 0) << r.output;
    const SafetensorsFile got = SafetensorsFile::read(out);
    const Tensor<float> a = got.get<float>("action_pred"), b = want.get<float>("action_pred");
    ASSERT_EQ(a.shape(), b.shape());
    float scale = 0, err = 0;
    for (int64_t i = 0; i < b.numel(); ++i) {
      scale = std::max(scale, std::abs(b.data()[i]));
      err = std::max(err, std::abs(a.data()[i] - b.data()[i]));
    }
    EXPECT_LE(err, 1e-4f * scale);
    fs::remove(out);
  }

  const SafetensorsFile obs = SafetensorsFile::read(image_golden("obs"));
  SafetensorsWriter w;
  w.add("agent_pos", obs.get<float>("agent_pos"));
  w.add("noise", obs.get<float>("noise"));
  const std::string no_camera = (dir / "no_camera.safetensors").string();
  w.write(no_camera);
  const auto missing =
      run_tool("--checkpoint " + image_golden("checkpoint") + " --obs " + no_camera + " --out " + out);
  EXPECT_EQ(missing.status, 2) << missing.output;
  EXPECT_NE(missing.output.find("has no 'image' tensor"), std::string::npos) << missing.output;
  Tensor<float> image = obs.get<float>("image").clone();
  image.data()[5] = std::numeric_limits<float>::quiet_NaN();
  SafetensorsWriter n;
  n.add("agent_pos", obs.get<float>("agent_pos"));
  n.add("image", image);
  const std::string nan_pixel = (dir / "nan_pixel.safetensors").string();
  n.write(nan_pixel);
  const auto nan =
      run_tool("--checkpoint " + image_golden("checkpoint") + " --obs " + nan_pixel + " --out " + out);
  EXPECT_EQ(nan.status, 2) << nan.output;
  EXPECT_NE(nan.output.find("images 'image'"), std::string::npos) << nan.output;
  EXPECT_FALSE(fs::exists(out));
  fs::remove_all(dir);
}

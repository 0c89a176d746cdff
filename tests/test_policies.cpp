// Whole-policy parity with the independent PyTorch twin (tests/reference/torch_policies.py, golden files
// from gen_policies.py): encoder features, U-Net outputs, predict_action (legacy and corrected DDIM),
// compute_loss and every parameter gradient, for dp3 / foresight (early, mid, none) / lowdim with prediction
// type sample and dp3 (epsilon) / foresight (v_prediction), and for the flow generator (flowpolicy as
// released and with the stop-gradient, foresight on flow: Euler sampling, consistency flow matching), in
// float and double; consistency distillation (manicm of a dp3 teacher, as released and with the corrected
// solver noise; a foresight student of a foresight teacher): the loss, the student's gradients, the target
// update and LCM sampling in 1 and 4 steps; SDM Policy's score distillation (as released, with x_g detached
// in the fake-score loss, corrected): both losses, the generator's and the fake score's gradients of one
// batch in a generator epoch and in one without, and the generator sampled in one step and by DDIM; plus
// strict loading of the full-size DP3 MetaWorld state dict
// and its error paths.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <fstream>
#include <iostream>
#include <set>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/io/safetensors.hpp"
#include "forediff/models/consistency_distillation.hpp"
#include "forediff/models/diffusion_policy.hpp"
#include "forediff/models/score_distillation.hpp"
#include "forediff/nn/state_dict.hpp"

using namespace forediff;

namespace {

const char* const kDataPrefixes[] = {"normalizer.", "obs.",     "batch.", "encode.",
                                     "unet.",       "predict.", "loss.",  "grad."};

bool is_parameter_key(const std::string& k) {
  for (const char* p : kDataPrefixes)
    if (k.rfind(p, 0) == 0) return false;
  return true;
}

std::string golden_path(const std::string& name) {
  return std::string(FOREDIFF_GOLDEN_DIR) + "/policies_" + name + ".safetensors";
}

// max |a - e| / max(max |e|, floor): one relative figure per tensor.
template <class T>
double relative_error(const Tensor<T>& actual, const Tensor<T>& expected, double floor = 0) {
  EXPECT_EQ(to_string(actual.shape()), to_string(expected.shape()));
  if (actual.shape() != expected.shape()) return INFINITY;
  const std::vector<T> a = actual.contiguous().to_vector(), e = expected.contiguous().to_vector();
  double err = 0, scale = floor;
  for (size_t i = 0; i < a.size(); ++i) {
    if (!std::isfinite(static_cast<double>(a[i]))) return INFINITY;
    err = std::max(err, std::abs(static_cast<double>(a[i]) - static_cast<double>(e[i])));
    scale = std::max(scale, std::abs(static_cast<double>(e[i])));
  }
  return scale > 0 ? err / scale : err;
}

// Tolerances per precision: single evaluations, 10-step trajectories, gradients.
template <class T>
struct Tol;
template <>
struct Tol<double> {
  static constexpr double single = 1e-9, trajectory = 1e-9, grad = 1e-9;
  static constexpr const char* tag = "f64";
};
template <>
struct Tol<float> {
  static constexpr double single = 1e-5, trajectory = 1e-4, grad = 1e-4;
  static constexpr const char* tag = "f32";
};

template <class T>
class GoldenPolicy {
 public:
  explicit GoldenPolicy(const std::string& file) : file_(SafetensorsFile::read(file)) {
    config_ = PolicyConfig::from_json(nlohmann::json::parse(file_.metadata().at("config")));
  }
  const PolicyConfig& config() const { return config_; }
  Tensor<T> get(const std::string& name) const { return file_.get<T>(name); }
  bool has(const std::string& name) const { return file_.contains(name); }
  const SafetensorsFile& file() const { return file_; }
  std::vector<int64_t> get_ints(const std::string& name) const {
    return file_.get<int64_t>(name).to_vector();
  }
  // Names a checkpoint of this policy holds: parameters and the normaliser.
  std::set<std::string> checkpoint_names() const {
    std::set<std::string> out;
    for (const auto& k : file_.names())
      if (is_parameter_key(k) || k.rfind("normalizer.", 0) == 0) out.insert(k);
    return out;
  }
  size_t count_prefix(const std::string& prefix) const {
    size_t n = 0;
    for (const auto& k : file_.names()) n += k.rfind(prefix, 0) == 0;
    return n;
  }

  // A policy with the file's parameters (strict) and normaliser; legacy picks the DDIM direction term.
  std::unique_ptr<DiffusionPolicy<T>> make_policy(bool legacy) const {
    PolicyConfig c = config_;
    c.noise_scheduler.legacy_sample_direction = legacy;
    Generator gen(123);
    auto p = std::make_unique<DiffusionPolicy<T>>(c, gen);
    TensorSource<T> src;
    for (const auto& n : file_.names())
      if (is_parameter_key(n)) src.names.push_back(n);
    src.shape = [this](const std::string& n) { return file_.shape(n); };
    src.get = [this](const std::string& n) { return file_.get<T>(n); };
    const LoadStateDictReport r = load_state_dict(*p, src, LoadOptions{});
    EXPECT_TRUE(r.ok()) << r.summary();
    std::map<std::string, Tensor<T>> norm;
    for (const auto& n : file_.names())
      if (n.rfind("normalizer.", 0) == 0) norm.emplace(n, file_.get<T>(n));
    p->normalizer().load_state_dict(norm);
    return p;
  }

  Observation<T> observation() const {
    Observation<T> o;
    if (has("obs.point_cloud")) o.point_cloud = get("obs.point_cloud");
    o.agent_pos = get("obs.agent_pos");
    return o;
  }

 private:
  SafetensorsFile file_;
  PolicyConfig config_;
};

void report(const std::string& what, double err, double tol) {
  std::cout << "  " << what << ": rel err " << err << " (tol " << tol << ")\n";
  EXPECT_LE(err, tol) << what;
}

template <class T>
void check_case(const std::string& name) {
  const std::string full = name + "_" + Tol<T>::tag;
  SCOPED_TRACE(full);
  std::cout << full << "\n";
  GoldenPolicy<T> g(golden_path(full));
  const PolicyConfig& cfg = g.config();
  auto policy = g.make_policy(true);
  const Observation<T> obs = g.observation();
  const bool fore = cfg.uses_foresight();
  const int64_t to = cfg.n_obs_steps;
  const int64_t batch = obs.agent_pos.size(0);

  // The C++ policy writes back exactly the PyTorch names, with the loaded values.
  {
    std::set<std::string> mine;
    const StateDict<T> sd = policy->full_state_dict();
    for (const auto& [k, v] : sd) mine.insert(k);
    EXPECT_EQ(mine, g.checkpoint_names());
    for (const auto& [k, v] : sd) EXPECT_EQ(relative_error(v, g.get(k)), 0.0) << k;
  }

  // ---- encoder features
  {
    NoGradGuard ng;
    const auto c = policy->encode(obs, cfg.uses_point_cloud());
    report("global_cond", relative_error(c.global_cond.value(), g.get("encode.global_cond")), Tol<T>::single);
    const Tensor<T> frames = g.get("encode.frame_features");  // [B, To+1, F]
    if (cfg.uses_point_cloud()) {
      report("future_feature", relative_error(c.future_feature.value(), frames.select(1, to).contiguous()),
             Tol<T>::single);
    }
    if (fore)
      report("foresight G_hat", relative_error(c.foresight.value(), g.get("encode.foresight")),
             Tol<T>::single);
  }
  // ---- U-Net at fixed timesteps
  {
    NoGradGuard ng;
    const auto c = policy->encode(obs, false);
    const Variable<T> traj(g.get("unet.trajectory"));
    for (int t : {0, 37, 99}) {
      const Variable<T> out = policy->denoise(traj, Tensor<T>::full({batch}, static_cast<T>(t)), c);
      report("unet t=" + std::to_string(t),
             relative_error(out.value(), g.get("unet.out_t" + std::to_string(t))), Tol<T>::single);
    }
    const Tensor<T> mixed = g.get("unet.mixed_timesteps");
    const Tensor<T> ext = fore && cfg.foresight.injection != ForesightInjection::kNone ? c.foresight.value() : Tensor<T>();
    const Variable<T> out =
        policy->model->forward(traj, mixed, c.global_cond, ext.defined() ? Variable<T>(ext) : Variable<T>());
    report("unet mixed timesteps (model->forward)", relative_error(out.value(), g.get("unet.out_mixed")),
           Tol<T>::single);
  }
  // ---- predict_action from given noise: Euler steps of the flow, or 10 DDIM steps with either direction
  const Tensor<T> noise = g.get("predict.noise");
  const bool flow = cfg.generator == GeneratorKind::kFlow;
  if (flow) {
    SampleOptions<T> so;
    so.initial_noise = &noise;
    const PolicyOutput<T> out = policy->predict_action(obs, so);
    report("predict_action flow action_pred", relative_error(out.action_pred, g.get("predict.flow.action_pred")),
           Tol<T>::trajectory);
    report("predict_action flow action", relative_error(out.action, g.get("predict.flow.action")), Tol<T>::trajectory);
  }
  for (bool legacy : {true, false}) {
    if (flow) break;
    auto p = legacy ? std::move(policy) : g.make_policy(false);
    SampleOptions<T> so;
    so.initial_noise = &noise;
    const PolicyOutput<T> out = p->predict_action(obs, so);
    const std::string tag = legacy ? "legacy" : "corrected";
    report("predict_action " + tag + " action_pred",
           relative_error(out.action_pred, g.get("predict." + tag + ".action_pred")), Tol<T>::trajectory);
    report("predict_action " + tag + " action",
           relative_error(out.action, g.get("predict." + tag + ".action")), Tol<T>::trajectory);
    policy = std::move(p);
  }
  // ---- compute_loss and gradients
  {
    PolicyBatch<T> b;
    b.obs = obs;
    b.action = g.get("batch.action");
    const Tensor<T> ln = g.get("loss.noise");
    LossOptions<T> lo;
    lo.noise = &ln;
    std::vector<int64_t> ts;
    std::vector<double> flow_times;
    if (flow) {
      flow_times = g.file().template get<double>("loss.flow_times").to_vector();
      lo.flow_times = &flow_times;
    } else {
      ts = g.get_ints("loss.timesteps");
      lo.timesteps = &ts;
    }
    policy->zero_grad();
    LossTerms<T> terms = policy->compute_loss(b, lo);
    terms.loss.backward();
    auto scalar_err = [](double a, double e) { return std::abs(a - e) / std::max(std::abs(e), 1e-30); };
    report("L_diff", scalar_err(terms.diffusion_loss, g.get("loss.diffusion").data()[0]), Tol<T>::single);
    if (fore)
      report("L_cons", scalar_err(terms.consistency_loss, g.get("loss.consistency").data()[0]),
             Tol<T>::single);
    report("loss total", scalar_err(terms.loss.value().item(), g.get("loss.total").data()[0]),
           Tol<T>::single);
    EXPECT_DOUBLE_EQ(terms.beta, fore ? 0.1 : 0.0);

    double global = 0;
    const auto params = policy->named_parameters();
    for (const auto& [n, v] : params) {
      const std::vector<T> e = g.get("grad." + n).to_vector();
      for (T x : e) global = std::max(global, std::abs(static_cast<double>(x)));
    }
    ASSERT_GT(global, 0);
    double worst = 0;
    std::string worst_name;
    size_t count = 0;
    for (const auto& [n, v] : params) {
      if (n.rfind("model.var_est.", 0) == 0) {
        // FlowPolicy's variance head is never evaluated: no gradient here, none (zeros) in PyTorch.
        EXPECT_FALSE(v.grad().defined()) << n;
        EXPECT_EQ(relative_error(g.get("grad." + n), Tensor<T>::zeros(v.value().shape())), 0.0) << n;
        ++count;
        continue;
      }
      ASSERT_TRUE(v.grad().defined()) << n << " got no gradient";
      // Gradients that vanish in exact arithmetic (biases right before a norm) are compared against a
      // floor of 1e-3 of the largest gradient.
      const double err = relative_error(v.grad(), g.get("grad." + n), 1e-3 * global);
      EXPECT_LE(err, Tol<T>::grad) << "gradient of " << n;
      if (err > worst) worst = err, worst_name = n;
      ++count;
    }
    std::cout << "  gradients: " << count << " tensors, worst rel err " << worst << " (" << worst_name
              << ")\n";
    EXPECT_EQ(count, g.count_prefix("grad."));
  }
}

class PolicyParity : public ::testing::TestWithParam<std::string> {};

TEST_P(PolicyParity, Double) { check_case<double>(GetParam()); }
TEST_P(PolicyParity, Float) { check_case<float>(GetParam()); }

INSTANTIATE_TEST_SUITE_P(Cases, PolicyParity,
                         ::testing::Values("dp3", "dp3_color", "foresight_early", "foresight_mid",
                                           "foresight_none", "lowdim", "dp3_epsilon", "foresight_vpred",
                                           "flowpolicy", "flowpolicy_sg", "foresight_flow"));

// ---- consistency distillation against the twin (gen_policies.py's distill_* files)
template <class T>
StateDict<T> tensors_under(const SafetensorsFile& f, const std::string& prefix, bool strip) {
  StateDict<T> out;
  for (const auto& n : f.names())
    if (n.rfind(prefix, 0) == 0) out.emplace(strip ? n.substr(prefix.size()) : n, f.get<T>(n));
  return out;
}

// The teacher of a distillation golden file: its config (metadata "teacher_config"), its parameters (the
// plain names; those under "student." and `second_network` belong to the other networks) and normaliser.
template <class T>
std::shared_ptr<DiffusionPolicy<T>> golden_teacher(const SafetensorsFile& f, const std::string& second_network) {
  const PolicyConfig tc = PolicyConfig::from_json(nlohmann::json::parse(f.metadata().at("teacher_config")));
  Generator gen(5);
  auto teacher = std::make_shared<DiffusionPolicy<T>>(tc, gen);
  StateDict<T> params;
  for (const auto& n : f.names())
    if (is_parameter_key(n) && n.rfind("student.", 0) != 0 && n.rfind(second_network, 0) != 0)
      params.emplace(n, f.get<T>(n));
  EXPECT_TRUE(load_state_dict(*teacher, params, LoadOptions{}).ok());
  teacher->normalizer().load_state_dict(tensors_under<T>(f, "normalizer.", false));
  return teacher;
}

template <class T>
void check_distillation(const std::string& name) {
  const std::string full = name + "_" + Tol<T>::tag;
  SCOPED_TRACE(full);
  std::cout << "distill_" << full << "\n";
  const SafetensorsFile f = SafetensorsFile::read(std::string(FOREDIFF_GOLDEN_DIR) + "/distill_" + full + ".safetensors");
  const PolicyConfig sc = PolicyConfig::from_json(nlohmann::json::parse(f.metadata().at("config")));
  Generator gen(5);
  const auto teacher = golden_teacher<T>(f, "target.");

  DiffusionPolicy<T> student(sc, gen);
  ConsistencyDistillation<T> cd(teacher, student);
  // The student starts as the teacher (encoder, U-Net, normaliser), and so does the target.
  for (const auto& [n, v] : student.full_state_dict()) EXPECT_EQ(relative_error(v, f.get<T>(n)), 0.0) << n;
  for (const auto& [n, v] : cd.target().state_dict()) EXPECT_EQ(relative_error(v, f.get<T>("model." + n)), 0.0) << n;
  // Mid-training weights: the student's and the target's U-Nets moved apart from the teacher's.
  ASSERT_TRUE(load_state_dict(*student.model, tensors_under<T>(f, "student.model.", true), LoadOptions{}).ok());
  ASSERT_TRUE(load_state_dict(cd.target(), tensors_under<T>(f, "target.", true), LoadOptions{}).ok());

  PolicyBatch<T> batch;
  if (f.contains("obs.point_cloud")) batch.obs.point_cloud = f.get<T>("obs.point_cloud");
  batch.obs.agent_pos = f.get<T>("obs.agent_pos");
  batch.action = f.get<T>("batch.action");
  const Tensor<T> noise = f.get<T>("loss.noise");
  const std::vector<int64_t> index = f.get<int64_t>("loss.solver_indices").to_vector();
  DistillationLossOptions<T> lo;
  lo.noise = &noise;
  lo.solver_indices = &index;
  student.zero_grad();
  LossTerms<T> terms = cd.loss(student, batch, lo);
  terms.loss.backward();
  auto scalar_err = [](double a, double e) { return std::abs(a - e) / std::max(std::abs(e), 1e-30); };
  report("L_distill", scalar_err(terms.diffusion_loss, f.get<T>("loss.distill").data()[0]), Tol<T>::single);
  report("loss total", scalar_err(terms.loss.value().item(), f.get<T>("loss.total").data()[0]), Tol<T>::single);
  if (sc.uses_foresight())
    report("L_cons", scalar_err(terms.consistency_loss, f.get<T>("loss.consistency").data()[0]), Tol<T>::single);
  // Gradients reach the student's U-Net (and head) only: the encoder is the teacher's, frozen.
  const auto trainable = ConsistencyDistillation<T>::trainable_parameters(student);
  double global = 0;
  for (const auto& [n, v] : trainable)
    for (T x : f.get<T>("grad." + n).to_vector()) global = std::max(global, std::abs(static_cast<double>(x)));
  ASSERT_GT(global, 0);
  double worst = 0;
  for (const auto& [n, v] : trainable) {
    ASSERT_TRUE(v.grad().defined()) << n;
    const double err = relative_error(v.grad(), f.get<T>("grad." + n), 1e-3 * global);
    EXPECT_LE(err, Tol<T>::grad) << "gradient of " << n;
    worst = std::max(worst, err);
  }
  std::cout << "  gradients: " << trainable.size() << " tensors, worst rel err " << worst << "\n";
  for (const auto& [n, v] : student.obs_encoder->named_parameters()) EXPECT_FALSE(v.grad().defined()) << n;

  // One target update: target = d target + (1 - d) student.
  {
    const std::string key = "final_conv.1.weight";
    const Tensor<T> before = cd.target().state_dict().at(key).clone();
    cd.update_target(student);
    const Tensor<T> after = cd.target().state_dict().at(key), s = student.model->state_dict().at(key);
    const T d = static_cast<T>(sc.consistency.target_ema_decay), one_minus = static_cast<T>(1.0 - sc.consistency.target_ema_decay);
    for (int64_t i = 0; i < after.numel(); ++i)
      ASSERT_EQ(after.data()[i], before.data()[i] * d + s.data()[i] * one_minus);
  }

  // LCM sampling: one step through predict_action, four through the schedule with the twin's draws.
  const Tensor<T> start = f.get<T>("predict.noise");
  SampleOptions<T> so;
  so.initial_noise = &start;
  const PolicyOutput<T> one = student.predict_action(batch.obs, so);
  report("LCM 1 step action_pred", relative_error(one.action_pred, f.get<T>("predict.lcm1.action_pred")), Tol<T>::trajectory);
  report("LCM 1 step action", relative_error(one.action, f.get<T>("predict.lcm1.action")), Tol<T>::trajectory);
  const SamplingSchedule four = lcm_schedule(sc.noise_scheduler, sc.consistency, 4);
  ASSERT_EQ(four.times, (std::vector<double>{99, 75, 49, 25}));
  {
    NoGradGuard ng;
    const auto cond = student.encode(batch.obs, false);
    Tensor<T> x = start.clone();
    for (size_t i = 0; i < four.size(); ++i) {
      const Tensor<T> out = student.denoise(Variable<T>(x), Tensor<T>::full({x.size(0)}, static_cast<T>(four.times[i])), cond).value();
      const Tensor<T> z = i + 1 < four.size() ? f.get<T>("predict.lcm4.step_noise." + std::to_string(i)) : Tensor<T>();
      x = apply_reverse_step(four.rule, four.factors[i], out, x, nullptr, z.defined() ? &z : nullptr, "test").prev_sample;
    }
    const PolicyOutput<T> out = student.finish(x);
      // Between LCM steps the factors fold sqrt(abar_next) into c_out and c_skip (one float32 rounding
    // diffusers does not make): a float32 ulp of a coefficient, above the double tolerance.
    report("LCM 4 steps action_pred", relative_error(out.action_pred, f.get<T>("predict.lcm4.action_pred")),
           std::max(Tol<T>::trajectory, 1e-6));
  }
}

class DistillationParity : public ::testing::TestWithParam<std::string> {};
TEST_P(DistillationParity, Double) { check_distillation<double>(GetParam()); }
TEST_P(DistillationParity, Float) { check_distillation<float>(GetParam()); }
INSTANTIATE_TEST_SUITE_P(Cases, DistillationParity, ::testing::Values("manicm", "manicm_eps", "foresight_cd"));

TEST(Distillation, MismatchedTeacherIsANamedError) {
  PolicyConfig tc = PolicyConfig::defaults_for(PolicyKind::kDp3);
  tc.down_dims = {16, 32};
  tc.horizon = 4;
  tc.n_action_steps = 3;
  Generator gen(1);
  auto teacher = std::make_shared<DiffusionPolicy<float>>(tc, gen);
  PolicyConfig sc = PolicyConfig::defaults_for(PolicyKind::kManiCM);
  sc.down_dims = {16, 48};
  DiffusionPolicy<float> student(sc, gen);
  try {
    ConsistencyDistillation<float> cd(teacher, student);
    ADD_FAILURE() << "no error";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("down_dims"), std::string::npos) << e.what();
  }
  sc.down_dims = tc.down_dims;
  DiffusionPolicy<float> dp3_student(tc, gen);
  EXPECT_THROW(ConsistencyDistillation<float>(teacher, dp3_student), Error);  // not a distilled member
  DiffusionPolicy<float> ok(sc, gen);
  EXPECT_NO_THROW(ConsistencyDistillation<float>(teacher, ok));
  try {
    ok.compute_loss(PolicyBatch<float>{});
    ADD_FAILURE() << "no error";
  } catch (const Error& e) {  // distilled members have no loss of their own
    EXPECT_NE(std::string(e.what()).find("distillation"), std::string::npos) << e.what();
  }
}

// ---- SDM Policy's score distillation against the twin (gen_policies.py's sdm_* files)
// The worst relative error of each gradient tensor against the file's `prefix` + name, with a floor of
// 1e-3 of the largest gradient under that prefix (a tensor of zeros in the file is compared absolutely).
template <class T>
double gradient_error(const SafetensorsFile& f, const std::string& prefix,
                      const std::vector<std::pair<std::string, Tensor<T>>>& grads, double tol = Tol<T>::grad) {
  double global = 0;
  for (const auto& [n, g] : grads)
    for (T x : f.get<T>(prefix + n).to_vector()) global = std::max(global, std::abs(static_cast<double>(x)));
  double worst = 0;
  for (const auto& [n, g] : grads) {
    const Tensor<T> expected = f.get<T>(prefix + n);
    const Tensor<T> actual = g.defined() ? g : Tensor<T>::zeros(expected.shape());
    const double err = global > 0 ? relative_error(actual, expected, 1e-3 * global) : relative_error(actual, expected);
    EXPECT_LE(err, tol) << prefix << n;
    worst = std::max(worst, err);
  }
  return worst;
}

template <class T>
std::vector<std::pair<std::string, Tensor<T>>> gradients_of(const NamedParameters<T>& params, const std::string& strip = "") {
  std::vector<std::pair<std::string, Tensor<T>>> out;
  for (const auto& [n, v] : params) out.emplace_back(n.substr(strip.size()), v.grad().defined() ? v.grad().clone() : Tensor<T>());
  return out;
}

template <class T>
void check_sdm(const std::string& name) {
  const std::string full = name + "_" + Tol<T>::tag;
  SCOPED_TRACE(full);
  std::cout << "sdm_" << full << "\n";
  const SafetensorsFile f = SafetensorsFile::read(std::string(FOREDIFF_GOLDEN_DIR) + "/sdm_" + full + ".safetensors");
  const PolicyConfig sc = PolicyConfig::from_json(nlohmann::json::parse(f.metadata().at("config")));
  Generator gen(5);
  const auto teacher = golden_teacher<T>(f, "fake.");

  DiffusionPolicy<T> student(sc, gen);
  ScoreDistillation<T> sd(teacher, student);
  // The generator starts as the teacher (encoder, U-Net, normaliser), and so does the fake score.
  for (const auto& [n, v] : student.full_state_dict()) EXPECT_EQ(relative_error(v, f.get<T>(n)), 0.0) << n;
  for (const auto& [n, v] : sd.fake_score().state_dict()) EXPECT_EQ(relative_error(v, f.get<T>("model." + n)), 0.0) << n;
  // Mid-training weights: the generator's and the fake score's U-Nets moved apart from the teacher's.
  ASSERT_TRUE(load_state_dict(*student.model, tensors_under<T>(f, "student.model.", true), LoadOptions{}).ok());
  ASSERT_TRUE(load_state_dict(sd.fake_score(), tensors_under<T>(f, "fake.", true), LoadOptions{}).ok());

  PolicyBatch<T> batch;
  batch.obs.point_cloud = f.get<T>("obs.point_cloud");
  batch.obs.agent_pos = f.get<T>("obs.agent_pos");  // no action: SDM's losses read none
  const Tensor<T> z = f.get<T>("loss.generator_noise"), eps = f.get<T>("loss.score_noise");
  const std::vector<int64_t> index = f.get<int64_t>("loss.score_indices").to_vector();
  auto scalar_err = [](double a, double e) { return std::abs(a - e) / std::max(std::abs(e), 1e-30); };
  const NamedParameters<T> g_params = ScoreDistillation<T>::generator_parameters(student);
  for (int64_t epoch : {0, 1}) {
    SCOPED_TRACE("epoch " + std::to_string(epoch));
    const std::string e = "epoch" + std::to_string(epoch) + ".";
    student.zero_grad();
    sd.fake_score().zero_grad();
    ScoreDistillationLossOptions<T> lo;
    lo.generator_noise = &z;
    lo.score_noise = &eps;
    lo.score_indices = &index;
    lo.epoch = epoch;
    const ScoreDistillationTerms<T> terms = sd.loss(student, batch, lo);
    EXPECT_EQ(terms.updates_generator, epoch % sc.score_distillation.generator_every_epochs == 0);
    // L_G is the square of g, a difference of two scores scaled by 1 / sigma_t^2 that differ by the
    // fake-real gap only: the U-Net outputs' rounding reaches it amplified, as a gradient's does.
    report("L_G", scalar_err(terms.generator_loss.value().item(), f.get<T>("loss." + e + "generator").data()[0]),
           Tol<T>::grad);
    report("L_D", scalar_err(terms.fake_score_loss.value().item(), f.get<T>("loss." + e + "fake_score").data()[0]),
           Tol<T>::single);
    int generator_steps = 0;
    sd.backward(terms, student, [&] {
      ++generator_steps;
      // L_G's gradient is g / N through G: g's amplified rounding (above) in every entry.
      const double worst = gradient_error<T>(f, "grad." + e + "step.", gradients_of(g_params), 5 * Tol<T>::grad);
      std::cout << "  generator step gradients: worst rel err " << worst << "\n";
    });
    EXPECT_EQ(generator_steps, terms.updates_generator ? 1 : 0);
    const double left = gradient_error<T>(f, "grad." + e + "left.", gradients_of(g_params));
    const double fake = gradient_error<T>(f, "grad." + e + "fake.", gradients_of(sd.fake_score_parameters()));
    std::cout << "  gradients left in the generator: worst rel err " << left << "; fake score's: " << fake << "\n";
    for (const auto& [n, v] : student.obs_encoder->named_parameters()) EXPECT_FALSE(v.grad().defined()) << n;
    for (const auto& [n, v] : sd.real_score().named_parameters()) EXPECT_FALSE(v.grad().defined()) << n;
  }

  // The generator sampled: one call at generator_timestep (clamped), and the released 10-step DDIM.
  const Tensor<T> start = f.get<T>("predict.noise");
  PolicyConfig one = sc, ddim = sc;
  one.score_distillation.sampler = ScoreDistilledSampler::kOneStep;
  one.num_inference_steps = 1;
  ddim.score_distillation.sampler = ScoreDistilledSampler::kDdim;
  ddim.num_inference_steps = 10;
  for (const auto& [cfg, tag] : {std::pair<PolicyConfig, std::string>{one, "one_step"}, {ddim, "ddim"}}) {
    DiffusionPolicy<T> p(cfg, gen);
    p.copy_state_from(student);
    p.normalizer() = student.normalizer();
    EXPECT_EQ(p.sampling_schedule().size(), tag == "one_step" ? 1u : 10u);
    SampleOptions<T> so;
    so.initial_noise = &start;
    const PolicyOutput<T> out = p.predict_action(batch.obs, so);
    report(tag + " action_pred", relative_error(out.action_pred, f.get<T>("predict." + tag + ".action_pred")),
           Tol<T>::trajectory);
    report(tag + " action", relative_error(out.action, f.get<T>("predict." + tag + ".action")), Tol<T>::trajectory);
  }
}

class SdmParity : public ::testing::TestWithParam<std::string> {};
TEST_P(SdmParity, Double) { check_sdm<double>(GetParam()); }
TEST_P(SdmParity, Float) { check_sdm<float>(GetParam()); }
INSTANTIATE_TEST_SUITE_P(Cases, SdmParity, ::testing::Values("released", "detached", "corrected"));

TEST(ScoreDistillation, ErrorsAreNamed) {
  PolicyConfig tc = PolicyConfig::defaults_for(PolicyKind::kDp3);
  tc.down_dims = {16, 32};
  tc.horizon = 4;
  tc.n_action_steps = 3;
  Generator gen(1);
  auto teacher = std::make_shared<DiffusionPolicy<float>>(tc, gen);
  PolicyConfig sc = PolicyConfig::defaults_for(PolicyKind::kSdm);
  EXPECT_EQ(sc.horizon, 4);
  EXPECT_EQ(sc.n_action_steps, 3);
  EXPECT_EQ(sc.num_inference_steps, 1);  // one generator call (the shipped 10-step rollout is the switch)
  sc.down_dims = {16, 48};
  {
    DiffusionPolicy<float> student(sc, gen);
    try {
      ScoreDistillation<float> sd(teacher, student);
      ADD_FAILURE() << "no error";
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find("down_dims"), std::string::npos) << e.what();
    }
  }
  sc.down_dims = tc.down_dims;
  DiffusionPolicy<float> dp3_student(tc, gen);
  EXPECT_THROW(ScoreDistillation<float>(teacher, dp3_student), Error);  // not a score-distilled member
  DiffusionPolicy<float> ok(sc, gen);
  EXPECT_NO_THROW(ScoreDistillation<float>(teacher, ok));
  try {
    ok.compute_loss(PolicyBatch<float>{});
    ADD_FAILURE() << "no error";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("score distillation"), std::string::npos) << e.what();
  }
  // Config: strict keys, the one-step sampler takes one step, and the generator belongs to sdm.
  auto expect_config_error = [](const nlohmann::json& j, const std::string& needle) {
    try {
      PolicyConfig::from_json(j);
      ADD_FAILURE() << "no error for " << j.dump();
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << e.what();
    }
  };
  expect_config_error({{"policy", "sdm"}, {"score_distillation", {{"sampler", "lcm"}}}}, "score_distillation.sampler");
  expect_config_error({{"policy", "sdm"}, {"score_distillation", {{"every", 5}}}}, "score_distillation.every");
  expect_config_error({{"policy", "sdm"}, {"score_distillation", {{"detach_fake_score_target", 1}}}},
                      "detach_fake_score_target");
  expect_config_error({{"policy", "sdm"}, {"score_distillation", {{"sampler", "one_step"}}}, {"num_inference_steps", 4}},
                      "one_step");
  expect_config_error({{"policy", "sdm"}, {"score_distillation", {{"generator_every_epochs", 0}}}},
                      "generator_every_epochs");
  expect_config_error({{"policy", "dp3"}, {"score_distillation", nlohmann::json::object()}}, "score_distillation");
  expect_config_error({{"policy", "manicm"}, {"generator", "score_distilled"}}, "sdm");
  expect_config_error({{"policy", "sdm"}, {"generator", "diffusion"}}, "dp3");
  expect_config_error({{"policy", "foresight"}, {"generator", "score_distilled"}}, "sdm");
  const PolicyConfig one =
      PolicyConfig::from_json({{"policy", "sdm"}, {"score_distillation", {{"sampler", "one_step"}}}});
  EXPECT_EQ(one.num_inference_steps, 1);
  EXPECT_EQ(PolicyConfig::from_json(one.to_json()).to_json(), one.to_json());
}

// ---- loading errors name the key
TEST(PolicyLoad, MissingKeyNamesIt) {
  GoldenPolicy<double> g(golden_path("foresight_early_f64"));
  Generator gen(1);
  DiffusionPolicy<double> p(g.config(), gen);
  StateDict<double> sd = p.state_dict();
  const std::string key = "model.feature_predictor.model.2.weight";
  ASSERT_EQ(sd.erase(key), 1u);
  try {
    load_state_dict(p, sd);
    FAIL() << "no error for a missing key";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find(key), std::string::npos) << e.what();
  }
}

TEST(PolicyLoad, ShapeMismatchNamesIt) {
  GoldenPolicy<double> g(golden_path("dp3_f64"));
  Generator gen(1);
  DiffusionPolicy<double> p(g.config(), gen);
  StateDict<double> sd = p.state_dict();
  const std::string key = "model.up_modules.0.0.residual_conv.weight";
  ASSERT_TRUE(sd.count(key));
  sd[key] = Tensor<double>({64, 127, 1});
  try {
    load_state_dict(p, sd);
    FAIL() << "no error for a shape mismatch";
  } catch (const Error& e) {
    const std::string msg = e.what();
    EXPECT_NE(msg.find(key), std::string::npos) << msg;
    EXPECT_NE(msg.find("127"), std::string::npos) << msg;
  }
}

TEST(PolicyLoad, UnexpectedKeyNamesIt) {
  GoldenPolicy<double> g(golden_path("dp3_f64"));
  Generator gen(1);
  DiffusionPolicy<double> p(g.config(), gen);
  StateDict<double> sd = p.state_dict();
  sd["model.pose_predictor.layers.0.weight"] = Tensor<double>({2, 2});
  EXPECT_THROW(load_state_dict(p, sd), Error);
  try {
    load_state_dict(p, sd);
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("model.pose_predictor.layers.0.weight"), std::string::npos)
        << e.what();
  }
  // The release's unused modules load when ignored by prefix.
  LoadOptions opt;
  opt.ignore_prefixes = {"model.pose_predictor."};
  const LoadStateDictReport r = load_state_dict(p, sd, opt);
  EXPECT_TRUE(r.ok());
  EXPECT_EQ(r.ignored.size(), 1u);
}

// ---- full-size DP3 MetaWorld: the published names and shapes load strictly into the default config
TEST(PolicyLoad, FullSizeDp3MetaworldLoadsStrictly) {
  // DP3's parameter names and shapes (tests/data/README.md names the upstream source).
  const std::string shapes_path =
      std::string(FOREDIFF_SOURCE_DIR) + "/tests/data/dp3_metaworld_state_dict_shapes.json";
  std::ifstream f(shapes_path);
  ASSERT_TRUE(f) << "cannot read " << shapes_path;
  const nlohmann::json shapes = nlohmann::json::parse(f);
  ASSERT_GT(shapes.size(), 100u);

  PolicyConfig cfg;  // defaults: dp3, MetaWorld sizes
  ASSERT_EQ(cfg.policy, PolicyKind::kDp3);
  cfg.num_inference_steps = 2;
  Generator gen(7);
  DiffusionPolicy<float> policy(cfg, gen);

  // The module's own names and shapes are exactly the published ones.
  std::map<std::string, Shape> mine;
  for (const auto& [n, v] : policy.named_parameters()) mine[n] = v.shape();
  for (const auto& [n, b] : policy.named_buffers()) mine[n] = b->shape();
  std::map<std::string, Shape> theirs;
  for (auto it = shapes.begin(); it != shapes.end(); ++it) theirs[it.key()] = it.value().get<Shape>();
  EXPECT_EQ(mine.size(), theirs.size());
  for (const auto& [n, s] : theirs) {
    auto m = mine.find(n);
    if (m == mine.end()) {
      ADD_FAILURE() << "module lacks " << n;
      continue;
    }
    EXPECT_EQ(to_string(m->second), to_string(s)) << n;
  }

  // Random weights made on demand, by name and shape, from the JSON.
  TensorSource<float> src;
  for (const auto& [n, s] : theirs) src.names.push_back(n);
  src.shape = [&theirs](const std::string& n) { return theirs.at(n); };
  Generator wgen(11);
  std::map<std::string, float> first_value;
  src.get = [&](const std::string& n) {
    const Shape& s = theirs.at(n);
    const float bound = s.size() >= 2 ? 1.0f / std::sqrt(static_cast<float>(shape_numel(s) / s[0])) : 0.1f;
    Tensor<float> t = Tensor<float>::rand(s, wgen, -bound, bound);
    if (n.find("block.1.weight") != std::string::npos || n.find("mlp.1.weight") != std::string::npos)
      t = Tensor<float>::rand(s, wgen, 0.8f, 1.2f);
    first_value[n] = t.data()[0];
    return t;
  };
  const LoadStateDictReport r = load_state_dict(policy, src, LoadOptions{});
  EXPECT_TRUE(r.ok()) << r.summary();
  EXPECT_EQ(first_value.size(), theirs.size());
  for (const auto& [n, v] : policy.named_parameters()) EXPECT_EQ(v.value().data()[0], first_value.at(n)) << n;

  // A normaliser for MetaWorld sizes, then one observation.
  std::map<std::string, Tensor<float>> norm;
  auto add_field = [&norm](const std::string& name, int64_t c, float lo, float hi) {
    const std::string base = "normalizer.params_dict." + name + ".";
    norm[base + "scale"] = Tensor<float>::full({c}, 2.0f / (hi - lo));
    norm[base + "offset"] = Tensor<float>::full({c}, -1.0f - 2.0f / (hi - lo) * lo);
    norm[base + "input_stats.min"] = Tensor<float>::full({c}, lo);
    norm[base + "input_stats.max"] = Tensor<float>::full({c}, hi);
    norm[base + "input_stats.mean"] = Tensor<float>::full({c}, 0.5f * (lo + hi));
    norm[base + "input_stats.std"] = Tensor<float>::full({c}, 0.3f * (hi - lo));
  };
  add_field("action", cfg.action_dim, -1.0f, 1.0f);
  add_field("agent_pos", cfg.state_dim, -2.0f, 2.0f);
  add_field("point_cloud", 6, -1.0f, 1.0f);
  policy.normalizer().load_state_dict(norm, "normalizer.", {"action", "agent_pos", "point_cloud"});

  Generator ogen(3);
  Observation<float> obs;
  obs.point_cloud = Tensor<float>::rand({1, cfg.n_obs_steps, 512, 6}, ogen, -1.0f, 1.0f);
  obs.agent_pos = Tensor<float>::rand({1, cfg.n_obs_steps, cfg.state_dim}, ogen, -2.0f, 2.0f);
  SampleOptions<float> so;
  so.generator = &ogen;
  const PolicyOutput<float> out = policy.predict_action(obs, so);
  EXPECT_EQ(to_string(out.action.shape()), to_string(Shape{1, cfg.n_action_steps, cfg.action_dim}));
  EXPECT_EQ(to_string(out.action_pred.shape()), to_string(Shape{1, cfg.horizon, cfg.action_dim}));
  for (float v : out.action_pred.to_vector()) EXPECT_TRUE(std::isfinite(v));
  // With clip_sample the normalised trajectory stays in [-1, 1], so actions stay in the fitted limits.
  for (float v : out.action.to_vector()) EXPECT_LE(std::abs(v), 1.0f + 1e-5f);
}

// The policy family: every member's parts, and the config JSON read strictly with readable names.
TEST(PolicyFamily, MembersAndTheirParts) {
  PolicyConfig c;
  c.policy = PolicyKind::kLowDim;
  PolicyParts p = c.parts();
  EXPECT_EQ(p.observation, ObservationKind::kLowDim);
  EXPECT_EQ(p.conditioning.global_cond_dim, c.n_obs_steps * c.state_dim);
  EXPECT_FALSE(p.conditioning.foresight_head);
  EXPECT_EQ(p.objective, TrainingObjective::kDenoising);
  c.policy = PolicyKind::kDp3;
  p = c.parts();
  EXPECT_EQ(p.observation, ObservationKind::kPointCloud);
  EXPECT_EQ(p.conditioning.global_cond_dim, c.n_obs_steps * c.frame_feature_dim());
  EXPECT_FALSE(p.conditioning.injects());
  EXPECT_EQ(c.observation_frames_for_training(), c.n_obs_steps);
  c.policy = PolicyKind::kForeDiffusion;
  c.foresight.injection = ForesightInjection::kMid;
  c.noise_scheduler.type = SchedulerType::DDPM;
  c.num_inference_steps = 20;
  p = c.parts();
  EXPECT_TRUE(p.conditioning.foresight_head);
  EXPECT_EQ(p.conditioning.foresight_dim, c.frame_feature_dim());
  EXPECT_EQ(p.conditioning.injection, ForesightInjection::kMid);
  EXPECT_EQ(p.generator.sampler, SchedulerType::DDPM);
  EXPECT_EQ(p.generator.steps, 20);
  EXPECT_EQ(p.generator.kind, GeneratorKind::kDiffusion);
  EXPECT_EQ(p.objective, TrainingObjective::kDenoising);  // plus L_cons, for the head
  EXPECT_EQ(c.observation_frames_for_training(), c.n_obs_steps + 1);
  c.foresight.injection = ForesightInjection::kNone;
  EXPECT_FALSE(c.parts().conditioning.injects());
  EXPECT_TRUE(c.parts().conditioning.foresight_head);  // "none" keeps the head and L_cons
  // ForeDiffusion on the flow generator: the head stays, the objective is the flow's.
  c.generator = GeneratorKind::kFlow;
  EXPECT_EQ(c.parts().objective, TrainingObjective::kConsistencyFlow);
  EXPECT_TRUE(c.parts().conditioning.foresight_head);
  // FlowPolicy: DP3's observation and conditioning, the flow generator, one step, FlowPolicy's horizon.
  const PolicyConfig f = PolicyConfig::defaults_for(PolicyKind::kFlowPolicy);
  p = f.parts();
  EXPECT_EQ(p.observation, ObservationKind::kPointCloud);
  EXPECT_FALSE(p.conditioning.foresight_head);
  EXPECT_EQ(p.generator.kind, GeneratorKind::kFlow);
  EXPECT_EQ(p.generator.steps, 1);
  EXPECT_EQ(p.objective, TrainingObjective::kConsistencyFlow);
  EXPECT_EQ(f.horizon, 4);
  EXPECT_EQ(f.n_action_steps, 3);
  EXPECT_EQ(f.flow.var_est_hidden_dim, 512);
  EXPECT_NO_THROW(f.validate());
  // Names both ways, for every member.
  for (const PolicyKindInfo& k : policy_kinds()) EXPECT_EQ(parse_policy_kind(k.name), k.kind);
}

TEST(PolicyFamily, ConfigJsonIsReadableAndStrict) {
  for (const char* name : {"lowdim", "dp3", "foresight", "flowpolicy"}) {
    nlohmann::json j{{"policy", name}, {"down_dims", {16, 32}}};
    if (std::string(name) == "foresight")
      j["foresight"] = {{"injection", "mid"}, {"beta_schedule", "dynamic"}};
    const PolicyConfig c = PolicyConfig::from_json(j);
    const nlohmann::json out = c.to_json();
    EXPECT_EQ(out.at("policy"), name);  // written as its name, not a number
    EXPECT_EQ(PolicyConfig::from_json(out).to_json(), out);
    if (c.generator == GeneratorKind::kFlow) {
      EXPECT_EQ(out.at("generator"), "flow");
      EXPECT_EQ(out.at("num_inference_steps"), 1);
      EXPECT_EQ(out.at("flow").at("var_est_hidden_dim"), 512);
    } else {
      EXPECT_EQ(out.count("generator"), 0u);
      EXPECT_EQ(out.count("flow"), 0u);
    }
    if (c.uses_foresight()) {
      EXPECT_EQ(out.at("foresight").at("injection"), "mid");
      EXPECT_EQ(out.at("foresight").at("beta_schedule"), "dynamic");
    } else {
      EXPECT_EQ(out.count("foresight"), 0u);
    }
  }
  auto expect_error = [](const nlohmann::json& j, const std::vector<std::string>& needles) {
    try {
      PolicyConfig::from_json(j);
      ADD_FAILURE() << "no error for " << j.dump();
    } catch (const Error& e) {
      for (const std::string& n : needles)
        EXPECT_NE(std::string(e.what()).find(n), std::string::npos) << j.dump() << " -> " << e.what();
    }
  };
  expect_error({{"policy", "mp1"}}, {"config.policy", "mp1", "sdm", "manicm", "flowpolicy", "dp3", "foresight", "lowdim"});
  // The flow generator: named members, a strict section, one spelling per member.
  expect_error({{"policy", "dp3"}, {"generator", "flow"}}, {"config.generator", "flowpolicy"});
  expect_error({{"policy", "flowpolicy"}, {"generator", "diffusion"}}, {"config.generator", "dp3"});
  expect_error({{"policy", "foresight"}, {"generator", "shortcut"}}, {"config.generator", "shortcut", "flow", "consistency"});
  expect_error({{"policy", "dp3"}, {"generator", "consistency"}}, {"config.generator", "manicm"});
  expect_error({{"policy", "manicm"}, {"generator", "flow"}}, {"config.generator", "flowpolicy"});
  expect_error({{"policy", "manicm"}, {"consistency", {{"solver_steps", 7}}}}, {"config.consistency.solver_steps"});
  expect_error({{"policy", "manicm"}, {"consistency", {{"solver_noise", "x0"}}}},
               {"config.consistency.solver_noise", "model_output", "epsilon"});
  expect_error({{"policy", "flowpolicy"}, {"consistency", {{"sigma_data", 0.5}}}}, {"config.consistency"});
  expect_error({{"policy", "flowpolicy"}, {"flow", {{"segments", 2}}}}, {"config.flow.segments", "unknown key"});
  expect_error({{"policy", "flowpolicy"}, {"flow", {{"eps", 1.5}}}}, {"config.flow.eps"});
  expect_error({{"policy", "dp3"}, {"flow", {{"eps", 0.01}}}}, {"config.flow", "flow generator"});
  {
    // A flow generator chosen by key samples in one step unless the config says otherwise.
    const PolicyConfig c = PolicyConfig::from_json({{"policy", "foresight"}, {"generator", "flow"}});
    EXPECT_EQ(c.num_inference_steps, 1);
    EXPECT_EQ(c.flow.var_est_hidden_dim, 0);
    EXPECT_EQ(PolicyConfig::from_json({{"policy", "foresight"}, {"generator", "flow"}, {"num_inference_steps", 4}})
                  .num_inference_steps,
              4);
  }
  expect_error({{"policy", 3}}, {"config.policy"});
  expect_error({{"polcy", "dp3"}}, {"polcy", "unknown key"});
  expect_error({{"policy", "foresight"}, {"foresight", {{"injection", "late"}}}},
               {"config.foresight.injection", "late", "early", "mid", "none"});
  expect_error({{"policy", "foresight"}, {"foresight", {{"beta_schedule", "ramp"}}}},
               {"config.foresight.beta_schedule", "ramp"});
  expect_error({{"policy", "foresight"}, {"foresight", {{"injection", true}}}}, {"config.foresight.injection"});
}

}  // namespace

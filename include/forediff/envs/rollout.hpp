// Rollouts on registered environments: expert demonstrations written in DP3's zarr layout, and
// closed-loop evaluation of a diffusion policy with DP3's MultiStepWrapper protocol (n_obs_steps frames
// stacked, the first repeated at reset; n_action_steps executed per call), batched across episodes.
#pragma once

#include <algorithm>
#include <chrono>
#include <cstdint>
#include <exception>
#include <filesystem>
#include <functional>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/core/enum_names.hpp"
#include "forediff/core/error.hpp"
#include "forediff/core/finite.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/core/threading.hpp"
#include "forediff/envs/registry.hpp"
#include "forediff/envs/success_counting.hpp"
#include "forediff/io/zarr.hpp"
#include "forediff/models/diffusion_policy.hpp"
#include "forediff/vision/image_resize.hpp"

namespace forediff {

// Expert demonstrations, frames of all kept episodes concatenated (DP3's replay buffer layout).
struct DemoSet {
  int64_t num_points = 0, state_dim = 0, action_dim = 0;
  std::vector<float> point_cloud;     // [frames, num_points, 6]
  std::vector<float> state;           // [frames, state_dim]
  std::vector<float> action;          // [frames, action_dim]
  std::vector<int64_t> episode_ends;  // cumulative frame count at the end of each episode
  std::vector<uint64_t> seeds;        // reset seed of each kept episode
  int64_t attempts = 0;               // episodes run, kept or not
  // Frame records (Env::frame_record), empty where the environment keeps none or recording was off.
  int64_t image_height = 0, image_width = 0, full_state_dim = 0;
  std::vector<uint8_t> img;                 // [frames, image_height, image_width, 3]
  std::vector<float> depth;                 // [frames, image_height, image_width]
  std::vector<float> full_state;            // [frames, full_state_dim]
  std::optional<CameraCalibration> camera;  // the records' camera (Env::camera_calibration)
  int64_t frames() const { return episode_ends.empty() ? 0 : episode_ends.back(); }
};

namespace detail {
// Appends the environment's frame record of its current observation; the first record with data fixes
// the sizes (they stay 0 until then) and every later one must match them.
inline void record_frame(const Env& env, const std::string& task, DemoSet* d, std::vector<uint8_t>* img,
                         std::vector<float>* depth, std::vector<float>* full) {
  const std::optional<FrameRecord> r = env.frame_record();
  if (!r) return;
  if (d->image_height == 0 && d->image_width == 0 && d->full_state_dim == 0) {
    d->image_height = r->height, d->image_width = r->width;
    d->full_state_dim = int64_t(r->full_state.size());
  }
  const int64_t pixels = d->image_height * d->image_width;
  FOREDIFF_CHECK(r->height == d->image_height && r->width == d->image_width &&
                     int64_t(r->image.size()) == pixels * 3 && int64_t(r->depth.size()) == pixels &&
                     int64_t(r->full_state.size()) == d->full_state_dim,
                 "collect_demonstrations: task '", task, "' gave a frame record of ", r->height, "x",
                 r->width, " pixels and ", r->full_state.size(), " state values, expected ", d->image_height,
                 "x", d->image_width, " and ", d->full_state_dim);
  img->insert(img->end(), r->image.begin(), r->image.end());
  depth->insert(depth->end(), r->depth.begin(), r->depth.end());
  full->insert(full->end(), r->full_state.begin(), r->full_state.end());
}
}  // namespace detail

// Runs the task's expert from reset seeds seed, seed + 1, ... and keeps the first `episodes` episodes in
// which it succeeds, by the environment's DemoRule: by default the frames up to and including the step
// that first satisfied the success rule; for MetaWorld whole episodes with at least 5 successful steps;
// for Adroit 100-step episodes with at least 10 successful simulator steps. An episode a simulator
// warning ended is never kept.
// Each frame holds the observation the action was chosen from, as DP3's demo script records, and, with
// record_frames, the environment's frame record of it (MetaWorld: image, depth, full state). Gives up
// after 10 * episodes + 10 attempts.
inline DemoSet collect_demonstrations(const std::string& task, int64_t episodes, int64_t num_points,
                                      uint64_t seed, double noise_std = 0.0, bool record_frames = true) {
  FOREDIFF_CHECK(episodes >= 1 && num_points >= 1, "collect_demonstrations: episodes ", episodes,
                 " and points ", num_points, " must be >= 1");
  EnvOptions opt;
  opt.num_points = num_points;
  opt.noise_std = noise_std;
  auto env = make_env(task, opt);
  DemoSet d;
  d.num_points = num_points;
  d.state_dim = env->state_dim();
  d.action_dim = env->action_dim();
  if (record_frames) d.camera = env->camera_calibration();
  const int64_t max_attempts = 10 * episodes + 10;
  while (int64_t(d.episode_ends.size()) < episodes) {
    FOREDIFF_CHECK(d.attempts < max_attempts, "collect_demonstrations: the expert of '", task,
                   "' succeeded in only ", d.episode_ends.size(), " of ", d.attempts, " episodes");
    const uint64_t s = seed + uint64_t(d.attempts++);
    EnvObservation obs = env->reset(s);
    std::vector<float> pc, st, ac, dep, full;
    std::vector<uint8_t> img;
    const Env::DemoRule rule = env->demo_rule();
    const int64_t steps = rule.episode_steps > 0 ? rule.episode_steps : env->max_episode_steps();
    int64_t success_steps = 0;
    bool flagged = false;
    for (int64_t t = 0; t < steps; ++t) {
      auto a = env->expert_action();
      FOREDIFF_CHECK(a.has_value(), "collect_demonstrations: task '", task, "' has no scripted expert");
      FOREDIFF_CHECK(obs.point_cloud.defined() && obs.point_cloud.numel() == num_points * 6,
                     "collect_demonstrations: task '", task, "' returned a cloud of shape ",
                     to_string(obs.point_cloud.defined() ? obs.point_cloud.shape() : Shape{}), ", expected [",
                     num_points, ", 6]");
      const float* p = obs.point_cloud.contiguous().data();
      pc.insert(pc.end(), p, p + num_points * 6);
      const Tensor<float> sc = obs.state.contiguous();
      st.insert(st.end(), sc.data(), sc.data() + d.state_dim);
      ac.insert(ac.end(), a->begin(), a->end());
      if (record_frames) detail::record_frame(*env, task, &d, &img, &dep, &full);
      EnvStep r = env->step(*a);
      obs = r.observation;
      if (r.info.sim_warning) {
        flagged = true;
        break;
      }
      success_steps += rule.count_success_substeps ? r.info.success_substeps : (r.info.success ? 1 : 0);
      if (r.info.success && rule.stop_at_first_success) break;
      if (r.done && rule.episode_steps == 0) break;
    }
    if (flagged || success_steps < rule.min_success_steps) continue;
    d.point_cloud.insert(d.point_cloud.end(), pc.begin(), pc.end());
    d.state.insert(d.state.end(), st.begin(), st.end());
    d.action.insert(d.action.end(), ac.begin(), ac.end());
    d.img.insert(d.img.end(), img.begin(), img.end());
    d.depth.insert(d.depth.end(), dep.begin(), dep.end());
    d.full_state.insert(d.full_state.end(), full.begin(), full.end());
    d.episode_ends.push_back(d.frames() + int64_t(ac.size()) / d.action_dim);
    d.seeds.push_back(s);
  }
  return d;
}

// Writes the demonstrations as DP3's zarr v2 store: data/point_cloud float32 (T, N, 6), data/state
// float32 (T, Ds), data/action float32 (T, Da), meta/episode_ends int64 (E,), and where the set holds
// frame records data/img uint8 (T, H, W, 3), data/depth float32 (T, H, W) and data/full_state float32
// (T, D), with the records' camera calibration as the attribute "camera"; Blosc zstd level 3 with byte
// shuffle, chunks of 100 frames. Built in a sibling temporary folder and renamed into place; an
// existing zarr group at `path` is replaced, any other existing path is refused.
inline void write_dp3_zarr(const std::string& path, const DemoSet& d, const nlohmann::json& attrs = nullptr) {
  namespace fs = std::filesystem;
  const int64_t T = d.frames();
  FOREDIFF_CHECK(T > 0, "write_dp3_zarr: no frames to write");
  FOREDIFF_CHECK(int64_t(d.point_cloud.size()) == T * d.num_points * 6 &&
                     int64_t(d.state.size()) == T * d.state_dim &&
                     int64_t(d.action.size()) == T * d.action_dim,
                 "write_dp3_zarr: array sizes do not match ", T, " frames");
  const int64_t pixels = d.image_height * d.image_width;
  FOREDIFF_CHECK(int64_t(d.img.size()) == (d.img.empty() ? 0 : T * pixels * 3) &&
                     int64_t(d.depth.size()) == (d.img.empty() ? 0 : T * pixels) &&
                     int64_t(d.full_state.size()) == (d.full_state.empty() ? 0 : T * d.full_state_dim),
                 "write_dp3_zarr: frame records do not match ", T, " frames of ", d.image_height, "x",
                 d.image_width, " pixels and ", d.full_state_dim, " state values");
  std::error_code ec;
  const fs::path target(path);
  const bool exists = fs::exists(target, ec);
  FOREDIFF_CHECK(!exists || fs::is_regular_file(target / ".zgroup", ec), "write_dp3_zarr: '", path,
                 "' exists and is not a zarr group; refusing to overwrite it");
  const fs::path tmp =
      target.string() + ".tmp-" + std::to_string(std::chrono::steady_clock::now().time_since_epoch().count());
  try {
    ZarrGroup root = ZarrGroup::create(tmp.string());
    ZarrGroup data = root.create_group("data"), meta = root.create_group("meta");
    ZarrWriteOptions opt;  // Blosc zstd 3, byte shuffle, 100 frames per chunk
    data.create_array("point_cloud", Tensor<float>::from_vector({T, d.num_points, 6}, d.point_cloud), opt);
    data.create_array("state", Tensor<float>::from_vector({T, d.state_dim}, d.state), opt);
    data.create_array("action", Tensor<float>::from_vector({T, d.action_dim}, d.action), opt);
    if (!d.img.empty()) {
      data.create_array("img", Tensor<uint8_t>::from_vector({T, d.image_height, d.image_width, 3}, d.img),
                        opt);
      data.create_array("depth", Tensor<float>::from_vector({T, d.image_height, d.image_width}, d.depth),
                        opt);
    }
    if (!d.full_state.empty())
      data.create_array("full_state", Tensor<float>::from_vector({T, d.full_state_dim}, d.full_state), opt);
    meta.create_array("episode_ends",
                      Tensor<int64_t>::from_vector({int64_t(d.episode_ends.size())}, d.episode_ends), opt);
    nlohmann::json all = attrs.is_null() ? nlohmann::json::object() : attrs;
    if (d.camera && !d.img.empty()) all["camera"] = to_json(*d.camera);
    if (!all.empty()) root.set_attrs(all);
    if (exists) fs::remove_all(target);
    fs::rename(tmp, target);
  } catch (...) {
    fs::remove_all(tmp, ec);
    throw;
  }
}

struct EvalOptions {
  int64_t episodes = 20;
  uint64_t seed = 0;           // episode i resets with seed + i; the policy's noise comes from seed too
  int64_t num_points = 512;    // cloud size the policy is given
  int64_t cloud_channels = 3;  // 3 (xyz) or 6 (xyz + rgb), as the policy's normaliser was fitted
  double noise_std = 0.0;
  SuccessCounting success_counting = SuccessCounting::kLastObservedSteps;
  // DP3's runner runs all episodes on one environment: episode i starts from an environment that has
  // run i episodes (EnvOptions::episodes_before). false: every episode on a fresh environment.
  bool reuse_environment = true;
};

struct EvalResult {
  double success_rate = 0;
  double mean_episode_length = 0;
  int64_t episodes = 0;
  std::vector<int> successes;    // per episode, 1 when a success was counted (EvalOptions::success_counting;
                                 // kFinalSteps: when all final steps succeeded)
  std::vector<double> scores;    // per episode, 0 or 1 (kFinalSteps: the final steps' mean); success_rate
                                 // is their mean
  std::vector<int64_t> lengths;  // per episode, steps run (until a counted success or the time limit)
  std::vector<double> predict_ms;      // wall time of each predict_action call
  std::vector<int64_t> predict_batch;  // batch size of each call
};

// Closed-loop evaluation: all episodes run together, one predict_action call per round with a batch of
// the episodes still running. An episode ends at its first counted success (the outcome cannot change
// after it; with kFinalSteps it runs on), when the environment says it is done, or at max_episode_steps.
// What evaluation calls for actions: the policy's predict_action by default, or any other path that
// takes the same raw observations (the planned inference path of infer/, for example).
template <class T>
using ActionPredictor = std::function<PolicyOutput<T>(const Observation<T>&, const SampleOptions<T>&)>;

namespace detail {
// The image policy's view of an environment's current observation: the colour image of its frame record
// (rows as the demonstrations store data/img) at the policy's input size, by the resize its training data
// had (vision/image_resize.hpp), uint8 [H, W, C].
inline Tensor<uint8_t> policy_camera_image(const Env& env, const std::string& task, const ImageConfig& im) {
  const std::optional<FrameRecord> r = env.frame_record();
  FOREDIFF_CHECK(r && r->height > 0 && r->width > 0 && int64_t(r->image.size()) == r->height * r->width * 3,
                 "evaluate_policy: task '", task,
                 "' gives no colour image (Env::frame_record), which the image policy observes");
  FOREDIFF_CHECK(im.channels() == 3, "evaluate_policy: task '", task,
                 "' renders 3 colour channels, the policy's image.shape has ", im.channels());
  const Tensor<uint8_t> frame = Tensor<uint8_t>::from_vector({1, r->height, r->width, 3}, r->image);
  return vision::resize_images_area(frame, im.height(), im.width(),
                                    "evaluate_policy: task '" + task + "' image")
      .reshape({im.height(), im.width(), 3});
}
}  // namespace detail

template <class T>
EvalResult evaluate_policy(const DiffusionPolicy<T>& policy, const std::string& task, const EvalOptions& o,
                           const ActionPredictor<T>& predictor = {}) {
  const PolicyConfig& cfg = policy.config();
  FOREDIFF_CHECK(o.episodes >= 1, "evaluate_policy: episodes must be >= 1, got ", o.episodes);
  FOREDIFF_CHECK(o.cloud_channels == 3 || o.cloud_channels == 6,
                 "evaluate_policy: cloud_channels must be 3 or 6, got ", o.cloud_channels);
  const bool clouds = cfg.uses_point_cloud(), images = cfg.uses_images();
  // The image policy's camera is the cloud's render (the environments give one camera); a policy that
  // observes no cloud has the frame rendered without one.
  const bool render = clouds || images;
  FOREDIFF_CHECK(!images || cfg.image.keys.size() == 1,
                 "evaluate_policy: the environments render one camera, the policy observes ",
                 cfg.image.keys.size(), " (", cfg.image.key_list(), ")");
  FOREDIFF_CHECK(!images || o.num_points > 0,
                 "evaluate_policy: the environments render the image policy's camera only with clouds on; ",
                 "num_points must be positive, got ", o.num_points);
  EnvOptions eo;
  eo.num_points = render ? o.num_points : 0;
  eo.clouds = clouds;
  eo.noise_std = o.noise_std;
  const int64_t E = o.episodes, To = cfg.n_obs_steps, Ta = cfg.n_action_steps, P = o.num_points,
                C = o.cloud_channels;
  std::vector<std::unique_ptr<Env>> envs;
  for (int64_t i = 0; i < E; ++i) {
    eo.episodes_before = o.reuse_environment ? i : 0;
    envs.push_back(make_env(task, eo));
  }
  const int64_t Ds = envs[0]->state_dim(), Da = envs[0]->action_dim();
  FOREDIFF_CHECK(Ds == cfg.state_dim && Da == cfg.action_dim, "evaluate_policy: task '", task, "' has state ",
                 Ds, " and action ", Da, " dimensions, the policy ", cfg.state_dim, " and ", cfg.action_dim);
  // Per episode, the last To observations, oldest first.
  std::vector<std::vector<EnvObservation>> hist(static_cast<size_t>(E));
  EvalResult res;
  res.episodes = E;
  res.successes.assign(size_t(E), 0);
  res.lengths.assign(size_t(E), 0);
  std::vector<char> done(size_t(E), 0);
  res.scores.assign(size_t(E), 0.0);
  const bool final_steps = o.success_counting == SuccessCounting::kFinalSteps;
  // kFinalSteps: per episode, the success flags of its last To steps, oldest first.
  std::vector<std::vector<char>> recent(static_cast<size_t>(E));
  // Per episode, the camera images of those observations (image policies).
  std::vector<std::vector<Tensor<uint8_t>>> img_hist(static_cast<size_t>(E));
  for (int64_t i = 0; i < E; ++i) {
    hist[i].assign(size_t(To), envs[i]->reset(o.seed + uint64_t(i)));
    if (images) img_hist[i].assign(size_t(To), detail::policy_camera_image(*envs[i], task, cfg.image));
  }
  Generator gen(o.seed);
  for (;;) {
    std::vector<int64_t> run;
    for (int64_t i = 0; i < E; ++i)
      if (!done[i]) run.push_back(i);
    if (run.empty()) break;
    const int64_t B = int64_t(run.size());
    Observation<T> obs;
    obs.agent_pos = Tensor<T>({B, To, Ds});
    if (clouds) obs.point_cloud = Tensor<T>({B, To, P, C});
    if (images) {
      const ImageConfig& im = cfg.image;
      const int64_t H = im.height(), W = im.width(), IC = im.channels();
      Tensor<T> x = Tensor<T>::uninitialized({B, To, IC, H, W});
      for (int64_t b = 0; b < B; ++b)
        for (int64_t t = 0; t < To; ++t) {
          const uint8_t* s = img_hist[run[b]][t].data();
          T* d = x.data() + (b * To + t) * IC * H * W;
          for (int64_t y = 0; y < H; ++y)
            for (int64_t w = 0; w < W; ++w)
              for (int64_t c = 0; c < IC; ++c) d[(c * H + y) * W + w] = T(s[(y * W + w) * IC + c]);
        }
      obs.images[im.keys[0]] = std::move(x);
    }
    for (int64_t b = 0; b < B; ++b)
      for (int64_t t = 0; t < To; ++t) {
        const EnvObservation& ob = hist[run[b]][t];
        const Tensor<float> s = ob.state.contiguous();
        for (int64_t k = 0; k < Ds; ++k) obs.agent_pos.data()[(b * To + t) * Ds + k] = T(s.data()[k]);
        if (!clouds) continue;
        FOREDIFF_CHECK(ob.point_cloud.defined() && ob.point_cloud.dim() == 2 && ob.point_cloud.size(0) == P &&
                           ob.point_cloud.size(1) >= C,
                       "evaluate_policy: task '", task, "' gave a cloud of shape ",
                       to_string(ob.point_cloud.defined() ? ob.point_cloud.shape() : Shape{}), ", expected [",
                       P, ", >= ", C, "]");
        const Tensor<float> pc = ob.point_cloud.contiguous();
        const int64_t src_c = pc.size(1);
        T* dst = obs.point_cloud.data() + (b * To + t) * P * C;
        for (int64_t n = 0; n < P; ++n)
          for (int64_t c = 0; c < C; ++c) dst[n * C + c] = T(pc.data()[n * src_c + c]);
      }
    SampleOptions<T> so;
    so.generator = &gen;
    const auto t0 = std::chrono::steady_clock::now();
    const PolicyOutput<T> out = predictor ? predictor(obs, so) : policy.predict_action(obs, so);
    res.predict_ms.push_back(
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
    res.predict_batch.push_back(B);
    const Tensor<T> act = out.action.contiguous();
    check_finite(act, "evaluate_policy: the policy's action");
    std::vector<std::exception_ptr> errors(static_cast<size_t>(B));
    // Episodes are independent: step them in parallel (results do not depend on the thread count).
    parallel_for_chunks(B, 1, [&](int64_t lo, int64_t hi) {
      for (int64_t b = lo; b < hi; ++b) {
        const int64_t i = run[b];
        try {
          // The success flags of this chunk's steps; DP3 reads only the last To of them.
          std::vector<char> chunk_success;
          for (int64_t k = 0; k < Ta && !done[i]; ++k) {
            // Only the last To observations of the chunk are read by the next call.
            const bool observed = k >= Ta - To;
            envs[i]->set_render_cloud(render && observed);
            std::vector<float> a(static_cast<size_t>(Da));
            for (int64_t j = 0; j < Da; ++j) a[j] = float(act.data()[(b * Ta + k) * Da + j]);
            EnvStep r = envs[i]->step(a);
            res.lengths[i] = r.info.step;
            chunk_success.push_back(r.info.success ? 1 : 0);
            recent[i].push_back(r.info.success ? 1 : 0);
            if (int64_t(recent[i].size()) > To) recent[i].erase(recent[i].begin());
            if (r.done || r.info.step >= envs[i]->max_episode_steps()) done[i] = 1;
            hist[i].erase(hist[i].begin());
            hist[i].push_back(std::move(r.observation));
            if (images) {
              img_hist[i].erase(img_hist[i].begin());
              img_hist[i].push_back(observed ? detail::policy_camera_image(*envs[i], task, cfg.image)
                                             : Tensor<uint8_t>());
            }
          }
          if (final_steps) {
            if (done[i]) {
              double sum = 0;
              for (char f : recent[i]) sum += f;
              res.scores[i] = recent[i].empty() ? 0.0 : sum / double(recent[i].size());
              res.successes[i] = res.scores[i] == 1.0 ? 1 : 0;
            }
            continue;
          }
          const size_t counted = o.success_counting == SuccessCounting::kAnyStep
                                     ? chunk_success.size()
                                     : std::min(chunk_success.size(), static_cast<size_t>(To));
          if (std::find(chunk_success.end() - static_cast<std::ptrdiff_t>(counted), chunk_success.end(), 1) !=
              chunk_success.end()) {
            res.successes[i] = 1;
            res.scores[i] = 1.0;
            done[i] = 1;
          }
        } catch (...) {
          errors[b] = std::current_exception();
        }
      }
    });
    for (auto& e : errors)
      if (e) std::rethrow_exception(e);
  }
  double s = 0, l = 0;
  for (int64_t i = 0; i < E; ++i) {
    s += res.scores[i];
    l += double(res.lengths[i]);
  }
  res.success_rate = s / double(E);
  res.mean_episode_length = l / double(E);
  return res;
}

}  // namespace forediff

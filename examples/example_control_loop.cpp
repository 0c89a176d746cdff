// example_control_loop: the deployment path on recorded camera frames. It replays one episode of a
// demonstration store written by forediff-demos (MetaWorld tasks record each frame's depth and colour
// image and the camera's calibration): each frame's depth and colour go through vision::CloudPipeline
// as a live camera's would, and with --checkpoint a deploy::PolicyRunner takes frame + state and, every
// n_action_steps frames, gives the next actions, printing them beside the recorded expert's and the
// loop's latency. A robot's loop is the same with the frames from its camera driver and the actions
// sent to its controller (docs/deployment.md).
//
//   example_control_loop --demos push.zarr [--episode 0] [--checkpoint POLICY.safetensors]
//
// With --check-clouds it also compares every cloud with the store's data/point_cloud (the one the
// environment produced) and fails on any difference. Ends with one JSON line of figures.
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
#include "forediff/deploy/policy_runner.hpp"
#include "forediff/envs/camera_calibration.hpp"
#include "forediff/io/zarr.hpp"
#include "forediff/models/checkpoint.hpp"

namespace {

using forediff::Tensor;

const char* kAbout =
    "Replays an episode's recorded depth and colour frames through forediff's camera-to-cloud pipeline and, "
    "with a checkpoint, its control-loop runner; prints actions and latency.";

struct Settings {
  std::string demos, checkpoint, weights = "f32";
  int64_t episode = 0, threads = 0, seed = 0;
  bool check_clouds = false;
};

void declare_options(forediff::cli::OptionTable& options, Settings& s) {
  options
      .add("--demos", "STORE.zarr", "demonstrations with frame records (forediff-demos on a MetaWorld task)",
           s.demos)
      .required();
  options.add("--episode", "E", "episode to replay", s.episode, forediff::cli::at_least(0));
  options.add("--checkpoint", "POLICY.safetensors", "a policy to run on the frames", s.checkpoint);
  forediff::cli::add_weights_option(options, s.weights);
  forediff::cli::add_threads_option(options, s.threads);
  options.add("--seed", "S", "seed of the sampler's noise", s.seed, forediff::cli::at_least(0));
  options.flag("--check-clouds", "fail unless every cloud equals the store's data/point_cloud",
               s.check_clouds);
}

// One recorded frame as a camera frame: views into the store's arrays, each flipped where the calibration
// says its record keeps the rows bottom-up.
forediff::vision::CameraFrame camera_frame(const forediff::CameraCalibration& cal, const float* depth,
                                           const uint8_t* rgb) {
  const int w = cal.intrinsics.width, h = cal.intrinsics.height;
  forediff::vision::CameraFrame f;
  f.depth = forediff::vision::DepthImage::from_float(depth, w, h);
  f.color = forediff::vision::ColorImage::from_rgb(rgb, w, h);
  if (cal.depth_rows_bottom_up) f.depth = f.depth.flipped_rows();
  if (cal.image_rows_bottom_up) f.color = f.color.flipped_rows();
  f.intrinsics = cal.intrinsics;
  f.camera_to_world = cal.camera_to_world;
  return f;
}

int run(const Settings& s) {
  forediff::cli::apply_threads_option(s.threads);
  const forediff::ZarrGroup root = forediff::ZarrGroup::open(s.demos);
  const nlohmann::json attrs = root.attrs();
  FOREDIFF_CHECK(attrs.contains("camera"), s.demos,
                 ": the store has no 'camera' attribute (write it with "
                 "forediff-demos on a task with frame records, without --no-frame-records)");
  const forediff::CameraCalibration cal = forediff::camera_calibration_from_json(attrs.at("camera"), s.demos);
  for (const char* key : {"data/depth", "data/img", "data/state", "data/point_cloud", "data/action"})
    FOREDIFF_CHECK(root.has_array(key), s.demos, ": the store has no '", key, "' array");
  const Tensor<int64_t> ends = root.array("meta/episode_ends").read<int64_t>();
  FOREDIFF_CHECK(s.episode < ends.numel(), s.demos, ": episode ", s.episode, " of ", ends.numel(),
                 " episodes");
  const int64_t begin = s.episode == 0 ? 0 : ends.data()[s.episode - 1], end = ends.data()[s.episode];
  const Tensor<float> depth = root.array("data/depth").read_rows<float>(begin, end);
  const Tensor<uint8_t> img = root.array("data/img").read_rows<uint8_t>(begin, end);
  const Tensor<float> state = root.array("data/state").read_rows<float>(begin, end);
  const Tensor<float> recorded = root.array("data/point_cloud").read_rows<float>(begin, end);
  const Tensor<float> expert = root.array("data/action").read_rows<float>(begin, end);
  const int64_t frames = end - begin, N = recorded.size(1), C = recorded.size(2),
                pixels = depth.size(1) * depth.size(2);
  FOREDIFF_CHECK(depth.size(1) == cal.intrinsics.height && depth.size(2) == cal.intrinsics.width, s.demos,
                 ": data/depth frames are ", depth.size(2), "x", depth.size(1), ", the calibration's ",
                 cal.intrinsics.width, "x", cal.intrinsics.height);

  // The environment's own cloud settings: DP3's strict crop, colour, no voxel grid, FPS from the first point.
  forediff::vision::CloudPipelineOptions co;
  co.num_points = N;
  co.color = C == 6;
  co.crop_min = cal.crop_min, co.crop_max = cal.crop_max;
  co.empty_cloud_is_error = false;
  forediff::vision::CloudPipeline pipeline(co);

  std::unique_ptr<forediff::deploy::PolicyRunner> runner;
  if (!s.checkpoint.empty()) {
    forediff::deploy::RunnerOptions ro;
    ro.cloud = co;
    if (const auto planned = forediff::cli::planned_weight_type(s.weights)) ro.plan.weights = *planned;
    ro.seed = uint64_t(s.seed);
    runner = std::make_unique<forediff::deploy::PolicyRunner>(
        forediff::load_policy_checkpoint<float>(s.checkpoint).policy, ro);
  }
  const int64_t Ds = state.size(1), Da = expert.size(1);
  std::vector<double> cloud_ms, observe_ms, act_ms;
  double max_difference = 0, action_error = 0;
  int64_t differing_frames = 0, actions_compared = 0;
  std::vector<float> cloud(size_t(N * C));
  const Tensor<float>* actions = nullptr;
  int64_t next_action = 0;
  for (int64_t t = 0; t < frames; ++t) {
    const std::vector<forediff::vision::CameraFrame> cams = {
        camera_frame(cal, depth.data() + t * pixels, img.data() + t * pixels * 3)};
    const auto t0 = std::chrono::steady_clock::now();
    pipeline.run(cams, cloud.data());
    cloud_ms.push_back(
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
    double frame_difference = 0;
    for (int64_t i = 0; i < N * C; ++i)
      frame_difference =
          std::max(frame_difference, double(std::abs(cloud[size_t(i)] - recorded.data()[t * N * C + i])));
    max_difference = std::max(max_difference, frame_difference);
    differing_frames += frame_difference > 0;
    if (!runner) continue;

    const std::vector<float> st(state.data() + t * Ds, state.data() + (t + 1) * Ds);
    runner->observe(cams, st);
    observe_ms.push_back(runner->last_observe_ms());
    if (!actions || next_action == actions->size(0)) {
      actions = &runner->act();
      act_ms.push_back(runner->last_act_ms());
      next_action = 0;
      std::printf("frame %3lld: act %.2f ms:", static_cast<long long>(t), runner->last_act_ms());
      for (int64_t j = 0; j < Da; ++j) std::printf(" %+.3f", actions->data()[j]);
      std::printf("   (expert:");
      for (int64_t j = 0; j < Da; ++j) std::printf(" %+.3f", expert.data()[t * Da + j]);
      std::printf(")\n");
    }
    // The action the robot would execute now, against the one the expert took on this frame.
    for (int64_t j = 0; j < Da; ++j)
      action_error += std::abs(actions->data()[next_action * Da + j] - expert.data()[t * Da + j]);
    ++actions_compared;
    ++next_action;
  }
  nlohmann::json j{{"frames", frames},
                   {"points", N},
                   {"cloud_ms_median", forediff::cli::median(cloud_ms)},
                   {"max_cloud_difference", max_difference},
                   {"frames_with_cloud_difference", differing_frames},
                   {"threads", forediff::get_num_threads()}};
  if (runner) {
    j["observe_ms_median"] = forediff::cli::median(observe_ms);
    j["act_ms_median"] = forediff::cli::median(act_ms);
    j["policy_calls"] = int64_t(act_ms.size());
    j["weights"] = s.weights;
    j["mean_abs_action_error_vs_expert"] = action_error / double(actions_compared * Da);
  }
  forediff::cli::print_json_line(j);
  FOREDIFF_CHECK(!s.check_clouds || differing_frames == 0, s.demos, ": ", differing_frames, " of ", frames,
                 " clouds differ from data/point_cloud (largest difference ", max_difference, ")");
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  return forediff::cli::run_tool("example_control_loop", kAbout, argc, argv, declare_options, run);
}

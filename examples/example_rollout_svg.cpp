// example_rollout_svg: runs one episode of a task (with its scripted expert, or with a policy checkpoint)
// and draws it as an SVG picture: a top view and a side view (orthographic), the point cloud of the
// first frame faint and of the last frame solid, and the gripper's path coloured from blue (start) to
// red (end), with open / closed gripper marked.
//
//   example_rollout_svg --task stack [--seed S] [--checkpoint POLICY.safetensors] --out rollout.svg
// Its options and error contract are the command-line tools' (apps/cli/).
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

#include "cli/run_tool.hpp"
#include "forediff/envs/rollout.hpp"
#include "forediff/io/atomic_file.hpp"
#include "forediff/models/checkpoint.hpp"

namespace {

struct Frame {
  std::vector<float> state;
  float grip = 0;
};

std::string colour_at(double u) {
  char buf[16];
  std::snprintf(buf, sizeof(buf), "#%02x%02x%02x", int(40 + 200 * u), 60, int(230 - 200 * u));
  return buf;
}

struct Settings {
  std::string task, checkpoint, out;
  int64_t seed = 0, points = 512;
};

void declare_options(forediff::cli::OptionTable& options, Settings& s) {
  options.add("--task", "T", "a built-in task (reach, push, pick-place, ...)", s.task).required();
  options.add("--seed", "S", "reset seed", s.seed, forediff::cli::at_least(0));
  options.add("--checkpoint", "POLICY.safetensors", "a policy to run instead of the scripted expert", s.checkpoint);
  options.add("--points", "P", "points per cloud", s.points, forediff::cli::at_least(16));
  options.add("--out", "F.svg", "picture to write", s.out).required();
}

int run(const Settings& s) {
  const std::string& task = s.task;
  const int64_t seed = s.seed, points = s.points;
  forediff::EnvOptions eo;
  eo.num_points = points;
  auto env = forediff::make_env(task, eo);
  std::shared_ptr<forediff::DiffusionPolicy<float>> policy;
  if (!s.checkpoint.empty()) policy = forediff::load_policy_checkpoint<float>(s.checkpoint).policy;

  forediff::EnvObservation obs = env->reset(uint64_t(seed));
  const forediff::Tensor<float> first_cloud = obs.point_cloud;
  std::vector<Frame> path{{obs.state.to_vector(), -1}};
  std::vector<forediff::EnvObservation> hist;
  forediff::Generator gen(static_cast<uint64_t>(seed));
  bool success = false;
  std::vector<std::vector<float>> queue;
  for (int64_t t = 0; t < env->max_episode_steps(); ++t) {
    std::vector<float> a;
    if (!policy) {
      a = *env->expert_action();
    } else {
      const auto& cfg = policy->config();
      if (hist.empty()) hist.assign(size_t(cfg.n_obs_steps), obs);
      if (queue.empty()) {
        const int64_t To = cfg.n_obs_steps, C = policy->point_cloud_channels();
        forediff::Observation<float> o;
        o.agent_pos = forediff::Tensor<float>({1, To, 9});
        o.point_cloud = forediff::Tensor<float>({1, To, points, C});
        for (int64_t k = 0; k < To; ++k) {
          const auto s = hist[k].state.to_vector();
          std::copy(s.begin(), s.end(), o.agent_pos.data() + k * 9);
          const auto pc = hist[k].point_cloud.to_vector();
          for (int64_t n = 0; n < points; ++n)
            for (int64_t c = 0; c < C; ++c) o.point_cloud.data()[(k * points + n) * C + c] = pc[n * 6 + c];
        }
        forediff::SampleOptions<float> so;
        so.generator = &gen;
        const auto act = policy->predict_action(o, so).action.to_vector();
        for (int64_t k = 0; k < cfg.n_action_steps; ++k)
          queue.emplace_back(act.begin() + k * 4, act.begin() + (k + 1) * 4);
      }
      a = queue.front();
      queue.erase(queue.begin());
    }
    const forediff::EnvStep r = env->step(a);
    obs = r.observation;
    if (!hist.empty()) {
      hist.erase(hist.begin());
      hist.push_back(obs);
    }
    path.push_back({obs.state.to_vector(), a[3]});
    success = success || r.info.success;
    if (r.done) break;
  }

  // Two panels: top view (x right, y up) and side view (x right, z up), 0.6 m across each.
  const double W = 420, H = 420, scale = W / 0.64, pad = 20;
  std::ostringstream svg;
  svg << "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"" << 2 * W + 3 * pad << "\" height=\"" << H + 70
      << "\" font-family=\"sans-serif\" font-size=\"13\">\n<rect width=\"100%\" height=\"100%\" "
         "fill=\"white\"/>\n";
  auto panel = [&](int k, const char* title, int axis_v) {
    const double ox = pad + k * (W + pad), oy = 40;
    auto px = [&](double x) { return ox + W / 2 + x * scale; };
    auto py = [&](double v) { return axis_v == 1 ? oy + H / 2 - v * scale : oy + H - 20 - v * scale; };
    svg << "<rect x=\"" << ox << "\" y=\"" << oy << "\" width=\"" << W << "\" height=\"" << H
        << "\" fill=\"#f7f7f4\" stroke=\"#999\"/>\n<text x=\"" << ox + 6 << "\" y=\"" << oy - 8 << "\">"
        << title << "</text>\n";
    if (axis_v == 2)
      svg << "<line x1=\"" << ox << "\" y1=\"" << py(0) << "\" x2=\"" << ox + W << "\" y2=\"" << py(0)
          << "\" stroke=\"#bbb\"/>\n";
    auto cloud = [&](const forediff::Tensor<float>& pc, double opacity) {
      if (!pc.defined()) return;
      const auto v = pc.to_vector();
      for (int64_t n = 0; n < pc.size(0); ++n) {
        const float* p = v.data() + n * 6;
        char c[16];
        std::snprintf(c, sizeof(c), "#%02x%02x%02x", int(p[3]), int(p[4]), int(p[5]));
        svg << "<circle cx=\"" << px(p[0]) << "\" cy=\"" << py(p[axis_v]) << "\" r=\"1.6\" fill=\"" << c
            << "\" fill-opacity=\"" << opacity << "\"/>\n";
      }
    };
    cloud(first_cloud, 0.25);
    cloud(obs.point_cloud, 0.9);
    for (size_t i = 1; i < path.size(); ++i) {
      const auto& a = path[i - 1].state;
      const auto& b = path[i].state;
      svg << "<line x1=\"" << px(a[0]) << "\" y1=\"" << py(a[axis_v]) << "\" x2=\"" << px(b[0]) << "\" y2=\""
          << py(b[axis_v]) << "\" stroke=\"" << colour_at(double(i) / double(path.size()))
          << "\" stroke-width=\"" << (path[i].grip > 0 ? 3.2 : 1.6) << "\"/>\n";
    }
  };
  panel(0, "top view (x, y)", 1);
  panel(1, "side view (x, z)", 2);
  svg << "<text x=\"" << pad << "\" y=\"" << H + 62 << "\">" << task << ", seed " << seed << ", "
      << (policy ? "policy" : "scripted expert") << ": " << (path.size() - 1) << " steps, "
      << (success ? "success" : "failure")
      << ". Path blue (start) to red (end), thick where the gripper closes; faint cloud: first "
         "frame.</text>\n</svg>\n";
  const std::string text = svg.str();
  forediff::write_file_atomic(s.out, text.data(), text.size());
  forediff::cli::print_json_line({{"out", s.out}, {"steps", path.size() - 1}, {"success", success}});
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  return forediff::cli::run_tool("example_rollout_svg",
                                 "Runs one episode and draws it as an SVG picture (top and side views).", argc, argv,
                                 declare_options, run);
}

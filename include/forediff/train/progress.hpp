// The trainer's progress on a stream: an ANSI bar redrawn in place (for a terminal), plain lines every
// few steps (for a log file or a pipe), or nothing. Which one suits the stream is the program's call
// (forediff-train asks isatty), not the library's.
#pragma once

#include <algorithm>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <iomanip>
#include <ostream>
#include <sstream>
#include <string>

namespace forediff {

enum class ProgressMode { kBar, kPlain, kNone };

// What one optimiser step reports.
struct StepReport {
  int64_t step = 0;  // steps done, this one included
  int64_t epoch = 0;
  double loss = 0, diffusion_loss = 0, consistency_loss = 0, beta = 0, lr = 0;
};

class TrainProgress {
 public:
  // `plain_every`: the plain mode's line interval in steps (the last step always gets one).
  TrainProgress(std::ostream* out, ProgressMode mode, int64_t plain_every)
      : out_(mode == ProgressMode::kNone ? nullptr : out), mode_(mode), plain_every_(std::max<int64_t>(1, plain_every)) {}

  // Rate and ETA count from here: the run (or its resumed part) starts at `step` of `total_steps`.
  void start(int64_t step, int64_t total_steps) {
    start_step_ = step;
    total_steps_ = total_steps;
    start_time_ = std::chrono::steady_clock::now();
  }

  void step(const StepReport& r) {
    if (!out_) return;
    const auto now = std::chrono::steady_clock::now();
    const double elapsed = std::chrono::duration<double>(now - start_time_).count();
    const double rate = elapsed > 0 ? static_cast<double>(r.step - start_step_) / elapsed : 0;
    const double eta = rate > 0 ? static_cast<double>(total_steps_ - r.step) / rate : 0;
    char losses[160];
    std::snprintf(losses, sizeof losses, "loss %.5f diff %.5f cons %.5f beta %.3g lr %.3g", r.loss, r.diffusion_loss,
                  r.consistency_loss, r.beta, r.lr);
    std::ostringstream os;
    if (mode_ == ProgressMode::kBar) {
      // Redraws are throttled (a fast run would flood the terminal); the last step is always drawn.
      if (r.step != total_steps_ && std::chrono::duration<double>(now - last_draw_).count() < 0.2) return;
      last_draw_ = now;
      const int width = 24;
      const int filled = static_cast<int>(width * static_cast<double>(r.step) / std::max<int64_t>(1, total_steps_));
      os << "\r\033[K[" << std::string(static_cast<size_t>(filled), '#')
         << std::string(static_cast<size_t>(width - filled), '.') << "] " << r.step << "/" << total_steps_ << " ep "
         << r.epoch << " " << std::fixed << std::setprecision(2) << rate << " it/s ETA " << clock(eta) << " "
         << losses;
      *out_ << os.str() << std::flush;
      bar_open_ = true;
    } else if (r.step % plain_every_ == 0 || r.step == total_steps_) {
      os << "step " << r.step << "/" << total_steps_ << " epoch " << r.epoch << " " << std::fixed
         << std::setprecision(2) << rate << " it/s ETA " << clock(eta) << " " << losses;
      *out_ << os.str() << std::endl;
    }
  }

  // A line of its own (the run's outcome), after the bar if one is drawn.
  void message(const std::string& text) {
    end();
    if (out_) *out_ << text << std::endl;
  }

  // Ends the bar's line, so what follows on the stream starts on a line of its own.
  void end() {
    if (bar_open_ && out_) *out_ << std::endl;
    bar_open_ = false;
  }

 private:
  static std::string clock(double seconds) {
    const int64_t s = static_cast<int64_t>(std::max(0.0, seconds));
    char buf[32];
    std::snprintf(buf, sizeof buf, "%lld:%02lld:%02lld", static_cast<long long>(s / 3600),
                  static_cast<long long>(s / 60 % 60), static_cast<long long>(s % 60));
    return buf;
  }

  std::ostream* out_;
  ProgressMode mode_;
  int64_t plain_every_;
  int64_t start_step_ = 0, total_steps_ = 0;
  std::chrono::steady_clock::time_point start_time_, last_draw_;
  bool bar_open_ = false;
};

}  // namespace forediff

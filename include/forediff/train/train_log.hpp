// The run's log.jsonl: one JSON object per line (docs/training.md, "Reading the logs"), flushed line by
// line so an interrupted run keeps every line but the one being written.
#pragma once

#include <cstdint>
#include <filesystem>
#include <fstream>
#include <optional>
#include <string>

#include <nlohmann/json.hpp>

#include "forediff/core/error.hpp"
#include "forediff/io/atomic_file.hpp"
#include "forediff/io/json.hpp"

namespace forediff {

class TrainLog {
 public:
  // Starts the log at `path`: a new run empties it; a run resumed at `resumed_step` keeps the lines
  // written up to that step (training lines of earlier steps, validation lines up to it) and drops the
  // rest, so the log reads as one uninterrupted run. A torn last line is dropped too.
  void open(const std::string& path, std::optional<int64_t> resumed_step) {
    std::string kept;
    if (resumed_step && std::filesystem::exists(path)) {
      std::ifstream in(path);
      std::string line;
      while (std::getline(in, line)) {
        try {
          const auto j = parse_json_text(line, "log line");
          if (j.contains("step") && j["step"].is_number_integer()) {
            const int64_t s = j["step"].get<int64_t>();
            if (j.contains("val_loss") ? s > *resumed_step : s >= *resumed_step) continue;
          }
        } catch (const Error&) {
          continue;
        }
        kept += line + "\n";
      }
    }
    write_file_atomic(path, kept);
    out_.open(path, std::ios::app);
    FOREDIFF_CHECK(out_.good(), "train: cannot open '", path, "' for writing");
  }

  void write(const nlohmann::json& line) {
    out_ << line.dump() << "\n";
    out_.flush();
  }

 private:
  std::ofstream out_;
};

}  // namespace forediff

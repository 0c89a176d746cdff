// forediff-train: trains a DP3 / ForeDiffusion policy on a DP3 zarr dataset.
//   forediff-train --config TRAIN.json --data DATASET.zarr --out RUN_DIR [--resume]
// Writes RUN_DIR/checkpoint.safetensors (EMA policy, CHECKPOINT.md), RUN_DIR/resume.safetensors and
// RUN_DIR/log.jsonl. Errors: one line on stderr, exit status 2. Ctrl-C saves a resumable state (exit 130).
#include <fstream>
#include <iostream>
#include <sstream>

#include "cli/options.hpp"
#include "forediff/train/trainer.hpp"

namespace {
const char* kUsage =
    "usage: forediff-train --config TRAIN.json --data DATASET.zarr --out RUN_DIR [--resume] [--threads N]\n"
    "  --config   training configuration (CHECKPOINT.md; {} takes DP3's defaults)\n"
    "  --data     DP3 zarr dataset (data/point_cloud, data/state, data/action, meta/episode_ends)\n"
    "  --out      run folder: checkpoint.safetensors, resume.safetensors, log.jsonl\n"
    "  --resume   continue the run in --out from resume.safetensors\n"
    "  --threads  worker threads (default: all)\n";
}

int main(int argc, char** argv) {
  try {
    forediff::cli::Args args(argc, argv, {"config", "data", "out", "threads"}, {"resume"});
    if (args.help()) {
      std::cout << kUsage;
      return 0;
    }
    const std::string config_path = args.required("config");
    std::ifstream in(config_path);
    FOREDIFF_CHECK(in.good(), "cannot open --config '", config_path, "'");
    std::stringstream text;
    text << in.rdbuf();
    nlohmann::json j;
    try {
      j = nlohmann::json::parse(text.str());
    } catch (const nlohmann::json::exception& e) {
      forediff::fail(config_path, ": not valid JSON: ", e.what());
    }
    forediff::TrainConfig cfg = forediff::TrainConfig::from_json(j);
    if (args.has("threads")) forediff::set_num_threads(static_cast<int>(args.get_int("threads", 1, 1)));
    forediff::install_train_sigint_handler();
    forediff::Trainer trainer(cfg, args.required("data"), args.required("out"));
    const forediff::TrainResult r = trainer.run(args.flag("resume"));
    return r.interrupted ? 130 : 0;
  } catch (const std::exception& e) {
    std::string msg = e.what();
    for (char& c : msg)
      if (c == '\n') c = ' ';
    std::cerr << "forediff-train: " << msg << "\n";
    return 2;
  }
}

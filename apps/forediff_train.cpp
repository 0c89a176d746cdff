// forediff-train: trains a DP3 / ForeDiffusion policy on a DP3 zarr dataset (docs/training.md). Writes
// RUN_DIR/checkpoint.safetensors (the EMA policy), RUN_DIR/resume.safetensors and RUN_DIR/log.jsonl.
// Errors follow the tools' contract (cli/run_tool.hpp); Ctrl-C saves a resumable state and exits 130.
// Built with MPI (cmake/mpi.cmake) and started by mpirun or srun, it is one rank of a data-parallel run
// (docs/training.md, "Training on several processes").
#include <unistd.h>

#include <csignal>
#include <memory>
#include <string>

#include <nlohmann/json.hpp>

#include "cli/run_tool.hpp"
#include "cli/threads_option.hpp"
#include "forediff/io/json.hpp"
#include "forediff/train/trainer.hpp"
#ifdef FOREDIFF_HAVE_MPI
#include "forediff/train/mpi_communicator.hpp"
#endif

namespace {

const char* kAbout =
    "Trains the policy the configuration describes (docs/training.md; {} takes DP3's defaults) on the dataset "
    "and writes checkpoint.safetensors, resume.safetensors and log.jsonl into the run folder. Ctrl-C finishes "
    "the running step, saves a resumable state and exits with status 130.";

// The process's only signal state: SIGINT sets it, the trainer polls it between steps.
volatile std::sig_atomic_t g_interrupted = 0;
void on_sigint(int) { g_interrupted = 1; }

#ifdef FOREDIFF_HAVE_MPI
// The job's communicator when an MPI launcher started this process; it outlives run() so that main can
// end the whole job when this rank fails.
std::unique_ptr<forediff::MpiCommunicator> g_mpi;
#endif

struct Settings {
  std::string config, data, out;
  bool resume = false, allreduce_after_backward = false;
  int64_t threads = 0;
};

void declare_options(forediff::cli::OptionTable& options, Settings& s) {
  options.add("--config", "TRAIN.json", "training configuration", s.config).required();
  options.add("--data", "DATASET.zarr", "DP3 zarr dataset (data/point_cloud, data/state, data/action, meta/episode_ends)",
              s.data)
      .required();
  options.add("--out", "RUN_DIR", "run folder: checkpoint.safetensors, resume.safetensors, log.jsonl", s.out)
      .required();
  options.flag("--resume", "continue the run in --out from its resume.safetensors", s.resume);
  options.flag(
      "--allreduce-after-backward",
      "under MPI: sum the gradient over the processes after the last backward pass instead of during "
      "it (the same bits; to measure what the overlap saves)",
      s.allreduce_after_backward);
  forediff::cli::add_threads_option(options, s.threads);
}

int run(const Settings& s) {
  nlohmann::json config_json;
  try {
    config_json = forediff::read_json_file(s.config);
  } catch (const forediff::Error& e) {
    forediff::fail("option --config: ", e.what());
  }
  const forediff::TrainConfig config = forediff::TrainConfig::from_json(config_json);
  forediff::cli::apply_threads_option(s.threads);
  forediff::TrainerOptions options;
  // A bar redrawn in place on a terminal; plain lines into a file or a pipe.
  options.progress = isatty(STDOUT_FILENO) ? forediff::ProgressMode::kBar : forediff::ProgressMode::kPlain;
  options.interrupt_flag = &g_interrupted;
  options.overlap_allreduce = !s.allreduce_after_backward;
  std::signal(SIGINT, on_sigint);
#ifdef FOREDIFF_HAVE_MPI
  if (forediff::launched_by_mpi()) {
    g_mpi = std::make_unique<forediff::MpiCommunicator>();
    options.communicator = g_mpi.get();
    // Launchers give the ranks a terminal of their own (Open MPI a pseudo-terminal) whatever the job's
    // output goes to, so isatty says nothing about it: plain lines.
    options.progress = forediff::ProgressMode::kPlain;
    // mpirun and SLURM pass Ctrl-C and a job's cancellation on to the ranks as SIGTERM.
    std::signal(SIGTERM, on_sigint);
  }
#endif
  forediff::Trainer trainer(config, s.data, s.out, options);
  return trainer.run(s.resume).interrupted ? 130 : 0;
}

}  // namespace

int main(int argc, char** argv) {
  const int status = forediff::cli::run_tool("forediff-train", kAbout, argc, argv, declare_options, run);
#ifdef FOREDIFF_HAVE_MPI
  // A failed rank ends every rank of the job (the others may be waiting for it in a collective); rank 0
  // writes every file atomically, so the last checkpoint saved stays whole.
  if (g_mpi && g_mpi->size() > 1 && status != 0 && status != 130) g_mpi->abort(status);
  g_mpi.reset();
#endif
  return status;
}

// Fuzz target: the JSON configurations. An input is a JSON document, parsed as forediff-train parses its
// --config file (parse_json_text) and given to each configuration reader: the training config, the
// policy config (also what a checkpoint's `config` metadata holds) and the noise scheduler config. A
// configuration a reader accepts must also survive its own round trip: to_json, then from_json again,
// gives the same document (a checkpoint stores the config this way), else the target aborts.
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <string>

#include "forediff/diffusion/scheduler_config.hpp"
#include "forediff/io/json.hpp"
#include "forediff/models/policy_config.hpp"
#include "forediff/train/train_config.hpp"
#include "fuzz_target.hpp"

namespace {

using forediff_fuzz::to_bytes;

void write_seeds(const std::string& dir) {
  using namespace forediff;
  using forediff_fuzz::write_seed;
  for (PolicyKind kind : {PolicyKind::kLowDim, PolicyKind::kDp3, PolicyKind::kForeDiffusion, PolicyKind::kFlowPolicy,
                          PolicyKind::kManiCM, PolicyKind::kSdm}) {
    const PolicyConfig policy = PolicyConfig::defaults_for(kind);
    const std::string name = policy_kind_info(kind).name;
    write_seed(dir, "policy_" + name + ".json", to_bytes(policy.to_json().dump(2)));
    TrainConfig train;
    train.policy = policy;
    write_seed(dir, "train_" + name + ".json", to_bytes(train.to_json().dump()));
  }
  SchedulerConfig ddpm;
  ddpm.type = SchedulerType::DDPM;
  ddpm.beta_schedule = BetaSchedule::Linear;
  write_seed(dir, "scheduler_ddpm.json", to_bytes(ddpm.to_json().dump()));
  write_seed(dir, "scheduler_dp3.json", to_bytes(SchedulerConfig::dp3_published().to_json().dump()));
}

// Accepted configurations must read back from what they write.
template <class Config>
void check_round_trip(const Config& accepted, const char* what) {
  const nlohmann::json written = accepted.to_json();
  try {
    if (Config::from_json(written).to_json() == written) return;
    std::fprintf(stderr, "%s: the round trip changed the configuration:\n%s\n", what, written.dump().c_str());
  } catch (const forediff::Error& e) {
    std::fprintf(stderr, "%s: an accepted configuration does not read back: %s\n%s\n", what, e.what(),
                 written.dump().c_str());
  }
  std::abort();
}

template <class Config>
void read_config(const nlohmann::json& j, const char* what) {
  try {
    check_round_trip(Config::from_json(j), what);
  } catch (const forediff::Error&) {
  }
}

}  // namespace

extern "C" int LLVMFuzzerInitialize(int* argc, char*** argv) {
  forediff_fuzz::seed_mode(argc, argv, write_seeds);
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  return forediff_fuzz::run_input([&] {
    const nlohmann::json j =
        forediff::parse_json_text(std::string(reinterpret_cast<const char*>(data), size), "input.json");
    read_config<forediff::TrainConfig>(j, "TrainConfig");
    read_config<forediff::PolicyConfig>(j, "PolicyConfig");
    read_config<forediff::SchedulerConfig>(j, "SchedulerConfig");
  });
}

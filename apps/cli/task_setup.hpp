// The task a tool runs, as forediff-demos and forediff-eval take it (--task, --noise, --assets), and
// making its name usable by make_env: the built-in tasks are always registered; "metaworld/<name>" tasks
// and "adroit/<name>" tasks are registered here, reading scenes from --assets (or $FOREDIFF_METAWORLD_ASSETS,
// $FOREDIFF_ADROIT_ASSETS) and Adroit's experts from --experts, when forediff was built with MuJoCo.
#pragma once

#include <string>

#include "cli/options.hpp"
#include "forediff/envs/registry.hpp"
#ifdef FOREDIFF_HAVE_METAWORLD
#include "forediff/envs/metaworld/metaworld_env.hpp"
#endif
#ifdef FOREDIFF_HAVE_ADROIT
#include "forediff/envs/adroit/adroit_env.hpp"
#endif

namespace forediff::cli {

struct TaskSelection {
  std::string task;
  double noise_std = 0;  // Gaussian noise (metres) on the clouds' xyz
  std::string
      assets_dir;  // MetaWorld or Adroit scenes; empty: $FOREDIFF_METAWORLD_ASSETS / $FOREDIFF_ADROIT_ASSETS
  std::string experts_dir;  // Adroit's DAPG experts; empty: $FOREDIFF_ADROIT_EXPERTS, else ASSETS/../experts
};

inline void add_task_options(OptionTable& options, TaskSelection& selection) {
  std::string tasks;  // the registry's names, so the help lists what make_env accepts
  for (const std::string& name : env_names()) tasks += name + ", ";
  options
      .add("--task", "T", tasks + "metaworld/<name> (MetaWorld on MuJoCo) or adroit/<door|hammer|pen>",
           selection.task)
      .required();
  options.add("--noise", "STD", "Gaussian noise (metres) added to the clouds' xyz", selection.noise_std,
              in_half_open_range(0, 1));
  options
      .add("--assets", "ASSETS_DIR",
           "MetaWorld's metaworld/envs/assets_v2 folder (metaworld/<name>), or the Adroit scene folder "
           "holding "
           "mj_envs/ and dependencies/Adroit/ (adroit/<name>)",
           selection.assets_dir)
      .default_text("$FOREDIFF_METAWORLD_ASSETS or $FOREDIFF_ADROIT_ASSETS");
  options
      .add("--experts", "DIR",
           "the DAPG experts (door.safetensors, hammer.safetensors, pen.safetensors), "
           "for adroit/<name>",
           selection.experts_dir)
      .default_text("$FOREDIFF_ADROIT_EXPERTS, else the folder experts beside the assets folder");
}

// Registers what the task needs; an unknown task name fails here, before any work.
inline void prepare_task(const TaskSelection& selection) {
  if (selection.task.rfind("metaworld/", 0) == 0) {
#ifdef FOREDIFF_HAVE_METAWORLD
    metaworld::register_metaworld_envs(selection.assets_dir);
#else
    fail("task '", selection.task,
         "' needs the MetaWorld component, which this build lacks (install libmujoco-dev "
         "and the EGL packages with scripts/install_deps.sh and rebuild)");
#endif
  }
  if (selection.task.rfind("adroit/", 0) == 0) {
#ifdef FOREDIFF_HAVE_ADROIT
    adroit::register_adroit_envs(selection.assets_dir, selection.experts_dir);
#else
    fail("task '", selection.task,
         "' needs the Adroit component, which this build lacks (install libmujoco-dev "
         "and the EGL packages with scripts/install_deps.sh and rebuild)");
#endif
  }
  env_entry(selection.task);
}

}  // namespace forediff::cli

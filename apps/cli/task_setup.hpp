// Makes a task name usable by make_env: the built-in tasks are always registered; "metaworld/<name>"
// tasks are registered here, reading scenes from --assets or $FOREDIFF_METAWORLD_ASSETS, when forediff
// was built with MuJoCo.
#pragma once

#include <string>

#include "forediff/envs/registry.hpp"
#ifdef FOREDIFF_HAVE_METAWORLD
#include "forediff/envs/metaworld/metaworld_env.hpp"
#endif

namespace forediff::cli {

inline void prepare_task(const std::string& task, const std::string& assets_dir) {
  if (task.rfind("metaworld/", 0) == 0) {
#ifdef FOREDIFF_HAVE_METAWORLD
    metaworld::register_metaworld_envs(assets_dir);
#else
    (void)assets_dir;
    fail("task '", task, "' needs the MetaWorld component, which this build lacks (install libmujoco-dev and the EGL "
         "packages with scripts/install_deps.sh and rebuild)");
#endif
  }
  env_entry(task);  // unknown task names fail here, before any work
}

}  // namespace forediff::cli

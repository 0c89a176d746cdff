// Where the tests find scene files they do not ship (MetaWorld's assets): the environment variable
// FOREDIFF_METAWORLD_ASSETS when set, else the folder CMake was configured with
// (-DFOREDIFF_METAWORLD_ASSETS=..., which defaults to that variable at configure time). Tests that need
// the scenes skip, naming the folder, when it is absent (docs/metaworld.md, "Scene files").
#pragma once

#include <cstdlib>
#include <filesystem>
#include <string>

namespace forediff_test {

// MetaWorld's metaworld/envs/assets_v2 folder, or "" when none is configured.
inline std::string metaworld_assets_dir() {
  const char* env = std::getenv("FOREDIFF_METAWORLD_ASSETS");
  if (env && *env) return env;
  return FOREDIFF_CONFIGURED_METAWORLD_ASSETS;
}

// True when the folder holds MetaWorld's Sawyer scenes.
inline bool have_metaworld_assets() {
  const std::string dir = metaworld_assets_dir();
  std::error_code ec;
  return !dir.empty() && std::filesystem::is_directory(dir + "/sawyer_xyz", ec);
}

// The reason a test gives when it skips for want of the scenes.
inline std::string metaworld_assets_missing() {
  const std::string dir = metaworld_assets_dir();
  return (dir.empty() ? std::string("no MetaWorld assets folder configured")
                      : "MetaWorld assets folder " + dir + " is absent") +
         " (set FOREDIFF_METAWORLD_ASSETS to a MetaWorld checkout's metaworld/envs/assets_v2)";
}

}  // namespace forediff_test

// Where the tests find scene files they do not ship (MetaWorld's and Adroit's assets): for MetaWorld
// the environment variable FOREDIFF_METAWORLD_ASSETS when set, else the folder CMake was configured with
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

// Adroit's scene folder (DP3's mj_envs tree: mj_envs/hand_manipulation_suite/assets, dependencies/Adroit)
// from $FOREDIFF_ADROIT_ASSETS, else as configured (-DFOREDIFF_ADROIT_ASSETS=...); "" when neither.
// The DAPG experts are found as the library finds them: $FOREDIFF_ADROIT_EXPERTS, else the folder
// "experts" beside the assets (docs/adroit.md).
inline std::string adroit_assets_dir() {
  const char* env = std::getenv("FOREDIFF_ADROIT_ASSETS");
  if (env && *env) return env;
  return FOREDIFF_CONFIGURED_ADROIT_ASSETS;
}

inline bool have_adroit_assets() {
  const std::string dir = adroit_assets_dir();
  std::error_code ec;
  return !dir.empty() && std::filesystem::is_directory(dir + "/mj_envs/hand_manipulation_suite/assets", ec);
}

inline std::string adroit_assets_missing() {
  const std::string dir = adroit_assets_dir();
  return (dir.empty() ? std::string("no Adroit assets folder configured")
                      : "Adroit assets folder " + dir + " is absent") +
         " (set FOREDIFF_ADROIT_ASSETS to the folder holding mj_envs/ and dependencies/Adroit/)";
}

}  // namespace forediff_test

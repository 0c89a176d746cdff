// The calibration behind an environment's frame records (Env::camera_calibration): enough to rebuild
// an observation's cloud from its recorded depth and colour with vision::CloudPipeline. forediff-demos
// writes it into a demonstration store's attributes as "camera" (docs/deployment.md has the keys). The
// row order is a property of each recorded array (data/img, data/depth), as DP3's stores differ in it.
#pragma once

#include <array>
#include <string>

#include <nlohmann/json.hpp>

#include "forediff/core/error.hpp"
#include "forediff/vision/camera.hpp"

namespace forediff {

struct CameraCalibration {
  vision::PinholeIntrinsics intrinsics;
  vision::RigidTransform camera_to_world;  // optical frame (x right, y down, z forward) to the cloud's frame
  bool image_rows_bottom_up = false;       // data/img's row 0 is the image's bottom row
  bool depth_rows_bottom_up = false;       // data/depth's row 0 is the image's bottom row
  std::array<double, 3> crop_min{}, crop_max{};  // the cloud's crop box, bounds exclusive
};

inline nlohmann::json to_json(const CameraCalibration& c) {
  const auto& k = c.intrinsics;
  std::array<double, 16> m{};
  for (int r = 0; r < 3; ++r) {
    for (int q = 0; q < 3; ++q) m[size_t(4 * r + q)] = c.camera_to_world.rotation[size_t(3 * r + q)];
    m[size_t(4 * r + 3)] = c.camera_to_world.translation[size_t(r)];
  }
  m[15] = 1;
  return {{"width", k.width},
          {"height", k.height},
          {"fx", k.fx},
          {"fy", k.fy},
          {"cx", k.cx},
          {"cy", k.cy},
          {"camera_to_world", m},
          {"image_rows", c.image_rows_bottom_up ? "bottom-up" : "top-down"},
          {"depth_rows", c.depth_rows_bottom_up ? "bottom-up" : "top-down"},
          {"depth_unit", "metres"},
          {"crop_min", c.crop_min},
          {"crop_max", c.crop_max},
          {"crop_bounds", "strict"}};
}

namespace detail {
// A row order key's value: "bottom-up" -> true, "top-down" -> false.
inline bool rows_bottom_up(const nlohmann::json& j, const char* key, const std::string& where) {
  const std::string rows = j.at(key).is_string() ? j.at(key).get<std::string>() : "";
  FOREDIFF_CHECK(rows == "bottom-up" || rows == "top-down", where, ": camera calibration '", key,
                 "' must be \"bottom-up\" or \"top-down\"");
  return rows == "bottom-up";
}
}  // namespace detail

// Reads what to_json writes, and the stores written before the row order was per array: their one
// "rows" key holds for both arrays. `where` names the source in errors.
inline CameraCalibration camera_calibration_from_json(const nlohmann::json& j, const std::string& where) {
  FOREDIFF_CHECK(j.is_object(), where, ": camera calibration must be a JSON object");
  for (const char* key :
       {"width", "height", "fx", "fy", "cx", "cy", "camera_to_world", "crop_min", "crop_max"})
    FOREDIFF_CHECK(j.contains(key), where, ": camera calibration has no '", key, "'");
  const bool per_array = j.contains("image_rows") || j.contains("depth_rows");
  if (per_array) {
    for (const char* key : {"image_rows", "depth_rows"})
      FOREDIFF_CHECK(j.contains(key), where, ": camera calibration has no '", key, "'");
  } else {
    FOREDIFF_CHECK(j.contains("rows"), where,
                   ": camera calibration has no 'rows' (nor 'image_rows' and 'depth_rows')");
  }
  CameraCalibration c;
  try {
    c.intrinsics = {j.at("width").get<int>(), j.at("height").get<int>(), j.at("fx").get<double>(),
                    j.at("fy").get<double>(), j.at("cx").get<double>(),  j.at("cy").get<double>()};
    c.camera_to_world =
        vision::RigidTransform::from_matrix(j.at("camera_to_world").get<std::array<double, 16>>());
    c.crop_min = j.at("crop_min").get<std::array<double, 3>>();
    c.crop_max = j.at("crop_max").get<std::array<double, 3>>();
  } catch (const nlohmann::json::exception& e) {
    fail(where, ": camera calibration: ", e.what());
  }
  c.image_rows_bottom_up = detail::rows_bottom_up(j, per_array ? "image_rows" : "rows", where);
  c.depth_rows_bottom_up = detail::rows_bottom_up(j, per_array ? "depth_rows" : "rows", where);
  c.intrinsics.check(where.c_str());
  c.camera_to_world.check(where.c_str());
  return c;
}

}  // namespace forediff

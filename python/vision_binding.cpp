// forediff.Camera and forediff.CloudPipeline: vision::CameraFrame over NumPy arrays, and
// vision::CloudPipeline. A Camera reads its depth and colour arrays in place wherever their dtype and
// layout allow (native uint16 / float32 depth, uint8 colour, packed pixels, rows any whole number of
// elements apart, reversed included) and keeps a reference to them; other arrays are converted once, when
// the Camera is made, into C-ordered arrays the Camera holds. run releases the GIL.
#include <array>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <initializer_list>
#include <limits>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include <pybind11/stl.h>
#include <nlohmann/json.hpp>

#include "bindings.hpp"
#include "forediff/envs/camera_calibration.hpp"
#include "thread_setting.hpp"

namespace py = pybind11;

namespace forediff::python {
namespace {

using vision::CameraFrame;
using vision::CloudPipelineOptions;

std::string type_name(const py::handle& v) { return py::str(py::type::of(v).attr("__name__")); }

bool is_bool(const py::handle& v) {
  return PyBool_Check(v.ptr()) || py::isinstance(v, py::module_::import("numpy").attr("bool_"));
}

int64_t to_int(const py::handle& v, const std::string& what) {
  if (is_bool(v) || !PyIndex_Check(v.ptr())) fail(what, " must be an integer, got ", type_name(v));
  const auto index = py::reinterpret_steal<py::object>(PyNumber_Index(v.ptr()));
  int overflow = 0;
  const long long n = index ? PyLong_AsLongLongAndOverflow(index.ptr(), &overflow) : -1;
  if (!index || overflow || (n == -1 && PyErr_Occurred())) {
    PyErr_Clear();
    fail(what, " must be an integer in the range of int64, got ", std::string(py::repr(v)));
  }
  return n;
}

double to_double(const py::handle& v, const std::string& what) {
  if (is_bool(v) || PyUnicode_Check(v.ptr()) || PyBytes_Check(v.ptr()))
    fail(what, " must be a number, got ", type_name(v));
  const double d = PyFloat_AsDouble(v.ptr());
  if (d == -1.0 && PyErr_Occurred()) {
    PyErr_Clear();
    fail(what, " must be a number, got ", type_name(v));
  }
  return d;
}

bool to_bool(const py::handle& v, const std::string& what) {
  if (!is_bool(v)) fail(what, " must be True or False, got ", type_name(v));
  return PyObject_IsTrue(v.ptr()) == 1;
}

// One of `choices`, by name.
std::string to_choice(const py::handle& v, const std::string& what,
                      std::initializer_list<const char*> choices) {
  std::string list;
  for (const char* c : choices) list += std::string(list.empty() ? "\"" : ", \"") + c + "\"";
  if (!PyUnicode_Check(v.ptr())) fail(what, " must be one of ", list, ", got ", type_name(v));
  const std::string s = py::str(v);
  for (const char* c : choices)
    if (s == c) return s;
  fail(what, " must be one of ", list, ", got \"", s, "\"");
}

using DoubleArray = py::array_t<double, py::array::c_style | py::array::forcecast>;

// `value` as float64 numbers of the given shape; else an error naming `what` and `expected`.
DoubleArray numbers(const py::handle& value, std::initializer_list<py::ssize_t> shape,
                    const std::string& what, const char* expected) {
  if (PyUnicode_Check(value.ptr()) || value.is_none())
    fail(what, " must be ", expected, ", got ", type_name(value));
  const DoubleArray a = DoubleArray::ensure(value);
  if (!a) fail(what, " must be ", expected, ", got ", type_name(value));
  bool same = a.ndim() == py::ssize_t(shape.size());
  for (size_t d = 0; same && d < shape.size(); ++d) same = a.shape(py::ssize_t(d)) == shape.begin()[d];
  if (!same) fail(what, " must be ", expected, ", got an array of shape ", shape_text(a));
  return a;
}

std::array<double, 3> xyz(const py::handle& value, const std::string& what) {
  const DoubleArray a = numbers(value, {3}, what, "3 numbers (x, y, z) or None");
  return {a.at(0), a.at(1), a.at(2)};
}

// ------------------------------------------------------------------------------------------------ Camera

struct Camera {
  CameraFrame frame;
  py::array depth, color;  // what `frame` views: the caller's arrays where their layout allowed, else copies
  bool depth_bottom_up = false, color_bottom_up = false;  // the arrays' row orders

  static const char* order(bool bottom_up) { return bottom_up ? "bottom-up" : "top-down"; }
  // The arrays' shared row order; None where they differ (a calibration may say so).
  py::object rows() const {
    return depth_bottom_up == color_bottom_up ? py::object(py::str(order(depth_bottom_up))) : py::none();
  }
};

// The byte step between image rows when `a` ([H, W] or [H, W, 3], items of `item` bytes, pixels of
// `pixel` bytes) can be read in place: aligned, pixels (and their channels) packed, rows a whole number
// of items apart and not overlapping. nullopt otherwise.
std::optional<int64_t> row_step(const py::array& a, py::ssize_t pixel, py::ssize_t item) {
  const py::ssize_t h = a.shape(0), w = a.shape(1);
  if (reinterpret_cast<uintptr_t>(a.data()) % uintptr_t(item) != 0) return std::nullopt;
  if (w > 1 && a.strides(1) != pixel) return std::nullopt;
  if (a.ndim() == 3 && a.strides(2) != item) return std::nullopt;
  if (h == 1) return int64_t(pixel) * w;
  const int64_t step = a.strides(0);
  if (step % item != 0 || std::abs(step) < int64_t(pixel) * w) return std::nullopt;
  return step;
}

// `value` as an array (itself where it is one); null for strings and what NumPy cannot convert.
py::array as_array(const py::handle& value) {
  if (PyUnicode_Check(value.ptr()) || PyBytes_Check(value.ptr()))
    return py::reinterpret_steal<py::array>(py::handle());
  return py::array::ensure(value);
}

void set_depth(Camera& c, const py::handle& value, double depth_scale) {
  py::array a = as_array(value);
  if (!a) fail("Camera: depth is not an array (got ", type_name(value), ")");
  const bool u16 = a.dtype().kind() == 'u' && a.dtype().itemsize() == 2;
  if (!u16 && a.dtype().kind() != 'f')
    fail("Camera: depth has dtype ", std::string(py::str(a.dtype())),
         "; expected uint16 (units of depth_scale metres) or float32 (metres)");
  if (a.ndim() != 2) fail("Camera: depth must be a 2-D array [H, W], got shape ", shape_text(a));
  if (a.shape(0) == 0 || a.shape(1) == 0) fail("Camera: depth image of shape ", shape_text(a), " is empty");
  if (a.shape(0) > std::numeric_limits<int>::max() || a.shape(1) > std::numeric_limits<int>::max())
    fail("Camera: depth image of shape ", shape_text(a), " is too large");
  const py::ssize_t item = u16 ? 2 : 4;
  // Byte-swapped uint16 and float dtypes other than float32 fail these checks and are converted.
  const bool native = u16 ? py::isinstance<py::array_t<uint16_t>>(a) : py::isinstance<py::array_t<float>>(a);
  std::optional<int64_t> step = native ? row_step(a, item, item) : std::nullopt;
  if (!step) {
    if (u16)
      a = py::array_t<uint16_t, py::array::c_style | py::array::forcecast>::ensure(a);
    else
      a = FloatArray::ensure(a);
    if (!a) fail("Camera: depth could not be converted to ", u16 ? "uint16" : "float32");
    step = int64_t(item) * a.shape(1);
  }
  const int w = int(a.shape(1)), h = int(a.shape(0));
  c.frame.depth =
      u16 ? vision::DepthImage::from_uint16(static_cast<const uint16_t*>(a.data()), w, h, depth_scale)
          : vision::DepthImage::from_float(static_cast<const float*>(a.data()), w, h);
  c.frame.depth.row_stride = *step / item;  // from_* take only positive strides
  c.depth = std::move(a);
}

void set_color(Camera& c, const py::handle& value) {
  if (value.is_none()) return;
  py::array a = as_array(value);
  if (!a) fail("Camera: color is not an array (got ", type_name(value), ")");
  if (a.ndim() != 3 || a.shape(2) != 3)
    fail("Camera: color must be a uint8 array [H, W, 3] (RGB), got shape ", shape_text(a));
  if (a.dtype().kind() != 'u' || a.dtype().itemsize() != 1)
    fail("Camera: color has dtype ", std::string(py::str(a.dtype())), "; expected uint8 (RGB, 0..255)");
  if (a.shape(0) != c.frame.depth.height || a.shape(1) != c.frame.depth.width)
    fail("Camera: color has shape ", shape_text(a), ", the depth image (", c.frame.depth.height, ", ",
         c.frame.depth.width, "); register colour to depth first");
  std::optional<int64_t> step = row_step(a, 3, 1);
  if (!step) {
    a = py::array_t<uint8_t, py::array::c_style | py::array::forcecast>::ensure(a);
    if (!a) fail("Camera: color could not be converted to uint8");
    step = 3 * int64_t(a.shape(1));
  }
  c.frame.color =
      vision::ColorImage::from_rgb(static_cast<const uint8_t*>(a.data()), int(a.shape(1)), int(a.shape(0)));
  c.frame.color.row_stride = *step;
  c.color = std::move(a);
}

vision::PinholeIntrinsics intrinsics_of(const py::handle& value, int width, int height) {
  vision::PinholeIntrinsics k;
  k.width = width, k.height = height;
  double* fields[4] = {&k.fx, &k.fy, &k.cx, &k.cy};
  const char* names[4] = {"fx", "fy", "cx", "cy"};
  if (py::isinstance<py::dict>(value)) {
    const py::dict d = py::reinterpret_borrow<py::dict>(value);
    for (int i = 0; i < 4; ++i) {
      if (!d.contains(names[i]))
        fail("Camera: intrinsics have no '", names[i], "' (fx, fy, cx, cy in pixels)");
      *fields[i] = to_double(d[names[i]], std::string("Camera: intrinsics['") + names[i] + "']");
    }
    for (const auto& item : d) {
      const std::string key = py::str(item.first);
      if (key == "width" || key == "height") {
        const int64_t n = to_int(item.second, "Camera: intrinsics['" + key + "']");
        if (n != (key == "width" ? width : height))
          fail("Camera: the intrinsics are for an image ", key, " of ", n, ", the depth image's is ",
               key == "width" ? width : height);
      } else if (key != "fx" && key != "fy" && key != "cx" && key != "cy") {
        fail("Camera: intrinsics have an unknown key '", key,
             "' (fx, fy, cx, cy, and optionally width, height)");
      }
    }
  } else {
    const DoubleArray a =
        numbers(value, {4}, "Camera: intrinsics", "(fx, fy, cx, cy) or a dict with those keys");
    for (int i = 0; i < 4; ++i) *fields[i] = a.at(i);
  }
  return k;
}

vision::RigidTransform pose_of(const py::handle& value) {
  if (value.is_none()) return vision::RigidTransform::identity();
  const DoubleArray a = numbers(value, {4, 4}, "Camera: camera_to_world", "a 4x4 matrix (or None)");
  std::array<double, 16> m{};
  std::copy(a.data(), a.data() + 16, m.begin());
  return vision::RigidTransform::from_matrix(m);
}

bool bottom_up_of(const py::handle& rows) {
  return to_choice(rows, "Camera: rows", {"top-down", "bottom-up"}) == "bottom-up";
}

// The rest of a Camera once its images are set: calibration, the arrays' row orders, and the frame's
// checks.
void finish(Camera& c, const vision::PinholeIntrinsics& k, const vision::RigidTransform& pose,
            bool depth_bottom_up, bool color_bottom_up) {
  c.frame.intrinsics = k;
  c.frame.camera_to_world = pose;
  c.depth_bottom_up = depth_bottom_up, c.color_bottom_up = color_bottom_up;
  if (depth_bottom_up) c.frame.depth = c.frame.depth.flipped_rows();
  if (color_bottom_up && c.frame.has_color()) c.frame.color = c.frame.color.flipped_rows();
  c.frame.check("Camera");
}

double depth_scale_of(const py::handle& value) {
  const double s = to_double(value, "Camera: depth_scale");
  FOREDIFF_CHECK(std::isfinite(s) && s > 0, "Camera: depth_scale ", s,
                 " metres per unit must be finite and positive");
  return s;
}

std::unique_ptr<Camera> make_camera(const py::object& depth, const py::object& intrinsics,
                                    const py::object& camera_to_world, const py::object& color,
                                    const py::object& depth_scale, const py::object& rows) {
  auto c = std::make_unique<Camera>();
  set_depth(*c, depth, depth_scale_of(depth_scale));
  set_color(*c, color);
  const vision::PinholeIntrinsics k = intrinsics_of(intrinsics, c->frame.depth.width, c->frame.depth.height);
  const bool bottom_up = bottom_up_of(rows);
  finish(*c, k, pose_of(camera_to_world), bottom_up, bottom_up);
  return c;
}

std::unique_ptr<Camera> camera_from_calibration(const py::object& depth, const py::object& color,
                                                const py::object& calibration,
                                                const py::object& depth_scale) {
  const char* where = "Camera.from_calibration";
  std::string text;
  if (PyUnicode_Check(calibration.ptr())) {
    text = py::str(calibration);
  } else {
    if (!py::isinstance<py::dict>(calibration))
      fail(where, ": calibration must be a dict (a demonstration store's 'camera' attribute) or its ",
           "JSON text, got ", type_name(calibration));
    try {
      text = py::str(py::module_::import("json").attr("dumps")(calibration));
    } catch (py::error_already_set& e) {
      fail(where, ": calibration is not plain JSON data (", e.what(), ")");
    }
  }
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(text);
  } catch (const nlohmann::json::exception& e) {
    fail(where, ": calibration is not valid JSON (", e.what(), ")");
  }
  const CameraCalibration cal = camera_calibration_from_json(j, where);
  auto c = std::make_unique<Camera>();
  set_depth(*c, depth, depth_scale_of(depth_scale));
  set_color(*c, color);
  finish(*c, cal.intrinsics, cal.camera_to_world, cal.depth_rows_bottom_up, cal.image_rows_bottom_up);
  return c;
}

py::array_t<double> pose_matrix(const vision::RigidTransform& t) {
  py::array_t<double> m({4, 4});
  double* p = m.mutable_data();
  for (int r = 0; r < 3; ++r) {
    for (int q = 0; q < 3; ++q) p[4 * r + q] = t.rotation[size_t(3 * r + q)];
    p[4 * r + 3] = t.translation[size_t(r)];
  }
  p[12] = p[13] = p[14] = 0, p[15] = 1;
  return m;
}

// ----------------------------------------------------------------------------------------- CloudPipeline

// vision::CloudPipeline with a lock (one run at a time, so Python threads may share a pipeline) and its
// thread count.
class Pipeline {
 public:
  Pipeline(const CloudPipelineOptions& options, int threads)
      : pipeline_(options), threads_(resolve_threads(threads)) {}

  const CloudPipelineOptions& options() const { return pipeline_.options(); }  // fixed at construction
  int64_t channels() const { return pipeline_.channels(); }
  int threads() const { return threads_; }

  void run(const std::vector<CameraFrame>& frames, float* out) {
    std::lock_guard<std::mutex> lock(mutex_);
    with_thread_count(threads_, [&] { pipeline_.run(frames, out); });
  }
  vision::CloudStats stats() {
    std::lock_guard<std::mutex> lock(mutex_);
    return pipeline_.stats();
  }

 private:
  vision::CloudPipeline pipeline_;
  int threads_;
  std::mutex mutex_;
};

py::array_t<float> run_pipeline(Pipeline& p, const py::handle& cameras) {
  std::vector<py::object> keep;  // destroyed after the GIL is taken back
  const std::vector<CameraFrame> frames = camera_frames(cameras, "CloudPipeline.run", keep);
  py::array_t<float> cloud(
      std::vector<py::ssize_t>{py::ssize_t(p.options().num_points), py::ssize_t(p.channels())});
  float* out = cloud.mutable_data();
  {
    py::gil_scoped_release nogil;
    p.run(frames, out);
  }
  return cloud;
}

std::string number_text(double v) { return py::str(py::float_(v)); }

std::string pipeline_repr(const Pipeline& p) {
  const CloudPipelineOptions& o = p.options();
  std::string s = "forediff.CloudPipeline(num_points=" + std::to_string(o.num_points) +
                  ", color=" + (o.color ? "True" : "False");
  auto box = [](const std::array<double, 3>& b) {
    return "(" + number_text(b[0]) + ", " + number_text(b[1]) + ", " + number_text(b[2]) + ")";
  };
  s += ", crop_min=" + box(o.crop_min) + ", crop_max=" + box(o.crop_max);
  if (o.voxel_size > 0) s += ", voxel_size=" + number_text(o.voxel_size);
  if (o.fps_seed) s += ", fps_seed=" + std::to_string(*o.fps_seed);
  return s + ", threads=" + std::to_string(p.threads()) + ")";
}

const char* kCameraDoc =
    R"(One depth camera's frame: its depth (and optionally colour) image and its calibration.

Camera(depth, intrinsics, camera_to_world=None, color=None, depth_scale=0.001, rows="top-down")

depth: [H, W] uint16 (units of depth_scale metres, e.g. a RealSense Z16 frame) or float32 (metres; other
       floating dtypes are converted). 0 (or less) is no measurement; NaN is handled as the pipeline's
       non_finite_depth says.
intrinsics: (fx, fy, cx, cy) in pixels, or a dict with those keys (and optionally width, height, which
            must match the depth image).
camera_to_world: the camera's pose, a 4x4 matrix taking optical-frame points (x right, y down, z forward)
                 to the world frame; None: the identity.
color: optional uint8 [H, W, 3] RGB image registered to the depth image.
depth_scale: metres per unit of a uint16 depth image (ignored for float depth).
rows: "top-down" (row 0 is the image's top) or "bottom-up" (the arrays hold the rows in reverse order,
      as OpenGL readouts and DP3's recorded MetaWorld data/depth do).

uint16 / float32 depth and uint8 colour arrays whose pixels are packed are read in place (no copy), also
through views with strided or reversed rows: the Camera keeps a reference to them, and writing to them
changes the next cloud. Other arrays are converted once, here.)";

const char* kPipelineDoc = R"(Depth cameras to the point cloud a DP3-style policy reads.

CloudPipeline(num_points=512, color=False, crop_min=None, crop_max=None, crop_bounds="strict",
              min_depth=0, max_depth=inf, voxel_size=0, fps_seed=None, non_finite_depth="error",
              empty_cloud_is_error=True, threads=0)

Every camera's depth is back-projected into the world frame, the cameras are fused (in list order),
cropped to the box [crop_min, crop_max] (None: unbounded; crop_bounds "strict" keeps min < xyz < max as
DP3 does, "inclusive" min <= xyz <= max), optionally merged on a voxel grid of voxel_size metres (0: no
grid), and reduced to num_points by farthest point sampling, from the first point or, with fps_seed, from
a point drawn with that seed. Fewer points than num_points are padded with zero rows.
color: [N, 6] clouds (x, y, z, r, g, b with rgb in 0..255, DP3's layout), else [N, 3].
min_depth, max_depth: measurements outside this range (metres) are dropped.
non_finite_depth: "error" (NaN or infinite depth is an error naming the pixel) or "skip" (no measurement).
empty_cloud_is_error: no point left is an error naming each camera's counts; False gives a cloud of zeros.
threads: worker threads (0: OMP_NUM_THREADS, else every core). Results do not depend on it.)";

}  // namespace

std::vector<CameraFrame> camera_frames(const py::handle& cameras, const std::string& who,
                                       std::vector<py::object>& keep) {
  std::vector<CameraFrame> frames;
  auto add = [&](const py::handle& c, const std::string& what) {
    if (!py::isinstance<Camera>(c))
      fail(who, ": ", what, " is not a forediff.Camera (got ", type_name(c), ")");
    keep.push_back(py::reinterpret_borrow<py::object>(c));
    frames.push_back(c.cast<const Camera&>().frame);
  };
  if (cameras.is_none()) return frames;
  if (py::isinstance<Camera>(cameras)) {
    add(cameras, "cameras");
    return frames;
  }
  if (!py::isinstance<py::sequence>(cameras) || PyUnicode_Check(cameras.ptr()))
    fail(who, ": cameras must be a forediff.Camera or a list of them, got ", type_name(cameras));
  const auto list = py::reinterpret_borrow<py::sequence>(cameras);
  for (size_t i = 0; i < list.size(); ++i) add(list[i], "cameras[" + std::to_string(i) + "]");
  return frames;
}

CloudPipelineOptions cloud_options(const py::dict& options, const std::string& who, CloudPipelineOptions o) {
  const double inf = std::numeric_limits<double>::infinity();
  for (const auto& item : options) {
    const std::string key = py::str(item.first), what = who + ": " + key;
    const py::handle v = item.second;
    if (key == "num_points") {
      o.num_points = to_int(v, what);
    } else if (key == "color") {
      o.color = to_bool(v, what);
    } else if (key == "crop_min") {
      o.crop_min = v.is_none() ? std::array<double, 3>{-inf, -inf, -inf} : xyz(v, what);
    } else if (key == "crop_max") {
      o.crop_max = v.is_none() ? std::array<double, 3>{inf, inf, inf} : xyz(v, what);
    } else if (key == "crop_bounds") {
      o.crop_bounds = to_choice(v, what, {"strict", "inclusive"}) == "strict" ? BoxBounds::kStrict
                                                                              : BoxBounds::kInclusive;
    } else if (key == "min_depth") {
      o.min_depth = to_double(v, what);
    } else if (key == "max_depth") {
      o.max_depth = to_double(v, what);
    } else if (key == "voxel_size") {
      o.voxel_size = to_double(v, what);
    } else if (key == "fps_seed") {
      if (v.is_none()) {
        o.fps_seed.reset();
      } else {
        const int64_t seed = to_int(v, what);
        FOREDIFF_CHECK(seed >= 0, what, " must be non-negative (or None), got ", seed);
        o.fps_seed = uint64_t(seed);
      }
    } else if (key == "non_finite_depth") {
      o.non_finite_depth = to_choice(v, what, {"error", "skip"}) == "error" ? vision::NonFiniteDepth::kError
                                                                            : vision::NonFiniteDepth::kSkip;
    } else if (key == "empty_cloud_is_error") {
      o.empty_cloud_is_error = to_bool(v, what);
    } else {
      fail(who, ": unknown cloud option '", key,
           "' (num_points, color, crop_min, crop_max, crop_bounds, min_depth, max_depth, voxel_size, "
           "fps_seed, "
           "non_finite_depth, empty_cloud_is_error)");
    }
  }
  return o;
}

py::dict cloud_options_dict(const CloudPipelineOptions& o) {
  py::dict d;
  d["num_points"] = o.num_points;
  d["color"] = o.color;
  d["crop_min"] = py::make_tuple(o.crop_min[0], o.crop_min[1], o.crop_min[2]);
  d["crop_max"] = py::make_tuple(o.crop_max[0], o.crop_max[1], o.crop_max[2]);
  d["crop_bounds"] = o.crop_bounds == BoxBounds::kStrict ? "strict" : "inclusive";
  d["min_depth"] = o.min_depth;
  d["max_depth"] = o.max_depth;
  d["voxel_size"] = o.voxel_size;
  d["fps_seed"] = o.fps_seed ? py::object(py::int_(*o.fps_seed)) : py::object(py::none());
  d["non_finite_depth"] = o.non_finite_depth == vision::NonFiniteDepth::kError ? "error" : "skip";
  d["empty_cloud_is_error"] = o.empty_cloud_is_error;
  return d;
}

std::optional<CloudPipelineOptions> pipeline_options(const py::handle& value) {
  if (!py::isinstance<Pipeline>(value)) return std::nullopt;
  return value.cast<const Pipeline&>().options();
}

py::dict stats_dict(const vision::CloudStats& s) {
  py::dict d;
  d["measured"] = s.measured;
  d["kept"] = s.kept;
  d["sampled_from"] = s.sampled_from;
  d["padded"] = s.padded;
  return d;
}

void bind_vision(py::module_& m) {
  py::class_<Camera>(m, "Camera", kCameraDoc)
      .def(py::init(&make_camera), py::arg("depth"), py::arg("intrinsics"),
           py::arg("camera_to_world") = py::none(), py::arg("color") = py::none(),
           py::arg("depth_scale") = 0.001, py::arg("rows") = "top-down")
      .def_static("from_calibration", &camera_from_calibration, py::arg("depth"), py::arg("color"),
                  py::arg("calibration"), py::arg("depth_scale") = 0.001,
                  R"(A Camera from a recorded frame and the calibration forediff-demos writes.

calibration: a demonstration store's "camera" attribute (a dict, or its JSON text): width, height, fx, fy,
             cx, cy, camera_to_world (16 numbers, row-major), image_rows and depth_rows (each "bottom-up" or
             "top-down": the row order of color and of depth; a store written before they were per array
             has one "rows" for both), crop_min, crop_max. The crop box is the pipeline's to use:
             CloudPipeline(crop_min=..., crop_max=...).
depth, color: as Camera takes them (color may be None); depth_scale for uint16 depth.)")
      .def_property_readonly(
          "depth", [](const Camera& c) { return c.depth; },
          "The depth array the camera reads: the one given where it was read in place.")
      .def_property_readonly(
          "color",
          [](const Camera& c) -> py::object {
            return c.color ? py::object(c.color) : py::object(py::none());
          },
          "The colour array the camera reads (None without colour).")
      .def_property_readonly("width", [](const Camera& c) { return c.frame.depth.width; })
      .def_property_readonly("height", [](const Camera& c) { return c.frame.depth.height; })
      .def_property_readonly("has_color", [](const Camera& c) { return c.frame.has_color(); })
      .def_property_readonly(
          "intrinsics",
          [](const Camera& c) {
            const auto& k = c.frame.intrinsics;
            py::dict d;
            d["fx"] = k.fx, d["fy"] = k.fy, d["cx"] = k.cx, d["cy"] = k.cy;
            d["width"] = k.width, d["height"] = k.height;
            return d;
          },
          "{'fx', 'fy', 'cx', 'cy', 'width', 'height'}")
      .def_property_readonly(
          "camera_to_world", [](const Camera& c) { return pose_matrix(c.frame.camera_to_world); },
          "The pose as a new 4x4 float64 array.")
      .def_property_readonly("rows", &Camera::rows,
                             "The arrays' row order, \"bottom-up\" or \"top-down\"; None where depth and "
                             "color differ (see depth_rows, color_rows).")
      .def_property_readonly(
          "depth_rows", [](const Camera& c) { return Camera::order(c.depth_bottom_up); },
          "The depth array's row order.")
      .def_property_readonly(
          "color_rows", [](const Camera& c) { return Camera::order(c.color_bottom_up); },
          "The colour array's row order (as given, also without colour).")
      .def_property_readonly(
          "depth_scale",
          [](const Camera& c) -> std::optional<double> {
            if (c.frame.depth.encoding != vision::DepthEncoding::kUint16) return std::nullopt;
            return c.frame.depth.metres_per_unit;
          },
          "Metres per unit of a uint16 depth image; None for float depth (metres).")
      .def("__repr__", [](const Camera& c) {
        return "forediff.Camera(" + std::to_string(c.frame.depth.width) + "x" +
               std::to_string(c.frame.depth.height) + ", depth " +
               (c.frame.depth.encoding == vision::DepthEncoding::kUint16 ? "uint16" : "float32") +
               (c.frame.has_color() ? ", color" : "") + ", depth rows '" + Camera::order(c.depth_bottom_up) +
               "', color rows '" + Camera::order(c.color_bottom_up) + "')";
      });

  py::class_<Pipeline>(m, "CloudPipeline", kPipelineDoc)
      .def(py::init([](const py::object& num_points, const py::object& color, const py::object& crop_min,
                       const py::object& crop_max, const py::object& crop_bounds, const py::object& min_depth,
                       const py::object& max_depth, const py::object& voxel_size, const py::object& fps_seed,
                       const py::object& non_finite_depth, const py::object& empty_cloud_is_error,
                       int threads) {
             py::dict d;
             d["num_points"] = num_points, d["color"] = color, d["crop_min"] = crop_min,
             d["crop_max"] = crop_max;
             d["crop_bounds"] = crop_bounds, d["min_depth"] = min_depth, d["max_depth"] = max_depth;
             d["voxel_size"] = voxel_size, d["fps_seed"] = fps_seed, d["non_finite_depth"] = non_finite_depth;
             d["empty_cloud_is_error"] = empty_cloud_is_error;
             return std::make_unique<Pipeline>(cloud_options(d, "CloudPipeline"), threads);
           }),
           py::arg("num_points") = 512, py::arg("color") = false, py::arg("crop_min") = py::none(),
           py::arg("crop_max") = py::none(), py::arg("crop_bounds") = "strict", py::arg("min_depth") = 0.0,
           py::arg("max_depth") = std::numeric_limits<double>::infinity(), py::arg("voxel_size") = 0.0,
           py::arg("fps_seed") = py::none(), py::arg("non_finite_depth") = "error",
           py::arg("empty_cloud_is_error") = true, py::arg("threads") = 0)
      .def("run", &run_pipeline, py::arg("cameras"),
           R"(The fused cloud of `cameras` (a Camera or a list of them, fused in that order): a new float32
array [num_points, channels].

Releases the GIL; one run at a time per pipeline. The cameras' arrays are read during the call: do not
write to them from another thread meanwhile.)")
      .def_property_readonly(
          "stats", [](Pipeline& p) { return stats_dict(p.stats()); },
          "Counts of the last run: measured (per camera: pixels with depth in range), kept "
          "(per camera: of those, inside the crop box), sampled_from (points or voxels "
          "sampling chose from), padded (zero rows appended).")
      .def_property_readonly("channels", &Pipeline::channels, "3, or 6 with colour.")
      .def_property_readonly("num_points", [](const Pipeline& p) { return p.options().num_points; })
      .def_property_readonly("color", [](const Pipeline& p) { return p.options().color; })
      .def_property_readonly("threads", &Pipeline::threads)
      .def_property_readonly(
          "options", [](const Pipeline& p) { return cloud_options_dict(p.options()); },
          "The options as keyword arguments: CloudPipeline(**options) builds the same "
          "pipeline, and PolicyRunner takes them.")
      .def("__repr__", &pipeline_repr);
}

}  // namespace forediff::python

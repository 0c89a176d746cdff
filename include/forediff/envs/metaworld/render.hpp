// Offscreen rendering of a MetaWorld scene with MuJoCo 2.2.2 on EGL (no display; Mesa's llvmpipe on a
// CPU box, the GPU driver where one exists) and DP3's point clouds from it: camera corner2 moved to
// DP3's position, 128x128 depth, and the cloud through forediff's camera pipeline (vision/) with
// Open3D's intrinsics, DP3's frame convention, crop and farthest point sampling. One Renderer per environment; it may be used from any thread, one at a time.
#pragma once

#include <EGL/egl.h>
#include <EGL/eglext.h>
#include <mujoco/mujoco.h>

#include <cmath>
#include <cstdint>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/data/point_cloud.hpp"
#include "forediff/vision/cloud_pipeline.hpp"

namespace forediff {
namespace metaworld {

// DP3's cloud settings (metaworld_wrapper.py, mujoco_point_cloud.py).
struct CloudOptions {
  int image_size = 128;
  double camera_pos[3] = {0.6, 0.295, 0.8};  // corner2's cam_pos as DP3 overrides it
  std::array<double, 3> crop_min{-0.5, -1.5, -0.795};
  std::array<double, 3> crop_max{1.0, -0.4, 100.0};
  // The clip planes DP3's wrapper sets (vis.map.znear / zfar, fractions of the model's extent); they
  // also fix the depth decode's near and far. With the scene files' own values (0.01 and MuJoCo's
  // default far, 50) the skybox's pixels decode to tens of metres.
  double znear = 0.1, zfar = 1.5;
  // MuJoCo's shadow and reflection passes: off gives the same depth several times faster.
  bool shadows = false;
  bool reflections = false;
};

namespace detail {

// One EGL display for the process: the device platform first (picks a GPU where there is one), then
// Mesa's surfaceless platform, then the default display.
inline EGLDisplay egl_display() {
  static std::once_flag once;
  static EGLDisplay dpy = EGL_NO_DISPLAY;
  static std::string why;
  std::call_once(once, [] {
    auto get_platform = reinterpret_cast<PFNEGLGETPLATFORMDISPLAYEXTPROC>(eglGetProcAddress("eglGetPlatformDisplayEXT"));
    auto query_devices = reinterpret_cast<PFNEGLQUERYDEVICESEXTPROC>(eglGetProcAddress("eglQueryDevicesEXT"));
    EGLint major = 0, minor = 0;
    if (get_platform && query_devices) {
      EGLDeviceEXT devs[16];
      EGLint n = 0;
      if (query_devices(16, devs, &n)) {
        for (EGLint i = 0; i < n && dpy == EGL_NO_DISPLAY; ++i) {
          EGLDisplay d = get_platform(EGL_PLATFORM_DEVICE_EXT, devs[i], nullptr);
          if (d != EGL_NO_DISPLAY && eglInitialize(d, &major, &minor)) dpy = d;
        }
      }
    }
#ifdef EGL_PLATFORM_SURFACELESS_MESA
    if (dpy == EGL_NO_DISPLAY && get_platform) {
      EGLDisplay d = get_platform(EGL_PLATFORM_SURFACELESS_MESA, EGL_DEFAULT_DISPLAY, nullptr);
      if (d != EGL_NO_DISPLAY && eglInitialize(d, &major, &minor)) dpy = d;
    }
#endif
    if (dpy == EGL_NO_DISPLAY) {
      EGLDisplay d = eglGetDisplay(EGL_DEFAULT_DISPLAY);
      if (d != EGL_NO_DISPLAY && eglInitialize(d, &major, &minor)) dpy = d;
    }
  });
  FOREDIFF_CHECK(dpy != EGL_NO_DISPLAY, "metaworld render: no EGL display (tried the device, Mesa surfaceless "
                 "and default platforms); install libegl1 libegl-mesa0 libgl1-mesa-dri "
                 "(scripts/install_deps.sh)");
  return dpy;
}

}  // namespace detail

// RGB + depth of one camera, rows top-down (already flipped from OpenGL's bottom-up readout).
struct Frame {
  int width = 0, height = 0;
  std::vector<uint8_t> rgb;  // height * width * 3
  std::vector<float> depth;  // metres along the camera axis, height * width
};

class Renderer {
 public:
  // Edits corner2's model->cam_pos and the model's clip planes (DP3 does the same); the model must
  // outlive the renderer.
  Renderer(mjModel* m, CloudOptions opt = {}) : m_(m), opt_(opt) {
    FOREDIFF_CHECK(opt_.image_size >= 8 && opt_.image_size <= 1024, "metaworld Renderer: image_size ",
                   opt_.image_size, " must be in [8, 1024]");
    FOREDIFF_CHECK(opt_.znear > 0 && opt_.zfar > opt_.znear, "metaworld Renderer: clip planes znear ", opt_.znear,
                   " and zfar ", opt_.zfar, " must satisfy 0 < znear < zfar");
    dpy_ = detail::egl_display();
    const EGLint cfg_attr[] = {EGL_RED_SIZE, 8, EGL_GREEN_SIZE, 8, EGL_BLUE_SIZE, 8, EGL_ALPHA_SIZE, 8,
                               EGL_DEPTH_SIZE, 24, EGL_STENCIL_SIZE, 8, EGL_COLOR_BUFFER_TYPE, EGL_RGB_BUFFER,
                               EGL_SURFACE_TYPE, EGL_PBUFFER_BIT, EGL_RENDERABLE_TYPE, EGL_OPENGL_BIT, EGL_NONE};
    EGLConfig cfg;
    EGLint n = 0;
    FOREDIFF_CHECK(eglChooseConfig(dpy_, cfg_attr, &cfg, 1, &n) && n > 0,
                   "metaworld Renderer: no EGL config with OpenGL and pbuffer support");
    FOREDIFF_CHECK(eglBindAPI(EGL_OPENGL_API), "metaworld Renderer: eglBindAPI(EGL_OPENGL_API) failed");
    ctx_ = eglCreateContext(dpy_, cfg, EGL_NO_CONTEXT, nullptr);
    FOREDIFF_CHECK(ctx_ != EGL_NO_CONTEXT, "metaworld Renderer: eglCreateContext failed (0x", std::hex,
                   eglGetError(), ")");
    cam_id_ = mj_name2id(m_, mjOBJ_CAMERA, "corner2");
    FOREDIFF_CHECK(cam_id_ >= 0, "metaworld Renderer: the scene has no camera 'corner2'");
    for (int k = 0; k < 3; ++k) m_->cam_pos[3 * cam_id_ + k] = opt_.camera_pos[k];
    m_->vis.map.znear = static_cast<float>(opt_.znear);
    m_->vis.map.zfar = static_cast<float>(opt_.zfar);
    Current cur(*this);
    mjv_defaultOption(&vopt_);
    mjv_defaultScene(&scn_);
    mjv_makeScene(m_, &scn_, 2000);
    scn_.flags[mjRND_SHADOW] = opt_.shadows ? 1 : 0;
    scn_.flags[mjRND_REFLECTION] = opt_.reflections ? 1 : 0;
    mjr_defaultContext(&con_);
    mjr_makeContext(m_, &con_, mjFONTSCALE_50);
    mjr_setBuffer(mjFB_OFFSCREEN, &con_);
    FOREDIFF_CHECK(con_.currentBuffer == mjFB_OFFSCREEN, "metaworld Renderer: no offscreen framebuffer");
    FOREDIFF_CHECK(con_.offWidth >= opt_.image_size && con_.offHeight >= opt_.image_size,
                   "metaworld Renderer: offscreen buffer ", con_.offWidth, "x", con_.offHeight, " smaller than ",
                   opt_.image_size);
    mjv_defaultCamera(&cam_);
    cam_.type = mjCAMERA_FIXED;
    cam_.fixedcamid = cam_id_;
  }
  ~Renderer() {
    {
      Current cur(*this);
      mjr_freeContext(&con_);
      mjv_freeScene(&scn_);
    }
    eglDestroyContext(dpy_, ctx_);
  }
  Renderer(const Renderer&) = delete;
  Renderer& operator=(const Renderer&) = delete;

  const CloudOptions& options() const { return opt_; }
  int camera_id() const { return cam_id_; }

  // Renders corner2 from the current mjData (as it is: site_xpos edits included).
  Frame render(mjData* d) {
    Current cur(*this);
    const int s = opt_.image_size;
    mjv_updateScene(m_, d, &vopt_, nullptr, &cam_, mjCAT_ALL, &scn_);
    const mjrRect vp{0, 0, s, s};
    mjr_render(vp, &scn_, &con_);
    std::vector<uint8_t> rgb(static_cast<size_t>(s) * s * 3);
    std::vector<float> zbuf(static_cast<size_t>(s) * s);
    mjr_readPixels(rgb.data(), zbuf.data(), vp, &con_);
    Frame f;
    f.width = f.height = s;
    f.rgb.resize(rgb.size());
    f.depth.resize(zbuf.size());
    // mujoco-py's decode of the [0, 1] depth buffer: near / (1 - d (1 - near / far)), fractions of extent.
    const double ext = m_->stat.extent, near = m_->vis.map.znear * ext, far = m_->vis.map.zfar * ext;
    for (int i = 0; i < s; ++i) {
      const int src = s - 1 - i;  // vertical flip
      for (int j = 0; j < s; ++j) {
        const size_t a = static_cast<size_t>(i) * s + j, b = static_cast<size_t>(src) * s + j;
        const double z = zbuf[b];
        f.depth[a] = static_cast<float>(near / (1.0 - z * (1.0 - near / far)));
        for (int c = 0; c < 3; ++c) f.rgb[3 * a + c] = rgb[3 * b + c];
      }
    }
    return f;
  }

  // The camera as forediff's cloud pipeline sees it: Open3D's intrinsics for an s x s image with
  // corner2's fovy (f = s / (2 tan(fovy / 2)), centre s / 2, no half-pixel shift), and as its pose
  // camera 0's (topview, identity) as DP3's code uses it: the OpenGL camera frame (x, -y, -z) followed
  // by DP3's fixed rotation T = Rx(61.4 deg) Ry(-7 deg).
  vision::PinholeIntrinsics intrinsics() const {
    return vision::PinholeIntrinsics::from_fovy(opt_.image_size, opt_.image_size, m_->cam_fovy[cam_id_]);
  }
  static vision::RigidTransform camera_pose() {
    const double ax = 61.4 * M_PI / 180.0, ay = -7.0 * M_PI / 180.0;
    const double c = std::cos(ax), sn = std::sin(ax), cyy = std::cos(ay), sy = std::sin(ay);
    const double rx[3][3] = {{1, 0, 0}, {0, c, sn}, {0, -sn, c}};
    const double ry[3][3] = {{cyy, 0, sy}, {0, 1, 0}, {-sy, 0, cyy}};
    vision::RigidTransform gl;
    for (int r = 0; r < 3; ++r)
      for (int k = 0; k < 3; ++k)
        gl.rotation[size_t(3 * r + k)] = rx[r][0] * ry[0][k] + rx[r][1] * ry[1][k] + rx[r][2] * ry[2][k];
    return vision::RigidTransform::from_opengl_camera(gl);
  }
  // A rendered frame as the pipeline's camera frame (views into f's pixels).
  vision::CameraFrame camera_frame(const Frame& f) const {
    vision::CameraFrame c;
    c.depth = vision::DepthImage::from_float(f.depth.data(), f.width, f.height);
    c.color = vision::ColorImage::from_rgb(f.rgb.data(), f.width, f.height);
    c.intrinsics = intrinsics();
    c.camera_to_world = camera_pose();
    return c;
  }
  // DP3's cloud settings for the pipeline: the strict crop box, colour, no voxel grid, FPS from the
  // first point, an empty crop giving zeros as DP3's point_cloud_sampling does.
  vision::CloudPipelineOptions pipeline_options(int64_t num_points) const {
    vision::CloudPipelineOptions o;
    o.num_points = num_points;
    o.color = true;
    o.crop_min = opt_.crop_min, o.crop_max = opt_.crop_max;
    o.crop_bounds = BoxBounds::kStrict;
    o.empty_cloud_is_error = false;
    return o;
  }

  // DP3's cloud before sampling: [M, 6] float (xyz in DP3's frame, rgb 0..255), the strict crop applied.
  Tensor<float> cropped_cloud(const Frame& f) const {
    vision::CloudPipeline all(pipeline_options(int64_t(f.width) * f.height));
    const Tensor<float> padded = all.run({camera_frame(f)});
    return padded.narrow(0, 0, all.stats().sampled_from).contiguous();
  }

  // The full pipeline: render, back-project, crop, FPS to num_points (zero rows pad a short cloud).
  Tensor<float> point_cloud(mjData* d, int64_t num_points, Frame* frame_out = nullptr) {
    Frame f = render(d);
    if (!pipeline_ || pipeline_->options().num_points != num_points)
      pipeline_ = std::make_unique<vision::CloudPipeline>(pipeline_options(num_points));
    Tensor<float> c = pipeline_->run({camera_frame(f)});
    if (frame_out) *frame_out = std::move(f);
    return c;
  }

 private:
  // Makes the context current on this thread for a scope and releases it after, so a renderer can move
  // between worker threads.
  struct Current {
    explicit Current(Renderer& r) : r_(r) {
      FOREDIFF_CHECK(eglMakeCurrent(r_.dpy_, EGL_NO_SURFACE, EGL_NO_SURFACE, r_.ctx_),
                     "metaworld Renderer: eglMakeCurrent failed (0x", std::hex, eglGetError(), ")");
    }
    ~Current() { eglMakeCurrent(r_.dpy_, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT); }
    Renderer& r_;
  };

  mjModel* m_;
  CloudOptions opt_;
  EGLDisplay dpy_ = EGL_NO_DISPLAY;
  EGLContext ctx_ = EGL_NO_CONTEXT;
  int cam_id_ = -1;
  mjvScene scn_;
  mjvOption vopt_;
  mjvCamera cam_;
  mjrContext con_;
  std::unique_ptr<vision::CloudPipeline> pipeline_;
};

}  // namespace metaworld
}  // namespace forediff

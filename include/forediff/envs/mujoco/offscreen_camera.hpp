// Offscreen rendering of one camera of a MuJoCo 2.2.2 scene on EGL (no display; Mesa's llvmpipe on a
// CPU box, the GPU driver where one exists): colour and depth as mujoco-py's sim.render returns them,
// flipped to top-down rows, the depth decoded to metres with the model's clip planes. One camera per
// environment; it may be used from any thread, one at a time.
#pragma once

#include <EGL/egl.h>
#include <EGL/eglext.h>
#include <mujoco/mujoco.h>

#include <cstdint>
#include <mutex>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/vision/camera.hpp"

namespace forediff {
namespace mujoco {

namespace detail {

// One EGL display for the process: the device platform first (picks a GPU where there is one), then
// Mesa's surfaceless platform, then the default display.
inline EGLDisplay egl_display() {
  static std::once_flag once;
  static EGLDisplay dpy = EGL_NO_DISPLAY;
  std::call_once(once, [] {
    auto get_platform =
        reinterpret_cast<PFNEGLGETPLATFORMDISPLAYEXTPROC>(eglGetProcAddress("eglGetPlatformDisplayEXT"));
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
  FOREDIFF_CHECK(dpy != EGL_NO_DISPLAY,
                 "mujoco render: no EGL display (tried the device, Mesa surfaceless "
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

struct OffscreenOptions {
  int image_size = 128;  // square images, as DP3 renders them
  // MuJoCo's shadow and reflection passes: off gives the same depth several times faster.
  bool shadows = false;
  bool reflections = false;
};

class OffscreenCamera {
 public:
  // Renders camera `camera_id` of m (default mjvOption: geom and site groups 0-2, mjCAT_ALL). The model
  // must outlive the camera; its clip planes (vis.map.znear / zfar) are read at every render.
  OffscreenCamera(const mjModel* m, int camera_id, OffscreenOptions opt = {})
      : m_(m), opt_(opt), cam_id_(camera_id) {
    FOREDIFF_CHECK(opt_.image_size >= 8 && opt_.image_size <= 1024, "mujoco render: image_size ",
                   opt_.image_size, " must be in [8, 1024]");
    FOREDIFF_CHECK(camera_id >= 0 && camera_id < m->ncam, "mujoco render: camera id ", camera_id,
                   " is not one of the model's ", m->ncam, " cameras");
    FOREDIFF_CHECK(m->vis.map.znear > 0 && m->vis.map.zfar > m->vis.map.znear,
                   "mujoco render: clip planes znear ", m->vis.map.znear, " and zfar ", m->vis.map.zfar,
                   " must satisfy 0 < znear < zfar");
    dpy_ = detail::egl_display();
    const EGLint cfg_attr[] = {EGL_RED_SIZE,
                               8,
                               EGL_GREEN_SIZE,
                               8,
                               EGL_BLUE_SIZE,
                               8,
                               EGL_ALPHA_SIZE,
                               8,
                               EGL_DEPTH_SIZE,
                               24,
                               EGL_STENCIL_SIZE,
                               8,
                               EGL_COLOR_BUFFER_TYPE,
                               EGL_RGB_BUFFER,
                               EGL_SURFACE_TYPE,
                               EGL_PBUFFER_BIT,
                               EGL_RENDERABLE_TYPE,
                               EGL_OPENGL_BIT,
                               EGL_NONE};
    EGLConfig cfg;
    EGLint n = 0;
    FOREDIFF_CHECK(eglChooseConfig(dpy_, cfg_attr, &cfg, 1, &n) && n > 0,
                   "mujoco render: no EGL config with OpenGL and pbuffer support");
    FOREDIFF_CHECK(eglBindAPI(EGL_OPENGL_API), "mujoco render: eglBindAPI(EGL_OPENGL_API) failed");
    ctx_ = eglCreateContext(dpy_, cfg, EGL_NO_CONTEXT, nullptr);
    FOREDIFF_CHECK(ctx_ != EGL_NO_CONTEXT, "mujoco render: eglCreateContext failed (0x", std::hex,
                   eglGetError(), ")");
    Current cur(*this);
    mjv_defaultOption(&vopt_);
    mjv_defaultScene(&scn_);
    mjv_makeScene(m_, &scn_, 2000);
    scn_.flags[mjRND_SHADOW] = opt_.shadows ? 1 : 0;
    scn_.flags[mjRND_REFLECTION] = opt_.reflections ? 1 : 0;
    mjr_defaultContext(&con_);
    mjr_makeContext(m_, &con_, mjFONTSCALE_50);
    mjr_setBuffer(mjFB_OFFSCREEN, &con_);
    FOREDIFF_CHECK(con_.currentBuffer == mjFB_OFFSCREEN, "mujoco render: no offscreen framebuffer");
    FOREDIFF_CHECK(con_.offWidth >= opt_.image_size && con_.offHeight >= opt_.image_size,
                   "mujoco render: offscreen buffer ", con_.offWidth, "x", con_.offHeight, " smaller than ",
                   opt_.image_size);
    mjv_defaultCamera(&cam_);
    cam_.type = mjCAMERA_FIXED;
    cam_.fixedcamid = cam_id_;
  }
  ~OffscreenCamera() {
    {
      Current cur(*this);
      mjr_freeContext(&con_);
      mjv_freeScene(&scn_);
    }
    eglDestroyContext(dpy_, ctx_);
  }
  OffscreenCamera(const OffscreenCamera&) = delete;
  OffscreenCamera& operator=(const OffscreenCamera&) = delete;

  const OffscreenOptions& options() const { return opt_; }
  int camera_id() const { return cam_id_; }

  // Renders the camera from the current mjData (as it is: site_xpos edits included).
  Frame render(mjData* d) {
    Current cur(*this);
    const int s = opt_.image_size;
    mjv_updateScene(m_, d, &vopt_, nullptr, &cam_, mjCAT_ALL, &scn_);
    const mjrRect vp{0, 0, s, s};
    mjr_render(vp, &scn_, &con_);
    rgb_.resize(static_cast<size_t>(s) * s * 3);
    zbuf_.resize(static_cast<size_t>(s) * s);
    mjr_readPixels(rgb_.data(), zbuf_.data(), vp, &con_);
    Frame f;
    f.width = f.height = s;
    f.rgb.resize(rgb_.size());
    f.depth.resize(zbuf_.size());
    // mujoco-py's decode of the [0, 1] depth buffer: near / (1 - d (1 - near / far)), fractions of extent.
    const double ext = m_->stat.extent, near = m_->vis.map.znear * ext, far = m_->vis.map.zfar * ext;
    for (int i = 0; i < s; ++i) {
      const int src = s - 1 - i;  // vertical flip
      for (int j = 0; j < s; ++j) {
        const size_t a = static_cast<size_t>(i) * s + j, b = static_cast<size_t>(src) * s + j;
        const double z = zbuf_[b];
        f.depth[a] = static_cast<float>(near / (1.0 - z * (1.0 - near / far)));
        for (int c = 0; c < 3; ++c) f.rgb[3 * a + c] = rgb_[3 * b + c];
      }
    }
    return f;
  }

  // Open3D's intrinsics for the s x s image with the camera's fovy (f = s / (2 tan(fovy / 2)), centre
  // s / 2, no half-pixel shift), as DP3's point-cloud generators use them.
  vision::PinholeIntrinsics intrinsics() const {
    return vision::PinholeIntrinsics::from_fovy(opt_.image_size, opt_.image_size, m_->cam_fovy[cam_id_]);
  }

 private:
  // Makes the context current on this thread for a scope and releases it after, so a camera can move
  // between worker threads.
  struct Current {
    explicit Current(OffscreenCamera& r) : r_(r) {
      FOREDIFF_CHECK(eglMakeCurrent(r_.dpy_, EGL_NO_SURFACE, EGL_NO_SURFACE, r_.ctx_),
                     "mujoco render: eglMakeCurrent failed (0x", std::hex, eglGetError(), ")");
    }
    ~Current() { eglMakeCurrent(r_.dpy_, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT); }
    OffscreenCamera& r_;
  };

  const mjModel* m_;
  OffscreenOptions opt_;
  int cam_id_ = -1;
  EGLDisplay dpy_ = EGL_NO_DISPLAY;
  EGLContext ctx_ = EGL_NO_CONTEXT;
  mjvScene scn_;
  mjvOption vopt_;
  mjvCamera cam_;
  mjrContext con_;
  std::vector<uint8_t> rgb_;
  std::vector<float> zbuf_;
};

}  // namespace mujoco
}  // namespace forediff

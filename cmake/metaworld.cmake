# Optional MetaWorld component: forediff::metaworld, the MetaWorld tasks on MuJoCo 2.2.2 with offscreen
# EGL rendering (envs/metaworld/). include() it from the top-level CMakeLists.txt after the forediff
# target exists; it defines the target only when Debian's MuJoCo and EGL are found, and then links it
# into the programs that use it (test_metaworld, bench_metaworld, forediff-demos, forediff-eval) once
# every directory is configured, with FOREDIFF_HAVE_METAWORLD=1.
#
# Debian's libmujoco-dev ships a mujoco CMake package whose imported target lists a missing
# /usr/include/libqhull_r include folder, so the header and library are found directly instead.
option(FOREDIFF_WITH_METAWORLD "Build the MetaWorld tasks when MuJoCo and EGL are found" ON)
# MetaWorld's scene files (its metaworld/envs/assets_v2 folder) are not part of forediff. The tests and
# benchmarks that need them take $FOREDIFF_METAWORLD_ASSETS when they run, else this folder, which
# defaults to that variable's value at configure time; without either they skip, naming the reason.
set(FOREDIFF_METAWORLD_ASSETS "$ENV{FOREDIFF_METAWORLD_ASSETS}" CACHE PATH
    "MetaWorld's metaworld/envs/assets_v2 folder, for the tests and benchmarks that need its scenes")
set(FOREDIFF_HAVE_METAWORLD OFF)
if(FOREDIFF_WITH_METAWORLD)
  find_path(FOREDIFF_MUJOCO_INCLUDE_DIR mujoco/mujoco.h)
  find_library(FOREDIFF_MUJOCO_LIBRARY NAMES mujoco)
  find_path(FOREDIFF_EGL_INCLUDE_DIR EGL/egl.h)
  find_library(FOREDIFF_EGL_LIBRARY NAMES EGL)
  if(FOREDIFF_MUJOCO_INCLUDE_DIR AND FOREDIFF_MUJOCO_LIBRARY AND FOREDIFF_EGL_INCLUDE_DIR AND FOREDIFF_EGL_LIBRARY)
    add_library(forediff_metaworld INTERFACE)
    add_library(forediff::metaworld ALIAS forediff_metaworld)
    target_include_directories(forediff_metaworld SYSTEM INTERFACE ${FOREDIFF_MUJOCO_INCLUDE_DIR}
                               ${FOREDIFF_EGL_INCLUDE_DIR})
    target_link_libraries(forediff_metaworld INTERFACE forediff::forediff ${FOREDIFF_MUJOCO_LIBRARY}
                          ${FOREDIFF_EGL_LIBRARY})
    target_compile_definitions(forediff_metaworld INTERFACE FOREDIFF_HAVE_METAWORLD=1)
    set(FOREDIFF_HAVE_METAWORLD ON)
    message(STATUS "forediff: MetaWorld tasks enabled (MuJoCo ${FOREDIFF_MUJOCO_LIBRARY}, EGL ${FOREDIFF_EGL_LIBRARY})")

    # The consumers are created in subdirectories configured after this file is included.
    function(_forediff_metaworld_link_consumers)
      foreach(t test_metaworld bench_metaworld forediff-demos forediff-eval)
        if(TARGET ${t})
          target_link_libraries(${t} PRIVATE forediff::metaworld)
        endif()
      endforeach()
      if(TARGET bench_metaworld)
        target_compile_definitions(bench_metaworld PRIVATE
                                   FOREDIFF_CONFIGURED_METAWORLD_ASSETS="${FOREDIFF_METAWORLD_ASSETS}")
      endif()
    endfunction()
    cmake_language(DEFER DIRECTORY ${CMAKE_SOURCE_DIR} CALL _forediff_metaworld_link_consumers)
  else()
    message(STATUS "forediff: MetaWorld tasks disabled (needs libmujoco-dev and libegl-dev; "
                   "see scripts/install_deps.sh)")
  endif()
endif()

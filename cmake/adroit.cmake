# Optional Adroit component: forediff::adroit, DP3's Adroit hand tasks (door, hammer, pen) on MuJoCo
# 2.2.2 with offscreen EGL rendering (envs/adroit/). include() it after cmake/metaworld.cmake, which
# finds MuJoCo and EGL; it defines the target only when both are found, and then links it into the
# programs that use it (test_adroit, forediff-demos, forediff-eval) with FOREDIFF_HAVE_ADROIT=1.
option(FOREDIFF_WITH_ADROIT "Build the Adroit tasks when MuJoCo and EGL are found" ON)
# The scene files (DP3's mj_envs tree) and the DAPG experts are not part of forediff. The tests that
# need them take $FOREDIFF_ADROIT_ASSETS (and $FOREDIFF_ADROIT_EXPERTS, else the folder "experts"
# beside the assets) when they run, else this folder; without either they skip, naming the reason.
set(FOREDIFF_ADROIT_ASSETS "$ENV{FOREDIFF_ADROIT_ASSETS}" CACHE PATH
    "Adroit scene folder (mj_envs/hand_manipulation_suite/assets and dependencies/Adroit), for the tests")
set(FOREDIFF_HAVE_ADROIT OFF)
if(FOREDIFF_WITH_ADROIT)
  find_path(FOREDIFF_MUJOCO_INCLUDE_DIR mujoco/mujoco.h)
  find_library(FOREDIFF_MUJOCO_LIBRARY NAMES mujoco)
  find_path(FOREDIFF_EGL_INCLUDE_DIR EGL/egl.h)
  find_library(FOREDIFF_EGL_LIBRARY NAMES EGL)
  if(FOREDIFF_MUJOCO_INCLUDE_DIR AND FOREDIFF_MUJOCO_LIBRARY AND FOREDIFF_EGL_INCLUDE_DIR AND FOREDIFF_EGL_LIBRARY)
    add_library(forediff_adroit INTERFACE)
    add_library(forediff::adroit ALIAS forediff_adroit)
    target_include_directories(forediff_adroit SYSTEM INTERFACE ${FOREDIFF_MUJOCO_INCLUDE_DIR}
                               ${FOREDIFF_EGL_INCLUDE_DIR})
    target_link_libraries(forediff_adroit INTERFACE forediff::forediff ${FOREDIFF_MUJOCO_LIBRARY}
                          ${FOREDIFF_EGL_LIBRARY})
    target_compile_definitions(forediff_adroit INTERFACE FOREDIFF_HAVE_ADROIT=1)
    set(FOREDIFF_HAVE_ADROIT ON)
    message(STATUS "forediff: Adroit tasks enabled")

    function(_forediff_adroit_link_consumers)
      foreach(t test_adroit forediff-demos forediff-eval)
        if(TARGET ${t})
          target_link_libraries(${t} PRIVATE forediff::adroit)
        endif()
      endforeach()
    endfunction()
    cmake_language(DEFER DIRECTORY ${CMAKE_SOURCE_DIR} CALL _forediff_adroit_link_consumers)
  else()
    message(STATUS "forediff: Adroit tasks disabled (needs libmujoco-dev and libegl-dev; "
                   "see scripts/install_deps.sh)")
  endif()
endif()

# Optional components on MuJoCo 2.2.2 with offscreen EGL rendering: forediff::metaworld, the MetaWorld
# tasks (envs/metaworld/), and forediff::adroit, DP3's Adroit hand tasks door, hammer and pen
# (envs/adroit/); both share envs/mujoco/. include() this file from the top-level CMakeLists.txt after
# the forediff target exists. Each component has its own switch (FOREDIFF_WITH_METAWORLD,
# FOREDIFF_WITH_ADROIT); MuJoCo and EGL are looked up once, when either is on, and a component is
# defined only when both are found. It is then linked into the programs that use it once every
# directory is configured, with FOREDIFF_HAVE_METAWORLD=1 / FOREDIFF_HAVE_ADROIT=1.
#
# Debian's libmujoco-dev ships a mujoco CMake package whose imported target lists a missing
# /usr/include/libqhull_r include folder, so the header and library are found directly instead.
option(FOREDIFF_WITH_METAWORLD "Build the MetaWorld tasks when MuJoCo and EGL are found" ON)
option(FOREDIFF_WITH_ADROIT "Build the Adroit tasks when MuJoCo and EGL are found" ON)

# The scene files are not part of forediff. The tests and benchmarks that need them take
# $FOREDIFF_METAWORLD_ASSETS (MetaWorld's metaworld/envs/assets_v2 folder) and $FOREDIFF_ADROIT_ASSETS
# (DP3's mj_envs tree; the DAPG experts from $FOREDIFF_ADROIT_EXPERTS, else the folder "experts" beside
# the assets) when they run, else these folders, which default to those variables' values at configure
# time; without either they skip, naming the reason.
set(FOREDIFF_METAWORLD_ASSETS "$ENV{FOREDIFF_METAWORLD_ASSETS}" CACHE PATH
    "MetaWorld's metaworld/envs/assets_v2 folder, for the tests and benchmarks that need its scenes")
set(FOREDIFF_ADROIT_ASSETS "$ENV{FOREDIFF_ADROIT_ASSETS}" CACHE PATH
    "Adroit scene folder (mj_envs/hand_manipulation_suite/assets and dependencies/Adroit), for the tests")

set(FOREDIFF_HAVE_METAWORLD OFF)
set(FOREDIFF_HAVE_ADROIT OFF)
if(FOREDIFF_WITH_METAWORLD OR FOREDIFF_WITH_ADROIT)
  find_path(FOREDIFF_MUJOCO_INCLUDE_DIR mujoco/mujoco.h)
  find_library(FOREDIFF_MUJOCO_LIBRARY NAMES mujoco)
  find_path(FOREDIFF_EGL_INCLUDE_DIR EGL/egl.h)
  find_library(FOREDIFF_EGL_LIBRARY NAMES EGL)
  set(_forediff_mujoco_missing "")
  foreach(v FOREDIFF_MUJOCO_INCLUDE_DIR FOREDIFF_MUJOCO_LIBRARY FOREDIFF_EGL_INCLUDE_DIR
            FOREDIFF_EGL_LIBRARY)
    if(NOT ${v})
      list(APPEND _forediff_mujoco_missing ${v})
    endif()
  endforeach()
  if(_forediff_mujoco_missing)
    set(_forediff_mujoco_found OFF)
    string(REPLACE ";" ", " _forediff_mujoco_missing "${_forediff_mujoco_missing}")
  else()
    set(_forediff_mujoco_found ON)
    message(STATUS "forediff: MuJoCo ${FOREDIFF_MUJOCO_LIBRARY}, EGL ${FOREDIFF_EGL_LIBRARY}")
  endif()
endif()

# forediff_mujoco_component(<Name> <target> <SWITCH> <HAVE variable> <consumer>...): defines
# forediff::<target> when <SWITCH> is on and MuJoCo and EGL were found, sets <HAVE variable> ON, and
# records the programs that use it, linked below once every directory is configured.
function(forediff_mujoco_component name target switch have)
  if(NOT ${switch})
    message(STATUS "forediff: ${name} tasks disabled (${switch}=OFF)")
    return()
  endif()
  if(NOT _forediff_mujoco_found)
    message(STATUS "forediff: ${name} tasks disabled: not found: ${_forediff_mujoco_missing} (needs "
                   "libmujoco-dev and libegl-dev; see scripts/install_deps.sh)")
    return()
  endif()
  add_library(forediff_${target} INTERFACE)
  add_library(forediff::${target} ALIAS forediff_${target})
  target_include_directories(forediff_${target} SYSTEM INTERFACE ${FOREDIFF_MUJOCO_INCLUDE_DIR}
                             ${FOREDIFF_EGL_INCLUDE_DIR})
  target_link_libraries(forediff_${target} INTERFACE forediff::forediff ${FOREDIFF_MUJOCO_LIBRARY}
                        ${FOREDIFF_EGL_LIBRARY})
  target_compile_definitions(forediff_${target} INTERFACE ${have}=1)
  set_property(TARGET forediff_${target} PROPERTY FOREDIFF_CONSUMERS ${ARGN})
  set(${have} ON PARENT_SCOPE)
  message(STATUS "forediff: ${name} tasks enabled")
endfunction()

forediff_mujoco_component(MetaWorld metaworld FOREDIFF_WITH_METAWORLD FOREDIFF_HAVE_METAWORLD
                          test_metaworld bench_metaworld forediff-demos forediff-eval)
forediff_mujoco_component(Adroit adroit FOREDIFF_WITH_ADROIT FOREDIFF_HAVE_ADROIT
                          test_adroit forediff-demos forediff-eval)

# The consumers are created in subdirectories configured after this file is included.
function(_forediff_mujoco_link_consumers)
  foreach(component metaworld adroit)
    if(TARGET forediff_${component})
      get_target_property(consumers forediff_${component} FOREDIFF_CONSUMERS)
      foreach(t ${consumers})
        if(TARGET ${t})
          target_link_libraries(${t} PRIVATE forediff::${component})
        endif()
      endforeach()
    endif()
  endforeach()
  # bench_metaworld finds the scenes configured here when $FOREDIFF_METAWORLD_ASSETS is unset.
  if(TARGET bench_metaworld AND TARGET forediff_metaworld)
    target_compile_definitions(bench_metaworld PRIVATE
                               FOREDIFF_CONFIGURED_METAWORLD_ASSETS="${FOREDIFF_METAWORLD_ASSETS}")
  endif()
endfunction()
cmake_language(DEFER DIRECTORY ${CMAKE_SOURCE_DIR} CALL _forediff_mujoco_link_consumers)

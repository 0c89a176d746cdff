# The forediff Python package (docs/python.md): the _forediff extension module (pybind11) and the
# package's .py files, assembled into ${CMAKE_CURRENT_BINARY_DIR}/forediff, so that
# PYTHONPATH=<build>/python python3 -c "import forediff" works from the build tree.
# Skipped, with a message, where Python's development files or pybind11 are missing.

# The interpreter the module is built for: FOREDIFF_PYTHON (the one with numpy) unless one is named.
if(NOT DEFINED Python3_EXECUTABLE)
  set(Python3_EXECUTABLE ${FOREDIFF_PYTHON})
endif()
find_package(Python3 COMPONENTS Interpreter Development.Module QUIET)
if(NOT Python3_FOUND)
  message(STATUS "forediff: Python bindings skipped (no Python 3 development files for ${Python3_EXECUTABLE})")
  return()
endif()
# pybind11 is looked for only now: with Python3 found it takes that interpreter (its FindPython mode).
find_package(pybind11 CONFIG QUIET)
if(NOT pybind11_FOUND)
  message(STATUS "forediff: Python bindings skipped (pybind11 not found; Debian: pybind11-dev)")
  return()
endif()
message(STATUS "forediff: Python bindings for ${Python3_EXECUTABLE} (pybind11 ${pybind11_VERSION})")

set(package_dir ${CMAKE_CURRENT_BINARY_DIR}/forediff)
# One source per part of the API (bindings.hpp); NO_EXTRAS: no link-time optimisation or stripping.
pybind11_add_module(_forediff MODULE NO_EXTRAS
                    module.cpp policy_binding.cpp vision_binding.cpp runner_binding.cpp)
target_link_libraries(_forediff PRIVATE forediff::forediff forediff_build_flags)
target_compile_definitions(_forediff PRIVATE FOREDIFF_VERSION="${PROJECT_VERSION}")
set_target_properties(_forediff PROPERTIES LIBRARY_OUTPUT_DIRECTORY ${package_dir})
foreach(py __init__.py dp3.py)
  configure_file(forediff/${py} ${package_dir}/${py} COPYONLY)
endforeach()

# The bindings against forediff-infer on one checkpoint (trained by forediff-demos + forediff-train),
# the DP3 adapter and the error cases; each class of python/tests/check_bindings.py is one test.
if(FOREDIFF_BUILD_TESTS AND FOREDIFF_BUILD_TOOLS)
  execute_process(COMMAND ${Python3_EXECUTABLE} -c "import numpy" RESULT_VARIABLE numpy_missing
                  OUTPUT_QUIET ERROR_QUIET)
  if(numpy_missing)
    message(STATUS "forediff: Python binding tests skipped (${Python3_EXECUTABLE} has no numpy)")
    return()
  endif()
  foreach(case ParityWithForediffInfer DP3Adapter Errors)
    add_test(NAME python.${case}
      COMMAND ${Python3_EXECUTABLE} ${CMAKE_CURRENT_SOURCE_DIR}/tests/check_bindings.py
              --source ${PROJECT_SOURCE_DIR} --scratch ${CMAKE_CURRENT_BINARY_DIR}/test_scratch/${case}
              --infer $<TARGET_FILE:forediff-infer> --demos $<TARGET_FILE:forediff-demos>
              --train $<TARGET_FILE:forediff-train> ${case})
    set_tests_properties(python.${case} PROPERTIES ENVIRONMENT "PYTHONPATH=${CMAKE_CURRENT_BINARY_DIR}"
                         LABELS python)
  endforeach()
  # The deployment path (python/tests/check_deploy.py): Camera and CloudPipeline against a NumPy twin,
  # PolicyRunner against Policy.predict, the error cases, and (MetaWorldClouds) every frame of a MetaWorld
  # demonstration rebuilt into the environment's cloud. That one needs forediff-demos built with MetaWorld
  # and the scenes ($FOREDIFF_METAWORLD_ASSETS when it runs, else as configured); without them it prints
  # why and CTest reports it skipped.
  foreach(case CameraClouds MetaWorldClouds Runner DeployErrors)
    add_test(NAME python.${case}
      COMMAND ${Python3_EXECUTABLE} ${CMAKE_CURRENT_SOURCE_DIR}/tests/check_deploy.py
              --source ${PROJECT_SOURCE_DIR} --scratch ${CMAKE_CURRENT_BINARY_DIR}/test_scratch/${case}
              --infer $<TARGET_FILE:forediff-infer> --demos $<TARGET_FILE:forediff-demos>
              --train $<TARGET_FILE:forediff-train> --metaworld=${FOREDIFF_HAVE_METAWORLD}
              --metaworld-assets=${FOREDIFF_METAWORLD_ASSETS} ${case})
    set_tests_properties(python.${case} PROPERTIES ENVIRONMENT "PYTHONPATH=${CMAKE_CURRENT_BINARY_DIR}"
                         LABELS python)
  endforeach()
  set_tests_properties(python.MetaWorldClouds PROPERTIES SKIP_REGULAR_EXPRESSION "MetaWorldClouds skipped: ")
endif()

# The MPI tests (cmake/mpi.cmake): MpiCommunicator under mpirun with 2 and 4 ranks, and forediff-train as
# an MPI job against one plain process. Where MPI is not found one test stands for them and skips,
# saying why.
if(NOT FOREDIFF_HAVE_MPI)
  if(FOREDIFF_WITH_MPI)
    set(reason "MPI for C++ not found (install libopenmpi-dev and openmpi-bin: scripts/install_deps.sh --tests)")
  else()
    set(reason "FOREDIFF_WITH_MPI is OFF")
  endif()
  add_test(NAME mpi_tests_skipped COMMAND sh -c "echo 'skipped: ${reason}'; exit 77")
  set_tests_properties(mpi_tests_skipped PROPERTIES SKIP_RETURN_CODE 77 LABELS mpi)
  return()
endif()

# Open MPI refuses to run as root (CI's user) without these, and more ranks than cores without
# --oversubscribe.
set(FOREDIFF_MPI_TEST_ENV OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1)
execute_process(COMMAND ${MPIEXEC_EXECUTABLE} --version OUTPUT_VARIABLE mpiexec_version ERROR_QUIET)
set(FOREDIFF_MPIEXEC_OVERSUBSCRIBE "")
if(mpiexec_version MATCHES "Open MPI|OpenRTE")
  set(FOREDIFF_MPIEXEC_OVERSUBSCRIBE --oversubscribe)
endif()

add_executable(test_mpi_communicator test_mpi_communicator.cpp)
target_link_libraries(test_mpi_communicator PRIVATE forediff::mpi forediff_build_flags GTest::gtest)
foreach(ranks 2 4)
  add_test(NAME mpi_communicator_${ranks}_ranks
           COMMAND ${MPIEXEC_EXECUTABLE} ${FOREDIFF_MPIEXEC_OVERSUBSCRIBE} ${MPIEXEC_NUMPROC_FLAG} ${ranks}
                   ${MPIEXEC_PREFLAGS} $<TARGET_FILE:test_mpi_communicator> ${MPIEXEC_POSTFLAGS})
  set_tests_properties(mpi_communicator_${ranks}_ranks PROPERTIES ENVIRONMENT "${FOREDIFF_MPI_TEST_ENV}"
                       LABELS mpi)
endforeach()

if(FOREDIFF_BUILD_TOOLS)
  forediff_add_test(test_mpi_train test_mpi_train.cpp)
  target_compile_definitions(test_mpi_train PRIVATE FOREDIFF_MPIEXEC="${MPIEXEC_EXECUTABLE}")
  target_include_directories(test_mpi_train PRIVATE ${PROJECT_SOURCE_DIR}/tests)
  add_dependencies(test_mpi_train forediff-train)
endif()

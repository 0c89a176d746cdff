# Optional MPI component: forediff::mpi, the communicator on MPI (train/mpi_communicator.hpp) for
# data-parallel training. include() it from the top-level CMakeLists.txt after the forediff target
# exists; it defines the target only when CMake's FindMPI finds MPI for C++, and forediff-train then
# links it (FOREDIFF_HAVE_MPI=1) and runs as one rank of an mpirun / srun job. The core library never
# links MPI.
option(FOREDIFF_WITH_MPI "Build forediff::mpi and an MPI-capable forediff-train when MPI is found" ON)
set(FOREDIFF_HAVE_MPI OFF)
if(FOREDIFF_WITH_MPI)
  find_package(MPI COMPONENTS CXX QUIET)
  if(MPI_CXX_FOUND)
    add_library(forediff_mpi INTERFACE)
    add_library(forediff::mpi ALIAS forediff_mpi)
    set_target_properties(forediff_mpi PROPERTIES EXPORT_NAME mpi)
    target_link_libraries(forediff_mpi INTERFACE forediff::forediff MPI::MPI_CXX)
    target_compile_definitions(forediff_mpi INTERFACE FOREDIFF_HAVE_MPI=1)
    set(FOREDIFF_HAVE_MPI ON)
    message(STATUS "forediff: MPI enabled (${MPI_CXX_LIBRARIES}; mpiexec ${MPIEXEC_EXECUTABLE})")
  else()
    message(STATUS "forediff: MPI disabled (needs libopenmpi-dev and openmpi-bin; see scripts/install_deps.sh)")
  endif()
endif()

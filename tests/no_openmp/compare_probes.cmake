# Runs both probes and fails unless their outputs are byte-identical.
foreach(kind OPENMP SERIAL)
  execute_process(COMMAND ${${kind}_PROBE} ${OUT}/probe_${kind}.bin RESULT_VARIABLE rc)
  if(NOT rc EQUAL 0)
    message(FATAL_ERROR "${${kind}_PROBE} failed (${rc})")
  endif()
endforeach()
execute_process(COMMAND ${CMAKE_COMMAND} -E compare_files ${OUT}/probe_OPENMP.bin ${OUT}/probe_SERIAL.bin
                RESULT_VARIABLE same)
if(NOT same EQUAL 0)
  message(FATAL_ERROR "results differ between the OpenMP and the serial build")
endif()
file(SIZE ${OUT}/probe_OPENMP.bin bytes)
message(STATUS "OpenMP and serial builds wrote identical results (${bytes} bytes)")

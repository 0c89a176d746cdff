# Script mode: configure, build and run a consumer that pulls forediff in with add_subdirectory().
function(run)
  execute_process(COMMAND ${ARGN} RESULT_VARIABLE rc OUTPUT_VARIABLE out ERROR_VARIABLE err)
  if(NOT rc EQUAL 0)
    message(FATAL_ERROR "command failed (${rc}): ${ARGN}\n${out}\n${err}")
  endif()
endfunction()
file(REMOVE_RECURSE ${CONSUMER_BINARY})
run(${CMAKE_COMMAND} -S ${CONSUMER_SOURCE} -B ${CONSUMER_BINARY} -DFOREDIFF_SOURCE_DIR=${FOREDIFF_SOURCE_DIR}
    -DCMAKE_BUILD_TYPE=Release)
run(${CMAKE_COMMAND} --build ${CONSUMER_BINARY} --target consumer)
run(${CONSUMER_BINARY}/consumer)
message(STATUS "add_subdirectory consumer built and ran")

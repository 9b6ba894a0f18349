# SPDX-License-Identifier: Apache-2.0
# One helper per kind of program, in the manner of OpenEXR's add_openexr_bin_program.

# tsvdb_add_program(NAME SOURCES...): a command-line tool linked against tsvdb and CLI11.
function(tsvdb_add_program name)
  add_executable(${name} ${ARGN})
  target_link_libraries(${name} PRIVATE tsvdb::tsvdb CLI11::CLI11)
  target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR}/cli/common)
  install(TARGETS ${name} RUNTIME DESTINATION bin)
endfunction()

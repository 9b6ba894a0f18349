# SPDX-License-Identifier: Apache-2.0
# A downstream VDB tool that uses an installed tsvdb through find_package (built by a test).
cmake_minimum_required(VERSION 3.20)
project(tsvdb_consumer LANGUAGES CXX)
find_package(tsvdb 0.1 REQUIRED)
add_executable(consumer consumer.cc)
target_link_libraries(consumer PRIVATE tsvdb::tsvdb)
# Every installed header, each in a translation unit of its own.
include(${CMAKE_CURRENT_SOURCE_DIR}/headers.cmake)
add_library(headers OBJECT ${TSVDB_HEADER_SOURCES})
target_link_libraries(headers PRIVATE tsvdb::tsvdb)
if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/example.cc)
  add_executable(example example.cc)
  target_link_libraries(example PRIVATE tsvdb::tsvdb)
endif()

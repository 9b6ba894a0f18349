# SPDX-License-Identifier: Apache-2.0
# A downstream VDB tool that uses an installed tsvdb through find_package (built by a test).
cmake_minimum_required(VERSION 3.20)
project(tsvdb_consumer LANGUAGES CXX)
find_package(tsvdb 0.1 REQUIRED)
add_executable(consumer consumer.cc)
target_link_libraries(consumer PRIVATE tsvdb::tsvdb)

# SPDX-License-Identifier: Apache-2.0
cmake_minimum_required(VERSION 3.20)
project(tsvdb VERSION 0.1.0 LANGUAGES CXX
        DESCRIPTION "Trivariate T-spline models of OpenVDB volumes")

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(TSVDB_BUILD_TESTS "Build the unit and tool tests" ON)
option(TSVDB_BUILD_TOOLS "Build the command-line tools" ON)
option(TSVDB_BUILD_BENCH "Build the benchmark programs (scripts/bench)" ON)
option(TSVDB_SANITIZE "Build with AddressSanitizer + UndefinedBehaviorSanitizer" OFF)

if(TSVDB_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer)
  add_link_options(-fsanitize=address,undefined)
endif()

# Debian ships only a FindOpenVDB.cmake, no config package.
list(APPEND CMAKE_MODULE_PATH "${CMAKE_CURRENT_SOURCE_DIR}/cmake")
foreach(dir /usr/lib/x86_64-linux-gnu/cmake/OpenVDB /usr/lib/cmake/OpenVDB /usr/local/lib/cmake/OpenVDB)
  if(EXISTS "${dir}/FindOpenVDB.cmake")
    list(APPEND CMAKE_MODULE_PATH "${dir}")
  endif()
endforeach()

find_package(OpenVDB REQUIRED)
find_package(TBB REQUIRED)
find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(ZLIB REQUIRED)
find_package(Threads REQUIRED)

include(TsvdbHelpers)

add_subdirectory(lib)
if(TSVDB_BUILD_TOOLS)
  find_package(CLI11 REQUIRED)
  add_subdirectory(cli)
  add_subdirectory(converters)
endif()
if(TSVDB_BUILD_BENCH)
  add_subdirectory(scripts/bench)
endif()
if(TSVDB_BUILD_TESTS)
  enable_testing()
  find_package(GTest REQUIRED)
  add_subdirectory(tests)
endif()

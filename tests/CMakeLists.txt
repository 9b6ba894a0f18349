# SPDX-License-Identifier: Apache-2.0
include(GoogleTest)

add_executable(tsvdb_unit
  unit/TestBSpline.cc
  unit/TestTLattice.cc
  unit/TestTSplineVolume.cc
  unit/TestBrickField.cc
  unit/TestTsFile.cc
  unit/TestControlCoding.cc
  unit/TestFitter.cc
  unit/TestSeparableTerms.cc
  unit/TestFitDetail.cc
  unit/TestIncompleteCholesky.cc
  unit/TestKernels.cc
  unit/TestRender.cc
  unit/TestVdbBake.cc
  unit/TestVdbIo.cc
  unit/TestRegionGrowing.cc
  unit/TestParse.cc
  unit/TestApi.cc
  unit/TestMaterials.cc
)
target_link_libraries(tsvdb_unit PRIVATE tsvdb::tsvdb GTest::gtest GTest::gtest_main ZLIB::ZLIB zstd::libzstd_shared)
gtest_discover_tests(tsvdb_unit DISCOVERY_TIMEOUT 60)

if(TSVDB_BUILD_TOOLS)
  add_test(NAME cli.tsinfo
           COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/cli/test_tsinfo.sh $<TARGET_FILE:tsinfo> $<TARGET_FILE:vdb2ts>)
  add_test(NAME cli.vdb2ts
           COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/cli/test_vdb2ts.sh $<TARGET_FILE:vdb2ts> $<TARGET_FILE:tsinfo>
                   $<TARGET_FILE:tssample>)
  if(NOT TARGET exrdiff)
    add_executable(exrdiff ${PROJECT_SOURCE_DIR}/scripts/bench/exrdiff.cc)
    target_link_libraries(exrdiff PRIVATE tsvdb::tsvdb)
  endif()
  add_test(NAME cli.ts2vdb
           COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/cli/test_ts2vdb.sh $<TARGET_FILE:ts2vdb> $<TARGET_FILE:vdb2ts>
                   $<TARGET_FILE:tssample>)
  add_test(NAME cli.vol2vdb COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/cli/test_vol2vdb.sh $<TARGET_FILE:vol2vdb>)
  add_test(NAME cli.tsclassify
           COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/cli/test_tsclassify.sh $<TARGET_FILE:tsclassify> $<TARGET_FILE:vdb2ts>
                   $<TARGET_FILE:tsrender>)
  add_test(NAME cli.tsrender
           COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/cli/test_tsrender.sh $<TARGET_FILE:tsrender> $<TARGET_FILE:vdb2ts>
                   $<TARGET_FILE:tssample> $<TARGET_FILE:exrdiff>)
  add_test(NAME cli.same_file
           COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/cli/test_same_file.sh $<TARGET_FILE:vdb2ts> $<TARGET_FILE:ts2vdb>
                   $<TARGET_FILE:vol2vdb> $<TARGET_FILE:tsclassify> $<TARGET_FILE:tsrender> $<TARGET_FILE:tssample>)
  add_test(NAME cli.interrupted_write
           COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/cli/test_interrupted_write.sh $<TARGET_FILE:vdb2ts>
                   $<TARGET_FILE:ts2vdb> $<TARGET_FILE:tsrender> $<TARGET_FILE:tssample> $<TARGET_FILE:vol2vdb>
                   $<TARGET_FILE:tsinfo> $<TARGET_FILE:tsclassify>)
  add_test(NAME cli.error_exits
           COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/cli/test_error_exits.sh $<TARGET_FILE:vdb2ts> $<TARGET_FILE:ts2vdb>
                   $<TARGET_FILE:vol2vdb> $<TARGET_FILE:tsclassify> $<TARGET_FILE:tsrender> $<TARGET_FILE:tssample>
                   $<TARGET_FILE:tsinfo>)
  if(TSVDB_SANITIZE)
    set_property(TEST cli.error_exits cli.interrupted_write cli.same_file cli.tsinfo cli.vdb2ts cli.ts2vdb cli.vol2vdb cli.tsclassify cli.tsrender APPEND PROPERTY
                 ENVIRONMENT "LSAN_OPTIONS=suppressions=${CMAKE_CURRENT_SOURCE_DIR}/lsan.supp:print_suppressions=0")
  endif()
endif()

if(NOT TSVDB_SANITIZE) # an uninstrumented consumer cannot load the instrumented library
  add_test(NAME find_package.consumer
           COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/find_package/run.sh ${PROJECT_BINARY_DIR} ${PROJECT_SOURCE_DIR}/README.md)
endif()

# The Python module's tests (pytest with Debian's python3), and the README's Python example.
if(TSVDB_HAVE_PYTHON)
  add_test(NAME python.pytest
           COMMAND ${Python_EXECUTABLE} -m pytest -q -p no:cacheprovider ${CMAKE_CURRENT_SOURCE_DIR}/python)
  set_tests_properties(python.pytest PROPERTIES
                       ENVIRONMENT "PYTHONPATH=${PROJECT_BINARY_DIR}/python;TSVDB_README=${PROJECT_SOURCE_DIR}/README.md")
else()
  add_test(NAME python.pytest
           COMMAND sh -c "echo 'skipped: the tsvdb Python module was not built (pybind11 or python3-dev missing; run scripts/setup.sh)'; exit 77")
  set_tests_properties(python.pytest PROPERTIES SKIP_RETURN_CODE 77)
endif()

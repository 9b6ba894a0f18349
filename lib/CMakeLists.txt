# SPDX-License-Identifier: Apache-2.0
configure_file(tsvdb/Version.h.in ${CMAKE_CURRENT_BINARY_DIR}/include/tsvdb/Version.h @ONLY)

add_library(tsvdb
  tsvdb/Version.cc
  tsvdb/Api.cc
  tsvdb/io/ModelInfo.cc
  tsvdb/util/Memory.cc
  tsvdb/math/BSpline.cc
  tsvdb/lattice/TLattice.cc
  tsvdb/lattice/FaceMasks.cc
  tsvdb/model/ActiveBlocks.cc
  tsvdb/model/Attribute.cc
  tsvdb/model/BezierField.cc
  tsvdb/model/BrickField.cc
  tsvdb/model/TSplineVolume.cc
  tsvdb/io/TsFile.cc
  tsvdb/io/VdbIo.cc
  tsvdb/io/VdbBake.cc
  tsvdb/io/VolumeFile.cc
  tsvdb/io/SameFile.cc
  tsvdb/io/ControlCoding.cc
  tsvdb/fit/SampleSource.cc
  tsvdb/fit/Fitter.cc
  tsvdb/fit/NormalEquations.cc
  tsvdb/fit/SeparableTerms.cc
  tsvdb/fit/NormalMatrix.cc
  tsvdb/fit/ErrorMeasure.cc
  tsvdb/fit/LocalRefinement.cc
  tsvdb/fit/Quantise.cc
  tsvdb/fit/IncompleteCholesky.cc
  tsvdb/fit/Kernels.cc
  tsvdb/fit/Materials.cc
  tsvdb/sample/ProceduralVolume.cc
  tsvdb/sample/ProceduralCloud.cc
  tsvdb/classify/RegionGrowing.cc
  tsvdb/render/Camera.cc
  tsvdb/render/BlockScene.cc
  tsvdb/render/TransferFunction.cc
  tsvdb/render/ShadowGrid.cc
  tsvdb/render/Renderer.cc
  tsvdb/render/ImageIo.cc
)
add_library(tsvdb::tsvdb ALIAS tsvdb)
target_include_directories(tsvdb PUBLIC
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}>
  $<BUILD_INTERFACE:${CMAKE_CURRENT_BINARY_DIR}/include>
  $<INSTALL_INTERFACE:include>)
target_link_libraries(tsvdb PUBLIC OpenVDB::openvdb TBB::tbb Eigen3::Eigen
                      PRIVATE ZLIB::ZLIB zstd::libzstd_shared embree OpenEXR::OpenEXR PNG::PNG)
target_compile_features(tsvdb PUBLIC cxx_std_17)
set_target_properties(tsvdb PROPERTIES POSITION_INDEPENDENT_CODE ON EXPORT_NAME tsvdb)
target_compile_options(tsvdb PRIVATE -Wall -Wextra)

include(GNUInstallDirs)
include(CMakePackageConfigHelpers)
install(TARGETS tsvdb EXPORT tsvdbTargets
        ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR} LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR})
install(DIRECTORY tsvdb/ DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/tsvdb FILES_MATCHING PATTERN "*.h"
        PATTERN "*Detail.h" EXCLUDE)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/include/tsvdb/Version.h DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/tsvdb)
install(EXPORT tsvdbTargets NAMESPACE tsvdb:: DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/tsvdb)
configure_package_config_file(${PROJECT_SOURCE_DIR}/cmake/tsvdbConfig.cmake.in
  ${CMAKE_CURRENT_BINARY_DIR}/tsvdbConfig.cmake INSTALL_DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/tsvdb)
write_basic_package_version_file(${CMAKE_CURRENT_BINARY_DIR}/tsvdbConfigVersion.cmake
  VERSION ${PROJECT_VERSION} COMPATIBILITY SameMajorVersion)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/tsvdbConfig.cmake ${CMAKE_CURRENT_BINARY_DIR}/tsvdbConfigVersion.cmake
  DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/tsvdb)

# SPDX-License-Identifier: Apache-2.0
# The Python package tsvdb: tsvdb/__init__.py over the compiled tsvdb._core, laid out in
# ${PROJECT_BINARY_DIR}/python (PYTHONPATH for the tests) and installed under
# ${TSVDB_PYTHON_INSTALL_DIR}.
pybind11_add_module(tsvdb_python MODULE NO_EXTRAS module.cc) # no LTO: quicker builds, no OpenVDB header noise
set_target_properties(tsvdb_python PROPERTIES OUTPUT_NAME _core
                      LIBRARY_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR}/python/tsvdb)
target_link_libraries(tsvdb_python PRIVATE tsvdb::tsvdb)
target_link_options(tsvdb_python PRIVATE "-Wl,--version-script=${CMAKE_CURRENT_SOURCE_DIR}/exports.map")
set_property(TARGET tsvdb_python APPEND PROPERTY LINK_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/exports.map)
target_compile_options(tsvdb_python PRIVATE -Wall -Wextra -Wno-missing-field-initializers)
add_custom_command(TARGET tsvdb_python POST_BUILD
                   COMMAND ${CMAKE_COMMAND} -E copy_if_different ${CMAKE_CURRENT_SOURCE_DIR}/tsvdb/__init__.py
                           ${PROJECT_BINARY_DIR}/python/tsvdb/__init__.py)
# Debian's python3 searches PREFIX/lib/python3.X/dist-packages for /usr/local (and /usr).
set(TSVDB_PYTHON_INSTALL_DIR "lib/python${Python_VERSION_MAJOR}.${Python_VERSION_MINOR}/dist-packages" CACHE STRING
    "Where cmake --install puts the tsvdb Python package (relative to the prefix)")
install(TARGETS tsvdb_python LIBRARY DESTINATION ${TSVDB_PYTHON_INSTALL_DIR}/tsvdb)
install(FILES tsvdb/__init__.py DESTINATION ${TSVDB_PYTHON_INSTALL_DIR}/tsvdb)

# SPDX-License-Identifier: Apache-2.0
# libFuzzer targets (clang only): configure with CXX=clang++ -DTSVDB_BUILD_FUZZ=ON.
add_executable(fuzz_tsfile FuzzTsFile.cc)
target_link_libraries(fuzz_tsfile PRIVATE tsvdb::tsvdb)
target_link_options(fuzz_tsfile PRIVATE -fsanitize=fuzzer)
add_executable(fuzz_make_corpus make_corpus.cc)
target_link_libraries(fuzz_make_corpus PRIVATE tsvdb::tsvdb)
add_executable(fuzz_volumefile FuzzVolumeFile.cc)
target_link_libraries(fuzz_volumefile PRIVATE tsvdb::tsvdb)
target_link_options(fuzz_volumefile PRIVATE -fsanitize=fuzzer)
add_executable(fuzz_text FuzzText.cc)
target_link_libraries(fuzz_text PRIVATE tsvdb::tsvdb)
target_link_options(fuzz_text PRIVATE -fsanitize=fuzzer)

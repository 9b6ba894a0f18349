# SPDX-License-Identifier: Apache-2.0
# Benchmark programs: not part of the test suite; scripts/bench/run builds and runs them.
add_executable(bench_eval bench_eval.cc)
target_link_libraries(bench_eval PRIVATE tsvdb::tsvdb)
add_executable(exrdiff exrdiff.cc)
target_link_libraries(exrdiff PRIVATE tsvdb::tsvdb)
add_executable(codec_explore codec_explore.cc)
target_link_libraries(codec_explore PRIVATE tsvdb::tsvdb)
add_executable(bench_sampler bench_sampler.cc)
target_link_libraries(bench_sampler PRIVATE tsvdb::tsvdb)

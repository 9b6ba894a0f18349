tsvdb_add_program(tsinfo tsinfo/main.cc)
tsvdb_add_program(tssample tssample/main.cc)
tsvdb_add_program(tsrender tsrender/main.cc)
target_link_libraries(tsrender PRIVATE ZLIB::ZLIB)

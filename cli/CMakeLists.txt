tsvdb_add_program(tsinfo tsinfo/main.cc)
tsvdb_add_program(tssample tssample/main.cc)

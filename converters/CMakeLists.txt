tsvdb_add_program(vdb2ts vdb2ts/main.cc)

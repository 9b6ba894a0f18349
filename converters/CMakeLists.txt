tsvdb_add_program(vdb2ts vdb2ts/main.cc)
tsvdb_add_program(ts2vdb ts2vdb/main.cc)
tsvdb_add_program(vol2vdb vol2vdb/main.cc)

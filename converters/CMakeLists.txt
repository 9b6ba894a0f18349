# converters (vdb2ts, ts2vdb, vol2vdb) are added by later issues

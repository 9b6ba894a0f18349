// SPDX-License-Identifier: Apache-2.0
#include <tsvdb/Version.h>

namespace tsvdb {
const char* libraryVersion() { return TSVDB_VERSION_STRING; }
} // namespace tsvdb

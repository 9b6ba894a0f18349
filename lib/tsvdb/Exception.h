// SPDX-License-Identifier: Apache-2.0
/// @file Exception.h
/// @brief The one exception hierarchy of tsvdb. Library code throws, tools catch at main.
#pragma once

#include <stdexcept>
#include <string>

namespace tsvdb {

/// Base of every exception thrown by tsvdb; the message names the file, grid or value at fault.
class Exception : public std::runtime_error {
public:
    explicit Exception(const std::string& msg) : std::runtime_error(msg) {}
};

/// A file could not be opened, read or written.
class IoError : public Exception {
public:
    using Exception::Exception;
};

/// A file was read but its content is malformed (bad magic, checksum, sizes, newer version).
class FormatError : public Exception {
public:
    using Exception::Exception;
};

/// An argument or a value is out of its valid range.
class ValueError : public Exception {
public:
    using Exception::Exception;
};

/// An operation that is not valid for the object's current state (e.g. unknown attribute).
class LookupError : public Exception {
public:
    using Exception::Exception;
};

/// Work refused because it would need more memory (or another resource) than allowed; the
/// message gives the estimate and the limit.
class ResourceError : public Exception {
public:
    using Exception::Exception;
};

/// The caller asked, through a cancel callback (fit::FitOptions::cancel,
/// render::RenderSettings::cancel), for the work to stop; nothing was returned or written.
class Cancelled : public Exception {
public:
    using Exception::Exception;
};

} // namespace tsvdb

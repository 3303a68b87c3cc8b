// marionette/io/atomic_file.hpp: write a whole file so that a reader never sees a half-written one.
//
//   write_file_atomic("out/skeleton.json", text, "write_skeleton_json");
//
// The bytes go to a temp file next to the target (same directory, hence the same filesystem), which is
// then rename()d over the target in one step. On any failure the temp file is removed and a
// marionette::Error names the caller (`who`), the path and the system error.
// The same mechanism also exists inside io/npy.hpp (detail::write_file_atomically, write_npy's messages),
// io/sequence.hpp (io_detail::write_file_atomic) and io/checkpoint.hpp; this header is the standalone
// one (no format readers pulled in), so that viz/ can use it, and those copies could include it instead.
#pragma once
#include <unistd.h>

#include <atomic>
#include <cerrno>
#include <cstdio>
#include <cstring>
#include <string>

#include "../core/error.hpp"

namespace marionette {

inline void write_file_atomic(const std::string& path, const void* data, std::size_t nbytes, const std::string& who) {
  static std::atomic<unsigned> counter{0};
  const std::string tmp = path + ".tmp." + std::to_string(::getpid()) + "." + std::to_string(counter++);
  std::FILE* f = std::fopen(tmp.c_str(), "wb");
  MARIONETTE_CHECK(f != nullptr, who, ": ", path, ": cannot create temp file ", tmp, " (", std::strerror(errno), ")");
  bool ok = nbytes == 0 || std::fwrite(data, 1, nbytes, f) == nbytes;
  ok = (std::fflush(f) == 0) && ok;
  const int saved_errno = errno;
  ok = (std::fclose(f) == 0) && ok;
  if (!ok) {
    std::remove(tmp.c_str());
    fail(who, ": ", path, ": write failed (", std::strerror(saved_errno), ")");
  }
  if (std::rename(tmp.c_str(), path.c_str()) != 0) {
    const int e = errno;
    std::remove(tmp.c_str());
    fail(who, ": ", path, ": cannot rename the temp file into place (", std::strerror(e), ")");
  }
}

inline void write_file_atomic(const std::string& path, const std::string& bytes, const std::string& who) {
  write_file_atomic(path, bytes.data(), bytes.size(), who);
}

}  // namespace marionette

// marionette/core/error.hpp: the one exception type, and MARIONETTE_CHECK.
//
// MARIONETTE_CHECK(cond, parts...) is always on. It guards API boundaries (shapes, files, arguments)
// and throws marionette::Error whose message is the streamed parts, e.g.
//   MARIONETTE_CHECK(a.shape() == b.shape(), "add: shapes ", a.shape(), " and ", b.shape(), " differ");
#pragma once
#include <sstream>
#include <stdexcept>
#include <string>

namespace marionette {

class Error : public std::runtime_error {
 public:
  explicit Error(const std::string& what) : std::runtime_error(what) {}
};

namespace detail {
template <class... Parts>
std::string concat(const Parts&... parts) {
  std::ostringstream os;
  (os << ... << parts);
  return os.str();
}
}  // namespace detail

template <class... Parts>
[[noreturn]] void fail(const Parts&... parts) {
  throw Error(detail::concat(parts...));
}

}  // namespace marionette

#define MARIONETTE_CHECK(cond, ...)                   \
  do {                                                \
    if (!(cond)) ::marionette::fail(__VA_ARGS__);     \
  } while (0)

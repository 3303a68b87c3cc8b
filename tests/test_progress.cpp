// tests/test_progress.cpp: core/progress.hpp, the progress lines of long work: their plain-text form (not on a
// terminal), and the parts' interface (add, tick) from several threads.
#include <marionette/marionette.hpp>

#include <unistd.h>

#include <cstdio>
#include <string>

#include "testing.hpp"

using namespace marionette;

namespace {

// What `fn` writes to stderr (a temporary file stands in for it, so the Progress it builds sees no terminal).
template <class F>
std::string stderr_of(F&& fn) {
  std::fflush(stderr);
  const int saved = dup(fileno(stderr));
  std::FILE* tmp = std::tmpfile();
  REQUIRE(tmp != nullptr);
  dup2(fileno(tmp), fileno(stderr));
  fn();
  std::fflush(stderr);
  dup2(saved, fileno(stderr));
  close(saved);
  std::string out;
  std::rewind(tmp);
  for (int c; (c = std::fgetc(tmp)) != EOF;) out += char(c);
  std::fclose(tmp);
  return out;
}

}  // namespace

TEST_CASE("Progress: plain lines off a terminal, the first and the last within the interval, text optional") {
  const std::string out = stderr_of([] {
    Progress p("work", 3, 0, false, /*plain_every_s=*/3600);
    p.update(1, "loss 2.5");
    p.update(2, "loss 2.0");  // within the hour: not printed
    p.update(3, "loss 1.5");
  });
  CHECK(out.find("work 1/3 loss 2.5 | ") == 0);
  CHECK(out.find("loss 2.0") == std::string::npos);
  CHECK(out.find("\nwork 3/3 loss 1.5 | ") != std::string::npos);
  CHECK(out.find("ETA 0:00:00\n") != std::string::npos);
  CHECK(out.find('\r') == std::string::npos);
  CHECK(out.back() == '\n');

  const std::string bare = stderr_of([] {
    Progress p("frames", 0, 0, false, 3600);
    p.add(2);
    p.tick();
    p.tick();
  });
  CHECK(bare.find("frames 1/2 | ") == 0);  // one space before the bar when there is no text
  CHECK(bare.find("\nframes 2/2 | ") != std::string::npos);

  CHECK(stderr_of([] {
          Progress p("quiet", 2, 0, /*quiet=*/true);
          p.update(1);
          p.add(1);
          p.tick();
        }).empty());
}

TEST_CASE("Progress: parts add their totals and tick from parallel_for's threads without losing a count") {
  Progress p("parts", 0, 0, /*quiet=*/true);
  const int threads = num_threads();
  set_num_threads(2);
  for (int part = 0; part < 3; ++part) {
    p.add(1000);
    parallel_for(0, 1000, 1, [&](index_t b, index_t e) {
      for (index_t i = b; i < e; ++i) p.tick();
    });
  }
  set_num_threads(threads);
  CHECK(p.total() == 3000);
  CHECK(p.done() == 3000);
}

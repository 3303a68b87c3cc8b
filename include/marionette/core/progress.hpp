// marionette/core/progress.hpp: progress lines for long work.
//
// On a terminal the line is redrawn in place ("\r"); otherwise (a log file, CI) a plain line is printed
// at most every `plain_every_s` seconds and at the end. Shows done/total, a caller's text (loss terms),
// the rate and the ETA. Quiet mode prints nothing.
//
// Two ways to drive it. A loop that knows its length calls update(done) (training: the step). Work made of
// parts that each know their own length takes a `Progress*` (nullptr: say nothing): each part add()s its
// item count to the total and tick()s once per item done, so a caller can run several parts (sequences,
// restarts) under one line. add() and tick() are thread-safe (a parallel_for body may tick); update() is not.
//
//   Progress p("skeleton: keypoints, window", 0);   // total 0: the parts announce theirs
//   DetectOptions o;
//   o.progress = &p;
//   detect_keypoints(m, seq, o);                     // adds its window count, ticks once a window
#pragma once
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <mutex>
#include <string>

namespace marionette {

class Progress {
 public:
  Progress(std::string what, long long total, long long start = 0, bool quiet = false, double plain_every_s = 5.0)
      : what_(std::move(what)), total_(total), start_(start), quiet_(quiet), every_(plain_every_s),
        tty_(isatty(fileno(stderr)) != 0), t0_(clock::now()), last_(t0_ - std::chrono::hours(1)) {}

  // Call after finishing item `done` (1-based count of items done so far).
  void update(long long done, const std::string& text = "") {
    if (quiet_) return;
    auto now = clock::now();
    const bool final = done >= total_;
    const double since = std::chrono::duration<double>(now - last_).count();
    if (!final && since < (tty_ ? 0.2 : every_)) return;
    last_ = now;
    const double el = std::chrono::duration<double>(now - t0_).count();
    const double rate = el > 0 ? double(done - start_) / el : 0;
    const double eta = rate > 0 ? double(total_ - done) / rate : 0;
    std::fprintf(stderr, "%s%s %lld/%lld %s%s| %.2f/s ETA %s%s", tty_ ? "\r\033[K" : "", what_.c_str(), done, total_,
                 text.c_str(), text.empty() ? "" : " ", rate, hms(eta).c_str(), tty_ && !final ? "" : "\n");
    std::fflush(stderr);
  }
  // The parts' interface (see the top): grow the total by n items; count one item done.
  void add(long long n) {
    std::lock_guard<std::mutex> g(mu_);
    total_ += n;
  }
  void tick(const std::string& text = "") {
    std::lock_guard<std::mutex> g(mu_);
    update(++done_, text);
  }
  long long done() const { return done_; }
  long long total() const { return total_; }

  static std::string hms(double s) {
    long long t = (long long)(s + 0.5);
    char b[32];
    std::snprintf(b, sizeof b, "%lld:%02lld:%02lld", t / 3600, t / 60 % 60, t % 60);
    return b;
  }

 private:
  using clock = std::chrono::steady_clock;
  std::string what_;
  long long total_, start_;
  bool quiet_;
  double every_;
  bool tty_;
  clock::time_point t0_, last_;
  long long done_ = 0;  // tick()'s count
  std::mutex mu_;
};

}  // namespace marionette

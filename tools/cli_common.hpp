// tools/cli_common.hpp: what the translation units of the marionette command share. marionette.cpp
// holds main and the stage-1 subcommands (synth, train-skeleton, skeleton, eval, demo); cli_dynamics.cpp
// the stage-2 ones (train-dynamics, generate, interpolate); cli_retarget.cpp retarget. They are separate
// files so that they can compile in parallel; the argument structs are plain (no pipeline types) so that
// marionette.cpp does not parse the stage-2 headers.
#pragma once
#include <unistd.h>

#include <cstdint>
#include <filesystem>
#include <fstream>
#include <functional>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include <marionette/core/error.hpp>
#include <marionette/io/npy.hpp>
#include <marionette/io/sequence.hpp>

namespace CLI {
class App;
}

namespace marionette::cli {

// A text file written to <path>.tmp.<pid> and renamed into place.
inline void write_text_atomic(const std::string& path, const std::string& text) {
  const std::string tmp = path + ".tmp." + std::to_string(::getpid());
  {
    std::ofstream f(tmp, std::ios::binary);
    MARIONETTE_CHECK(f.good(), path, ": cannot create file");
    f << text;
    MARIONETTE_CHECK(f.good(), path, ": write failed");
  }
  std::filesystem::rename(tmp, path);
}

// A data path: a file (.npy, .anime, ...), a folder of per-frame files, or a synth folder (points.npy or frames/).
inline Sequence load_data(const std::string& path) {
  namespace fs = std::filesystem;
  if (fs::is_directory(path)) {
    if (fs::exists(path + "/points.npy")) return load_sequence(path + "/points.npy");
    if (fs::is_directory(path + "/frames")) return load_sequence(path + "/frames");
  }
  return load_sequence(path);
}

// The frame time of a synth folder (its gt_parents.json), else `fallback`.
inline double frame_time_of(const std::string& path, double fallback) {
  namespace fs = std::filesystem;
  const std::string meta = (fs::is_directory(path) ? path : fs::path(path).parent_path().string()) + "/gt_parents.json";
  if (!fs::exists(meta)) return fallback;
  std::ifstream f(meta);
  nlohmann::json j = nlohmann::json::parse(f, nullptr, false);
  return j.is_discarded() ? fallback : j.value("frame_time", fallback);
}

// Volumes (..., G, G, G) as a uint8 .npy of the given shape, 1 where the value is > 0.5.
inline void write_u1_volumes(const std::string& path, const float* v, const std::vector<index_t>& shape) {
  NpyArray a;
  a.dtype = "|u1";
  a.shape = shape;
  index_t n = 1;
  for (index_t d : shape) n *= d;
  a.bytes.resize(std::size_t(n));
  for (index_t i = 0; i < n; ++i) a.bytes[std::size_t(i)] = v[i] > 0.5f ? 1 : 0;
  write_npy(path, a);
}

// ---- stage 2 (cli_dynamics.cpp) ---------------------------------------------------------------------

struct TrainDynamicsArgs {
  std::string model, out, decoder = "rotation_fk", tree = "run";
  std::vector<std::string> data;
  long long steps = 2000, checkpoint_every = 250;
  int batch = 16, clip_len = 20, cond_len = 5, sample_rate = 1;
  double lr = 4e-4, kl_weight = 0.003;
  long long hidden = 512, latent = 128, mlp = 128;
  int posterior_samples = 10;
  std::uint64_t seed = 0;
  bool quiet = false;
};
struct TrainDynamicsSummary {
  long long steps = 0;
  double seconds = 0, first_loss = 0, last_loss = 0;
};

struct GenerateArgs {
  std::string model, input, out, detector;  // detector: "" = the stage-1 run stored with the model
  int cond_frames = 5, frames = 25, samples = 3, start = 0, sample_rate = 1, posterior_samples = 10;
  std::uint64_t seed = 2;
  double threshold = 0.2;
  bool volumes = true;
};
struct GenerateSummary {
  double seconds = 0, drift_max_rel = 0, diversity = 0;
};

struct InterpolateArgs {
  std::string model, input, out, detector;
  int start = 0, frames = 21, sample_rate = 1, keyframe_every = 10, trajectories = 10000;
  std::vector<int> keyframes;
  std::uint64_t seed = 2;
  double threshold = 0.2;
  bool volumes = true;
};
struct InterpolateSummary {
  double seconds = 0;
  nlohmann::json mcd;  // {"model": x1e4, "lerp": ..., "slerp": ..., "detected": ...}
};

struct RetargetArgs {
  std::string model, source, target, out, detector;
  std::string rotations = "vrnn", root = "source";
  int start = 0, frames = 0, sample_rate = 1, target_samples = 20000;
  double target_scale = 0.8, threshold = 0.2;
  std::uint64_t seed = 0;
};
struct RetargetSummary {
  double seconds = 0;
  index_t frames = 0;
};

TrainDynamicsSummary run_train_dynamics(const TrainDynamicsArgs& a);
GenerateSummary run_generate(const GenerateArgs& a);
InterpolateSummary run_interpolate(const InterpolateArgs& a);
RetargetSummary run_retarget(const RetargetArgs& a);                 // cli_retarget.cpp
CLI::App* add_retarget_command(CLI::App& app, RetargetArgs& a);     // cli_retarget.cpp

// Adds train-dynamics, generate, interpolate (and retarget) to `app`; the returned function runs the one
// that was selected on the command line and says whether one was.
std::function<bool()> add_dynamics_commands(CLI::App& app);

}  // namespace marionette::cli

// io/checkpoint.hpp: bit-exact round trips (weights, buffers, Adam state, extras), atomic writes, and a
// clear error for every kind of damaged or mismatched file.
#include <marionette/io/checkpoint.hpp>
#include <marionette/marionette.hpp>
#include <marionette/optim/adam.hpp>
#include <sys/resource.h>

#include <csignal>
#include <cstring>
#include <filesystem>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;
namespace fs = std::filesystem;

namespace {

// A model shaped like a conv encoder, built from raw parameters so that no op is needed.
template <class T>
struct ConvLike : nn::Module<T> {
  Var<T> weight, bias;
  ConvLike(Rng& rng, index_t co, index_t ci) : nn::Module<T>("ConvLike") {
    weight = this->register_parameter("weight", Var<T>::parameter(Tensor<T>::normal({co, ci, 3, 3, 3}, rng)));
    bias = this->register_parameter("bias", Var<T>::parameter(Tensor<T>::normal({co}, rng)));
  }
};
template <class T>
struct Enc : nn::Module<T> {
  ConvLike<T> conv1, conv2;
  Enc(Rng& rng, index_t c1) : nn::Module<T>("Enc"), conv1(rng, c1, 4), conv2(rng, 8, c1) {
    this->register_module("conv1", conv1);
    this->register_module("conv2", conv2);
    this->register_buffer("running", Tensor<T>::normal({5}, rng));
  }
};
template <class T>
struct Model : nn::Module<T> {
  Enc<T> enc;
  Var<T> affinity, extra;
  Model(Rng& rng, index_t c1 = 16, bool with_extra = false) : nn::Module<T>("Model"), enc(rng, c1) {
    this->register_module("enc", enc);
    affinity = this->register_parameter("affinity", Var<T>::parameter(Tensor<T>::normal({2, 6, 5}, rng)));
    if (with_extra) extra = this->register_parameter("extra", Var<T>::parameter(Tensor<T>::normal({2}, rng)));
  }
};

template <class T>
bool bit_equal(const Tensor<T>& a, const Tensor<T>& b) {
  return a.shape() == b.shape() && std::memcmp(a.data(), b.data(), sizeof(T) * std::size_t(a.numel())) == 0;
}
template <class T>
bool same_values(const nn::Module<T>& a, const nn::Module<T>& b) {
  auto pa = a.named_parameters(), pb = b.named_parameters();
  auto ba = a.named_buffers(), bb = b.named_buffers();
  if (pa.size() != pb.size() || ba.size() != bb.size()) return false;
  for (std::size_t i = 0; i < pa.size(); ++i)
    if (pa[i].first != pb[i].first || !bit_equal(pa[i].second.value(), pb[i].second.value())) return false;
  for (std::size_t i = 0; i < ba.size(); ++i)
    if (!bit_equal(ba[i].second, bb[i].second)) return false;
  return true;
}
// Deterministic pseudo-gradients, so two optimizers can be fed identical steps.
template <class T>
void fake_grads(nn::Module<T>& m, std::uint64_t seed, bool skip_affinity = false) {
  Rng rng(seed);
  for (auto& [name, p] : m.named_parameters()) {
    if (skip_affinity && name == "affinity") continue;
    for (auto& g : p.grad_buffer()) g = T(rng.normal());
  }
}

struct CheckpointDir {
  fs::path path;
  CheckpointDir() {
    path = fs::temp_directory_path() / ("mt_test_checkpoint_" + std::to_string(::getpid()));
    fs::remove_all(path);
    fs::create_directories(path);
  }
  ~CheckpointDir() {
    std::error_code ec;
    fs::remove_all(path, ec);
  }
  std::string file(const std::string& name) const { return (path / name).string(); }
  // Names of leftover temporary files.
  std::vector<std::string> tmp_files() const {
    std::vector<std::string> out;
    for (const auto& e : fs::directory_iterator(path))
      if (e.path().filename().string().find(".tmp.") != std::string::npos) out.push_back(e.path().string());
    return out;
  }
};

// Rewrites the header's payload size and CRC to match `bytes` (a consistently re-sealed file).
void reseal(std::string& bytes) {
  const std::string payload = bytes.substr(io::kCheckpointHeaderBytes);
  std::string h;
  io::detail::put_le(h, payload.size(), 8);
  io::detail::put_le(h, io::detail::crc32(payload.data(), payload.size()), 4);
  bytes.replace(16, 12, h);
}

bool starts_with(const std::string& s, const std::string& prefix) { return s.compare(0, prefix.size(), prefix) == 0; }

const std::string kConfig = R"({"K":24,"width":128})";

}  // namespace

TEST_CASE_TEMPLATE("checkpoint: bit-exact round trip of weights, buffers, Adam state and extras", T, float, double) {
  CheckpointDir dir;
  const std::string path = dir.file("a.ckpt");
  Rng r1(1), r2(2);
  Model<T> a(r1), b(r2);
  optim::AdamOptions o;
  o.lr = 3e-3, o.weight_decay = 0.01;
  optim::Adam<T> adam_a(a.parameters(), o);
  for (int step = 0; step < 3; ++step) {
    a.zero_grad();
    fake_grads(a, 100 + step, /*skip_affinity=*/true);  // affinity never steps: its state stays empty
    adam_a.step();
  }
  io::CheckpointExtras ex;
  Rng train_rng(77);
  for (int i = 0; i < 5; ++i) train_rng.normal();  // leaves a cached Box-Muller spare
  ex.set_pod("step", std::int64_t(1234));
  ex.set_pod("rng", train_rng);
  ex.set("note", std::string("bytes\0with nul", 14));
  io::save_checkpoint(path, a, kConfig, &adam_a, &ex);
  CHECK(dir.tmp_files().empty());

  optim::Adam<T> adam_b(b.parameters());
  io::CheckpointExtras ex_b;
  REQUIRE_FALSE(same_values(a, b));
  io::CheckpointInfo info = io::load_checkpoint(path, b, &adam_b, &ex_b);
  CHECK(same_values(a, b));
  CHECK(info.format_version == io::kCheckpointFormatVersion);
  CHECK(info.config == kConfig);
  CHECK(info.library_version == MARIONETTE_VERSION_STRING);
  CHECK(info.dtype == (std::is_same_v<T, float> ? "float32" : "float64"));
  CHECK(info.has_optimizer);
  REQUIRE(info.parameters.size() == 5);
  CHECK(info.parameters[0].first == "affinity");  // own parameters first, then children (state_dict order)
  CHECK(info.parameters[1].first == "enc.conv1.weight");
  CHECK(info.parameters[1].second == Shape{16, 4, 3, 3, 3});
  CHECK(info.modules.size() == 4);
  CHECK(info.modules[1] == std::pair<std::string, std::string>{"enc", "Enc"});
  CHECK(info.modules[2] == std::pair<std::string, std::string>{"enc.conv1", "ConvLike"});

  // Optimizer: options and per-parameter state, bit for bit.
  CHECK(adam_b.lr() == o.lr);
  CHECK(adam_b.options().weight_decay == o.weight_decay);
  for (std::size_t i = 0; i < adam_a.state().size(); ++i) {
    const auto &sa = adam_a.state()[i], &sb = adam_b.state()[i];
    CHECK(sa.step == sb.step);
    if (sa.step == 0) {
      CHECK_FALSE(sb.exp_avg.defined());
      continue;
    }
    CHECK(bit_equal(sa.exp_avg, sb.exp_avg));
    CHECK(bit_equal(sa.exp_avg_sq, sb.exp_avg_sq));
  }
  CHECK(adam_b.state()[0].step == 0);  // affinity
  CHECK(adam_b.state()[1].step == 3);

  // Extras, including an Rng that continues its stream (cached spare included).
  CHECK(ex_b.get_pod<std::int64_t>("step") == 1234);
  CHECK(ex_b.get("note") == std::string("bytes\0with nul", 14));
  Rng resumed = ex_b.get_pod<Rng>("rng");
  CHECK(resumed.normal() == train_rng.normal());
  CHECK(resumed.next_u64() == train_rng.next_u64());
  CHECK(error_message([&] { ex_b.get_pod<std::int32_t>("step"); }).find("has 8 bytes") != std::string::npos);
  CHECK(error_message([&] { ex_b.get("nope"); }).find("no entry 'nope'") != std::string::npos);

  // Resuming is indistinguishable from not stopping.
  for (int step = 3; step < 5; ++step) {
    a.zero_grad();
    b.zero_grad();
    fake_grads(a, 100 + step);
    fake_grads(b, 100 + step);
    adam_a.step();
    adam_b.step();
  }
  CHECK(same_values(a, b));

  // read_checkpoint_info needs no model.
  io::CheckpointInfo only = io::read_checkpoint_info(path);
  CHECK(only.config == kConfig);
  CHECK(only.extra_keys == std::vector<std::string>{"note", "rng", "step"});
  CHECK(only.buffers.size() == 1);
  CHECK(only.buffers[0].first == "enc.running");
}

TEST_CASE("checkpoint: a float64 file loads into a float32 model; overwriting an existing file") {
  CheckpointDir dir;
  const std::string path = dir.file("d.ckpt");
  Rng r1(1), r2(2);
  Model<double> d(r1);
  io::save_checkpoint(path, d);
  Model<float> f(r2);
  io::load_checkpoint(path, f);
  auto pd = d.parameters();
  auto pf = f.parameters();
  for (std::size_t i = 0; i < pd.size(); ++i)
    for (index_t j = 0; j < pd[i].numel(); ++j) REQUIRE(pf[i].value()[j] == float(pd[i].value()[j]));
  // Saving over an existing checkpoint replaces it.
  Rng r3(3);
  Model<double> d2(r3);
  io::save_checkpoint(path, d2);
  Model<double> back(r1);
  io::load_checkpoint(path, back);
  CHECK(same_values(back, d2));
  CHECK(dir.tmp_files().empty());
}

TEST_CASE("checkpoint: a failed write leaves the existing checkpoint intact and no temporary file") {
  CheckpointDir dir;
  const std::string path = dir.file("keep.ckpt");
  Rng r1(1), r2(2);
  Model<float> good(r1), other(r2);
  io::save_checkpoint(path, good, kConfig);
  const std::string original = read_bytes(path);

  SUBCASE("the temporary file cannot be created") {
    const std::string tmp = path + ".tmp." + std::to_string(::getpid());
    fs::create_directory(tmp);  // open() of a directory for writing fails
    std::string m = error_message([&] { io::save_checkpoint(path, other, kConfig); });
    CHECK(starts_with(m, "checkpoint " + path + ": cannot create temporary file"));
    fs::remove(tmp);
  }
  SUBCASE("the disk fills up in the middle of the write") {
    // RLIMIT_FSIZE makes write() fail with EFBIG past 4 KiB (SIGXFSZ ignored): a real partial write.
    struct Limit {
      rlimit old{};
      void (*old_handler)(int) = nullptr;
      Limit() {
        getrlimit(RLIMIT_FSIZE, &old);
        old_handler = std::signal(SIGXFSZ, SIG_IGN);
        rlimit lim = old;
        lim.rlim_cur = 4096;
        setrlimit(RLIMIT_FSIZE, &lim);
      }
      ~Limit() {
        setrlimit(RLIMIT_FSIZE, &old);
        std::signal(SIGXFSZ, old_handler);
      }
    };
    std::string m;
    {
      Limit limit;
      m = error_message([&] { io::save_checkpoint(path, other, kConfig); });
    }
    CHECK(starts_with(m, "checkpoint " + path + ": writing"));
    CHECK(m.find("unchanged") != std::string::npos);
  }
  SUBCASE("serialization fails before anything is written") {
    Rng r3(3);
    Var<float> stranger = Var<float>::parameter(Tensor<float>::ones({3}));
    optim::Adam<float> adam({stranger});
    std::string m = error_message([&] { io::save_checkpoint(path, other, kConfig, &adam); });
    CHECK(m.find("optimizer parameter #0 (shape (3)) is not a parameter of the model") != std::string::npos);
  }
  CHECK(dir.tmp_files().empty());
  CHECK(read_bytes(path) == original);
  Model<float> back(r2);
  io::load_checkpoint(path, back);
  CHECK(same_values(back, good));
}

TEST_CASE("checkpoint: every damaged or mismatched file gives an error naming the file and the problem") {
  CheckpointDir dir;
  const std::string path = dir.file("runs_a.ckpt");
  Rng r1(1), r2(2);
  Model<float> saved(r1);
  optim::Adam<float> adam(saved.parameters());
  io::save_checkpoint(path, saved, kConfig);
  const std::string good = read_bytes(path);
  REQUIRE(good.size() > 1000);

  Model<float> target(r2);
  Model<float> snapshot(r2);
  snapshot.copy_parameters_from(target);
  // Loads `bytes` as a file and returns the error; the target must be untouched whatever happened.
  auto load_error = [&](const std::string& bytes, const io::LoadOptions& opt = {}) {
    const std::string p = dir.file("bad.ckpt");
    write_bytes(p, bytes);
    std::string m = error_message([&] { io::load_checkpoint(p, target, nullptr, nullptr, opt); });
    CHECK(starts_with(m, "checkpoint " + p + ": "));
    CHECK(same_values(target, snapshot));
    return m;
  };
  auto has = [](const std::string& m, const std::string& part) {
    INFO("message: " << m);
    CHECK(m.find(part) != std::string::npos);
  };

  SUBCASE("missing file") {
    std::string m = error_message([&] { io::load_checkpoint(dir.file("none.ckpt"), target); });
    has(m, "checkpoint " + dir.file("none.ckpt") + ": cannot open for reading: No such file");
  }
  SUBCASE("empty file") { has(load_error(""), "not a marionette checkpoint (the file is empty"); }
  SUBCASE("truncated to half") {
    has(load_error(good.substr(0, good.size() / 2)), "truncated: the header announces");
  }
  SUBCASE("truncated inside the header") {
    has(load_error(good.substr(0, 20)), "truncated: the file has 20 bytes, less than the 28-byte header");
    has(load_error(good.substr(0, 5)), "truncated: the file has 5 bytes");
  }
  SUBCASE("bytes flipped in the magic") {
    std::string b = good;
    b[0] ^= 0x20, b[3] ^= 0xff;
    has(load_error(b), "not a marionette checkpoint (bad magic bytes 6d 52 4e ab");
    has(load_error("PK\x03\x04 this is a zip file, not a checkpoint"), "bad magic");
  }
  SUBCASE("newer format version") {
    std::string b = good;
    b[8] = 99;
    has(load_error(b), "format version 99 is newer than this build of marionette reads (1)");
  }
  SUBCASE("a flipped payload byte") {
    std::string b = good;
    b[b.size() / 2] ^= 0x01;
    has(load_error(b), "corrupt: payload checksum mismatch");
  }
  SUBCASE("trailing bytes") { has(load_error(good + "xyz"), "corrupt: 3 unexpected bytes after the"); }
  SUBCASE("a consistently sealed but truncated payload") {
    std::string b = good.substr(0, good.size() - 100);
    reseal(b);
    has(load_error(b), "corrupt: cannot parse the payload");
  }
  SUBCASE("a newer record version inside the payload") {
    // The payload opens with cereal's endianness byte, then Payload's class version (u32).
    std::string b = good;
    REQUIRE(io::detail::get_le(b, io::kCheckpointHeaderBytes + 1, 4) == 1);
    b[io::kCheckpointHeaderBytes + 1] = 7;
    reseal(b);
    has(load_error(b), "payload record version 7 is newer than this build reads (1)");
  }
  SUBCASE("parameter shape mismatch") {
    Rng r3(3);
    Model<float> narrow(r3, 8);
    io::save_checkpoint(path, narrow, kConfig);
    std::string m = load_error(read_bytes(path));
    has(m, "checkpoint " + dir.file("bad.ckpt") +
               ": parameter 'enc.conv1.weight' has shape (8, 4, 3, 3, 3), model expects (16, 4, 3, 3, 3)");
    has(m, "; parameter 'enc.conv1.bias' has shape (8), model expects (16)");
  }
  SUBCASE("parameter names differ") {
    Rng r3(3);
    Model<float> wide(r3, 16, true);
    io::save_checkpoint(path, wide, kConfig);
    has(load_error(read_bytes(path)), "the file has parameter 'extra' (shape (2)) that the model does not have");
    io::LoadOptions lax;
    lax.strict = false;
    io::load_checkpoint(path, target, nullptr, nullptr, lax);  // common names load
    CHECK(bit_equal(target.enc.conv1.weight.value(), wide.enc.conv1.weight.value()));
    target.copy_parameters_from(snapshot);

    Model<float> plus(r3, 16, true);
    io::save_checkpoint(path, saved, kConfig);
    std::string m = error_message([&] { io::load_checkpoint(path, plus); });
    has(m, "parameter 'extra' of the model (shape (2)) is missing from the file");
  }
  SUBCASE("config mismatch") {
    io::LoadOptions opt;
    opt.expected_config = R"({"K":12,"width":128})";
    has(load_error(good, opt),
        R"(config mismatch: the file was written with {"K":24,"width":128} but {"K":12,"width":128} is expected)");
    io::LoadOptions cb;
    cb.check_config = [](const std::string& c) {
      return c.find("\"K\":12") == std::string::npos ? std::string("K is 24 in the file, 12 here") : std::string();
    };
    has(load_error(good, cb), "config mismatch: K is 24 in the file, 12 here");
    cb.check_config = [](const std::string&) { return std::string(); };
    io::load_checkpoint(path, target, nullptr, nullptr, cb);  // accepted
    CHECK(same_values(target, saved));
    target.copy_parameters_from(snapshot);
  }
  SUBCASE("optimizer state requested but absent") {
    optim::Adam<float> a2(target.parameters());
    std::string m = error_message([&] { io::load_checkpoint(path, target, &a2); });
    has(m, "the file has no optimizer state");
    CHECK(same_values(target, snapshot));
  }
}

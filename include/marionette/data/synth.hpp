// marionette/data/synth.hpp: built-in articulated bodies with ground truth, the default data of the
// main job and of the tests. Seeded and deterministic: the same (body, motion, frames, points, seed)
// gives bit-identical clips, and frame t does not depend on how many frames are asked for (except for
// the mocap motions, whose seeded start frame is drawn from the starts the clip length allows).
//
//   Body::Robot      11 GT link centroids (Panda-like 7-joint arm + gripper)       wave, reach, grip
//   Body::Humanoid   21 GT joints (CMU-like, 1.69 m)                               walk, dance, jump,
//                                                                                  mocap_01_01, mocap_01_03, mocap_boxing
//   Body::Hand       21 GT joints (MANO/HanCo order)                               grasp, count, wave
//   Body::Quadruped  25 GT joints (dog: spine, neck, head, tail, 4 legs)            walk, trot, play
//
// Bodies are unions of capsules (data/synth/body.hpp); every frame draws points_per_frame points
// uniformly on the union's outer surface (points inside other capsules are rejected). Units are meters,
// y is up. The GT joints are in the same coordinates as the points. Frame time is 1/30 s, except for
// the mocap motions, which keep every k-th frame of the BVH file (1/30 s for CMU at 120 Hz, 0.03 s for
// Boxing_Toes at 100 Hz).
//
//   SynthClip c = synthesize(Body::Humanoid, "walk", 20, 4000, 7);
//   c.seq.frames[t]      (4000, 3) surface points of frame t
//   c.gt.joints          (20, 21, 3), c.gt.parents, c.gt.names
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "../io/sequence.hpp"
#include "synth/body.hpp"
#include "synth/hand.hpp"
#include "synth/humanoid.hpp"
#include "synth/quadruped.hpp"
#include "synth/robot.hpp"

namespace marionette {

enum class Body { Robot, Humanoid, Hand, Quadruped };

struct SynthClip {
  Sequence seq;
  GroundTruth gt;
};

inline const char* body_name(Body b) {
  switch (b) {
    case Body::Robot: return "robot";
    case Body::Humanoid: return "humanoid";
    case Body::Hand: return "hand";
    case Body::Quadruped: return "quadruped";
  }
  return "?";
}

// "robot", "humanoid", "hand", "quadruped" -> Body (throws on anything else).
inline Body parse_body(const std::string& s) {
  for (Body b : {Body::Robot, Body::Humanoid, Body::Hand, Body::Quadruped})
    if (s == body_name(b)) return b;
  fail("unknown body '", s, "' (bodies: robot, humanoid, hand, quadruped)");
}

inline std::vector<Body> all_bodies() { return {Body::Robot, Body::Humanoid, Body::Hand, Body::Quadruped}; }

// The motion names of a body; the first is its default.
inline std::vector<std::string> body_motions(Body b) {
  switch (b) {
    case Body::Robot: return synth::robot_motions();
    case Body::Humanoid: return synth::humanoid_motions();
    case Body::Hand: return synth::hand_motions();
    case Body::Quadruped: return synth::quadruped_motions();
  }
  return {};
}

inline SynthClip synthesize(Body body, const std::string& motion, int frames, int points_per_frame = 4000,
                            std::uint64_t seed = 0) {
  MARIONETTE_CHECK(frames >= 1, "synthesize: frames = ", frames, " must be >= 1");
  MARIONETTE_CHECK(points_per_frame >= 1, "synthesize: points_per_frame = ", points_per_frame, " must be >= 1");
  Rng motion_rng(seed);
  synth::BodyInstance inst;
  switch (body) {
    case Body::Robot: inst = synth::make_robot(motion, motion_rng); break;
    case Body::Humanoid: inst = synth::make_humanoid(motion, frames, motion_rng); break;
    case Body::Hand: inst = synth::make_hand(motion, motion_rng); break;
    case Body::Quadruped: inst = synth::make_quadruped(motion, motion_rng); break;
  }
  const index_t J = index_t(inst.names.size());
  SynthClip clip;
  clip.seq.frame_time = inst.frame_time;
  clip.seq.source = std::string("synth:") + body_name(body) + "/" + motion + "/seed=" + std::to_string(seed);
  clip.seq.frames.reserve(std::size_t(frames));
  clip.gt.joints = Tensor<float>({index_t(frames), J, 3});
  clip.gt.parents = inst.parents;
  clip.gt.names = inst.names;
  std::vector<synth::Capsule> caps;
  std::vector<Eigen::Vector3d> joints;
  // One sampling stream per frame, so frame t is the same whatever the clip length.
  Rng mix(seed ^ 0x5eed5a3f1e5ull);
  const std::uint64_t base = mix.next_u64();
  for (int t = 0; t < frames; ++t) {
    inst.frame(t, caps, joints);
    MARIONETTE_CHECK(index_t(joints.size()) == J, "synthesize: internal: ", joints.size(), " joints for ", J, " names");
    Rng rng(base + std::uint64_t(t));
    clip.seq.frames.push_back(synth::sample_capsule_union(caps, points_per_frame, rng));
    for (index_t j = 0; j < J; ++j)
      for (int c = 0; c < 3; ++c) clip.gt.joints.at({t, j, c}) = float(joints[std::size_t(j)][c]);
  }
  return clip;
}

}  // namespace marionette

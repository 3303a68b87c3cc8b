// tests/model_testing.hpp: the tiny detector configuration shared by the model tests.
#pragma once
#include <marionette/model/keypoint_detector.hpp>

#include <string>

namespace mt_test {

// The fast configuration at the smallest widths that still run every part of the detector: K 3, widths 8,
// hourglass 4/4/4, decoder 4/4/4; `encoder` dense or sparse.
inline marionette::model::DetectorConfig tiny_detector_config(const std::string& encoder = "dense") {
  marionette::model::DetectorConfig c = marionette::model::DetectorConfig::fast();
  c.name = "tiny";
  c.keypoints = 3;
  c.width = 8;
  c.context_width = 8;
  c.hg_widths = {4, 4, 4};
  c.dec_adjust = 4;
  c.dec_mid = 4;
  c.dec_out = 4;
  c.encoder = encoder;
  return c;
}

}  // namespace mt_test

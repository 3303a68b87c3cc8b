// 03_conv3d: a 3D convolution, its output size, and its fast kernel checked against the reference.
//
// What it shows: conv3d takes (N, Ci, D, H, W) voxels and (Co, Ci, k, k, k) weights, like PyTorch's
// Conv3d. With stride s and zero padding p the output side is (D + 2p - k)/s + 1. marionette has two
// kernels for it: a plain loop that reads like the formula (kernels/reference/conv3d.hpp) and a
// register-blocked SIMD kernel (kernels/cpu/conv3d.hpp); float ops use the fast one.
// Paper: the keypoint detector's encoder is a stack of these (spec 2.1-2.2).
// Run: ./example_03_conv3d
// Expect: the output shapes, and the fast and reference kernels agreeing to ~1e-6.
#include <marionette/kernels/reference/conv3d.hpp>
#include <marionette/marionette.hpp>
#include <marionette/ops/conv3d.hpp>

#include <cstdio>

int main() {
  try {
    using namespace marionette;
    Rng rng(3);
    // 1. A voxel grid with one occupied cube, 1 channel, 17^3 (an odd size on purpose).
    Tensor<float> vox = Tensor<float>::zeros({1, 1, 17, 17, 17});
    for (int i = 5; i < 10; ++i)
      for (int j = 5; j < 10; ++j)
        for (int k = 5; k < 10; ++k) vox.at({0, 0, i, j, k}) = 1;

    // 2. A "same" 3x3x3 conv (padding 1) keeps the size; a 2x2x2 stride-2 conv halves it.
    Var<float> x(vox);
    Var<float> w3 = Var<float>::parameter(Tensor<float>::normal({8, 1, 3, 3, 3}, rng, 0, 0.1));
    Var<float> b3 = Var<float>::parameter(Tensor<float>::zeros({8}));
    Var<float> y = conv3d(x, w3, b3, Conv3dParams{1, 1});
    Var<float> w2 = Var<float>::parameter(Tensor<float>::normal({16, 8, 2, 2, 2}, rng, 0, 0.1));
    Var<float> z = conv3d(y, w2, Var<float>(), Conv3dParams{2, 0});
    std::printf("input %s -> conv k3 p1 %s -> conv k2 s2 %s\n", x.shape().to_string().c_str(),
                y.shape().to_string().c_str(), z.shape().to_string().c_str());

    // 3. The same layer through the reference kernel: the fast kernel must agree.
    Conv3dShape s;
    s.N = 1, s.Ci = 1, s.Co = 8, s.D = s.H = s.W = 17, s.Do = s.Ho = s.Wo = 17, s.k = 3, s.s = 1, s.p = 1;
    Tensor<float> ref = Tensor<float>::zeros(y.shape());
    conv3d_forward_ref(ref.data(), vox.data(), w3.value().data(), b3.value().data(), s);
    double diff = max_abs_diff(ref, y.value());
    std::printf("fast vs reference kernel: max |diff| = %.2e\n", diff);

    // 4. Gradients flow back through both convs to the weights.
    mean(z).backward();
    std::printf("d mean / d w3 has shape %s, first value %.5f\n", w3.grad().shape().to_string().c_str(), w3.grad()[0]);
    return diff < 1e-4 ? 0 : 1;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "error: %s\n", e.what());
    return 1;
  }
}

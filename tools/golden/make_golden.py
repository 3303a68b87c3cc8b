#!/usr/bin/python3
"""Writes the reference tensors of tests/golden/ with PyTorch (Debian's python3-torch, CPU).

    /usr/bin/python3 tools/golden/make_golden.py [--out tests/golden]

For each op case <case> it writes <case>.<tensor>.npy: the inputs and weights, the output `out`, a
random probe `probe` of the output's shape, and `d<name>` = the gradient of sum(out * probe) with
respect to every input and weight (llm.c's golden-file test, dlib's probe trick). Integer parameters
of the case (stride, padding, groups, ...) go to <case>.params.npy (<i8), in the order documented in
CASES below, so that tests/test_parity.cpp reads them instead of repeating them.

Everything is computed in float64 (torch.set_default_dtype(torch.float64)) and saved as <f8, so the
C++ side can check its double path tightly and its float path against the same numbers. Seeds are
fixed per case and PyTorch runs on one thread, so a rerun writes the same bytes.

It also writes the npy_*.npy files that tests/test_npy.cpp reads: small arrays saved by numpy itself,
including a Fortran-order and a big-endian one, which the reader must reject.
"""
import argparse
import os
import sys
import zlib

import numpy as np
import torch
import torch.nn.functional as F

torch.set_default_dtype(torch.float64)
torch.set_num_threads(1)

OUT = None
written = []

# Case name -> meaning of its params vector (for the README and the C++ test).
CASES = {}


def save(case, name, value):
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    arr = np.array(value, order="C")  # (np.ascontiguousarray would turn a 0-d array into 1-d)
    if arr.dtype.kind == "f":
        arr = arr.astype("<f8")
    elif arr.dtype.kind in "iu":
        arr = arr.astype("<i8")
    path = os.path.join(OUT, f"{case}.{name}.npy")
    np.save(path, arr)
    written.append(path)


def seed_for(case):
    return zlib.crc32(case.encode()) & 0x7FFFFFFF


def leaf(t):
    return t.clone().requires_grad_(True)


def record(case, params, param_doc, inputs, fn):
    """inputs: ordered dict name -> tensor (all get gradients). fn(*leaves) -> output."""
    leaves = {k: leaf(v) for k, v in inputs.items()}
    out = fn(*leaves.values())
    probe = torch.randn(out.shape)
    (out * probe).sum().backward()
    for k, v in leaves.items():
        save(case, k, v)
    save(case, "out", out)
    save(case, "probe", probe)
    for k, v in leaves.items():
        save(case, "d" + k, v.grad)
    save(case, "params", np.array(params, dtype="<i8"))
    CASES[case] = param_doc


def conv3d_case(case, n, ci, co, size, k, stride, pad, bias=True):
    torch.manual_seed(seed_for(case))
    inputs = {"x": torch.randn(n, ci, *size), "w": torch.randn(co, ci, k, k, k) * (1.0 / (ci * k ** 3) ** 0.5)}
    if bias:
        inputs["b"] = torch.randn(co)
        fn = lambda x, w, b: F.conv3d(x, w, b, stride=stride, padding=pad)
    else:
        fn = lambda x, w: F.conv3d(x, w, None, stride=stride, padding=pad)
    record(case, [stride, pad, int(bias)], "stride, padding, has_bias", inputs, fn)


def conv_transpose3d_case(case, n, ci, co, size, k, stride, pad, out_pad):
    torch.manual_seed(seed_for(case))
    inputs = {"x": torch.randn(n, ci, *size), "w": torch.randn(ci, co, k, k, k) * (1.0 / (ci * k ** 3) ** 0.5),
              "b": torch.randn(co)}
    fn = lambda x, w, b: F.conv_transpose3d(x, w, b, stride=stride, padding=pad, output_padding=out_pad)
    record(case, [stride, pad, out_pad], "stride, padding, output_padding", inputs, fn)


def group_norm_case(case, n, c, size, groups):
    torch.manual_seed(seed_for(case))
    # A non-zero mean and non-unit scale per channel, so the normalisation has something to remove.
    x = torch.randn(n, c, *size) * 1.7 + torch.linspace(-2, 3, c).view(1, c, 1, 1, 1)
    inputs = {"x": x, "gamma": 1 + 0.5 * torch.randn(c), "beta": 0.5 * torch.randn(c)}
    fn = lambda x, g, b: F.group_norm(x, groups, g, b, eps=1e-5)
    record(case, [groups], "groups (eps = 1e-5)", inputs, fn)


def upsample_case(case, shape):
    torch.manual_seed(seed_for(case))
    fn = lambda x: F.interpolate(x, scale_factor=2, mode="trilinear", align_corners=False)
    record(case, [2], "scale factor", {"x": torch.randn(*shape)}, fn)


def gru_case(case, b, i, h):
    torch.manual_seed(seed_for(case))
    cell = torch.nn.GRUCell(i, h)  # PyTorch's own init and layout: gates (r, z, n) stacked on rows
    inputs = {"x": torch.randn(b, i), "h": torch.randn(b, h), "w_ih": cell.weight_ih.data, "w_hh": cell.weight_hh.data,
              "b_ih": cell.bias_ih.data, "b_hh": cell.bias_hh.data}
    fn = lambda x, hh, w_ih, w_hh, b_ih, b_hh: torch._VF.gru_cell(x, hh, w_ih, w_hh, b_ih, b_hh)
    # Cross-check the functional form against the module itself.
    with torch.no_grad():
        ref = cell(inputs["x"], inputs["h"])
        assert torch.allclose(ref, fn(*inputs.values()), atol=1e-14), "gru_cell mismatch with nn.GRUCell"
    record(case, [b, i, h], "batch, input, hidden", inputs, fn)


def linear_case(case, b, i, o):
    torch.manual_seed(seed_for(case))
    inputs = {"x": torch.randn(b, i), "w": torch.randn(o, i) * (1.0 / i ** 0.5), "b": torch.randn(o)}
    record(case, [b, i, o], "batch, in, out", inputs, lambda x, w, b: F.linear(x, w, b))


def bce_cases():
    case = "bce"
    torch.manual_seed(seed_for(case))
    shape = (3, 2, 5)
    pred = torch.rand(*shape) * 0.96 + 0.02
    target = torch.rand(*shape)
    hard = torch.rand(*shape) < 0.6
    target = torch.where(hard, (target > 0.5).double(), target)  # mostly 0/1, some soft targets
    record(case, [pred.numel()], "numel (reduction = mean)", {"pred": pred, "target": target},
           lambda p, t: F.binary_cross_entropy(p, t))

    # Predictions exactly 0 and 1 against 0/1 targets: PyTorch clamps each log at -100, so a confident
    # miss costs 100 and a confident hit costs 0. Its backward divides by max(p (1 - p), 1e-12), which
    # gives 0 at a hit and +-1e12 / numel at a miss; only pred's gradient is recorded (the target's is inf).
    case = "bce_edges"
    torch.manual_seed(seed_for(case))
    pred = torch.tensor([0.0, 0.0, 1.0, 1.0, 0.25, 0.5, 0.9, 1e-30])
    target = torch.tensor([0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0, 1.0])
    save(case, "target", target)
    record(case, [pred.numel()], "numel (reduction = mean); pred only has a gradient", {"pred": pred},
           lambda p: F.binary_cross_entropy(p, target))


def npy_format_files():
    def s(name, arr):
        path = os.path.join(OUT, name)
        np.save(path, arr)
        written.append(path)

    s("npy_f4_2x3x4.npy", (np.arange(24, dtype=np.float32) * 0.5 - 3).reshape(2, 3, 4))
    s("npy_f8_5.npy", np.linspace(-1, 1, 5))
    s("npy_i8_scalar.npy", np.array(-7, dtype=np.int64))
    s("npy_i4_2x2.npy", np.array([[1, -2], [2147483647, -2147483648]], dtype=np.int32))
    s("npy_b1_2x3.npy", np.array([[True, False, False], [True, True, False]]))
    s("npy_u1_4.npy", np.array([0, 1, 128, 255], dtype=np.uint8))
    s("npy_f8_fortran_2x3.npy", np.asfortranarray(np.arange(6, dtype=np.float64).reshape(2, 3)))
    s("npy_f4_bigendian_3.npy", np.array([1, 2, 3], dtype=">f4"))


def main():
    global OUT
    here = os.path.dirname(os.path.abspath(__file__))
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=os.path.normpath(os.path.join(here, "..", "..", "tests", "golden")))
    args = ap.parse_args()
    OUT = args.out
    os.makedirs(OUT, exist_ok=True)

    odd = (5, 6, 7)
    conv3d_case("conv3d_k3_p1_s1", 2, 3, 4, odd, k=3, stride=1, pad=1)
    conv3d_case("conv3d_k2_p0_s2", 2, 3, 4, odd, k=2, stride=2, pad=0)
    conv3d_case("conv3d_k5_p2_s1", 2, 3, 4, odd, k=5, stride=1, pad=2)
    conv3d_case("conv3d_k3_p1_s2", 2, 3, 4, odd, k=3, stride=2, pad=1)
    conv3d_case("conv3d_k3_p0_s1_nobias", 2, 3, 4, odd, k=3, stride=1, pad=0, bias=False)

    conv_transpose3d_case("conv_transpose3d_k2_s2", 2, 3, 4, (3, 4, 5), k=2, stride=2, pad=0, out_pad=0)
    conv_transpose3d_case("conv_transpose3d_k3_s2_p1_op1", 2, 3, 4, (3, 4, 5), k=3, stride=2, pad=1, out_pad=1)

    group_norm_case("group_norm_g2", 2, 6, (3, 4, 5), groups=2)
    group_norm_case("group_norm_gC", 2, 6, (3, 4, 5), groups=6)

    upsample_case("upsample_trilinear2x", (2, 3, 3, 4, 5))
    upsample_case("upsample_trilinear2x_thin", (1, 2, 1, 2, 3))  # a 1-sized axis: both taps clamp

    gru_case("gru_cell", 3, 5, 7)
    linear_case("linear", 3, 5, 4)
    bce_cases()
    npy_format_files()

    total = sum(os.path.getsize(p) for p in written)
    print(f"wrote {len(written)} files, {total / 1024:.1f} KiB, to {OUT}")
    for case, doc in CASES.items():
        print(f"  {case}: params = [{doc}]")
    if total > 1024 * 1024:
        print("warning: goldens exceed 1 MiB", file=sys.stderr)


if __name__ == "__main__":
    main()

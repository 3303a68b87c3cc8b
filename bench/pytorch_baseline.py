#!/usr/bin/python3
"""PyTorch's times for the cases of bench/cases.json, measured at its best on this machine.

    LD_PRELOAD="/usr/lib/x86_64-linux-gnu/libjemalloc.so.2 /usr/lib/x86_64-linux-gnu/openblas-openmp/libblas.so.3" \\
    MALLOC_CONF=dirty_decay_ms:-1,muzzy_decay_ms:-1 /usr/bin/python3 bench/pytorch_baseline.py --threads 2 --out torch.json

(bench/run.sh does exactly this.) Writes {case name: {"fwd_ms": ..., "fwdbwd_ms": ...}} to --out, which
marionette_bench --torch reads to print speed ratios beside its own numbers.

What "at its best" means here (shared/PERF.md section 2): torch.set_num_threads(N) (Debian's default is
one thread), OpenBLAS rather than the reference BLAS (GRU and linear are 20-30x slower on netlib), jemalloc
preloaded (glibc malloc makes big tensors 8-60x slower through page faults) and told to keep freed memory
(MALLOC_CONF=dirty_decay_ms:-1,muzzy_decay_ms:-1: by default Debian's jemalloc purges every free of 8 MiB or
more at once, which costs the same page faults), NCDHW layout. The script sets the threads itself and
prints which BLAS and allocator (with MALLOC_CONF) it actually got.

Timing (the same rule as bench_common.hpp's time_ms): 2 warm-up calls, then at least 5 timed calls and
more until ~0.3 s has been spent (at most 200), median. "fwd" is the forward with autograd recording
(inputs and weights require grad, as in training and as marionette's runners measure it; --fwd-no-grad
times it under torch.no_grad() instead); "fwdbwd" is that forward plus the backward of sum(out * R) for
a fixed random R, i.e. torch.autograd.grad(out, inputs + weights, grad_outputs=R), for every input and
weight (no .grad accumulation, so no zeroing between calls).
"""
import argparse
import gc
import json
import os
import statistics
import sys
import tempfile
import time

import torch
import torch.nn.functional as F

HERE = os.path.dirname(os.path.abspath(__file__))


# ---- environment ---------------------------------------------------------------------------------
def mapped_libraries():
    try:
        with open("/proc/self/maps") as f:
            return sorted({line.split()[-1] for line in f if "/" in line.split()[-1]})
    except OSError:
        return []


def describe_blas():
    """Which BLAS library the process has mapped, after a float32 GEMM has forced it to load."""
    a = torch.randn(64, 64)
    (a @ a).sum().item()
    libs = [p for p in mapped_libraries() if "blas" in os.path.basename(p).lower()]
    if not libs:
        return "none mapped (torch uses its own GEMM)", False
    real = sorted({os.path.realpath(p) for p in libs})
    is_openblas = any("openblas" in p.lower() for p in real)
    kind = "OpenBLAS" if is_openblas else "reference (netlib) BLAS: GRU/linear will be 20-30x slow"
    return f"{kind} ({', '.join(real)})", is_openblas


def describe_allocator():
    """(description, at_its_best). Debian's jemalloc 5.3 by default purges freed extents of 8 MiB and
    more at once (its oversize arena has no decay), so every large tensor pays its page faults again;
    MALLOC_CONF=dirty_decay_ms:-1,muzzy_decay_ms:-1 (bench/run.sh sets it) keeps them, which makes a
    64 MiB elementwise op ~30x faster here. glibc malloc has the same problem above its 32 MiB mmap cap."""
    jemalloc = [p for p in mapped_libraries() if "jemalloc" in os.path.basename(p)]
    conf = os.environ.get("MALLOC_CONF", "")
    if not jemalloc:
        return "glibc malloc (NOT jemalloc: big tensors pay page faults; launch through bench/run.sh)", False
    keeps = "dirty_decay_ms:-1" in conf
    note = "" if keeps else "; large frees are purged at once: set MALLOC_CONF=dirty_decay_ms:-1,muzzy_decay_ms:-1"
    return f"jemalloc ({jemalloc[0]}, MALLOC_CONF='{conf}'{note})", keeps


# ---- timing --------------------------------------------------------------------------------------
def time_ms(fn, warmup=2, min_reps=5, budget_ms=300.0, max_reps=200):
    for _ in range(warmup):
        fn()
    times, spent = [], 0.0
    while len(times) < min_reps or (spent < budget_ms and len(times) < max_reps):
        t0 = time.perf_counter()
        fn()
        d = (time.perf_counter() - t0) * 1e3
        times.append(d)
        spent += d
    return statistics.median(times)


def make_bench(forward, inputs, params, fwd_no_grad=False):
    """forward() -> tensor or tuple of tensors. Returns (fwd_fn, fwdbwd_fn)."""
    with torch.no_grad():
        outs = forward()
    outs = outs if isinstance(outs, tuple) else (outs,)
    probes = [torch.randn_like(o) for o in outs]
    wrt = list(inputs) + list(params)

    def fwd():
        if fwd_no_grad:
            with torch.no_grad():
                forward()
        else:
            forward()

    def fwdbwd():
        o = forward()
        o = o if isinstance(o, tuple) else (o,)
        torch.autograd.grad(o, wrt, grad_outputs=probes)

    return fwd, fwdbwd


def rand_input(*shape):
    return torch.randn(*shape, dtype=torch.float32).requires_grad_(True)


# ---- the ops, one builder per "op" of cases.json; each returns (forward, inputs, params, fwd_flop) ----
def build_conv3d(c):
    n, s = c["batch"], c["size"]
    conv = torch.nn.Conv3d(c["cin"], c["cout"], c["k"], stride=c["stride"], padding=c["pad"], bias=True)
    x = rand_input(n, c["cin"], s, s, s)
    o = (s + 2 * c["pad"] - c["k"]) // c["stride"] + 1
    flop = 2.0 * c["cin"] * c["cout"] * c["k"] ** 3 * n * o ** 3
    return (lambda: conv(x)), [x], list(conv.parameters()), flop


def build_conv_transpose3d(c):
    n, s = c["batch"], c["size"]
    conv = torch.nn.ConvTranspose3d(c["cin"], c["cout"], c["k"], stride=c["stride"], padding=c.get("pad", 0),
                                    output_padding=c.get("output_padding", 0), bias=True)
    x = rand_input(n, c["cin"], s, s, s)
    flop = 2.0 * c["cin"] * c["cout"] * c["k"] ** 3 * n * s ** 3
    return (lambda: conv(x)), [x], list(conv.parameters()), flop


def build_group_norm(c):
    n, s = c["batch"], c["size"]
    gn = torch.nn.GroupNorm(c["groups"], c["channels"], affine=True)
    with torch.no_grad():  # not the identity init, as after training
        gn.weight.uniform_(0.5, 1.5)
        gn.bias.uniform_(-0.5, 0.5)
    x = rand_input(n, c["channels"], s, s, s)
    return (lambda: gn(x)), [x], list(gn.parameters()), 0.0


def build_upsample_trilinear2x(c):
    n, s = c["batch"], c["size"]
    x = rand_input(n, c["channels"], s, s, s)
    return (lambda: F.interpolate(x, scale_factor=2, mode="trilinear", align_corners=False)), [x], [], 0.0


def build_gru_cell(c):
    cell = torch.nn.GRUCell(c["input"], c["hidden"])
    x, h = rand_input(c["batch"], c["input"]), rand_input(c["batch"], c["hidden"])
    flop = 2.0 * c["batch"] * 3 * c["hidden"] * (c["input"] + c["hidden"])
    return (lambda: cell(x, h)), [x, h], list(cell.parameters()), flop


def build_gaussian_render(c):
    # Spec 2.4, separable: out[n,k,i,j,l] = alpha[n,k] gx[n,k,i] gy[n,k,j] gz[n,k,l], with
    # g_d = exp(-(x - mu_d)^2 / (2 sigma^2)) on x = linspace(-1, 1, g); mu component 0 pairs with dim D,
    # as in marionette's ops/gaussian.hpp.
    n, k, g, sigma = c["batch"], c["k"], c["g"], c["sigma"]
    mu = (torch.rand(n, k, 3) * 1.6 - 0.8).requires_grad_(True)
    alpha = (torch.rand(n, k) * 0.8 + 0.2).requires_grad_(True)
    xs = torch.linspace(-1, 1, g)
    inv = 1.0 / (2 * sigma * sigma)

    def forward():
        e = torch.exp(-(xs.view(1, 1, 1, g) - mu.unsqueeze(-1)) ** 2 * inv)  # (N, K, 3, g)
        # (alpha gx) (N,K,g) times the outer product gy gz (N,K,g,g): of the orders tried this is the
        # fastest here, forward and backward (the reductions of the broadcast backward run over
        # contiguous g*g planes instead of 16-float rows).
        ax = alpha.unsqueeze(-1) * e[:, :, 0]
        yz = e[:, :, 1].unsqueeze(-1) * e[:, :, 2].unsqueeze(-2)
        return ax[:, :, :, None, None] * yz[:, :, None, :, :]

    return forward, [mu, alpha], [], 0.0


def build_heatmap_readout(c):
    # Spec 2.3: w_d(i) = sum over the other two axes of (m + 1e-6), normalised over i;
    # mu_d = sum_i w_d(i) x_i with x = linspace(-1, 1, g); intensity = mean of m over the g^3 cells.
    n, k, g = c["batch"], c["k"], c["g"]
    m = torch.rand(n, k, g, g, g).requires_grad_(True)
    xs = torch.linspace(-1, 1, g)

    def forward():
        me = m + 1e-6
        mus = []
        for other in ((3, 4), (2, 4), (2, 3)):
            w = me.sum(dim=other)  # (N, K, g)
            w = w / w.sum(dim=-1, keepdim=True)
            mus.append((w * xs).sum(dim=-1))
        return torch.stack(mus, dim=-1), m.mean(dim=(2, 3, 4))  # (N, K, 3), (N, K)

    return forward, [m], [], 0.0


def build_sparse_conv3d(c):
    # marionette's sparse conv against PyTorch's dense conv on the same grid (submanifold k: padding
    # (k-1)/2; k2 s2: no padding); FLOPs are the dense op's.
    stride = c.get("stride", 1)
    return build_conv3d(dict(c, stride=stride, pad=(c["k"] - 1) // 2 if stride == 1 else 0))


def build_sparse_conv_transpose3d(c):
    # k2 s2 transposed conv from size/2 onto size, dense
    return build_conv_transpose3d(dict(c, size=c["size"] // 2, stride=2, pad=0))


BUILDERS = {
    "conv3d": build_conv3d,
    "conv_transpose3d": build_conv_transpose3d,
    "group_norm": build_group_norm,
    "upsample_trilinear2x": build_upsample_trilinear2x,
    "gru_cell": build_gru_cell,
    "gaussian_render": build_gaussian_render,
    "heatmap_readout": build_heatmap_readout,
    "sparse_conv3d": build_sparse_conv3d,
    "sparse_conv_transpose3d": build_sparse_conv_transpose3d,
}


def write_json_atomically(path, obj):
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".torch_baseline.", dir=d)
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser(
        description="Times the cases of bench/cases.json in PyTorch (float32, NCDHW), forward and forward+backward.",
        epilog="Launch through bench/run.sh, which preloads jemalloc and OpenBLAS.")
    ap.add_argument("--cases", default=os.path.join(HERE, "cases.json"), help="cases file (default: %(default)s)")
    ap.add_argument("--out", required=True, help="JSON to write: {case name: {fwd_ms, fwdbwd_ms}}")
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default: %(default)s)")
    ap.add_argument("--only", default="", help="only cases whose name contains this substring")
    ap.add_argument("--budget-ms", type=float, default=300.0, help="timing budget per measurement (default: 300)")
    ap.add_argument("--no-backward", action="store_true", help="forward only")
    ap.add_argument("--fwd-no-grad", action="store_true", help="time the forward under torch.no_grad()")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    blas, blas_ok = describe_blas()
    alloc, alloc_ok = describe_allocator()
    print(f"pytorch_baseline: torch {torch.__version__}, {torch.get_num_threads()} threads "
          f"(OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}), oneDNN "
          f"{'on' if torch.backends.mkldnn.is_available() else 'off'}, float32, NCDHW, forward "
          f"{'under no_grad' if args.fwd_no_grad else 'with autograd recording'}")
    print(f"  BLAS:      {blas}")
    print(f"  allocator: {alloc}")
    try:
        with open("/proc/loadavg") as f:
            load = float(f.read().split()[0])
        busy = load > 0.5 * (os.cpu_count() or 1)
        print(f"  load:      {load:.2f} on {os.cpu_count()} CPUs" + (" (busy: timings will be noisy)" if busy else ""))
    except OSError:
        pass
    if not (blas_ok and alloc_ok):
        print("  warning: not PyTorch at its best (see shared/PERF.md section 2); use bench/run.sh", file=sys.stderr)

    with open(args.cases) as f:
        cases = json.load(f)
    results = {}
    print(f"{'case':<44} {'fwd ms':>9} {'GFLOP/s':>8} {'f+b ms':>9} {'GFLOP/s':>8}")
    for c in cases:
        name, op = c["name"], c["op"]
        if args.only and args.only not in name:
            continue
        if op not in BUILDERS:
            print(f"{name:<44} (no PyTorch builder for op '{op}')")
            continue
        forward, inputs, params, flop = BUILDERS[op](c)
        fwd, fwdbwd = make_bench(forward, inputs, params, args.fwd_no_grad)
        fwd_ms = time_ms(fwd, budget_ms=args.budget_ms)
        fb_ms = 0.0 if args.no_backward else time_ms(fwdbwd, budget_ms=args.budget_ms)
        results[name] = {"fwd_ms": round(fwd_ms, 4), "fwdbwd_ms": round(fb_ms, 4)}
        gf = f"{flop / (fwd_ms * 1e6):8.1f}" if flop else f"{'':8}"
        gfb = f"{3 * flop / (fb_ms * 1e6):8.1f}" if flop and fb_ms else f"{'':8}"
        print(f"{name:<44} {fwd_ms:9.3f} {gf} {fb_ms:9.3f} {gfb}", flush=True)
        write_json_atomically(args.out, results)  # after every case, so an interrupted run keeps its numbers
        del forward, inputs, params, fwd, fwdbwd
        gc.collect()
    write_json_atomically(args.out, results)
    print(f"wrote {len(results)} cases to {args.out}")


if __name__ == "__main__":
    main()

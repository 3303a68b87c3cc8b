#!/usr/bin/python3
"""PyTorch's time and memory for one stage-1 training step (issue 4), on the stage1_step cases of bench/cases.json,
beside marionette's bench/bench_stage1.cpp.

    /usr/bin/python3 bench/pytorch_stage1.py [--threads 2] [--out torch_stage1.json] [--only SUBSTR]

Like bench/pytorch_vrnn.py, the script re-executes itself once with jemalloc and OpenBLAS preloaded and MALLOC_CONF
set (as bench/run.sh does for bench/pytorch_baseline.py) unless they are already there, sets torch.set_num_threads,
and prints which BLAS and allocator it got. --out writes {case name: {fwd_ms, fwdbwd_ms, peak_mb, params}}, which
marionette_bench --torch prints beside its own numbers.

The model is written here from the spec (shared/spec/neural_marionette.md sections 2, 3, 6), float32, NCDHW, with
the same sizes as model/keypoint_detector.hpp's DetectorConfig::paper() and ::fast():
  Basic / Pool / Res (no activation after the add) / Up blocks with GroupNorm(max(1, C/16)) and LeakyReLU 0.01;
  the depth-3 hourglass at G/4 (inner widths 32/48/72 paper, 8/12/18 fast); the per-frame encoder f_feat(W) and
  the temporal-mean encoder f_feat(Wc) (W = 128 / Wc = 256 paper, 32 / 64 fast) with CoordConv channels; the
  1x1 heat heads, the 2->1 softplus fusion, the per-axis marginal read-out of m + 1e-6, the intensity
  normalization by the per-frame max; the separable Gaussian render (std sigma_g / g); the decoder
  [g_t, c_1, g_1, CoordConv] -> 1x1 -> trilinear x2 -> 2 convs -> trilinear x2 -> 2 convs -> 1x1 ->
  sigmoid(10 (tanh(o) + v_1 - 0.5)); the affinity (N = 2, ones-init, row softmax, zero diagonal, max over n).
Losses (spec 3.2, 6.1, preset aist): 100 BCE (PyTorch's, log clamped at -100) + 5 L_sparse + 0.1 L_sep +
10 L_vol (chamfer over the occupied voxel centres, squared) + 0.001 L_local + 1 L_time + 0.01 L_complex +
1 L_traj; the fast configuration adds marionette's reverse volume term (each keypoint to its nearest occupied
voxel, weight 1; docs/DESIGN.md), as train_stage1 does for it. Adam, lr 4e-4. Init as spec 2.6 (fast: fusion
a = b = 1, heat heads std 0.3).

PyTorch has no sparse convolution here, so a case with encoder "sparse" gets the dense replica's numbers (as
pytorch_baseline.py gives the sparse conv cases PyTorch's dense conv on the same grid); the replica runs once per
configuration.

Input: B clips of T frames of a procedural walking humanoid (capsules, 20,000 surface points per frame),
normalized per clip (spec 1.4) and voxelized (spec 1.5); marionette's side uses data/synth.hpp's humanoid. Only
L_vol's cost depends on the content (the number of occupied voxels, printed by both sides); dense convolutions do
not.

Timing: warm-up steps, then the median of `reps` timed steps (the case's "warmup" and "reps", the same as
marionette's side; pytorch_baseline.time_ms). "fwd" = forward + losses with autograd recording; "fwdbwd" = the whole
step (zero_grad, forward, losses, backward, Adam).
Memory ("peak_mb"): each case runs in a fresh child process; peak_mb = the process's peak resident set during the
timed steps (VmHWM, reset through /proc/self/clear_refs after the warm-up steps) minus its resident set before the
case built its data and model (VmRSS after import torch). This is what bench_stage1.cpp measures for marionette,
and includes what jemalloc keeps between steps (MALLOC_CONF keeps freed memory, which is what makes PyTorch fast
here). torch's profiler is not used (its CPU memory view counts allocations, not resident memory).
"""
import argparse
import gc
import json
import math
import os
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
JEMALLOC = "/usr/lib/x86_64-linux-gnu/libjemalloc.so.2"
OPENBLAS = "/usr/lib/x86_64-linux-gnu/openblas-openmp/libblas.so.3"


def reexec_at_its_best():
    """Preload jemalloc + OpenBLAS and keep freed memory, as bench/run.sh does (shared/PERF.md section 2)."""
    if os.environ.get("MARIONETTE_STAGE1_REEXEC"):
        return
    preload = [p for p in (JEMALLOC, OPENBLAS) if os.path.exists(p)]
    env = dict(os.environ)
    env["MARIONETTE_STAGE1_REEXEC"] = "1"
    have = env.get("LD_PRELOAD", "")
    env["LD_PRELOAD"] = " ".join([p for p in preload if p not in have] + ([have] if have else []))
    env.setdefault("MALLOC_CONF", "dirty_decay_ms:-1,muzzy_decay_ms:-1")
    os.execve(sys.executable, [sys.executable] + sys.argv, env)


reexec_at_its_best()

import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402

sys.path.insert(0, HERE)
from pytorch_baseline import describe_allocator, describe_blas, time_ms, write_json_atomically  # noqa: E402


# ---- memory --------------------------------------------------------------------------------------
def status_kb(key):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    return -1


def reset_hwm():
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


# ---- configurations (model/keypoint_detector.hpp DetectorConfig::paper() / ::fast()) -------------
CONFIGS = {
    "paper": dict(grid=64, width=128, context_width=256, hg=(32, 48, 72), dec=(128, 64, 32), fusion_init=0.0,
                  heat_init_std=0.02, vol_reverse=0.0),
    "fast": dict(grid=32, width=32, context_width=64, hg=(8, 12, 18), dec=(32, 16, 8), fusion_init=1.0,
                 heat_init_std=0.3, vol_reverse=1.0),
}
BLOCK_STD, HEAD_STD = 1e-3, 0.02  # spec 2.6


def gn(c):
    return nn.GroupNorm(max(1, c // 16), c)


def init_normal(conv, std):
    nn.init.normal_(conv.weight, 0.0, std)
    nn.init.zeros_(conv.bias)


def lrelu(x):
    return F.leaky_relu(x, 0.01)


class Basic(nn.Module):
    def __init__(self, ci, co, k):
        super().__init__()
        self.conv, self.gn = nn.Conv3d(ci, co, k, 1, (k - 1) // 2), gn(co)
        init_normal(self.conv, BLOCK_STD)

    def forward(self, x):
        return lrelu(self.gn(self.conv(x)))


class Pool(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.conv, self.gn = nn.Conv3d(c, c, 2, 2, 0), gn(c)
        init_normal(self.conv, BLOCK_STD)

    def forward(self, x):
        return lrelu(self.gn(self.conv(x)))


class Res(nn.Module):
    def __init__(self, ci, co):
        super().__init__()
        self.conv1, self.gn1 = nn.Conv3d(ci, co, 3, 1, 1), gn(co)
        self.conv2, self.gn2 = nn.Conv3d(co, co, 3, 1, 1), gn(co)
        init_normal(self.conv1, BLOCK_STD)
        init_normal(self.conv2, BLOCK_STD)
        self.skip = None
        if ci != co:
            self.skip = nn.Sequential(nn.Conv3d(ci, co, 1), gn(co))
            init_normal(self.skip[0], BLOCK_STD)

    def forward(self, x):
        branch = self.gn2(self.conv2(lrelu(self.gn1(self.conv1(x)))))
        return branch + (self.skip(x) if self.skip is not None else x)  # no activation after the add (spec 9.5)


class Up(nn.Module):
    def __init__(self, ci, co):
        super().__init__()
        self.conv, self.gn = nn.ConvTranspose3d(ci, co, 2, 2, 0), gn(co)
        init_normal(self.conv, BLOCK_STD)

    def forward(self, x):
        return lrelu(self.gn(self.conv(x)))


class Hourglass(nn.Module):
    def __init__(self, ci, co, w):
        super().__init__()
        w0, w1, w2 = w
        self.s1, self.p1, self.r1a, self.s2 = Res(ci, co), Pool(ci), Res(ci, w0), Res(w0, w0)
        self.p2, self.r2a, self.s3 = Pool(w0), Res(w0, w1), Res(w1, w1)
        self.p3, self.r3a, self.r3b, self.u3 = Pool(w1), Res(w1, w2), Res(w2, w2), Up(w2, w1)
        self.r2b, self.u2, self.r1b, self.u1 = Res(w1, w1), Up(w1, w0), Res(w0, w0), Up(w0, co)

    def forward(self, x):
        a1 = self.s1(x)
        y = self.r1a(self.p1(x))
        a2 = self.s2(y)
        y = self.r2a(self.p2(y))
        a3 = self.s3(y)
        y = self.r3a(self.p3(y))
        y = self.u3(self.r3b(y)) + a3
        y = self.u2(self.r2b(y)) + a2
        return self.u1(self.r1b(y)) + a1


def coord_channels(s):
    """(1, 3, s, s, s): channel d holds the linspace(-1, 1, s) coordinate of axis d."""
    lin = torch.linspace(-1, 1, s)
    gx, gy, gz = torch.meshgrid(lin, lin, lin, indexing="ij")
    return torch.stack([gx, gy, gz])[None]


class Encoder(nn.Module):
    """f_feat(W), spec 2.2: [vox, CoordConv] -> Basic k5 -> Pool -> Res -> Pool -> HG -> Res, (N, W, G/4^3)."""

    def __init__(self, W, G, hg):
        super().__init__()
        self.b1, self.p1, self.r1, self.p2 = Basic(4, W // 4, 5), Pool(W // 4), Res(W // 4, W // 2), Pool(W // 2)
        self.hg, self.r2 = Hourglass(W // 2, W // 2, hg), Res(W // 2, W)
        self.register_buffer("coords", coord_channels(G), persistent=False)

    def forward(self, vox):
        x = torch.cat([vox, self.coords.expand(vox.shape[0], -1, -1, -1, -1)], 1)
        return self.r2(self.hg(self.p2(self.r1(self.p1(self.b1(x))))))


class Detector(nn.Module):
    def __init__(self, cfg, K, sigma_g=1.5):
        super().__init__()
        G, W, Wc = cfg["grid"], cfg["width"], cfg["context_width"]
        a, m, o = cfg["dec"]
        self.G, self.g, self.K = G, G // 4, K
        self.sigma = sigma_g / (G // 4)
        self.enc, self.ctx_enc = Encoder(W, G, cfg["hg"]), Encoder(Wc, G, cfg["hg"])
        self.heat, self.ctx_heat, self.fuse = nn.Conv3d(W, K, 1), nn.Conv3d(Wc, K, 1), nn.Conv3d(2, 1, 1)
        self.adjust = nn.Conv3d(W + 2 * K + 3, a, 1)
        self.c2a, self.g2a, self.c2b, self.g2b = nn.Conv3d(a, m, 3, 1, 1), gn(m), nn.Conv3d(m, m, 3, 1, 1), gn(m)
        self.c4a, self.g4a, self.c4b, self.g4b = nn.Conv3d(m, o, 3, 1, 1), gn(o), nn.Conv3d(o, o, 3, 1, 1), gn(o)
        self.out = nn.Conv3d(o, 1, 1)
        for c in (self.heat, self.ctx_heat, self.fuse, self.adjust, self.c2a, self.c2b, self.c4a, self.c4b, self.out):
            init_normal(c, HEAD_STD)
        if cfg["fusion_init"] > 0:
            nn.init.constant_(self.fuse.weight, cfg["fusion_init"])
        if cfg["heat_init_std"] != HEAD_STD:
            nn.init.normal_(self.heat.weight, 0.0, cfg["heat_init_std"])
            nn.init.normal_(self.ctx_heat.weight, 0.0, cfg["heat_init_std"])
        self.register_buffer("lin", torch.linspace(-1, 1, self.g), persistent=False)
        self.register_buffer("coords_g", coord_channels(self.g), persistent=False)

    def forward(self, vox):
        B, T = vox.shape[:2]
        N, G, g, K = B * T, self.G, self.g, self.K
        frames = vox.reshape(N, 1, G, G, G)
        clip_of = torch.arange(N) // T
        first_of = clip_of * T
        # heatmaps (spec 2.3): m = softplus(a h_t + b h_ctx + c)
        c = self.enc(frames)
        h = lrelu(self.heat(c))
        hc = lrelu(self.ctx_heat(self.ctx_enc(vox.mean(1))))[clip_of]
        m = F.softplus(self.fuse(torch.stack([h, hc], 2).reshape(N * K, 2, g, g, g))).reshape(N, K, g, g, g)
        # read-out: marginals of m + 1e-6, expectation over linspace(-1, 1, g); raw intensity = mean of m
        me = m + 1e-6
        mu = torch.stack([(w / w.sum(-1, keepdim=True)) @ self.lin
                          for w in (me.sum((3, 4)), me.sum((2, 4)), me.sum((2, 3)))], -1)  # (N, K, 3)
        raw = m.mean((2, 3, 4))
        alpha = raw / (raw.max(1, keepdim=True).values + 1e-6)
        # separable Gaussian render (spec 2.4)
        gs = torch.exp(-(self.lin - mu[..., None]) ** 2 / (2 * self.sigma ** 2))  # (N, K, 3, g)
        gt = alpha[..., None, None, None] * gs[:, :, 0, :, None, None] * gs[:, :, 1, None, :, None] * gs[:, :, 2, None, None, :]
        # decoder (spec 2.5)
        y = lrelu(self.adjust(torch.cat([gt, c[first_of], gt[first_of], self.coords_g.expand(N, -1, -1, -1, -1)], 1)))
        y = F.interpolate(y, scale_factor=2, mode="trilinear", align_corners=False)
        y = lrelu(self.g2b(self.c2b(lrelu(self.g2a(self.c2a(y))))))
        y = F.interpolate(y, scale_factor=2, mode="trilinear", align_corners=False)
        y = lrelu(self.g4b(self.c4b(lrelu(self.g4a(self.c4a(y))))))
        vhat = torch.sigmoid(10 * (torch.tanh(self.out(y)) + frames[first_of].detach() - 0.5))
        return mu.reshape(B, T, K, 3), raw.reshape(B, T, K), vhat.reshape(B, T, 1, G, G, G)


class Affinity(nn.Module):
    """spec 3.1: P (N, K, K-1) ones; A_n = row softmax with a zero diagonal inserted; A = max_n A_n."""

    def __init__(self, K, N=2):
        super().__init__()
        self.K, self.N = K, N
        self.logits = nn.Parameter(torch.ones(N, K, K - 1))
        zero = K * (K - 1)
        gather = [zero if j == i else i * (K - 1) + (j if j < i else j - 1) for i in range(K) for j in range(K)]
        self.register_buffer("gather", torch.tensor(gather), persistent=False)

    def decomposed(self):
        w = torch.softmax(self.logits, -1).reshape(self.N, -1)
        return torch.cat([w, w.new_zeros(self.N, 1)], 1)[:, self.gather].reshape(self.N, self.K, self.K)


class Stage1(nn.Module):
    def __init__(self, cfg, K):
        super().__init__()
        self.detector, self.affinity = Detector(cfg, K), Affinity(K)


def pairwise_sq(x):
    return (x[..., :, None, :] - x[..., None, :, :]).pow(2).sum(-1)


def pairwise_cos(v):
    return F.cosine_similarity(v[..., :, None, :], v[..., None, :, :], dim=-1, eps=1e-6)


def stage1_loss(model, vox, points, vol_reverse):
    """The total of spec 6.1 with the aist weights (and the fast configuration's reverse volume term)."""
    mu, raw, vhat = model.detector(vox)
    B, T, K, _ = mu.shape
    recon = F.binary_cross_entropy(vhat, vox)
    sparse = raw.mean()
    s = mu - mu.mean(1, keepdim=True)
    D = pairwise_sq(s).mean(1)  # (B, K, K), time mean inside the exponential
    offdiag = 1 - torch.eye(K)
    sep = (torch.exp(-D / (2 * 0.02 ** 2)) * offdiag).sum() / (B * K * (K - 1))
    flat = mu.reshape(B * T, K, 3)
    vol, rev = 0, 0
    for n, P in enumerate(points):
        d = (P[:, None, :] - flat[n][None]).pow(2).sum(-1)  # (M, K)
        vol = vol + d.min(1).values.mean()
        if vol_reverse > 0:
            rev = rev + d.min(0).values.mean()
    vol, rev = vol / len(points), rev / len(points)
    An = model.affinity.decomposed()
    A = An.max(0).values
    l = pairwise_sq(mu)  # (B, T, K, K)
    local = (A * l).mean()
    time_ = (A * (l - l.mean(1, keepdim=True)).abs()).mean()
    cplx = sum(((An[i] * An[j]) ** 2).mean() for i in range(An.shape[0]) for j in range(An.shape[0]) if i != j)
    v = mu[:, 1:] - mu[:, :-1]
    u = v[:, 1:] - v[:, :-1]
    cv = ((1 - pairwise_cos(v)) / 2).mean((0, 1))
    cu = ((1 - pairwise_cos(u)) / 2).mean((0, 1))
    traj = (A * (cv + cu)).mean()
    total = (100 * recon + 5 * sparse + 0.1 * sep + 10 * vol + 0.001 * local + 1 * time_ + 0.01 * cplx + 1 * traj
             + vol_reverse * rev)
    return total


# ---- data: a procedural walking humanoid (capsules, y up, meters, 30 fps) ------------------------
def humanoid_capsules(t):
    """Capsules (a, b, r) of frame t of a walk: torso, head, arms, legs, feet."""
    ph = 2 * math.pi * 0.9 * t / 30.0
    x0 = 1.2 * t / 30.0
    sw, kn = 0.45 * math.sin(ph), 0.5 * max(0.0, math.sin(ph + 1.2))
    kn2 = 0.5 * max(0.0, math.sin(ph + 1.2 + math.pi))
    caps = []
    pelvis, neck = (x0, 0.95, 0.0), (x0, 1.45, 0.0)
    caps.append((pelvis, neck, 0.13))
    caps.append(((x0, 1.60, 0.0), (x0, 1.60, 0.0), 0.1))
    for side, s, kb in ((1, sw, kn), (-1, -sw, kn2)):
        hip = (x0, 0.92, 0.1 * side)
        knee = (x0 + 0.45 * math.sin(s), 0.92 - 0.45 * math.cos(s), 0.1 * side)
        a2 = s - kb
        ankle = (knee[0] + 0.42 * math.sin(a2), knee[1] - 0.42 * math.cos(a2), 0.1 * side)
        toe = (ankle[0] + 0.18, ankle[1] - 0.03, 0.1 * side)
        caps += [(hip, knee, 0.07), (knee, ankle, 0.05), (ankle, toe, 0.04)]
        sh = (x0, 1.42, 0.2 * side)
        elbow = (x0 - 0.3 * math.sin(s), 1.42 - 0.3 * math.cos(s), 0.22 * side)
        wrist = (elbow[0] - 0.27 * math.sin(s) + 0.08, elbow[1] - 0.26, 0.22 * side)
        caps += [(sh, elbow, 0.045), (elbow, wrist, 0.04)]
    return caps


def seg_dist(p, a, b):
    ab = b - a
    t = ((p - a) @ ab / max(float(ab @ ab), 1e-12)).clamp(0, 1) if float(ab @ ab) > 0 else torch.zeros(p.shape[0])
    return (p - (a + t[:, None] * ab)).norm(dim=1)


def sample_surface(caps, n, gen):
    """n points uniform on the outer surface of the union of capsules (points inside another capsule dropped)."""
    caps = [(torch.tensor(a), torch.tensor(b), r) for a, b, r in caps]
    areas = torch.tensor([2 * math.pi * r * float((b - a).norm()) + 4 * math.pi * r * r for a, b, r in caps])
    out, have = [], 0
    while have < n:
        m = 2 * n
        which = torch.multinomial(areas, m, replacement=True, generator=gen)
        pts = torch.empty(m, 3)
        for i, (a, b, r) in enumerate(caps):
            idx = (which == i).nonzero().flatten()
            k = idx.numel()
            if k == 0:
                continue
            L = float((b - a).norm())
            axis = (b - a) / L if L > 0 else torch.tensor([0.0, 1.0, 0.0])
            u = torch.linalg.cross(axis, torch.tensor([0.0, 0.0, 1.0]) if abs(float(axis[2])) < 0.9 else torch.tensor([1.0, 0.0, 0.0]))
            u = u / u.norm()
            v = torch.linalg.cross(axis, u)
            cyl = torch.rand(k, generator=gen) < (2 * math.pi * r * L) / (2 * math.pi * r * L + 4 * math.pi * r * r)
            tt, th = torch.rand(k, generator=gen), torch.rand(k, generator=gen) * 2 * math.pi
            p_cyl = a + tt[:, None] * (b - a) + r * (th.cos()[:, None] * u + th.sin()[:, None] * v)
            d = torch.randn(k, 3, generator=gen)
            d = d / d.norm(dim=1, keepdim=True)
            p_sph = torch.where(((d @ axis) < 0)[:, None], a + r * d, b + r * d)
            pts[idx] = torch.where(cyl[:, None], p_cyl, p_sph)
        keep = torch.ones(m, dtype=torch.bool)
        for i, (a, b, r) in enumerate(caps):
            keep &= ~((seg_dist(pts, a, b) < r - 1e-6) & (which != i))
        out.append(pts[keep])
        have += int(keep.sum())
    return torch.cat(out)[:n]


def humanoid_clips(B, T, G, gen):
    """(B, T, 1, G, G, G) voxels and B*T point sets (occupied voxel centres in the linspace frame, for L_vol)."""
    vox = torch.zeros(B, T, 1, G, G, G)
    points = []
    for b in range(B):
        frames = [sample_surface(humanoid_capsules(b * T + t), 20000, gen) for t in range(T)]
        allp = torch.cat(frames)
        lo, hi = allp.min(0).values, allp.max(0).values
        L = float((hi - lo).max())
        for t, p in enumerate(frames):
            q = 2 * (p - lo) / (L + 1e-5) - 1  # spec 1.4, scale 1
            cell = torch.floor((q + 1) / (2 / G + 1e-5)).long().clamp(0, G - 1)  # spec 1.5
            vox[b, t, 0, cell[:, 0], cell[:, 1], cell[:, 2]] = 1
            idx = vox[b, t, 0].nonzero().float()
            points.append(-1 + 2 * idx / (G - 1))
    return vox, points


# ---- one case, in its own process ----------------------------------------------------------------
def run_case(c, threads):
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = CONFIGS[c["config"]]
    B, T, K, G = c.get("batch", 1), c.get("frames", 10), c.get("k", 24), cfg["grid"]
    warmup, reps = c.get("warmup", 1), c.get("reps", 3)
    gc.collect()
    base_kb = status_kb("VmRSS")
    vox, points = humanoid_clips(B, T, G, torch.Generator().manual_seed(1))
    occ = sum(p.shape[0] for p in points) / len(points) / G ** 3
    model = Stage1(cfg, K)
    params = sum(p.numel() for p in model.parameters())
    adam = torch.optim.Adam(model.parameters(), lr=4e-4)
    last = {}

    def step():
        adam.zero_grad(set_to_none=True)
        loss = stage1_loss(model, vox, points, cfg["vol_reverse"])
        last["loss"] = loss.item()
        loss.backward()
        adam.step()

    def fwd():
        last["loss"] = stage1_loss(model, vox, points, cfg["vol_reverse"]).item()

    for _ in range(warmup):
        step()
    hwm_ok = reset_hwm()
    s_ms = time_ms(step, warmup=0, min_reps=reps)
    peak_kb = status_kb("VmHWM")
    f_ms = time_ms(fwd, warmup=warmup, min_reps=reps)
    peak_mb = (peak_kb - base_kb) / 1024.0 if hwm_ok and base_kb >= 0 and peak_kb >= 0 else 0.0
    return {"fwd_ms": round(f_ms, 3), "fwdbwd_ms": round(s_ms, 3), "peak_mb": round(peak_mb, 1), "params": params,
            "occupancy": occ, "loss": last["loss"]}


def main():
    ap = argparse.ArgumentParser(description="PyTorch time and memory of the stage1_step cases of bench/cases.json")
    ap.add_argument("--cases", default=os.path.join(HERE, "cases.json"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="", help="JSON to write: {case name: {fwd_ms, fwdbwd_ms, peak_mb, params}}")
    ap.add_argument("--only", default="", help="only cases whose name contains this substring")
    ap.add_argument("--child", default="", help=argparse.SUPPRESS)  # one case (JSON) in this process
    args = ap.parse_args()

    if args.child:
        print(json.dumps(run_case(json.loads(args.child), args.threads)), flush=True)
        return

    torch.set_num_threads(args.threads)
    blas, _ = describe_blas()
    alloc, _ = describe_allocator()
    print(f"pytorch_stage1: torch {torch.__version__}, {torch.get_num_threads()} threads, float32, NCDHW, oneDNN "
          f"{'on' if torch.backends.mkldnn.is_available() else 'off'}; one child process per configuration")
    print(f"  BLAS:      {blas}")
    print(f"  allocator: {alloc}")
    try:
        with open("/proc/loadavg") as f:
            print(f"  load:      {f.read().split()[0]} on {os.cpu_count()} CPUs")
    except OSError:
        pass
    with open(args.cases) as f:
        cases = [c for c in json.load(f) if c["op"] == "stage1_step" and args.only in c["name"]]
    results, done = {}, {}
    for c in cases:
        # The replica is dense: one run per (config, B, T, K, warmup, reps), shared by the dense and sparse cases
        # and by the kernel choices of ours ("kernels").
        key = json.dumps({k: v for k, v in c.items() if k not in ("name", "encoder", "kernels")}, sort_keys=True)
        if key not in done:
            p = subprocess.run([sys.executable, os.path.abspath(__file__), "--threads", str(args.threads),
                                "--child", json.dumps(c)], stdout=subprocess.PIPE, text=True, check=True)
            done[key] = json.loads(p.stdout.strip().splitlines()[-1])
            r = done[key]
            print(f"{c['config']:<6} B{c.get('batch', 1)} T{c.get('frames', 10)} K{c.get('k', 24)}: "
                  f"fwd {r['fwd_ms']:10.1f} ms   step (fwd+bwd+Adam) {r['fwdbwd_ms']:10.1f} ms   "
                  f"peak RSS +{r['peak_mb']:.0f} MB   params {r['params']}   occ {100 * r['occupancy']:.2f}%   "
                  f"loss {r['loss']:.4g}", flush=True)
        r = done[key]
        results[c["name"]] = {k: r[k] for k in ("fwd_ms", "fwdbwd_ms", "peak_mb", "params")}
        if c.get("encoder", "dense") != "dense":
            print(f"{c['name']:<44} -> the dense replica's numbers (PyTorch has no sparse convolution here)")
        if args.out:
            write_json_atomically(args.out, results)
    if args.out:
        write_json_atomically(args.out, results)
        print(f"wrote {len(results)} cases to {args.out}")


if __name__ == "__main__":
    main()

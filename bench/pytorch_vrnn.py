#!/usr/bin/python3
"""PyTorch's time for one stage-2 training step of the dynamics module (spec 5) and for one keyframe segment
of interpolation (spec 7), on the vrnn_* cases of bench/cases.json, beside marionette's bench/bench_vrnn.cpp.

    /usr/bin/python3 bench/pytorch_vrnn.py [--threads 2] [--out torch_vrnn.json] [--mode both] [--only SUBSTR]

The script re-executes itself once with jemalloc and OpenBLAS preloaded and MALLOC_CONF set (as bench/run.sh
does for bench/pytorch_baseline.py) unless they are already there, sets torch.set_num_threads, prints which
BLAS and allocator it got, and prints the median times (pytorch_baseline.py's rule: 2 warm-ups, then at least
5 timed calls and more until ~0.3 s, median). --out writes {case name: {fwd_ms, fwdbwd_ms}} in
pytorch_baseline.py's format, so marionette_bench --torch can print ratios.

The model is written here from the spec (float32, the same sizes and layers as model/vrnn.hpp): prior and
posterior MLPs, phi_g, phi_r (6D per joint), FK over a binary tree of K joints, GRUCell(4K + Z, H), the median
bone lengths, best-of-S posterior sampling, recon + 0.003 mean KL. Two ways to do the best-of-S step:
  code    the authors' way: S decodings recorded by autograd, argmin, gather (all S reach the backward pass);
  select  marionette's way: the S candidates decoded under no_grad, the winner decoded again with autograd.
Both give the same loss and gradients; "fwd" is the forward with autograd recording, "fwdbwd" the whole step
(forward, backward, Adam). Interpolation is the spec 7 procedure over frames 0..10 (keyframes 0 and 10) with M
trajectories under no_grad, including the single-row GRU step after a keyframe that marionette uses.
"""
import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
JEMALLOC = "/usr/lib/x86_64-linux-gnu/libjemalloc.so.2"
OPENBLAS = "/usr/lib/x86_64-linux-gnu/openblas-openmp/libblas.so.3"


def reexec_at_its_best():
    """Preload jemalloc + OpenBLAS and keep freed memory, as bench/run.sh does (shared/PERF.md section 2)."""
    if os.environ.get("MARIONETTE_VRNN_REEXEC"):
        return
    preload = [p for p in (JEMALLOC, OPENBLAS) if os.path.exists(p)]
    env = dict(os.environ)
    env["MARIONETTE_VRNN_REEXEC"] = "1"
    env["LD_PRELOAD"] = " ".join(preload + ([env["LD_PRELOAD"]] if env.get("LD_PRELOAD") else []))
    env.setdefault("MALLOC_CONF", "dirty_decay_ms:-1,muzzy_decay_ms:-1")
    os.execve(sys.executable, [sys.executable] + sys.argv, env)


reexec_at_its_best()

import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402

sys.path.insert(0, HERE)
from pytorch_baseline import describe_allocator, describe_blas, time_ms, write_json_atomically  # noqa: E402


def mlp(i, o, mid=128):
    return nn.Sequential(nn.Linear(i, mid), nn.LeakyReLU(), nn.Linear(mid, o))


def rot6d(x):
    """(..., 6) -> (..., 3, 3) with columns x = a/|a|, z = (x × b)/|x × b|, y = z × x (norm eps 1e-10)."""
    a, b = x[..., :3], x[..., 3:]
    e1 = a / (a.norm(dim=-1, keepdim=True) + 1e-10)
    w = torch.cross(e1, b, dim=-1)
    e3 = w / (w.norm(dim=-1, keepdim=True) + 1e-10)
    e2 = torch.cross(e3, e1, dim=-1)
    return torch.stack([e1, e2, e3], dim=-1)


class Dynamics(nn.Module):
    def __init__(self, K, H, Z, parents):
        super().__init__()
        self.K, self.H, self.Z, self.parents = K, H, Z, parents
        self.post = mlp(H + 4 * K, 2 * Z)
        self.prior = mlp(H, 2 * Z)
        self.glob = mlp(H + Z, 3 + K)
        self.rot = mlp(H + Z, 6 * K)
        self.gru = nn.GRUCell(4 * K + Z, H)
        self.h0 = nn.Parameter(torch.randn(1, H))
        self.register_buffer("offset_param", torch.randn(K, 3))

    @staticmethod
    def split(p):
        m, s = torch.chunk(p, 2, dim=-1)
        return m, F.softplus(s) + 1e-4

    def offsets(self, kp):
        """kp (B, T, K, 4) -> d (B, K, 3): direction o/|o| times the lower temporal median bone length."""
        pos = kp[..., :3]
        par = torch.tensor([max(p, 0) for p in self.parents])
        length = (pos - pos[:, :, par]).norm(dim=-1).median(dim=1).values  # (B, K); root: 0
        o = self.offset_param / (self.offset_param.norm(dim=-1, keepdim=True) + 1e-10)
        return (o[None] * length[..., None]).detach()

    def decode(self, h, z, d):
        hz = torch.cat([h, z], dim=-1)
        g = torch.tanh(self.glob(hz))
        root, alpha = g[:, :3], (g[:, 3:] + 1) * 0.5
        R_local = rot6d(self.rot(hz).view(-1, self.K, 6))
        R = [None] * self.K
        pos = [None] * self.K
        for k in range(self.K):  # the binary tree is in FK order
            p = self.parents[k]
            if p < 0:
                R[k], pos[k] = R_local[:, k], root
            else:
                R[k] = torch.bmm(R[p], R_local[:, k])
                pos[k] = pos[p] + torch.bmm(R[k], d[:, k, :, None]).squeeze(-1)
        x = torch.cat([torch.stack(pos, dim=1), alpha[..., None]], dim=-1)
        return x.reshape(h.shape[0], -1)

    def encode(self, kp, S=10, mode="select"):
        B, T = kp.shape[:2]
        d = self.offsets(kp)
        h = self.h0.expand(B, -1)
        recon, kl = [], []
        ar = torch.arange(B)
        for t in range(T):
            x = kp[:, t].reshape(B, -1)
            pm, ps = self.split(self.prior(h))
            qm, qs = self.split(self.post(torch.cat([h, x], dim=-1)))
            eps = torch.randn(S, B, self.Z)
            zs = qm[None] + qs[None] * eps
            if mode == "code":
                xs = torch.stack([self.decode(h, zs[i], d) for i in range(S)])  # (S, B, 4K), all on the tape
                best = (xs - x[None]).pow(2).sum(-1).argmin(0)
                xb, zb = xs[best, ar], zs[best, ar]
            else:
                with torch.no_grad():
                    xs = self.decode(h.repeat(S, 1), zs.reshape(S * B, -1), d.repeat(S, 1, 1)).view(S, B, -1)
                    best = (xs - x[None]).pow(2).sum(-1).argmin(0)
                zb = qm + qs * eps[best, ar]
                xb = self.decode(h, zb, d)
            recon.append((xb - x).pow(2).sum(-1))
            kl.append(torch.distributions.kl_divergence(torch.distributions.Normal(qm, qs),
                                                        torch.distributions.Normal(pm, ps)))
            h = self.gru(torch.cat([xb, zb], dim=-1), h)
        return torch.stack(recon, 1).mean() + 0.003 * torch.stack(kl, 1).mean()

    @torch.no_grad()
    def interpolate(self, kp, M):
        """kp (L, K, 4), keyframes 0 and L - 1 (one segment), spec 7 with M trajectories."""
        L = kp.shape[0]
        d = self.offsets(kp[None]).expand(M, -1, -1)
        h = self.h0.expand(M, -1)
        out, pending = [], []
        for t in range(L):
            x = kp[t].reshape(1, -1)
            if t in (0, L - 1):
                xm = x.expand(M, -1)
                qm, qs = self.split(self.post(torch.cat([h, xm], dim=-1)))
                pm, ps = self.split(self.prior(h))
                zq = qm + qs * torch.randn_like(qm)
                zp = pm + ps * torch.randn_like(pm)
                xq, xp = self.decode(h, zq, d), self.decode(h, zp, d)
                m = (xq - x).pow(2).sum(-1).argmin()
                m2 = (xp - xq[m][None]).pow(2).sum(-1).argmin()
                out += [o[m2] for o in pending] + [x[0]]
                pending = []
                h = self.gru(torch.cat([xq[m][None], zq[m][None]], dim=-1), h[m][None]).expand(M, -1)
            else:
                pm, ps = self.split(self.prior(h))
                z = pm + ps * torch.randn_like(pm)
                xd = self.decode(h, z, d)
                pending.append(xd)
                h = self.gru(torch.cat([xd, z], dim=-1), h)
        return out


def keypoints(B, T, K, g):
    t = torch.arange(T, dtype=torch.float32)[None, :, None, None]
    base = torch.rand(B, 1, K, 3, generator=g) - 0.5
    amp = torch.rand(B, 1, K, 3, generator=g) * 0.25 + 0.05
    ph = torch.rand(B, 1, K, 3, generator=g) * 6.28
    pos = base + amp * torch.sin(0.3 * t + ph)
    alpha = (torch.rand(B, 1, K, 1, generator=g) * 0.8 + 0.2).expand(B, T, K, 1)
    return torch.cat([pos, alpha], dim=-1)


def main():
    ap = argparse.ArgumentParser(description="PyTorch times of the vrnn_* cases of bench/cases.json")
    ap.add_argument("--cases", default=os.path.join(HERE, "cases.json"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--mode", choices=["code", "select", "both"], default="both",
                    help="best-of-S as the authors' code or as marionette (default both; --out gets 'select')")
    ap.add_argument("--out", default="", help="JSON to write (pytorch_baseline.py's format)")
    ap.add_argument("--only", default="", help="only cases whose name contains this substring")
    ap.add_argument("--budget-ms", type=float, default=300.0)
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    blas, _ = describe_blas()
    alloc, _ = describe_allocator()
    print(f"pytorch_vrnn: torch {torch.__version__}, {torch.get_num_threads()} threads, float32")
    print(f"  BLAS:      {blas}")
    print(f"  allocator: {alloc}")
    with open(args.cases) as f:
        cases = [c for c in json.load(f) if c["op"] in ("vrnn_step", "vrnn_interpolate") and args.only in c["name"]]
    modes = ["code", "select"] if args.mode == "both" else [args.mode]
    results = {}
    g = torch.Generator().manual_seed(1)
    for c in cases:
        K, H, Z = c["k"], c["hidden"], c["latent"]
        model = Dynamics(K, H, Z, [-1] + [(k - 1) // 2 for k in range(1, K)])
        if c["op"] == "vrnn_step":
            kp = keypoints(c["batch"], c["frames"], K, g)
            adam = torch.optim.Adam(model.parameters(), lr=4e-4)
            for mode in modes:
                def fwd():
                    model.encode(kp, c.get("samples", 10), mode)

                def step():
                    adam.zero_grad(set_to_none=True)
                    model.encode(kp, c.get("samples", 10), mode).backward()
                    adam.step()

                f_ms = time_ms(fwd, budget_ms=args.budget_ms)
                s_ms = time_ms(step, budget_ms=args.budget_ms)
                print(f"{c['name']:<44} mode {mode:<6}  fwd {f_ms:9.2f} ms   step (fwd+bwd+Adam) {s_ms:9.2f} ms", flush=True)
                if mode == "select" or len(modes) == 1:
                    results[c["name"]] = {"fwd_ms": round(f_ms, 4), "fwdbwd_ms": round(s_ms, 4)}
        else:
            kp = keypoints(1, c["frames"], K, g)[0]
            ms = time_ms(lambda: model.interpolate(kp, c["trajectories"]), warmup=1, min_reps=3, budget_ms=args.budget_ms)
            print(f"{c['name']:<44} one segment {ms:9.1f} ms", flush=True)
            results[c["name"]] = {"fwd_ms": round(ms, 4), "fwdbwd_ms": 0.0}
    if args.out:
        write_json_atomically(args.out, results)
        print(f"wrote {len(results)} cases to {args.out}")


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""0 A.D. (Wildfire Games) skinned mesh + skeletal animation -> a marionette synth folder.

Real, artist-made animated characters (horses, elephants, camels, wolves, big cats, birds, people) for
measuring the skeleton module on bodies it was not tuned on: Debian's 0ad-data package (1.4 GB,
`apt-get install -y 0ad-data`) ships them as mods/public/public.zip under /usr/share/games/0ad, in the
game's own binary formats, which assimp does not read. The output is what `marionette synth` and
`marionette import` write (points.npy, gt_joints.npy, gt_parents.json), plus import_report.json with
the checks below; `train-skeleton --data`, `skeleton` and `eval --gt` take it. docs/QUALITY.md's section
"Real animated characters from 0 A.D." lists the pairs of mesh and animation measured there.

    import_0ad.py --zip public.zip --mesh art/meshes/skeletal/horse.dae.cached.pmd \
                  --anim art/animation/quadraped/horse_walk.dae.cached.psa --out data_horse \
                  [--points 20000] [--seed 0] [--fps 30] [--skeleton art/skeletons/horse.xml|auto]
                  [--loop auto|1|2|...] [--min-frames 40] [--png check.png]

Writes OUT/points.npy (T, N, 3) float32, OUT/gt_joints.npy (T, J, 3) float32, OUT/gt_parents.json,
plus OUT/import_report.json (the sanity checks) and, with --png, a picture of frames.

Formats, as confirmed against the bytes of 0ad-data 0.0.26 (all little endian):
  PMD: "PSMD" u32 version (3|4) u32 dataSize (= file size - 12)
       u32 numVertices; v4: u32 numTexCoords (v3: 1)
       numVertices x {f32 pos[3], f32 normal[3], f32 uv[numTexCoords][2], u8 bone[4] (0xFF none), f32 weight[4]}
       u32 numFaces, numFaces x u16[3]
       u32 numBones, numBones x {f32 translation[3], f32 quat[4] (x, y, z, w)}  (rest states, object space)
       u32 numPropPoints, x {u32 len, char name[len], f32 t[3], f32 q[4], u8 bone}
  PSA: "PSSA" u32 version (1) u32 dataSize; u32 len + name; f32 frameLength (MILLISECONDS, 33.33 = 30 fps);
       u32 numBones, u32 numFrames, numFrames x numBones x {f32 translation[3], f32 quat[4] (x, y, z, w)}
       (object space).
  Skinning: v(t) = sum_i w_i * B_i(t) * B_i(rest)^-1 * v_rest, B = [R(q) | t].
  Bone index -> name/hierarchy: the index is the pre-order (document order, depth first) position of the
  <bone> elements of the <standard_skeleton> in art/skeletons/*.xml (confirmed by the PMD prop points, whose
  names repeat the standard bone names at exactly those indices, e.g. biped head=16, weapon_R=25).
"""
import argparse
import io
import json
import os
import struct
import sys
import xml.etree.ElementTree as ET
import zipfile

import numpy as np


class FormatError(Exception):
    pass


# ---------------------------------------------------------------- binary readers
class Reader:
    def __init__(self, data, what):
        self.b, self.off, self.what = data, 0, what

    def need(self, n, field):
        if self.off + n > len(self.b):
            raise FormatError(f"{self.what}: truncated file: {field} needs {n} bytes at offset {self.off}, "
                              f"the file has {len(self.b)}")

    def u32(self, field):
        self.need(4, field)
        v, = struct.unpack_from('<I', self.b, self.off)
        self.off += 4
        return v

    def f32(self, field):
        self.need(4, field)
        v, = struct.unpack_from('<f', self.b, self.off)
        self.off += 4
        return v

    def bytes(self, n, field):
        self.need(n, field)
        v = self.b[self.off:self.off + n]
        self.off += n
        return v

    def array(self, dtype, count, field):
        dt = np.dtype(dtype)
        self.need(dt.itemsize * count, field)
        a = np.frombuffer(self.b, dtype=dt, count=count, offset=self.off).copy()
        self.off += dt.itemsize * count
        return a

    def header(self, magic, versions):
        got = self.bytes(4, 'magic')
        if got != magic:
            other = {b'PSMD': 'a PMD mesh', b'PSSA': 'a PSA animation'}.get(got)
            if other:
                raise FormatError(f"{self.what}: this is {other}, expected "
                                  f"{'a PMD mesh' if magic == b'PSMD' else 'a PSA animation'} (magic {got!r})")
            raise FormatError(f"{self.what}: wrong magic {got!r}, expected {magic!r} (not a 0 A.D. "
                              f"{'PMD' if magic == b'PSMD' else 'PSA'} file?)")
        ver = self.u32('version')
        if ver not in versions:
            raise FormatError(f"{self.what}: unsupported version {ver} (supported: {sorted(versions)})")
        size = self.u32('data size')
        if size + 12 > len(self.b):
            raise FormatError(f"{self.what}: truncated file: header says {size + 12} bytes, the file has {len(self.b)}")
        if size + 12 < len(self.b):
            print(f"warning: {self.what}: {len(self.b) - size - 12} bytes after the declared data", file=sys.stderr)
        return ver


def read_pmd(data, what='PMD'):
    r = Reader(data, what)
    ver = r.header(b'PSMD', {3, 4})
    nv = r.u32('numVertices')
    ntc = r.u32('numTexCoords') if ver >= 4 else 1
    if ntc > 16:
        raise FormatError(f"{what}: implausible numTexCoords {ntc}")
    vdt = np.dtype([('p', '<f4', 3), ('n', '<f4', 3), ('uv', '<f4', (ntc, 2)), ('b', 'u1', 4), ('w', '<f4', 4)])
    V = r.array(vdt, nv, 'vertices')
    nf = r.u32('numFaces')
    F = r.array('<u2', 3 * nf, 'faces').reshape(-1, 3).astype(np.int64)
    nb = r.u32('numBones')
    R = r.array('<f4', 7 * nb, 'rest states').reshape(-1, 7).astype(np.float64)
    props = []
    if r.off < len(r.b):
        npp = r.u32('numPropPoints')
        for _ in range(npp):
            L = r.u32('prop name length')
            name = r.bytes(L, 'prop name').decode('utf8', 'replace')
            t = struct.unpack('<7f', r.bytes(28, 'prop transform'))
            bone = r.bytes(1, 'prop bone')[0]
            props.append({'name': name, 'bone': bone, 't': t[:3], 'q': t[3:]})
    if F.size and F.max() >= nv:
        raise FormatError(f"{what}: a face references vertex {F.max()} of {nv}")
    used = V['b'][V['w'] > 0]
    used = used[used != 255]
    if used.size and used.max() >= nb:
        raise FormatError(f"{what}: a vertex references bone {used.max()} but the mesh has {nb} bones")
    return dict(version=ver, pos=V['p'].astype(np.float64), bones=V['b'].astype(np.int64),
                weights=V['w'].astype(np.float64), faces=F, rest=R, props=props, ntc=ntc)


def read_psa(data, what='PSA'):
    r = Reader(data, what)
    r.header(b'PSSA', {1})
    L = r.u32('name length')
    name = r.bytes(L, 'name').decode('utf8', 'replace')
    frame_ms = r.f32('frameLength')
    nb = r.u32('numBones')
    nfr = r.u32('numFrames')
    S = r.array('<f4', nfr * nb * 7, 'bone states').reshape(nfr, nb, 7).astype(np.float64)
    if not np.all(np.isfinite(S)):
        raise FormatError(f"{what}: non-finite bone states")
    return dict(name=name, frame_ms=frame_ms, states=S)


# ---------------------------------------------------------------- skeleton XML
def standard_bones(std):
    """Pre-order (document order) list of (name, parent index) of a <standard_skeleton>."""
    out = []

    def walk(e, parent):
        for c in e.findall('bone'):
            out.append((c.get('name'), parent))
            walk(c, len(out) - 1)
    walk(std, -1)
    return out


def load_skeletons(z, only=None):
    """All standard skeletons of art/skeletons/*.xml in the zip: list of dict(file, id, names, parents)."""
    files = [only] if only else sorted(n for n in z.namelist()
                                       if n.startswith('art/skeletons/') and n.endswith('.xml'))
    out = []
    for f in files:
        try:
            root = ET.fromstring(z.read(f))
        except (ET.ParseError, KeyError) as e:
            if only:
                raise FormatError(f"{f}: cannot read the skeleton XML: {e}")
            continue
        for std in root.iter('standard_skeleton'):
            b = standard_bones(std)
            out.append(dict(file=f, id=std.get('id'), names=[n for n, _ in b], parents=[p for _, p in b]))
    return out


# ---------------------------------------------------------------- math
def quat_to_mat(q):
    """q (..., 4) as (x, y, z, w) -> (..., 3, 3) rotation (v' = q v q*)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    M = np.empty(q.shape[:-1] + (3, 3))
    M[..., 0, 0] = 1 - 2 * (y * y + z * z)
    M[..., 0, 1] = 2 * (x * y - z * w)
    M[..., 0, 2] = 2 * (x * z + y * w)
    M[..., 1, 0] = 2 * (x * y + z * w)
    M[..., 1, 1] = 1 - 2 * (x * x + z * z)
    M[..., 1, 2] = 2 * (y * z - x * w)
    M[..., 2, 0] = 2 * (x * z - y * w)
    M[..., 2, 1] = 2 * (y * z + x * w)
    M[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return M


def state_to_mat(s, convention='xyzw'):
    """Bone states (..., 7) [t, q] -> (..., 4, 4)."""
    q = s[..., 3:7]
    if convention == 'wxyz':
        q = q[..., [1, 2, 3, 0]]
    elif convention == 'conj':
        q = q * np.array([-1, -1, -1, 1.0])
    M = np.zeros(s.shape[:-1] + (4, 4))
    M[..., :3, :3] = quat_to_mat(q)
    M[..., :3, 3] = s[..., :3]
    M[..., 3, 3] = 1
    return M


def skin_matrices(states, rest, convention='xyzw'):
    """(T, B, 7), (B, 7) -> (T, B, 4, 4) = B(t) B(rest)^-1."""
    return state_to_mat(states, convention) @ np.linalg.inv(state_to_mat(rest, convention))[None]


def skin(mesh, M):
    """Vertices at each frame, (T, V, 3). Influences with bone 0xFF or weight 0 are skipped; a vertex
    without any influence stays at its rest position."""
    P = np.concatenate([mesh['pos'], np.ones((len(mesh['pos']), 1))], 1)
    b, w = mesh['bones'], mesh['weights'].copy()
    w[(b == 255) | (w <= 0)] = 0
    bi = np.where(b == 255, 0, b)
    wsum = w.sum(1)
    out = np.zeros((M.shape[0], len(P), 3))
    for i in range(4):
        Mi = M[:, bi[:, i]]                                  # (T, V, 4, 4)
        out += w[None, :, i, None] * np.einsum('tvij,vj->tvi', Mi[..., :3, :], P)
    none = wsum <= 0
    out[:, none] = mesh['pos'][none]
    wn = np.where(none, 1, wsum)
    out[:, ~none] /= wn[~none][None, :, None]
    return out


def slerp(q0, q1, a):
    d = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.abs(d)
    th = np.arccos(np.clip(d, -1, 1))
    s = np.sin(th)
    small = s < 1e-6
    w0 = np.where(small, 1 - a, np.sin((1 - a) * th) / np.where(small, 1, s))
    w1 = np.where(small, a, np.sin(a * th) / np.where(small, 1, s))
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def resample(states, src_dt, dst_dt):
    T = states.shape[0]
    dur = (T - 1) * src_dt
    n = int(np.floor(dur / dst_dt + 1e-6)) + 1
    out = np.empty((n,) + states.shape[1:])
    for k in range(n):
        x = k * dst_dt / src_dt
        i = min(int(np.floor(x)), T - 2) if T > 1 else 0
        a = x - i if T > 1 else 0.0
        j = min(i + 1, T - 1)
        out[k, :, :3] = (1 - a) * states[i, :, :3] + a * states[j, :, :3]
        out[k, :, 3:] = slerp(states[i, :, 3:], states[j, :, 3:], a)
    return out


def sample_surface(V, F, n, rng):
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(B - A, C - A), axis=1)
    tot = area.sum()
    if not tot > 0:
        raise FormatError("the mesh has zero surface area")
    tri = rng.choice(len(F), size=n, p=area / tot)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return A[tri] + u[:, None] * (B[tri] - A[tri]) + v[:, None] * (C[tri] - A[tri])


# ---------------------------------------------------------------- hierarchy checks
def prop_agreement(props, names):
    """Prop points named like a standard bone: how many sit on that bone's pre-order index."""
    low = {n.lower(): i for i, n in enumerate(names)}
    hit, tot, bad = 0, 0, []
    for p in props:
        i = low.get(p['name'].lower())
        if i is None or p['bone'] == 255:   # 255: attached to the model's root, not to a bone
            continue
        tot += 1
        if p['bone'] == i:
            hit += 1
        else:
            bad.append((p['name'], p['bone'], i))
    return hit, tot, bad


def tree_plausibility(rest_t, parents, used):
    """Median parent-child rest distance over used bones with a parent, relative to the rest bbox diagonal,
    and the fraction of them whose parent is one of their 3 nearest bones."""
    diag = np.linalg.norm(rest_t[used].max(0) - rest_t[used].min(0)) if len(used) else 1
    D = np.linalg.norm(rest_t[:, None] - rest_t[None], axis=-1)
    np.fill_diagonal(D, np.inf)
    rel, near = [], []
    for c in used:
        p = parents[c]
        if p < 0:
            continue
        rel.append(D[c, p] / diag)
        near.append(p in np.argsort(D[c])[:3])
    if not rel:
        return dict(median_rel=float('nan'), near3=float('nan'), edges=0)
    return dict(median_rel=float(np.median(rel)), near3=float(np.mean(near)), edges=len(rel))


def axis_alignment(rest, parents, used):
    """Child offsets in the parent's local frame: fraction within 25 deg of the dominant local axis
    (rigs built in Blender put the child at the parent's tail, along one local axis)."""
    Rm = quat_to_mat(rest[:, 3:])
    dirs = []
    for c in used:
        p = parents[c]
        if p < 0:
            continue
        d = rest[c, :3] - rest[p, :3]
        L = np.linalg.norm(d)
        if L < 1e-6:
            continue
        dirs.append(Rm[p].T @ (d / L))
    if not dirs:
        return float('nan'), None
    dirs = np.array(dirs)
    best, ax = 0, None
    for k in range(3):
        for s in (1, -1):
            f = np.mean(dirs[:, k] * s > np.cos(np.radians(25)))
            if f > best:
                best, ax = f, ('+' if s > 0 else '-') + 'xyz'[k]
    return float(best), ax


def rigidity(states, parents, used, diag):
    """For each used bone with a parent: how far its position moves in the parent's frame over the clip
    (max deviation from the mean, / diag). ~0 for a true parent (0 A.D. bones do not stretch much)."""
    Mt = state_to_mat(states)
    inv = np.linalg.inv(Mt)
    out = []
    for c in used:
        p = parents[c]
        if p < 0:
            continue
        loc = np.einsum('tij,tj->ti', inv[:, p], np.c_[states[:, c, :3], np.ones(len(states))])[:, :3]
        out.append(np.linalg.norm(loc - loc.mean(0), axis=1).max() / diag)
    out = np.array(out)
    if not len(out):
        return dict(edges=0)
    return dict(edges=int(len(out)), median=float(np.median(out)), p90=float(np.percentile(out, 90)),
                max=float(out.max()), over_2pct=int((out > 0.02).sum()))


def wobble_matrix(states, used, diag):
    """W[i, k] = how far bone used[i] moves in bone used[k]'s frame over the clip (max deviation from its
    mean position there), / diag."""
    Mt = state_to_mat(states[:, used])
    inv = np.linalg.inv(Mt)                                            # (T, K, 4, 4)
    X = np.concatenate([states[:, used, :3], np.ones(states.shape[:1] + (len(used), 1))], -1)
    loc = np.einsum('tkij,tcj->tcki', inv[..., :3, :], X)              # (T, c, k, 3)
    W = np.linalg.norm(loc - loc.mean(0), axis=-1).max(0) / diag
    np.fill_diagonal(W, np.inf)
    return W


def coskin_matrix(mesh, used):
    """C[i, k] = sum over vertices of min(weight of used[i], weight of used[k]): bones that share skin."""
    idx = {j: k for k, j in enumerate(used)}
    C = np.zeros((len(used), len(used)))
    b, w = mesh['bones'], mesh['weights']
    for i in range(4):
        for j in range(4):
            if i == j:
                continue
            ok = (b[:, i] != 255) & (b[:, j] != 255) & (w[:, i] > 0) & (w[:, j] > 0)
            for v in np.nonzero(ok)[0]:
                C[idx[b[v, i]], idx[b[v, j]]] += min(w[v, i], w[v, j])
    return C


def derive_parents(parents, states, mesh, used, diag, hold=0.01, loose=0.02):
    """The kept tree (parents over kept indices) made a sensible single tree, by the motion and the skin.
    A bone q 'holds' bone c when c's pivot stays put in q's frame over the clip (wobble < hold x diag;
    directional: a child's pivot is fixed in its parent's frame, not the other way round). Among the
    holders outside c's subtree we take the one sharing the most skin with c (co-skinning weight),
    skipping holders sitting at c's own pivot unless there is no other.
    * a bone whose XML parent does not hold it (wobble > loose x diag) goes under such a holder, if any;
    * extra roots (the XML's <standard_skeleton> may be a forest) are linked under holders, the
      most rigidly held first; roots nobody holds, but the biggest tree's, go under the bone of the
      biggest tree that holds them best (flagged 'least wobble').
    Returns the new parents and a log of the changes."""
    K = len(used)
    par = list(parents)
    W = wobble_matrix(states, used, diag)
    rest_t = mesh['rest'][:, :3]
    D = np.linalg.norm(rest_t[used][:, None] - rest_t[used][None], axis=-1) / diag
    C = coskin_matrix(mesh, used)
    log = []

    def subtree(c):
        out, st = {c}, [c]
        while st:
            x = st.pop()
            for k in range(K):
                if par[k] == x and k not in out:
                    out.add(k)
                    st.append(k)
        return out

    def holder(c, allowed):
        cand = [q for q in allowed if q != c and W[c, q] < hold]
        far = [q for q in cand if D[c, q] > 1e-3]
        pool = far or cand
        if not pool:
            return None
        return max(pool, key=lambda q: (C[c, q], -W[c, q], -q))

    for c in range(K):
        p = par[c]
        if p < 0 or W[c, p] <= loose:
            continue
        sub = subtree(c)
        q = holder(c, [q for q in range(K) if q not in sub])
        if q is not None:
            log.append(dict(bone=c, old_parent=p, new_parent=q, old_wobble=float(W[c, p]),
                            new_wobble=float(W[c, q]), coskin=float(C[c, q]),
                            reason='xml parent does not hold it; moved under a holder'))
            par[c] = q
    while True:
        roots = [k for k in range(K) if par[k] < 0]
        if len(roots) <= 1:
            break
        best = None
        for r in roots:
            sub = subtree(r)
            q = holder(r, [q for q in range(K) if q not in sub])
            if q is not None and (best is None or W[r, q] < best[0]):
                best = (W[r, q], r, q, 'extra root linked under a holder')
        if best is None:   # nobody holds the remaining roots: link them to the biggest tree
            main = max(roots, key=lambda r: (len(subtree(r)), -r))
            comp = sorted(subtree(main))
            for r in roots:
                if r == main:
                    continue
                q = min(comp, key=lambda q: (W[r, q], q))
                if best is None or W[r, q] < best[0]:
                    best = (W[r, q], r, q, 'extra root linked; least wobble (no holder)')
        _, r, q, why = best
        log.append(dict(bone=r, old_parent=-1, new_parent=q, old_wobble=None, new_wobble=float(W[r, q]),
                        coskin=float(C[r, q]), reason=why))
        par[r] = q
    return par, log


def preorder_to_bfs(parents):
    """A control ordering: the same tree numbered breadth first; returns perm with bfs_index -> preorder."""
    kids = {i: [] for i in range(-1, len(parents))}
    for i, p in enumerate(parents):
        kids[p].append(i)
    order, q = [], [-1]
    while q:
        x = q.pop(0)
        for c in kids[x]:
            order.append(c)
            q.append(c)
    return order


def choose_skeleton(z, mesh, only):
    nb = len(mesh['rest'])
    cands = [s for s in load_skeletons(z, only) if len(s['names']) == nb]
    if not cands:
        counts = sorted({(s['file'], len(s['names'])) for s in load_skeletons(z, only)}, key=lambda x: x[1])
        raise FormatError(f"no standard skeleton in {'the zip' if not only else only} has {nb} bones "
                          f"(the mesh's count); skeletons: {counts[:60]}")
    used = sorted(set(mesh['bones'][(mesh['weights'] > 0) & (mesh['bones'] != 255)].tolist()))
    scored = []
    for s in cands:
        hit, tot, _ = prop_agreement(mesh['props'], s['names'])
        pl = tree_plausibility(mesh['rest'][:, :3], s['parents'], used)
        scored.append((hit, -(tot - hit), pl['near3'], s))
    scored.sort(key=lambda x: (x[0], x[1], x[2]), reverse=True)
    return scored[0][3], [(x[3]['file'], x[3]['id'], x[0], x[2]) for x in scored]


# ---------------------------------------------------------------- render
def render_png(path, P, J, parents, title):
    from PIL import Image, ImageDraw
    Wp, Hp = 420, 420
    frames = list(P.keys())
    img = Image.new('RGB', (Wp * 2, Hp * len(frames) + 20), 'white')
    d = ImageDraw.Draw(img)
    d.text((5, 3), title, fill='black')
    allp = np.concatenate([P[f] for f in frames] + [J[f] for f in frames])
    lo, hi = allp.min(0), allp.max(0)
    sc = 0.9 * min(Wp, Hp) / max((hi - lo).max(), 1e-9)
    for r, f in enumerate(frames):
        for c, (ax_h, ax_v, lab) in enumerate([(2, 1, 'side: z right, y up'), (0, 1, 'front: x right, y up')]):
            ox, oy = c * Wp, 20 + r * Hp

            def pr(X):
                return (ox + Wp / 2 + (X[..., ax_h] - (lo[ax_h] + hi[ax_h]) / 2) * sc,
                        oy + Hp / 2 - (X[..., ax_v] - (lo[ax_v] + hi[ax_v]) / 2) * sc)
            x, y = pr(P[f][::2])
            for a, b in zip(x, y):
                d.point((a, b), fill=(110, 110, 110))
            jx, jy = pr(J[f])
            for k, p in enumerate(parents):
                if p >= 0:
                    d.line([(jx[k], jy[k]), (jx[p], jy[p])], fill=(0, 0, 255), width=2)
            for a, b in zip(jx, jy):
                d.ellipse([a - 3, b - 3, a + 3, b + 3], fill=(255, 0, 0))
            d.text((ox + 5, oy + 2), f'frame {f}  {lab}', fill='black')
    img.save(path)


# ---------------------------------------------------------------- main
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--zip', required=True)
    ap.add_argument('--mesh', required=True, help='path in the zip of a .pmd')
    ap.add_argument('--anim', required=True, help='path in the zip of a .psa')
    ap.add_argument('--out', required=True)
    ap.add_argument('--points', type=int, default=20000)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--fps', type=float, default=30.0,
                    help="output frame rate; the PSA's frames are kept when it matches the PSA's frameLength, "
                         "else the bone states are resampled (lerp translation, slerp rotation)")
    ap.add_argument('--skeleton', default='auto', help="skeleton XML in the zip, or 'auto' (match the bone count; "
                    "break ties by prop-point names and tree plausibility)")
    ap.add_argument('--loop', default='auto', help="repeat the clip this many times; 'auto': twice if it has fewer "
                    "than --min-frames frames")
    ap.add_argument('--min-frames', type=int, default=40)
    ap.add_argument('--xml-parents', action='store_true', help="keep the skeleton XML's tree as is (nearest kept "
                    "ancestor); by default a bone the XML parent does not hold rigidly is moved under one that does, "
                    "and extra roots are linked into one tree (logged in gt_parents.json 'derived_parents')")
    ap.add_argument('--png', default='', help='write a picture of frames 0 and T/2 here')
    a = ap.parse_args(argv)

    if not os.path.exists(a.zip):
        raise FormatError(f"{a.zip}: no such file")
    z = zipfile.ZipFile(a.zip)
    for p in (a.mesh, a.anim):
        try:
            z.getinfo(p)
        except KeyError:
            raise FormatError(f"{a.zip}: has no member {p}")
    mesh = read_pmd(z.read(a.mesh), a.mesh)
    anim = read_psa(z.read(a.anim), a.anim)
    nb = len(mesh['rest'])
    if anim['states'].shape[1] != nb:
        raise FormatError(f"bone count mismatch: {a.mesh} has {nb} bones, {a.anim} animates "
                          f"{anim['states'].shape[1]}")
    if anim['states'].shape[0] < 1:
        raise FormatError(f"{a.anim}: no frames")
    if not anim['frame_ms'] > 0:
        raise FormatError(f"{a.anim}: frameLength {anim['frame_ms']} is not positive")

    skel, ranking = choose_skeleton(z, mesh, None if a.skeleton == 'auto' else a.skeleton)
    names, parents_all = skel['names'], skel['parents']

    # frames: keep or resample, then loop
    src_dt = anim['frame_ms'] / 1000.0
    dst_dt = 1.0 / a.fps
    states = anim['states']
    if abs(src_dt - dst_dt) <= 1e-4 * dst_dt:
        frame_time, resampled = src_dt, False
    else:
        states, frame_time, resampled = resample(states, src_dt, dst_dt), dst_dt, True
    T0 = states.shape[0]
    loops = (2 if T0 < a.min_frames else 1) if a.loop == 'auto' else int(a.loop)
    dup_end = False
    if loops > 1:
        body = states
        if T0 > 1 and np.abs(states[0] - states[-1]).max() < 1e-5:
            body, dup_end = states[:-1], True   # the last frame repeats the first: drop it at the seams
        states = np.concatenate([body] * (loops - 1) + [states], 0)
    T = states.shape[0]

    # kept bones: those that skin some vertex (weight > 0); parent = nearest kept ancestor
    w, b = mesh['weights'], mesh['bones']
    used = sorted(set(b[(w > 0) & (b != 255)].tolist()))
    kept_idx = {j: k for k, j in enumerate(used)}
    parents = []
    for j in used:
        p = parents_all[j]
        while p >= 0 and p not in kept_idx:
            p = parents_all[p]
        parents.append(kept_idx[p] if p >= 0 else -1)

    xml_parents = list(parents)
    derived = []
    if not a.xml_parents:
        dj = float(np.linalg.norm(mesh['rest'][used, :3].max(0) - mesh['rest'][used, :3].min(0)))
        parents, derived = derive_parents(parents, anim['states'], mesh, used, dj)
        for e in derived:
            for k in ('bone', 'old_parent', 'new_parent'):
                e[k] = names[used[e[k]]] if e[k] >= 0 else None

    # skin and sample
    M = skin_matrices(states, mesh['rest'])
    Vt = skin(mesh, M)
    P = np.empty((T, a.points, 3), np.float32)
    for t in range(T):
        P[t] = sample_surface(Vt[t], mesh['faces'], a.points, np.random.default_rng(a.seed + t))
    Jt = states[:, used, :3].astype(np.float32)

    # ---- checks
    rep = {}
    rest_skin = skin(mesh, skin_matrices(mesh['rest'][None], mesh['rest']))[0]
    rep['rest_skin_max_err'] = float(np.abs(rest_skin - mesh['pos']).max())
    E = np.unique(np.sort(np.concatenate([mesh['faces'][:, [0, 1]], mesh['faces'][:, [1, 2]],
                                          mesh['faces'][:, [2, 0]]]), 1), axis=0)
    L0 = np.linalg.norm(mesh['pos'][E[:, 0]] - mesh['pos'][E[:, 1]], axis=1)
    ok = L0 > 1e-6 * np.linalg.norm(mesh['pos'].max(0) - mesh['pos'].min(0))

    def stretch(Vv):
        L = np.linalg.norm(Vv[:, E[ok, 0]] - Vv[:, E[ok, 1]], axis=2) / L0[ok]
        r = np.maximum(L, 1 / np.maximum(L, 1e-9))
        return float(np.percentile(r, 99)), float(r.max())
    rep['edge_stretch_p99_max'] = stretch(Vt)
    # controls: the other quaternion conventions must stretch the mesh far more
    sub = states[:: max(1, T // 8)]
    rep['edge_stretch_alt_conventions'] = {c: stretch(skin(mesh, skin_matrices(sub, mesh['rest'], c)))
                                           for c in ('wxyz', 'conj')}
    diag_rest = float(np.linalg.norm(mesh['pos'].max(0) - mesh['pos'].min(0)))
    rep['max_vertex_offset_from_rest_rel'] = float(np.linalg.norm(Vt - mesh['pos'][None], axis=2).max() / diag_rest)
    inside = []
    for t in range(T):
        lo, hi = P[t].min(0), P[t].max(0)
        m = 0.1 * (hi - lo)
        inside.append(bool(np.all((Jt[t] >= lo - m) & (Jt[t] <= hi + m))))
    rep['joints_in_bbox_10pct_all_frames'] = all(inside)
    rep['frames_with_joint_outside'] = [t for t, x in enumerate(inside) if not x]
    bbox_out, bbox_diag_out = [], []
    for t in range(T):
        lo, hi = P[t].min(0), P[t].max(0)
        ext = np.maximum(hi - lo, 1e-9)
        o = np.maximum(lo - Jt[t], 0) / ext + np.maximum(Jt[t] - hi, 0) / ext
        bbox_out.append(float(o.max()))
        dd = np.linalg.norm(np.maximum(lo - Jt[t], 0) + np.maximum(Jt[t] - hi, 0), axis=1).max()
        bbox_diag_out.append(float(dd / np.linalg.norm(ext)))
    rep['worst_joint_outside_bbox_frac'] = max(bbox_out)         # per axis, / that axis' extent
    rep['worst_joint_outside_bbox_rel_diag'] = max(bbox_diag_out)  # distance outside / bbox diagonal
    body = float(np.linalg.norm(Jt[0].max(0) - Jt[0].min(0)))
    rep['body_size_joint_bbox_diag_frame0'] = body
    if T > 1:
        sp = np.linalg.norm(np.diff(Jt, axis=0), axis=2) / frame_time
        rep['mean_joint_speed_units_per_s'] = float(sp.mean())
        rep['mean_joint_speed_body_per_s'] = float(sp.mean() / body)
        rep['mean_joint_step_per_frame_rel'] = float(sp.mean() * frame_time / body)
        if loops > 1:
            seam = T0 - 1 if dup_end else T0   # index of the first frame of the second copy
            rep['loop_seam_step_vs_mean_step'] = float(np.linalg.norm(Jt[seam] - Jt[seam - 1], axis=1).mean()
                                                       / (sp.mean() * frame_time))
    rep['root_drift_frame0_to_last'] = float(np.linalg.norm(Jt[-1].mean(0) - Jt[0].mean(0)))
    rep['bones_in_file'] = nb
    rep['bones_kept'] = len(used)
    hit, tot, bad = prop_agreement(mesh['props'], names)
    rep['prop_points_matching_preorder'] = f"{hit}/{tot}"
    rep['prop_points_mismatching'] = bad
    rep['tree_plausibility_preorder'] = tree_plausibility(mesh['rest'][:, :3], parents_all, used)
    # control: read the file's indices as a breadth-first numbering of the same tree
    bfs = preorder_to_bfs(parents_all)                    # bfs position -> preorder index
    pre_to_bfs = {pidx: k for k, pidx in enumerate(bfs)}
    par_bfs = [pre_to_bfs[parents_all[bfs[k]]] if parents_all[bfs[k]] >= 0 else -1 for k in range(nb)]
    rep['tree_plausibility_bfs_control'] = tree_plausibility(mesh['rest'][:, :3], par_bfs, used)
    rep['prop_points_matching_bfs_control'] = "%d/%d" % prop_agreement(mesh['props'], [names[i] for i in bfs])[:2]
    diag_j = float(np.linalg.norm(mesh['rest'][used, :3].max(0) - mesh['rest'][used, :3].min(0)))
    kp_full = [-1] * nb
    for k, j in enumerate(used):
        kp_full[j] = used[parents[k]] if parents[k] >= 0 else -1
    rep['rigidity_kept_tree'] = rigidity(anim['states'], kp_full, used, diag_j)
    kx_full = [-1] * nb
    for k, j in enumerate(used):
        kx_full[j] = used[xml_parents[k]] if xml_parents[k] >= 0 else -1
    rep['rigidity_xml_tree'] = rigidity(anim['states'], kx_full, used, diag_j)
    rep['roots'] = [names[used[k]] for k in range(len(used)) if parents[k] < 0]
    rep['xml_roots'] = [names[used[k]] for k in range(len(used)) if xml_parents[k] < 0]
    rep['derived_parents'] = derived
    rep['rigidity_bfs_control'] = rigidity(anim['states'], par_bfs, used, diag_j)
    rest_k = mesh['rest'][used, :3]
    Dk = np.linalg.norm(rest_k[:, None] - rest_k[None], axis=-1)
    co = [(names[used[i]], names[used[k]]) for i in range(len(used)) for k in range(i + 1, len(used))
          if Dk[i, k] < 1e-3 * diag_j]
    rep['coincident_kept_joints_at_rest'] = co
    rep['child_along_parent_axis'] = axis_alignment(mesh['rest'], parents_all, used)
    rep['skeleton_candidates(file,id,prop_hits,near3)'] = ranking
    rep['frames'] = dict(psa_frames=int(anim['states'].shape[0]), resampled=resampled, loops=loops,
                         dropped_duplicate_end_frame=dup_end, T=T)

    # ---- write, each file to a temporary name first and renamed into place (a killed run leaves no
    # half-written file under the real name)
    os.makedirs(a.out, exist_ok=True)

    def put(name, write):
        tmp = os.path.join(a.out, '.' + name + '.tmp')
        with open(tmp, 'wb' if name.endswith('.npy') else 'w') as f:
            write(f)
        os.replace(tmp, os.path.join(a.out, name))
    put('points.npy', lambda f: np.save(f, P))
    put('gt_joints.npy', lambda f: np.save(f, Jt))
    meta = {"parents": parents, "names": [names[j] for j in used], "frame_time": frame_time,
            "source": f"0ad-data 0.0.26: {a.mesh} + {a.anim}", "animation": a.anim, "animation_index": 0,
            "seed": a.seed, "units": "the file's", "excluded_bones": "",
            "skeleton": f"{skel['file']} ({skel['id']})", "bone_indices": used,
            "xml_parents": xml_parents, "derived_parents": derived, "loops": loops, "psa_frames": int(anim['states'].shape[0]), "resampled_to_fps": a.fps if resampled else None}
    put('gt_parents.json', lambda f: json.dump(meta, f, indent=1))
    put('import_report.json', lambda f: json.dump(rep, f, indent=1))
    if a.png:
        h = min(T0 // 2, T - 1)
        render_png(a.png, {0: P[0], h: P[h]}, {0: Jt[0], h: Jt[h]}, parents,
                   f"{os.path.basename(a.mesh)} + {os.path.basename(a.anim)}")
    print(f"import_0ad: {a.mesh} + {a.anim}: T={T} N={a.points} J={len(used)}/{nb} skeleton={skel['file']} "
          f"-> {a.out}")
    print(json.dumps(rep, indent=1))
    return 0


if __name__ == '__main__':
    try:
        sys.exit(main())
    except FormatError as e:
        print(f"import_0ad: error: {e}", file=sys.stderr)
        sys.exit(2)

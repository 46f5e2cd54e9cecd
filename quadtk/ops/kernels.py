"""Taichi kernels of the mixture op: a fused gather forward and a hand-written backward.

Forward (``fwd``): one thread per *column chunk* (one (x, y) voxel column, ``ZC`` voxels
tall) walks the primitives binned to its tile (:func:`quadtk.ops.support.bin_tiles`, tiles
``tx x ty x ZC``). For each primitive it intersects the column with the oriented support box
and the ellipsoid bound (:mod:`quadtk.ops.support`) analytically, tests each voxel of that
range cheaply (box, ellipsoid: no logarithm), evaluates the cut occupancy of the voxels it reaches and accumulates ``prod(1 - q)``, ``a q``
and ``a q c`` in thread-local arrays (no memory traffic per pair): a primitive reaching fewer
than ``LONG_RANGE`` voxels of the chunk adds its terms to those voxels only, a longer one to all
``ZC`` with static indices.
At the end it writes the finished outputs of its voxels once: ``log_free``, ``weight``,
``occupancy = -expm1(log_free)`` and, where the evidence ``weight`` exceeds ``SEM_EPS``, the
class distribution ``sem = votes / weight`` into the next free row of a compact buffer, with
the voxel's flat index beside it (elsewhere it is uniform and nothing is written; the wrapper
sorts the rows by voxel, so the result does not depend on the order threads finish in, and
only the rows written take memory). The *compact* forward (``fwd[True]``) writes no dense array:
every voxel some pair reached (``q_cut > 0``) gets a row — flat index, ``log_free``, ``weight``,
``occupancy`` in ``vals`` and the class distribution, uniform where ``weight <= SEM_EPS``.
``log(1 - q)`` is
accumulated as a product, folded into a logarithm whenever it falls below ``1e-30`` (factors are
at least ``1 - Q_CAP``, so it never underflows): one logarithm per voxel instead of one per pair, none for a voxel no primitive reaches.
Columns are disjoint and the order of primitives is fixed: results are deterministic.
On CUDA the same code gives one GPU thread per column chunk.

Backward: the wrapper turns the upstream gradients of the outputs into per-voxel gradients of
the sums (:func:`quadtk.ops.taichi_backend.assembly_backward`, vectorised PyTorch): ``G``
``(B, N, 2)`` = ``d/d log_free``, ``d/d weight`` on the whole grid, and ``Gs`` ``(M, C)`` =
``d/d votes`` on the M listed voxels only (``slot`` maps a voxel to its row, -1 for the
others, whose uniform distribution has no gradient; ``live`` ``(M,)`` flags the rows with a
gradient: bit 1 of ``G``, bit 2 of the class row). The compact backward (``bwd[sem_grad,
True]``) has no grid at all: ``G`` ``(M, 2)`` holds the touched voxels' rows, read through
``slot``; a voxel no primitive touches has no pair to differentiate. ``bwd`` runs one thread per *work
item*, a block of x rows and y columns of one primitive's hull (``items``: ``b, p, x0, x1, y0,
y1``; :func:`quadtk.ops.taichi_backend.work_items` cuts large hulls into items of similar size,
so one large primitive is not one long serial thread). A thread re-evaluates its pairs column by
column, accumulates the gradients of the primitive's attributes in registers and stores them once
into the item's row (voxels without upstream gradient are skipped before any logarithm: a fit's
loss leaves the faint empty voxels out, and ``live`` leaves out the class rows whose gradient is
zero); the rows of a primitive are summed afterwards (``index_add_``: in a fixed
order on the CPU, deterministic; with atomics on CUDA). Without an upstream
gradient on the class distributions the class part is compiled out (no 17 reads per pair).

Primitive attributes travel in a packed table ``(B, P, 24)``:
``[0:3] mean, [3:12] world-to-local rotation (row-major), [12:15] log scale,
[15:18] support-box half-extent, [18] eps1, [19] eps2, [20] opacity, [21:24] ellipsoid
coefficients``; gradients come back in ``(B, P, 21)`` (the first 21 columns); class
probabilities in ``(B, P, C)``. Kernels are built per (dtype, C, launch shape) after ``ti.init``
and cached; the launch shape — threads per block of the forward and the backward — depends on
where Taichi runs (:func:`launch_shape`).
The numerical constants are the twin's (:mod:`quadtk.ops.constants`): ``T_FLOOR`` and ``Q_CAP``
arrive as the kernel arguments ``floor`` and ``cap``, ``EXP_MAX`` and ``SEM_EPS`` are compiled in.
"""

# (no `from __future__ import annotations`: Taichi reads the annotations as objects)

from functools import lru_cache

from .constants import EXP_MAX, SEM_EPS

TABLE_WIDTH = 24
GRAD_WIDTH = 21
ZC = 16  # voxels per column chunk (static: the size of the thread-local accumulators)
# A primitive whose voxel range in a chunk is shorter than this adds each voxel's terms at once;
# a longer one computes the chunk's q first and adds all 16 voxels with static indices (faster
# for the large primitives of a network or a random scene: 643 against 749 ms, and no slower on a
# fitted scene, one thread, P = 1,600)
LONG_RANGE = 6
_FOLD = 1e-30  # the running product of (1 - q) is folded into a logarithm below this

# Threads per block (``ti.loop_config(block_dim=...)``) of the forward and the backward. On the
# CPU a block is the chunk of loop indices a worker thread takes at a time: 16 column chunks,
# and 2 work items (an item holds about 2048 hull voxels there). On CUDA a block is what a
# streaming multiprocessor schedules together: 128 threads (four warps) — two tiles of 64
# columns in the forward, consecutive work items of neighbouring primitives in the backward.
LAUNCH_SHAPES = {"cpu": (16, 2), "cuda": (128, 128)}


def launch_shape(arch: str) -> tuple[int, int]:
    """``(block_fwd, block_bwd)`` for kernels running on ``arch`` ("cpu" or "cuda")."""
    if arch not in LAUNCH_SHAPES:
        raise ValueError(f"no launch shape for {arch!r}; Taichi runs on {' or '.join(LAUNCH_SHAPES)}")
    return LAUNCH_SHAPES[arch]


@lru_cache(maxsize=None)
def build(dtype_name: str, num_classes: int, block_fwd: int = 16, block_bwd: int = 2):
    """Build ``(fwd, bwd)`` for ``dtype_name`` ("f32"/"f64") and ``num_classes`` (0 = none),
    with ``block_fwd`` / ``block_bwd`` threads per block (:func:`launch_shape`).

    ``fwd`` is a dict keyed by ``compact`` (whether the outputs are the touched voxels' rows
    instead of dense arrays), ``bwd`` one keyed by ``(sem_grad, compact)`` (whether ``probs`` has
    a gradient; whether the upstream gradients are the touched voxels' rows).
    """
    import taichi as ti

    dt = ti.f32 if dtype_name == "f32" else ti.f64
    C = num_classes
    CV = max(C, 1)  # local vectors cannot be empty
    nd = lambda ndim, dtype=dt: ti.types.ndarray(dtype=dtype, ndim=ndim)  # noqa: E731

    @ti.func
    def load(tab: ti.template(), b, p):
        """A primitive's mean, rotation, log-scales, box half-extents, ellipsoid, eps1, eps2, opacity."""
        m = ti.Vector([tab[b, p, 0], tab[b, p, 1], tab[b, p, 2]], dt)
        R = ti.Matrix.zero(dt, 3, 3)
        for j in ti.static(range(3)):
            for k in ti.static(range(3)):
                R[j, k] = tab[b, p, 3 + 3 * j + k]
        ls = ti.Vector([tab[b, p, 12], tab[b, p, 13], tab[b, p, 14]], dt)
        e = ti.Vector([tab[b, p, 15], tab[b, p, 16], tab[b, p, 17]], dt)
        w = ti.Vector([tab[b, p, 21], tab[b, p, 22], tab[b, p, 23]], dt)
        return m, R, ls, e, w, tab[b, p, 18], tab[b, p, 19], tab[b, p, 20]

    @ti.func
    def column(m, R, e, w, x, y, oz, vz, z0, z1):
        """The column at (x, y): ``t(z) = a + r z`` and the voxel rows ``[lo, hi]`` that can lie
        in both the oriented box (``|t_j| < e_j``) and the ellipsoid (``sum_j w_j t_j^2 < 1``).

        The range is widened by up to one voxel on each side: the per-voxel tests decide.
        """
        a = R @ ti.Vector([x - m[0], y - m[1], -m[2]], dt)
        r = ti.Vector([R[0, 2], R[1, 2], R[2, 2]], dt)
        zlo = oz - 1e30
        zhi = oz + 1e30
        for j in ti.static(range(3)):
            if ti.abs(r[j]) > 1e-12:
                za = (-e[j] - a[j]) / r[j]
                zb = (e[j] - a[j]) / r[j]
                zlo = ti.max(zlo, ti.min(za, zb))
                zhi = ti.min(zhi, ti.max(za, zb))
            elif ti.abs(a[j]) >= e[j]:
                zhi = zlo - 1.0
        # ellipsoid: A z^2 + 2 B z + Cq < 0 (A = 0 only without a threshold: no constraint)
        A = w[0] * r[0] * r[0] + w[1] * r[1] * r[1] + w[2] * r[2] * r[2]
        if A > 0:
            Bq = w[0] * a[0] * r[0] + w[1] * a[1] * r[1] + w[2] * a[2] * r[2]
            Cq = w[0] * a[0] * a[0] + w[1] * a[1] * a[1] + w[2] * a[2] * a[2] - 1.0
            disc = Bq * Bq - A * Cq
            if disc <= 0:
                zhi = zlo - 1.0
            else:
                sq = ti.sqrt(disc)
                zlo = ti.max(zlo, (-Bq - sq) / A)
                zhi = ti.min(zhi, (-Bq + sq) / A)
        lo = z1 + 1
        hi = z1
        if zhi >= zlo:
            # clamp in floating point first: the box can be unbounded (threshold 0)
            flo = ti.min(ti.max((zlo - oz) / vz - 0.5, z0 - 1.0), z1 + 1.0)
            fhi = ti.min(ti.max((zhi - oz) / vz - 0.5, z0 - 1.0), z1 + 1.0)
            lo = ti.max(z0, ti.cast(ti.floor(flo), ti.i32))
            hi = ti.min(z1, ti.cast(ti.ceil(fhi), ti.i32))
        return a, r, lo, hi

    @ti.func
    def inside(t, e, w):
        """Cheap necessary conditions for ``q > tau``: the oriented box and the ellipsoid."""
        return (ti.abs(t[0]) < e[0] and ti.abs(t[1]) < e[1] and ti.abs(t[2]) < e[2]
                and w[0] * t[0] * t[0] + w[1] * t[1] * t[1] + w[2] * t[2] * t[2] < 1.0)

    @ti.func
    def shape_terms(t, ls, e1, e2, floor, level):
        """u_j = log|t_j| - log s_j, the terms g, h of f = g + h and the log-sum-exp pieces.

        The z term comes first: where it alone reaches the cut-off level (f >= F means
        q <= tau) the x-y terms are skipped and g is returned as ``level``.
        """
        u = ti.Vector([0.0, 0.0, 0.0], dt)
        u[2] = ti.log(ti.max(ti.abs(t[2]), floor)) - ls[2]
        h = ti.exp(ti.min(2.0 / e1 * u[2], EXP_MAX))
        A = ti.cast(0.0, dt)
        Bv = ti.cast(0.0, dt)
        ex = ti.cast(0.0, dt)
        lse = ti.cast(0.0, dt)
        g = level
        if h < level:
            for j in ti.static(range(2)):
                u[j] = ti.log(ti.max(ti.abs(t[j]), floor)) - ls[j]
            k2 = 2.0 / e2
            A = k2 * u[0]
            Bv = k2 * u[1]
            ex = ti.exp(-ti.abs(A - Bv))
            lse = ti.max(A, Bv) + ti.log(1.0 + ex)
            g = ti.exp(ti.min(e2 / e1 * lse, EXP_MAX))
        return u, A, Bv, ex, lse, g, h

    @ti.func
    def q_cut(av, r, iz, oz, vz, e, w, ls, e1, e2, tau, inv, floor, level):
        """The cut occupancy ``(q - tau) / (1 - tau)`` of voxel row ``iz`` of a column, 0 where it
        is outside the box or the ellipsoid or below the threshold."""
        t = av + r * (oz + (iz + 0.5) * vz)
        qc = ti.cast(0.0, dt)
        if inside(t, e, w):
            _, _, _, _, _, g, h = shape_terms(t, ls, e1, e2, floor, level)
            qq = (ti.exp(-0.5 * (g + h)) - tau) * inv
            if g + h < level and qq > 0:
                qc = qq
        return qc

    @ti.func
    def expm1_(x):
        r = ti.exp(x) - 1.0
        if ti.abs(x) < 1e-3:
            r = x * (1.0 + x * (0.5 + x * (1.0 / 6.0 + x * (1.0 / 24.0 + x * (1.0 / 120.0)))))
        return r

    @ti.func
    def finish(lf, pr):
        """A voxel's ``log_free`` and occupancy from its folded logarithm and running product of
        ``1 - q`` (a voxel no primitive reached costs no logarithm or exponential)."""
        L = lf
        if pr < 1.0:
            L += ti.log(pr)
        o = ti.cast(0.0, dt)
        if L < 0.0:
            o = -expm1_(L)
        return L, o

    def make_fwd(compact: bool):
        @ti.kernel
        def fwd(
            tab: nd(3),
            sem: nd(3),
            ranges: nd(3, ti.i32),
            start: nd(1, ti.i32),
            prims: nd(1, ti.i32),
            log_free: nd(2),
            weight: nd(2),
            occ: nd(2),
            sem_out: nd(2),
            sem_idx: nd(1, ti.i64),
            count: nd(1, ti.i32),
            vals: nd(2),
            ox: dt, oy: dt, oz: dt, vx: dt, vy: dt, vz: dt,
            X: ti.i32, Y: ti.i32, Z: ti.i32,
            tx: ti.i32, ty: ti.i32, TX: ti.i32, TY: ti.i32, TZ: ti.i32,
            tau: dt, floor: dt, cap: dt, level: dt,
        ):
            B = tab.shape[0]
            inv = 1.0 / (1.0 - tau)
            T = TX * TY * TZ
            ti.loop_config(block_dim=block_fwd)
            for b, tile, col in ti.ndrange(B, T, tx * ty):
                ix = tile // (TY * TZ) * tx + col // ty
                iy = tile // TZ % TY * ty + col % ty
                bz = tile % TZ * ZC
                if ix < X and iy < Y:
                    x = ox + (ix + 0.5) * vx
                    y = oy + (iy + 0.5) * vy
                    zt = ti.min(bz + ZC, Z) - 1
                    lf = ti.Vector.zero(dt, ZC)
                    pr = ti.Vector.one(dt, ZC)
                    wt = ti.Vector.zero(dt, ZC)
                    vt = ti.Matrix.zero(dt, ZC, CV)
                    hit = ti.Vector.zero(ti.i32, ZC)  # compact: some primitive has q_cut > 0 here
                    for j in range(start[b * T + tile], start[b * T + tile + 1]):
                        p = prims[j]
                        if ranges[b, p, 0] <= ix and ix <= ranges[b, p, 1] and ranges[b, p, 2] <= iy and iy <= ranges[b, p, 3]:
                            m, R, ls, e, w, e1, e2, a = load(tab, b, p)
                            av, r, lo, hi = column(m, R, e, w, x, y, oz, vz, ti.max(bz, ranges[b, p, 4]), ti.min(zt, ranges[b, p, 5]))
                            if lo <= hi:
                                cp = ti.Vector.zero(dt, CV)
                                for c in ti.static(range(C)):
                                    cp[c] = sem[b, p, c]
                                if hi - lo < LONG_RANGE:
                                    # a short range (a small primitive): add each voxel's terms at once
                                    for iz in range(lo, hi + 1):
                                        qc = q_cut(av, r, iz, oz, vz, e, w, ls, e1, e2, tau, inv, floor, level)
                                        if qc > 0:
                                            k = iz - bz
                                            if ti.static(compact):
                                                hit[k] = 1
                                            pk = pr[k] * (1.0 - ti.min(qc, cap))
                                            if pk < _FOLD:
                                                lf[k] += ti.log(pk)
                                                pk = 1.0
                                            pr[k] = pk
                                            aq = a * qc
                                            wt[k] += aq
                                            for c in ti.static(range(C)):
                                                vt[k, c] += aq * cp[c]
                                else:
                                    # a long range: the q of the chunk first, then the terms of all its
                                    # voxels with static indices (a zero q changes nothing: the factor
                                    # 1 - 0 and the terms a * 0 are exact)
                                    qv = ti.Vector.zero(dt, ZC)
                                    for iz in range(lo, hi + 1):
                                        qv[iz - bz] = q_cut(av, r, iz, oz, vz, e, w, ls, e1, e2, tau, inv, floor, level)
                                        if ti.static(compact):
                                            if qv[iz - bz] > 0:
                                                hit[iz - bz] = 1
                                    for k in ti.static(range(ZC)):
                                        pk = pr[k] * (1.0 - ti.min(qv[k], cap))
                                        if pk < _FOLD:
                                            lf[k] += ti.log(pk)
                                            pk = 1.0
                                        pr[k] = pk
                                        aq = a * qv[k]
                                        wt[k] += aq
                                        for c in ti.static(range(C)):
                                            vt[k, c] += aq * cp[c]
                    if ti.static(not compact):
                        n_listed = 0
                        for k in range(zt - bz + 1):
                            n = (ix * Y + iy) * Z + bz + k
                            L, o = finish(lf[k], pr[k])
                            log_free[b, n] = L
                            weight[b, n] = wt[k]
                            occ[b, n] = o
                            if ti.static(C > 0):
                                if wt[k] > SEM_EPS:
                                    n_listed += 1
                        if ti.static(C > 0):
                            if n_listed > 0:  # elsewhere the distribution is uniform: nothing to store
                                s = ti.atomic_add(count[0], n_listed)  # this chunk's rows (chunks in any order)
                                for k in range(zt - bz + 1):
                                    W = wt[k]
                                    if W > SEM_EPS:
                                        sem_idx[s] = ti.cast(b, ti.i64) * (X * Y * Z) + (ix * Y + iy) * Z + bz + k
                                        for c in ti.static(range(C)):
                                            sem_out[s, c] = vt[k, c] / W
                                        s += 1
                    else:
                        # compact: a row for every touched voxel (log_free, weight, occupancy and the
                        # class distribution, uniform where weight <= SEM_EPS); nothing dense
                        n_hit = 0
                        for k in range(zt - bz + 1):
                            n_hit += hit[k]
                        if n_hit > 0:
                            s = ti.atomic_add(count[0], n_hit)
                            for k in range(zt - bz + 1):
                                if hit[k] > 0:
                                    L, o = finish(lf[k], pr[k])
                                    W = wt[k]
                                    sem_idx[s] = ti.cast(b, ti.i64) * (X * Y * Z) + (ix * Y + iy) * Z + bz + k
                                    vals[s, 0] = L
                                    vals[s, 1] = W
                                    vals[s, 2] = o
                                    if ti.static(C > 0):
                                        if W > SEM_EPS:
                                            for c in ti.static(range(C)):
                                                sem_out[s, c] = vt[k, c] / W
                                        else:
                                            for c in ti.static(range(C)):
                                                sem_out[s, c] = ti.cast(1.0, dt) / C
                                    s += 1

        return fwd

    def make_bwd(sem_grad: bool, compact: bool):
        CG = C if sem_grad else 0

        @ti.kernel
        def bwd(
            tab: nd(3),
            sem: nd(3),
            ranges: nd(3, ti.i32),
            items: nd(2, ti.i32),
            G: nd(2),
            slot: nd(2, ti.i32),
            live: nd(1, ti.i32),
            Gs: nd(2),
            g_tab: nd(2),
            g_sem: nd(2),
            ox: dt, oy: dt, oz: dt, vx: dt, vy: dt, vz: dt,
            Y: ti.i32, Z: ti.i32,
            tau: dt, floor: dt, cap: dt, level: dt,
        ):
            # One thread per work item (a block of one primitive's hull): re-evaluate its pairs,
            # accumulate in registers, store once into the item's row.
            W = items.shape[0]
            inv = 1.0 / (1.0 - tau)
            NB = G.shape[0] // tab.shape[0]  # dense: the voxels of a scene (G's rows are b * N + n)
            ti.loop_config(block_dim=block_bwd)
            for wi in range(W):
                b = items[wi, 0]
                p = items[wi, 1]
                m, R, ls, e, w, e1, e2, a = load(tab, b, p)
                c = ti.Vector.zero(dt, CV)
                for k in ti.static(range(CG)):
                    c[k] = sem[b, p, k]
                g_t = ti.Vector([0.0, 0.0, 0.0], dt)  # sum of dL/dt
                g_r = ti.Matrix.zero(dt, 3, 3)  # sum of dL/dt_j * d_k
                g_u = ti.Vector([0.0, 0.0, 0.0], dt)  # sum of dL/du_j
                g_e1 = ti.cast(0.0, dt)
                g_e2 = ti.cast(0.0, dt)
                g_a = ti.cast(0.0, dt)
                g_c = ti.Vector.zero(dt, CV)
                for ix in range(items[wi, 2], items[wi, 3] + 1):
                    x = ox + (ix + 0.5) * vx
                    for iy in range(items[wi, 4], items[wi, 5] + 1):
                        y = oy + (iy + 0.5) * vy
                        av, r, lo, hi = column(m, R, e, w, x, y, oz, vz, ranges[b, p, 4], ranges[b, p, 5])
                        for iz in range(lo, hi + 1):
                            zc = oz + (iz + 0.5) * vz
                            t = av + r * zc
                            n = (ix * Y + iy) * Z + iz
                            # a voxel without upstream gradient (G = 0, no class row with one) adds
                            # nothing. ``live`` flags the listed rows (bit 1: G, bit 2: the class row
                            # has a gradient). Dense: G's row is the voxel's (bit 1 read from G).
                            # Compact: G's rows are the touched voxels' (slot; an untouched voxel has
                            # no pair with q_cut > 0)
                            row = b * NB + n
                            on = 0
                            if ti.static(compact):
                                row = slot[b, n]
                                if row >= 0:
                                    on = live[row]
                            else:
                                if (G[row, 0] != 0.0) | (G[row, 1] != 0.0):
                                    on = 1
                                if ti.static(CG > 0):
                                    sl = slot[b, n]
                                    if sl >= 0:
                                        on = on | (live[sl] & 2)
                            if on != 0 and inside(t, e, w):
                                u, A, Bv, ex, lse, g, h = shape_terms(t, ls, e1, e2, floor, level)
                                q = ti.exp(-0.5 * (g + h))
                                qc = (q - tau) * inv
                                if g + h < level and qc > 0:
                                    d = ti.Vector([x - m[0], y - m[1], zc - m[2]], dt)
                                    gw = G[row, 1]
                                    if ti.static(CG > 0):
                                        sl = slot[b, n]
                                        if on & 2:  # a voxel with a class distribution (and gradient) of its own
                                            for k in ti.static(range(CG)):
                                                gv = Gs[sl, k]
                                                gw += gv * c[k]
                                                g_c[k] += a * qc * gv
                                    g_a += qc * gw
                                    dlog = ti.cast(0.0, dt)
                                    if qc < cap:
                                        dlog = -1.0 / (1.0 - qc)
                                    g_q = G[row, 0] * dlog + a * gw  # dL/dq_cut
                                    g_f = g_q * inv * (-0.5 * q)  # dL/df
                                    # softmax weights of the x-y log-sum-exp
                                    s_big = 1.0 / (1.0 + ex)
                                    s_small = ex * s_big
                                    s_a = s_big
                                    s_b = s_small
                                    if Bv > A:
                                        s_a = s_small
                                        s_b = s_big
                                    df_du = ti.Vector([2.0 / e1 * g * s_a, 2.0 / e1 * g * s_b, 2.0 / e1 * h], dt)
                                    for j in ti.static(range(3)):
                                        gu = g_f * df_du[j]
                                        g_u[j] += gu
                                        if ti.abs(t[j]) > floor:
                                            gt = gu / t[j]
                                            g_t[j] += gt
                                            for k in ti.static(range(3)):
                                                g_r[j, k] += gt * d[k]
                                    g_e1 += g_f * (-(g * lse * e2 + 2.0 * h * u[2]) / (e1 * e1))
                                    g_e2 += g_f * (g * lse / e1 - g * (e2 / e1) * (s_a * u[0] + s_b * u[1]) * 2.0 / (e2 * e2))
                g_m = -(R.transpose() @ g_t)  # t = R (x - m)
                for k in ti.static(range(3)):
                    g_tab[wi, k] = g_m[k]
                for j in ti.static(range(3)):
                    for k in ti.static(range(3)):
                        g_tab[wi, 3 + 3 * j + k] = g_r[j, k]
                    g_tab[wi, 12 + j] = -g_u[j]  # u_j = log|t_j| - log s_j
                g_tab[wi, 18] = g_e1
                g_tab[wi, 19] = g_e2
                g_tab[wi, 20] = g_a
                for k in ti.static(range(CG)):
                    g_sem[wi, k] = g_c[k]

        return bwd

    modes = (False, True) if C else (False,)
    fwd = {compact: make_fwd(compact) for compact in (False, True)}
    bwd = {(sg, compact): make_bwd(sg, compact) for sg in modes for compact in (False, True)}
    return fwd, bwd

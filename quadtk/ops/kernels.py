"""Taichi kernels of the mixture op: a gather forward and a hand-written backward.

Forward (``fwd``): one thread per tile of the grid walks the primitives binned to that tile
(:func:`quadtk.ops.support.bin_tiles`); for each it visits, column by column, only the voxel
rows that can lie inside the oriented support box, tests the box, evaluates the cut occupancy
and adds ``log(1 - q)``, ``a q`` and ``a q c`` into the tile's voxels. Tiles are disjoint, so
the adds need no atomics, and the order of primitives is fixed: results are deterministic.

Backward (``bwd``): one thread per primitive re-evaluates its pairs over the hull of its
support box, reads the upstream gradient of each voxel, accumulates the gradients of its
attributes in registers and stores them once.

Primitive attributes travel in a packed table ``(B, P, 21)``:
``[0:3] mean, [3:12] world-to-local rotation (row-major), [12:15] log scale,
[15:18] support-box half-extent, [18] eps1, [19] eps2, [20] opacity``; class probabilities
in ``(B, P, C)``. Kernels are built per (dtype, C) after ``ti.init`` and cached.
"""

# (no `from __future__ import annotations`: Taichi reads the annotations as objects)

from functools import lru_cache

from .reference import EXP_MAX, Q_CAP, T_FLOOR

TABLE_WIDTH = 21


@lru_cache(maxsize=None)
def build(dtype_name: str, num_classes: int):
    """Build the (fwd, bwd) kernels for ``dtype_name`` ("f32"/"f64") and ``num_classes`` (0 = none)."""
    import taichi as ti

    dt = ti.f32 if dtype_name == "f32" else ti.f64
    C = num_classes
    CV = max(C, 1)  # local vectors cannot be empty
    nd = lambda ndim, dtype=dt: ti.types.ndarray(dtype=dtype, ndim=ndim)  # noqa: E731

    use_fast = False  # polynomial exp/log measured slower than libm on x86-64 (see BENCHMARKS.md)

    @ti.func
    def exp_(x):
        """exp; in float32 a Cody-Waite reduction and a degree-7 polynomial (rel. error < 3e-7)."""
        r = ti.cast(0.0, dt)
        if ti.static(use_fast):
            y = ti.min(ti.max(x, -87.0), 88.0)
            n = ti.floor(y * 1.4426950408889634 + 0.5)
            f = y - n * 0.693145751953125 - n * 1.4286068203094172e-06
            poly = 1.0 + f * (1.0 + f * (0.5 + f * (1.0 / 6.0 + f * (1.0 / 24.0 + f * (
                1.0 / 120.0 + f * (1.0 / 720.0 + f * (1.0 / 5040.0)))))))
            r = poly * ti.bit_cast((ti.cast(n, ti.i32) + 127) << 23, ti.f32)
        else:
            r = ti.exp(x)
        return r

    @ti.func
    def log_(x):
        """log of a positive normal number; in float32 via the exponent bits and an atanh series."""
        r = ti.cast(0.0, dt)
        if ti.static(use_fast):
            bits = ti.bit_cast(x, ti.i32)
            e = ((bits >> 23) & 0xFF) - 127
            m = ti.bit_cast((bits & 0x007FFFFF) | 0x3F800000, ti.f32)
            if m > 1.4142135623730951:
                m *= 0.5
                e += 1
            z = (m - 1.0) / (m + 1.0)
            z2 = z * z
            poly = z * (2.0 + z2 * (2.0 / 3.0 + z2 * (2.0 / 5.0 + z2 * (2.0 / 7.0 + z2 * (2.0 / 9.0)))))
            r = ti.cast(e, ti.f32) * 0.6931471805599453 + poly
        else:
            r = ti.log(x)
        return r

    @ti.func
    def load(tab: ti.template(), b, p):
        """A primitive's mean, rotation, log-scales, box half-extents, eps1, eps2 and opacity."""
        m = ti.Vector([tab[b, p, 0], tab[b, p, 1], tab[b, p, 2]], dt)
        R = ti.Matrix.zero(dt, 3, 3)
        for j in ti.static(range(3)):
            for k in ti.static(range(3)):
                R[j, k] = tab[b, p, 3 + 3 * j + k]
        ls = ti.Vector([tab[b, p, 12], tab[b, p, 13], tab[b, p, 14]], dt)
        e = ti.Vector([tab[b, p, 15], tab[b, p, 16], tab[b, p, 17]], dt)
        return m, R, ls, e, tab[b, p, 18], tab[b, p, 19], tab[b, p, 20]

    @ti.func
    def column_range(m, R, e, x, y, oz, vz, z0, z1):
        """Voxel rows ``[lo, hi]`` of the column at (x, y) that can lie in the oriented box.

        Along the column ``t_j(z) = a_j + R_j2 z``; each ``|t_j| < e_j`` bounds z. The range is
        widened by one voxel: the box test of each voxel decides.
        """
        zlo = oz - 1e30
        zhi = oz + 1e30
        for j in ti.static(range(3)):
            a = R[j, 0] * (x - m[0]) + R[j, 1] * (y - m[1]) - R[j, 2] * m[2]
            r = R[j, 2]
            if ti.abs(r) > 1e-12:
                za = (-e[j] - a) / r
                zb = (e[j] - a) / r
                zlo = ti.max(zlo, ti.min(za, zb))
                zhi = ti.min(zhi, ti.max(za, zb))
            elif ti.abs(a) >= e[j]:
                zhi = zlo - 1.0
        lo = z1 + 1
        hi = z1
        if zhi >= zlo:
            # clamp in floating point first: the box can be unbounded (threshold 0)
            flo = ti.min(ti.max((zlo - oz) / vz - 0.5, z0 - 1.0), z1 + 1.0)
            fhi = ti.min(ti.max((zhi - oz) / vz - 0.5, z0 - 1.0), z1 + 1.0)
            lo = ti.max(z0, ti.cast(ti.floor(flo), ti.i32))
            hi = ti.min(z1, ti.cast(ti.ceil(fhi), ti.i32))
        return lo, hi

    @ti.func
    def in_box(t, e):
        return ti.abs(t[0]) < e[0] and ti.abs(t[1]) < e[1] and ti.abs(t[2]) < e[2]

    @ti.func
    def shape_terms(t, ls, e1, e2, floor, level):
        """u_j = log|t_j| - log s_j, the terms g, h of f = g + h and the log-sum-exp pieces.

        The z term comes first: where it alone reaches the cut-off level (f >= F means
        q <= tau) the x-y terms are skipped and g is returned as ``level``.
        """
        u = ti.Vector([0.0, 0.0, 0.0], dt)
        u[2] = log_(ti.max(ti.abs(t[2]), floor)) - ls[2]
        h = exp_(ti.min(2.0 / e1 * u[2], EXP_MAX))
        A = ti.cast(0.0, dt)
        Bv = ti.cast(0.0, dt)
        ex = ti.cast(0.0, dt)
        lse = ti.cast(0.0, dt)
        g = level
        if h < level:
            for j in ti.static(range(2)):
                u[j] = log_(ti.max(ti.abs(t[j]), floor)) - ls[j]
            k2 = 2.0 / e2
            A = k2 * u[0]
            Bv = k2 * u[1]
            ex = exp_(-ti.abs(A - Bv))
            lse = ti.max(A, Bv) + log_(1.0 + ex)
            g = exp_(ti.min(e2 / e1 * lse, EXP_MAX))
        return u, A, Bv, ex, lse, g, h

    @ti.kernel
    def fwd(
        tab: nd(3),
        sem: nd(3),
        ranges: nd(3, ti.i32),
        start: nd(1, ti.i32),
        prims: nd(1, ti.i32),
        log_free: nd(2),
        weight: nd(2),
        votes: nd(3),
        ox: dt, oy: dt, oz: dt, vx: dt, vy: dt, vz: dt,
        X: ti.i32, Y: ti.i32, Z: ti.i32,
        tx: ti.i32, ty: ti.i32, tz: ti.i32, TX: ti.i32, TY: ti.i32, TZ: ti.i32,
        tau: dt, floor: dt, cap: dt, level: dt,
    ):
        # One thread per tile; tiles are disjoint, so plain (non-atomic) adds into the outputs.
        B = log_free.shape[0]
        inv = 1.0 / (1.0 - tau)
        T = TX * TY * TZ
        ti.loop_config(block_dim=8)
        for b, tile in ti.ndrange(B, T):
            bx = tile // (TY * TZ) * tx
            by = tile // TZ % TY * ty
            bz = tile % TZ * tz
            for j in range(start[b * T + tile], start[b * T + tile + 1]):
                p = prims[j]
                m, R, ls, e, e1, e2, a = load(tab, b, p)
                c = ti.Vector.zero(dt, CV)
                for k in ti.static(range(C)):
                    c[k] = sem[b, p, k]
                x0 = ti.max(bx, ranges[b, p, 0])
                x1 = ti.min(bx + tx - 1, ranges[b, p, 1])
                y0 = ti.max(by, ranges[b, p, 2])
                y1 = ti.min(by + ty - 1, ranges[b, p, 3])
                z0 = ti.max(bz, ranges[b, p, 4])
                z1 = ti.min(bz + tz - 1, ranges[b, p, 5])
                for ix in range(x0, x1 + 1):
                    x = ox + (ix + 0.5) * vx
                    for iy in range(y0, y1 + 1):
                        y = oy + (iy + 0.5) * vy
                        lo, hi = column_range(m, R, e, x, y, oz, vz, z0, z1)
                        for iz in range(lo, hi + 1):
                            d = ti.Vector([x, y, oz + (iz + 0.5) * vz], dt) - m
                            t = R @ d
                            if in_box(t, e):
                                _, _, _, _, _, g, h = shape_terms(t, ls, e1, e2, floor, level)
                                qc = (exp_(-0.5 * (g + h)) - tau) * inv
                                if g + h < level and qc > 0:
                                    n = (ix * Y + iy) * Z + iz
                                    log_free[b, n] = log_free[b, n] + log_(1.0 - ti.min(qc, cap))
                                    aq = a * qc
                                    weight[b, n] = weight[b, n] + aq
                                    for k in ti.static(range(C)):
                                        votes[b, n, k] = votes[b, n, k] + aq * c[k]

    @ti.kernel
    def bwd(
        tab: nd(3),
        sem: nd(3),
        ranges: nd(3, ti.i32),
        g_log_free: nd(2),
        g_weight: nd(2),
        g_votes: nd(3),
        g_tab: nd(3),
        g_sem: nd(3),
        ox: dt, oy: dt, oz: dt, vx: dt, vy: dt, vz: dt,
        Y: ti.i32, Z: ti.i32,
        tau: dt, floor: dt, cap: dt, level: dt,
    ):
        # One thread per primitive: re-evaluate its pairs, accumulate in registers, store once.
        B = tab.shape[0]
        P = tab.shape[1]
        inv = 1.0 / (1.0 - tau)
        ti.loop_config(block_dim=4)
        for b, p in ti.ndrange(B, P):
            m, R, ls, e, e1, e2, a = load(tab, b, p)
            c = ti.Vector.zero(dt, CV)
            for k in ti.static(range(C)):
                c[k] = sem[b, p, k]
            g_t = ti.Vector([0.0, 0.0, 0.0], dt)  # sum of dL/dt
            g_r = ti.Matrix.zero(dt, 3, 3)  # sum of dL/dt_j * d_k
            g_u = ti.Vector([0.0, 0.0, 0.0], dt)  # sum of dL/du_j
            g_e1 = ti.cast(0.0, dt)
            g_e2 = ti.cast(0.0, dt)
            g_a = ti.cast(0.0, dt)
            g_c = ti.Vector.zero(dt, CV)
            for ix in range(ranges[b, p, 0], ranges[b, p, 1] + 1):
                x = ox + (ix + 0.5) * vx
                for iy in range(ranges[b, p, 2], ranges[b, p, 3] + 1):
                    y = oy + (iy + 0.5) * vy
                    lo, hi = column_range(m, R, e, x, y, oz, vz, ranges[b, p, 4], ranges[b, p, 5])
                    for iz in range(lo, hi + 1):
                        d = ti.Vector([x, y, oz + (iz + 0.5) * vz], dt) - m
                        t = R @ d
                        if in_box(t, e):
                            u, A, Bv, ex, lse, g, h = shape_terms(t, ls, e1, e2, floor, level)
                            q = exp_(-0.5 * (g + h))
                            qc = (q - tau) * inv
                            if g + h < level and qc > 0:
                                n = (ix * Y + iy) * Z + iz
                                gw = g_weight[b, n]
                                for k in ti.static(range(C)):
                                    gv = g_votes[b, n, k]
                                    gw += gv * c[k]
                                    g_c[k] += a * qc * gv
                                g_a += qc * gw
                                dlog = ti.cast(0.0, dt)
                                if qc < cap:
                                    dlog = -1.0 / (1.0 - qc)
                                g_q = g_log_free[b, n] * dlog + a * gw  # dL/dq_cut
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
                g_tab[b, p, k] = g_m[k]
            for j in ti.static(range(3)):
                for k in ti.static(range(3)):
                    g_tab[b, p, 3 + 3 * j + k] = g_r[j, k]
                g_tab[b, p, 12 + j] = -g_u[j]  # u_j = log|t_j| - log s_j
            g_tab[b, p, 18] = g_e1
            g_tab[b, p, 19] = g_e2
            g_tab[b, p, 20] = g_a
            for k in ti.static(range(C)):
                g_sem[b, p, k] = g_c[k]

    return fwd, bwd


# Re-exported for the backend: the kernels' numerical constants are the twin's.
CONSTANTS = {"floor": T_FLOOR, "cap": Q_CAP}

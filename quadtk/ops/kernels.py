"""Taichi kernels of the mixture op: a gather forward and a hand-written backward.

Forward (``fwd``): one thread per voxel walks the primitive list of its tile
(:func:`quadtk.ops.support.bin_tiles`), tests the oriented support box, evaluates the cut
occupancy and accumulates ``log_free``, ``weight`` and the class ``votes`` in registers; each
voxel is written once, without atomics.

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
    nd = lambda ndim, dtype=dt: ti.types.ndarray(dtype=dtype, ndim=ndim)  # noqa: E731

    @ti.func
    def local_coords(tab: ti.template(), b, p, x):
        d = ti.Vector([x[0] - tab[b, p, 0], x[1] - tab[b, p, 1], x[2] - tab[b, p, 2]])
        t = ti.Vector([0.0, 0.0, 0.0], dt)
        for j in ti.static(range(3)):
            t[j] = tab[b, p, 3 + 3 * j] * d[0] + tab[b, p, 4 + 3 * j] * d[1] + tab[b, p, 5 + 3 * j] * d[2]
        return d, t

    @ti.func
    def in_box(tab: ti.template(), b, p, t):
        return (
            ti.abs(t[0]) < tab[b, p, 15] and ti.abs(t[1]) < tab[b, p, 16] and ti.abs(t[2]) < tab[b, p, 17]
        )

    @ti.func
    def shape_terms(tab: ti.template(), b, p, t, floor):
        """u_j = log|t_j| - log s_j, the two terms g, h of f and the log-sum-exp pieces."""
        u = ti.Vector([0.0, 0.0, 0.0], dt)
        for j in ti.static(range(3)):
            u[j] = ti.log(ti.max(ti.abs(t[j]), floor)) - tab[b, p, 12 + j]
        e1 = tab[b, p, 18]
        e2 = tab[b, p, 19]
        k2 = 2.0 / e2
        A = k2 * u[0]
        Bv = k2 * u[1]
        mx = ti.max(A, Bv)
        ex = ti.exp(-ti.abs(A - Bv))
        lse = mx + ti.log(1.0 + ex)
        g = ti.exp(ti.min(e2 / e1 * lse, EXP_MAX))
        h = ti.exp(ti.min(2.0 / e1 * u[2], EXP_MAX))
        return u, A, Bv, ex, lse, g, h

    @ti.kernel
    def fwd(
        tab: nd(3),
        sem: nd(3),
        start: nd(1, ti.i32),
        prims: nd(1, ti.i32),
        log_free: nd(2),
        weight: nd(2),
        votes: nd(3),
        ox: dt, oy: dt, oz: dt, vx: dt, vy: dt, vz: dt,
        X: ti.i32, Y: ti.i32, Z: ti.i32,
        tx: ti.i32, ty: ti.i32, tz: ti.i32, TY: ti.i32, TZ: ti.i32, T: ti.i32,
        tau: dt, floor: dt, cap: dt,
    ):
        B = log_free.shape[0]
        inv = 1.0 / (1.0 - tau)
        for b, ix, iy, iz in ti.ndrange(B, X, Y, Z):
            x = ti.Vector([ox + (ix + 0.5) * vx, oy + (iy + 0.5) * vy, oz + (iz + 0.5) * vz], dt)
            tile = b * T + ((ix // tx) * TY + iy // ty) * TZ + iz // tz
            s_acc = ti.cast(0.0, dt)
            w_acc = ti.cast(0.0, dt)
            v_acc = ti.Vector.zero(dt, ti.max(C, 1))
            for j in range(start[tile], start[tile + 1]):
                p = prims[j]
                _, t = local_coords(tab, b, p, x)
                if in_box(tab, b, p, t):
                    _, _, _, _, _, g, h = shape_terms(tab, b, p, t, floor)
                    qc = (ti.exp(-0.5 * (g + h)) - tau) * inv
                    if qc > 0:
                        s_acc += ti.log(1.0 - ti.min(qc, cap))
                        aq = tab[b, p, 20] * qc
                        w_acc += aq
                        for k in ti.static(range(C)):
                            v_acc[k] += aq * sem[b, p, k]
            n = (ix * Y + iy) * Z + iz
            log_free[b, n] = s_acc
            weight[b, n] = w_acc
            for k in ti.static(range(C)):
                votes[b, n, k] = v_acc[k]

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
        tau: dt, floor: dt, cap: dt,
    ):
        B = tab.shape[0]
        P = tab.shape[1]
        inv = 1.0 / (1.0 - tau)
        ti.loop_config(block_dim=4)
        for b, p in ti.ndrange(B, P):
            a = tab[b, p, 20]
            e1 = tab[b, p, 18]
            e2 = tab[b, p, 19]
            c = ti.Vector.zero(dt, ti.max(C, 1))
            for k in ti.static(range(C)):
                c[k] = sem[b, p, k]
            g_t = ti.Vector([0.0, 0.0, 0.0], dt)  # sum of dL/dt
            g_r = ti.Matrix.zero(dt, 3, 3)  # sum of dL/dt_j * d_k
            g_u = ti.Vector([0.0, 0.0, 0.0], dt)  # sum of dL/du_j
            g_e1 = ti.cast(0.0, dt)
            g_e2 = ti.cast(0.0, dt)
            g_a = ti.cast(0.0, dt)
            g_c = ti.Vector.zero(dt, ti.max(C, 1))
            for ix in range(ranges[b, p, 0], ranges[b, p, 1] + 1):
                for iy in range(ranges[b, p, 2], ranges[b, p, 3] + 1):
                    for iz in range(ranges[b, p, 4], ranges[b, p, 5] + 1):
                        x = ti.Vector([ox + (ix + 0.5) * vx, oy + (iy + 0.5) * vy, oz + (iz + 0.5) * vz], dt)
                        d, t = local_coords(tab, b, p, x)
                        if in_box(tab, b, p, t):
                            u, A, Bv, ex, lse, g, h = shape_terms(tab, b, p, t, floor)
                            q = ti.exp(-0.5 * (g + h))
                            qc = (q - tau) * inv
                            if qc > 0:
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
                                    at = ti.abs(t[j])
                                    if at > floor:
                                        gt = gu / t[j]
                                        g_t[j] += gt
                                        for k in ti.static(range(3)):
                                            g_r[j, k] += gt * d[k]
                                g_e1 += g_f * (-(g * lse * e2 + 2.0 * h * u[2]) / (e1 * e1))
                                g_e2 += g_f * (g * lse / e1 - g * (e2 / e1) * (s_a * u[0] + s_b * u[1]) * 2.0 / (e2 * e2))
            for k in ti.static(range(3)):
                # t = R (x - m): dL/dm_k = -sum_j R_jk dL/dt_j
                g_tab[b, p, k] = -(tab[b, p, 3 + k] * g_t[0] + tab[b, p, 6 + k] * g_t[1] + tab[b, p, 9 + k] * g_t[2])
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

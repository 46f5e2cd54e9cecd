"""Initial superquadrics spread over the occupied voxels, class by class and object by object.

1. Each class's occupied voxels are split into connected components (26-neighbourhood; Open3D's
   DBSCAN on voxel indices): the objects of the class — every cone, every pedestrian. Thin
   parts of a thicker object (what a morphological opening with a 3x3x3 cube removes: anything
   under 3 voxels thick, such as a handle, a fin or a tree trunk under its crown) of at least
   ``THIN_PART_VOXELS`` voxels become objects of their own, and so do bars one voxel thick,
   straight or bent once, of at least ``THIN_BAR_VOXELS`` (an insect's leg, a pole); k-means
   over the whole object would never spend a primitive on them. A component that is thin
   through and through (a hollow building as LiDAR ground truth has it: one-voxel facades and a
   roof, empty inside; a wall; a plate) of that size is a thin object too. A thin object needs
   as many primitives as it has straight pieces (:func:`split_pieces`: its planes by RANSAC,
   each a bar cut at its bends or else cut by k-means until every piece fills its box; a
   hollow building gets its faces, a U-shaped handle of three bars four pieces, a leg two),
   and its primitives start on those pieces (:func:`cover_pieces`), as slabs:
   k-means over a shell cuts it into corner chunks whose primitives fill the empty inside.
2. Primitives are shared out among the classes present in proportion to ``count^0.75`` (small
   classes get relatively more), with at least one per component where the budget allows
   (every one-voxel cone gets its own, not the few their voxel count would earn; re-seeding
   rarely finds the rest: docs/design.md §9.5).
3. Within a class the same rule shares its primitives among its objects (with those minimums),
   and each object's voxels are split into that many clusters by k-means (k-means++ seeding;
   thin objects piece by piece).

A cluster becomes a primitive of its class with the cluster's mean, the principal axes of its
covariance as rotation, and semi-axes from the spread along them (a uniform box of half-width
``a`` has variance ``a^2 / 3``), scaled so that the primitive's own q = 0.5 level meets the
cluster's extent.
"""

from __future__ import annotations

import math

import torch

from ..core.classes import NUM_SEMANTIC

THIN_PART_VOXELS = 64  # thin parts at least this large are objects of their own
THIN_BAR_VOXELS = 32  # ... and so are bars one voxel thick with at most BAR_PIECES pieces this large
THIN_FILL = 0.45  # ... split into pieces that each fill at least this much of their box
MAX_THIN_PIECES = 8
BAR_PIECES = 2  # a straight bar, or one bent once (a leg at its knee)
LINE_RADIUS = 1.0  # voxels: a digital line's centres lie within ~0.71 of its axis, a junction voxel within 1
from ..core.grid import GridSpec
from ..core.superquadrics import ParamRanges, Superquadrics, matrix_to_quat


def allocate(counts: torch.Tensor, total: int, minimum: torch.Tensor | None = None) -> torch.Tensor:
    """Integers ``n_c`` summing to ``total`` (as far as ``counts`` allow), ``n_c ∝ counts^0.75``.

    Every entry with ``counts > 0`` gets at least ``minimum[c]`` (default 1; at least 1 and at
    most ``counts[c]``), as long as the minimums take at most half of ``total``; otherwise the
    minimums are served one primitive per entry per round, the largest counts first, until half
    of ``total`` (at least one per entry, as far as ``total`` goes) is spent, and the rest is
    shared as usual. ``n_c`` never exceeds ``counts[c]``; the excess goes to entries with room.
    """
    counts = counts.long()
    present = counts > 0
    out = torch.zeros_like(counts)
    if not present.any() or total <= 0:
        return out
    floor = present.long() if minimum is None else torch.minimum(minimum.long().clamp_min(1), counts) * present
    budget = max(total // 2, min(total, int(present.sum())))
    if int(floor.sum()) > budget:  # round-robin, largest first
        order = [c for c in torch.argsort(counts, descending=True).tolist() if floor[c] > 0]
        served = torch.zeros_like(floor)
        left = budget
        while left > 0:
            for c in order:
                if served[c] < floor[c] and left > 0:
                    served[c] += 1
                    left -= 1
        floor = served
        present = floor > 0
    w = counts.double().clamp_min(0) ** 0.75
    w[~present] = 0
    share = w / w.sum() * total
    # entries whose share is below their floor take the floor; the rest share what is left
    fixed = share <= floor.double()
    for _ in range(counts.numel()):
        left = total - int(floor[fixed].sum())
        free = present & ~fixed
        if not free.any():
            break
        share = torch.where(free, w / w[free].sum() * left, floor.double())
        grow = free & (share <= floor.double())
        if not grow.any():
            break
        fixed |= grow
    share = torch.where(fixed, floor.double(), share)
    out = torch.maximum(share.floor().long(), floor)
    rest = total - int(out.sum())
    if rest > 0:
        frac = torch.where(present & ~fixed, share - share.floor(), torch.full_like(share, -1.0))
        out[torch.argsort(frac, descending=True)[:rest]] += 1
    # never more primitives than voxels in a class: hand the excess to classes with room
    out = torch.minimum(out, counts.long())
    deficit = total - int(out.sum())
    while deficit > 0:
        room = counts.long() - out
        if int(room.sum()) == 0:
            break
        c = int(torch.argmax(room))
        give = min(deficit, int(room[c]))
        out[c] += give
        deficit -= give
    return out


def kmeans(points: torch.Tensor, k: int, gen: torch.Generator, iters: int = 10) -> torch.Tensor:
    """Cluster labels ``(M,)`` of ``(M, 3)`` points into ``k`` clusters (k-means++ seeding)."""
    M = points.shape[0]
    if k >= M:
        return torch.arange(M)
    # k-means++ seeding: each new centre drawn with probability ∝ squared distance to the
    # nearest chosen one, so separate objects of a class each get a centre
    centres = torch.empty(k, 3, dtype=points.dtype)
    centres[0] = points[torch.randint(M, (1,), generator=gen)]
    d2 = ((points - centres[0]) ** 2).sum(-1)
    for j in range(1, k):
        total = d2.sum()
        if total <= 0:
            centres[j:] = points[torch.randint(M, (k - j,), generator=gen)]
            break
        i = torch.multinomial(d2 / total, 1, generator=gen)
        centres[j] = points[i[0]]
        d2 = torch.minimum(d2, ((points - centres[j]) ** 2).sum(-1))
    assign = torch.zeros(M, dtype=torch.long)
    chunk = max(1, (1 << 21) // max(k, 1))  # distance blocks of 2M entries (16 MB in float64)
    reseeded = True
    for _ in range(iters):
        before = None if reseeded else assign.clone()
        # the nearest centre minimises |c|^2 - 2 p.c (|p|^2 is the same for every centre): one
        # matrix product, no square roots (in float64, far from any tie that would matter)
        c2 = (centres * centres).sum(1)
        for s in range(0, M, chunk):
            assign[s : s + chunk] = torch.addmm(c2, points[s : s + chunk], centres.T, alpha=-2.0).argmin(1)
        if before is not None and torch.equal(assign, before):
            # converged: the centres are the means of these same assignments and none was
            # re-seeded, so every remaining round would compute exactly this again
            break
        counts = torch.bincount(assign, minlength=k)
        sums = torch.zeros(k, 3, dtype=points.dtype).index_add_(0, assign, points)
        empty = counts == 0
        centres = torch.where(empty[:, None], centres, sums / counts.clamp_min(1)[:, None])
        reseeded = bool(empty.any())
        if reseeded:  # re-seed empty clusters at random points
            centres[empty] = points[torch.randint(M, (int(empty.sum()),), generator=gen)]
    return assign


def components(points: torch.Tensor) -> torch.Tensor:
    """Connected-component labels ``(M,)`` (0..K-1) of ``(M, 3)`` integer voxel indices,
    26-neighbourhood, numbered in the order of each component's first point.

    The edges join each point to its occupied neighbours (13 forward offsets on a padded index
    volume); labels start as the point indices and every round hooks each edge's two labels to
    the smaller one, then jumps pointers (a label takes its label's label) until nothing changes,
    so each point ends with the smallest index of its component. (The numbering is the one of a
    DBSCAN that visits the points in order, with radius sqrt(3) and one point per cluster.)
    """
    M = points.shape[0]
    if M == 0:
        return torch.zeros(0, dtype=torch.long)
    p = points.long() - points.long().min(0).values + 1  # one voxel of padding on each side
    sx, sy, sz = (p.max(0).values + 2).tolist()
    flat = (p[:, 0] * sy + p[:, 1]) * sz + p[:, 2]
    index = torch.full((sx * sy * sz,), -1, dtype=torch.long)
    index[flat] = torch.arange(M)
    ei, ej = [], []
    for dx in (0, 1):
        for dy in (-1, 0, 1) if dx else (0, 1):
            for dz in (-1, 0, 1) if (dx or dy) else (1,):
                nb = index[flat + (dx * sy + dy) * sz + dz]
                keep = nb >= 0
                ei.append(torch.nonzero(keep).reshape(-1))
                ej.append(nb[keep])
    ei, ej = torch.cat(ei), torch.cat(ej)
    lab = torch.arange(M)
    while True:
        low = torch.minimum(lab[ei], lab[ej])
        new = lab.clone()
        new.scatter_reduce_(0, lab[ei], low, "amin")  # hook the larger label onto the smaller
        new.scatter_reduce_(0, lab[ej], low, "amin")
        while True:  # pointer jumping
            jumped = new[new]
            if torch.equal(jumped, new):
                break
            new = jumped
        if torch.equal(new, lab):
            break
        lab = new
    return torch.unique(lab, return_inverse=True)[1]


def opening(mask: torch.Tensor) -> torch.Tensor:
    """Morphological opening of an ``(X, Y, Z)`` bool volume with a 3x3x3 cube (outside the grid
    counts as occupied, so the border does not erode)."""
    out = torch.zeros_like(mask)
    idx = torch.nonzero(mask)
    if idx.numel() == 0:
        return out
    # only the bounding box and a margin of 2 matter (a voxel's opening reads voxels within 2);
    # a margin voxel is empty, so its erosion is empty whatever the padding says
    lo = (idx.min(0).values - 2).clamp_min(0).tolist()
    hi = (idx.max(0).values + 3).tolist()
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    # the cube is the product of three 3-voxel segments: erode, then dilate, axis by axis, on
    # bool arrays (a quarter of max_pool3d's float memory and a ninth of its comparisons)
    x = mask[box].clone()
    for d in range(3):
        x = _along(x, d, torch.logical_and)
    for d in range(3):
        x = _along(x, d, torch.logical_or)
    out[box] = x
    return out


def _along(x: torch.Tensor, dim: int, op) -> torch.Tensor:
    """``x`` combined by ``op`` with both its neighbours along ``dim``; a neighbour outside the
    array is left out (erosion's border does not erode, dilation adds nothing from outside)."""
    out = x.clone()
    n = x.shape[dim]
    if n > 1:
        hi, lo = out.narrow(dim, 1, n - 1), out.narrow(dim, 0, n - 1)
        op(hi, x.narrow(dim, 0, n - 1), out=hi)
        op(lo, x.narrow(dim, 1, n - 1), out=lo)
    return out


def voxel_objects(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Objects of the voxels ``torch.nonzero(mask)``: connected components, with each thin part
    (removed by :func:`opening`, at least ``THIN_PART_VOXELS`` voxels, not the whole component)
    split off as an object of its own.

    Returns:
        ``(M,)`` object labels 0..K-1 and ``(K,)`` bool, which objects are thin: split-off parts
        and components thin through and through.
    """
    idx = torch.nonzero(mask)
    comp = components(idx)
    none = torch.zeros(int(comp.max()) + 1 if comp.numel() else 0, dtype=torch.bool)
    if idx.shape[0] < THIN_PART_VOXELS:
        return comp, none
    thin = ~opening(mask)[tuple(idx.T)]
    # a component that is thin through and through (a facade shell, a wall, a plate) is a thin
    # object of its own when large enough: it needs one primitive per straight piece
    thick_comp = torch.zeros(none.numel(), dtype=torch.bool)
    thick_comp[comp[~thin]] = True
    whole = ~thick_comp & (torch.bincount(comp, minlength=none.numel()) >= THIN_PART_VOXELS)
    if not thin.any() or thin.all():
        return comp, whole
    sub = components(idx[thin])
    size = torch.bincount(sub)
    big = size >= THIN_PART_VOXELS
    # smaller bars count too (a leg, an antenna, a pole: one voxel thick, straight or bent once):
    # k-means over the whole object would not give them a primitive, and one thin primitive per
    # straight piece covers them
    bar = torch.zeros_like(big)
    points = idx[thin].double()
    for j in torch.nonzero(~big & (size >= THIN_BAR_VOXELS)).reshape(-1).tolist():
        bar[j] = _bar_pieces(points[sub == j], 1.0, BAR_PIECES) is not None
    # a thin part is split off only if its component also has thick voxels
    has_thick = thick_comp[comp[thin]]
    split = (big | bar)[sub] & has_thick
    if not split.any():
        return comp, none
    out = comp.clone()
    k = none.numel()
    out[torch.nonzero(thin).reshape(-1)[split]] = k + torch.unique(sub[split], return_inverse=True)[1]
    is_thin = torch.arange(int(out.max()) + 1) >= k
    # components thin through and through are thin objects here only where a part of at least
    # THIN_PART_VOXELS was split off as well (the rule before bars counted; making them thin
    # objects in every class costs the default scene's manmade IoU 0.9999 -> 0.9955 at P = 1600)
    if bool((big[sub] & has_thick).any()):
        is_thin[:k] = whole
    used, out = torch.unique(out, return_inverse=True)
    return out, is_thin[used]


def box_fill(points: torch.Tensor, voxel: float) -> float:
    """How much of its bounding box (extents to the voxel faces; the tighter of the axis-aligned
    and the principal-axes box) a set of voxel centres ``(M, 3)`` fills: 1 for a box-shaped set,
    ~0.5 for a ball, less for an L or a U."""
    if points.shape[0] < 3:
        return 1.0
    p = points.double() - points.double().mean(0)
    fills = []
    for proj in (p, p @ torch.linalg.eigh(p.T @ p)[1]):
        extent = proj.max(0).values - proj.min(0).values + voxel
        fills.append(float(points.shape[0] * voxel**3 / extent.prod()))
    return max(fills)


def is_straight_piece(points: torch.Tensor, voxel: float) -> bool:
    """Whether voxel centres ``(M, 3)`` make one straight piece for a primitive: they fill at
    least ``THIN_FILL`` of their box (:func:`box_fill`) or are a straight line one voxel thick
    (:func:`is_line`; a one-voxel line that runs diagonally fills only about a quarter of any box
    around it, yet one thin primitive covers it)."""
    return box_fill(points, voxel) >= THIN_FILL or is_line(points, voxel)


def is_line(points: torch.Tensor, voxel: float) -> bool:
    """Whether voxel centres ``(M, 3)`` are a straight line one voxel thick: every centre within
    ``LINE_RADIUS`` voxels of their principal axis, and one voxel per voxel of length (a strip
    two voxels wide has two)."""
    if points.shape[0] < 3:
        return True
    p = points.double() - points.double().mean(0)
    axis = torch.linalg.eigh(p.T @ p)[1][:, -1]
    along = p @ axis
    off = p - along[:, None] * axis
    one_per_step = points.shape[0] <= float(along.max() - along.min()) / voxel + 2
    return one_per_step and bool(off.norm(dim=1).max() <= LINE_RADIUS * voxel * (1 + 1e-9))


def _planes(points: torch.Tensor, voxel: float, seed: int) -> torch.Tensor:
    """Plane labels ``(M,)`` of a thin object's voxel centres ``(M, 3)``: the largest plane found
    by RANSAC (:func:`ransac_plane`, inliers within half a voxel: one layer of voxels), then
    the largest among the rest, and so on while a plane holds at least ``max(8, 5 %)`` of the
    points, at most ``MAX_THIN_PIECES`` planes. A plane parallel to an earlier one whose points
    lie within a voxel of it (on average) is another layer of the same plate and joins it.
    Points left over join the plane of their nearest labelled point. A hollow box (facades and a
    roof) gives its faces. ``seed`` seeds the sampling: the same points give the same planes."""
    import numpy as np

    M = points.shape[0]
    labels = torch.full((M,), -1, dtype=torch.long)
    if M < 8:
        return torch.zeros(M, dtype=torch.long)
    rng = np.random.default_rng(seed)
    xyz = points.double().numpy()
    rest = np.arange(M)
    least = max(8, int(0.05 * M))
    found: list[tuple[np.ndarray, float]] = []  # (unit normal, offset) of each plane
    for _ in range(4 * MAX_THIN_PIECES):
        if rest.size < least or len(found) >= MAX_THIN_PIECES:
            break
        normal, offset, inliers = ransac_plane(xyz[rest], 0.5 * voxel, rng)
        if len(inliers) < least:
            break
        pts = xyz[rest[inliers]]
        j = next((i for i, (n0, d0) in enumerate(found)
                  if abs(float(n0 @ normal)) > 0.9 and float(np.abs(pts @ n0 + d0).mean()) <= 1.05 * voxel), None)
        if j is None:
            j = len(found)
            found.append((normal, offset))
        labels[torch.from_numpy(rest[inliers])] = j
        rest = np.delete(rest, inliers)
    if (labels < 0).all():
        return torch.zeros(M, dtype=torch.long)
    left = labels < 0
    if left.any():
        done = torch.nonzero(~left).reshape(-1)
        near = torch.cdist(points[left].double(), points[done].double()).argmin(1)
        labels[left] = labels[done[near]]
    return labels


def ransac_plane(xyz, threshold: float, rng, iterations: int = 200, chunk: int = 1 << 22):
    """The plane through the most of the points ``xyz`` ``(M, 3)``: ``iterations`` planes through
    three random points, the one with the most points within ``threshold`` (the first on ties),
    refitted by least squares to those inliers, whose inliers are returned.

    Returns ``(unit normal (3,), offset d, inlier indices)`` with ``normal . x + d = 0``.
    """
    import numpy as np

    M = xyz.shape[0]
    tri = rng.integers(0, M, size=(iterations, 3))
    a, b, c = xyz[tri[:, 0]], xyz[tri[:, 1]], xyz[tri[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n = n / np.where(ok, norm, 1.0)[:, None]
    d = -(n * a).sum(1)
    counts = np.zeros(iterations, dtype=np.int64)
    step = max(1, chunk // max(M, 1))
    for i in range(0, iterations, step):
        dist = np.abs(xyz @ n[i:i + step].T + d[i:i + step])  # (M, k)
        counts[i:i + step] = (dist < threshold).sum(0)
    counts[~ok] = -1
    best = int(np.argmax(counts))
    if counts[best] < 3:
        return np.array([0.0, 0.0, 1.0]), 0.0, np.zeros(0, dtype=np.int64)
    inl = np.nonzero(np.abs(xyz @ n[best] + d[best]) < threshold)[0]
    centre = xyz[inl].mean(0)
    normal = np.linalg.svd(xyz[inl] - centre, full_matrices=False)[2][-1]  # least-squares plane
    offset = -float(normal @ centre)
    refit = np.nonzero(np.abs(xyz @ normal + offset) < threshold)[0]
    if refit.size >= inl.size:
        return normal, offset, refit
    return n[best], float(d[best]), inl


def split_pieces(points: torch.Tensor, voxel: float, gen: torch.Generator) -> torch.Tensor:
    """Piece labels ``(M,)`` of a thin object (a thin part, a facade shell, a plate): its planes
    (:func:`_planes`), each a one-voxel bar cut at its bends (:func:`_bar_pieces`) or else cut
    into the fewest k-means clusters that are each straight (:func:`is_straight_piece`; a flat U
    of three bars is one plane and three to five pieces: k-means cuts at the corners), at most
    ``MAX_THIN_PIECES`` pieces in all (the largest planes first).
    One primitive per piece is the object's minimum, and the pieces are where its primitives
    start (:func:`initialize`)."""
    seed = int(torch.randint(2**31 - 1, (1,), generator=gen))
    planes = _planes(points, voxel, seed)
    order = torch.argsort(torch.bincount(planes), descending=True).tolist()  # every plane is non-empty
    out = torch.zeros_like(planes)
    n = 0
    for rank, j in enumerate(order):
        sel = torch.nonzero(planes == j).reshape(-1)
        pts = points[sel]
        room = max(1, MAX_THIN_PIECES - n - (len(order) - rank - 1))  # leave one for each plane to come
        assign = _bar_pieces(pts, voxel, room)
        if assign is not None:  # a bent bar: cut at its bends
            out[sel] = n + assign
            n = int(out.max()) + 1
            continue
        assign = torch.zeros(sel.numel(), dtype=torch.long)
        for k in range(2, min(room, sel.numel() - 1) + 1):
            if all(is_straight_piece(pts[assign == i], voxel) for i in range(k - 1)):
                break
            assign = kmeans(pts, k, gen)
        out[sel] = n + torch.unique(assign, return_inverse=True)[1]
        n = int(out.max()) + 1
    return out


def _segment_distance(points: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distances ``(M,)`` of ``points`` to the segment from ``a`` to ``b``."""
    d = b - a
    t = ((points - a) @ d / (d @ d).clamp_min(1e-12)).clamp(0.0, 1.0)
    return (points - a - t[:, None] * d).norm(dim=1)


def _bar_pieces(points: torch.Tensor, voxel: float, room: int) -> torch.Tensor | None:
    """Piece labels ``(M,)`` of a bar one voxel thick, straight or with bends (a leg, a bent
    pipe): straight lines (:func:`is_line`) cut where the bar is farthest from the chord between
    its ends, recursively, at most ``room`` pieces; None when ``points`` are no such bar (k-means
    cuts them instead)."""
    labels = torch.zeros(points.shape[0], dtype=torch.long)
    todo = [0]
    while todo:
        j = todo.pop()
        idx = torch.nonzero(labels == j).reshape(-1)
        pts = points[idx].double()
        if is_line(pts, voxel):
            continue
        if int(labels.max()) + 2 > room or pts.shape[0] < 4:
            return None
        a = pts[(pts - pts.mean(0)).norm(dim=1).argmax()]  # the ends: the farthest pair, roughly
        b = pts[(pts - a).norm(dim=1).argmax()]
        knee = pts[_segment_distance(pts, a, b).argmax()]
        da, db = _segment_distance(pts, a, knee), _segment_distance(pts, knee, b)
        if float(torch.minimum(da, db).max()) > LINE_RADIUS * voxel * (1 + 1e-9):  # not a polyline
            return None
        second = db < da
        if bool(second.all()) or not bool(second.any()):
            return None
        new = int(labels.max()) + 1
        labels[idx[second]] = new
        todo += [j, new]
    return labels


def pieces(points: torch.Tensor, voxel: float, gen: torch.Generator) -> int:
    """How many straight pieces a thin object has (:func:`split_pieces`)."""
    return int(split_pieces(points, voxel, gen).max()) + 1 if points.shape[0] else 0


def cover_pieces(points: torch.Tensor, piece: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    """Cluster labels ``(M,)`` (-1 = no cluster) putting ``n`` clusters on a thin object's pieces
    ``piece`` ``(M,)``: one per piece when ``n`` equals their number; with more, the pieces share
    them (:func:`allocate`) and k-means splits each piece; with fewer, the ``n`` largest pieces get
    one each and the rest wait for the fitter's re-seeding (a blob over a whole shell would cover
    its empty inside)."""
    share = allocate(torch.bincount(piece), n)  # fewer than pieces: one each, largest first
    out = torch.full_like(piece, -1)
    m = 0
    for j in torch.nonzero(share).reshape(-1).tolist():
        sel = torch.nonzero(piece == j).reshape(-1)
        out[sel] = m + kmeans(points[sel], int(share[j]), gen)
        m = int(out.max()) + 1
    return out


def cluster_primitives(points: torch.Tensor, assign: torch.Tensor, voxel: float, eps1: float, ranges: ParamRanges):
    """Means ``(K, 3)``, scales ``(K, 3)`` and rotation matrices ``(K, 3, 3)`` (proper rotations:
    their columns are the local axes) of primitives covering the clusters of ``points``
    ``(M, 3)``: the non-empty ones among ``assign`` ``(M,)`` = 0, 1, ..., in that order. Each
    primitive's box is its cluster's principal-axes box (a cluster of fewer than 3 points: the
    world axes, half a voxel). Points labelled -1 belong to no cluster."""
    if bool((assign < 0).any()):
        inside = torch.nonzero(assign >= 0).reshape(-1)
        points, assign = points.index_select(0, inside), assign.index_select(0, inside)
    if assign.numel() == 0:
        empty = points.new_zeros(0, 3)
        return empty, empty.double(), points.new_zeros(0, 3, 3)
    k = int(assign.max()) + 1
    n = torch.bincount(assign, minlength=k)
    keep = torch.nonzero(n).reshape(-1)
    pts = points.double()
    n64 = n.clamp_min(1).double()[:, None]
    mean = torch.zeros(k, 3, dtype=torch.float64).index_add_(0, assign, pts) / n64
    d = pts - mean.index_select(0, assign)
    cov = torch.zeros(k, 3, 3, dtype=torch.float64).index_add_(0, assign, d[:, :, None] * d[:, None, :])
    cov = cov / (n64[:, :, None] - 1).clamp_min(1) + 1e-9 * torch.eye(3, dtype=torch.float64)
    mean, cov, n = mean[keep], cov[keep], n[keep]
    evals, evecs = torch.linalg.eigh(cov)
    small = n < 3
    evals = torch.where(small[:, None], torch.zeros_like(evals), evals)
    evecs = torch.where(small[:, None, None], torch.eye(3, dtype=torch.float64), evecs)
    flip = torch.linalg.det(evecs) < 0
    evecs[:, :, 0] = torch.where(flip[:, None], -evecs[:, :, 0], evecs[:, :, 0])
    half = torch.sqrt(3.0 * evals.clamp_min(0)) + 0.5 * voxel  # half-widths of each cluster's box
    level = (2.0 * math.log(2.0)) ** (eps1 / 2.0)  # q = 0.5 where |t/s| = level on an axis
    scales = (half / level).clamp(ranges.scale_min, ranges.scale_max)
    return mean.to(points.dtype), scales, evecs.to(points.dtype)


def initialize(
    labels: torch.Tensor,
    grid: GridSpec,
    num_primitives: int,
    *,
    valid: torch.Tensor | None = None,
    eps: float = 0.5,
    ranges: ParamRanges = ParamRanges(),
    seed: int = 0,
    dtype=torch.float32,
) -> Superquadrics:
    """``(1, P)`` superquadrics covering the occupied voxels of ``labels`` ``(X, Y, Z)``.

    Args:
        labels: integer labels 0..17 (classes 1..16 count as occupied; noise and empty do not).
        valid: optional bool mask of voxels that count.
        eps: initial eps1 = eps2.
    """
    gen = torch.Generator().manual_seed(seed)
    lab = labels.long()
    occ = (lab >= 1) & (lab <= 16)
    if valid is not None:
        occ &= valid.bool()
    counts = torch.bincount(lab[occ].reshape(-1), minlength=NUM_SEMANTIC)
    counts[0] = 0
    centres = grid.centers(dtype=torch.float64)
    voxel = min(grid.voxel_size)
    # the objects of each class: (voxel centres, object labels, object sizes, minimum primitives
    # per object); centres and labels in the order of torch.nonzero(mask)
    # and the piece labels of each thin object's voxels
    objects: dict[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, dict]] = {}
    need = torch.zeros_like(counts)
    for c in torch.nonzero(counts).reshape(-1).tolist():
        mask = occ & (lab == c)
        obj, is_thin = voxel_objects(mask)
        pts = centres[mask]
        sizes = torch.bincount(obj)
        floor = torch.ones_like(sizes)
        parts = {}
        for o in torch.nonzero(is_thin).reshape(-1).tolist():
            parts[o] = split_pieces(pts[obj == o], voxel, gen)
            floor[o] = int(parts[o].max()) + 1
        objects[c] = (pts, obj, sizes, floor, parts)
        need[c] = floor.sum()
    alloc = allocate(counts, num_primitives, minimum=need)
    means, scales, quats, classes = [], [], [], []
    for c in torch.nonzero(alloc).reshape(-1).tolist():
        pts, obj, sizes, floor, parts = objects[c]
        per_object = allocate(sizes, int(alloc[c]), minimum=floor)
        for o in torch.nonzero(per_object).reshape(-1).tolist():
            opts = pts[obj == o]
            if o in parts:
                assign = cover_pieces(opts, parts[o], int(per_object[o]), gen)
            else:
                assign = kmeans(opts, int(per_object[o]), gen)
            m, s, rot = cluster_primitives(opts, assign, voxel, eps, ranges)
            means += list(m)
            scales += list(s)
            quats += list(rot)
            classes += [c] * m.shape[0]
    n = len(means)
    quats = list(matrix_to_quat(torch.stack(quats))) if quats else []  # all rotations at once
    if n < num_primitives:  # too few voxels: the rest start small and faint at random voxels
        extra = num_primitives - n
        pool = centres[occ] if occ.any() else centres.reshape(-1, 3)
        pick = pool[torch.randint(pool.shape[0], (extra,), generator=gen)]
        means += list(pick)
        scales += [torch.full((3,), max(ranges.scale_min, voxel), dtype=torch.float64)] * extra
        quats += [torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)] * extra
        classes += [int(torch.argmax(counts))] * extra
    cls = torch.tensor(classes)
    sem = torch.full((len(classes), NUM_SEMANTIC), 0.1 / (NUM_SEMANTIC - 1), dtype=torch.float64)
    sem[torch.arange(len(classes)), cls] = 0.9
    opacity = torch.full((len(classes),), 0.9, dtype=torch.float64)
    opacity[n:] = 0.2
    sq = Superquadrics(
        means=torch.stack(means)[None].double(),
        scales=torch.stack(scales)[None].double(),
        quats=torch.stack(quats)[None].double(),
        eps1=torch.full((1, len(classes)), eps, dtype=torch.float64),
        eps2=torch.full((1, len(classes)), eps, dtype=torch.float64),
        opacity=opacity[None],
        semantics=sem[None],
    )
    return sq.to(dtype)

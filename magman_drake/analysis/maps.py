"""Force maps of the platform (thesis fig. 4.1 and 6.2): what force the coils can exert where.

Pure NumPy, vectorised over points.  Every map is a function of the ball
position ``r`` only and of the force model ``F = G(r) v`` with the coil
activations ``0 <= v <= 1`` (eq. 1.8, 1.14).  For a fixed ``r`` the set of
achievable forces is the zonotope ``Z(r) = G(r) [0, 1]^K`` (a Minkowski sum of
the segments ``[0, G_n(r)]``), and the force's position derivative
``d(G v)/dr = sum_n v_n dG_n/dr`` ranges over a zonotope of 2x2 matrices.
The maps are:

* :func:`max_force_magnitude` - ``max |G v|`` over the box (fig. 4.1 (a)), exact.
* :func:`force_x_range` - ``max G_x v`` and ``min G_x v`` (fig. 6.2), exact.
* :func:`max_force_derivative` - ``max ||d(G v)/dr||_F`` (fig. 4.1 (b)), exact
  over the nearest coils, with a certified upper bound for the rest.

:func:`force_maps` evaluates them on a grid over the plate and
:func:`plot_force_maps` draws them.  Forces are in N (plots in mN),
derivatives in N/m, positions in m.
"""

from __future__ import annotations

from magman_drake.atomic import save_figure
from magman_drake.errors import MagmanError
import os
from collections.abc import Mapping

import numpy as np

from magman_drake.model.platform import Platform

_CHUNK = 512  # points per vectorised block (bounds the temporary arrays to ~10-40 MB)


class MapError(MagmanError):
    """Bad input to a map function (one line naming the argument)."""


def _points(points) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim == 1 and p.shape == (2,):
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 2:
        raise MapError(f"points must be an array of shape (P, 2) in metres, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise MapError("points must be finite")
    return p


def _columns(platform: Platform, pts: np.ndarray) -> np.ndarray:
    """G_n(r) for every point and coil as (P, K, 2) [N]."""
    return np.transpose(platform.G(pts), (0, 2, 1))


# ---------------------------------------------------------------------------
# max |F|

def max_force_magnitude(platform: Platform, points, return_activation: bool = False):
    """Largest force magnitude [N] reachable at each point with 0 <= v <= 1.

    Args:
        platform: the force model (all ``platform.num_coils`` coils take part).
        points: ball positions [m], shape (P, 2) (or (2,)).
        return_activation: also return an activation attaining the maximum.
    Returns:
        ``fmax`` (P,) [N]; with ``return_activation`` also ``v`` (P, K) in {0, 1}
        with ``|G(r_p) v_p| = fmax_p``.

    What is computed, and why it is exact: ``|z| = max_{|e|=1} e.z``, so
    ``max_{z in Z} |z| = max_e h(e)`` with the support function
    ``h(e) = max_v e.G v = sum_n max(0, e.G_n)``.  As the direction angle
    turns, the set ``S(e) = {n : e.G_n > 0}`` changes only where ``e`` is
    perpendicular to some ``G_n``, i.e. at the 2K break angles
    ``angle(G_n) +- pi/2``.  Between two consecutive break angles ``S`` is fixed
    and ``h(e) = e.V_S`` with the zonotope vertex ``V_S = sum_{n in S} G_n``,
    so ``max h`` over that arc is at most ``|V_S|``; and ``|V_S|`` is itself
    achieved (v = indicator of S), so it is at most ``max h``.  Hence
    ``max |G v| = max over the 2K arcs of |V_S|``: we sort the break angles,
    take S in the middle of the widest arc and walk once round the circle,
    adding ``G_n`` at ``angle(G_n) - pi/2`` and removing it at
    ``angle(G_n) + pi/2``, and return the largest ``|V_S|`` met.  (Coincident
    break angles only add intermediate 0/1 sets, which are attained points
    of Z and so cannot exceed the maximum.)  No direction sampling or
    refinement is needed; the result is exact to floating-point round-off.
    Cost O(P K log K).
    """
    pts = _points(points)
    g_all = _columns(platform, pts)
    P, k = g_all.shape[:2]
    rows = np.arange(P)
    phi = np.arctan2(g_all[..., 1], g_all[..., 0])  # (P, K)
    ang = np.mod(np.concatenate([phi - 0.5 * np.pi, phi + 0.5 * np.pi], axis=1), 2 * np.pi)
    coil = np.concatenate([np.arange(k), np.arange(k)])  # event -> coil
    sign = np.concatenate([np.ones(k), -np.ones(k)])  # entering (+) at angle - pi/2, leaving (-) at + pi/2
    order = np.argsort(ang, axis=1)
    ang = np.take_along_axis(ang, order, axis=1)
    gap = np.diff(np.concatenate([ang, ang[:, :1] + 2 * np.pi], axis=1), axis=1)
    # Start inside the widest arc (>= pi/K wide, so its active set is unambiguous) ...
    j0 = np.argmax(gap, axis=1)
    theta0 = ang[rows, j0] + 0.5 * gap[rows, j0]
    # (from the angles, not from e.G_n, so that it agrees with the events even where G_n = 0)
    s0 = (np.cos(theta0[:, None] - phi) > 0.0).astype(float)  # (P, K)
    v0 = np.einsum("pk,pka->pa", s0, g_all)
    # ... then walk once round the circle: each break angle adds or removes one G_n.
    roll = (j0[:, None] + 1 + np.arange(2 * k)[None, :]) % (2 * k)
    ev = np.take_along_axis(order, roll, axis=1)  # events in angular order after theta0
    ev_coil, ev_sign = coil[ev], sign[ev]
    delta = ev_sign[..., None] * g_all[rows[:, None], ev_coil]  # (P, 2K, 2)
    verts = v0[:, None, :] + np.cumsum(delta, axis=1)  # vertex after each event (the last is v0 again)
    norms = np.linalg.norm(verts, axis=-1)
    best = np.argmax(norms, axis=1)
    out = norms[rows, best]
    v_out = None
    if return_activation:
        v_out = s0.copy()
        upto = np.arange(2 * k)[None, :] <= best[:, None]
        np.add.at(v_out, (np.broadcast_to(rows[:, None], ev.shape)[upto], ev_coil[upto]), ev_sign[upto])
    return (out, v_out) if return_activation else out


# ---------------------------------------------------------------------------
# range of Fx

def force_x_range(platform: Platform, points):
    """Largest and smallest x-force [N] reachable at each point with 0 <= v <= 1 (fig. 6.2).

    ``F_x = sum_n G_{n,x}(r) v_n`` is linear in v, so over the box its maximum
    is ``sum_n max(0, G_{n,x})`` (every pushing coil fully on) and its minimum
    ``sum_n min(0, G_{n,x})``.  Exact.

    Args:
        points: (P, 2) [m].
    Returns:
        ``(fx_max (P,), fx_min (P,))`` [N]; ``fx_max >= 0 >= fx_min``.
    """
    pts = _points(points)
    gx = platform.G(pts)[:, 0, :]  # (P, K)
    return np.clip(gx, 0.0, None).sum(axis=1), np.clip(gx, None, 0.0).sum(axis=1)


# ---------------------------------------------------------------------------
# max ||dF/dr||_F

_SQRT2 = np.sqrt(2.0)


def _derivative_generators(platform: Platform, pts: np.ndarray) -> np.ndarray:
    """dG_n/dr as vectors w_n in R^3 with |w_n| = ||dG_n/dr||_F: (P, K, 3) [N/m].

    dG_n/dr is the Hessian of a potential (G_n = -(c/4) grad |r - r_n|^-2 up to
    d^2), hence symmetric, and ``(D11, D22, sqrt(2) D12)`` is an isometry of
    symmetric 2x2 matrices with the Frobenius norm onto R^3.
    """
    dg = platform.dG(pts)  # (P, 2, 2, K), dg[p, a, b, n] = dG_{a,n}/dr_b
    d12 = 0.5 * (dg[:, 0, 1, :] + dg[:, 1, 0, :])
    return np.stack([dg[:, 0, 0, :], dg[:, 1, 1, :], _SQRT2 * d12], axis=-1)


def _pairs(n: int):
    i, j = np.triu_indices(n, k=1)
    return i, j


def _norm(a: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis."""
    return np.sqrt(np.sum(a * a, axis=-1))


def _vertex(v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """sum_n v[p, n] w[p, n, :] for v (P, K), w (P, K, d): (P, d)."""
    return (v[:, None, :] @ w)[:, 0]


def _local_search(w: np.ndarray, v: np.ndarray, max_iterations: int) -> np.ndarray:
    """Ascend |W v| over vertices v in {0,1}^K, vectorised over points.

    Alternates (a) the support step ``v <- [e.w_n > 0]`` with ``e = W v / |W v|``
    and (b) the best single-coil flip, accepting a move only if it strictly
    increases ``|W v|``; stops at a vertex that neither step improves.

    Args:
        w: (P, K, d) generators; v: (P, K) start vertices.
    """
    v = v.copy()
    vert = _vertex(v, w)
    val = _norm(vert)
    rows = np.arange(len(v))
    wt = np.swapaxes(w, 1, 2)
    for _ in range(max_iterations):
        # (a) support step
        e = vert / np.maximum(val, 1e-300)[:, None]
        v_a = ((e[:, None, :] @ wt)[:, 0] > 0.0).astype(float)
        vert_a = _vertex(v_a, w)
        val_a = _norm(vert_a)
        ok = val_a > val * (1 + 1e-13)
        v = np.where(ok[:, None], v_a, v)
        vert = np.where(ok[:, None], vert_a, vert)
        val = np.where(ok, val_a, val)
        # (b) best single flip: V + (1 - 2 v_n) w_n
        flipped = vert[:, None, :] + (1.0 - 2.0 * v)[..., None] * w  # (P, K, d)
        fval = _norm(flipped)
        n_best = np.argmax(fval, axis=1)
        ok_b = fval[rows, n_best] > val * (1 + 1e-13)
        if not ok.any() and not ok_b.any():
            break
        idx = rows[ok_b]
        v[idx, n_best[ok_b]] = 1.0 - v[idx, n_best[ok_b]]
        vert[ok_b] = flipped[idx, n_best[ok_b]]
        val[ok_b] = fval[idx, n_best[ok_b]]
    return v


def max_force_derivative(platform: Platform, points, num_exact_coils: int = 16,
                         return_activation: bool = False, return_bound: bool = False,
                         num_starts: int = 8, max_refine_iterations: int = 50):
    """Largest magnitude of the force's position derivative [N/m] at each point (fig. 4.1 (b)).

    Computes ``D(r) = max_{0<=v<=1} || d(G(r) v)/dr ||_F`` (the quantity of eq. 4.7),
    where ``d(G v)/dr = sum_n v_n dG_n/dr`` (v held fixed).

    Method.  Writing each symmetric 2x2 ``dG_n/dr`` as ``w_n`` in R^3
    (Frobenius norm = Euclidean norm), the reachable derivatives form the 3-D
    zonotope ``{W v}``, and ``D = max_{|e|=1} sum_n max(0, e.w_n)``, attained at
    a vertex.  Every vertex of a 3-D zonotope is ``sum_{n: e.w_n > 0} w_n`` for
    a direction ``e`` in a cell of the arrangement of the great circles
    ``e.w_n = 0`` on the sphere, and every cell has a corner where two circles
    cross, ``e = +-(w_i x w_j)``.  So the vertices are enumerated exactly by
    taking every pair (i, j), both signs, the coils strictly on the positive side
    of ``e`` plus each of the four in/out choices for i and j.

    1. This enumeration is done exactly for the ``num_exact_coils`` coils
       nearest to the point (O(L^3) per point; L = 16 gives 240 pair
       directions).  To put the generators in general position (on grid lines
       several ``w_n`` are exactly coplanar) the enumeration uses ``w_n``
       perturbed by a fixed relative 1e-9; the chosen set is then re-evaluated
       with the true ``w_n``.  Result: ``D_near``, the exact maximum over the
       near coils (to ~1e-9 relative).
    2. From each of the ``num_starts`` best near vertices all K coils are switched on where ``e.w_n > 0``
       (``e`` = the vertex's direction), then a local search over vertices of
       the full zonotope alternates the support step ``e <- W v / |W v|``,
       ``v <- [e.w > 0]`` and the best single-coil flip, each accepted only if
       it increases ``|W v|``, until neither improves; the best end point wins.  The returned value ``D`` is ``|W v|`` for that
       vertex of the full zonotope, so it is attained and
       ``D_near <= D <= D_true``.
    3. ``D_true <= D_near + sum_{far coils} |w_n|`` (the far coils can add at
       most their lengths to the support function).  This certified upper
       bound is returned with ``return_bound``; on the default platform the
       gap is tiny compared with D (see tests).  With
       ``num_exact_coils >= K`` the result is exact.

    Args:
        points: (P, 2) [m].
        num_exact_coils: L, coils enumerated exactly (>= 1).
        num_starts: local-search starts (best near vertices) per point.
        return_activation: also return the attaining v (P, K) in {0, 1}.
        return_bound: also return the certified upper bound (P,) [N/m].
    Returns:
        ``D`` (P,) [N/m], then ``v`` and/or ``upper`` if requested.
    """
    if isinstance(num_exact_coils, bool) or not isinstance(num_exact_coils, (int, np.integer)) \
            or num_exact_coils < 1:
        raise MapError(f"num_exact_coils must be an integer >= 1, got {num_exact_coils!r}")
    pts = _points(points)
    k_all = platform.num_coils
    L = int(min(num_exact_coils, k_all))
    P = len(pts)
    value = np.empty(P)
    upper = np.empty(P)
    v_out = np.zeros((P, k_all)) if return_activation else None
    rng = np.random.default_rng(12345)
    pert_dir = rng.standard_normal((k_all, 3))  # fixed symbolic-perturbation directions
    ip, jp = _pairs(L)
    for s in range(0, P, _CHUNK):
        p_ = pts[s:s + _CHUNK]
        w_all, lens, near, combos, d_near = _near_vertices(platform, p_, L, pert_dir, ip, jp)
        v, val = _search_all_coils(w_all, combos, d_near, num_starts, max_refine_iterations)
        far_mask = np.ones_like(lens, dtype=bool)
        np.put_along_axis(far_mask, near, False, axis=1)
        value[s:s + _CHUNK] = np.maximum(val, d_near)
        upper[s:s + _CHUNK] = d_near + (lens * far_mask).sum(axis=1)
        if return_activation:
            v_out[s:s + _CHUNK] = v
    upper = np.maximum(upper, value)
    out = [value]
    if return_activation:
        out.append(v_out)
    if return_bound:
        out.append(upper)
    return out[0] if len(out) == 1 else tuple(out)


def _near_vertices(platform: Platform, p_, L: int, pert_dir, ip, jp):
    """Step 1 of :func:`max_force_derivative` for a chunk of n points: every candidate vertex
    of the zonotope of the L nearest coils' generators.

    Returns ``w_all`` (n, K, 3) generators of every coil [N/m], their lengths ``lens`` (n, K),
    the ``near`` coil indices (n, L), the candidate vertices ``combos`` (n, C, 4, 3) and
    ``d_near`` (n,), the exact maximum over the near coils [N/m].
    """
    n = len(p_)
    w_all = _derivative_generators(platform, p_)  # (n, K, 3)
    lens = np.linalg.norm(w_all, axis=-1)  # (n, K)
    d2 = ((p_[:, None, :] - platform.coil_positions[None]) ** 2).sum(-1)
    near = np.argsort(d2, axis=1, kind="stable")[:, :L]  # (n, L)
    w = np.take_along_axis(w_all, near[..., None], axis=1)  # (n, L, 3)
    scale = np.take_along_axis(lens, near, axis=1).max(axis=1)  # (n,)
    wp = w + 1e-9 * scale[:, None, None] * pert_dir[near]  # perturbed generators

    # Candidate directions: +-(w_i x w_j) and +-w_i (the latter cover L < 2 and rank-1 cases).
    dirs = [np.cross(wp[:, ip], wp[:, jp])] if L >= 2 else []
    dirs.append(wp)
    cand = np.concatenate(dirs, axis=1)
    cand = np.concatenate([cand, -cand], axis=1)  # (n, C, 3)
    # Which two generators define each candidate (or one for +-w_i; -1 = none).
    own_i = np.concatenate([ip, np.arange(L)]) if L >= 2 else np.arange(L)
    own_j = np.concatenate([jp, -np.ones(L, dtype=int)]) if L >= 2 else -np.ones(L, dtype=int)
    own_i = np.concatenate([own_i, own_i])
    own_j = np.concatenate([own_j, own_j])
    dots = cand @ np.swapaxes(wp, 1, 2)  # (n, C, L)
    cols = np.arange(L)
    is_own = (cols[None, :] == own_i[:, None]) | (cols[None, :] == own_j[:, None])  # (C, L)
    base = ((dots > 0.0) & ~is_own[None]).astype(float) @ w  # (n, C, 3) true w
    wi = w[:, own_i]  # (n, C, 3)
    wj = np.where((own_j >= 0)[None, :, None], w[:, np.maximum(own_j, 0)], 0.0)
    combos = np.stack([base, base + wi, base + wj, base + wi + wj], axis=2)  # (n, C, 4, 3)
    d_near = _norm(combos).reshape(n, -1).max(axis=1)
    return w_all, lens, near, combos, d_near


def _search_all_coils(w_all, combos, d_near, num_starts: int, max_iterations: int):
    """Step 2 of :func:`max_force_derivative`: local search over all K coils from the best
    ``num_starts`` distinct near vertices (several starts because symmetric points have
    mirror-image near optima that the far coils split).

    Returns the attaining activations ``v`` (n, K) in {0, 1} and their value (n,) [N/m].
    """
    n = len(w_all)
    rows = np.arange(n)
    cn = _norm(combos).reshape(n, -1)
    t_starts = int(min(num_starts, cn.shape[1]))
    flat = combos.reshape(n, -1, 3)
    order = np.argsort(-cn, axis=1)
    sv = np.take_along_axis(flat, order[..., None], axis=1)  # vertices by decreasing norm
    tol = 1e-9 * np.maximum(d_near, 1e-300)[:, None]
    fresh = np.concatenate([np.ones((n, 1), bool),
                            np.linalg.norm(np.diff(sv, axis=1), axis=-1) > tol], axis=1)
    rank = np.where(fresh, np.arange(fresh.shape[1])[None, :], fresh.shape[1])
    top_pos = np.sort(rank, axis=1)[:, :t_starts]  # positions of the first T distinct vertices
    top_pos = np.where(top_pos >= fresh.shape[1], 0, top_pos)  # fewer than T: repeat the best
    bvec = np.take_along_axis(sv, top_pos[..., None], axis=1)  # (n, T, 3)
    e = bvec / np.maximum(np.linalg.norm(bvec, axis=-1, keepdims=True), 1e-300)
    v0 = (e @ np.swapaxes(w_all, 1, 2) > 0.0).astype(float)  # (n, T, K)
    w_rep = np.repeat(w_all, t_starts, axis=0)
    v_all = _local_search(w_rep, v0.reshape(n * t_starts, -1), max_iterations)
    vals = _norm(_vertex(v_all, w_rep)).reshape(n, t_starts)
    pick = np.argmax(vals, axis=1)
    return v_all.reshape(n, t_starts, -1)[rows, pick], vals[rows, pick]


# ---------------------------------------------------------------------------
# Maps on a grid

def plate_grid(platform: Platform, resolution_m: float = 0.0025):
    """Grid axes over the plate bounds: ``(x (Nx,), y (Ny,))`` [m], including both bounds."""
    if isinstance(resolution_m, bool) or not isinstance(resolution_m, (int, float)) \
            or not np.isfinite(resolution_m) or resolution_m <= 0:
        raise MapError(f"resolution_m must be a positive number of metres, got {resolution_m!r}")
    lo, hi = platform.plate_min, platform.plate_max
    axes = []
    for a in range(2):
        n = int(np.floor((hi[a] - lo[a]) / resolution_m + 1e-9)) + 1
        if n > 4000:
            raise MapError(f"resolution_m={resolution_m} gives {n} grid points per axis (limit 4000)")
        axes.append(lo[a] + resolution_m * np.arange(n))
    return axes[0], axes[1]


def force_maps(platform: Platform, resolution_m: float = 0.0025, num_exact_coils: int = 16) -> dict:
    """All maps on a grid over the plate.

    Returns a dict (maps indexed ``[iy, ix]``, i.e. image rows are y):
        ``x`` (Nx,), ``y`` (Ny,) [m]; ``resolution_m``;
        ``max_force`` (Ny, Nx) [N]: max |G v| (exact);
        ``fx_max``, ``fx_min`` (Ny, Nx) [N]: range of F_x (exact);
        ``max_force_derivative`` (Ny, Nx) [N/m]: attained max ||d(Gv)/dr||_F;
        ``max_force_derivative_upper`` (Ny, Nx) [N/m]: its certified upper bound;
        ``coils`` (K, 2) [m].
    """
    x, y = plate_grid(platform, resolution_m)
    xx, yy = np.meshgrid(x, y)
    pts = np.column_stack([xx.ravel(), yy.ravel()])
    shape = xx.shape
    fmax = max_force_magnitude(platform, pts)
    fx_hi, fx_lo = force_x_range(platform, pts)
    der, der_up = max_force_derivative(platform, pts, num_exact_coils=num_exact_coils, return_bound=True)
    return {
        "x": x, "y": y, "resolution_m": float(resolution_m),
        "max_force": fmax.reshape(shape),
        "fx_max": fx_hi.reshape(shape), "fx_min": fx_lo.reshape(shape),
        "max_force_derivative": der.reshape(shape),
        "max_force_derivative_upper": der_up.reshape(shape),
        "coils": platform.coil_positions.copy(),
    }


# ---------------------------------------------------------------------------
# Plots

def _normalise_paths(paths, name="paths"):
    """Accept None, a dict {label: (N, 2)}, or a list of arrays / (label, array) pairs."""
    if paths is None:
        return []
    items = list(paths.items()) if isinstance(paths, Mapping) else list(paths)
    out = []
    for k, item in enumerate(items):
        if isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], str):
            label, arr = item
        else:
            label, arr = f"path {k}", item
        arr = np.asarray(arr, dtype=float)
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise MapError(f"{name}[{k}] must be an (N, 2) array of positions in metres, got {arr.shape}")
        out.append((str(label), arr))
    return out


def draw_map(ax, maps: dict, key: str, scale: float, label: str, cmap="viridis", **imshow_kw):
    """Draw one map (``maps[key] * scale``) on ``ax`` in mm axes with a colorbar labelled ``label``."""
    x_mm, y_mm = maps["x"] * 1e3, maps["y"] * 1e3
    res = maps["resolution_m"] * 1e3
    extent = [x_mm[0] - res / 2, x_mm[-1] + res / 2, y_mm[0] - res / 2, y_mm[-1] + res / 2]
    im = ax.imshow(maps[key] * scale, origin="lower", extent=extent, cmap=cmap, interpolation="nearest",
                   **imshow_kw)
    cb = ax.figure.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    cb.set_label(label)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_aspect("equal")
    return im


def draw_coils(ax, coils, **kw):
    """Mark coil centres (K, 2) [m] on an mm-axes plot."""
    c = np.asarray(coils) * 1e3
    style = dict(marker="+", s=28, c="white", linewidths=0.8, label="coils", zorder=3)
    style.update(kw)
    ax.scatter(c[:, 0], c[:, 1], **style)


def plot_force_maps(platform: Platform, out_dir: str, resolution_m: float = 0.0025, paths=None,
                    markers=None, maps: dict | None = None) -> list[str]:
    """Write the force maps as PNGs into ``out_dir`` (created if missing).

    Args:
        paths: optional paths drawn as lines: a dict {label: (N, 2)} or a list of
            (N, 2) arrays or (label, (N, 2)) pairs, positions in m.
        markers: optional points drawn as dots, same forms (e.g. the force peaks of fig. 6.2).
        maps: a :func:`force_maps` result to reuse (else computed at ``resolution_m``).
    Returns:
        The written paths: ``max_force.png`` (max |F| [mN]), ``force_x_range.png``
        (max and min F_x [mN]), ``max_force_derivative.png`` ([N/m]).
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path_list = _normalise_paths(paths, "paths")
    marker_list = _normalise_paths(markers, "markers")
    if maps is None:
        maps = force_maps(platform, resolution_m)
    os.makedirs(out_dir, exist_ok=True)

    def overlay(ax):
        draw_coils(ax, maps["coils"])
        for label, arr in path_list:
            ax.plot(arr[:, 0] * 1e3, arr[:, 1] * 1e3, lw=1.6, label=label)
        for label, arr in marker_list:
            ax.scatter(arr[:, 0] * 1e3, arr[:, 1] * 1e3, s=18, edgecolors="k", linewidths=0.5,
                       label=label, zorder=4)
        if path_list or marker_list:
            ax.legend(loc="upper right", fontsize=7, framealpha=0.8)

    written = []
    fig, ax = plt.subplots(figsize=(6.4, 5.4))
    draw_map(ax, maps, "max_force", 1e3, "max |F| [mN]")
    overlay(ax)
    ax.set_title("Maximal force magnitude, 0 <= v <= 1")
    written.append(save_plot(fig, os.path.join(out_dir, "max_force.png")))

    fig, axes = plt.subplots(1, 2, figsize=(12, 5.2))
    lim = 1e3 * max(np.abs(maps["fx_max"]).max(), np.abs(maps["fx_min"]).max())
    draw_map(axes[0], maps, "fx_max", 1e3, "max F_x [mN]", cmap="RdBu_r", vmin=-lim, vmax=lim)
    axes[0].set_title("Maximal force in x")
    overlay(axes[0])
    draw_map(axes[1], maps, "fx_min", 1e3, "min F_x [mN]", cmap="RdBu_r", vmin=-lim, vmax=lim)
    axes[1].set_title("Minimal force in x")
    overlay(axes[1])
    written.append(save_plot(fig, os.path.join(out_dir, "force_x_range.png")))

    fig, ax = plt.subplots(figsize=(6.4, 5.4))
    draw_map(ax, maps, "max_force_derivative", 1.0, "max ||dF/dr||_F [N/m]", cmap="magma")
    overlay(ax)
    ax.set_title("Maximal force-position derivative")
    written.append(save_plot(fig, os.path.join(out_dir, "max_force_derivative.png")))
    return written


def save_plot(fig, path: str) -> str:
    """Lay out ``fig``, write it to ``path`` (PNG at 110 dpi, atomically) and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    try:
        save_figure(fig, path, dpi=110)
    finally:
        plt.close(fig)
    return path


__all__ = ["MapError", "max_force_magnitude", "force_x_range", "max_force_derivative", "plate_grid",
           "force_maps", "plot_force_maps", "draw_map", "draw_coils"]

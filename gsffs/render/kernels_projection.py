"""Numba CPU kernels of the EWA projection (forward and backward); host glue ``projection``.

The maths is :func:`gsffs.render.projection.project_gaussians_reference` written out per
Gaussian (that function defines the semantics). The backward recomputes the forward's
intermediates from the inputs (cheaper than storing them) and reproduces torch autograd on
the reference, masks included: the ``torch.where`` selections (safe depth, safe determinant,
the antialiasing guard) pass gradient only to the selected branch, and the clamps pass it
where the value lies within the bounds, bounds included.

Layout, for SIMD across Gaussians: each kernel is a ``prange`` over Gaussians with the whole
body inside the loop (helpers take scalars and return flat tuples, and are inlined), so that
numba marks the loop's arrays noalias and LLVM vectorises it. For the same reason the
[N, k] arrays come flattened and are indexed with unsigned ints (a signed index gets a
negative-index select that hides the access pattern from LLVM). Stores under a flag only
vectorise at stride 1, so the backward has two loops, with and without the means / quats /
scales gradients (written together, [N, k]; without them LLVM drops their arithmetic: the
pose-only case), and takes the per-Gaussian viewmat gradient as N_VIEW separate [N] arrays
(columns at offsets into one array made LLVM add run-time overlap checks that fail, so the
scalar fallback ran). The flags left inside a loop (opacities, viewmat) gate stores; the
arithmetic they guard is predicated, not skipped, in the SIMD code.

The kernels are dtype-generic: constants come in a ``consts`` array of the input dtype
(:func:`make_consts`; numba float literals are float64 and would promote float32 code).
No fast-math: the culling tests must see NaN/Inf, and float64 stays within rounding of the
reference.

The viewmat gradient is a sum over Gaussians: per-Gaussian rows, summed over fixed chunks of
``CHUNK`` Gaussians in a fixed order (:func:`view_chunk_sums`), then over the chunks in
order (host), so the result does not depend on the thread count.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# Index of each constant in the ``consts`` array handed to the kernels.
(
    C_NEAR,
    C_FAR,
    C_FX,
    C_FY,
    C_CX,
    C_CY,
    C_XLO,
    C_XHI,
    C_YLO,
    C_YHI,
    C_EPS2D,
    C_WIDTH,
    C_HEIGHT,
    C_ZERO,
    C_HALF,
    C_ONE,
    C_TWO,
    C_THREE,
    C_DISC_MIN,
) = range(19)

# Unsigned indices: numba adds no negative-index wraparound for them, which would hide the
# access pattern from LLVM's vectoriser.
U1, U2, U3, U4 = (np.uint64(k) for k in range(1, 5))
CHUNK = 256  # Gaussians per partial sum of the viewmat gradient (fixed: determinism)
N_VIEW = 12  # viewmat gradient columns: rotation row-major (9), translation (3)


def make_consts(
    dtype,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    near: float,
    far: float,
    eps2d: float,
    fov_clamp: float,
) -> np.ndarray:
    """The kernels' constants in ``dtype``, computed in Python floats as the reference does
    (torch rounds a Python scalar to the tensor's dtype, and so does this array)."""
    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + (fov_clamp - 1) * tan_fovx
    lim_x_neg = cx / fx + (fov_clamp - 1) * tan_fovx
    lim_y_pos = (height - cy) / fy + (fov_clamp - 1) * tan_fovy
    lim_y_neg = cy / fy + (fov_clamp - 1) * tan_fovy
    vals = [near, far, fx, fy, cx, cy, -lim_x_neg, lim_x_pos, -lim_y_neg, lim_y_pos, eps2d]
    vals += [width, height, 0.0, 0.5, 1.0, 2.0, 3.0, 0.01]
    return np.array(vals, dtype=dtype)


@njit(inline="always")
def _clamp(x, lo, hi):
    """torch.clamp (NaN stays NaN)."""
    return lo if x < lo else (hi if x > hi else x)


@njit(inline="always")
def _clamp_min(x, lo):
    """torch.clamp(min=lo) (NaN stays NaN)."""
    return lo if x < lo else x


@njit(inline="always")
def _unit_quat(qw, qx, qy, qz):
    """(norm, w, x, y, z) of q / |q|."""
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    return n, qw / n, qx / n, qy / n, qz / n


@njit(inline="always")
def _quat_matrix(w, x, y, z, one, two):
    """quat_to_matrix of a unit quaternion, row-major 9-tuple."""
    return (
        one - two * (y * y + z * z),
        two * (x * y - w * z),
        two * (x * z + w * y),
        two * (x * y + w * z),
        one - two * (x * x + z * z),
        two * (y * z - w * x),
        two * (x * z - w * y),
        two * (y * z + w * x),
        one - two * (x * x + y * y),
    )


@njit(inline="always")
def _matmul3(a, b):
    """Row-major 3x3 product a @ b (9-tuples)."""
    return (
        a[0] * b[0] + a[1] * b[3] + a[2] * b[6],
        a[0] * b[1] + a[1] * b[4] + a[2] * b[7],
        a[0] * b[2] + a[1] * b[5] + a[2] * b[8],
        a[3] * b[0] + a[4] * b[3] + a[5] * b[6],
        a[3] * b[1] + a[4] * b[4] + a[5] * b[7],
        a[3] * b[2] + a[4] * b[5] + a[5] * b[8],
        a[6] * b[0] + a[7] * b[3] + a[8] * b[6],
        a[6] * b[1] + a[7] * b[4] + a[8] * b[7],
        a[6] * b[2] + a[7] * b[5] + a[8] * b[8],
    )


@njit(inline="always")
def _scale_columns(a, s0, s1, s2):
    """a @ diag(s0, s1, s2) (9-tuples)."""
    return (
        a[0] * s0,
        a[1] * s1,
        a[2] * s2,
        a[3] * s0,
        a[4] * s1,
        a[5] * s2,
        a[6] * s0,
        a[7] * s1,
        a[8] * s2,
    )


@njit(inline="always")
def _jacobian_rows(m, txz, tyz, ja, jb):
    """Rows t0 = ja (m_0 - txz m_2), t1 = jb (m_1 - tyz m_2) of J m, as a 6-tuple."""
    return (
        ja * (m[0] - txz * m[6]),
        ja * (m[1] - txz * m[7]),
        ja * (m[2] - txz * m[8]),
        jb * (m[3] - tyz * m[6]),
        jb * (m[4] - tyz * m[7]),
        jb * (m[5] - tyz * m[8]),
    )


# The kernels keep the per-Gaussian body inside the prange loop (module docstring): a helper
# taking an array would make numba assume aliasing, and one returning nested tuples trips
# numba's array analysis.


@njit(parallel=True, cache=True)
def forward_kernel(
    means,
    quats,
    scales,
    opacities,
    viewmat,
    consts,
    antialiased,
    out_means2d,
    out_conics,
    out_depths,
    out_opacities,
    out_radii,
    out_cov2d,
):
    """Per Gaussian: means2d, conics, depths, (antialiased) opacities, radii, cov2d."""
    v = viewmat
    rot = (v[0, 0], v[0, 1], v[0, 2], v[1, 0], v[1, 1], v[1, 2], v[2, 0], v[2, 1], v[2, 2])
    tx, ty, tz = v[0, 3], v[1, 3], v[2, 3]
    near, far, fx, fy = consts[C_NEAR], consts[C_FAR], consts[C_FX], consts[C_FY]
    cx, cy, eps2d = consts[C_CX], consts[C_CY], consts[C_EPS2D]
    xlo, xhi, ylo, yhi = consts[C_XLO], consts[C_XHI], consts[C_YLO], consts[C_YHI]
    width, height, disc_min = consts[C_WIDTH], consts[C_HEIGHT], consts[C_DISC_MIN]
    zero, half, one = consts[C_ZERO], consts[C_HALF], consts[C_ONE]
    two, three = consts[C_TWO], consts[C_THREE]
    for i in prange(means.shape[0] // 3):
        iu = np.uint64(i)
        b2, b3, b4 = U2 * iu, U3 * iu, U4 * iu
        px, py, pz = means[b3], means[b3 + U1], means[b3 + U2]
        x = rot[0] * px + rot[1] * py + rot[2] * pz + tx
        y = rot[3] * px + rot[4] * py + rot[5] * pz + ty
        z = rot[6] * px + rot[7] * py + rot[8] * pz + tz
        in_depth = (z > near) & (z < far)
        zs = z if in_depth else one
        _, qw, qx, qy, qz = _unit_quat(quats[b4], quats[b4 + U1], quats[b4 + U2], quats[b4 + U3])
        a = _matmul3(rot, _quat_matrix(qw, qx, qy, qz, one, two))
        m = _scale_columns(a, scales[b3], scales[b3 + U1], scales[b3 + U2])
        xz = x / zs
        yz = y / zs
        inv_z = one / zs
        t = _jacobian_rows(m, _clamp(xz, xlo, xhi), _clamp(yz, ylo, yhi), fx * inv_z, fy * inv_z)
        cxx = t[0] * t[0] + t[1] * t[1] + t[2] * t[2]
        cxy = t[0] * t[3] + t[1] * t[4] + t[2] * t[5]
        cyy = t[3] * t[3] + t[4] * t[4] + t[5] * t[5]
        det_raw = cxx * cyy - cxy * cxy
        cxx = cxx + eps2d
        cyy = cyy + eps2d
        det = cxx * cyy - cxy * cxy
        valid = in_depth & (det > zero)
        det_s = det if valid else one
        out_conics[b3] = cyy / det_s
        out_conics[b3 + U1] = -cxy / det_s
        out_conics[b3 + U2] = cxx / det_s
        if antialiased:
            comp = _clamp_min(det_raw, zero) / det_s
            comp = one if comp > one else comp
            out_opacities[iu] = opacities[iu] * (math.sqrt(comp) if comp > zero else zero)
        mx = fx * xz + cx
        my = fy * yz + cy
        out_means2d[b2] = mx
        out_means2d[b2 + U1] = my
        mid = half * (cxx + cyy)
        lam = mid + math.sqrt(_clamp_min(mid * mid - det, disc_min))
        r = np.ceil(three * math.sqrt(_clamp_min(lam, zero)))
        inside = (mx + r > zero) & (mx - r < width) & (my + r > zero) & (my - r < height)
        keep = valid & inside & (r > zero) & math.isfinite(r)
        out_radii[iu] = np.int32(r) if keep else np.int32(0)
        out_depths[iu] = z
        out_cov2d[b3] = cxx
        out_cov2d[b3 + U1] = cxy
        out_cov2d[b3 + U2] = cyy


@njit(inline="always")
def _backward_one(p, q, s, opacity, up, rot, t, k, antialiased):
    """One Gaussian's gradients: (means 3, quats 4, scales 3, opacity, viewmat N_VIEW), a flat
    tuple. ``p``, ``q``, ``s``: its mean, quaternion, scales; ``up``: the upstream gradients
    (means2d 2, conics 3, depth, output opacity, cov2d 3); ``k``: the constants of
    :func:`_backward_consts`. Outputs a caller does not store are removed by LLVM."""
    near, far, fx, fy, xlo, xhi, ylo, yhi, eps2d, zero, one, two = k
    # ---- forward recomputation ----
    px, py, pz = p
    x = rot[0] * px + rot[1] * py + rot[2] * pz + t[0]
    y = rot[3] * px + rot[4] * py + rot[5] * pz + t[1]
    z = rot[6] * px + rot[7] * py + rot[8] * pz + t[2]
    in_depth = (z > near) & (z < far)
    zs = z if in_depth else one
    qn, qw, qx, qy, qz = _unit_quat(q[0], q[1], q[2], q[3])
    rq = _quat_matrix(qw, qx, qy, qz, one, two)
    a = _matmul3(rot, rq)
    s0, s1, s2 = s
    m = _scale_columns(a, s0, s1, s2)
    xz = x / zs
    yz = y / zs
    inv_z = one / zs
    txz = _clamp(xz, xlo, xhi)
    tyz = _clamp(yz, ylo, yhi)
    ja = fx * inv_z
    jb = fy * inv_z
    tr = _jacobian_rows(m, txz, tyz, ja, jb)
    cxx = tr[0] * tr[0] + tr[1] * tr[1] + tr[2] * tr[2]
    cxy = tr[0] * tr[3] + tr[1] * tr[4] + tr[2] * tr[5]
    cyy = tr[3] * tr[3] + tr[4] * tr[4] + tr[5] * tr[5]
    det_raw = cxx * cyy - cxy * cxy
    cxx_d = cxx + eps2d
    cyy_d = cyy + eps2d
    det = cxx_d * cyy_d - cxy * cxy
    valid = in_depth & (det > zero)
    det_s = det if valid else one

    # ---- conics, cov2d, antialiasing -> the undilated cov2d ----
    v_mx, v_my, vc0, vc1, vc2, v_depth, v_opac_out, vcov0, vcov1, vcov2 = up
    v_cxx = vc2 / det_s + vcov0
    v_cxy = -vc1 / det_s + vcov1
    v_cyy = vc0 / det_s + vcov2
    v_det_s = -(vc0 * cyy_d - vc1 * cxy + vc2 * cxx_d) / (det_s * det_s)
    v_det_raw = zero
    v_opacity = zero
    if antialiased:
        comp0 = _clamp_min(det_raw, zero) / det_s
        comp1 = one if comp0 > one else comp0
        pos = comp1 > zero  # sqrt is differentiated only there
        sq = math.sqrt(comp1 if pos else one)
        v_opacity = v_opac_out * sq if pos else zero
        # sqrt, then clamp(max=1) (passes at 1).
        v_comp0 = v_opac_out * opacity / (two * sq)
        v_comp0 = v_comp0 if pos & (comp0 <= one) else zero
        v_det_s -= v_comp0 * comp0 / det_s
        v_det_raw = v_comp0 / det_s  # comp > 0 implies det_raw > 0: its clamp passes
    v_det = v_det_s if valid else zero
    v_cxx += v_det * cyy_d + v_det_raw * cyy
    v_cyy += v_det * cxx_d + v_det_raw * cxx
    v_cxy -= two * cxy * (v_det + v_det_raw)

    # ---- J m rows -> Jacobian entries and m ----
    vt00 = two * v_cxx * tr[0] + v_cxy * tr[3]
    vt01 = two * v_cxx * tr[1] + v_cxy * tr[4]
    vt02 = two * v_cxx * tr[2] + v_cxy * tr[5]
    vt10 = two * v_cyy * tr[3] + v_cxy * tr[0]
    vt11 = two * v_cyy * tr[4] + v_cxy * tr[1]
    vt12 = two * v_cyy * tr[5] + v_cxy * tr[2]
    v_ja = vt00 * (m[0] - txz * m[6]) + vt01 * (m[1] - txz * m[7]) + vt02 * (m[2] - txz * m[8])
    v_jb = vt10 * (m[3] - tyz * m[6]) + vt11 * (m[4] - tyz * m[7]) + vt12 * (m[5] - tyz * m[8])
    vm0, vm1, vm2 = ja * vt00, ja * vt01, ja * vt02
    vm3, vm4, vm5 = jb * vt10, jb * vt11, jb * vt12
    vm6 = -txz * vm0 - tyz * vm3
    vm7 = -txz * vm1 - tyz * vm4
    vm8 = -txz * vm2 - tyz * vm5

    # ---- x/z, y/z (the clamp passes within its bounds) -> the camera point ----
    v_xz = fx * v_mx
    v_yz = fy * v_my
    if (xz >= xlo) & (xz <= xhi):
        v_xz -= vm0 * m[6] + vm1 * m[7] + vm2 * m[8]
    if (yz >= ylo) & (yz <= yhi):
        v_yz -= vm3 * m[6] + vm4 * m[7] + vm5 * m[8]
    v_x = v_xz / zs
    v_y = v_yz / zs
    v_zs = -(v_xz * x + v_yz * y + fx * v_ja + fy * v_jb) / (zs * zs)
    v_z = v_depth + (v_zs if in_depth else zero)

    # ---- m = a S -> scales, a = R_w2c R_q -> viewmat and quaternion ----
    va = _scale_columns((vm0, vm1, vm2, vm3, vm4, vm5, vm6, vm7, vm8), s0, s1, s2)
    # dL/dR_q = R_w2c^T va, then quat_to_matrix and the normalisation.
    g = _matmul3((rot[0], rot[3], rot[6], rot[1], rot[4], rot[7], rot[2], rot[5], rot[8]), va)
    vw = two * (-qz * g[1] + qy * g[2] + qz * g[3] - qx * g[5] - qy * g[6] + qx * g[7])
    vx = two * (
        qy * (g[1] + g[3]) + qz * (g[2] + g[6]) + qw * (g[7] - g[5]) - two * qx * (g[4] + g[8])
    )
    vy = two * (
        qx * (g[1] + g[3]) + qz * (g[5] + g[7]) + qw * (g[2] - g[6]) - two * qy * (g[0] + g[8])
    )
    vz = two * (
        qx * (g[2] + g[6]) + qy * (g[5] + g[7]) + qw * (g[3] - g[1]) - two * qz * (g[0] + g[4])
    )
    dot = qw * vw + qx * vx + qy * vy + qz * vz
    return (
        # means: R_w2c^T v_p
        rot[0] * v_x + rot[3] * v_y + rot[6] * v_z,
        rot[1] * v_x + rot[4] * v_y + rot[7] * v_z,
        rot[2] * v_x + rot[5] * v_y + rot[8] * v_z,
        # quats
        (vw - qw * dot) / qn,
        (vx - qx * dot) / qn,
        (vy - qy * dot) / qn,
        (vz - qz * dot) / qn,
        # scales
        vm0 * a[0] + vm3 * a[3] + vm6 * a[6],
        vm1 * a[1] + vm4 * a[4] + vm7 * a[7],
        vm2 * a[2] + vm5 * a[5] + vm8 * a[8],
        v_opacity,
        # viewmat: dL/dR = va R_q^T + v_p mean^T (row-major), dL/dt = v_p
        va[0] * rq[0] + va[1] * rq[1] + va[2] * rq[2] + v_x * px,
        va[0] * rq[3] + va[1] * rq[4] + va[2] * rq[5] + v_x * py,
        va[0] * rq[6] + va[1] * rq[7] + va[2] * rq[8] + v_x * pz,
        va[3] * rq[0] + va[4] * rq[1] + va[5] * rq[2] + v_y * px,
        va[3] * rq[3] + va[4] * rq[4] + va[5] * rq[5] + v_y * py,
        va[3] * rq[6] + va[4] * rq[7] + va[5] * rq[8] + v_y * pz,
        va[6] * rq[0] + va[7] * rq[1] + va[8] * rq[2] + v_z * px,
        va[6] * rq[3] + va[7] * rq[4] + va[8] * rq[5] + v_z * py,
        va[6] * rq[6] + va[7] * rq[7] + va[8] * rq[8] + v_z * pz,
        v_x,
        v_y,
        v_z,
    )


@njit(inline="always")
def _backward_consts(consts):
    return (
        consts[C_NEAR],
        consts[C_FAR],
        consts[C_FX],
        consts[C_FY],
        consts[C_XLO],
        consts[C_XHI],
        consts[C_YLO],
        consts[C_YHI],
        consts[C_EPS2D],
        consts[C_ZERO],
        consts[C_ONE],
        consts[C_TWO],
    )


@njit(parallel=True, cache=True)
def backward_kernel(
    means,
    quats,
    scales,
    opacities,
    viewmat,
    consts,
    antialiased,
    v_means2d,
    v_conics,
    v_depths,
    v_opacities_out,
    v_cov2d,
    need_gaussians,
    need_opacities,
    need_view,
    out_means,
    out_quats,
    out_scales,
    out_opacities,
    vr0,
    vr1,
    vr2,
    vr3,
    vr4,
    vr5,
    vr6,
    vr7,
    vr8,
    vr9,
    vr10,
    vr11,
):
    """Gradients wrt means, quats and scales ([N, k] flat, all three written when
    ``need_gaussians``), the opacities [N] and, per Gaussian, the viewmat (``vr0`` ..
    ``vr11``: its N_VIEW columns, [N] each), when their flags ask."""
    v = viewmat
    rot = (v[0, 0], v[0, 1], v[0, 2], v[1, 0], v[1, 1], v[1, 2], v[2, 0], v[2, 1], v[2, 2])
    t = (v[0, 3], v[1, 3], v[2, 3])
    kc = _backward_consts(consts)
    n = means.shape[0] // 3
    # Two loops, not a flag inside one (module docstring).
    if need_gaussians:
        for i in prange(n):
            iu = np.uint64(i)
            b2, b3, b4 = U2 * iu, U3 * iu, U4 * iu
            r = _backward_one(
                (means[b3], means[b3 + U1], means[b3 + U2]),
                (quats[b4], quats[b4 + U1], quats[b4 + U2], quats[b4 + U3]),
                (scales[b3], scales[b3 + U1], scales[b3 + U2]),
                opacities[iu] if antialiased else kc[9],
                (
                    v_means2d[b2],
                    v_means2d[b2 + U1],
                    v_conics[b3],
                    v_conics[b3 + U1],
                    v_conics[b3 + U2],
                    v_depths[iu],
                    v_opacities_out[iu] if antialiased else kc[9],
                    v_cov2d[b3],
                    v_cov2d[b3 + U1],
                    v_cov2d[b3 + U2],
                ),
                rot,
                t,
                kc,
                antialiased,
            )
            out_means[b3] = r[0]
            out_means[b3 + U1] = r[1]
            out_means[b3 + U2] = r[2]
            out_quats[b4] = r[3]
            out_quats[b4 + U1] = r[4]
            out_quats[b4 + U2] = r[5]
            out_quats[b4 + U3] = r[6]
            out_scales[b3] = r[7]
            out_scales[b3 + U1] = r[8]
            out_scales[b3 + U2] = r[9]
            if need_opacities:
                out_opacities[iu] = r[10]
            if need_view:
                vr0[iu] = r[11]
                vr1[iu] = r[12]
                vr2[iu] = r[13]
                vr3[iu] = r[14]
                vr4[iu] = r[15]
                vr5[iu] = r[16]
                vr6[iu] = r[17]
                vr7[iu] = r[18]
                vr8[iu] = r[19]
                vr9[iu] = r[20]
                vr10[iu] = r[21]
                vr11[iu] = r[22]
    else:
        for i in prange(n):
            iu = np.uint64(i)
            b2, b3, b4 = U2 * iu, U3 * iu, U4 * iu
            r = _backward_one(
                (means[b3], means[b3 + U1], means[b3 + U2]),
                (quats[b4], quats[b4 + U1], quats[b4 + U2], quats[b4 + U3]),
                (scales[b3], scales[b3 + U1], scales[b3 + U2]),
                opacities[iu] if antialiased else kc[9],
                (
                    v_means2d[b2],
                    v_means2d[b2 + U1],
                    v_conics[b3],
                    v_conics[b3 + U1],
                    v_conics[b3 + U2],
                    v_depths[iu],
                    v_opacities_out[iu] if antialiased else kc[9],
                    v_cov2d[b3],
                    v_cov2d[b3 + U1],
                    v_cov2d[b3 + U2],
                ),
                rot,
                t,
                kc,
                antialiased,
            )
            if need_opacities:
                out_opacities[iu] = r[10]
            if need_view:
                vr0[iu] = r[11]
                vr1[iu] = r[12]
                vr2[iu] = r[13]
                vr3[iu] = r[14]
                vr4[iu] = r[15]
                vr5[iu] = r[16]
                vr6[iu] = r[17]
                vr7[iu] = r[18]
                vr8[iu] = r[19]
                vr9[iu] = r[20]
                vr10[iu] = r[21]
                vr11[iu] = r[22]


@njit(parallel=True, cache=True)
def view_chunk_sums(rows, zero, out_partial):
    """out_partial [n_chunks, N_VIEW] = sums of ``rows`` [N_VIEW, N] over fixed chunks of
    CHUNK Gaussians, each in a fixed order (8 running sums hide the add latency); ``zero``
    in the rows' dtype."""
    n = rows.shape[1]
    for c in prange(out_partial.shape[0]):
        lo = c * CHUNK
        hi = min(n, lo + CHUNK)
        for col in range(N_VIEW):
            run = rows[col, lo:hi]
            acc0 = acc1 = acc2 = acc3 = acc4 = acc5 = acc6 = acc7 = zero
            m8 = (hi - lo) // 8 * 8
            for j in range(0, m8, 8):
                acc0 += run[j]
                acc1 += run[j + 1]
                acc2 += run[j + 2]
                acc3 += run[j + 3]
                acc4 += run[j + 4]
                acc5 += run[j + 5]
                acc6 += run[j + 6]
                acc7 += run[j + 7]
            for j in range(m8, hi - lo):
                acc0 += run[j]
            out_partial[c, col] = ((acc0 + acc1) + (acc2 + acc3)) + ((acc4 + acc5) + (acc6 + acc7))

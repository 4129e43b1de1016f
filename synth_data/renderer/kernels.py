"""Compiled (numba) kernels of the renderer: ray building, texture sampling, shading and depth compositing.

Each kernel does, per pixel or per ray, exactly the float32 / float64 arithmetic of the numpy code it
replaced (same operations, same order, the same fused multiply-adds where OpenBLAS or OpenCV used them),
so that renders keep their bits:

- texture sampling is OpenCV 5's ``remap`` (INTER_LINEAR, BORDER_WRAP) on 8-bit images: float32
  weights, ``f0 = fma(a, p01 - p00, p00)``, ``f1 = fma(a, p11 - p10, p10)``, ``fma(b, f1 - f0, f0)``,
  rounded half to even (checked against cv2.remap on millions of random samples in the tests);
- the rotation of interpolated normals is the float32 matrix product OpenBLAS computes,
  ``fma(n2, R[2, j], fma(n1, R[1, j], n0 * R[0, j]))``.

Frames are flat: depth (H*W,) float32 metres (inf = nothing yet), rgb (H*W, 3) uint8, mask (H*W,) uint16
instance ids, normals (H*W, 3) float32 camera frame. Pixel p = row * width + column.
"""

from __future__ import annotations

import numpy as np

from synth_data.jit import fma32, kernel

__all__ = ["compose_deferred", "compose_lut", "face_shading", "gather_rays", "hull_polygon", "keep_held",
           "no_return_to_zero", "plane_composite", "polygon_rays", "sample_rgb", "shade_mesh", "tex_coord"]


@kernel
def tex_coord(c, size):
    """cv2.remap map coordinate (float32 pixels) of a texture coordinate c (float32, wrapping) on ``size`` texels."""
    m = c - np.floor(c)
    m = m * np.float32(size)
    return m - np.float32(0.5)


@kernel
def sample_rgb(data, off, h, w, mx, my):
    """Bilinear 8-bit sample (r, g, b ints 0-255) of an (h, w, 3) uint8 image stored flat in ``data`` from
    ``off``, at map coordinates (mx, my) float32 pixels, wrapping at the borders (cv2.remap's arithmetic)."""
    xf = np.floor(mx)
    yf = np.floor(my)
    a = mx - xf
    b = my - yf
    x0 = _wrap(int(xf), w)
    y0 = _wrap(int(yf), h)
    x1 = x0 + 1 if x0 + 1 < w else 0
    y1 = y0 + 1 if y0 + 1 < h else 0
    r0 = off + y0 * w * 3
    r1 = off + y1 * w * 3
    return (_lerp2(data, r0 + x0 * 3, r0 + x1 * 3, r1 + x0 * 3, r1 + x1 * 3, a, b),
            _lerp2(data, r0 + x0 * 3 + 1, r0 + x1 * 3 + 1, r1 + x0 * 3 + 1, r1 + x1 * 3 + 1, a, b),
            _lerp2(data, r0 + x0 * 3 + 2, r0 + x1 * 3 + 2, r1 + x0 * 3 + 2, r1 + x1 * 3 + 2, a, b))


@kernel
def _wrap(i, n):
    """i modulo n (>= 0), the texel that BORDER_WRAP reads; the division only for i outside [0, n)."""
    if i >= 0 and i < n:
        return i
    return i % n


@kernel
def _lerp2(data, i00, i01, i10, i11, a, b):
    """cv2.remap's bilinear blend of the 8-bit texels data[i00], data[i01] (next column), data[i10] (next row),
    data[i11] with weights a (columns), b (rows) float32: an int 0-255."""
    p00 = np.float32(data[i00])
    p10 = np.float32(data[i10])
    f0 = fma32(a, np.float32(data[i01]) - p00, p00)
    f1 = fma32(a, np.float32(data[i11]) - p10, p10)
    v = np.rint(fma32(b, f1 - f0, f0))
    return 0 if v < 0 else (255 if v > 255 else int(v))


@kernel
def _to_u8(c):
    """An 8-bit level from a float32 colour in [0, 1]: clip(c * 255 + 0.5, 0, 255), truncated."""
    v = c * np.float32(255.0) + np.float32(0.5)
    if v < 0:  # (also nan)
        return np.uint8(0)
    if v > 255:
        return np.uint8(255)
    return np.uint8(v)


@kernel
def _put_ray(rays, n, origin, x, y, R32):
    """Ray n: from ``origin`` (3,) along R32^T (x, y, 1), float32 (R32 the rotation camera <- model)."""
    rays[n, 0] = origin[0]
    rays[n, 1] = origin[1]
    rays[n, 2] = origin[2]
    for k in range(3):
        rays[n, 3 + k] = x * R32[0, k] + y * R32[1, k] + R32[2, k]


@kernel
def gather_rays(cand, x0, y0, width, depth, near, xs, ys, R32, origin, rays, pix):
    """Rays (model frame) for the candidate pixels of a window whose frame depth is farther than ``near``.

    ``cand`` (h, w) uint8 marks the window's candidates, its top-left pixel is (x0, y0) of a frame
    ``width`` pixels wide; ``xs``, ``ys`` are the frame's normalized image coordinates; ray k starts at
    ``origin`` (3,) and runs along R32^T (x, y, 1) (R32 the float32 rotation camera <- model). Fills
    ``rays`` (>= n, 6) float32 and ``pix`` (>= n,) int64 in row-major order; returns n."""
    h, w = cand.shape
    n = 0
    for r in range(h):
        y = ys[y0 + r]
        row = (y0 + r) * width + x0
        for c in range(w):
            if cand[r, c] != 0 and depth[row + c] > near:
                x = xs[x0 + c]
                _put_ray(rays, n, origin, x, y, R32)
                pix[n] = row + c
                n += 1
    return n


@kernel
def _cross2(ox, oy, ax, ay, bx, by):
    """z of (a - o) x (b - o) for 2D points (float64): > 0 when o, a, b turn counter-clockwise."""
    return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)


@kernel
def hull_polygon(hull, R, t, cam, poly):
    """The convex polygon (pixels) that the convex hull vertices ``hull`` (K, 3, model frame, metres) project to
    at pose (R, t) through ``cam`` (fx, fy, cx, cy): its n vertices in order in ``poly`` (>= K + 1, 2) float64;
    returns n, or -1 when a vertex is behind or within 1 mm of the camera or projects absurdly far (then only
    the bounding sphere can bound the model)."""
    k = hull.shape[0]
    px = np.empty(k)
    py = np.empty(k)
    for i in range(k):
        x = R[0, 0] * hull[i, 0] + R[0, 1] * hull[i, 1] + R[0, 2] * hull[i, 2] + t[0]
        y = R[1, 0] * hull[i, 0] + R[1, 1] * hull[i, 1] + R[1, 2] * hull[i, 2] + t[1]
        z = R[2, 0] * hull[i, 0] + R[2, 1] * hull[i, 1] + R[2, 2] * hull[i, 2] + t[2]
        if not z >= 1e-3:
            return -1
        px[i] = cam[0] * x / z + cam[2]
        py[i] = cam[1] * y / z + cam[3]
        if not (abs(px[i]) <= 1e5 and abs(py[i]) <= 1e5):
            return -1
    order = np.argsort(px)
    for i in range(1, k):  # equal x: by y (the monotone chain wants lexicographic order)
        j = i
        while j > 0 and px[order[j]] == px[order[j - 1]] and py[order[j]] < py[order[j - 1]]:
            order[j], order[j - 1] = order[j - 1], order[j]
            j -= 1
    n = 0
    for i in range(k):  # lower chain, then upper chain (Andrew's monotone chain)
        a = order[i]
        while n >= 2 and _cross2(poly[n - 2, 0], poly[n - 2, 1], poly[n - 1, 0], poly[n - 1, 1], px[a], py[a]) <= 0:
            n -= 1
        poly[n, 0], poly[n, 1] = px[a], py[a]
        n += 1
    lower = n + 1
    for i in range(k - 2, -1, -1):
        a = order[i]
        while n >= lower and _cross2(poly[n - 2, 0], poly[n - 2, 1], poly[n - 1, 0], poly[n - 1, 1], px[a],
                                     py[a]) <= 0:
            n -= 1
        poly[n, 0], poly[n, 1] = px[a], py[a]
        n += 1
    return max(n - 1, 1)  # (the last vertex repeats the first)


@kernel
def polygon_rays(poly, n_poly, x0, x1, y0, y1, width, depth, near, xs, ys, R32, origin, rays, pix):
    """gather_rays for the pixels of the window [x0, x1) x [y0, y1) within one pixel (in x and in y) of the
    convex polygon ``poly`` (n_poly vertices, pixels): a superset of the pixels whose centre lies inside it,
    as a dilated rasterization would give. Returns n."""
    n = 0
    for r in range(y0, y1):
        ya, yb = r - 1.0, r + 1.0
        lo, hi = np.inf, -np.inf
        for i in range(n_poly):  # the polygon's x-range within the band ya <= y <= yb
            ax, ay = poly[i, 0], poly[i, 1]
            j = i + 1 if i + 1 < n_poly else 0
            bx, by = poly[j, 0], poly[j, 1]
            if ay > by:
                ax, ay, bx, by = bx, by, ax, ay
            if by < ya or ay > yb:
                continue
            if by == ay:
                lo, hi = min(lo, ax, bx), max(hi, ax, bx)
                continue
            for y in (max(ay, ya), min(by, yb)):
                x = ax + (bx - ax) * ((y - ay) / (by - ay))
                lo, hi = min(lo, x), max(hi, x)
        if hi < lo:
            continue
        c0 = max(x0, int(np.ceil(lo - 1.0 - 1e-9)))
        c1 = min(x1, int(np.floor(hi + 1.0 + 1e-9)) + 1)
        y = ys[r]
        row = r * width
        for c in range(c0, c1):
            if depth[row + c] > near:
                x = xs[c]
                _put_ray(rays, n, origin, x, y, R32)
                pix[n] = row + c
                n += 1
    return n


@kernel
def face_shading(face_normals, face_point, R32, origin, light_dir, ambient, diffuse, fn_cam, shade):
    """Per face of a flat-shaded model: its camera-frame unit normal ``fn_cam`` (M, 3) float32, turned toward
    the camera, and its light factor ``shade`` (M,) float32 = ambient + diffuse * max(n . light_dir, 0).

    ``face_normals`` (M, 3) float32 and a point of each face ``face_point`` (M, 3) float64 are in the model
    frame, ``R32`` = R_cam_obj^T (float32), ``origin`` (3,) float64 the camera centre in the model frame,
    ``light_dir`` (3,) float32 toward the light, camera frame. The normal is R n in float32, summed in the
    order numpy's matrix product sums; a face is turned where (origin - point) . n < 0 (float64)."""
    for f in range(face_normals.shape[0]):
        a0, a1, a2 = face_normals[f, 0], face_normals[f, 1], face_normals[f, 2]
        n0 = fma32(a2, R32[2, 0], fma32(a1, R32[1, 0], a0 * R32[0, 0]))
        n1 = fma32(a2, R32[2, 1], fma32(a1, R32[1, 1], a0 * R32[0, 1]))
        n2 = fma32(a2, R32[2, 2], fma32(a1, R32[1, 2], a0 * R32[0, 2]))
        side = ((origin[0] - face_point[f, 0]) * np.float64(a0) + (origin[1] - face_point[f, 1]) * np.float64(a1)
                + (origin[2] - face_point[f, 2]) * np.float64(a2))
        if side < 0:
            n0, n1, n2 = -n0, -n1, -n2
        fn_cam[f, 0] = n0
        fn_cam[f, 1] = n1
        fn_cam[f, 2] = n2
        lit = fma32(n2, light_dir[2], fma32(n1, light_dir[1], n0 * light_dir[0]))
        if lit < 0:
            lit = np.float32(0.0)
        shade[f] = ambient + diffuse * lit


@kernel
def shade_mesh(t_hit, prim, bary, pix, width, xs, ys, depth, rgb, mask, normals, inst, flat, fn_cam, face_shade,
               corner_normals, R32, light_dir, ambient, diffuse, colour_mode, face_colour, vertex_colours, faces,
               tex_mode, face_texture, uv_basis, tex_data, tex_meta, maps, deferred, factors):
    """Shade the hits of one model's rays and keep those nearer than the frame's; returns (kept, deferred).

    Per ray: ``t_hit`` (metres, inf = miss), triangle ``prim``, barycentric ``bary`` (u, v), frame pixel ``pix``.
    ``flat``: normals and light factors per face (``fn_cam`` (M, 3) turned to the camera, ``face_shade``
    (M,)); else corner normals (M, 3, 3) interpolated, rotated by R32 = R_cam_obj^T (float32), normalized,
    turned toward the camera and lit: ambient + diffuse * max(n . light_dir, 0). Base colour: 0 white,
    1 vertex colours, 2 face colours; times an 8-bit bilinear texture sample (tex_mode 1: texture 0 on
    every face, 2: face_texture, < 0 for none) at uv = uv_basis . (1, u, v). Textures lie flat in
    ``tex_data`` at (offset, height, width) rows of ``tex_meta``.

    With one texture (tex_mode 1) the samples are left to cv2.remap (SIMD, cheaper than a scalar sampler,
    and the same bits): hit j of the returned ``deferred`` count gets its map coordinates in ``maps`` (2, >= n)
    float32, its frame pixel in ``deferred`` (>= n,) int64 and its base colour and light factor in
    ``factors`` (>= n, 4) float32, for ``compose_deferred`` to finish.

    Returns (-1, 0), writing nothing, when a smooth model keeps exactly one hit: numpy rotates a single normal
    through a matrix-vector product (OpenBLAS sgemv) whose rounding this kernel does not reproduce, so that
    rare case is left to ``shading.shade_hits``."""
    one = np.float32(1.0)
    if not flat:
        kept = 0
        for i in range(t_hit.shape[0]):
            if t_hit[i] < depth[pix[i]]:
                kept += 1
                if kept > 1:
                    break
        if kept == 1:
            return -1, 0
    kept = 0
    nd = 0
    inv255 = np.float32(1.0 / 255.0)
    for i in range(t_hit.shape[0]):
        t = t_hit[i]
        p = pix[i]
        if not t < depth[p]:
            continue
        f = prim[i]
        u = bary[i, 0]
        v = bary[i, 1]
        if flat:
            n0, n1, n2 = fn_cam[f, 0], fn_cam[f, 1], fn_cam[f, 2]
            s = face_shade[f]
        else:
            w0 = (one - u) - v
            a0 = (corner_normals[f, 0, 0] * w0 + corner_normals[f, 1, 0] * u) + corner_normals[f, 2, 0] * v
            a1 = (corner_normals[f, 0, 1] * w0 + corner_normals[f, 1, 1] * u) + corner_normals[f, 2, 1] * v
            a2 = (corner_normals[f, 0, 2] * w0 + corner_normals[f, 1, 2] * u) + corner_normals[f, 2, 2] * v
            n0 = fma32(a2, R32[2, 0], fma32(a1, R32[1, 0], a0 * R32[0, 0]))
            n1 = fma32(a2, R32[2, 1], fma32(a1, R32[1, 1], a0 * R32[0, 1]))
            n2 = fma32(a2, R32[2, 2], fma32(a1, R32[1, 2], a0 * R32[0, 2]))
            ln = np.sqrt((n0 * n0 + n1 * n1) + n2 * n2)
            if ln < np.float32(1e-12):
                ln = np.float32(1e-12)
            n0, n1, n2 = n0 / ln, n1 / ln, n2 / ln
            if (n0 * xs[p % width] + n1 * ys[p // width]) + n2 > 0:
                n0, n1, n2 = -n0, -n1, -n2
            lit = (n0 * light_dir[0] + n1 * light_dir[1]) + n2 * light_dir[2]
            if lit < 0:
                lit = np.float32(0.0)
            s = ambient + diffuse * lit
        if colour_mode == 0:
            c0, c1, c2 = one, one, one
        elif colour_mode == 1:
            w0 = (one - u) - v
            t0, t1, t2 = faces[f, 0], faces[f, 1], faces[f, 2]
            c0 = (w0 * vertex_colours[t0, 0] + u * vertex_colours[t1, 0]) + v * vertex_colours[t2, 0]
            c1 = (w0 * vertex_colours[t0, 1] + u * vertex_colours[t1, 1]) + v * vertex_colours[t2, 1]
            c2 = (w0 * vertex_colours[t0, 2] + u * vertex_colours[t1, 2]) + v * vertex_colours[t2, 2]
        else:
            c0, c1, c2 = face_colour[f, 0], face_colour[f, 1], face_colour[f, 2]
        k = 0 if tex_mode == 1 else (face_texture[f] if tex_mode == 2 else -1)
        if k >= 0:
            tu = (uv_basis[f, 0] + u * uv_basis[f, 2]) + v * uv_basis[f, 4]
            tv = (uv_basis[f, 1] + u * uv_basis[f, 3]) + v * uv_basis[f, 5]
            off, th, tw = tex_meta[k, 0], tex_meta[k, 1], tex_meta[k, 2]
            mx, my = tex_coord(tu, tw), tex_coord(one - tv, th)
            if tex_mode == 1:
                maps[0, nd] = mx
                maps[1, nd] = my
                deferred[nd] = p
                factors[nd, 0] = c0
                factors[nd, 1] = c1
                factors[nd, 2] = c2
                factors[nd, 3] = s
                nd += 1
            else:
                r, g, b = sample_rgb(tex_data, off, th, tw, mx, my)
                c0 = c0 * (np.float32(r) * inv255)
                c1 = c1 * (np.float32(g) * inv255)
                c2 = c2 * (np.float32(b) * inv255)
        if tex_mode != 1 or k < 0:
            rgb[p, 0] = _to_u8(c0 * s)
            rgb[p, 1] = _to_u8(c1 * s)
            rgb[p, 2] = _to_u8(c2 * s)
        depth[p] = t
        mask[p] = inst
        normals[p, 0] = n0
        normals[p, 1] = n1
        normals[p, 2] = n2
        kept += 1
    return kept, nd


@kernel
def compose_deferred(samples, deferred, factors, n, rgb):
    """Finish the textured hits that shade_mesh deferred: rgb[deferred[j]] = 8-bit (base * sample / 255) * light
    for j < n, ``samples`` (>= n, 3) uint8 from cv2.remap, ``factors`` (>= n, 4) float32 base colour and light."""
    inv255 = np.float32(1.0 / 255.0)
    for j in range(n):
        p = deferred[j]
        s = factors[j, 3]
        for k in range(3):
            rgb[p, k] = _to_u8((factors[j, k] * (np.float32(samples[j, k]) * inv255)) * s)


@kernel
def compose_lut(samples, deferred, lut, n, rgb):
    """rgb[deferred[j]] = lut[samples[j]] per channel for j < n (a textured plane's cv2.remap samples through
    its 8-bit colour table ``lut`` (256, 3) uint8)."""
    for j in range(n):
        p = deferred[j]
        for k in range(3):
            rgb[p, k] = lut[samples[j, k], k]


@kernel
def keep_held(maps, deferred, n, mask, inst):
    """Keep, in order, the first ``n`` deferred samples (map coordinates ``maps`` (2, >= n), frame pixels
    ``deferred``) whose pixel's instance id in ``mask`` is still ``inst``; returns how many are kept."""
    kept = 0
    for j in range(n):
        p = deferred[j]
        if mask[p] == inst:
            maps[0, kept] = maps[0, j]
            maps[1, kept] = maps[1, j]
            deferred[kept] = p
            kept += 1
    return kept


@kernel
def no_return_to_zero(depth):
    """depth[p] = 0 where it is inf (no surface): the renderer's depth convention, in place."""
    for p in range(depth.shape[0]):
        if depth[p] == np.inf:
            depth[p] = 0.0


@kernel
def plane_composite(xs, ys, geo, check, uv, textured, tex_h, tex_w, colour, normal, depth, rgb, mask, normals, inst,
                    maps, deferred):
    """Intersect every pixel's ray with a rectangle analytically and keep the hits nearer than the frame's;
    returns how many were kept.

    ``geo`` (float64): num, n0, n1, n2 (the ray (x, y, 1) meets the plane at z = num / (n . (x, y, 1))),
    then g1 (3), p0 . g1, g2 (3), p0 . g2 (the edge coordinates s, t = z (x, y, 1) . g - p0 . g, tested
    for [0, 1] only where ``check``). ``uv`` (2, 4) float32: texture coordinate k = z (x, y, 1) . uv[k, :3]
    + uv[k, 3]. ``normal`` (3,) float32 camera frame. Untextured: rgb = ``colour`` (3,) uint8. Textured,
    the colour is left to cv2.remap and compose_lut: kept pixel j gets its map coordinates (in a
    tex_h x tex_w texture) in ``maps`` (2, >= H*W) float32 and its frame pixel in ``deferred``."""
    height, width = ys.shape[0], xs.shape[0]
    num, m0, m1, m2 = geo[0], geo[1], geo[2], geo[3]
    kept = 0
    for r in range(height):
        y = np.float64(ys[r])
        y32 = ys[r]
        for c in range(width):
            x = np.float64(xs[c])
            z64 = num / (x * m0 + (y * m1 + m2))
            if check:
                s = z64 * (x * geo[4] + (y * geo[5] + geo[6])) - geo[7]
                t = z64 * (x * geo[8] + (y * geo[9] + geo[10])) - geo[11]
                if not (z64 > 0 and s >= 0 and s <= 1 and t >= 0 and t <= 1):
                    continue
            z = np.float32(z64)
            p = r * width + c
            if not z < depth[p]:
                continue
            depth[p] = z
            if textured:
                x32 = xs[c]
                tu = (x32 * uv[0, 0] + (y32 * uv[0, 1] + uv[0, 2])) * z + uv[0, 3]
                tv = (x32 * uv[1, 0] + (y32 * uv[1, 1] + uv[1, 2])) * z + uv[1, 3]
                maps[0, kept] = tex_coord(tu, tex_w)
                maps[1, kept] = tex_coord(np.float32(1.0) - tv, tex_h)
                deferred[kept] = p
            else:
                rgb[p, 0] = colour[0]
                rgb[p, 1] = colour[1]
                rgb[p, 2] = colour[2]
            mask[p] = inst
            normals[p, 0] = normal[0]
            normals[p, 1] = normal[1]
            normals[p, 2] = normal[2]
            kept += 1
    return kept

"""Vertex colours -> a texture on a UV atlas, for meshes that open textured in Blender and others.

xatlas cuts the mesh into charts and packs them into one square atlas (`uv_atlas`); each
triangle is then filled in texture space with its corners' colours interpolated barycentrically
at the texel centres (`bake_vertex_colors`), which is what a renderer does with vertex colours,
so the textured mesh looks like the vertex-coloured one. Texels outside every triangle but
within `PAD_TEXELS` of one take their neighbours' colour: bilinear sampling at a chart's edge
then never reaches the atlas' black background.

UVs follow trimesh's (OpenGL) convention: v up, so texel row ``(1 - v) * height``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import xatlas

from o2recon_core.mesh import barycentric_2d

#: Texels between charts and the dilation that fills them.
PAD_TEXELS = 4
#: Atlas sizes: about `TEXELS_PER_FACE` texels per triangle, a power of two between these.
MIN_SIZE, MAX_SIZE = 512, 4096
TEXELS_PER_FACE = 24
#: Faces xatlas charts at once at most (`uv_atlas`).
CHUNK_FACES = 20_000


@dataclass(frozen=True)
class UVAtlas:
    """A mesh cut along its charts' seams: new vertex i is old vertex `vmapping[i]`, at `uvs[i]`."""

    vmapping: np.ndarray  # (V',) int64 original vertex per new vertex
    faces: np.ndarray  # (F, 3) int64 into the new vertices
    uvs: np.ndarray  # (V', 2) float64 in [0, 1]
    width: int  # the atlas in texels: xatlas grows it past the asked size where the charts need it
    height: int


def atlas_size(face_count: int) -> int:
    """The power of two nearest `TEXELS_PER_FACE` texels per face, within MIN_SIZE..MAX_SIZE."""
    side = np.sqrt(max(face_count, 1) * TEXELS_PER_FACE)
    return int(np.clip(2 ** round(np.log2(side)), MIN_SIZE, MAX_SIZE))


def uv_atlas(vertices: np.ndarray, faces: np.ndarray, size: int | None = None) -> UVAtlas:
    """xatlas' charts of the mesh packed into one atlas of about `size` (default `atlas_size`) texels
    a side. xatlas' charting grows about with the square of a mesh's faces (2.5 s at 20k faces,
    60 s at 87k), so a larger mesh goes in as spatially compact pieces of at most `CHUNK_FACES`
    (`_compact_chunks`), charted one by one and packed together."""
    size = atlas_size(len(faces)) if size is None else int(size)
    vertices, faces = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    atlas = xatlas.Atlas()
    chunks = _compact_chunks(vertices[faces].mean(axis=1)) if len(faces) > CHUNK_FACES else [np.arange(len(faces))]
    used = []
    for chunk in chunks:
        corners = np.unique(faces[chunk])
        used.append(corners)
        atlas.add_mesh(np.ascontiguousarray(vertices[corners], dtype=np.float32),
                       np.ascontiguousarray(np.searchsorted(corners, faces[chunk]), dtype=np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution, pack.padding, pack.bilinear = size, PAD_TEXELS, True
    atlas.generate(xatlas.ChartOptions(), pack)
    vmapping, new_faces, uvs, offset = [], [], [], 0
    for i, corners in enumerate(used):
        vm, f, uv = atlas.get_mesh(i)
        vmapping.append(corners[vm.astype(np.int64)])
        new_faces.append(f.astype(np.int64) + offset)
        uvs.append(uv.astype(np.float64))
        offset += len(vm)
    return UVAtlas(np.concatenate(vmapping), np.concatenate(new_faces), np.concatenate(uvs),
                   int(atlas.width), int(atlas.height))


def _compact_chunks(centres: np.ndarray) -> list[np.ndarray]:
    """Face indices in pieces of at most `CHUNK_FACES`, split at the median of the longest side
    (a k-d tree's cells): each piece is spatially compact, so its charts are as good as whole."""
    pieces, todo = [], [np.arange(len(centres))]
    while todo:
        idx = todo.pop()
        if len(idx) <= CHUNK_FACES:
            pieces.append(idx)
            continue
        axis = int(np.argmax(np.ptp(centres[idx], axis=0)))
        order = idx[np.argsort(centres[idx, axis], kind="stable")]
        todo += [order[:len(order) // 2], order[len(order) // 2:]]
    return pieces


def bake_vertex_colors(uvs: np.ndarray, faces: np.ndarray, colors: np.ndarray, width: int, height: int,
                       max_pairs: int = 4_000_000) -> np.ndarray:
    """(height, width, C) uint8 texture: each triangle's texels (centres inside it in UV space) get its
    corners' `colors` (V, C uint8) interpolated barycentrically; empty texels near a chart are
    dilated into (`PAD_TEXELS`), the rest stay 0."""
    colors = np.asarray(colors, dtype=np.float64)
    px = np.stack([uvs[:, 0] * width, (1.0 - uvs[:, 1]) * height], axis=1)  # texel units, centres at +0.5
    tri = px[faces]  # (F, 3, 2)
    x0 = np.clip(np.floor(tri[:, :, 0].min(1) - 0.5), 0, width - 1).astype(np.int64)
    x1 = np.clip(np.ceil(tri[:, :, 0].max(1) - 0.5), 0, width - 1).astype(np.int64)
    y0 = np.clip(np.floor(tri[:, :, 1].min(1) - 0.5), 0, height - 1).astype(np.int64)
    y1 = np.clip(np.ceil(tri[:, :, 1].max(1) - 0.5), 0, height - 1).astype(np.int64)
    w, h = x1 - x0 + 1, y1 - y0 + 1
    counts = w * h
    image = np.zeros((width * height, colors.shape[1]), np.float64)
    filled = np.zeros(width * height, bool)
    bounds = np.cumsum(counts)
    start = 0
    while start < len(faces):  # faces in groups of at most `max_pairs` (texel, face) candidates
        base = bounds[start - 1] if start else 0
        stop = max(int(np.searchsorted(bounds, base + max_pairs, side="right")), start + 1)
        c = counts[start:stop]
        face = np.repeat(np.arange(start, stop), c)
        local = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
        tx, ty = x0[face] + local % w[face], y0[face] + local // w[face]
        lam, inside = barycentric_2d(np.stack([tx + 0.5, ty + 0.5], axis=1), tri[face])
        f, lam = face[inside], lam[inside]
        texel = (ty * width + tx)[inside]
        image[texel] = np.einsum("nk,nkc->nc", lam, colors[faces[f]])
        filled[texel] = True
        start = stop
    return _dilate(image.reshape(height, width, -1), filled.reshape(height, width), PAD_TEXELS)


def _dilate(image: np.ndarray, filled: np.ndarray, steps: int) -> np.ndarray:
    """Empty texels next to filled ones take their filled neighbours' mean, `steps` times over."""
    kernel = np.ones((3, 3), np.float32)
    image = image * filled[..., None]
    for _ in range(steps):
        weight = cv2.filter2D(filled.astype(np.float32), -1, kernel, borderType=cv2.BORDER_CONSTANT)
        grow = (~filled) & (weight > 0)
        if not grow.any():
            break
        for ch in range(image.shape[2]):
            total = cv2.filter2D(image[..., ch].astype(np.float32), -1, kernel, borderType=cv2.BORDER_CONSTANT)
            image[..., ch] = np.where(grow, total / np.maximum(weight, 1e-6), image[..., ch])
        filled = filled | grow
    return np.clip(np.round(image), 0, 255).astype(np.uint8)

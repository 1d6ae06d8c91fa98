"""The example site model: a small harbour basin around the example mission, in NumPy.

    python -m jaxrov.deploy.twin.example_site --out jaxrov/deploy/missions   # the shipped pair
    python -m jaxrov.deploy.twin.example_site --out /tmp/s --triangles 200000 --formats glb

A photogrammetric model of a real site is the user's file; this one stands in for it, so the
3D twin has something to draw out of the box and the tests and the benchmark have sites of a
known size. It matches the bundled mission (``jaxrov/deploy/missions/example.json``, a 25 m x
20 m workspace with corner 0 at the NED origin): a seabed 4.5 to 6.5 m deep with a gentle
slope and ripples, quay walls on the west, east and south of the basin (open to the north,
past the gate), a floating pontoon, a row of pilings beyond the gate and two mooring blocks
on the seabed.

The files are written in a *model* frame, as an exporter would, not in NED: glTF's y-up
convention with x east and the origin at the workspace's centre, i.e. :data:`EXAMPLE_TRANSFORM`
(axes ``"EUS"``, offset ``[12.5, 10, 0]``), which the example mission's ``site_transform``
states. The GLB, PLY and OBJ writers are plain: positions, per-vertex colours, triangles.
"""

from __future__ import annotations

import json
import os
import struct
import sys

import numpy as np

from jaxrov.deploy.site import SiteTransform

#: the shipped example's frame (the example mission's ``site_transform``)
EXAMPLE_TRANSFORM = SiteTransform(axes="EUS", scale=1.0, yaw_deg=0.0, offset_ned=(12.5, 10.0, 0.0))
#: the basin's extent, NED metres: north from, to; east from, to
BASIN_NED = (-4.0, 32.0, -3.0, 23.0)

_SAND, _STONE, _WOOD, _YELLOW, _CONCRETE = (
    (0.74, 0.66, 0.46),
    (0.56, 0.56, 0.58),
    (0.36, 0.26, 0.16),
    (0.95, 0.78, 0.15),
    (0.45, 0.45, 0.50),
)


class Mesh:
    """Triangles being built: ``positions`` (V, 3) NED metres, ``colors`` (V, 3) 0..1,
    ``faces`` (T, 3) vertex indices."""

    def __init__(self):
        self.p, self.c, self.f, self.n = [], [], [], 0

    def add(self, positions, faces, color) -> None:
        positions = np.asarray(positions, np.float64).reshape(-1, 3)
        col = np.broadcast_to(np.asarray(color, np.float64), positions.shape)
        self.p.append(positions)
        self.c.append(col)
        self.f.append(np.asarray(faces, np.int64).reshape(-1, 3) + self.n)
        self.n += len(positions)

    def box(self, n0, n1, e0, e1, d0, d1, color) -> None:
        """An axis-aligned box, NED ranges (d0 < d1: top to bottom); 4 vertices a face, so
        each face keeps its own normal (flat shading, :meth:`arrays`)."""
        c = np.array([(n, e, d) for n in (n0, n1) for e in (e0, e1) for d in (d0, d1)])
        # corner index = 4 i_n + 2 i_e + i_d; faces wound outward
        q = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
        pts = np.concatenate([c[list(f)] for f in q])
        tri = [
            t
            for k in range(6)
            for t in ((4 * k, 4 * k + 1, 4 * k + 2), (4 * k, 4 * k + 2, 4 * k + 3))
        ]
        self.add(pts, tri, color)

    def column(self, n, e, r, d0, d1, color, sides=16) -> None:
        """A vertical cylinder of radius ``r`` from depth ``d0`` down to ``d1`` (the caps
        apart from the side, so the side's normals stay horizontal)."""
        a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
        ring = np.stack([n + r * np.cos(a), e + r * np.sin(a)], 1)
        top, bot = (
            np.column_stack([ring, np.full(sides, d0)]),
            np.column_stack([ring, np.full(sides, d1)]),
        )
        f = []
        for i in range(sides):
            j = (i + 1) % sides
            f += [(i, j, sides + j), (i, sides + j, sides + i)]
        self.add(np.vstack([top, bot]), f, color)
        self.add(
            np.vstack([top, [[n, e, d0]]]),
            [(sides, (i + 1) % sides, i) for i in range(sides)],
            color,
        )
        self.add(
            np.vstack([bot, [[n, e, d1]]]),
            [(sides, i, (i + 1) % sides) for i in range(sides)],
            color,
        )

    def arrays(self):
        """``(positions (V, 3) f4, colors (V, 3) f4, faces (T, 3) u4)``; the colours carry
        baked light (a sun from above the south-west, as a photogrammetric texture carries
        the site's own light: the page draws site colours unlit)."""
        p, c, f = np.vstack(self.p), np.vstack(self.c), np.vstack(self.f)
        fn = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
        vn = np.zeros_like(p)
        for k in range(3):
            np.add.at(vn, f[:, k], fn)
        vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
        sun = np.array([-0.35, -0.45, -0.82]) / np.linalg.norm([-0.35, -0.45, -0.82])
        shade = 0.45 + 0.6 * np.abs(vn @ sun)[:, None]
        return (
            p.astype(np.float32),
            np.clip(c * shade, 0, 1).astype(np.float32),
            f.astype(np.uint32),
        )


def seabed_depth_m(n, e):
    """The example seabed's depth (positive down), metres: a slope to the north, ripples."""
    return 4.8 + 0.045 * n + 0.25 * np.sin(0.9 * n + 0.3 * e) * np.cos(0.7 * e)


def example_site(seabed_cells: tuple[int, int] = (72, 52)) -> Mesh:
    """The harbour basin (module docstring), NED; ``seabed_cells`` (north, east) sets the
    seabed's resolution and so the triangle count (2 per cell, + 328 for the structures)."""
    n0, n1, e0, e1 = BASIN_NED
    cn, ce = (int(c) for c in seabed_cells)
    if cn < 2 or ce < 2:
        raise ValueError(f"seabed_cells must be >= 2 each, got {seabed_cells}")
    m = Mesh()
    nn, ee = np.meshgrid(np.linspace(n0, n1, cn + 1), np.linspace(e0, e1, ce + 1), indexing="ij")
    dd = seabed_depth_m(nn, ee)
    pts = np.stack([nn, ee, dd], -1).reshape(-1, 3)
    shade = 0.85 + 0.15 * (dd.reshape(-1, 1) - dd.min()) / max(np.ptp(dd), 1e-9)
    idx = np.arange((cn + 1) * (ce + 1)).reshape(cn + 1, ce + 1)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    m.add(pts, faces, np.asarray(_SAND) * (1.1 - 0.3 * shade))
    bottom = float(dd.max()) + 0.5
    m.box(n0, n1, e0 - 1.5, e0, -0.6, bottom, _STONE)  # west quay
    m.box(n0, n1, e1, e1 + 1.5, -0.6, bottom, _STONE)  # east quay
    m.box(n0 - 1.5, n0, e0 - 1.5, e1 + 1.5, -0.6, bottom, _STONE)  # south quay
    m.box(2.0, 8.0, 18.2, 20.2, -0.3, 0.35, _YELLOW)  # a pontoon at the surface (east side)
    for e in (4.0, 8.0, 12.0, 16.0):  # pilings beyond the gate
        m.column(28.0, e, 0.25, -0.8, float(seabed_depth_m(28.0, e)) + 0.2, _WOOD)
    for n, e in ((13.5, 2.5), (4.0, 16.5)):  # mooring blocks on the seabed
        d = float(seabed_depth_m(n, e))
        m.box(n - 0.6, n + 0.6, e - 0.6, e + 0.6, d - 0.8, d + 0.2, _CONCRETE)
    return m


def cells_for_triangles(triangles: int) -> tuple[int, int]:
    """Seabed cells (north, east) giving about ``triangles`` triangles in all."""
    n0, n1, e0, e1 = BASIN_NED
    k = max(8.0, (triangles - 328) / 2.0)
    aspect = (n1 - n0) / (e1 - e0)
    cn = max(2, round((k * aspect) ** 0.5))
    return cn, max(2, round(k / cn))


# ---- writers ------------------------------------------------------------------------------
def write_glb(path, positions, colors, faces) -> None:
    """A binary glTF 2.0: one mesh, POSITION + COLOR_0 (float) + uint32 indices."""
    pos, col = np.ascontiguousarray(positions, "<f4"), np.ascontiguousarray(colors, "<f4")
    idx = np.ascontiguousarray(faces, "<u4")
    chunks = [pos.tobytes(), col.tobytes(), idx.tobytes()]
    offsets = np.cumsum([0] + [len(c) for c in chunks])
    doc = {
        "asset": {"version": "2.0", "generator": "jaxrov.deploy.twin.example_site"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "site"}],
        "meshes": [{"primitives": [{
            "attributes": {"POSITION": 0, "COLOR_0": 1}, "indices": 2, "material": 0}]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorFactor": [1, 1, 1, 1],
                       "metallicFactor": 0.0, "roughnessFactor": 1.0}, "doubleSided": True}],
        "buffers": [{"byteLength": int(offsets[-1])}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": int(offsets[i]), "byteLength": len(chunks[i]),
             "target": 34963 if i == 2 else 34962}
            for i in range(3)
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": len(pos), "type": "VEC3",
             "min": pos.min(0).tolist(), "max": pos.max(0).tolist()},
            {"bufferView": 1, "componentType": 5126, "count": len(col), "type": "VEC3"},
            {"bufferView": 2, "componentType": 5125, "count": int(idx.size), "type": "SCALAR"},
        ],
    }  # fmt: skip
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    bin_ = b"".join(chunks)
    bin_ += b"\0" * (-len(bin_) % 4)
    total = 12 + 8 + len(js) + 8 + len(bin_)
    with open(path, "wb") as f:
        f.write(struct.pack("<4sII", b"glTF", 2, total))
        f.write(struct.pack("<II", len(js), 0x4E4F534A) + js)
        f.write(struct.pack("<II", len(bin_), 0x004E4942) + bin_)


def write_ply(path, positions, colors, faces) -> None:
    """A binary little-endian PLY: float x y z, uchar red green blue; triangle faces."""
    nv, nf = len(positions), len(faces)
    head = (
        "ply\nformat binary_little_endian 1.0\ncomment jaxrov.deploy.twin.example_site\n"
        f"element vertex {nv}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {nf}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    v = np.zeros(nv, [("p", "<f4", 3), ("c", "u1", 3)])
    v["p"] = positions
    v["c"] = np.clip(np.round(np.asarray(colors) * 255), 0, 255)
    fr = np.zeros(nf, [("k", "u1"), ("i", "<i4", 3)])
    fr["k"] = 3
    fr["i"] = faces
    with open(path, "wb") as f:
        f.write(head.encode("ascii") + v.tobytes() + fr.tobytes())


def write_obj(path, positions, faces) -> None:
    """A Wavefront OBJ: ``v`` and ``f`` lines (1-based), no materials."""
    with open(path, "w") as f:
        f.write("# jaxrov.deploy.twin.example_site\n")
        np.savetxt(f, np.asarray(positions), fmt="v %.4f %.4f %.4f")
        np.savetxt(f, np.asarray(faces, np.int64) + 1, fmt="f %d %d %d")


def write_example(
    out_dir,
    seabed_cells=(72, 52),
    formats=("glb", "ply"),
    stem="example-site",
    transform: SiteTransform = EXAMPLE_TRANSFORM,
) -> dict:
    """Write the example site in ``transform``'s model frame; returns ``{format: path}``."""
    pos_ned, col, faces = example_site(seabed_cells).arrays()
    r, off = transform.scale * transform.rotation(), np.asarray(transform.offset_ned)
    pos = ((pos_ned.astype(np.float64) - off) @ np.linalg.inv(r).T).astype(np.float32)
    os.makedirs(out_dir, exist_ok=True)
    paths = {}
    for fmt in formats:
        p = os.path.join(out_dir, f"{stem}.{fmt}")
        if fmt == "glb":
            write_glb(p, pos, col, faces)
        elif fmt == "ply":
            write_ply(p, pos, col, faces)
        elif fmt == "obj":
            write_obj(p, pos, faces)
        else:
            raise ValueError(f"unknown format {fmt!r} (glb, ply, obj)")
        paths[fmt] = p
    return paths


def main(argv=None) -> int:
    from jaxrov.deploy import cli

    a = cli.example_site_parser(__doc__.split("\n")[0]).parse_args(argv)
    cells = (72, 52) if a.triangles is None else cells_for_triangles(a.triangles)
    paths = write_example(a.out, cells, a.formats.split(","), a.stem)
    from jaxrov.deploy.site import load_site

    for p in paths.values():
        print(load_site(p, EXAMPLE_TRANSFORM).summary() + f"  -> {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

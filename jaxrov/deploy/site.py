"""The 3D twin's site model: the user's reconstruction of the test site, checked at the boundary.

The paper supervises its harbour trial with a photogrammetric model of the site. The 3D twin
(:mod:`jaxrov.deploy.twin`, ``--twin-site FILE``) draws such a model under the vehicle; this
module checks the file *before the mission starts*, in NumPy and the standard library only
(the vehicle's light install), so a missing, corrupt, too large or unknown file is one
:class:`SiteError` at start instead of a page that fails half-way through a mission.

Formats (what photogrammetry tools export; the page draws them with three.js's loaders):

* glTF 2.0: ``.glb`` (binary, self-contained) or ``.gltf`` (JSON; its buffers and images are
  files beside it, or ``data:`` URIs). Checked: the GLB header and chunks, the JSON, every
  buffer, buffer view and accessor range, the meshes' ``POSITION`` accessors; refused: a
  compression extension the page has no decoder for (Draco, meshopt, Basis).
* PLY (``ascii``, ``binary_little_endian``, ``binary_big_endian``): a ``vertex`` element with
  ``x y z`` (optional ``red green blue``) and optionally a ``face`` element (a list property
  ``vertex_indices``). Without faces it is a point cloud, drawn as points. Checked: the header,
  the file's length against it, vertex indices in range, finite coordinates.
* OBJ: ``v`` and ``f`` lines (geometry only: ``mtllib`` materials and textures are not
  loaded; the page draws the mesh in one colour). Checked: finite vertices, face indices in
  range (1-based and negative), at least one face.

Limits (:data:`MAX_SITE_BYTES`, :data:`MAX_SITE_TRIANGLES`, :data:`MAX_SITE_POINTS`): the
page is benchmarked at 200 000 triangles with software WebGL (``benchmarks/twin3d_speed.py``);
the triangle limit is five times that. Decimate a larger reconstruction (e.g. MeshLab's
quadric edge collapse), as the paper did for its Unity twin.

The model's frame is not the mission's: :class:`SiteTransform` maps it to local NED (x north,
y east, z down, metres; heading from north, clockwise), given in the mission file
(``"site_transform"``, :func:`transform_from_dict`) or by the ``--twin-site-*`` flags::

    p_ned = offset_ned + scale * Rz(yaw) @ A(axes) @ p_model

``axes`` names, for the model's x, y and z axes in turn, the NED direction each points to
(``N S E W U D``): ``"NED"`` is the identity, ``"ENU"`` a z-up east-north-up survey frame,
``"EUS"`` glTF's y-up convention with x east (then -z is north). ``yaw_deg`` turns the
result about the down axis, clockwise seen from above (a model whose north is 10 degrees
east of the mission's north: ``yaw_deg`` 10). ``scale`` converts model units to metres.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import struct

import numpy as np

#: a site file is at most this many bytes (with a .gltf's buffers and images)
MAX_SITE_BYTES = 128 << 20
#: triangles drawn, at most (5x the benchmarked 200 000; docs/twin3d.md)
MAX_SITE_TRIANGLES = 1_000_000
#: points of a point cloud (PLY without faces), at most
MAX_SITE_POINTS = 2_000_000
#: the formats, by file extension
SITE_FORMATS = {".glb": "glb", ".gltf": "gltf", ".ply": "ply", ".obj": "obj"}
#: glTF extensions the page cannot decode (no decoder is vendored): refused when required
_GLTF_NEEDS_DECODER = (
    "KHR_draco_mesh_compression",
    "EXT_meshopt_compression",
    "KHR_meshopt_compression",
    "KHR_texture_basisu",
)
_AXES = {
    "N": (1.0, 0.0, 0.0),
    "S": (-1.0, 0.0, 0.0),
    "E": (0.0, 1.0, 0.0),
    "W": (0.0, -1.0, 0.0),
    "D": (0.0, 0.0, 1.0),
    "U": (0.0, 0.0, -1.0),
}


class SiteError(ValueError):
    """A site model the twin cannot draw: missing, unreadable, corrupt, too large, or in an
    unknown format; or a bad transform. The message names the file and what was wrong."""


# ---- the transform ------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SiteTransform:
    """Model frame -> local NED (module docstring). ``offset_ned``: where the model's origin
    lies, ``[n, e, d]`` metres."""

    axes: str = "NED"
    scale: float = 1.0
    yaw_deg: float = 0.0
    offset_ned: tuple = (0.0, 0.0, 0.0)

    def __post_init__(self):
        axes = self.axes.upper() if isinstance(self.axes, str) else self.axes
        if not isinstance(axes, str) or len(axes) != 3 or set(axes) - set(_AXES):
            raise SiteError(
                f"site transform axes must be 3 letters from N S E W U D (the NED direction of "
                f"the model's x, y, z), e.g. 'ENU' or 'EUS', got {self.axes!r}"
            )
        a = np.array([_AXES[c] for c in axes]).T  # columns: the model's axes in NED
        det = float(np.linalg.det(a))
        if abs(det) < 0.5:
            raise SiteError(f"site transform axes {axes!r} name one direction twice")
        if det < 0:
            raise SiteError(
                f"site transform axes {axes!r} are left-handed (a mirror image of the site); "
                "a right-handed frame is expected, e.g. 'ENU', 'NED', 'EUS'"
            )
        for name, v, lo_open in (("scale", self.scale, True), ("yaw_deg", self.yaw_deg, False)):
            if not _finite(v) or (lo_open and v <= 0):
                raise SiteError(
                    f"site transform {name} must be a finite number"
                    f"{' > 0' if lo_open else ''}, got {v!r}"
                )
        off = self.offset_ned
        if not isinstance(off, (list, tuple)) or len(off) != 3 or not all(_finite(x) for x in off):
            raise SiteError(f"site transform offset_ned must be [n, e, d] metres, got {off!r}")
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "scale", float(self.scale))
        object.__setattr__(self, "yaw_deg", float(self.yaw_deg))
        object.__setattr__(self, "offset_ned", tuple(float(x) for x in off))

    def rotation(self) -> np.ndarray:
        """``(3, 3)``: ``Rz(yaw) @ A(axes)``, model axes to NED."""
        a = np.array([_AXES[c] for c in self.axes]).T
        y = math.radians(self.yaw_deg)
        c, s = math.cos(y), math.sin(y)
        rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # clockwise from above
        return rz @ a

    def matrix(self) -> np.ndarray:
        """``(4, 4)`` homogeneous model -> NED matrix (row-major)."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation()
        m[:3, 3] = self.offset_ned
        return m

    def apply(self, points_model) -> np.ndarray:
        """``(P, 3)`` model coordinates -> ``(P, 3)`` NED metres."""
        p = np.asarray(points_model, np.float64).reshape(-1, 3)
        return p @ (self.scale * self.rotation()).T + np.asarray(self.offset_ned)

    def as_dict(self) -> dict:
        return {
            "axes": self.axes,
            "scale": self.scale,
            "yaw_deg": self.yaw_deg,
            "offset_ned": list(self.offset_ned),
        }


def _finite(v) -> bool:
    try:
        return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
    except OverflowError:
        return False


TRANSFORM_KEYS = ("axes", "scale", "yaw_deg", "offset_ned")


def transform_from_dict(d, where: str = "site_transform") -> SiteTransform:
    """A :class:`SiteTransform` from a mission's ``"site_transform"`` object (every key
    optional: ``axes``, ``scale``, ``yaw_deg``, ``offset_ned``; ``comment`` allowed).
    Raises :class:`SiteError` naming ``where`` and the field."""
    if not isinstance(d, dict):
        raise SiteError(f"{where} must be an object {{axes, scale, yaw_deg, offset_ned}}")
    unknown = sorted(set(d) - set(TRANSFORM_KEYS) - {"comment"})
    if unknown:
        raise SiteError(f"{where}: unknown field(s) {unknown}; known: {list(TRANSFORM_KEYS)}")
    try:
        return SiteTransform(**{k: d[k] for k in TRANSFORM_KEYS if k in d})
    except SiteError as e:
        raise SiteError(f"{where}: {e}") from None


def merge_transform(base: SiteTransform | None, **overrides) -> SiteTransform:
    """``base`` (default: the identity) with the given fields replaced (``None``: kept), as
    the ``--twin-site-*`` flags override the mission's ``site_transform``."""
    kw = (base or SiteTransform()).as_dict()
    kw.update({k: v for k, v in overrides.items() if v is not None})
    return SiteTransform(**kw)


# ---- the file -----------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SiteModel:
    """A checked site file. ``files``: the served name -> path of every file the page may
    fetch (the model, and a .gltf's buffers and images; nothing else is served);
    ``bbox_model``: ``(2, 3)`` min/max corners in the model's frame, or ``None`` when not
    known without reading every vertex through a node hierarchy."""

    path: str
    format: str
    size_bytes: int
    triangles: int
    vertices: int
    points: bool  # a point cloud (PLY without faces)
    bbox_model: np.ndarray | None
    files: dict
    transform: SiteTransform

    @property
    def entry(self) -> str:
        return os.path.basename(self.path)

    def bbox_ned(self) -> np.ndarray | None:
        """``(2, 3)`` NED min/max of the transformed bounding box, or ``None``."""
        if self.bbox_model is None:
            return None
        lo, hi = self.bbox_model
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        p = self.transform.apply(corners)
        return np.stack([p.min(0), p.max(0)])

    def info(self) -> dict:
        """What the page needs (``/api/site``): JSON-safe."""
        bb = self.bbox_ned()
        return {
            "name": self.entry,
            "format": self.format,
            "url": "/site/" + self.entry,
            "bytes": self.size_bytes,
            "triangles": self.triangles,
            "vertices": self.vertices,
            "points": self.points,
            "transform": self.transform.as_dict(),
            "matrix_ned": self.transform.matrix().reshape(-1).tolist(),
            "bbox_ned": None if bb is None else bb.tolist(),
        }

    def summary(self) -> str:
        what = f"{self.vertices} points" if self.points else f"{self.triangles} triangles"
        bb = self.bbox_ned()
        where = (
            ""
            if bb is None
            else f", NED box n {bb[0, 0]:.1f}..{bb[1, 0]:.1f} e {bb[0, 1]:.1f}..{bb[1, 1]:.1f} "
            f"d {bb[0, 2]:.1f}..{bb[1, 2]:.1f} m"
        )
        return f"{self.entry} ({self.format}, {self.size_bytes / 1e6:.1f} MB, {what}{where})"


#: ``--twin-site example``: the example harbour (:mod:`jaxrov.deploy.twin.example_site`)
EXAMPLE_SITE = os.path.join(
    os.path.dirname(os.path.abspath(__file__)), "missions", "example-site.glb"
)


def resolve_site_path(spec: str) -> str:
    """``"example"`` -> the bundled :data:`EXAMPLE_SITE`; any other string is a path."""
    return EXAMPLE_SITE if spec == "example" else os.fspath(spec)


def load_site(path, transform: SiteTransform | None = None) -> SiteModel:
    """Check the site file at ``path`` (module docstring) and return its :class:`SiteModel`;
    :class:`SiteError` (one line: the file and what was wrong) otherwise."""
    path = os.fspath(path)
    transform = transform or SiteTransform()
    ext = os.path.splitext(path)[1].lower()
    if ext not in SITE_FORMATS:
        raise SiteError(
            f"site model {path}: unknown format {ext or '(no extension)'!r}; the twin takes "
            f"{', '.join(SITE_FORMATS)} (glTF 2.0, PLY, OBJ)"
        )
    if not os.path.isfile(path):
        raise SiteError(f"site model not found: {path}")
    size = os.path.getsize(path)
    if size > MAX_SITE_BYTES:
        raise SiteError(
            f"site model {path} is {size / 2**20:.1f} MiB; at most {MAX_SITE_BYTES >> 20} MiB "
            f"(decimate it: the page is meant for <= {MAX_SITE_TRIANGLES} triangles)"
        )
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise SiteError(f"site model {path} cannot be read ({e})") from e
    fmt = SITE_FORMATS[ext]
    try:
        parsed = {
            "glb": _check_glb,
            "gltf": _check_gltf_file,
            "ply": _check_ply,
            "obj": _check_obj,
        }[fmt](data, os.path.dirname(os.path.abspath(path)))
    except SiteError as e:
        raise SiteError(f"site model {path}: {e}") from None
    except (
        ValueError,
        TypeError,
        KeyError,
        IndexError,
        OverflowError,
        struct.error,
        RecursionError,
        UnicodeDecodeError,
    ) as e:
        raise SiteError(f"site model {path}: corrupt {fmt} ({type(e).__name__}: {e})") from None
    triangles, vertices, points, bbox, extra = parsed
    total = size + sum(os.path.getsize(p) for p in extra.values())
    if total > MAX_SITE_BYTES:
        raise SiteError(
            f"site model {path} and its files are {total / 2**20:.1f} MiB; at most "
            f"{MAX_SITE_BYTES >> 20} MiB"
        )
    if triangles > MAX_SITE_TRIANGLES:
        raise SiteError(
            f"site model {path} has {triangles} triangles; the twin draws at most "
            f"{MAX_SITE_TRIANGLES} (decimate it, e.g. MeshLab's quadric edge collapse)"
        )
    if points and vertices > MAX_SITE_POINTS:
        raise SiteError(f"site model {path} has {vertices} points; at most {MAX_SITE_POINTS}")
    if not points and triangles == 0:
        raise SiteError(f"site model {path} has no triangles to draw")
    if bbox is not None and not np.all(np.isfinite(bbox)):
        raise SiteError(f"site model {path} has non-finite coordinates")
    files = {os.path.basename(path): os.path.abspath(path), **extra}
    return SiteModel(
        path=path,
        format=fmt,
        size_bytes=int(total),
        triangles=int(triangles),
        vertices=int(vertices),
        points=bool(points),
        bbox_model=bbox,
        files=files,
        transform=transform,
    )


# ---- glTF ---------------------------------------------------------------------------------
_COMPONENT_BYTES = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_TYPE_SIZE = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


def _check_glb(data: bytes, base_dir: str):
    if len(data) < 20 or data[:4] != b"glTF":
        raise SiteError("not a GLB file (no 'glTF' magic at the start)")
    version, length = struct.unpack_from("<II", data, 4)
    if version != 2:
        raise SiteError(f"GLB version {version}; the twin reads glTF 2.0")
    if length != len(data):
        raise SiteError(
            f"truncated or padded GLB: the header says {length} bytes, the file has {len(data)}"
        )
    json_len, json_type = struct.unpack_from("<II", data, 12)
    if json_type != 0x4E4F534A or 20 + json_len > len(data):
        raise SiteError("corrupt GLB: the first chunk is not a JSON chunk of the stated length")
    doc = json.loads(data[20 : 20 + json_len].decode("utf-8"))
    off, bin_len = 20 + json_len, None
    if off + 8 <= len(data):
        n, kind = struct.unpack_from("<II", data, off)
        if kind == 0x004E4942:
            if off + 8 + n > len(data):
                raise SiteError("corrupt GLB: the BIN chunk runs past the end of the file")
            bin_len = n
    return _check_gltf(doc, base_dir, bin_len)


def _check_gltf_file(data: bytes, base_dir: str):
    return _check_gltf(json.loads(data.decode("utf-8")), base_dir, None)


def _index(obj, key, seq, what):
    i = obj.get(key)
    if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < len(seq):
        raise SiteError(f"{what}: {key} {i!r} does not name one of the {len(seq)} entries")
    return seq[i]


def _uri_file(uri: str, base_dir: str, what: str) -> tuple[str, str]:
    """A relative URI beside the model: ``(the name the page asks for, the file's path)``;
    the file must exist, inside ``base_dir``."""
    from urllib.parse import unquote

    if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", uri) or uri.startswith(("/", "\\")):
        raise SiteError(
            f"{what}: uri {uri[:80]!r} is not a file beside the model (the twin "
            "works offline and serves only the model's own files)"
        )
    rel = os.path.normpath(unquote(uri))
    if rel.startswith("..") or os.path.isabs(rel):
        raise SiteError(f"{what}: uri {uri[:80]!r} leaves the model's folder")
    p = os.path.join(base_dir, rel)
    if not os.path.isfile(p):
        raise SiteError(f"{what}: file {rel} not found beside the model")
    return rel.replace(os.sep, "/"), p


def _check_gltf(doc, base_dir: str, bin_len):
    if not isinstance(doc, dict) or not isinstance(doc.get("asset"), dict):
        raise SiteError("not a glTF document (no 'asset' object)")
    ver = str(doc["asset"].get("version", ""))
    if not ver.startswith("2."):
        raise SiteError(f"glTF version {ver!r}; the twin reads glTF 2.0")
    needs = sorted(set(doc.get("extensionsRequired") or []) & set(_GLTF_NEEDS_DECODER))
    if needs:
        raise SiteError(
            f"requires {needs}, a decoder the twin does not ship; export without "
            "mesh/texture compression"
        )
    extra: dict = {}
    buffers = doc.get("buffers") or []
    lengths = []
    for i, b in enumerate(buffers):
        n = b.get("byteLength")
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise SiteError(f"buffers[{i}].byteLength must be a count of bytes, got {n!r}")
        uri = b.get("uri")
        if uri is None:
            if i != 0 or bin_len is None:
                raise SiteError(f"buffers[{i}] has no uri and there is no GLB BIN chunk for it")
            if n > bin_len:
                raise SiteError(f"buffers[{i}] is {n} bytes, the BIN chunk only {bin_len}")
        elif not str(uri).startswith("data:"):
            name, p = _uri_file(str(uri), base_dir, f"buffers[{i}]")
            if os.path.getsize(p) < n:
                raise SiteError(f"buffers[{i}]: {uri} is shorter than its byteLength {n}")
            extra[name] = p
        lengths.append(n)
    views = doc.get("bufferViews") or []
    for i, v in enumerate(views):
        _index(v, "buffer", lengths, f"bufferViews[{i}]")
        off, n = v.get("byteOffset", 0), v.get("byteLength")
        if not (isinstance(off, int) and isinstance(n, int) and off >= 0 and n >= 0):
            raise SiteError(f"bufferViews[{i}]: byteOffset/byteLength must be counts")
        if off + n > lengths[v["buffer"]]:
            raise SiteError(f"bufferViews[{i}] runs past the end of buffer {v['buffer']}")
    accessors = doc.get("accessors") or []
    for i, a in enumerate(accessors):
        count, ct, typ = a.get("count"), a.get("componentType"), a.get("type")
        if not isinstance(count, int) or count < 0 or ct not in _COMPONENT_BYTES:
            raise SiteError(f"accessors[{i}]: bad count {count!r} or componentType {ct!r}")
        if typ not in _TYPE_SIZE:
            raise SiteError(f"accessors[{i}]: unknown type {typ!r}")
        if "bufferView" in a and count > 0:
            v = _index(a, "bufferView", views, f"accessors[{i}]")
            elem = _COMPONENT_BYTES[ct] * _TYPE_SIZE[typ]
            stride = v.get("byteStride") or elem
            end = a.get("byteOffset", 0) + (count - 1) * stride + elem
            if end > v["byteLength"]:
                raise SiteError(f"accessors[{i}] ({count} x {typ}) runs past its buffer view")
    for i, im in enumerate(doc.get("images") or []):
        uri = im.get("uri")
        if uri is not None and not str(uri).startswith("data:"):
            name, p = _uri_file(str(uri), base_dir, f"images[{i}]")
            extra[name] = p
    meshes = doc.get("meshes") or []
    per_mesh, verts_per_mesh, boxes = [], [], []
    for i, m in enumerate(meshes):
        tri = verts = 0
        for j, prim in enumerate(m.get("primitives") or []):
            what = f"meshes[{i}].primitives[{j}]"
            attrs = prim.get("attributes") or {}
            pos = _index(attrs, "POSITION", accessors, what)
            if pos.get("type") != "VEC3":
                raise SiteError(f"{what}: POSITION must be VEC3, got {pos.get('type')!r}")
            n = (
                pos["count"]
                if "indices" not in prim
                else _index(prim, "indices", accessors, what)["count"]
            )
            mode = prim.get("mode", 4)
            tri += n // 3 if mode == 4 else max(0, n - 2) if mode in (5, 6) else 0
            verts += pos["count"]
            if isinstance(pos.get("min"), list) and isinstance(pos.get("max"), list):
                boxes.append((pos["min"][:3], pos["max"][:3]))
            else:
                boxes.append(None)
        per_mesh.append(tri)
        verts_per_mesh.append(verts)
    nodes = doc.get("nodes") or []
    uses = [0] * len(meshes)
    moved = False
    for i, node in enumerate(nodes):
        if "mesh" in node:
            _index(node, "mesh", meshes, f"nodes[{i}]")
            uses[node["mesh"]] += 1
        moved |= any(k in node for k in ("matrix", "translation", "rotation", "scale"))
    if not nodes:
        uses = [1] * len(meshes)
    triangles = sum(t * u for t, u in zip(per_mesh, uses, strict=True))
    vertices = sum(v * u for v, u in zip(verts_per_mesh, uses, strict=True))
    bbox = None
    if boxes and not moved and all(b is not None for b in boxes):
        bbox = np.array(
            [np.min([b[0] for b in boxes], 0), np.max([b[1] for b in boxes], 0)], np.float64
        )
    return triangles, vertices, False, bbox, extra


# ---- PLY ----------------------------------------------------------------------------------
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def _ply_header(data: bytes):
    end = data.find(b"end_header", 0, 1 << 16)
    if not data.startswith(b"ply") or end < 0:
        raise SiteError("not a PLY file (no 'ply' ... 'end_header' header)")
    body = end + len(b"end_header")
    body += 2 if data[body : body + 2] == b"\r\n" else 1
    lines = data[:end].decode("ascii").splitlines()
    fmt, elements = None, []
    for k, line in enumerate(lines[1:], 2):
        t = line.split()
        if not t or t[0] in ("comment", "obj_info"):
            continue
        if t[0] == "format":
            if len(t) != 3 or t[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise SiteError(f"header line {k}: unknown PLY format {line!r}")
            fmt = t[1]
        elif t[0] == "element" and len(t) == 3:
            elements.append({"name": t[1], "count": int(t[2]), "props": []})
            if elements[-1]["count"] < 0:
                raise SiteError(f"header line {k}: negative element count")
        elif t[0] == "property" and elements:
            if t[1] == "list" and len(t) == 5 and t[2] in _PLY_TYPES and t[3] in _PLY_TYPES:
                elements[-1]["props"].append((t[4], "list", _PLY_TYPES[t[2]], _PLY_TYPES[t[3]]))
            elif len(t) == 3 and t[1] in _PLY_TYPES:
                elements[-1]["props"].append((t[2], "scalar", _PLY_TYPES[t[1]], None))
            else:
                raise SiteError(f"header line {k}: bad property {line!r}")
        else:
            raise SiteError(f"header line {k}: unexpected {line!r}")
    if fmt is None:
        raise SiteError("PLY header has no 'format' line")
    return fmt, elements, body


def _check_ply(data: bytes, _base_dir: str):
    fmt, elements, body = _ply_header(data)
    names = [e["name"] for e in elements]
    if "vertex" not in names:
        raise SiteError("PLY has no 'vertex' element")
    vert = elements[names.index("vertex")]
    vprops = [p[0] for p in vert["props"]]
    if not {"x", "y", "z"} <= set(vprops):
        raise SiteError(f"PLY vertex element lacks x, y, z (has {vprops})")
    nv = vert["count"]
    face = elements[names.index("face")] if "face" in names else None
    nf = face["count"] if face is not None else 0
    if nv > MAX_SITE_POINTS or nf > MAX_SITE_TRIANGLES:
        raise SiteError(
            f"{nv} vertices and {nf} faces: at most {MAX_SITE_POINTS} vertices and "
            f"{MAX_SITE_TRIANGLES} faces"
        )
    if face is not None:
        lists = [p for p in face["props"] if p[1] == "list"]
        if not any(p[0] in ("vertex_indices", "vertex_index") for p in lists):
            raise SiteError("PLY face element has no vertex_indices list")
    if fmt == "ascii":
        return _ply_ascii(data[body:], elements, nv, nf)
    order = "<" if fmt == "binary_little_endian" else ">"
    pos, xyz, triangles = body, None, 0
    for e in elements:
        if any(p[1] == "list" for p in e["props"]):
            if e is not face:
                raise SiteError(f"PLY element {e['name']!r} has a list property; only faces may")
            triangles, pos = _ply_binary_faces(data, pos, e, order, nv)
            continue
        dt = np.dtype([(p[0], order + p[2]) for p in e["props"]])
        end = pos + dt.itemsize * e["count"]
        if end > len(data):
            raise SiteError(
                f"truncated PLY: the {e['name']} element needs {end} bytes, the file "
                f"has {len(data)}"
            )
        if e is vert:
            rec = np.frombuffer(data, dt, e["count"], pos)
            xyz = np.stack([rec["x"], rec["y"], rec["z"]], 1).astype(np.float64)
        pos = end
    return triangles, nv, face is None or nf == 0, _bbox(xyz), {}


def _ply_binary_faces(data, pos, e, order, nv):
    """Triangles in a binary face element; each record: scalars and one index list."""
    sizes = [np.dtype(p[2]).itemsize for p in e["props"]]
    k = next(i for i, p in enumerate(e["props"]) if p[1] == "list")
    if sum(p[1] == "list" for p in e["props"]) != 1:
        raise SiteError("PLY face element with several lists is not supported")
    pre, post = sum(sizes[:k]), sum(sizes[k + 1 :])
    csize, ctype = sizes[k], order + e["props"][k][2]
    itype = np.dtype(order + e["props"][k][3])
    n = e["count"]
    rec = pre + csize + 3 * itype.itemsize + post  # every face a triangle: fixed records
    end = pos + n * rec
    if n == 0:
        return 0, pos
    if end <= len(data):
        dt = np.dtype(
            {
                "names": ["c", "i"],
                "formats": [ctype, (itype, 3)],
                "offsets": [pre, pre + csize],
                "itemsize": rec,
            }
        )
        r = np.frombuffer(data, dt, n, pos)
        if np.all(r["c"] == 3):
            idx = r["i"]
            if idx.size and (idx.min() < 0 or idx.max() >= nv):
                raise SiteError(f"PLY face indices outside the {nv} vertices")
            return n, end
    triangles = 0  # polygons: walk the records
    for _ in range(n):
        if pos + pre + csize > len(data):
            raise SiteError("truncated PLY: the face element runs past the end of the file")
        c = int(np.frombuffer(data, ctype, 1, pos + pre)[0])
        if c < 3:
            raise SiteError(f"PLY face with {c} vertices")
        stop = pos + pre + csize + c * itype.itemsize
        if stop + post > len(data):
            raise SiteError("truncated PLY: the face element runs past the end of the file")
        idx = np.frombuffer(data, itype, c, pos + pre + csize)
        if idx.min() < 0 or idx.max() >= nv:
            raise SiteError(f"PLY face indices outside the {nv} vertices")
        triangles += c - 2
        pos = stop + post
    return triangles, pos


def _ply_ascii(text: bytes, elements, nv, nf):
    lines = text.split(b"\n")
    need = sum(e["count"] for e in elements)
    rows = [ln for ln in lines if ln.strip()]
    if len(rows) < need:
        raise SiteError(
            f"truncated PLY: the header promises {need} data lines, the file has {len(rows)}"
        )
    i, xyz, triangles = 0, None, 0
    for e in elements:
        chunk = rows[i : i + e["count"]]
        i += e["count"]
        if e["name"] == "vertex":
            names = [p[0] for p in e["props"]]
            cols = [names.index(c) for c in "xyz"]
            vals = np.array([[float(ln.split()[c]) for c in cols] for ln in chunk], np.float64)
            xyz = vals.reshape(-1, 3)
        elif e["name"] == "face":
            k = next(j for j, p in enumerate(e["props"]) if p[1] == "list")
            for ln in chunk:
                t = ln.split()
                c = int(t[k])
                idx = [int(x) for x in t[k + 1 : k + 1 + c]]
                if c < 3 or len(idx) != c or min(idx) < 0 or max(idx) >= nv:
                    raise SiteError(f"PLY face {ln[:60]!r}: needs >= 3 indices into {nv} vertices")
                triangles += c - 2
    return triangles, nv, nf == 0, _bbox(xyz), {}


def _bbox(xyz):
    if xyz is None or len(xyz) == 0:
        return None
    if not np.all(np.isfinite(xyz)):
        raise SiteError("non-finite vertex coordinates")
    return np.stack([xyz.min(0), xyz.max(0)])


# ---- OBJ ----------------------------------------------------------------------------------
def _check_obj(data: bytes, _base_dir: str):
    text = data.decode("utf-8")
    verts, triangles, nv = [], 0, 0
    for k, line in enumerate(text.splitlines(), 1):
        if line.startswith("v "):
            t = line.split()
            if len(t) < 4:
                raise SiteError(f"line {k}: a vertex needs x y z, got {line[:60]!r}")
            verts.append((float(t[1]), float(t[2]), float(t[3])))
            nv += 1
        elif line.startswith("f "):
            t = line.split()[1:]
            if len(t) < 3:
                raise SiteError(f"line {k}: a face needs >= 3 vertices, got {line[:60]!r}")
            for tok in t:
                i = int(tok.split("/", 1)[0])
                if not (1 <= i <= nv or -nv <= i <= -1):
                    raise SiteError(f"line {k}: face index {i} outside the {nv} vertices so far")
            triangles += len(t) - 2
            if triangles > MAX_SITE_TRIANGLES:
                raise SiteError(f"more than {MAX_SITE_TRIANGLES} triangles (decimate it)")
    if triangles == 0:
        raise SiteError("no faces ('f' lines): nothing to draw")
    return triangles, nv, False, _bbox(np.array(verts, np.float64).reshape(-1, 3)), {}

"""Mesh files: PLY (binary, vertex colours), OBJ and binary glTF (GLB), written atomically.

All three are read back by Open3D and trimesh (tests/test_export.py). Coordinates are
metres in the run's world frame (the first camera's frame for SLAM poses: OpenCV axes, x
right, y down, z forward). GLB follows glTF's axes instead (+Y up, the camera looking
along -Z): its vertices are the world's turned 180 degrees about x, ``(x, -y, -z)``
(:data:`GLTF_FROM_WORLD`), so viewers (Blender, three.js, AR Quick Look) show it upright;
PLY and OBJ keep the run's frame, as the poses do. Vertex colours are the images' (sRGB);
GLB stores them linear, as glTF defines ``COLOR_0``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


GLTF_FROM_WORLD = np.diag([1.0, -1.0, -1.0])
"""Rotation from the run's OpenCV-axes world to glTF's (+Y up, -Z forward) frame."""


def save_mesh(mesh, path: str | Path) -> None:
    """Write a legacy Open3D mesh atomically (format from the suffix: .ply, .obj, .glb)."""
    from ..errors import OutputError
    from ..io.atomic import atomic_path

    path = Path(path)
    writers = {".glb": _write_glb, ".ply": _write_ply, ".obj": _write_obj}
    write = writers.get(path.suffix.lower())
    if write is None:
        raise OutputError(f"unknown mesh format (choose from {', '.join(writers)})", path)
    with atomic_path(path) as tmp:
        write(mesh, tmp)


def _write_obj(mesh, path: Path) -> None:
    """Wavefront OBJ: ``v x y z [r g b]`` (float32 precision, colours in [0, 1], the common
    extension Open3D, trimesh, MeshLab and Blender read) and 1-based ``f a b c``."""
    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.triangles, np.int64) + 1
    cols = [v]
    fmt = "v %.9g %.9g %.9g"
    if mesh.has_vertex_colors() and len(v):
        cols.append(np.asarray(mesh.vertex_colors, np.float64))
        fmt += " %.6g %.6g %.6g"
    with open(path, "w", encoding="ascii") as fh:
        fh.write("# ecsv-recon fused mesh (world frame, metres)\n")
        if len(v):
            np.savetxt(fh, np.hstack(cols), fmt=fmt)
            np.savetxt(fh, f, fmt="f %d %d %d")


def _write_ply(mesh, path: Path) -> None:
    """Binary little-endian PLY: float x y z, uchar red green blue, uint32 face indices."""
    v = np.asarray(mesh.vertices, np.float32)
    f = np.asarray(mesh.triangles, np.uint32)
    has_c = mesh.has_vertex_colors() and len(v) > 0
    vdt = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + ([("red", "u1"), ("green", "u1"), ("blue", "u1")] if has_c else [])
    vert = np.empty(len(v), vdt)
    vert["x"], vert["y"], vert["z"] = v[:, 0], v[:, 1], v[:, 2]
    if has_c:
        c = np.clip(np.asarray(mesh.vertex_colors) * 255 + 0.5, 0, 255).astype(np.uint8)
        vert["red"], vert["green"], vert["blue"] = c[:, 0], c[:, 1], c[:, 2]
    face = np.empty(len(f), [("n", "u1"), ("i", "<u4", (3,))])
    face["n"] = 3
    face["i"] = f
    header = ["ply", "format binary_little_endian 1.0", "comment ecsv-recon fused mesh (world frame, metres)",
              f"element vertex {len(v)}", "property float x", "property float y", "property float z"]
    if has_c:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header += [f"element face {len(f)}", "property list uchar uint vertex_indices", "end_header"]
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear (the sRGB transfer function, IEC 61966-2-1)."""
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def _write_glb(mesh, path: Path) -> None:
    """Minimal binary glTF 2.0: positions (glTF axes), RGB vertex colours (float), uint32 indices."""
    import json
    import struct

    v = (np.asarray(mesh.vertices, np.float64) @ GLTF_FROM_WORLD.T).astype(np.float32)
    f = np.asarray(mesh.triangles, np.uint32).reshape(-1)  # a rotation: the winding stays
    c = srgb_to_linear(np.asarray(mesh.vertex_colors, np.float32)) if mesh.has_vertex_colors() else None
    blobs = [v.tobytes(), f.tobytes()] + ([c.tobytes()] if c is not None else [])
    offsets, buf = [], b""
    for b in blobs:
        offsets.append(len(buf))
        buf += b + b"\x00" * ((4 - len(b) % 4) % 4)
    views = [{"buffer": 0, "byteOffset": offsets[0], "byteLength": len(blobs[0]), "target": 34962},
             {"buffer": 0, "byteOffset": offsets[1], "byteLength": len(blobs[1]), "target": 34963}]
    accessors = [
        {"bufferView": 0, "componentType": 5126, "count": len(v), "type": "VEC3",
         "min": v.min(0).tolist() if len(v) else [0, 0, 0], "max": v.max(0).tolist() if len(v) else [0, 0, 0]},
        {"bufferView": 1, "componentType": 5125, "count": int(f.size), "type": "SCALAR"},
    ]
    attrs = {"POSITION": 0}
    if c is not None:
        views.append({"buffer": 0, "byteOffset": offsets[2], "byteLength": len(blobs[2]), "target": 34962})
        accessors.append({"bufferView": 2, "componentType": 5126, "count": len(c), "type": "VEC3"})
        attrs["COLOR_0"] = 2
    gltf = {
        "asset": {"version": "2.0", "generator": "ecsv-recon"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": attrs, "indices": 1, "mode": 4}]}],
        "buffers": [{"byteLength": len(buf)}],
        "bufferViews": views,
        "accessors": accessors,
    }
    js = json.dumps(gltf, separators=(",", ":")).encode()
    js += b" " * ((4 - len(js) % 4) % 4)
    out = struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(js) + 8 + len(buf))
    out += struct.pack("<II", len(js), 0x4E4F534A) + js
    out += struct.pack("<II", len(buf), 0x004E4942) + buf
    path.write_bytes(out)

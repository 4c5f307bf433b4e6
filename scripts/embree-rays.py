#!/usr/bin/env python3
"""Embree's closest-hit rate on the triangles and rays `tessera export` writes.

Usage: scripts/embree-rays.py MESH.ply RAYS.rays [REPS]

Needs the `embreex` package (Embree 4 for Python: `pip install embreex numpy`). Builds
one Embree scene over the mesh and casts every ray with `rtcIntersect1` on one thread
(embreex's `run` loop), best of REPS runs; prints million rays per second and the
number of rays that hit, to set beside `tessera bench --rays` on the same scene.
"""

import sys
import time

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh


def read_ply(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and triangles of a binary little-endian PLY as `tessera export` writes it."""
    with open(path, "rb") as f:
        counts = {}
        while (line := f.readline().strip()) != b"end_header":
            words = line.split()
            if words[0] == b"format" and words[1] != b"binary_little_endian":
                sys.exit(f"{path}: not binary little-endian")
            if words[0] == b"element":
                counts[words[1].decode()] = int(words[2])
        verts = np.frombuffer(f.read(counts["vertex"] * 12), dtype="<f4").reshape(-1, 3)
        faces = np.frombuffer(f.read(counts["face"] * 13), dtype=[("n", "u1"), ("i", "<i4", 3)])
    if (faces["n"] != 3).any():
        sys.exit(f"{path}: faces other than triangles")
    return verts.astype(np.float32), faces["i"].astype(np.int32)


def main() -> None:
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    verts, tris = read_ply(sys.argv[1])
    rays = np.fromfile(sys.argv[2], dtype="<f4").reshape(-1, 6)
    reps = int(sys.argv[3]) if len(sys.argv) > 3 else 10
    origins = np.ascontiguousarray(rays[:, :3])
    dirs = np.ascontiguousarray(rays[:, 3:])
    scene = rtcore_scene.EmbreeScene()
    start = time.perf_counter()
    TriangleMesh(scene, verts[tris])
    scene.run(origins[:1], dirs[:1])  # the BVH is built on first use
    build = time.perf_counter() - start
    best = float("inf")
    for _ in range(reps):
        start = time.perf_counter()
        ids = scene.run(origins, dirs)
        best = min(best, time.perf_counter() - start)
    hits = int((ids >= 0).sum())
    print(f"{sys.argv[1]}: {len(tris)} triangles, build {build:.3f} s, {len(rays)} rays, {hits} hit, "
          f"{len(rays) / best / 1e6:.2f} M rays/s (one thread, best of {reps})")


if __name__ == "__main__":
    main()

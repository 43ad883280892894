#!/usr/bin/env python3
"""Open3D RaycastingScene (Embree) on the same scenes and rays as `pointd bench --only raycast`.

Geometry and rays mirror src/bench/raycast.rs: a street (ground + 8 yawed boxes + 6 cylinders +
5 spheres, meshed here because Open3D casts against triangles only) and a 100 352-triangle bumpy
closed sphere with the sensor inside; rays fan over 64 beams from -25 to +15 degrees.

    python3 benches/compare_raycast.py --rays 1000000 4000000 --repeat 5
"""
import argparse
import json
import time

import numpy as np
import open3d as o3d

BEAMS = 64


def street():
    meshes = []
    ground = o3d.geometry.TriangleMesh()
    ground.vertices = o3d.utility.Vector3dVector(
        np.array([[-1000, -1000, 0], [1000, -1000, 0], [1000, 1000, 0], [-1000, 1000, 0]], float))
    ground.triangles = o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]]))
    meshes.append(ground)
    for i in range(8):
        b = o3d.geometry.TriangleMesh.create_box(4.5, 1.8, 1.6)
        b.translate([-2.25, -0.9, -0.8])
        yaw = np.radians(7.0 * i)
        b.rotate(o3d.geometry.get_rotation_matrix_from_xyz([0, 0, yaw]), center=[0, 0, 0])
        b.translate([-28.0 + 8.0 * i, 4.0 if i % 2 == 0 else -4.0, 0.8])
        meshes.append(b)
    side = lambda j: -7.0 if j % 2 == 0 else 7.0
    for j in range(6):
        c = o3d.geometry.TriangleMesh.create_cylinder(radius=0.15, height=6.0, resolution=32)
        c.translate([-25.0 + 10.0 * j, side(j), 3.0])
        meshes.append(c)
    for j in range(5):
        s = o3d.geometry.TriangleMesh.create_sphere(radius=1.5, resolution=20)
        s.translate([-25.0 + 10.0 * j, side(j), 6.5])
        meshes.append(s)
    return meshes, np.array([0.5, 0.25, 1.8])


def bumpy_sphere(rings=225, segments=224):
    ring = np.arange(rings + 1)[:, None]
    seg = np.arange(segments)[None, :]
    theta = np.pi * ring / rings
    phi = 2 * np.pi * seg / segments
    r = 20.0 + np.sin(5 * theta) * np.cos(4 * phi)
    v = np.stack([r * np.sin(theta) * np.cos(phi), r * np.sin(theta) * np.sin(phi),
                  np.broadcast_to(r * np.cos(theta), r.shape)], -1).reshape(-1, 3)
    idx = lambda rr, ss: rr * segments + ss % segments
    tris = []
    for rr in range(rings):
        for ss in range(segments):
            a, b, c, d = idx(rr, ss), idx(rr, ss + 1), idx(rr + 1, ss), idx(rr + 1, ss + 1)
            if rr > 0:
                tris.append([a, b, d])
            if rr + 1 < rings:
                tris.append([a, d, c])
    m = o3d.geometry.TriangleMesh()
    m.vertices = o3d.utility.Vector3dVector(v)
    m.triangles = o3d.utility.Vector3iVector(np.array(tris))
    return [m], np.array([1.0, 0.5, 0.3])


def rays(n, origin):
    steps = -(-n // BEAMS)
    e = np.radians(-25.0 + 40.0 * np.arange(BEAMS) / (BEAMS - 1))
    a = 2 * np.pi * np.arange(steps) / steps
    d = np.stack([np.cos(e)[None, :] * np.cos(a)[:, None], np.cos(e)[None, :] * np.sin(a)[:, None],
                  np.broadcast_to(np.sin(e)[None, :], (steps, BEAMS))], -1).reshape(-1, 3)[:n]
    o = np.broadcast_to(origin, d.shape)
    return o3d.core.Tensor(np.hstack([o, d]).astype(np.float32))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rays", type=int, nargs="+", default=[1_000_000, 4_000_000])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    out = []
    for name, build in [("raycast-primitives", street), ("raycast-mesh", bumpy_sphere)]:
        meshes, origin = build()
        scene = o3d.t.geometry.RaycastingScene()
        tris = 0
        for m in meshes:
            scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
            tris += len(m.triangles)
        for n in args.rays:
            r = rays(n, origin)
            scene.cast_rays(r)  # builds the BVH outside the timing
            best = float("inf")
            for _ in range(args.repeat):
                t = time.perf_counter()
                ans = scene.cast_rays(r)
                best = min(best, time.perf_counter() - t)
            hits = int(np.isfinite(ans["t_hit"].numpy()).sum())
            row = {"operation": name, "rays": n, "triangles": tris, "seconds": best,
                   "raysPerSecond": n / best, "hits": hits}
            out.append(row)
            print(f"{name:20} {tris:7} tris {n:9} rays {best:8.4f} s {n / best / 1e6:7.2f} M rays/s  hits {hits}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()

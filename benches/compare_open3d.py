#!/usr/bin/env python3
"""Runs the operations of `pointd bench` through Open3D on the same files and prints the ratio.

Usage:
    pointd bench --sizes 1m --out-dir /tmp/bench      # writes lidar_1000000.ply and pointd.json
    python3 benches/compare_open3d.py /tmp/bench       # needs: pip install open3d-cpu numpy

Only operations that both sides implement are compared. Times are the best of --repeat runs, wall clock,
on whatever machine this runs on (state it next to the figures).
"""
import argparse
import json
import os
import sys
import time


def best_of(repeat, fn):
    best = float("inf")
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir", help="directory written by `pointd bench --out-dir`")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    try:
        import open3d as o3d  # noqa: F401
    except ImportError as e:
        sys.exit(f"open3d is not installed ({e}); pip install open3d-cpu numpy")
    import open3d as o3d

    with open(os.path.join(args.dir, "pointd.json")) as f:
        report = json.load(f)
    rows = report["rows"]
    params = report.get("params", {})
    clouds = {}

    def load(path):
        if path not in clouds:
            clouds[path] = o3d.io.read_point_cloud(path)
        return clouds[path]

    # Open3D equivalents of pointd bench operations; each takes the input path.
    ops = {
        "ply-read-binary": lambda p: o3d.io.read_point_cloud(p),
        "voxel": lambda p: load(p).voxel_down_sample(params.get("voxelSize", 0.1)),
        "sor": lambda p: load(p).remove_statistical_outlier(params.get("sorNeighbors", 20), params.get("sorStdRatio", 2.0)),
        "ror": lambda p: load(p).remove_radius_outlier(params.get("rorPoints", 8), params.get("rorRadius", 0.3)),
        "plane": lambda p: load(p).segment_plane(params.get("planeDistance", 0.05), 3, 1000),
        "dbscan": lambda p: load(p).cluster_dbscan(params.get("dbscanEps", 0.4), params.get("dbscanMinPoints", 10)),
        "normals": lambda p: load(p).estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(radius=params.get("normalsRadius", 0.3), max_nn=params.get("normalsMaxNn", 30))
        ),
    }
    def second_epoch(p):
        # The same second epoch as `second_epoch` in src/bench.rs.
        import numpy as np
        q = np.asarray(load(p).points).copy()
        q[(q[:, 0] >= 0.0) & (q[:, 0] < 10.0), 0] += 0.5
        q[:, 2] += 0.02
        return q

    later = {}

    def later_cloud(p):
        if p not in later:
            later[p] = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(second_epoch(p)))
        return later[p]

    ops["c2c"] = lambda p: load(p).compute_point_cloud_distance(later_cloud(p))

    def icp_source(p):
        # The same source as `icp_source` in src/bench.rs: turned 0.2 degrees about z, then moved.
        import numpy as np
        q = np.asarray(load(p).points)
        a = np.radians(0.2)
        r = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        return q @ r.T + np.array([0.1, 0.05, 0.02])

    def icp(estimation):
        reg = o3d.pipelines.registration
        dist = params.get("icpMaxCorrespondence", 0.5)

        def run(p):
            # Fresh clouds each run: normals are estimated inside the timing, as pointd's are.
            src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(icp_source(p)))
            tgt = o3d.geometry.PointCloud(load(p).points)
            if estimation == "generalized":
                # Without normals Open3D's GICP estimates them (20 NN), as pointd's does.
                r = reg.registration_generalized_icp(src, tgt, dist)
            elif estimation == "pointToPlane":
                tgt.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
                r = reg.registration_icp(src, tgt, dist, np.eye(4), reg.TransformationEstimationPointToPlane())
            else:
                r = reg.registration_icp(src, tgt, dist, np.eye(4), reg.TransformationEstimationPointToPoint())
            return r

        return run

    import numpy as np
    ops["icp-point-to-point"] = icp("pointToPoint")
    ops["icp-point-to-plane"] = icp("pointToPlane")
    ops["icp-generalized"] = icp("generalized")
    try:
        import numpy as np
        import py4dgeo
    except ImportError:
        py4dgeo = None
    if py4dgeo is not None:
        # py4dgeo's M3C2, not Open3D: the "open3d s" column holds py4dgeo's time for this row.
        inputs = {}

        def m3c2(p):
            if p not in inputs:
                a = np.asarray(load(p).points)
                inputs[p] = (a, second_epoch(p))
            a, b = inputs[p]
            # Fresh epochs each run: their kd-trees are built inside the timing, as pointd's are.
            e1, e2, core = py4dgeo.Epoch(a), py4dgeo.Epoch(b), a[:: params.get("m3c2Every", 10)]
            return py4dgeo.M3C2(
                epochs=(e1, e2), corepoints=core,
                normal_radii=(params.get("m3c2NormalRadius", 0.5),),
                cyl_radius=params.get("m3c2CylinderRadius", 0.3),
                max_distance=params.get("m3c2MaxDistance", 2.0),
            ).run()

        ops["m3c2"] = m3c2
    print(f"{'operation':<18} {'points':>10} {'pointd s':>10} {'open3d s':>10} {'ratio':>8}")
    for row in rows:
        op = row["operation"]
        path = row.get("inputFile")
        if op not in ops or not path:
            continue
        path = os.path.join(args.dir, path)
        if op != "ply-read-binary":
            load(path)
        secs, _ = best_of(args.repeat, lambda: ops[op](path))
        ratio = secs / row["seconds"] if row["seconds"] > 0 else float("nan")
        print(f"{op:<18} {row['points']:>10} {row['seconds']:>10.4f} {secs:>10.4f} {ratio:>7.1f}x")


if __name__ == "__main__":
    main()

"""Makes the depthToCloud reference fixtures with Open3D (run by hand; tests only read the outputs).

depth.png: 64x48 16-bit millimetre depth (a slanted plane, a box, holes of 0, values beyond 3 m);
color.png: 8-bit RGB aligned with it. open3d_*.json: Open3D 0.20's points (and colours) for
PointCloud.create_from_depth_image / create_from_rgbd_image with the intrinsics and extrinsic below.
"""
import json

import numpy as np
import open3d as o3d

W, H = 64, 48
FX, FY, CX, CY = 52.0, 50.0, 31.5, 23.25
rng = np.random.default_rng(5)
v, u = np.mgrid[0:H, 0:W]
depth = 1500.0 + 12.0 * u + 7.0 * v  # mm
depth[10:25, 20:40] = 900.0 + rng.integers(0, 3, (15, 20))
depth[rng.random((H, W)) < 0.05] = 0
depth[:, -4:] = 3200  # beyond depthTrunc 3.0
depth[0, 0] = 3000  # exactly at depthTrunc: dropped (z >= trunc)
depth = depth.astype(np.uint16)
color = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
o3d.io.write_image("depth.png", o3d.geometry.Image(depth))
o3d.io.write_image("color.png", o3d.geometry.Image(color))

intr = o3d.camera.PinholeCameraIntrinsic(W, H, FX, FY, CX, CY)
ang = 0.3
extr = np.array([
    [np.cos(ang), 0.0, np.sin(ang), 0.2],
    [0.0, 1.0, 0.0, -0.1],
    [-np.sin(ang), 0.0, np.cos(ang), 1.5],
    [0.0, 0.0, 0.0, 1.0],
])
d = o3d.io.read_image("depth.png")
c = o3d.io.read_image("color.png")
out = {"width": W, "height": H, "fx": FX, "fy": FY, "cx": CX, "cy": CY, "extrinsic": extr.tolist()}
plain = o3d.geometry.PointCloud.create_from_depth_image(d, intr, depth_scale=1000.0, depth_trunc=3.0)
out["plain"] = np.asarray(plain.points).tolist()
posed = o3d.geometry.PointCloud.create_from_depth_image(
    d, intr, extr, depth_scale=1000.0, depth_trunc=3.0, stride=2)
out["posedStride2"] = np.asarray(posed.points).tolist()
rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
    c, d, depth_scale=1000.0, depth_trunc=3.0, convert_rgb_to_intensity=False)
colored = o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intr, extr)
out["colored"] = np.asarray(colored.points).tolist()
out["colors"] = np.round(np.asarray(colored.colors) * 255).astype(int).tolist()
with open("open3d_reference.json", "w") as f:
    json.dump(out, f)
print(len(out["plain"]), len(out["posedStride2"]), len(out["colored"]))

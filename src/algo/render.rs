//! A pinhole ray renderer for ground truth: planes and axis-aligned boxes with a seeded procedural
//! (value-noise) texture, rendered as rectified stereo views with exact disparity and an occlusion
//! mask, or as a depth image. Used by tests and `pointd bench`.
//!
//! Camera frame as OpenCV and Open3D: x right, y down, z forward; the left camera sits at the origin,
//! the right one at (baseline, 0, 0), both looking down +z.

use rayon::prelude::*;

/// A surface's geometry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Points p with normal·p = offset.
    Plane { normal: [f64; 3], offset: f64 },
    /// An axis-aligned box.
    Cuboid { min: [f64; 3], max: [f64; 3] },
}

/// A textured surface: brightness `albedo` (0..1) modulated by value noise of `texture_scale`
/// (features per metre at the finest octave ≈ 8 × texture_scale).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Surface {
    pub shape: Shape,
    pub albedo: f64,
    pub texture_scale: f64,
}

/// What the renderer draws; `seed` drives the texture.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub surfaces: Vec<Surface>,
    pub seed: u64,
}

/// Pinhole intrinsics (square pixels) and image size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub width: usize,
    pub height: usize,
    pub f: f64,
    pub cx: f64,
    pub cy: f64,
}

/// A rendered rectified stereo pair with exact ground truth for the left view.
#[derive(Debug, Clone)]
pub struct StereoRender {
    /// Intensities 0..255, row-major.
    pub left: Vec<f32>,
    pub right: Vec<f32>,
    /// True disparity f·B/z of each left pixel centre (0 where nothing is hit).
    pub disparity: Vec<f32>,
    /// True when the left pixel's surface point is hidden from (or outside) the right view.
    pub occluded: Vec<bool>,
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn add_scaled(o: [f64; 3], d: [f64; 3], t: f64) -> [f64; 3] {
    [o[0] + d[0] * t, o[1] + d[1] * t, o[2] + d[2] * t]
}

impl Shape {
    /// The smallest t > 1e-9 with origin + t·dir on the surface.
    pub fn intersect(&self, origin: [f64; 3], dir: [f64; 3]) -> Option<f64> {
        match *self {
            Shape::Plane { normal, offset } => {
                let den = dot(normal, dir);
                if den.abs() < 1e-15 {
                    return None;
                }
                let t = (offset - dot(normal, origin)) / den;
                (t > 1e-9).then_some(t)
            }
            Shape::Cuboid { min, max } => {
                let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
                for a in 0..3 {
                    if dir[a].abs() < 1e-15 {
                        if origin[a] < min[a] || origin[a] > max[a] {
                            return None;
                        }
                        continue;
                    }
                    let ta = (min[a] - origin[a]) / dir[a];
                    let tb = (max[a] - origin[a]) / dir[a];
                    t0 = t0.max(ta.min(tb));
                    t1 = t1.min(ta.max(tb));
                }
                if t0 > t1 {
                    return None;
                }
                if t0 > 1e-9 {
                    Some(t0)
                } else if t1 > 1e-9 {
                    Some(t1)
                } else {
                    None
                }
            }
        }
    }

    /// Distance from a point to the surface (for a box: to its boundary).
    pub fn distance(&self, p: [f64; 3]) -> f64 {
        match *self {
            Shape::Plane { normal, offset } => {
                (dot(normal, p) - offset).abs() / dot(normal, normal).sqrt()
            }
            Shape::Cuboid { min, max } => {
                let mut outside = 0.0f64;
                let mut inside = f64::INFINITY;
                for a in 0..3 {
                    let d = (min[a] - p[a]).max(p[a] - max[a]);
                    if d > 0.0 {
                        outside += d * d;
                    }
                    inside = inside.min((p[a] - min[a]).min(max[a] - p[a]));
                }
                if outside > 0.0 {
                    outside.sqrt()
                } else {
                    inside.max(0.0)
                }
            }
        }
    }
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn lattice(seed: u64, i: i64, j: i64, k: i64) -> f64 {
    let h = splitmix(
        seed ^ splitmix(
            (i as u64).wrapping_mul(0x1F1F_1F1F)
                ^ splitmix((j as u64).wrapping_mul(0x3C6E_F372) ^ splitmix(k as u64)),
        ),
    );
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Smooth 3-D value noise in 0..1.
pub fn value_noise(seed: u64, p: [f64; 3]) -> f64 {
    let fl = [p[0].floor(), p[1].floor(), p[2].floor()];
    let f = [p[0] - fl[0], p[1] - fl[1], p[2] - fl[2]];
    let s = f.map(|t| t * t * (3.0 - 2.0 * t));
    let (i, j, k) = (fl[0] as i64, fl[1] as i64, fl[2] as i64);
    let mut acc = 0.0;
    for c in 0..8 {
        let (di, dj, dk) = ((c & 1) as i64, ((c >> 1) & 1) as i64, ((c >> 2) & 1) as i64);
        let w = (if di == 1 { s[0] } else { 1.0 - s[0] })
            * (if dj == 1 { s[1] } else { 1.0 - s[1] })
            * (if dk == 1 { s[2] } else { 1.0 - s[2] });
        acc += w * lattice(seed, i + di, j + dj, k + dk);
    }
    acc
}

impl Scene {
    /// The nearest hit along a ray: (t, surface index).
    pub fn cast(&self, origin: [f64; 3], dir: [f64; 3]) -> Option<(f64, usize)> {
        let mut best: Option<(f64, usize)> = None;
        for (i, s) in self.surfaces.iter().enumerate() {
            if let Some(t) = s.shape.intersect(origin, dir)
                && best.is_none_or(|(bt, _)| t < bt)
            {
                best = Some((t, i));
            }
        }
        best
    }

    /// Distance from a point to the nearest surface.
    pub fn distance(&self, p: [f64; 3]) -> f64 {
        self.surfaces
            .iter()
            .map(|s| s.shape.distance(p))
            .fold(f64::INFINITY, f64::min)
    }

    /// Brightness 0..255 of surface `i` at point `p`: four octaves of value noise.
    pub fn shade(&self, i: usize, p: [f64; 3]) -> f64 {
        let s = &self.surfaces[i];
        let seed = self.seed ^ splitmix(i as u64 + 1);
        let mut v = 0.0;
        let mut amp = 0.5;
        let mut freq = s.texture_scale;
        let mut norm = 0.0;
        for _ in 0..4 {
            v += amp * value_noise(seed, [p[0] * freq, p[1] * freq, p[2] * freq]);
            norm += amp;
            amp *= 0.6;
            freq *= 2.0;
        }
        255.0 * s.albedo * (0.15 + 0.85 * v / norm)
    }

    /// Depth z (not ray length) seen through pixel position (u, v) from a camera at `origin`.
    pub fn depth_at(&self, cam: &Camera, origin: [f64; 3], u: f64, v: f64) -> Option<(f64, usize)> {
        let dir = [(u - cam.cx) / cam.f, (v - cam.cy) / cam.f, 1.0];
        // With dir.z = 1 the ray parameter is the depth.
        self.cast(origin, dir)
    }

    /// Renders intensities (0..255, `ss`×`ss` supersampled) and the depth of each pixel centre
    /// (infinity where nothing is hit) from a camera at `origin`.
    pub fn render_view(&self, cam: &Camera, origin: [f64; 3], ss: usize) -> (Vec<f32>, Vec<f64>) {
        let ss = ss.max(1);
        let rows: Vec<(Vec<f32>, Vec<f64>)> = (0..cam.height)
            .into_par_iter()
            .map(|v| {
                let mut inten = Vec::with_capacity(cam.width);
                let mut depth = Vec::with_capacity(cam.width);
                for u in 0..cam.width {
                    let mut acc = 0.0;
                    for sy in 0..ss {
                        for sx in 0..ss {
                            let du = (sx as f64 + 0.5) / ss as f64 - 0.5;
                            let dv = (sy as f64 + 0.5) / ss as f64 - 0.5;
                            let (uu, vv) = (u as f64 + du, v as f64 + dv);
                            if let Some((t, i)) = self.depth_at(cam, origin, uu, vv) {
                                let dir = [(uu - cam.cx) / cam.f, (vv - cam.cy) / cam.f, 1.0];
                                acc += self.shade(i, add_scaled(origin, dir, t));
                            }
                        }
                    }
                    inten.push((acc / (ss * ss) as f64) as f32);
                    let z = self
                        .depth_at(cam, origin, u as f64, v as f64)
                        .map_or(f64::INFINITY, |(t, _)| t);
                    depth.push(z);
                }
                (inten, depth)
            })
            .collect();
        let mut inten = Vec::with_capacity(cam.width * cam.height);
        let mut depth = Vec::with_capacity(cam.width * cam.height);
        for (i, d) in rows {
            inten.extend(i);
            depth.extend(d);
        }
        (inten, depth)
    }

    /// Renders a rectified pair with baseline `baseline` (metres) and the left view's ground truth.
    pub fn render_stereo(&self, cam: &Camera, baseline: f64, ss: usize) -> StereoRender {
        let (left, depth) = self.render_view(cam, [0.0; 3], ss);
        let (right, _) = self.render_view(cam, [baseline, 0.0, 0.0], ss);
        let fb = cam.f * baseline;
        let (disparity, occluded): (Vec<f32>, Vec<bool>) = depth
            .par_iter()
            .enumerate()
            .map(|(i, &z)| {
                if !z.is_finite() {
                    return (0.0, true);
                }
                let d = fb / z;
                let (u, v) = ((i % cam.width) as f64, (i / cam.width) as f64);
                let ur = u - d;
                if ur < -0.5 {
                    return (d as f32, true);
                }
                let seen = self
                    .depth_at(cam, [baseline, 0.0, 0.0], ur, v)
                    .map_or(f64::INFINITY, |(t, _)| t);
                (d as f32, seen < z * (1.0 - 1e-9))
            })
            .unzip();
        StereoRender {
            left,
            right,
            disparity,
            occluded,
        }
    }

    /// The depth of every pixel centre from the left camera (infinity where nothing is hit).
    pub fn render_depth(&self, cam: &Camera) -> Vec<f64> {
        (0..cam.width * cam.height)
            .into_par_iter()
            .map(|i| {
                self.depth_at(
                    cam,
                    [0.0; 3],
                    (i % cam.width) as f64,
                    (i / cam.width) as f64,
                )
                .map_or(f64::INFINITY, |(t, _)| t)
            })
            .collect()
    }
}

/// The test and benchmark scenes.
pub mod scenes {
    use super::{Scene, Shape, Surface};

    fn plane(normal: [f64; 3], offset: f64, albedo: f64) -> Surface {
        Surface {
            shape: Shape::Plane { normal, offset },
            albedo,
            texture_scale: 6.0,
        }
    }

    fn cuboid(min: [f64; 3], max: [f64; 3], albedo: f64) -> Surface {
        Surface {
            shape: Shape::Cuboid { min, max },
            albedo,
            texture_scale: 8.0,
        }
    }

    /// A back wall at z = 5 m, a floor 1.2 m below the camera and two boxes at 2.2 m and 3.2 m.
    pub fn boxes(seed: u64) -> Scene {
        Scene {
            surfaces: vec![
                plane([0.0, 0.0, 1.0], 5.0, 0.9),
                plane([0.0, 1.0, 0.0], 1.2, 0.8),
                cuboid([-0.9, -0.3, 2.2], [-0.2, 0.6, 2.8], 1.0),
                cuboid([0.3, -0.6, 3.2], [1.1, 0.9, 3.9], 0.95),
            ],
            seed,
        }
    }

    /// A slanted wall (z = 4 + 0.6·x: about 3.2 m deep at the left of a ±0.4 rad view, 5.3 m at the right), a floor and
    /// one box.
    pub fn slanted(seed: u64) -> Scene {
        Scene {
            surfaces: vec![
                plane([-0.6, 0.0, 1.0], 4.0, 0.9),
                plane([0.0, 1.0, 0.0], 1.0, 0.85),
                cuboid([-0.5, -0.4, 2.4], [0.1, 0.3, 2.9], 1.0),
            ],
            seed,
        }
    }
}

//! Ray-casting benchmark scenes (`raycast-*` cases): a 20-primitive street and a 100k-triangle
//! closed mesh, with rays fanned like a 64-beam LiDAR. `benches/compare_raycast.py` builds the same
//! geometry and rays for Open3D's RaycastingScene; keep the two in step.

use std::hint::black_box;

use rayon::prelude::*;

use super::{Fixture, Prepared};
use crate::algo::raycast::{Ground, Scene, Shape, V3};

/// Beams of the benchmark sensor: 64 elevations evenly from -25° to +15°.
const BEAMS: usize = 64;

/// Ground plane, 8 yawed boxes (cars), 6 cylinders (poles) and 5 spheres (tree crowns).
pub fn street_scene() -> Scene {
    let mut shapes = Vec::new();
    for i in 0..8 {
        shapes.push(Shape::Box {
            center: [
                -28.0 + 8.0 * i as f64,
                if i % 2 == 0 { 4.0 } else { -4.0 },
                0.8,
            ],
            half: [2.25, 0.9, 0.8],
            yaw: (7.0 * i as f64).to_radians(),
        });
    }
    let side = |j: usize| if j.is_multiple_of(2) { -7.0 } else { 7.0 };
    for j in 0..6 {
        shapes.push(Shape::Cylinder {
            base: [-25.0 + 10.0 * j as f64, side(j), 0.0],
            radius: 0.15,
            height: 6.0,
        });
    }
    for j in 0..5 {
        shapes.push(Shape::Sphere {
            center: [-25.0 + 10.0 * j as f64, side(j), 6.5],
            radius: 1.5,
        });
    }
    Scene::new(
        shapes,
        Some(Ground {
            z: 0.0,
            terrain: None,
        }),
    )
}

/// Rings × segments of the bumpy sphere: 2 × 224 × 224 = 100 352 triangles.
const RINGS: usize = 225;
const SEGMENTS: usize = 224;

/// A closed UV sphere of radius 20 m with 1 m bumps, r = 20 + sin(5θ)·cos(4φ): the sensor sits
/// inside, so every ray hits.
pub fn bumpy_sphere() -> Vec<Shape> {
    let vertex = |ring: usize, seg: usize| -> V3 {
        let theta = std::f64::consts::PI * ring as f64 / RINGS as f64;
        let phi = std::f64::consts::TAU * seg as f64 / SEGMENTS as f64;
        let r = 20.0 + (5.0 * theta).sin() * (4.0 * phi).cos();
        [
            r * theta.sin() * phi.cos(),
            r * theta.sin() * phi.sin(),
            r * theta.cos(),
        ]
    };
    let mut tris = Vec::with_capacity(2 * SEGMENTS * (RINGS - 1));
    for ring in 0..RINGS {
        for seg in 0..SEGMENTS {
            let next = (seg + 1) % SEGMENTS;
            let (a, b) = (vertex(ring, seg), vertex(ring, next));
            let (c, d) = (vertex(ring + 1, seg), vertex(ring + 1, next));
            if ring > 0 {
                tris.push(Shape::Triangle { a, b, c: d });
            }
            if ring + 1 < RINGS {
                tris.push(Shape::Triangle { a, b: d, c });
            }
        }
    }
    tris
}

pub fn case(f: &Fixture, mesh: bool) -> Result<Prepared<'_>, String> {
    let rays = f.cloud.len();
    let (scene, origin, what) = if mesh {
        let shapes = bumpy_sphere();
        let n = shapes.len();
        (
            Scene::new(shapes, None),
            [1.0, 0.5, 0.3],
            format!("{n}-triangle closed mesh, sensor inside"),
        )
    } else {
        (
            street_scene(),
            [0.5, 0.25, 1.8],
            "street: ground + 8 boxes + 6 cylinders + 5 spheres".to_string(),
        )
    };
    let beams: Vec<(f64, f64)> = (0..BEAMS)
        .map(|b| {
            let e = (-25.0 + 40.0 * b as f64 / (BEAMS - 1) as f64).to_radians();
            (e.cos(), e.sin())
        })
        .collect();
    let steps = rays.div_ceil(BEAMS);
    let azimuths: Vec<(f64, f64)> = (0..steps)
        .map(|a| (std::f64::consts::TAU * a as f64 / steps as f64).sin_cos())
        .collect();
    let (warm_hits, _) = cast_all(&scene, &origin, &beams, &azimuths, rays);
    Ok(Prepared {
        input: format!("{what}, {BEAMS} beams, closest hit, {warm_hits} hits"),
        bytes: None,
        run: Box::new(move || {
            let (hits, sum) = cast_all(&scene, &origin, &beams, &azimuths, rays);
            black_box(sum);
            if hits != warm_hits {
                return Err(format!("{hits} hits, then {warm_hits}"));
            }
            Ok(())
        }),
    })
}

/// Casts `rays` rays (beam-major per azimuth column); returns the hit count and the sum of distances.
fn cast_all(
    scene: &Scene,
    origin: &V3,
    beams: &[(f64, f64)],
    azimuths: &[(f64, f64)],
    rays: usize,
) -> (usize, f64) {
    azimuths
        .par_iter()
        .enumerate()
        .with_min_len(64)
        .map(|(a, &(sa, ca))| {
            let mut hits = 0usize;
            let mut sum = 0.0;
            let n = BEAMS.min(rays - a * BEAMS);
            for &(ce, se) in &beams[..n] {
                let d = [ce * ca, ce * sa, se];
                if let Some(h) = scene.closest_hit(origin, &d, 0.0, 1e3) {
                    hits += 1;
                    sum += h.t;
                }
            }
            (hits, sum)
        })
        .reduce(|| (0, 0.0), |x, y| (x.0 + y.0, x.1 + y.1))
}

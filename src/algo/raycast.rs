//! Closest-hit ray casting against analytic primitives (boxes, spheres, capped vertical cylinders,
//! triangles) through a binned-SAH BVH, plus an unbounded ground plane with optional smooth terrain.
//!
//! The BVH is a flat node array with siblings side by side, built without recursion so deep trees
//! cannot overflow the stack. Traversal keeps a fixed-size stack on the thread's stack and visits the
//! nearer child first; a query allocates nothing. Primitives and rays are f64 (UTM-scale scenes keep sub-millimetre precision); node boxes are
//! f32 offsets from the scene centre rounded outward, which halves their memory and never loses a hit.

use super::spatial::SplitMix64;

pub type V3 = [f64; 3];

/// Hit id reported for the ground, which is not one of the BVH primitives.
pub const GROUND_ID: u32 = u32::MAX;

/// Deepest BVH: past it a node becomes a leaf, so the traversal stack below always suffices.
const MAX_DEPTH: usize = 48;
const STACK: usize = MAX_DEPTH + 2;
/// Primitives per leaf when SAH does not ask for fewer.
const MAX_LEAF: usize = 4;
const BINS: usize = 12;

/// A primitive as the caller describes it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// A box of half extents `half`, rotated by `yaw` (radians, counter-clockwise seen from +z) about
    /// the vertical through `center`.
    Box {
        center: V3,
        half: V3,
        yaw: f64,
    },
    Sphere {
        center: V3,
        radius: f64,
    },
    /// A vertical cylinder from `base` (centre of the bottom cap) up by `height`, caps included.
    Cylinder {
        base: V3,
        radius: f64,
        height: f64,
    },
    Triangle {
        a: V3,
        b: V3,
        c: V3,
    },
}

/// A closest hit: distance along the (unit) direction, the primitive's id (its index in the shape
/// list, or `GROUND_ID`) and the unit surface normal, turned to face the ray.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    pub t: f64,
    pub id: u32,
    pub normal: V3,
}

/// Shapes with what the intersection tests need precomputed.
#[derive(Debug, Clone, Copy)]
enum Prim {
    Box {
        center: V3,
        half: V3,
        cos: f64,
        sin: f64,
    },
    Sphere {
        center: V3,
        r2: f64,
    },
    Cylinder {
        base: V3,
        r2: f64,
        height: f64,
    },
    Triangle {
        a: V3,
        e1: V3,
        e2: V3,
    },
}

#[inline(always)]
fn sub(a: &V3, b: &V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline(always)]
fn dot(a: &V3, b: &V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline(always)]
fn cross(a: &V3, b: &V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn normalize(v: V3) -> V3 {
    let n = dot(&v, &v).sqrt();
    if n > 0.0 {
        [v[0] / n, v[1] / n, v[2] / n]
    } else {
        [0.0, 0.0, 1.0]
    }
}

impl Shape {
    fn prim(&self) -> Prim {
        match *self {
            Shape::Box { center, half, yaw } => Prim::Box {
                center,
                half,
                cos: yaw.cos(),
                sin: yaw.sin(),
            },
            Shape::Sphere { center, radius } => Prim::Sphere {
                center,
                r2: radius * radius,
            },
            Shape::Cylinder {
                base,
                radius,
                height,
            } => Prim::Cylinder {
                base,
                r2: radius * radius,
                height,
            },
            Shape::Triangle { a, b, c } => Prim::Triangle {
                a,
                e1: sub(&b, &a),
                e2: sub(&c, &a),
            },
        }
    }

    /// Axis-aligned bounds.
    pub fn bounds(&self) -> (V3, V3) {
        match *self {
            Shape::Box { center, half, yaw } => {
                let (c, s) = (yaw.cos().abs(), yaw.sin().abs());
                let e = [
                    c * half[0] + s * half[1],
                    s * half[0] + c * half[1],
                    half[2],
                ];
                (
                    sub(&center, &e),
                    [center[0] + e[0], center[1] + e[1], center[2] + e[2]],
                )
            }
            Shape::Sphere { center, radius } => {
                let r = [radius; 3];
                (
                    sub(&center, &r),
                    [center[0] + radius, center[1] + radius, center[2] + radius],
                )
            }
            Shape::Cylinder {
                base,
                radius,
                height,
            } => (
                [base[0] - radius, base[1] - radius, base[2]],
                [base[0] + radius, base[1] + radius, base[2] + height],
            ),
            Shape::Triangle { a, b, c } => {
                let mut lo = a;
                let mut hi = a;
                for p in [b, c] {
                    for k in 0..3 {
                        lo[k] = lo[k].min(p[k]);
                        hi[k] = hi[k].max(p[k]);
                    }
                }
                (lo, hi)
            }
        }
    }

    /// Whether every number is finite and every size positive (zero-area triangles are allowed: they
    /// are never hit).
    pub fn is_valid(&self) -> bool {
        let fin = |v: &V3| v.iter().all(|c| c.is_finite());
        match self {
            Shape::Box { center, half, yaw } => {
                fin(center) && fin(half) && half.iter().all(|&h| h > 0.0) && yaw.is_finite()
            }
            Shape::Sphere { center, radius } => fin(center) && radius.is_finite() && *radius > 0.0,
            Shape::Cylinder {
                base,
                radius,
                height,
            } => {
                fin(base)
                    && *radius > 0.0
                    && radius.is_finite()
                    && *height > 0.0
                    && height.is_finite()
            }
            Shape::Triangle { a, b, c } => fin(a) && fin(b) && fin(c),
        }
    }
}

/// A box turned by a yaw about its vertical axis: the slab test in the box frame.
#[inline(always)]
fn hit_box(
    o: &V3,
    d: &V3,
    tmin: f64,
    tmax: f64,
    center: &V3,
    half: &V3,
    (cos, sin): (f64, f64),
) -> Option<(f64, u8)> {
    // Into the box frame: rotate by -yaw about the vertical through the centre.
    let rx = o[0] - center[0];
    let ry = o[1] - center[1];
    let lo = [cos * rx + sin * ry, -sin * rx + cos * ry, o[2] - center[2]];
    let ld = [cos * d[0] + sin * d[1], -sin * d[0] + cos * d[1], d[2]];
    let mut t_in = f64::NEG_INFINITY;
    let mut t_out = f64::INFINITY;
    let mut face_in = 0u8;
    let mut face_out = 0u8;
    for k in 0..3 {
        if ld[k] == 0.0 {
            if lo[k].abs() > half[k] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / ld[k];
        let (mut a, mut b) = ((-half[k] - lo[k]) * inv, (half[k] - lo[k]) * inv);
        // Face codes: 2k for the -k face, 2k+1 for the +k face.
        let (mut fa, mut fb) = (2 * k as u8, 2 * k as u8 + 1);
        if a > b {
            std::mem::swap(&mut a, &mut b);
            std::mem::swap(&mut fa, &mut fb);
        }
        if a > t_in {
            t_in = a;
            face_in = fa;
        }
        if b < t_out {
            t_out = b;
            face_out = fb;
        }
    }
    if t_in > t_out {
        return None;
    }
    if t_in > tmin && t_in < tmax {
        Some((t_in, face_in))
    } else if t_in <= tmin && t_out > tmin && t_out < tmax {
        Some((t_out, face_out))
    } else {
        None
    }
}

/// A sphere: the nearer root of the quadratic that lies in the interval.
#[inline(always)]
fn hit_sphere(o: &V3, d: &V3, tmin: f64, tmax: f64, center: &V3, r2: f64) -> Option<(f64, u8)> {
    let oc = sub(o, center);
    let a = dot(d, d);
    let b = dot(&oc, d);
    let c = dot(&oc, &oc) - r2;
    let disc = b * b - a * c;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    let t0 = (-b - s) / a;
    let t1 = (-b + s) / a;
    if t0 > tmin && t0 < tmax {
        Some((t0, 0))
    } else if t1 > tmin && t1 < tmax {
        Some((t1, 0))
    } else {
        None
    }
}

/// An upright capped cylinder: the side, then both caps.
#[inline(always)]
fn hit_cylinder(
    o: &V3,
    d: &V3,
    tmin: f64,
    tmax: f64,
    base: &V3,
    r2: f64,
    height: f64,
) -> Option<(f64, u8)> {
    let ox = o[0] - base[0];
    let oy = o[1] - base[1];
    let oz = o[2] - base[2];
    let mut best = tmax;
    let mut face = u8::MAX;
    let a = d[0] * d[0] + d[1] * d[1];
    if a > 0.0 {
        let b = ox * d[0] + oy * d[1];
        let c = ox * ox + oy * oy - r2;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let s = disc.sqrt();
            for t in [(-b - s) / a, (-b + s) / a] {
                let z = oz + t * d[2];
                if t > tmin && t < best && (0.0..=height).contains(&z) {
                    best = t;
                    face = 0;
                    break;
                }
            }
        }
    }
    if d[2] != 0.0 {
        for (zc, f) in [(0.0, 1u8), (height, 2u8)] {
            let t = (zc - oz) / d[2];
            if t > tmin && t < best {
                let x = ox + t * d[0];
                let y = oy + t * d[1];
                if x * x + y * y <= r2 {
                    best = t;
                    face = f;
                }
            }
        }
    }
    (face != u8::MAX).then_some((best, face))
}

/// A triangle (Möller–Trumbore).
#[inline(always)]
fn hit_triangle(
    o: &V3,
    d: &V3,
    tmin: f64,
    tmax: f64,
    a: &V3,
    e1: &V3,
    e2: &V3,
) -> Option<(f64, u8)> {
    let p = cross(d, e2);
    let det = dot(e1, &p);
    if det == 0.0 || !det.is_finite() {
        return None;
    }
    let inv = 1.0 / det;
    let s = sub(o, a);
    let u = dot(&s, &p) * inv;
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let q = cross(&s, e1);
    let v = dot(d, &q) * inv;
    if v < 0.0 || u + v > 1.0 {
        return None;
    }
    let t = dot(e2, &q) * inv;
    (t > tmin && t < tmax).then_some((t, 0))
}

impl Prim {
    /// Nearest intersection in the open interval (tmin, tmax), with a face code for `normal`.
    #[inline(always)]
    fn hit(&self, o: &V3, d: &V3, tmin: f64, tmax: f64) -> Option<(f64, u8)> {
        match self {
            Prim::Box {
                center,
                half,
                cos,
                sin,
            } => hit_box(o, d, tmin, tmax, center, half, (*cos, *sin)),
            Prim::Sphere { center, r2 } => hit_sphere(o, d, tmin, tmax, center, *r2),
            Prim::Cylinder { base, r2, height } => {
                hit_cylinder(o, d, tmin, tmax, base, *r2, *height)
            }
            Prim::Triangle { a, e1, e2 } => hit_triangle(o, d, tmin, tmax, a, e1, e2),
        }
    }

    /// The unit normal at `p` on face `face`, before it is turned towards the ray.
    fn normal(&self, p: &V3, face: u8) -> V3 {
        match self {
            Prim::Box { cos, sin, .. } => {
                let sign = if face % 2 == 1 { 1.0 } else { -1.0 };
                match face / 2 {
                    // The local x and y axes, rotated back by +yaw.
                    0 => [sign * cos, sign * sin, 0.0],
                    1 => [-sign * sin, sign * cos, 0.0],
                    _ => [0.0, 0.0, sign],
                }
            }
            Prim::Sphere { center, .. } => normalize(sub(p, center)),
            Prim::Cylinder { base, .. } => match face {
                0 => normalize([p[0] - base[0], p[1] - base[1], 0.0]),
                1 => [0.0, 0.0, -1.0],
                _ => [0.0, 0.0, 1.0],
            },
            Prim::Triangle { e1, e2, .. } => normalize(cross(e1, e2)),
        }
    }
}

fn facing(n: V3, d: &V3) -> V3 {
    if dot(&n, d) > 0.0 {
        [-n[0], -n[1], -n[2]]
    } else {
        n
    }
}

/// Gentle seeded terrain: a sum of four sinusoids of random direction and phase, with wavelengths
/// within [0.75, 1.5] × `wavelength`, whose amplitudes add up to `amplitude` (so the surface stays
/// within ±amplitude of the ground height). Smooth and analytic, so hits are exact up to root finding.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Terrain {
    pub amplitude: f64,
    pub wavelength: f64,
    pub seed: u64,
    waves: [[f64; 4]; 4],
    /// Bound on the slope |∇h|, for safe ray-marching steps.
    lipschitz: f64,
}

impl Terrain {
    pub fn new(amplitude: f64, wavelength: f64, seed: u64) -> Terrain {
        let mut rng = SplitMix64(seed ^ 0x7E77_A1D5_EED0_0001);
        let mut waves = [[0.0; 4]; 4];
        let mut lipschitz = 0.0;
        for w in &mut waves {
            let angle = unit(&mut rng) * std::f64::consts::TAU;
            let lambda = wavelength * (0.75 + 0.75 * unit(&mut rng));
            let k = std::f64::consts::TAU / lambda;
            let phase = unit(&mut rng) * std::f64::consts::TAU;
            let a = amplitude / 4.0;
            *w = [k * angle.cos(), k * angle.sin(), phase, a];
            lipschitz += a * k;
        }
        Terrain {
            amplitude,
            wavelength,
            seed,
            waves,
            lipschitz,
        }
    }

    /// Height above the ground level at (x, y).
    pub fn height(&self, x: f64, y: f64) -> f64 {
        self.waves
            .iter()
            .map(|w| w[3] * (w[0] * x + w[1] * y + w[2]).sin())
            .sum()
    }

    /// (∂h/∂x, ∂h/∂y).
    pub fn gradient(&self, x: f64, y: f64) -> (f64, f64) {
        self.waves.iter().fold((0.0, 0.0), |(gx, gy), w| {
            let c = w[3] * (w[0] * x + w[1] * y + w[2]).cos();
            (gx + c * w[0], gy + c * w[1])
        })
    }
}

/// Uniform in [0, 1) from the top 53 bits.
#[inline]
pub fn unit(rng: &mut SplitMix64) -> f64 {
    (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// The ground: the plane z = `z`, optionally displaced by terrain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ground {
    pub z: f64,
    pub terrain: Option<Terrain>,
}

impl Ground {
    /// The ground height at (x, y).
    pub fn height(&self, x: f64, y: f64) -> f64 {
        self.z + self.terrain.map_or(0.0, |t| t.height(x, y))
    }

    fn hit(&self, o: &V3, d: &V3, tmin: f64, tmax: f64) -> Option<(f64, V3)> {
        let Some(tr) = &self.terrain else {
            if d[2] == 0.0 {
                return None;
            }
            let t = (self.z - o[2]) / d[2];
            return (t > tmin && t < tmax).then_some((t, [0.0, 0.0, 1.0]));
        };
        // Only the slab |z - ground| <= amplitude can hold a hit.
        let (top, bottom) = (self.z + tr.amplitude, self.z - tr.amplitude);
        let (mut t0, mut t1) = (tmin, tmax);
        if d[2] == 0.0 {
            if o[2] > top || o[2] < bottom {
                return None;
            }
        } else {
            let (a, b) = ((top - o[2]) / d[2], (bottom - o[2]) / d[2]);
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
        if t0 >= t1 {
            return None;
        }
        let g = |t: f64| o[2] + t * d[2] - self.z - tr.height(o[0] + t * d[0], o[1] + t * d[1]);
        // |dg/dt| <= k, so a step of g/k never crosses the surface; a floor on the step (a small
        // fraction of the wavelength, which smooth terrain cannot cross twice) bounds the work for
        // grazing rays, and a sign change inside a floored step is found by the bracketing below.
        let k = d[2].abs() + tr.lipschitz * (d[0] * d[0] + d[1] * d[1]).sqrt();
        let min_step = tr.wavelength / 64.0;
        let mut t = t0.max(tmin);
        let mut gt = g(t);
        if gt <= 0.0 {
            // The ray starts under the surface.
            return None;
        }
        let (lo, hi) = loop {
            let step = (gt / k).max(min_step);
            let next = (t + step).min(t1);
            let gn = g(next);
            if gn <= 0.0 {
                break (t, next);
            }
            if next >= t1 {
                return None;
            }
            t = next;
            gt = gn;
        };
        // Illinois-modified regula falsi on the bracket [lo, hi] (g(lo) > 0 >= g(hi)).
        let (mut a, mut b) = (lo, hi);
        let (mut ga, mut gb) = (g(a), g(b));
        let mut side = 0i8;
        for _ in 0..60 {
            let c = (a * gb - b * ga) / (gb - ga);
            let c = if c.is_finite() && c > a && c < b {
                c
            } else {
                0.5 * (a + b)
            };
            let gc = g(c);
            if gc > 0.0 {
                a = c;
                ga = gc;
                if side == 1 {
                    gb *= 0.5;
                }
                side = 1;
            } else {
                b = c;
                gb = gc;
                if side == -1 {
                    ga *= 0.5;
                }
                side = -1;
            }
            if (b - a) < 1e-9 || gc.abs() < 1e-12 {
                break;
            }
        }
        let t = if ga.abs() < gb.abs() { a } else { b };
        if !(t > tmin && t < tmax) {
            return None;
        }
        let (gx, gy) = tr.gradient(o[0] + t * d[0], o[1] + t * d[1]);
        Some((t, normalize([-gx, -gy, 1.0])))
    }
}

/// A flattened BVH node. Inner nodes have `count == 0` and their two children at `start` and
/// `start + 1`; leaves hold primitives `start..start + count`.
/// Boxes are f32 offsets from the scene centre, rounded outward, so they only ever grow (by at most
/// one f32 step); the slab test still runs in f64. 32 bytes, so two siblings share a cache line.
#[derive(Debug, Clone, Copy)]
#[repr(C, align(32))]
struct Node {
    min: [f32; 3],
    max: [f32; 3],
    start: u32,
    count: u32,
}

fn down(x: f64) -> f32 {
    let y = x as f32;
    if y as f64 > x { y.next_down() } else { y }
}

fn up(x: f64) -> f32 {
    let y = x as f32;
    if (y as f64) < x { y.next_up() } else { y }
}

/// A scene ready for ray queries.
#[derive(Debug, Clone)]
pub struct Scene {
    nodes: Vec<Node>,
    /// Primitives in leaf order.
    prims: Vec<Prim>,
    /// The caller's index of each primitive in leaf order.
    ids: Vec<u32>,
    /// Node boxes are relative to this point.
    center: V3,
    /// The caller's shapes, in the caller's order (for brute force and bounds).
    shapes: Vec<Shape>,
    pub ground: Option<Ground>,
}

/// Per-ray constants of the slab test.
struct RayInv {
    /// The origin relative to the scene centre.
    o: V3,
    inv: V3,
}

impl Scene {
    /// Builds the BVH (binned SAH). Invalid shapes must have been rejected by the caller; they are
    /// skipped here, never hit.
    pub fn new(shapes: Vec<Shape>, ground: Option<Ground>) -> Scene {
        let mut order: Vec<u32> = (0..shapes.len() as u32)
            .filter(|&i| shapes[i as usize].is_valid())
            .collect();
        let bounds: Vec<(V3, V3)> = shapes.iter().map(Shape::bounds).collect();
        let centroid = |i: u32| {
            let (lo, hi) = &bounds[i as usize];
            [
                0.5 * (lo[0] + hi[0]),
                0.5 * (lo[1] + hi[1]),
                0.5 * (lo[2] + hi[2]),
            ]
        };
        let mut nodes: Vec<Node> = Vec::with_capacity(2 * order.len() / MAX_LEAF + 1);
        // Tasks: (begin, end, depth, the node slot to fill). Siblings get adjacent slots, so a
        // traversal step reads both children's boxes from neighbouring memory.
        let mut tasks: Vec<(usize, usize, usize, usize)> = Vec::new();
        let empty = Node {
            min: [0.0; 3],
            max: [0.0; 3],
            start: 0,
            count: 0,
        };
        let (mut slo, mut shi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for &i in &order {
            let (a, b) = &bounds[i as usize];
            for k in 0..3 {
                slo[k] = slo[k].min(a[k]);
                shi[k] = shi[k].max(b[k]);
            }
        }
        let center: V3 = if order.is_empty() {
            [0.0; 3]
        } else {
            std::array::from_fn(|k| 0.5 * (slo[k] + shi[k]))
        };
        if !order.is_empty() {
            // The root, then a spacer so that every sibling pair starts on an even slot.
            nodes.push(empty);
            nodes.push(empty);
            tasks.push((0, order.len(), 0, 0));
        }
        while let Some((begin, end, depth, me)) = tasks.pop() {
            let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
            let (mut clo, mut chi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
            for &i in &order[begin..end] {
                let (a, b) = &bounds[i as usize];
                let c = centroid(i);
                for k in 0..3 {
                    lo[k] = lo[k].min(a[k]);
                    hi[k] = hi[k].max(b[k]);
                    clo[k] = clo[k].min(c[k]);
                    chi[k] = chi[k].max(c[k]);
                }
            }
            nodes[me] = Node {
                min: std::array::from_fn(|k| down(lo[k] - center[k])),
                max: std::array::from_fn(|k| up(hi[k] - center[k])),
                start: begin as u32,
                count: (end - begin) as u32,
            };
            let n = end - begin;
            if n <= 1 || depth >= MAX_DEPTH {
                continue;
            }
            let split = sah_split(&order[begin..end], &bounds, &centroid, clo, chi, n);
            let Some((axis, bin_edge)) = split else {
                continue;
            };
            let mid = begin + partition(&mut order[begin..end], |i| centroid(i)[axis] < bin_edge);
            if mid == begin || mid == end {
                continue;
            }
            let first = nodes.len();
            nodes.push(empty);
            nodes.push(empty);
            nodes[me].count = 0;
            nodes[me].start = first as u32;
            tasks.push((mid, end, depth + 1, first + 1));
            tasks.push((begin, mid, depth + 1, first));
        }
        let prims = order.iter().map(|&i| shapes[i as usize].prim()).collect();
        Scene {
            nodes,
            prims,
            ids: order,
            center,
            shapes,
            ground,
        }
    }

    /// The shapes, in the caller's order.
    pub fn shapes(&self) -> &[Shape] {
        &self.shapes
    }

    /// BVH node count (for reports).
    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }

    /// The closest hit along `o + t d` with t in (tmin, tmax). `d` should be unit length for `t` to
    /// be a distance.
    #[inline]
    pub fn closest_hit(&self, o: &V3, d: &V3, tmin: f64, tmax: f64) -> Option<Hit> {
        let mut best_t = tmax;
        let mut best: Option<(u32, u8)> = None;
        let mut ground_normal = [0.0, 0.0, 1.0];
        if let Some(g) = &self.ground
            && let Some((t, n)) = g.hit(o, d, tmin, best_t)
        {
            best_t = t;
            best = Some((GROUND_ID, 0));
            ground_normal = n;
        }
        if !self.nodes.is_empty() {
            let ray = RayInv {
                inv: [1.0 / d[0], 1.0 / d[1], 1.0 / d[2]],
                o: sub(o, &self.center),
            };
            // Far children with their entry distance, so a pop can be culled without a slab test.
            let mut stack = [(0u32, 0.0f64); STACK];
            let mut sp = 0usize;
            let mut node = 0usize;
            if slab(&self.nodes[0], &ray, tmin, best_t).is_some() {
                loop {
                    let n = &self.nodes[node];
                    if n.count > 0 {
                        let s = n.start as usize;
                        for (j, p) in self.prims[s..s + n.count as usize].iter().enumerate() {
                            if let Some((t, face)) = p.hit(o, d, tmin, best_t) {
                                best_t = t;
                                best = Some(((s + j) as u32, face));
                            }
                        }
                    } else {
                        let (l, r) = (n.start as usize, n.start as usize + 1);
                        let tl = slab(&self.nodes[l], &ray, tmin, best_t);
                        let tr = slab(&self.nodes[r], &ray, tmin, best_t);
                        match (tl, tr) {
                            (Some(a), Some(b)) => {
                                let (near, far, t_far) = if a <= b { (l, r, b) } else { (r, l, a) };
                                stack[sp] = (far as u32, t_far);
                                sp += 1;
                                node = near;
                                continue;
                            }
                            (Some(_), None) => {
                                node = l;
                                continue;
                            }
                            (None, Some(_)) => {
                                node = r;
                                continue;
                            }
                            (None, None) => {}
                        }
                    }
                    // Pop the next subtree that can still beat the best hit.
                    let mut next = None;
                    while sp > 0 {
                        sp -= 1;
                        let (c, t_entry) = stack[sp];
                        if t_entry <= best_t {
                            next = Some(c as usize);
                            break;
                        }
                    }
                    match next {
                        Some(c) => node = c,
                        None => break,
                    }
                }
            }
        }
        let (slot, face) = best?;
        let p = [
            o[0] + best_t * d[0],
            o[1] + best_t * d[1],
            o[2] + best_t * d[2],
        ];
        if slot == GROUND_ID {
            return Some(Hit {
                t: best_t,
                id: GROUND_ID,
                normal: facing(ground_normal, d),
            });
        }
        let prim = &self.prims[slot as usize];
        Some(Hit {
            t: best_t,
            id: self.ids[slot as usize],
            normal: facing(prim.normal(&p, face), d),
        })
    }

    /// The same answer by testing every primitive: the oracle for the BVH.
    pub fn closest_hit_brute(&self, o: &V3, d: &V3, tmin: f64, tmax: f64) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut best_t = tmax;
        if let Some(g) = &self.ground
            && let Some((t, n)) = g.hit(o, d, tmin, best_t)
        {
            best_t = t;
            best = Some(Hit {
                t,
                id: GROUND_ID,
                normal: facing(n, d),
            });
        }
        for (i, s) in self.shapes.iter().enumerate() {
            if !s.is_valid() {
                continue;
            }
            let p = s.prim();
            if let Some((t, face)) = p.hit(o, d, tmin, best_t) {
                best_t = t;
                let at = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
                best = Some(Hit {
                    t,
                    id: i as u32,
                    normal: facing(p.normal(&at, face), d),
                });
            }
        }
        best
    }
}

/// Entry distance of the ray into the node's box if it overlaps (tmin, tmax). A zero direction
/// component gives ±inf or NaN terms; `max`/`min` drop NaN, which only makes the test conservative.
#[inline(always)]
fn slab(n: &Node, ray: &RayInv, tmin: f64, tmax: f64) -> Option<f64> {
    let mut t0 = tmin;
    let mut t1 = tmax;
    for (((lo, hi), o), inv) in n.min.iter().zip(&n.max).zip(&ray.o).zip(&ray.inv) {
        let a = (*lo as f64 - o) * inv;
        let b = (*hi as f64 - o) * inv;
        t0 = t0.max(a.min(b));
        t1 = t1.min(a.max(b));
    }
    (t0 <= t1).then_some(t0)
}

fn area(lo: &V3, hi: &V3) -> f64 {
    let e = [
        (hi[0] - lo[0]).max(0.0),
        (hi[1] - lo[1]).max(0.0),
        (hi[2] - lo[2]).max(0.0),
    ];
    e[0] * e[1] + e[1] * e[2] + e[2] * e[0]
}

/// The best binned-SAH split as (axis, centroid threshold), or None when a leaf is cheaper.
fn sah_split(
    items: &[u32],
    bounds: &[(V3, V3)],
    centroid: &impl Fn(u32) -> V3,
    clo: V3,
    chi: V3,
    n: usize,
) -> Option<(usize, f64)> {
    let mut best: Option<(f64, usize, f64)> = None;
    for axis in 0..3 {
        let extent = chi[axis] - clo[axis];
        if extent.is_nan() || extent <= 0.0 {
            continue;
        }
        let scale = BINS as f64 / extent;
        let mut counts = [0usize; BINS];
        let mut blo = [[f64::INFINITY; 3]; BINS];
        let mut bhi = [[f64::NEG_INFINITY; 3]; BINS];
        for &i in items {
            let b = (((centroid(i)[axis] - clo[axis]) * scale) as usize).min(BINS - 1);
            counts[b] += 1;
            let (lo, hi) = &bounds[i as usize];
            for k in 0..3 {
                blo[b][k] = blo[b][k].min(lo[k]);
                bhi[b][k] = bhi[b][k].max(hi[k]);
            }
        }
        // Sweep from the right, then from the left, to cost every split plane in O(BINS).
        let mut right_area = [0.0; BINS];
        let mut right_count = [0usize; BINS];
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        let mut c = 0;
        for b in (1..BINS).rev() {
            c += counts[b];
            for k in 0..3 {
                lo[k] = lo[k].min(blo[b][k]);
                hi[k] = hi[k].max(bhi[b][k]);
            }
            right_area[b] = area(&lo, &hi);
            right_count[b] = c;
        }
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        let mut c = 0;
        for b in 0..BINS - 1 {
            c += counts[b];
            for k in 0..3 {
                lo[k] = lo[k].min(blo[b][k]);
                hi[k] = hi[k].max(bhi[b][k]);
            }
            if c == 0 || right_count[b + 1] == 0 {
                continue;
            }
            let cost = area(&lo, &hi) * c as f64 + right_area[b + 1] * right_count[b + 1] as f64;
            if best.is_none_or(|(bc, _, _)| cost < bc) {
                best = Some((cost, axis, clo[axis] + (b + 1) as f64 / scale));
            }
        }
    }
    let (cost, axis, edge) = best?;
    // Leaf cost n·area(node) against traversal (≈ one primitive test) plus the children's costs.
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for &i in items {
        let (a, b) = &bounds[i as usize];
        for k in 0..3 {
            lo[k] = lo[k].min(a[k]);
            hi[k] = hi[k].max(b[k]);
        }
    }
    let node_area = area(&lo, &hi);
    if n <= MAX_LEAF && cost + node_area >= n as f64 * node_area {
        return None;
    }
    Some((axis, edge))
}

/// Moves the items satisfying `left` to the front; returns how many there are.
fn partition(items: &mut [u32], left: impl Fn(u32) -> bool) -> usize {
    let mut k = 0;
    for j in 0..items.len() {
        if left(items[j]) {
            items.swap(k, j);
            k += 1;
        }
    }
    k
}

//! The synthetic ground-truth suite for `ground`: seeded airborne LiDAR tiles over terrain with
//! exact ground labels, ray cast with `algo::raycast`, and the ISPRS scores (total error, type I,
//! type II, Cohen's kappa). Uses only `algo`; nothing but tests and tools call it.
//!
//! Why it exists: the ISPRS five are too few to choose defaults on (issue #12: 3.00 % on them,
//! 5.8 % on unseen samples). The tiles stress what those five under-represent: sharp
//! discontinuities and embankments, steep slopes under low vegetation, bridges with ramps and
//! underpasses, low outliers, large flat built-up plazas.
//!
//! A tile is `size` × `size` metres. The terrain is a triangulated heightfield (0.5 m grid), so
//! terraces and abutments are real breaklines; objects are boxes (buildings, bridge decks, cars,
//! walls), sphere clusters on cylinders (trees) and spheres (bushes). The scan is an airborne
//! oscillating-mirror scanner: one to three straight strips at 500–1200 m, ±20° zigzag, 1–10
//! pulses/m² per strip, Gaussian range noise and a per-strip vertical offset. Vegetation lets a
//! share of pulses through (the last return is kept, as in the ISPRS last-pulse data). Labels
//! follow the ISPRS reference conventions: bare earth, including ramps and embankments, is
//! ground; buildings, bridge decks, vegetation of any height, cars and outliers are not.

use crate::algo::raycast::{Scene, Shape, Terrain, V3, unit};
use crate::algo::spatial::SplitMix64;

/// The terrain families of the suite; tile `i` of a suite is `KINDS[i % KINDS.len()]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Rolling ground with buildings of many sizes, trees, cars and walls.
    Urban,
    /// A steep hillside (15–40°) under bushes and trees, a few houses cut into it, terraces.
    Steep,
    /// Embankments, cuts and terrace steps (sharp discontinuities) in farmland with hedges.
    Embankment,
    /// A road embankment with ramps, a bridge deck over an underpass road, cars.
    Bridge,
    /// A large flat paved plaza surrounded by large buildings (20–40 m).
    Plaza,
    /// Wooded rolling or sloping ground, dense canopy with gaps and undergrowth.
    Forest,
}

pub const KINDS: [Kind; 6] = [
    Kind::Urban,
    Kind::Steep,
    Kind::Embankment,
    Kind::Bridge,
    Kind::Plaza,
    Kind::Forest,
];

impl Kind {
    pub fn name(self) -> &'static str {
        match self {
            Kind::Urban => "urban",
            Kind::Steep => "steep",
            Kind::Embankment => "embankment",
            Kind::Bridge => "bridge",
            Kind::Plaza => "plaza",
            Kind::Forest => "forest",
        }
    }
}

/// One generated tile: positions with their exact labels.
#[derive(Debug, Clone)]
pub struct Tile {
    pub kind: Kind,
    pub seed: u64,
    /// Pulses per m² of all strips together.
    pub density: f64,
    pub positions: Vec<V3>,
    /// `ground[i]`: point `i` is bare earth.
    pub ground: Vec<bool>,
}

/// ISPRS filter-test scores of one classification against the reference.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Score {
    /// (ground rejected + object accepted) / all.
    pub total: f64,
    /// Ground rejected / ground.
    pub type1: f64,
    /// Object accepted / objects.
    pub type2: f64,
    /// Cohen's kappa of the two-class confusion matrix.
    pub kappa: f64,
}

/// Scores `predicted` against `reference` (true = ground) as the ISPRS filter test does.
pub fn score(reference: &[bool], predicted: &[bool]) -> Score {
    let (mut gg, mut go, mut og, mut oo) = (0f64, 0f64, 0f64, 0f64);
    for (&r, &p) in reference.iter().zip(predicted) {
        match (r, p) {
            (true, true) => gg += 1.0,
            (true, false) => go += 1.0,
            (false, true) => og += 1.0,
            (false, false) => oo += 1.0,
        }
    }
    let n = gg + go + og + oo;
    if n == 0.0 {
        return Score::default();
    }
    let po = (gg + oo) / n;
    let pe = ((gg + go) * (gg + og) + (og + oo) * (go + oo)) / (n * n);
    let ratio = |a: f64, b: f64| if b > 0.0 { a / b } else { 0.0 };
    Score {
        total: (go + og) / n,
        type1: ratio(go, gg + go),
        type2: ratio(og, og + oo),
        kappa: if pe < 1.0 {
            (po - pe) / (1.0 - pe)
        } else {
            1.0
        },
    }
}

/// The (kind, seed) of tile `i` of the suite with seed `seed`: kinds cycle, seeds are mixed so
/// that suites with different seeds share no tile.
pub fn tile_spec(i: usize, seed: u64) -> (Kind, u64) {
    let mut m = SplitMix64(seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    (KINDS[i % KINDS.len()], m.next_u64())
}

/// A linear ridge (positive height: embankment, negative: cut) with a flat crown and straight
/// flanks; optionally of finite length with ramps at both ends and a gap (an underpass) in the
/// middle whose ends are vertical abutments.
#[derive(Debug, Clone, Copy)]
struct Ridge {
    p: [f64; 2],
    u: [f64; 2],
    height: f64,
    half_crown: f64,
    flank: f64,
    half_len: f64,
    ramp: f64,
    half_gap: f64,
}

impl Ridge {
    fn height_at(&self, x: f64, y: f64) -> f64 {
        let (dx, dy) = (x - self.p[0], y - self.p[1]);
        let s = (dx * self.u[0] + dy * self.u[1]).abs();
        let t = (-dx * self.u[1] + dy * self.u[0]).abs();
        let mut a = 1.0;
        if s < self.half_gap + 0.3 {
            a = ((s - self.half_gap) / 0.3).clamp(0.0, 1.0);
        }
        if s > self.half_len {
            a *= (1.0 - (s - self.half_len) * self.ramp / self.height.abs()).max(0.0);
        }
        let h = self.height.abs() * a;
        let v = if t <= self.half_crown {
            h
        } else {
            (h - (t - self.half_crown) * self.flank).max(0.0)
        };
        v * self.height.signum()
    }

    /// Distance across the ridge line beyond which it has no effect.
    fn footprint(&self) -> f64 {
        self.half_crown + self.height.abs() / self.flank
    }

    fn across(&self, x: f64, y: f64) -> f64 {
        let (dx, dy) = (x - self.p[0], y - self.p[1]);
        (-dx * self.u[1] + dy * self.u[0]).abs()
    }
}

/// A terrace step: the ground rises by `height` across the line through `p` with normal `n`,
/// over `width` metres (a breakline when the width is below the cell size).
#[derive(Debug, Clone, Copy)]
struct Step {
    p: [f64; 2],
    n: [f64; 2],
    height: f64,
    width: f64,
}

impl Step {
    fn height_at(&self, x: f64, y: f64) -> f64 {
        let d = (x - self.p[0]) * self.n[0] + (y - self.p[1]) * self.n[1];
        let t = (d / self.width + 0.5).clamp(0.0, 1.0);
        self.height * t * t * (3.0 - 2.0 * t)
    }
}

/// The bare-earth surface of a tile.
#[derive(Debug, Clone)]
struct Relief {
    slope: [f64; 2],
    rolling: Option<Terrain>,
    ridges: Vec<Ridge>,
    steps: Vec<Step>,
}

impl Relief {
    fn height(&self, x: f64, y: f64) -> f64 {
        let mut h = self.slope[0] * x + self.slope[1] * y;
        if let Some(t) = &self.rolling {
            h += t.height(x, y);
        }
        for r in &self.ridges {
            h += r.height_at(x, y);
        }
        for s in &self.steps {
            h += s.height_at(x, y);
        }
        h
    }

    /// True if (x, y) is within `margin` of a ridge's footprint (objects are kept off it).
    fn near_ridge(&self, x: f64, y: f64, margin: f64) -> bool {
        self.ridges
            .iter()
            .any(|r| r.across(x, y) < r.footprint() + margin)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Label {
    Ground,
    Solid,
    Vegetation,
}

struct Builder {
    rng: SplitMix64,
    size: f64,
    relief: Relief,
    shapes: Vec<Shape>,
    labels: Vec<Label>,
    /// Footprint circles (x, y, r) of placed buildings, to keep them apart.
    taken: Vec<[f64; 3]>,
}

impl Builder {
    fn u(&mut self) -> f64 {
        unit(&mut self.rng)
    }
    fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.u()
    }
    fn angle(&mut self) -> f64 {
        self.u() * std::f64::consts::TAU
    }
    fn push(&mut self, s: Shape, l: Label) {
        self.shapes.push(s);
        self.labels.push(l);
    }

    /// Min and max ground height over a yawed rectangle (corners, edge midpoints, centre).
    fn ground_span(&self, c: [f64; 2], half: [f64; 2], yaw: f64) -> (f64, f64) {
        let (sy, cy) = yaw.sin_cos();
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for i in -2..=2 {
            for j in -2..=2 {
                let (a, b) = (half[0] * i as f64 / 2.0, half[1] * j as f64 / 2.0);
                let h = self
                    .relief
                    .height(c[0] + a * cy - b * sy, c[1] + a * sy + b * cy);
                lo = lo.min(h);
                hi = hi.max(h);
            }
        }
        (lo, hi)
    }

    /// A box standing on the ground (base buried below the lowest corner), top `height` above the
    /// highest ground under it.
    fn standing_box(&mut self, c: [f64; 2], half: [f64; 2], yaw: f64, height: f64, l: Label) {
        let (lo, hi) = self.ground_span(c, half, yaw);
        let (base, top) = (lo - 1.0, hi + height);
        self.push(
            Shape::Box {
                center: [c[0], c[1], 0.5 * (base + top)],
                half: [half[0], half[1], 0.5 * (top - base)],
                yaw,
            },
            l,
        );
    }

    /// A free spot for a footprint of radius `r`, or None after a few tries.
    fn free_spot(&mut self, r: f64, keep_off_ridges: bool) -> Option<[f64; 2]> {
        for _ in 0..30 {
            let x = self.range(-10.0, self.size + 10.0);
            let y = self.range(-10.0, self.size + 10.0);
            let clear = self
                .taken
                .iter()
                .all(|t| (t[0] - x).hypot(t[1] - y) > t[2] + r + 2.0);
            if clear && !(keep_off_ridges && self.relief.near_ridge(x, y, r + 2.0)) {
                return Some([x, y]);
            }
        }
        None
    }

    fn buildings(&mut self, count: usize, min_side: f64, max_side: f64, max_height: f64) {
        for _ in 0..count {
            let (a, b) = (
                self.range(min_side, max_side),
                self.range(min_side, max_side),
            );
            let r = 0.5 * a.hypot(b);
            let Some(c) = self.free_spot(r, true) else {
                continue;
            };
            self.taken.push([c[0], c[1], r]);
            let yaw = self.angle();
            let h = self.range(3.0, max_height);
            self.standing_box(c, [0.5 * a, 0.5 * b], yaw, h, Label::Solid);
            // Some buildings have a second roof level (a tower or a lower wing).
            if self.u() < 0.3 {
                let (sy, cy) = yaw.sin_cos();
                let off = 0.25 * a;
                let c2 = [c[0] + off * cy, c[1] + off * sy];
                let h2 = h + self.range(-0.6 * h, 4.0);
                self.standing_box(c2, [0.2 * a, 0.3 * b], yaw, h2.max(2.0), Label::Solid);
            }
        }
    }

    /// A tree: trunk plus a cluster of crown spheres with gaps between them.
    fn tree(&mut self, c: [f64; 2], crown: f64, height: f64) {
        let g = self.relief.height(c[0], c[1]);
        let trunk_top = g + (height - 2.0 * crown).max(1.0);
        let trunk = self.range(0.12, 0.3);
        self.push(
            Shape::Cylinder {
                base: [c[0], c[1], g - 0.5],
                radius: trunk,
                height: trunk_top - g + 0.5,
            },
            Label::Vegetation,
        );
        let centre = [c[0], c[1], trunk_top + crown];
        let blobs = 6 + (self.u() * 8.0) as usize;
        for _ in 0..blobs {
            let (a, r) = (self.angle(), crown * self.u().sqrt() * 0.7);
            let z = centre[2] + crown * self.range(-0.6, 0.6);
            let radius = crown * self.range(0.3, 0.55);
            self.push(
                Shape::Sphere {
                    center: [centre[0] + r * a.cos(), centre[1] + r * a.sin(), z],
                    radius,
                },
                Label::Vegetation,
            );
        }
    }

    fn trees(&mut self, count: usize, crown: (f64, f64), height: (f64, f64)) {
        for _ in 0..count {
            let c = [
                self.range(-5.0, self.size + 5.0),
                self.range(-5.0, self.size + 5.0),
            ];
            if self
                .taken
                .iter()
                .any(|t| (t[0] - c[0]).hypot(t[1] - c[1]) < t[2] + 1.0)
            {
                continue;
            }
            let cr = self.range(crown.0, crown.1);
            let h = self.range(height.0, height.1).max(2.5 * cr);
            self.tree(c, cr, h);
        }
    }

    /// Bushes and low vegetation: spheres partly sunk into the ground, 0.3–2 m tall.
    fn bushes(&mut self, count: usize) {
        for _ in 0..count {
            let c = [
                self.range(-2.0, self.size + 2.0),
                self.range(-2.0, self.size + 2.0),
            ];
            if self
                .taken
                .iter()
                .any(|t| (t[0] - c[0]).hypot(t[1] - c[1]) < t[2])
            {
                continue;
            }
            let r = self.range(0.4, 1.3);
            let g = self.relief.height(c[0], c[1]);
            let z = g + r * self.range(-0.5, 0.5);
            self.push(
                Shape::Sphere {
                    center: [c[0], c[1], z],
                    radius: r,
                },
                Label::Vegetation,
            );
        }
    }

    fn cars(&mut self, count: usize, near: Option<(&Ridge, f64)>) {
        for _ in 0..count {
            let (c, yaw) = match near {
                // Along a road: `near` is the road's axis and its half width.
                Some((r, w)) => {
                    let s = self.range(-self.size, self.size);
                    let t = self.range(-w, w);
                    (
                        [
                            r.p[0] + s * r.u[0] - t * r.u[1],
                            r.p[1] + s * r.u[1] + t * r.u[0],
                        ],
                        r.u[1].atan2(r.u[0]),
                    )
                }
                None => match self.free_spot(3.0, true) {
                    Some(c) => (c, self.angle()),
                    None => continue,
                },
            };
            if !(0.0..=self.size).contains(&c[0]) || !(0.0..=self.size).contains(&c[1]) {
                continue;
            }
            let h = self.range(1.4, 1.9);
            self.standing_box(c, [2.3, 0.9], yaw, h, Label::Solid);
        }
    }

    /// Garden walls and hedges: long thin boxes 1–2 m high.
    fn walls(&mut self, count: usize, hedge: bool) {
        for _ in 0..count {
            let Some(c) = self.free_spot(3.0, true) else {
                continue;
            };
            let yaw = self.angle();
            let len = self.range(8.0, 40.0);
            let h = self.range(0.8, 2.2);
            let label = if hedge {
                Label::Vegetation
            } else {
                Label::Solid
            };
            let w = if hedge { self.range(0.8, 2.0) } else { 0.3 };
            self.standing_box(c, [0.5 * len, 0.5 * w], yaw, h, label);
        }
    }

    fn ridge(&mut self, height: f64, crown: (f64, f64), flank: (f64, f64)) -> Ridge {
        let a = self.angle();
        let r = Ridge {
            p: [
                self.range(0.25, 0.75) * self.size,
                self.range(0.25, 0.75) * self.size,
            ],
            u: [a.cos(), a.sin()],
            height,
            half_crown: 0.5 * self.range(crown.0, crown.1),
            flank: self.range(flank.0, flank.1),
            half_len: f64::INFINITY,
            ramp: 0.0,
            half_gap: 0.0,
        };
        self.relief.ridges.push(r);
        r
    }

    fn steps(&mut self, count: usize, height: (f64, f64), n: [f64; 2]) {
        for k in 0..count {
            let along = (k as f64 + self.range(0.3, 0.7)) * self.size / count as f64;
            let jitter = self.range(-0.2, 0.2);
            let (c, s) = (jitter.cos(), jitter.sin());
            let nn = [n[0] * c - n[1] * s, n[0] * s + n[1] * c];
            let p = [
                0.5 * self.size + (along - 0.5 * self.size) * n[0],
                0.5 * self.size + (along - 0.5 * self.size) * n[1],
            ];
            let height = self.range(height.0, height.1);
            let width = self.range(0.2, 1.5);
            self.relief.steps.push(Step {
                p,
                n: nn,
                height,
                width,
            });
        }
    }
}

/// Ground grid step of the heightfield mesh (m).
const MESH_STEP: f64 = 0.5;
/// Margin (m) of terrain and objects around the tile, so oblique rays at the border hit something.
const MARGIN: f64 = 25.0;

/// Generates one tile. Deterministic for (kind, seed, size).
pub fn tile(kind: Kind, seed: u64, size: f64) -> Tile {
    let mut b = Builder {
        rng: SplitMix64(seed),
        size,
        relief: Relief {
            slope: [0.0, 0.0],
            rolling: None,
            ridges: Vec::new(),
            steps: Vec::new(),
        },
        shapes: Vec::new(),
        labels: Vec::new(),
        taken: Vec::new(),
    };
    let rolling_seed = b.rng.next_u64();
    let rolling = |amp: f64, wl: f64| Some(Terrain::new(amp, wl, rolling_seed));
    let dir = |b: &mut Builder| {
        let a = b.angle();
        [a.cos(), a.sin()]
    };
    // Relief first (objects stand on it), then objects.
    match kind {
        Kind::Urban => {
            let g = b.range(0.0, 0.08);
            let d = dir(&mut b);
            b.relief.slope = [g * d[0], g * d[1]];
            b.relief.rolling = rolling(b.range(0.5, 3.0), b.range(60.0, 200.0));
        }
        Kind::Steep => {
            let g = b.range(0.25, 0.85);
            let d = dir(&mut b);
            b.relief.slope = [g * d[0], g * d[1]];
            b.relief.rolling = rolling(b.range(1.0, 5.0), b.range(40.0, 120.0));
            if b.u() < 0.5 {
                let n = b.range(1.0, 4.0) as usize;
                b.steps(n, (1.0, 3.0), d);
            }
        }
        Kind::Embankment => {
            b.relief.rolling = rolling(b.range(0.3, 2.0), b.range(60.0, 200.0));
            let count = 1 + (b.u() * 2.5) as usize;
            for _ in 0..count {
                let h = b.range(1.5, 6.0) * if b.u() < 0.3 { -1.0 } else { 1.0 };
                b.ridge(h, (3.0, 20.0), (0.5, 1.5));
            }
            let d = dir(&mut b);
            let n = (b.u() * 3.0) as usize;
            b.steps(n, (1.0, 4.0), d);
        }
        Kind::Bridge => {
            b.relief.rolling = rolling(b.range(0.2, 1.0), b.range(80.0, 200.0));
            let h = b.range(4.0, 8.0);
            let mut r = b.ridge(h, (8.0, 16.0), (0.5, 1.0));
            r.half_gap = b.range(5.0, 12.0);
            r.half_len = r.half_gap + b.range(10.0, 40.0);
            r.ramp = b.range(0.04, 0.1);
            if let Some(last) = b.relief.ridges.last_mut() {
                *last = r;
            }
            // The deck: over the gap, resting on the abutments, 0.8–1.5 m thick.
            let thick = b.range(0.8, 1.5);
            let g = b.relief.height(r.p[0], r.p[1]);
            let top = g + h + 0.15;
            b.push(
                Shape::Box {
                    center: [r.p[0], r.p[1], top - 0.5 * thick],
                    half: [r.half_gap + 1.5, r.half_crown + 0.5, 0.5 * thick],
                    yaw: r.u[1].atan2(r.u[0]),
                },
                Label::Solid,
            );
            // Railings along the deck.
            for side in [-1.0, 1.0] {
                let o = side * (r.half_crown + 0.3);
                b.push(
                    Shape::Box {
                        center: [r.p[0] - o * r.u[1], r.p[1] + o * r.u[0], top + 0.5],
                        half: [r.half_gap + 1.5, 0.1, 0.5],
                        yaw: r.u[1].atan2(r.u[0]),
                    },
                    Label::Solid,
                );
            }
            // Cars on the embankment road and on the underpass road (perpendicular).
            b.taken.push([r.p[0], r.p[1], r.half_gap + 2.0]);
            b.cars(4, Some((&r, r.half_crown - 1.5)));
            let under = Ridge {
                u: [-r.u[1], r.u[0]],
                ..r
            };
            b.cars(4, Some((&under, r.half_gap - 1.5)));
        }
        Kind::Plaza => {
            let g = b.range(0.0, 0.02);
            let d = dir(&mut b);
            b.relief.slope = [g * d[0], g * d[1]];
            b.relief.rolling = rolling(b.range(0.05, 0.3), b.range(80.0, 200.0));
            // The plaza itself stays open.
            let open = b.range(15.0, 35.0);
            b.taken.push([0.5 * size, 0.5 * size, open]);
        }
        Kind::Forest => {
            let g = b.range(0.0, 0.5);
            let d = dir(&mut b);
            b.relief.slope = [g * d[0], g * d[1]];
            b.relief.rolling = rolling(b.range(1.0, 6.0), b.range(40.0, 150.0));
        }
    }
    let area = (size / 100.0).powi(2);
    let n = |x: f64| (x * area).round() as usize;
    match kind {
        Kind::Urban => {
            b.buildings(n(4.0), 20.0, 38.0, 25.0);
            b.buildings(n(12.0), 6.0, 18.0, 12.0);
            let t = n(b.range(10.0, 60.0));
            b.trees(t, (2.0, 5.0), (6.0, 18.0));
            b.cars(n(15.0), None);
            b.walls(n(6.0), false);
            b.walls(n(4.0), true);
            b.bushes(n(30.0));
        }
        Kind::Steep => {
            b.buildings(n(3.0), 8.0, 16.0, 9.0);
            let t = n(b.range(5.0, 50.0));
            b.trees(t, (1.5, 4.0), (5.0, 15.0));
            let k = n(b.range(150.0, 600.0));
            b.bushes(k);
        }
        Kind::Embankment => {
            b.buildings(n(3.0), 8.0, 25.0, 10.0);
            let t = n(b.range(5.0, 30.0));
            b.trees(t, (2.0, 5.0), (6.0, 18.0));
            b.walls(n(6.0), true);
            b.bushes(n(60.0));
        }
        Kind::Bridge => {
            b.buildings(n(4.0), 8.0, 25.0, 12.0);
            let t = n(b.range(5.0, 20.0));
            b.trees(t, (2.0, 4.0), (6.0, 15.0));
            b.bushes(n(40.0));
        }
        Kind::Plaza => {
            b.buildings(n(6.0), 20.0, 40.0, 30.0);
            b.buildings(n(6.0), 8.0, 20.0, 15.0);
            b.cars(n(25.0), None);
            let t = n(b.range(0.0, 20.0));
            b.trees(t, (2.0, 4.0), (6.0, 14.0));
        }
        Kind::Forest => {
            let t = n(b.range(150.0, 400.0));
            b.trees(t, (2.0, 5.0), (8.0, 25.0));
            let k = n(b.range(100.0, 500.0));
            b.bushes(k);
            b.buildings(n(1.0), 6.0, 12.0, 7.0);
        }
    }
    scan(b, kind, seed)
}

fn scan(mut b: Builder, kind: Kind, seed: u64) -> Tile {
    let size = b.size;
    // Terrain mesh over the tile and its margin; its triangles come first, so an id below
    // `ground_tris` is bare earth.
    let cells = ((size + 2.0 * MARGIN) / MESH_STEP).ceil() as usize;
    let corner = |i: usize, j: usize| {
        let (x, y) = (
            -MARGIN + i as f64 * MESH_STEP,
            -MARGIN + j as f64 * MESH_STEP,
        );
        [x, y, b.relief.height(x, y)]
    };
    let mut shapes = Vec::with_capacity(2 * cells * cells + b.shapes.len());
    for j in 0..cells {
        for i in 0..cells {
            let (p00, p10, p01, p11) = (
                corner(i, j),
                corner(i + 1, j),
                corner(i, j + 1),
                corner(i + 1, j + 1),
            );
            shapes.push(Shape::Triangle {
                a: p00,
                b: p10,
                c: p11,
            });
            shapes.push(Shape::Triangle {
                a: p00,
                b: p11,
                c: p01,
            });
        }
    }
    let ground_tris = shapes.len();
    let mut labels = vec![Label::Ground; ground_tris];
    shapes.append(&mut b.shapes);
    labels.append(&mut b.labels);
    let scene = Scene::new(shapes, None);

    // Scanner: total density log-uniform in [1, 10] pulses/m², shared by 1–3 strips (so the
    // overlaps and the zigzag make it uneven, as in real blocks).
    let density = 10f64.powf(b.u());
    let strips = 1 + (b.u() * 2.6) as usize;
    let per_strip = density / strips as f64;
    let noise = b.range(0.02, 0.08);
    let pen = match kind {
        Kind::Forest => b.range(0.3, 0.6),
        _ => b.range(0.4, 0.7),
    };
    let mut positions = Vec::new();
    let mut ground = Vec::new();
    let centre_h = b.relief.height(0.5 * size, 0.5 * size);
    for _ in 0..strips {
        let altitude = b.range(500.0, 1200.0);
        let half_fov = 20f64.to_radians();
        let swath_half = altitude * half_fov.tan();
        let heading = b.angle();
        let (fy, fx) = heading.sin_cos();
        let f = [fx, fy];
        let side = [-fy, fx];
        // The flight line passes within the swath of the tile centre.
        let lateral = b.range(-0.8, 0.8) * swath_half;
        let offset_z = b.range(-0.05, 0.05);
        let v = 60.0;
        let swath = 2.0 * swath_half;
        let prf = per_strip * v * swath;
        let scan_hz = v * per_strip.sqrt() / 2.0;
        let along_half = 0.75 * size + MARGIN;
        let pulses = (2.0 * along_half / v * prf) as usize;
        let t0 = -along_half / v;
        let phase = b.u();
        let strip_seed = b.rng.next_u64();
        for k in 0..pulses {
            let t = t0 + k as f64 / prf;
            // Triangle wave in [-1, 1]: the oscillating mirror's zigzag.
            let w = (t * scan_hz + phase).fract();
            let tri = if w < 0.5 {
                4.0 * w - 1.0
            } else {
                3.0 - 4.0 * w
            };
            let ang = tri * half_fov;
            let a = v * t;
            let c = lateral + altitude * ang.tan();
            // Nadir footprint on the flat approximation; skip pulses far from the tile.
            let gx = 0.5 * size + a * f[0] + c * side[0];
            let gy = 0.5 * size + a * f[1] + c * side[1];
            if !(-20.0..size + 20.0).contains(&gx) || !(-20.0..size + 20.0).contains(&gy) {
                continue;
            }
            let o = [
                0.5 * size + a * f[0] + lateral * side[0],
                0.5 * size + a * f[1] + lateral * side[1],
                centre_h + altitude,
            ];
            let (s, cs) = ang.sin_cos();
            let d = [s * side[0], s * side[1], -cs];
            let mut rng = SplitMix64(strip_seed ^ (k as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93));
            let mut tmin = 0.0;
            let mut hit = None;
            for _ in 0..5 {
                let Some(h) = scene.closest_hit(&o, &d, tmin, 3.0 * altitude) else {
                    break;
                };
                let l = labels.get(h.id as usize).copied().unwrap_or(Label::Solid);
                hit = Some((h, l));
                if l == Label::Vegetation && unit(&mut rng) < pen {
                    tmin = h.t + 0.3;
                    continue;
                }
                break;
            }
            let Some((h, l)) = hit else { continue };
            let r = h.t + noise * gaussian(&mut rng);
            let p = [o[0] + r * d[0], o[1] + r * d[1], o[2] + r * d[2] + offset_z];
            if (0.0..size).contains(&p[0]) && (0.0..size).contains(&p[1]) {
                positions.push(p);
                ground.push(l == Label::Ground);
            }
        }
    }
    // Outliers: isolated low points (multipath, 1–20 m under the ground), a few clusters of
    // them, and high points (birds, haze).
    let n = positions.len();
    if n > 0 {
        let low = (n as f64 * b.range(0.0, 0.003)) as usize;
        for _ in 0..low {
            let i = b.rng.below(n);
            let mut p = positions[i];
            p[2] -= b.range(1.0, 20.0);
            positions.push(p);
            ground.push(false);
        }
        let clusters = (b.u() * 3.0) as usize;
        for _ in 0..clusters {
            let i = b.rng.below(n);
            let depth = b.range(1.0, 8.0);
            let k = 3 + b.rng.below(8);
            for _ in 0..k {
                let p = positions[i];
                let q = [
                    (p[0] + b.range(-1.0, 1.0)).clamp(0.0, size - 1e-6),
                    (p[1] + b.range(-1.0, 1.0)).clamp(0.0, size - 1e-6),
                    p[2] - depth + b.range(-0.3, 0.3),
                ];
                positions.push(q);
                ground.push(false);
            }
        }
        let high = (n as f64 * b.range(0.0, 0.0005)) as usize;
        for _ in 0..high {
            let i = b.rng.below(n);
            let mut p = positions[i];
            p[2] += b.range(20.0, 100.0);
            positions.push(p);
            ground.push(false);
        }
    }
    Tile {
        kind,
        seed,
        density,
        positions,
        ground,
    }
}

fn gaussian(rng: &mut SplitMix64) -> f64 {
    let u1 = 1.0 - unit(rng);
    let u2 = unit(rng);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

//! 3D Delaunay tetrahedralisation: incremental Bowyer–Watson with exact predicates (`robust`) and
//! symbolic perturbation.
//!
//! Design, and why:
//! - Exact geometry. Coordinates are centred and scaled by a power of two in a way that is exact
//!   (see [`Frame`]), so every orientation / insphere decision is the exact one for the input
//!   doubles, at UTM scale too, while the floating-point filters of `robust` still succeed.
//! - Degeneracies. Exact duplicates are merged (the lowest index is kept). Cospherical ties are
//!   broken by Simulation of Simplicity on the lifted coordinate (each point's |p|² is raised by an
//!   infinitesimal that shrinks with its insertion rank), which is a regular triangulation with
//!   infinitesimal weights, hence one valid Delaunay triangulation of the unperturbed points.
//!   Flat tetrahedra are never created. Fewer than 4 points, or all coplanar: no tetrahedra.
//! - Hull. An "infinite vertex" closes the triangulation; a point sees an infinite cell when it is
//!   strictly beyond its hull face, or on that face's plane and inside the circumsphere of the
//!   finite cell behind it (that sphere cuts the plane in the face's circumcircle), as in CGAL and
//!   geogram.
//! - Speed. Points are inserted in BRIO order (random rounds, Hilbert-sorted inside each round) and
//!   located by a stochastic visibility walk from the last created cell.

use super::{AlgoError, Progress};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use robust::Coord3D;

/// Marks "no neighbour": the cell is on the convex hull across that face.
pub const NONE: u32 = u32::MAX;

/// The vertex at infinity (internal only).
const INF: u32 = u32::MAX;
/// Vertex id of a deleted cell (internal only).
const DEAD: u32 = u32::MAX - 1;

/// A Delaunay tetrahedralisation of the finite, distinct input points.
#[derive(Debug, Clone, Default)]
pub struct Tetrahedralization {
    /// Vertex indices into the caller's point array. Every tetrahedron is positively oriented:
    /// `(b-a) · ((c-a) × (d-a)) > 0` exactly.
    pub tets: Vec<[u32; 4]>,
    /// `neighbors[t][i]` is the tetrahedron across the face opposite vertex `i`, or [`NONE`].
    pub neighbors: Vec<[u32; 4]>,
    /// Number of distinct finite points that were triangulated (duplicates and non-finite dropped).
    pub unique_points: usize,
}

/// An exact affine frame: `q = (p - centre) * scale`, where the subtraction is exact (see `new`)
/// and `scale` is a power of two, so predicates on `q` equal predicates on `p`.
#[derive(Debug, Clone, Copy)]
struct Frame {
    centre: [f64; 3],
    scale: f64,
}

impl Frame {
    fn new(lo: [f64; 3], hi: [f64; 3]) -> Frame {
        let mut centre = [0.0; 3];
        let mut extent: f64 = 0.0;
        for k in 0..3 {
            let mid = 0.5 * lo[k] + 0.5 * hi[k];
            let ext = hi[k] - lo[k];
            extent = extent.max(ext);
            // Only centre far-off clouds: then every coordinate x has the sign of the centre and
            // |x - c| <= |x|, and with c a multiple of ulp(max |x|) the difference x - c is an
            // exact double. Near the origin centring is not needed and would not be exact.
            if mid.abs() > ext {
                let big = lo[k].abs().max(hi[k].abs());
                let ulp = ulp_of(big);
                centre[k] = (mid / ulp).round() * ulp;
            }
        }
        // A power of two maps the extent into [1, 2): exact, and keeps insphere's degree-5 terms
        // far from overflow and underflow.
        let scale = if extent > 0.0 && extent.is_finite() {
            let e = extent.log2().floor() as i32;
            2f64.powi(-e.clamp(-1000, 1000))
        } else {
            1.0
        };
        Frame { centre, scale }
    }

    fn apply(&self, p: &[f64; 3]) -> [f64; 3] {
        // `+ 0.0` turns -0.0 into +0.0 so that duplicate detection by bits is geometric.
        [0, 1, 2].map(|k| (p[k] - self.centre[k]) * self.scale + 0.0)
    }
}

/// The spacing of doubles at magnitude `x` (x finite, > 0).
fn ulp_of(x: f64) -> f64 {
    if x == 0.0 {
        return f64::MIN_POSITIVE;
    }
    let e = x.log2().floor() as i32;
    2f64.powi((e - 52).max(-1074))
}

#[inline(always)]
fn c3(p: &[f64; 3]) -> Coord3D<f64> {
    Coord3D {
        x: p[0],
        y: p[1],
        z: p[2],
    }
}

/// Six times the signed volume, exact sign: > 0 when `(b-a)·((c-a)×(d-a)) > 0`.
#[inline(always)]
pub fn orient(a: &[f64; 3], b: &[f64; 3], c: &[f64; 3], d: &[f64; 3]) -> f64 {
    // robust (Shewchuk) is positive for the left-handed order; flip to the right-handed one.
    -robust::orient3d(c3(a), c3(b), c3(c), c3(d))
}

/// Exact sign: > 0 when `e` is strictly inside the circumsphere of the positively oriented
/// (see [`orient`]) tetrahedron `abcd`, 0 when cospherical.
#[inline(always)]
pub fn insphere(a: &[f64; 3], b: &[f64; 3], c: &[f64; 3], d: &[f64; 3], e: &[f64; 3]) -> f64 {
    // Shewchuk's insphere expects his positive orientation, which is our negative one.
    -robust::insphere(c3(a), c3(b), c3(c), c3(d), c3(e))
}

/// Hilbert index of a point of the 2^21 grid (Skilling's transpose algorithm).
fn hilbert_key(mut x: [u32; 3]) -> u64 {
    const BITS: u32 = 21;
    let m = 1u32 << (BITS - 1);
    let mut q = m;
    while q > 1 {
        let p = q - 1;
        for i in 0..3 {
            if x[i] & q != 0 {
                x[0] ^= p;
            } else {
                let t = (x[0] ^ x[i]) & p;
                x[0] ^= t;
                x[i] ^= t;
            }
        }
        q >>= 1;
    }
    x[1] ^= x[0];
    x[2] ^= x[1];
    let mut t = 0;
    let mut q = m;
    while q > 1 {
        if x[2] & q != 0 {
            t ^= q - 1;
        }
        q >>= 1;
    }
    for v in &mut x {
        *v ^= t;
    }
    let mut key = 0u64;
    for b in (0..BITS).rev() {
        for v in &x {
            key = (key << 1) | u64::from((v >> b) & 1);
        }
    }
    key
}

/// Biased randomised insertion order: the last round holds 7/8 of the points, the rest recurse;
/// each round is Hilbert-sorted. Random rounds keep the expected cavity size bounded, the Hilbert
/// order keeps the walk short.
fn brio(items: &mut [(u64, u32)]) {
    let n = items.len();
    if n < 512 {
        items.sort_unstable_by_key(|&(k, _)| k);
        return;
    }
    let split = n / 8;
    brio(&mut items[..split]);
    items[split..].sort_unstable_by_key(|&(k, _)| k);
}

/// Builds the Delaunay tetrahedralisation of `positions`. Non-finite points are ignored and exact
/// duplicates merged; with fewer than 4 affinely independent points there are no tetrahedra.
pub fn tetrahedralize(
    positions: &[[f64; 3]],
    progress: &dyn Progress,
) -> Result<Tetrahedralization, AlgoError> {
    if positions.len() >= (u32::MAX / 8) as usize {
        return Err(AlgoError::InvalidInput(format!(
            "too many points for a tetrahedralisation: {}",
            positions.len()
        )));
    }
    progress.report(0.0, "delaunay");
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    let mut finite: Vec<u32> = Vec::with_capacity(positions.len());
    for (i, p) in positions.iter().enumerate() {
        if p.iter().all(|c| c.is_finite()) {
            finite.push(i as u32);
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
    }
    if finite.is_empty() {
        return Ok(Tetrahedralization::default());
    }
    let frame = Frame::new(lo, hi);
    let local: Vec<[f64; 3]> = finite
        .iter()
        .map(|&i| frame.apply(&positions[i as usize]))
        .collect();

    // Merge exact duplicates (keep the lowest original index: `finite` is ascending and the sort
    // is stable).
    let mut order: Vec<u32> = (0..finite.len() as u32).collect();
    order.sort_by(|&a, &b| {
        let (pa, pb) = (&local[a as usize], &local[b as usize]);
        pa[0]
            .total_cmp(&pb[0])
            .then(pa[1].total_cmp(&pb[1]))
            .then(pa[2].total_cmp(&pb[2]))
    });
    order.dedup_by(|b, a| local[*a as usize] == local[*b as usize]);
    progress.check()?;

    // Insertion order.
    let mut rng = rand::rngs::SmallRng::seed_from_u64(0x5eed_de1a_0a17_u64);
    order.shuffle(&mut rng);
    let (mut qlo, mut qhi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for &i in &order {
        let p = &local[i as usize];
        for k in 0..3 {
            qlo[k] = qlo[k].min(p[k]);
            qhi[k] = qhi[k].max(p[k]);
        }
    }
    let span = (0..3).map(|k| qhi[k] - qlo[k]).fold(0.0, f64::max);
    let cell = if span > 0.0 {
        ((1u32 << 21) - 1) as f64 / span
    } else {
        0.0
    };
    let mut keyed: Vec<(u64, u32)> = order
        .iter()
        .map(|&i| {
            let p = &local[i as usize];
            let g = [0, 1, 2].map(|k| ((p[k] - qlo[k]) * cell) as u32);
            (hilbert_key(g), i)
        })
        .collect();
    brio(&mut keyed);
    let mut pts: Vec<[f64; 3]> = keyed.iter().map(|&(_, i)| local[i as usize]).collect();
    let mut orig: Vec<u32> = keyed.iter().map(|&(_, i)| finite[i as usize]).collect();
    drop(local);
    drop(keyed);
    progress.check()?;

    let unique_points = pts.len();
    let Some(simplex) = initial_simplex(&pts) else {
        return Ok(Tetrahedralization {
            unique_points,
            ..Default::default()
        });
    };
    // Move the first simplex to ids 0..4. Ids 0 and 1 are in place, and i3 != 2 (pts[2] is either
    // p2 itself or collinear with p0 p1), so the second swap never moves the first one back.
    for (slot, &from) in simplex.iter().enumerate().skip(2) {
        pts.swap(slot, from);
        orig.swap(slot, from);
    }
    let mut tri = Builder::new(pts);
    tri.init();
    let n = tri.pts.len();
    for i in 4..n {
        if i % 2048 == 0 {
            progress.check()?;
            progress.report(i as f64 / n as f64, "delaunay");
        }
        tri.insert(i as u32);
    }
    progress.report(1.0, "delaunay");
    Ok(tri.finish(&orig, unique_points))
}

/// The working triangulation, over internal (insertion-ordered) vertex ids.
struct Builder {
    pts: Vec<[f64; 3]>,
    verts: Vec<[u32; 4]>,
    adj: Vec<[u32; 4]>,
    /// Per cell: `2*generation+1` = in the current cavity, `2*generation` = tested, not in conflict.
    mark: Vec<u32>,
    free: Vec<u32>,
    generation: u32,
    last: u32,
    rng: u32,
    // Scratch buffers reused across insertions.
    stack: Vec<u32>,
    cavity: Vec<u32>,
    boundary: Vec<(u32, u8)>,
    created: Vec<u32>,
    edges: EdgeTable,
}

impl Builder {
    fn new(pts: Vec<[f64; 3]>) -> Builder {
        let cap = pts.len() * 7 + 16;
        Builder {
            pts,
            verts: Vec::with_capacity(cap),
            adj: Vec::with_capacity(cap),
            mark: Vec::with_capacity(cap),
            free: Vec::new(),
            generation: 0,
            last: 0,
            rng: 0x9e37_79b9,
            stack: Vec::new(),
            cavity: Vec::new(),
            boundary: Vec::new(),
            created: Vec::new(),
            edges: EdgeTable::new(),
        }
    }

    #[inline(always)]
    fn p(&self, v: u32) -> &[f64; 3] {
        &self.pts[v as usize]
    }

    /// Builds the first cell on ids 0..4 (affinely independent, see [`initial_simplex`]) and its
    /// 4 infinite neighbours.
    fn init(&mut self) {
        let mut t = [0u32, 1, 2, 3];
        if orient(self.p(0), self.p(1), self.p(2), self.p(3)) < 0.0 {
            t.swap(2, 3);
        }
        self.push_cell(t);
        for i in 0..4 {
            // Replacing vertex i by INF flips the orientation; one swap of two finite vertices
            // restores it (so that INF -> an outside point is positive).
            let mut v = t;
            v[i] = INF;
            let (j, k) = match i {
                0 => (1, 2),
                1 => (0, 2),
                _ => (0, 1),
            };
            v.swap(j, k);
            let c = self.push_cell(v);
            // The finite face of the infinite cell is opposite INF, at index i.
            self.adj[c as usize][i] = 0;
            self.adj[0][i] = c;
        }
        // Infinite cells meet each other across faces containing INF: match vertex triples.
        for a in 1..5usize {
            for f in 0..4 {
                if self.adj[a][f] != NONE {
                    continue;
                }
                let face = face_key(&self.verts[a], f);
                for b in (1..5usize).filter(|&b| b != a) {
                    if let Some(g) = (0..4).find(|&g| face_key(&self.verts[b], g) == face) {
                        self.adj[a][f] = b as u32;
                        self.adj[b][g] = a as u32;
                    }
                }
            }
        }
        self.last = 0;
    }

    fn push_cell(&mut self, v: [u32; 4]) -> u32 {
        if let Some(c) = self.free.pop() {
            self.verts[c as usize] = v;
            self.adj[c as usize] = [NONE; 4];
            self.mark[c as usize] = 0;
            c
        } else {
            self.verts.push(v);
            self.adj.push([NONE; 4]);
            self.mark.push(0);
            (self.verts.len() - 1) as u32
        }
    }

    #[inline(always)]
    fn next_rand(&mut self) -> u32 {
        // xorshift32: only used to randomise the walk's face order (prevents cycling).
        let mut x = self.rng;
        x ^= x << 13;
        x ^= x >> 17;
        x ^= x << 5;
        self.rng = x;
        x
    }

    /// A cell in conflict with point `pi`: the finite cell whose closure contains it, or an
    /// infinite cell whose hull face it strictly sees.
    fn locate(&mut self, pi: u32) -> u32 {
        let p = self.pts[pi as usize];
        let mut t = self.last;
        if self.verts[t as usize][0] == DEAD {
            t = 0;
            while self.verts[t as usize][0] == DEAD {
                t += 1;
            }
        }
        if let Some(k) = inf_pos(&self.verts[t as usize]) {
            let v = self.verts[t as usize];
            let o = orient4(&self.pts, v, k, &p);
            if o > 0.0 {
                return t;
            }
            t = self.adj[t as usize][k];
        }
        let mut from = NONE;
        loop {
            let v = self.verts[t as usize];
            let r = self.next_rand() as usize;
            let mut next = NONE;
            for s in 0..4 {
                let i = (r + s) & 3;
                let nb = self.adj[t as usize][i];
                if nb == from {
                    // We came through this face, so p is strictly on this cell's side of it.
                    continue;
                }
                if orient4(&self.pts, v, i, &p) < 0.0 {
                    next = nb;
                    break;
                }
            }
            if next == NONE {
                return t;
            }
            from = t;
            t = next;
            if inf_pos(&self.verts[t as usize]).is_some() {
                // Stepped across a hull face that p strictly sees: that infinite cell conflicts.
                return t;
            }
        }
    }

    /// Whether cell `c` is in conflict with point `p` (id `pi`), with symbolic perturbation.
    fn in_conflict(&self, c: u32, pi: u32) -> bool {
        let v = self.verts[c as usize];
        let p = &self.pts[pi as usize];
        if let Some(k) = inf_pos(&v) {
            let o = orient4(&self.pts, v, k, p);
            if o != 0.0 {
                return o > 0.0;
            }
            // On the hull face's plane: inside its circumcircle iff inside the circumsphere of
            // the finite cell behind it.
            let f = self.adj[c as usize][k];
            return self.insphere_sos(self.verts[f as usize], pi);
        }
        self.insphere_sos(v, pi)
    }

    /// Strictly-inside test of `pi` against the circumsphere of the finite, positive cell `v`;
    /// ties are decided by raising each lifted height |q|² by an infinitesimal that is larger
    /// for smaller ids (Simulation of Simplicity).
    fn insphere_sos(&self, v: [u32; 4], pi: u32) -> bool {
        let pts = &self.pts;
        let p = &pts[pi as usize];
        let s = insphere(
            &pts[v[0] as usize],
            &pts[v[1] as usize],
            &pts[v[2] as usize],
            &pts[v[3] as usize],
            p,
        );
        if s != 0.0 {
            return s > 0.0;
        }
        // The perturbed determinant's sign is that of the first non-zero partial derivative in
        // perturbation order. Raising p's height pushes it outside (derivative -orient(v) < 0);
        // raising vertex k's height pushes p inside iff p is on k's side of the opposite face.
        let mut ids = [(v[0], 0usize), (v[1], 1), (v[2], 2), (v[3], 3), (pi, 4)];
        ids.sort_unstable_by_key(|&(id, _)| id);
        for (_, k) in ids {
            if k == 4 {
                return false;
            }
            let o = orient4(pts, v, k, p);
            if o != 0.0 {
                return o > 0.0;
            }
        }
        false
    }

    fn insert(&mut self, pi: u32) {
        let start = self.locate(pi);
        self.generation += 1;
        let in_cav = 2 * self.generation + 1;
        let tested = 2 * self.generation;
        let mut stack = std::mem::take(&mut self.stack);
        let mut cavity = std::mem::take(&mut self.cavity);
        let mut boundary = std::mem::take(&mut self.boundary);
        stack.clear();
        cavity.clear();
        boundary.clear();
        self.mark[start as usize] = in_cav;
        stack.push(start);
        while let Some(c) = stack.pop() {
            cavity.push(c);
            for i in 0..4 {
                let nb = self.adj[c as usize][i];
                let m = self.mark[nb as usize];
                if m == in_cav {
                    continue;
                }
                if m != tested && self.in_conflict(nb, pi) {
                    self.mark[nb as usize] = in_cav;
                    stack.push(nb);
                } else {
                    self.mark[nb as usize] = tested;
                    boundary.push((c, i as u8));
                }
            }
        }

        // One new cell per boundary face: the old cavity cell with the far vertex replaced by p.
        let mut created = std::mem::take(&mut self.created);
        created.clear();
        self.edges.clear(boundary.len() * 3);
        for &(c, i) in &boundary {
            let i = i as usize;
            let mut v = self.verts[c as usize];
            v[i] = pi;
            let outer = self.adj[c as usize][i];
            let nt = self.push_cell(v);
            self.mark[nt as usize] = tested;
            self.adj[nt as usize][i] = outer;
            if let Some(j) = self.adj[outer as usize].iter().position(|&x| x == c) {
                self.adj[outer as usize][j] = nt;
            }
            // Faces through p: the face opposite vertex j (j != i) contains p and the edge of the
            // boundary face without v[j]; the other new cell on that edge is its neighbour.
            for j in 0..4 {
                if j == i {
                    continue;
                }
                let (a, b) = edge_without(&v, i, j);
                let key = (u64::from(a.min(b)) << 32) | u64::from(a.max(b));
                if let Some((ot, oj)) = self.edges.take_or_put(key, nt, j as u8) {
                    self.adj[nt as usize][j] = ot;
                    self.adj[ot as usize][oj as usize] = nt;
                }
            }
            created.push(nt);
        }
        for &c in &cavity {
            self.verts[c as usize] = [DEAD; 4];
            self.free.push(c);
        }
        // Resume the next walk from a finite new cell (there always is one unless p is outside
        // the hull and every new cell is infinite; `locate` copes with both).
        self.last = created
            .iter()
            .copied()
            .find(|&c| inf_pos(&self.verts[c as usize]).is_none())
            .unwrap_or(created.first().copied().unwrap_or(0));
        self.stack = stack;
        self.cavity = cavity;
        self.boundary = boundary;
        self.created = created;
    }

    fn finish(self, orig: &[u32], unique_points: usize) -> Tetrahedralization {
        let mut new_id = vec![NONE; self.verts.len()];
        let mut tets = Vec::new();
        for (c, v) in self.verts.iter().enumerate() {
            if v[0] != DEAD && inf_pos(v).is_none() {
                new_id[c] = tets.len() as u32;
                tets.push(v.map(|x| orig[x as usize]));
            }
        }
        let mut neighbors = Vec::with_capacity(tets.len());
        for (c, v) in self.verts.iter().enumerate() {
            if v[0] != DEAD && inf_pos(v).is_none() {
                neighbors.push(self.adj[c].map(|nb| new_id[nb as usize]));
            }
        }
        Tetrahedralization {
            tets,
            neighbors,
            unique_points,
        }
    }
}

/// Position of the infinite vertex in a cell, if any.
#[inline(always)]
fn inf_pos(v: &[u32; 4]) -> Option<usize> {
    v.iter().position(|&x| x == INF)
}

/// `orient` of cell `v` with its vertex `k` replaced by `p`; `v`'s other vertices are finite.
#[inline(always)]
fn orient4(pts: &[[f64; 3]], v: [u32; 4], k: usize, p: &[f64; 3]) -> f64 {
    let q = |i: usize| {
        if i == k { p } else { &pts[v[i] as usize] }
    };
    orient(q(0), q(1), q(2), q(3))
}

/// The two vertices of `v` other than positions `i` and `j`.
#[inline(always)]
fn edge_without(v: &[u32; 4], i: usize, j: usize) -> (u32, u32) {
    let mut out = [0u32; 2];
    let mut n = 0;
    for (k, &x) in v.iter().enumerate() {
        if k != i && k != j {
            out[n] = x;
            n += 1;
        }
    }
    (out[0], out[1])
}

/// Sorted vertex triple of the face opposite `f`.
fn face_key(v: &[u32; 4], f: usize) -> [u32; 3] {
    let mut k = [0u32; 3];
    let mut n = 0;
    for (i, &x) in v.iter().enumerate() {
        if i != f {
            k[n] = x;
            n += 1;
        }
    }
    k.sort_unstable();
    k
}

/// Exact collinearity: all three coordinate-plane projections are degenerate.
fn collinear(a: &[f64; 3], b: &[f64; 3], c: &[f64; 3]) -> bool {
    let proj = |p: &[f64; 3], x: usize, y: usize| robust::Coord { x: p[x], y: p[y] };
    [(0, 1), (1, 2), (0, 2)]
        .iter()
        .all(|&(x, y)| robust::orient2d(proj(a, x, y), proj(b, x, y), proj(c, x, y)) == 0.0)
}

/// Indices of 4 affinely independent points among `pts` (all distinct), if any.
fn initial_simplex(pts: &[[f64; 3]]) -> Option<[usize; 4]> {
    if pts.len() < 4 {
        return None;
    }
    let (p0, p1) = (&pts[0], &pts[1]);
    let i2 = (2..pts.len()).find(|&i| !collinear(p0, p1, &pts[i]))?;
    let p2 = &pts[i2];
    let i3 = (2..pts.len()).find(|&i| orient(p0, p1, p2, &pts[i]) != 0.0)?;
    Some([0, 1, i2, i3])
}

/// A small open-addressing map from edge keys to (cell, face), cleared per insertion: each edge
/// through the new point is seen exactly twice, so the second sighting takes the first out.
struct EdgeTable {
    keys: Vec<u64>,
    vals: Vec<(u32, u8)>,
    mask: usize,
}

impl EdgeTable {
    const EMPTY: u64 = u64::MAX;

    fn new() -> EdgeTable {
        EdgeTable {
            keys: vec![Self::EMPTY; 64],
            vals: vec![(0, 0); 64],
            mask: 63,
        }
    }

    fn clear(&mut self, entries: usize) {
        let want = (entries * 2).next_power_of_two().max(64);
        if want != self.keys.len() {
            self.keys = vec![Self::EMPTY; want];
            self.vals = vec![(0, 0); want];
            self.mask = want - 1;
        } else {
            self.keys.fill(Self::EMPTY);
        }
    }

    /// Returns the stored partner for `key` (and forgets it as matched), or stores this one.
    fn take_or_put(&mut self, key: u64, cell: u32, face: u8) -> Option<(u32, u8)> {
        let mut h = (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40) as usize & self.mask;
        loop {
            let k = self.keys[h];
            if k == Self::EMPTY {
                self.keys[h] = key;
                self.vals[h] = (cell, face);
                return None;
            }
            if k == key {
                // Tombstone that never matches a real key (keys have hi < lo impossible).
                self.keys[h] = u64::MAX - 1;
                return Some(self.vals[h]);
            }
            h = (h + 1) & self.mask;
        }
    }
}

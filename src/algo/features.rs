//! Local shape features: normals (Open3D hybrid-search semantics), curvature (λmin/Σλ), eigenvalue
//! features, normal orientation (viewpoint, direction, MST-consistent).
//!
//! Covariances are population covariances computed around the neighbourhood mean (two passes),
//! not Open3D's raw cumulants E[ppᵀ] − E[p]E[p]ᵀ, which cancel catastrophically at UTM scale
//! (Open3D reports negative curvatures on samp11). Non-finite points get NaN normals and features.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use nalgebra::{Matrix3, SymmetricEigen};
use serde::{Deserialize, Serialize};

use super::spatial::{KdIndex, SlotNeighbor, is_finite3};
use super::{AlgoError, Progress};

/// Eigen-decomposition of the population covariance of `points`: eigenvalues ascending and the
/// matching unit eigenvectors. `None` for an empty input.
pub fn covariance_eigen(
    points: impl Iterator<Item = [f64; 3]> + Clone,
) -> Option<([f64; 3], [[f64; 3]; 3])> {
    let (mut n, mut m) = (0usize, [0.0f64; 3]);
    for p in points.clone() {
        n += 1;
        m = [m[0] + p[0], m[1] + p[1], m[2] + p[2]];
    }
    if n == 0 {
        return None;
    }
    let nf = n as f64;
    let m = [m[0] / nf, m[1] / nf, m[2] / nf];
    let mut c = [0.0f64; 6];
    for p in points {
        add_outer(&mut c, [p[0] - m[0], p[1] - m[1], p[2] - m[2]]);
    }
    let c = c.map(|v| v / nf);
    Some(sym_eigen(c))
}

/// Adds d·dᵀ to a symmetric 3×3 held as [xx, xy, xz, yy, yz, zz].
#[inline]
pub fn add_outer(c: &mut [f64; 6], d: [f64; 3]) {
    c[0] += d[0] * d[0];
    c[1] += d[0] * d[1];
    c[2] += d[0] * d[2];
    c[3] += d[1] * d[1];
    c[4] += d[1] * d[2];
    c[5] += d[2] * d[2];
}

/// Eigen-decomposition of a symmetric 3×3 given as [xx, xy, xz, yy, yz, zz], sorted ascending
/// (nalgebra's `SymmetricEigen` leaves them unsorted).
fn sym_eigen(c: [f64; 6]) -> ([f64; 3], [[f64; 3]; 3]) {
    let m = Matrix3::new(c[0], c[1], c[2], c[1], c[3], c[4], c[2], c[4], c[5]);
    let e = SymmetricEigen::new(m);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| e.eigenvalues[a].total_cmp(&e.eigenvalues[b]));
    let vals = order.map(|k| e.eigenvalues[k]);
    let vecs = order.map(|k| {
        let v = e.eigenvectors.column(k);
        [v[0], v[1], v[2]]
    });
    (vals, vecs)
}

/// Total-least-squares plane through `points`: [a, b, c, d] with unit normal (the smallest
/// eigenvector) through the centroid. `None` for fewer than 3 points or a non-finite result.
pub fn lstsq_plane(points: impl Iterator<Item = [f64; 3]> + Clone) -> Option<[f64; 4]> {
    let n = points.clone().count();
    if n < 3 {
        return None;
    }
    let mut m = [0.0; 3];
    for p in points.clone() {
        m = [m[0] + p[0], m[1] + p[1], m[2] + p[2]];
    }
    let m = m.map(|v| v / n as f64);
    let (_, vecs) = covariance_eigen(points)?;
    plane_through(m, vecs[0])
}

/// The plane [a, b, c, d] of population covariance `cov` ([xx, xy, xz, yy, yz, zz]) about
/// `mean`: the smallest eigenvector through the mean. `None` if not finite.
pub fn plane_from_covariance(mean: [f64; 3], cov: [f64; 6]) -> Option<[f64; 4]> {
    plane_through(mean, sym_eigen(cov).1[0])
}

fn plane_through(m: [f64; 3], nv: [f64; 3]) -> Option<[f64; 4]> {
    let d = -(nv[0] * m[0] + nv[1] * m[1] + nv[2] * m[2]);
    let out = [nv[0], nv[1], nv[2], d];
    out.iter().all(|v| v.is_finite()).then_some(out)
}

/// Neighbourhood search: Open3D's hybrid (kNN truncated at d < radius) when `radius` is set,
/// plain kNN otherwise. The point itself is one of the neighbours.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct SearchParams {
    pub radius: Option<f64>,
    pub max_nn: usize,
}

impl Default for SearchParams {
    fn default() -> Self {
        SearchParams {
            radius: None,
            max_nn: 30,
        }
    }
}

impl SearchParams {
    pub(crate) fn validate(&self) -> Result<(), AlgoError> {
        if self.max_nn == 0 {
            return Err(AlgoError::InvalidInput("maxNn must be >= 1, got 0".into()));
        }
        if let Some(r) = self.radius
            && !(r.is_finite() && r > 0.0)
        {
            return Err(AlgoError::InvalidInput(format!(
                "radius must be > 0, got {r}"
            )));
        }
        Ok(())
    }
}

/// The local covariance of one point's neighbourhood.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalShape {
    /// Unit eigenvector of the smallest eigenvalue; (0, 0, 1) below 3 neighbours (Open3D); NaN for
    /// a non-finite point.
    pub normal: [f64; 3],
    /// Covariance eigenvalues ascending; [1, 1, 1] below 3 neighbours (Open3D's identity covariance).
    pub eigenvalues: [f64; 3],
    /// Neighbourhood size, the point itself included.
    pub neighbors: u32,
}

const NAN3: [f64; 3] = [f64::NAN; 3];

impl LocalShape {
    /// Surface variation λmin / Σλ (the seed's curvature). 0 when all eigenvalues are 0 (duplicates).
    pub fn curvature(&self) -> f64 {
        let [l0, l1, l2] = self.eigenvalues;
        let s = l0 + l1 + l2;
        if s > 0.0 {
            l0 / s
        } else if s == 0.0 {
            0.0
        } else {
            f64::NAN
        }
    }
}

/// Covariance, normal and eigenvalues of every point's neighbourhood, in parallel.
pub fn local_shapes(
    positions: &[[f64; 3]],
    search: SearchParams,
    progress: &dyn Progress,
) -> Result<Vec<LocalShape>, AlgoError> {
    let missing = LocalShape {
        normal: NAN3,
        eigenvalues: NAN3,
        neighbors: 0,
    };
    // Without the k-th distances, which only a tile needs: the whole cloud's results are held once.
    canonical(positions, search, None, missing, |s, _| s, progress)
}

/// [`local_shapes`] with each point's rank (`None`: its index), and each point's k-th neighbour
/// distance (infinite when fewer than `maxNn` were found; NaN for a non-finite point).
///
/// The neighbourhood is canonical: the `maxNn` nearest by (distance, rank), summed in that order.
/// A tile of a larger cloud ranks its points by their index in the whole cloud, and so computes
/// the whole cloud's sums bit for bit whenever every point within the k-th distance is in the tile
/// (the kd-tree alone would break ties at the k-th distance, and order equal distances, by its own
/// slots, which depend on what else is indexed).
pub fn local_shapes_ranked(
    positions: &[[f64; 3]],
    search: SearchParams,
    ranks: Option<&[u64]>,
    progress: &dyn Progress,
) -> Result<(Vec<LocalShape>, Vec<f64>), AlgoError> {
    let missing = (
        LocalShape {
            normal: NAN3,
            eigenvalues: NAN3,
            neighbors: 0,
        },
        f64::NAN,
    );
    let both = canonical(positions, search, ranks, missing, |s, d| (s, d), progress)?;
    Ok(both.into_iter().unzip())
}

/// Every point's canonical neighbourhood shape and k-th distance, as `keep(shape, kth)`, by input
/// index (`missing` for a non-finite point).
fn canonical<T: Clone + Send>(
    positions: &[[f64; 3]],
    search: SearchParams,
    ranks: Option<&[u64]>,
    missing: T,
    keep: impl Fn(LocalShape, f64) -> T + Sync,
    progress: &dyn Progress,
) -> Result<Vec<T>, AlgoError> {
    search.validate()?;
    if ranks.is_some_and(|r| r.len() != positions.len()) {
        return Err(AlgoError::InvalidInput(
            "internal: one rank per point is needed".into(),
        ));
    }
    let index = KdIndex::new(positions)?;
    let pts = index.points();
    let ids = index.slot_ids();
    let rank = |slot: u32| {
        let i = ids[slot as usize] as usize;
        ranks.map_or(i as u64, |r| r[i])
    };
    let k = search.max_nn;
    // Hybrid search = the maxNn nearest among the points with d < radius: the radius bounds the
    // kNN search from the start. One neighbour more than needed shows a tie at the k-th distance.
    let bound2 = search.radius.map(|r| r * r);
    let by_slot = index.par_knn_slots(
        k.saturating_add(1),
        bound2,
        progress,
        "features: covariances",
        |s, nb| {
            // The tree gives the neighbours by distance; only equal distances need the ranks.
            if !nb.windows(2).any(|w| w[0].dist2 == w[1].dist2) {
                let nb = &nb[..nb.len().min(k)];
                let (shape, kth) = shape_of(nb.iter().map(|n| pts[n.slot as usize]), nb, k);
                return keep(shape, kth);
            }
            let mut chosen: Vec<SlotNeighbor> = if nb.len() > k && nb[k].dist2 == nb[k - 1].dist2 {
                // Every point at the k-th distance competes for the last places, by rank.
                let kth = nb[k - 1].dist2;
                let mut all = Vec::with_capacity(nb.len() + 8);
                index.radius_visit_slots(&pts[s], kth.next_up(), |slot, dist2| {
                    all.push(SlotNeighbor { slot, dist2 });
                });
                all
            } else {
                nb.to_vec()
            };
            chosen.sort_unstable_by(|a, b| {
                a.dist2
                    .total_cmp(&b.dist2)
                    .then(rank(a.slot).cmp(&rank(b.slot)))
            });
            chosen.truncate(k);
            let (shape, kth) = shape_of(chosen.iter().map(|n| pts[n.slot as usize]), &chosen, k);
            keep(shape, kth)
        },
    )?;
    Ok(index.slots_to_original(by_slot, positions.len(), missing))
}

/// The shape of one canonical neighbourhood `nb` (its points `points`, in order) and its k-th
/// distance (infinite when it has fewer than `k`).
fn shape_of(
    points: impl Iterator<Item = [f64; 3]> + Clone,
    nb: &[SlotNeighbor],
    k: usize,
) -> (LocalShape, f64) {
    let kth = if nb.len() == k {
        nb[k - 1].dist2.sqrt()
    } else {
        f64::INFINITY
    };
    let n = nb.len() as u32;
    let identity = LocalShape {
        normal: [0.0, 0.0, 1.0],
        eigenvalues: [1.0; 3],
        neighbors: n,
    };
    if nb.len() < 3 {
        return (identity, kth);
    }
    let shape = match covariance_eigen(points) {
        Some((vals, vecs)) => LocalShape {
            normal: vecs[0],
            eigenvalues: vals,
            neighbors: n,
        },
        None => identity,
    };
    (shape, kth)
}

/// How to choose the sign of each normal. Also the `features` job's `orient` param: its schema
/// (a description of the type, no I/O) is derived here so there is one enum, not a copy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, utoipa::ToSchema)]
#[schema(as = NormalOrient)]
#[serde(rename_all = "camelCase")]
pub enum Orient {
    /// Whatever the eigen-solver returns (Open3D without prior normals: arbitrary).
    #[default]
    None,
    /// n · (viewpoint − p) ≥ 0 (Open3D `orient_normals_towards_camera_location`).
    Viewpoint,
    /// n · direction ≥ 0 (Open3D `orient_normals_to_align_with_direction`).
    Direction,
    /// Propagated along a minimum spanning tree of the kNN graph (Hoppe et al. 1992).
    Consistent,
}

/// Parameters of [`normals`].
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct NormalParams {
    #[serde(flatten)]
    pub search: SearchParams,
    pub orient: Orient,
    pub viewpoint: [f64; 3],
    pub direction: [f64; 3],
    /// k of the kNN graph for `consistent`.
    pub consistent_k: usize,
}

impl Default for NormalParams {
    fn default() -> Self {
        NormalParams {
            search: SearchParams::default(),
            orient: Orient::None,
            viewpoint: [0.0; 3],
            direction: [0.0, 0.0, 1.0],
            consistent_k: 10,
        }
    }
}

/// Normals and curvature (λmin/Σλ) per point, oriented as asked.
pub fn normals(
    positions: &[[f64; 3]],
    params: NormalParams,
    progress: &dyn Progress,
) -> Result<(Vec<[f64; 3]>, Vec<f64>), AlgoError> {
    let shapes = local_shapes(positions, params.search, progress)?;
    let curv: Vec<f64> = shapes.iter().map(LocalShape::curvature).collect();
    let mut n: Vec<[f64; 3]> = shapes.iter().map(|s| s.normal).collect();
    orient_normals(positions, &mut n, &params, progress)?;
    Ok((n, curv))
}

/// Flips normals as `params.orient` asks (the search fields of `params` are not used).
pub fn orient_normals(
    positions: &[[f64; 3]],
    n: &mut [[f64; 3]],
    params: &NormalParams,
    progress: &dyn Progress,
) -> Result<(), AlgoError> {
    match params.orient {
        Orient::None => {}
        Orient::Viewpoint => orient_towards(positions, n, params.viewpoint),
        Orient::Direction => orient_along(n, params.direction),
        Orient::Consistent => orient_consistent(positions, n, params.consistent_k, progress)?,
    }
    Ok(())
}

#[inline]
pub(crate) fn dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
pub(crate) fn cross(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Flips normals so that n · (viewpoint − p) ≥ 0.
pub fn orient_towards(positions: &[[f64; 3]], normals: &mut [[f64; 3]], viewpoint: [f64; 3]) {
    for (n, p) in normals.iter_mut().zip(positions) {
        let v = [
            viewpoint[0] - p[0],
            viewpoint[1] - p[1],
            viewpoint[2] - p[2],
        ];
        if dot(n, &v) < 0.0 {
            *n = n.map(|c| -c);
        }
    }
}

/// Flips normals so that n · direction ≥ 0.
pub fn orient_along(normals: &mut [[f64; 3]], direction: [f64; 3]) {
    for n in normals.iter_mut() {
        if dot(n, &direction) < 0.0 {
            *n = n.map(|c| -c);
        }
    }
}

/// Consistent orientation: Prim's MST over the symmetric kNN graph with weight 1 − |nᵢ·nⱼ|, one tree
/// per connected component, rooted at its highest point (normal turned to +z), each child flipped to
/// agree with its parent. Neighbourhoods are re-queried on demand; O(n·k) heap in the worst case.
pub fn orient_consistent(
    positions: &[[f64; 3]],
    normals: &mut [[f64; 3]],
    k: usize,
    progress: &dyn Progress,
) -> Result<(), AlgoError> {
    let n = positions.len();
    if normals.len() != n {
        return Err(AlgoError::InvalidInput(
            "one normal per point is required".into(),
        ));
    }
    let k = k.max(2);
    let index = KdIndex::new(positions)?;
    let okv: Vec<bool> = (0..n)
        .map(|i| is_finite3(&positions[i]) && is_finite3(&normals[i]))
        .collect();
    let ok = |i: usize| okv[i];
    let mut done = vec![false; n];
    let mut roots: Vec<usize> = (0..n).filter(|&i| ok(i)).collect();
    // Highest first, so each component is rooted at its highest point.
    roots.sort_by(|&a, &b| positions[b][2].total_cmp(&positions[a][2]).then(a.cmp(&b)));
    let mut heap: BinaryHeap<Reverse<(u64, usize, usize)>> = BinaryHeap::new();
    let mut nb = Vec::new();
    let mut popped = 0usize;
    for &root in &roots {
        if done[root] {
            continue;
        }
        if normals[root][2] < 0.0 {
            normals[root] = normals[root].map(|c| -c);
        }
        heap.push(Reverse((0, root, root)));
        while let Some(Reverse((_, v, parent))) = heap.pop() {
            if done[v] {
                continue;
            }
            done[v] = true;
            popped += 1;
            if popped.is_multiple_of(4096) {
                progress.check()?;
                progress.report(
                    popped as f64 / roots.len() as f64,
                    "features: orienting normals",
                );
            }
            if v != parent && dot(&normals[v], &normals[parent]) < 0.0 {
                normals[v] = normals[v].map(|c| -c);
            }
            index.knn(&positions[v], k, &mut nb);
            for m in nb.iter() {
                let j = m.index;
                if !done[j] && ok(j) {
                    let w = 1.0 - dot(&normals[v], &normals[j]).abs();
                    // Non-negative floats order like their bit patterns.
                    heap.push(Reverse((w.max(0.0).to_bits(), j, v)));
                }
            }
        }
    }
    Ok(())
}

/// Eigenvalue features of one neighbourhood (Weinmann et al.), from λ1 ≥ λ2 ≥ λ3.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EigenFeatures {
    pub linearity: f64,
    pub planarity: f64,
    pub sphericity: f64,
    pub omnivariance: f64,
    pub anisotropy: f64,
    pub eigenentropy: f64,
    /// 1 − |n_z|.
    pub verticality: f64,
}

/// Eigen features: linearity (λ1−λ2)/λ1, planarity (λ2−λ3)/λ1, sphericity λ3/λ1, anisotropy
/// (λ1−λ3)/λ1, omnivariance ∛(e1e2e3) and eigenentropy −Σ eᵢ ln eᵢ with eᵢ = λᵢ/Σλ. Negative
/// round-off eigenvalues are clamped to 0; all-zero eigenvalues (duplicates) give all zeros
/// except verticality. NaN for a non-finite point.
pub fn eigen_features(shape: &LocalShape) -> EigenFeatures {
    let [a, b, c] = shape.eigenvalues;
    if !(a.is_finite() && b.is_finite() && c.is_finite()) {
        let x = f64::NAN;
        return EigenFeatures {
            linearity: x,
            planarity: x,
            sphericity: x,
            omnivariance: x,
            anisotropy: x,
            eigenentropy: x,
            verticality: x,
        };
    }
    let (l3, l2, l1) = (a.max(0.0), b.max(0.0), c.max(0.0));
    let verticality = 1.0 - shape.normal[2].abs();
    let s = l1 + l2 + l3;
    if l1 <= 0.0 || s <= 0.0 {
        return EigenFeatures {
            verticality,
            ..EigenFeatures::default()
        };
    }
    let e = [l1 / s, l2 / s, l3 / s];
    EigenFeatures {
        linearity: (l1 - l2) / l1,
        planarity: (l2 - l3) / l1,
        sphericity: l3 / l1,
        omnivariance: (e[0] * e[1] * e[2]).cbrt(),
        anisotropy: (l1 - l3) / l1,
        eigenentropy: -e
            .iter()
            .filter(|&&x| x > 0.0)
            .map(|&x| x * x.ln())
            .sum::<f64>(),
        verticality,
    }
}

/// Parameters of [`edges`].
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct EdgeParams {
    /// A point is on a boundary when the largest angular gap between its neighbours, projected on
    /// the tangent plane, exceeds this (PCL `BoundaryEstimation`'s default π/2).
    pub edge_angle_deg: f64,
    /// A point is on a sharp feature when its curvature λmin/Σλ exceeds this.
    pub curvature_threshold: f64,
}

impl Default for EdgeParams {
    fn default() -> Self {
        EdgeParams {
            edge_angle_deg: 90.0,
            curvature_threshold: 0.05,
        }
    }
}

/// Eigen's `unitOrthogonal` (PCL's u axis of the tangent plane).
pub(crate) fn unit_orthogonal(n: &[f64; 3]) -> [f64; 3] {
    let v = if n[0].abs() > n[2].abs() || n[1].abs() > n[2].abs() {
        [-n[1], n[0], 0.0]
    } else {
        [0.0, -n[2], n[1]]
    };
    let l = dot(&v, &v).sqrt();
    v.map(|c| c / l)
}

/// PCL `BoundaryEstimation::isBoundaryPoint`: the largest gap between the sorted tangent-plane
/// angles of the neighbours (`nb`, positions; coincident points skipped), wrap-around included.
/// 0 with no usable neighbour.
pub fn max_angular_gap(q: &[f64; 3], normal: &[f64; 3], nb: &[[f64; 3]]) -> f64 {
    let u = unit_orthogonal(normal);
    let v = cross(normal, &u);
    let mut angles: Vec<f64> = nb
        .iter()
        .filter_map(|p| {
            let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
            (d != [0.0; 3]).then(|| dot(&v, &d).atan2(dot(&u, &d)))
        })
        .collect();
    if angles.is_empty() {
        return 0.0;
    }
    angles.sort_by(f64::total_cmp);
    let mut gap = 0.0f64;
    for w in angles.windows(2) {
        gap = gap.max(w[1] - w[0]);
    }
    let last = angles[angles.len() - 1];
    gap.max(2.0 * std::f64::consts::PI - last + angles[0])
}

/// Edge flags: a point is an edge when its curvature exceeds `curvatureThreshold` or when the
/// largest angular gap among its neighbours (same search as `shapes`) exceeds `edgeAngleDeg`.
/// Points with fewer than 3 neighbours (their normal is undefined) and non-finite points are not
/// edges. `shapes` must come from [`local_shapes`] with the same `search`.
pub fn edges(
    positions: &[[f64; 3]],
    shapes: &[LocalShape],
    search: SearchParams,
    params: EdgeParams,
    progress: &dyn Progress,
) -> Result<Vec<bool>, AlgoError> {
    search.validate()?;
    if shapes.len() != positions.len() {
        return Err(AlgoError::InvalidInput(
            "one local shape per point is required".into(),
        ));
    }
    if !params.edge_angle_deg.is_finite() || !params.curvature_threshold.is_finite() {
        return Err(AlgoError::InvalidInput(
            "edgeAngleDeg and curvatureThreshold must be finite".into(),
        ));
    }
    let thr = params.edge_angle_deg.to_radians();
    let index = KdIndex::new(positions)?;
    let pts = index.points();
    let ids = index.slot_ids();
    let bound2 = search.radius.map(|r| r * r);
    thread_local! { static NB: std::cell::RefCell<(Vec<SlotNeighbor>, Vec<[f64; 3]>)> = const { std::cell::RefCell::new((Vec::new(), Vec::new())) }; }
    index.par_map_slots(
        positions.len(),
        false,
        progress,
        "features: edges",
        |s, p| {
            let shape = &shapes[ids[s] as usize];
            if shape.neighbors < 3 {
                return false;
            }
            if shape.curvature() > params.curvature_threshold {
                return true;
            }
            NB.with(|b| {
                let (slots, nb) = &mut *b.borrow_mut();
                index.knn_slots(p, search.max_nn, bound2, slots);
                nb.clear();
                nb.extend(slots.iter().map(|n| pts[n.slot as usize]));
                max_angular_gap(p, &shape.normal, nb) > thr
            })
        },
    )
}

/// Every pair (i, j), i < j, of finite points with d < radius, by original index, ascending: the
/// radius-neighbour line set.
pub fn radius_pairs(
    positions: &[[f64; 3]],
    radius: f64,
    progress: &dyn Progress,
) -> Result<Vec<[u32; 2]>, AlgoError> {
    if !(radius.is_finite() && radius > 0.0) {
        return Err(AlgoError::InvalidInput(format!(
            "radius must be > 0, got {radius}"
        )));
    }
    let index = KdIndex::new(positions)?;
    let per_point: Vec<Vec<u32>> =
        super::spatial::par_map_indexed(positions.len(), progress, "features: line set", |i| {
            let p = &positions[i];
            let mut js = Vec::new();
            if is_finite3(p) {
                index.radius_visit(p, radius, |j, _| {
                    if j > i {
                        js.push(j as u32);
                    }
                });
                js.sort_unstable();
            }
            js
        })?;
    let mut out = Vec::with_capacity(per_point.iter().map(Vec::len).sum());
    for (i, js) in per_point.into_iter().enumerate() {
        out.extend(js.into_iter().map(|j| [i as u32, j]));
    }
    Ok(out)
}

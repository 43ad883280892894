//! Segmentation into i32 labels (−1 = noise/unassigned): DBSCAN (Open3D-exact partition), RANSAC
//! planes, PCL Euclidean clusters, PCL region growing and voxel connected components.
//!
//! Non-finite points always get label −1. Neighbourhoods are re-queried instead of stored, so extra
//! memory is O(n) (Open3D's DBSCAN stores all of them: its issue #1600).

use std::sync::atomic::{AtomicU32, AtomicUsize, Ordering};

use rayon::prelude::*;
use serde::Deserialize;

use super::cellgrid::{CellGrid, tight_box};
use super::downsample::voxel_groups;
use super::features::{add_outer, lstsq_plane, plane_from_covariance};
use super::spatial::{
    KdIndex, Neighbor, SplitMix64, box_box_min2, box_max2, box_min2, dist2, is_finite3,
    par_map_indexed,
};
use super::{AlgoError, Progress};

/// Lock-free union-find whose roots are always the smallest index of their set: links go from the
/// larger root to the smaller, so parents only decrease and concurrent unions cannot form cycles.
/// The final partition does not depend on the order of the unions, hence on the thread count.
struct MinUnionFind {
    parent: Vec<AtomicU32>,
}

impl MinUnionFind {
    fn new(n: usize) -> Self {
        MinUnionFind {
            parent: (0..n as u32).map(AtomicU32::new).collect(),
        }
    }

    fn find(&self, mut x: u32) -> u32 {
        loop {
            let p = self.parent[x as usize].load(Ordering::Relaxed);
            if p == x {
                return x;
            }
            let g = self.parent[p as usize].load(Ordering::Relaxed);
            if g != p {
                // Path halving; losing the race is harmless (someone else moved it closer to the root).
                let _ = self.parent[x as usize].compare_exchange_weak(
                    p,
                    g,
                    Ordering::Relaxed,
                    Ordering::Relaxed,
                );
            }
            x = g;
        }
    }

    fn union(&self, a: u32, b: u32) {
        loop {
            let (ra, rb) = (self.find(a), self.find(b));
            if ra == rb {
                return;
            }
            let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
            if self.parent[hi as usize]
                .compare_exchange(hi, lo, Ordering::AcqRel, Ordering::Relaxed)
                .is_ok()
            {
                return;
            }
        }
    }
}

fn check_len(n: usize) -> Result<(), AlgoError> {
    if n >= u32::MAX as usize {
        return Err(AlgoError::InvalidInput(format!("too many points: {n}")));
    }
    Ok(())
}

/// Parameters of [`dbscan`].
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct DbscanParams {
    pub eps: f64,
    /// Minimum neighbourhood size of a core point, the point itself included.
    pub min_points: usize,
}

impl Default for DbscanParams {
    fn default() -> Self {
        DbscanParams {
            eps: 0.05,
            min_points: 10,
        }
    }
}

/// DBSCAN with Open3D's semantics (strict d < eps; minPoints counts the point itself).
/// Clusters are numbered 0.. in order of their first core point by input index; a border point
/// reachable from several clusters joins the lowest-numbered one, which is what Open3D's sequential
/// expansion does. Both depend only on the core flags and the core–core components, so any
/// order of computing them gives Open3D's labels exactly.
///
/// Runs on a grid of cells of side eps/√3 ([`CellGrid`]). A cell whose box diagonal is below eps
/// ("tight": all its points are pairwise neighbours) with ≥ minPoints points is all core without a
/// distance; other points count their neighbours up to minPoints. Core points of a tight cell are
/// one set of a union-find; two cells are joined as soon as ANY pair of their core points is within
/// eps, and not tested at all once they are in one set. A border point takes the lowest cluster
/// number among the cells holding a core point within eps. No neighbourhood is stored.
pub fn dbscan(
    positions: &[[f64; 3]],
    params: DbscanParams,
    progress: &dyn Progress,
) -> Result<Vec<i32>, AlgoError> {
    Ok(dbscan_with(positions, params, false, progress)?.labels)
}

/// What a tile of a larger cloud needs of DBSCAN to be merged into the whole cloud's labels (see
/// `jobs::tiled`): the whole result, each point's cluster when it is core, and for every other
/// point each cluster that has a core point within eps (a border point's label is the
/// lowest-numbered of them once the tiles' clusters are joined and renumbered).
#[derive(Debug, Clone, PartialEq)]
pub struct DbscanParts {
    /// [`dbscan`]'s labels.
    pub labels: Vec<i32>,
    /// The cluster of each core point, −1 for every other point.
    pub core_labels: Vec<i32>,
    /// (point, cluster) for each point that is not core and each cluster with a core point within
    /// eps of it, by point then cluster.
    pub border: Vec<(u32, i32)>,
}

/// [`dbscan`], with the parts a tiled run merges.
pub fn dbscan_parts(
    positions: &[[f64; 3]],
    params: DbscanParams,
    progress: &dyn Progress,
) -> Result<DbscanParts, AlgoError> {
    dbscan_with(positions, params, true, progress)
}

/// Points in cell `c`.
fn cell_size(grid: &CellGrid, c: usize) -> usize {
    let (lo, hi) = grid.cell_range(c);
    hi - lo
}

/// The tight box of each cell's core points. Most cells are all core or have no core point, so a
/// cell names its box (`SAME`: the cell's own box; 0: the empty box) and only the others store
/// one: at eps 0.1 on a street scan there are about 0.8 cells per point, and a box per cell (48 B)
/// was most of DBSCAN's memory.
struct CoreBoxes {
    which: Vec<u32>,
    boxes: Vec<[[f64; 3]; 2]>,
}

impl CoreBoxes {
    const SAME: u32 = u32::MAX;

    /// The core points come first in every cell: cell c's are the first `ncore[c]` of its slots.
    fn new(grid: &CellGrid, ncore: &[u32]) -> CoreBoxes {
        let pts = grid.points();
        let mut boxes = vec![tight_box(&[])];
        let which = (0..grid.cell_count())
            .map(|c| {
                let (lo, hi) = grid.cell_range(c);
                match ncore[c] as usize {
                    0 => 0,
                    k if k == hi - lo => Self::SAME,
                    k => {
                        boxes.push(tight_box(&pts[lo..lo + k]));
                        (boxes.len() - 1) as u32
                    }
                }
            })
            .collect();
        CoreBoxes { which, boxes }
    }

    fn of<'a>(&'a self, grid: &'a CellGrid, c: usize) -> &'a [[f64; 3]; 2] {
        match self.which[c] {
            Self::SAME => grid.cell_box(c),
            i => &self.boxes[i as usize],
        }
    }
}

fn dbscan_with(
    positions: &[[f64; 3]],
    params: DbscanParams,
    parts: bool,
    progress: &dyn Progress,
) -> Result<DbscanParts, AlgoError> {
    let DbscanParams { eps, min_points } = params;
    if !(eps.is_finite() && eps > 0.0) {
        return Err(AlgoError::InvalidInput(format!(
            "eps must be > 0, got {eps}"
        )));
    }
    check_len(positions.len())?;
    let n = positions.len();
    let r2 = eps * eps;
    let mut grid = CellGrid::new(positions, eps)?;
    let cells = grid.cell_count();
    // The box bound is exact for f64 `dist2` (monotone rounding), so "tight" is a proof.
    let tight: Vec<bool> = (0..cells)
        .map(|c| {
            let b = grid.cell_box(c);
            dist2(&b[0], &b[1]) < r2
        })
        .collect();
    let all_core = |c: usize| tight[c] && cell_size(&grid, c) >= min_points;
    let core: Vec<bool> = {
        let pts = grid.points();
        let g = &grid;
        grid.par_map_cells(
            progress,
            "dbscan: core points",
            |c| !all_core(c),
            |_, _| true,
            |c, near, out| {
                let (lo, hi) = g.cell_range(c);
                if all_core(c) {
                    out.extend((lo..hi).map(|_| true));
                    return;
                }
                out.extend(pts[lo..hi].iter().map(|q| {
                    let mut k = 0;
                    for &b in near {
                        if k >= min_points {
                            break;
                        }
                        let (blo, bhi) = g.cell_range(b as usize);
                        let bb = g.cell_box(b as usize);
                        if box_min2(q, bb) >= r2 {
                            continue;
                        }
                        if box_max2(q, bb) < r2 {
                            k += bhi - blo;
                            continue;
                        }
                        k += pts[blo..bhi].iter().filter(|p| dist2(q, p) < r2).count();
                    }
                    k >= min_points
                }));
            },
        )?
    };
    // From here on the core points come first in every cell: cell c's are `lo..lo + ncore[c]`.
    let ncore = grid.flagged_first(&core);
    drop(core);
    let pts = grid.points();
    let m = pts.len();
    let cores = |c: usize| {
        let lo = grid.cell_range(c).0;
        lo..lo + ncore[c] as usize
    };
    let core_box = CoreBoxes::new(&grid, &ncore);
    let core_box = |c: usize| core_box.of(&grid, c);
    // Union-find over slots, with each tight cell's core points already one set.
    let parent: Vec<AtomicU32> = (0..cells)
        .into_par_iter()
        .flat_map_iter(|c| {
            let (lo, hi) = grid.cell_range(c);
            let split = lo + ncore[c] as usize;
            let whole = tight[c];
            (lo..hi).map(move |s| AtomicU32::new(if whole && s < split { lo } else { s } as u32))
        })
        .collect();
    let uf = MinUnionFind { parent };
    // Whether some core point of cell a is within eps of some core point of cell b.
    let any_pair = |a: usize, b: usize| {
        let bb = core_box(b);
        pts[cores(a)].iter().any(|q| {
            box_min2(q, bb) < r2
                && (box_max2(q, bb) < r2 || pts[cores(b)].iter().any(|p| dist2(q, p) < r2))
        })
    };
    // Each cell pair is linked from its larger cell only.
    grid.par_map_cells(
        progress,
        "dbscan: clusters",
        |c| ncore[c] > 0,
        |c, b| b < c && ncore[b] > 0,
        |c, near, _out: &mut Vec<()>| {
            if ncore[c] == 0 {
                return;
            }
            if !tight[c] {
                for s in cores(c) {
                    for t in cores(c).start..s {
                        if dist2(&pts[s], &pts[t]) < r2 {
                            uf.union(s as u32, t as u32);
                        }
                    }
                }
            }
            let rep = cores(c).start as u32;
            for &b in near {
                let b = b as usize;
                if b >= c || ncore[b] == 0 || box_box_min2(core_box(c), core_box(b)) >= r2 {
                    continue;
                }
                if tight[c] && tight[b] {
                    let other = cores(b).start as u32;
                    if uf.find(rep) != uf.find(other) && any_pair(c, b) {
                        uf.union(rep, other);
                    }
                    continue;
                }
                for s in cores(c) {
                    for t in cores(b) {
                        if dist2(&pts[s], &pts[t]) < r2 {
                            uf.union(s as u32, t as u32);
                        }
                    }
                }
            }
        },
    )?;
    progress.check()?;
    // Clusters are numbered in order of their first core point by INPUT index: per set root, the
    // smallest input index, then the roots sorted by it.
    let ids = grid.slot_ids();
    let mut first = vec![u32::MAX; m];
    for c in 0..cells {
        if tight[c] && ncore[c] > 0 {
            let r = uf.find(cores(c).start as u32) as usize;
            let i = ids[cores(c)].iter().copied().min().unwrap_or(u32::MAX);
            first[r] = first[r].min(i);
            continue;
        }
        for s in cores(c) {
            let r = uf.find(s as u32) as usize;
            first[r] = first[r].min(ids[s]);
        }
    }
    let mut roots: Vec<(u32, u32)> = first
        .iter()
        .enumerate()
        .filter(|x| *x.1 != u32::MAX)
        .map(|(r, &i)| (i, r as u32))
        .collect();
    roots.par_sort_unstable();
    for (l, &(_, r)) in roots.iter().enumerate() {
        first[r as usize] = l as u32;
    }
    drop(roots);
    let core_label: Vec<i32> = (0..m)
        .into_par_iter()
        .map(|s| first[uf.find(s as u32) as usize] as i32)
        .collect();
    drop(first);
    // Per cell, the lowest cluster number among its core points (i32::MAX: none).
    let cell_min: Vec<i32> = (0..cells)
        .into_par_iter()
        .map(|c| cores(c).map(|s| core_label[s]).min().unwrap_or(i32::MAX))
        .collect();
    let labels: Vec<i32> = grid.par_map_cells(
        progress,
        "dbscan: border points",
        |c| cell_size(&grid, c) > ncore[c] as usize,
        |_, b| ncore[b] > 0,
        |c, near, out| {
            let (lo, hi) = grid.cell_range(c);
            let split = lo + ncore[c] as usize;
            out.extend_from_slice(&core_label[lo..split]);
            out.extend(pts[split..hi].iter().map(|q| {
                let mut best = i32::MAX;
                for &b in near {
                    let b = b as usize;
                    if cell_min[b] >= best || box_min2(q, core_box(b)) >= r2 {
                        continue;
                    }
                    if box_max2(q, core_box(b)) < r2 {
                        best = cell_min[b];
                        continue;
                    }
                    for t in cores(b) {
                        if core_label[t] < best && dist2(q, &pts[t]) < r2 {
                            best = core_label[t];
                            if tight[b] {
                                break;
                            }
                        }
                    }
                }
                if best == i32::MAX { -1 } else { best }
            }));
        },
    )?;
    let mut out = DbscanParts {
        labels: grid.slots_to_original(labels, n, -1),
        core_labels: Vec::new(),
        border: Vec::new(),
    };
    if parts {
        // Every cluster near each non-core point, without the lowest-first pruning above.
        let sets: Vec<Vec<i32>> = grid.par_map_cells(
            progress,
            "dbscan: border clusters",
            |c| cell_size(&grid, c) > ncore[c] as usize,
            |_, b| ncore[b] > 0,
            |c, near, out| {
                let (lo, hi) = grid.cell_range(c);
                let split = lo + ncore[c] as usize;
                out.extend((lo..split).map(|_| Vec::new()));
                out.extend(pts[split..hi].iter().map(|q| {
                    let mut set = Vec::new();
                    for &b in near {
                        let b = b as usize;
                        if box_min2(q, core_box(b)) >= r2 {
                            continue;
                        }
                        set.extend(
                            cores(b)
                                .filter(|&t| dist2(q, &pts[t]) < r2)
                                .map(|t| core_label[t]),
                        );
                    }
                    set.sort_unstable();
                    set.dedup();
                    set
                }));
            },
        )?;
        for (i, set) in grid
            .slots_to_original(sets, n, Vec::new())
            .into_iter()
            .enumerate()
        {
            out.border.extend(set.into_iter().map(|c| (i as u32, c)));
        }
        out.core_labels = grid.slots_to_original(core_label, n, -1);
    }
    progress.report(1.0, "dbscan");
    Ok(out)
}

/// Parameters of [`segment_plane`] / [`segment_planes`].
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct PlaneParams {
    pub distance_threshold: f64,
    pub ransac_n: usize,
    pub num_iterations: usize,
    pub probability: f64,
    pub max_planes: usize,
    /// `segment_planes` stops at the first plane with fewer inliers than this.
    pub min_inliers: usize,
    pub seed: u64,
}

impl Default for PlaneParams {
    fn default() -> Self {
        PlaneParams {
            distance_threshold: 0.01,
            ransac_n: 3,
            num_iterations: 1000,
            probability: 0.999_999_99,
            max_planes: 1,
            min_inliers: 0,
            seed: 0,
        }
    }
}

/// A fitted plane: `model` = [a, b, c, d] with unit (a, b, c), `inliers` ascending input indices.
#[derive(Debug, Clone, PartialEq)]
pub struct Plane {
    pub model: [f64; 4],
    pub inliers: Vec<usize>,
    /// Root mean square of the inliers' distances to `model`.
    pub rmse: f64,
}

fn plane_from_points(pts: &[[f64; 3]]) -> Option<[f64; 4]> {
    if pts.len() == 3 {
        // Open3D's ComputeTrianglePlane.
        let (a, b, c) = (pts[0], pts[1], pts[2]);
        let e0 = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let e1 = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
        let n = [
            e0[1] * e1[2] - e0[2] * e1[1],
            e0[2] * e1[0] - e0[0] * e1[2],
            e0[0] * e1[1] - e0[1] * e1[0],
        ];
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        if !(len > 0.0 && len.is_finite()) {
            return None;
        }
        let n = [n[0] / len, n[1] / len, n[2] / len];
        Some([n[0], n[1], n[2], -(n[0] * a[0] + n[1] * a[1] + n[2] * a[2])])
    } else {
        lstsq_plane(pts.iter().copied())
    }
}

#[inline]
fn plane_dist(m: &[f64; 4], p: &[f64; 3]) -> f64 {
    (m[0] * p[0] + m[1] * p[1] + m[2] * p[2] + m[3]).abs()
}

/// RANSAC plane over the finite points among `candidates` (Open3D `segment_plane`): inlier iff
/// |n·p + d| < t; best = most inliers, ties by lower RMSE; adaptive stop once
/// `log(1 − probability) / log(1 − fitness^ransacN)` iterations are done. The samples are drawn
/// from `seed` up front and evaluated in iteration order, each in parallel over the points with
/// partial sums combined in chunk order, so the answer depends on the seed only (not on the
/// thread count).
/// The best sample is then refit by least squares on its inliers, and (beyond Open3D) refit again
/// on the refit plane's inliers for as long as that gains inliers; the returned inliers are those
/// the returned model was fitted to. `Ok(None)` if there are fewer than ransacN candidates or no
/// sample spans a plane.
pub fn segment_plane_among(
    positions: &[[f64; 3]],
    candidates: &[usize],
    params: PlaneParams,
    progress: &dyn Progress,
) -> Result<Option<Plane>, AlgoError> {
    let PlaneParams {
        distance_threshold: t,
        ransac_n,
        num_iterations,
        probability,
        seed,
        ..
    } = params;
    if !(t.is_finite() && t > 0.0) {
        return Err(AlgoError::InvalidInput(format!(
            "distanceThreshold must be > 0, got {t}"
        )));
    }
    if ransac_n < 3 {
        return Err(AlgoError::InvalidInput(format!(
            "ransacN must be >= 3, got {ransac_n}"
        )));
    }
    if !(0.0..=1.0).contains(&probability) {
        return Err(AlgoError::InvalidInput(format!(
            "probability must be in [0, 1], got {probability}"
        )));
    }
    let cand: Vec<usize> = candidates
        .par_iter()
        .copied()
        .filter(|&i| is_finite3(&positions[i]))
        .collect();
    if cand.len() < ransac_n {
        return Ok(None);
    }
    let mut rng = SplitMix64(seed);
    let samples: Vec<Vec<usize>> = (0..num_iterations)
        .map(|_| {
            let mut s: Vec<usize> = Vec::with_capacity(ransac_n);
            while s.len() < ransac_n {
                let c = cand[rng.below(cand.len())];
                if !s.contains(&c) {
                    s.push(c);
                }
            }
            s
        })
        .collect();
    // A hypothesis's inlier count and RMSE, or `None` as soon as it provably has fewer than
    // `need` inliers (more than n − need misses): such a sample can never become the best, so
    // abandoning it changes nothing. Where one plane dominates, a bad sample is dropped after
    // a small fraction of the points. Chunk partials are summed in chunk order (thread-count
    // independent).
    let evaluate = |m: &[f64; 4], need: usize| -> Option<(usize, f64)> {
        let max_miss = cand.len().saturating_sub(need);
        let missed = AtomicUsize::new(0);
        let parts: Vec<Option<(usize, f64)>> = cand
            .par_chunks(PLANE_CHUNK)
            .map(|ch| {
                if missed.load(Ordering::Relaxed) > max_miss {
                    return None;
                }
                let mut cnt = 0usize;
                let mut err = 0.0;
                for &i in ch {
                    let d = plane_dist(m, &positions[i]);
                    if d < t {
                        cnt += 1;
                        err += d * d;
                    }
                }
                let miss = ch.len() - cnt;
                (missed.fetch_add(miss, Ordering::Relaxed) + miss <= max_miss).then_some((cnt, err))
            })
            .collect();
        let (mut cnt, mut err) = (0, 0.0);
        for part in parts {
            let (c, e) = part?;
            cnt += c;
            err += e;
        }
        Some((
            cnt,
            if cnt > 0 {
                (err / cnt as f64).sqrt()
            } else {
                0.0
            },
        ))
    };
    let mut best: Option<([f64; 4], usize, f64)> = None;
    let mut break_at = num_iterations;
    let mut it = 0;
    // Iterations run in order, each parallel over the points, so every sample is measured
    // against the best count so far.
    while it < num_iterations.min(break_at) {
        if it % 16 == 0 {
            progress.check()?;
            progress.report(it as f64 / num_iterations as f64, "plane: ransac");
        }
        let pts: Vec<[f64; 3]> = samples[it].iter().map(|&i| positions[i]).collect();
        it += 1;
        let Some(m) = plane_from_points(&pts) else {
            continue;
        };
        let Some((c, rmse)) = evaluate(&m, best.map_or(1, |b| b.1)) else {
            continue;
        };
        let better = match best {
            None => c > 0,
            Some((_, bc, br)) => c > bc || (c == bc && rmse < br),
        };
        if better {
            best = Some((m, c, rmse));
            let fitness = c as f64 / cand.len() as f64;
            break_at = if fitness < 1.0 {
                let b = (1.0 - probability).ln() / (1.0 - fitness.powi(ransac_n as i32)).ln();
                if b.is_finite() {
                    (b.max(0.0) as usize).min(num_iterations)
                } else {
                    num_iterations
                }
            } else {
                0
            };
        }
    }
    let Some((m, _, _)) = best else {
        return Ok(None);
    };
    // Local optimisation (LO-RANSAC): refit the best sample's plane by least squares on its
    // inliers, and while the refit plane gathers more inliers than the one it was fitted to,
    // take them and refit again. Open3D stops after the first refit; this only ever adds
    // inliers, and makes the count far less dependent on the luck of the samples.
    let refit = |fit: &InlierFit, prev: [f64; 4]| -> [f64; 4] {
        let mut model = fit.plane(&cand, positions, t).unwrap_or(prev);
        // Keep the previous orientation so the sign is stable across refits.
        if model[0] * prev[0] + model[1] * prev[1] + model[2] * prev[2] < 0.0 {
            model = model.map(|v| -v);
        }
        model
    };
    let mut fitted_to = m;
    let mut fit = InlierFit::of(&cand, positions, &m, t);
    let mut model = refit(&fit, m);
    for _ in 0..10 {
        progress.check()?;
        let next = InlierFit::of(&cand, positions, &model, t);
        if next.count <= fit.count {
            break;
        }
        fit = next;
        fitted_to = model;
        model = refit(&fit, model);
    }
    // The inliers the returned model was fitted to, and their RMSE to it.
    let parts: Vec<(Vec<usize>, f64)> = cand
        .par_chunks(PLANE_CHUNK)
        .map(|ch| {
            let mut inl = Vec::new();
            let mut sq = 0.0;
            for &i in ch {
                if plane_dist(&fitted_to, &positions[i]) < t {
                    inl.push(i);
                    sq += plane_dist(&model, &positions[i]).powi(2);
                }
            }
            (inl, sq)
        })
        .collect();
    let mut inliers = Vec::with_capacity(fit.count);
    let mut sq = 0.0;
    for (inl, s) in parts {
        inliers.extend(inl);
        sq += s;
    }
    let rmse = if inliers.is_empty() {
        0.0
    } else {
        (sq / inliers.len() as f64).sqrt()
    };
    Ok(Some(Plane {
        model,
        inliers,
        rmse,
    }))
}

/// Candidates per parallel chunk of the plane passes. Partial sums are combined in chunk order,
/// so every result is the same whatever the thread count.
const PLANE_CHUNK: usize = 1 << 14;

/// The inliers of one model (`|n·p + d| < t`): their count and their sum relative to the first
/// candidate (which keeps the sums small at UTM scale).
struct InlierFit {
    model: [f64; 4],
    count: usize,
    sum: [f64; 3],
    origin: [f64; 3],
}

impl InlierFit {
    fn of(cand: &[usize], positions: &[[f64; 3]], model: &[f64; 4], t: f64) -> InlierFit {
        let origin = positions[cand[0]];
        let parts: Vec<(usize, [f64; 3])> = cand
            .par_chunks(PLANE_CHUNK)
            .map(|ch| {
                let (mut n, mut s) = (0usize, [0.0; 3]);
                for &i in ch {
                    let p = &positions[i];
                    if plane_dist(model, p) < t {
                        n += 1;
                        s = [
                            s[0] + (p[0] - origin[0]),
                            s[1] + (p[1] - origin[1]),
                            s[2] + (p[2] - origin[2]),
                        ];
                    }
                }
                (n, s)
            })
            .collect();
        let (mut count, mut sum) = (0, [0.0; 3]);
        for (n, s) in parts {
            count += n;
            sum = [sum[0] + s[0], sum[1] + s[1], sum[2] + s[2]];
        }
        InlierFit {
            model: *model,
            count,
            sum,
            origin,
        }
    }

    /// Least-squares plane of these inliers: the covariance about their mean in a second pass
    /// (two passes, as [`lstsq_plane`], so nothing cancels). `None` below 3 inliers.
    fn plane(&self, cand: &[usize], positions: &[[f64; 3]], t: f64) -> Option<[f64; 4]> {
        if self.count < 3 {
            return None;
        }
        let nf = self.count as f64;
        let o = self.origin;
        // Mean relative to the origin; the covariance is shift-invariant, so it is summed there.
        let mr = self.sum.map(|v| v / nf);
        let parts: Vec<[f64; 6]> = cand
            .par_chunks(PLANE_CHUNK)
            .map(|ch| {
                let mut c = [0.0; 6];
                for &i in ch {
                    let p = &positions[i];
                    if plane_dist(&self.model, p) < t {
                        let d = [
                            p[0] - o[0] - mr[0],
                            p[1] - o[1] - mr[1],
                            p[2] - o[2] - mr[2],
                        ];
                        add_outer(&mut c, d);
                    }
                }
                c
            })
            .collect();
        let mut cov = [0.0; 6];
        for c in parts {
            for k in 0..6 {
                cov[k] += c[k];
            }
        }
        let mean = [o[0] + mr[0], o[1] + mr[1], o[2] + mr[2]];
        plane_from_covariance(mean, cov.map(|v| v / nf))
    }
}

/// One RANSAC plane over all finite points (see [`segment_plane_among`]).
pub fn segment_plane(
    positions: &[[f64; 3]],
    params: PlaneParams,
    progress: &dyn Progress,
) -> Result<Option<Plane>, AlgoError> {
    let all: Vec<usize> = (0..positions.len()).collect();
    segment_plane_among(positions, &all, params, progress)
}

/// Up to `maxPlanes` planes extracted one after another, each from the points no earlier plane
/// took; plane k labels its inliers k. Plane k > 0 uses a seed derived from (seed, k). Stops early
/// when a plane has fewer than `minInliers` inliers (that plane is discarded).
pub fn segment_planes(
    positions: &[[f64; 3]],
    params: PlaneParams,
    progress: &dyn Progress,
) -> Result<(Vec<i32>, Vec<Plane>), AlgoError> {
    let mut labels = vec![-1i32; positions.len()];
    let mut planes = Vec::new();
    let mut remaining: Vec<usize> = (0..positions.len())
        .filter(|&i| is_finite3(&positions[i]))
        .collect();
    for k in 0..params.max_planes.max(1) {
        let seed = if k == 0 {
            params.seed
        } else {
            SplitMix64(params.seed ^ (k as u64).wrapping_mul(0x9E37_79B9)).next_u64()
        };
        let Some(plane) = segment_plane_among(
            positions,
            &remaining,
            PlaneParams { seed, ..params },
            progress,
        )?
        else {
            break;
        };
        if plane.inliers.len() < params.min_inliers.max(1) {
            break;
        }
        for &i in &plane.inliers {
            labels[i] = k as i32;
        }
        remaining.retain(|&i| labels[i] < 0);
        planes.push(plane);
    }
    Ok((labels, planes))
}

/// Parameters of [`euclidean`].
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct EuclideanParams {
    pub tolerance: f64,
    pub min_size: usize,
    pub max_size: usize,
}

impl Default for EuclideanParams {
    fn default() -> Self {
        EuclideanParams {
            tolerance: 0.02,
            min_size: 1,
            max_size: usize::MAX,
        }
    }
}

/// PCL's Euclidean cluster extraction: connected components of the graph d < tolerance; clusters
/// outside [minSize, maxSize] are dropped (label −1, not split). Labels follow PCL's order: by size
/// descending, ties by lowest point index.
pub fn euclidean(
    positions: &[[f64; 3]],
    params: EuclideanParams,
    progress: &dyn Progress,
) -> Result<Vec<i32>, AlgoError> {
    let EuclideanParams {
        tolerance,
        min_size,
        max_size,
    } = params;
    if !(tolerance.is_finite() && tolerance > 0.0) {
        return Err(AlgoError::InvalidInput(format!(
            "tolerance must be > 0, got {tolerance}"
        )));
    }
    check_len(positions.len())?;
    let n = positions.len();
    let index = KdIndex::new(positions)?;
    let uf = MinUnionFind::new(n);
    par_map_indexed(n, progress, "euclidean clusters", |i| {
        if is_finite3(&positions[i]) {
            index.radius_visit(&positions[i], tolerance, |j, _| {
                if j < i {
                    uf.union(i as u32, j as u32);
                }
            });
        }
    })?;
    let roots: Vec<Option<usize>> = (0..n)
        .map(|i| {
            if is_finite3(&positions[i]) {
                Some(uf.find(i as u32) as usize)
            } else {
                None
            }
        })
        .collect();
    Ok(label_components(&roots, min_size, max_size))
}

/// Turns per-point component roots (the smallest index of each component) into labels ordered by
/// size descending then root; components outside [min, max] get −1.
fn label_components(roots: &[Option<usize>], min_size: usize, max_size: usize) -> Vec<i32> {
    let n = roots.len();
    let mut size = vec![0usize; n];
    for r in roots.iter().flatten() {
        size[*r] += 1;
    }
    let mut comps: Vec<usize> = (0..n)
        .filter(|&r| size[r] > 0 && size[r] >= min_size && size[r] <= max_size)
        .collect();
    comps.sort_by(|&a, &b| size[b].cmp(&size[a]).then(a.cmp(&b)));
    let mut label_of = vec![-1i32; n];
    for (l, &r) in comps.iter().enumerate() {
        label_of[r] = l as i32;
    }
    roots
        .iter()
        .map(|r| r.map_or(-1, |r| label_of[r]))
        .collect()
}

/// Parameters of [`region_growing`].
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct RegionGrowingParams {
    pub knn: usize,
    pub angle_threshold_deg: f64,
    pub curvature_threshold: f64,
    pub min_size: usize,
    pub max_size: usize,
}

impl Default for RegionGrowingParams {
    fn default() -> Self {
        RegionGrowingParams {
            knn: 30,
            // PCL's RegionGrowing defaults.
            angle_threshold_deg: 30.0,
            curvature_threshold: 0.05,
            min_size: 1,
            max_size: usize::MAX,
        }
    }
}

/// PCL's normal-based region growing (smooth mode). Seeds are taken in ascending curvature order;
/// a kNN neighbour joins the region iff |n_current · n_neighbour| ≥ cos(angle), and grows it further
/// only if its curvature ≤ curvatureThreshold. Regions outside [minSize, maxSize] get −1; the rest
/// are numbered in creation order. Points with non-finite position, normal or curvature get −1.
pub fn region_growing(
    positions: &[[f64; 3]],
    normals: &[[f64; 3]],
    curvature: &[f64],
    params: RegionGrowingParams,
    progress: &dyn Progress,
) -> Result<Vec<i32>, AlgoError> {
    let RegionGrowingParams {
        knn,
        angle_threshold_deg,
        curvature_threshold,
        min_size,
        max_size,
    } = params;
    let n = positions.len();
    if normals.len() != n || curvature.len() != n {
        return Err(AlgoError::InvalidInput(
            "normals and curvature must have one entry per point".into(),
        ));
    }
    if knn == 0 {
        return Err(AlgoError::InvalidInput("knn must be >= 1, got 0".into()));
    }
    if !angle_threshold_deg.is_finite() {
        return Err(AlgoError::InvalidInput(format!(
            "angleThresholdDeg must be finite, got {angle_threshold_deg}"
        )));
    }
    let cos_t = angle_threshold_deg.to_radians().cos();
    let ok =
        |i: usize| is_finite3(&positions[i]) && is_finite3(&normals[i]) && curvature[i].is_finite();
    let index = KdIndex::new(positions)?;
    let mut order: Vec<usize> = (0..n).filter(|&i| ok(i)).collect();
    order.sort_by(|&a, &b| curvature[a].total_cmp(&curvature[b]).then(a.cmp(&b)));
    let mut region = vec![-1i64; n];
    let mut sizes: Vec<usize> = Vec::new();
    let mut queue: Vec<usize> = Vec::new();
    let mut nb: Vec<Neighbor> = Vec::new();
    let mut visited = 0usize;
    for (s, &seed) in order.iter().enumerate() {
        if s.is_multiple_of(1024) {
            progress.check()?;
            progress.report(visited as f64 / order.len().max(1) as f64, "region growing");
        }
        if region[seed] >= 0 {
            continue;
        }
        let r = sizes.len() as i64;
        region[seed] = r;
        let mut size = 1usize;
        queue.clear();
        queue.push(seed);
        let mut head = 0;
        while head < queue.len() {
            let cur = queue[head];
            head += 1;
            index.knn(&positions[cur], knn, &mut nb);
            let nc = normals[cur];
            for &Neighbor { index: j, .. } in nb.iter() {
                if region[j] >= 0 || !ok(j) {
                    continue;
                }
                let d =
                    (nc[0] * normals[j][0] + nc[1] * normals[j][1] + nc[2] * normals[j][2]).abs();
                if d < cos_t {
                    continue;
                }
                region[j] = r;
                size += 1;
                if curvature[j] <= curvature_threshold {
                    queue.push(j);
                }
            }
        }
        visited += size;
        sizes.push(size);
    }
    let mut label_of = vec![-1i32; sizes.len()];
    let mut next = 0;
    for (r, &sz) in sizes.iter().enumerate() {
        if sz >= min_size && sz <= max_size {
            label_of[r] = next;
            next += 1;
        }
    }
    Ok(region
        .iter()
        .map(|&r| if r < 0 { -1 } else { label_of[r as usize] })
        .collect())
}

/// Parameters of [`connected_components`].
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct ComponentsParams {
    pub voxel_size: f64,
    /// Minimum component size in points.
    pub min_size: usize,
}

impl Default for ComponentsParams {
    fn default() -> Self {
        ComponentsParams {
            voxel_size: 0.1,
            min_size: 1,
        }
    }
}

/// Connected components of the occupied voxels (Open3D's grid) under 26-connectivity. Labels are
/// ordered by size descending then lowest point index; components below `minSize` points get −1.
pub fn connected_components(
    positions: &[[f64; 3]],
    params: ComponentsParams,
    progress: &dyn Progress,
) -> Result<Vec<i32>, AlgoError> {
    let groups = voxel_groups(positions, params.voxel_size, progress)?;
    let m = groups.len();
    check_len(m)?;
    let uf = MinUnionFind::new(m);
    // Keys are sorted, so a neighbour voxel is found by binary search: no hash map needed.
    (0..m).into_par_iter().for_each(|g| {
        let k = groups.keys[g];
        for dx in -1..=1i64 {
            for dy in -1..=1i64 {
                for dz in -1..=1i64 {
                    let q = [k[0] + dx, k[1] + dy, k[2] + dz];
                    if q < k
                        && let Ok(h) = groups.keys.binary_search(&q)
                    {
                        uf.union(g as u32, h as u32);
                    }
                }
            }
        }
    });
    progress.check()?;
    let mut roots: Vec<Option<usize>> = vec![None; positions.len()];
    // Root each point at the smallest point index of its component so label_components orders ties
    // by point index.
    let mut comp_min = vec![usize::MAX; m];
    for g in 0..m {
        let r = uf.find(g as u32) as usize;
        let first = groups.group(g)[0] as usize;
        comp_min[r] = comp_min[r].min(first);
    }
    for g in 0..m {
        let r = comp_min[uf.find(g as u32) as usize];
        for &i in groups.group(g) {
            roots[i as usize] = Some(r);
        }
    }
    Ok(label_components(&roots, params.min_size, usize::MAX))
}

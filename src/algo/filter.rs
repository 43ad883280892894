//! Point filters returning an outlier mask (true = would be removed): statistical and radius
//! outlier removal (Open3D-exact), pass-through, crop box and non-finite.
//!
//! Non-finite points (NaN/inf in any coordinate) are always flagged `true`: they are never anyone's
//! neighbour and never count towards the statistics. Memory is O(n): one neighbourhood per thread.

use serde::Deserialize;

use super::spatial::{KdIndex, SlotNeighbor, is_finite3};
use super::{AlgoError, Progress};

/// Parameters of [`statistical_outlier`].
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct StatisticalParams {
    /// k of the kNN search; the point itself is one of the k (Open3D).
    pub nb_neighbors: usize,
    pub std_ratio: f64,
    /// Reproduce Open3D's quirk: points whose k neighbours are all at distance 0 (exact duplicates)
    /// are dropped, and they are left out of the standard deviation.
    pub drop_zero_distance: bool,
}

impl Default for StatisticalParams {
    fn default() -> Self {
        StatisticalParams {
            nb_neighbors: 20,
            std_ratio: 2.0,
            drop_zero_distance: false,
        }
    }
}

/// Open3D `remove_statistical_outlier`. For each finite point, avg = mean distance to its k nearest
/// (itself included, so k−1 real neighbours). Threshold = mean(avg) + stdRatio · sampleStd(avg);
/// a point is kept iff avg < threshold.
///
/// With `drop_zero_distance` the statistics are exactly Open3D's: avg == 0 points add 0 to the mean
/// (still counted in its denominator), are skipped in the variance sum, and are dropped.
/// Without it (the default) every finite point enters mean and variance, avg == 0 points are kept,
/// and when all avgs are equal (std = 0) nothing is an outlier (Open3D would drop everything).
/// The sums run in index order like Open3D's, so kept sets match bit for bit.
pub fn statistical_outlier(
    positions: &[[f64; 3]],
    params: StatisticalParams,
    progress: &dyn Progress,
) -> Result<Vec<bool>, AlgoError> {
    let StatisticalParams {
        nb_neighbors,
        std_ratio,
        drop_zero_distance,
    } = params;
    if nb_neighbors == 0 {
        return Err(AlgoError::InvalidInput(
            "nbNeighbors must be >= 1, got 0".into(),
        ));
    }
    if !std_ratio.is_finite() {
        return Err(AlgoError::InvalidInput(format!(
            "stdRatio must be finite, got {std_ratio}"
        )));
    }
    let avg = mean_knn_distance(positions, nb_neighbors, progress)?;
    progress.check()?;
    let valid = avg.iter().filter(|&&a| a >= 0.0).count();
    if valid == 0 {
        return Ok(vec![true; positions.len()]);
    }
    let mean = sor_mean(avg.iter().copied(), valid, drop_zero_distance);
    let sq = sor_square_sum(avg.iter().copied(), mean, drop_zero_distance);
    let thr = SorThreshold::new(mean, sq, valid, std_ratio, drop_zero_distance);
    progress.report(1.0, "statistical outlier");
    Ok(avg.iter().map(|&a| thr.is_outlier(a)).collect())
}

/// For each point, the mean distance to its k nearest (itself included), by input index; −1 for a
/// non-finite point (Open3D's "no value"). [`mean_knn_distances`] without the k-th distance, so
/// the whole-cloud filter holds one value per point.
pub fn mean_knn_distance(
    positions: &[[f64; 3]],
    k: usize,
    progress: &dyn Progress,
) -> Result<Vec<f64>, AlgoError> {
    let index = KdIndex::new(positions)?;
    let by_slot = index.par_knn_slots(k, None, progress, "statistical outlier: kNN", |_, nb| {
        mean_of(nb)
    })?;
    Ok(index.slots_to_original(by_slot, positions.len(), -1.0))
}

/// The mean of the neighbours' distances, summed in ascending order like std::accumulate over
/// nanoflann's sorted result.
fn mean_of(nb: &[SlotNeighbor]) -> f64 {
    nb.iter().fold(0.0, |acc, n| acc + n.dist2.sqrt()) / nb.len() as f64
}

/// For each point, the mean distance to its k nearest (itself included) and the distance of the
/// k-th, by input index; both are −1 for a non-finite point (Open3D's "no value").
pub fn mean_knn_distances(
    positions: &[[f64; 3]],
    k: usize,
    progress: &dyn Progress,
) -> Result<(Vec<f64>, Vec<f64>), AlgoError> {
    let index = KdIndex::new(positions)?;
    let by_slot = index.par_knn_slots(k, None, progress, "statistical outlier: kNN", |_, nb| {
        // Fewer than k neighbours found: the k-th is farther than anything here.
        let kth = if nb.len() < k {
            f64::INFINITY
        } else {
            nb.last().map_or(0.0, |n| n.dist2.sqrt())
        };
        (mean_of(nb), kth)
    })?;
    Ok(index
        .slots_to_original(by_slot, positions.len(), (-1.0, -1.0))
        .into_iter()
        .unzip())
}

/// Open3D's mean of the per-point mean distances, summed in index order over the valid ones
/// (`avg ≥ 0`; with `drop_zero`, `avg > 0`) and divided by the `valid` count.
pub fn sor_mean(avg: impl Iterator<Item = f64>, valid: usize, drop_zero: bool) -> f64 {
    let counted = |y: f64| if drop_zero { y > 0.0 } else { y >= 0.0 };
    avg.fold(0.0, |x, y| if counted(y) { x + y } else { x }) / valid as f64
}

/// The sum of squared deviations from `mean`, in index order, over the same points as `sor_mean`.
pub fn sor_square_sum(avg: impl Iterator<Item = f64>, mean: f64, drop_zero: bool) -> f64 {
    let counted = |y: f64| if drop_zero { y > 0.0 } else { y >= 0.0 };
    avg.fold(0.0, |x, y| {
        if counted(y) {
            x + (y - mean) * (y - mean)
        } else {
            x
        }
    })
}

/// The statistical-outlier decision, from the two index-order sums (so a tiled run that streams
/// the mean distances twice decides exactly as the whole-cloud run).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SorThreshold {
    pub threshold: f64,
    pub std: f64,
    pub drop_zero: bool,
}

impl SorThreshold {
    pub fn new(mean: f64, sq: f64, valid: usize, std_ratio: f64, drop_zero: bool) -> SorThreshold {
        let std = if drop_zero {
            // Open3D, literally (valid == 1 gives NaN, and every point is dropped).
            (sq / (valid as f64 - 1.0)).sqrt()
        } else if valid > 1 {
            (sq / (valid as f64 - 1.0)).sqrt()
        } else {
            0.0
        };
        SorThreshold {
            threshold: mean + std_ratio * std,
            std,
            drop_zero,
        }
    }

    /// Whether a point with mean distance `a` (−1: non-finite) is an outlier.
    #[inline]
    pub fn is_outlier(&self, a: f64) -> bool {
        if self.drop_zero {
            !(a > 0.0 && a < self.threshold)
        } else {
            !(a >= 0.0 && (a < self.threshold || self.std == 0.0))
        }
    }
}

/// Parameters of [`radius_outlier`].
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct RadiusParams {
    pub nb_points: usize,
    pub radius: f64,
}

impl Default for RadiusParams {
    fn default() -> Self {
        RadiusParams {
            nb_points: 16,
            radius: 0.05,
        }
    }
}

/// Open3D `remove_radius_outlier`: count the finite points with d < radius (the point itself
/// included); keep iff count > nbPoints.
pub fn radius_outlier(
    positions: &[[f64; 3]],
    params: RadiusParams,
    progress: &dyn Progress,
) -> Result<Vec<bool>, AlgoError> {
    let RadiusParams { nb_points, radius } = params;
    if !(radius.is_finite() && radius > 0.0) {
        return Err(AlgoError::InvalidInput(format!(
            "radius must be > 0, got {radius}"
        )));
    }
    let index = KdIndex::new(positions)?;
    let r2 = radius * radius;
    // Counting stops as soon as the point is known to stay.
    let cap = nb_points.saturating_add(1);
    let pts = index.points();
    let by_slot = index.par_map_leaves(
        progress,
        "radius outlier",
        |_| r2,
        |leaf, near, out| {
            out.extend((leaf.lo..leaf.hi).map(|s| index.count_among(&pts[s], r2, cap, near) < cap));
        },
    )?;
    Ok(index.slots_to_original(by_slot, positions.len(), true))
}

/// Pass-through on one scalar per point (a coordinate or any field): flags values outside
/// `[min, max]` (inclusive, as PCL's PassThrough) and NaN values.
pub fn pass_through(values: &[f64], min: f64, max: f64) -> Result<Vec<bool>, AlgoError> {
    if min.is_nan() || max.is_nan() || min > max {
        return Err(AlgoError::InvalidInput(format!(
            "min must be <= max, got min {min}, max {max}"
        )));
    }
    Ok(values.iter().map(|&v| !(v >= min && v <= max)).collect())
}

/// Parameters of [`crop_box`].
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct CropBoxParams {
    pub min_bound: [f64; 3],
    pub max_bound: [f64; 3],
    /// Flag the points inside instead of those outside.
    pub invert: bool,
}

impl Default for CropBoxParams {
    fn default() -> Self {
        CropBoxParams {
            min_bound: [f64::NEG_INFINITY; 3],
            max_bound: [f64::INFINITY; 3],
            invert: false,
        }
    }
}

/// Axis-aligned crop (Open3D `crop`, bounds inclusive): flags points outside the box, or inside it
/// with `invert`. Non-finite points are flagged either way.
pub fn crop_box(positions: &[[f64; 3]], params: CropBoxParams) -> Result<Vec<bool>, AlgoError> {
    let CropBoxParams {
        min_bound: lo,
        max_bound: hi,
        invert,
    } = params;
    if (0..3).any(|a| lo[a].is_nan() || hi[a].is_nan() || lo[a] > hi[a]) {
        return Err(AlgoError::InvalidInput(format!(
            "minBound must be <= maxBound, got {lo:?} and {hi:?}"
        )));
    }
    Ok(positions
        .iter()
        .map(|p| {
            if !is_finite3(p) {
                return true;
            }
            let inside = (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a]);
            inside == invert
        })
        .collect())
}

/// Flags the points with a NaN or infinite coordinate.
pub fn non_finite(positions: &[[f64; 3]]) -> Vec<bool> {
    positions.iter().map(|p| !is_finite3(p)).collect()
}

//! Intrinsic Shape Signature keypoints with Open3D 0.20's `compute_iss_keypoints` semantics:
//! salient points by eigenvalue ratios of their radius neighbourhood, then non-maximum suppression
//! of the smallest eigenvalue.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

use super::change::{centred, shared_origin};
use super::spatial::{KdIndex, Neighbor, is_finite3, par_map_indexed};
use super::{AlgoError, Progress};

/// λ3 / λ1 below which a neighbourhood is flat (its λ3 rounding noise).
pub const FLAT: f64 = 1e-12;

/// Parameters of [`iss_keypoints`] (Open3D's `compute_iss_keypoints` arguments and defaults).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IssParams {
    /// Neighbourhood radius of the covariance (`None`: 6 × the model resolution, Open3D's 0.0).
    pub salient_radius: Option<f64>,
    /// Radius of the non-maximum suppression (`None`: 4 × the model resolution).
    pub non_max_radius: Option<f64>,
    /// A salient point has λ2/λ1 < gamma21 and λ3/λ2 < gamma32 (λ1 ≥ λ2 ≥ λ3; defaults 0.975).
    pub gamma21: f64,
    pub gamma32: f64,
    /// Fewest neighbours, the point included, in either radius (default 5).
    pub min_neighbors: usize,
}

impl Default for IssParams {
    fn default() -> Self {
        IssParams {
            salient_radius: None,
            non_max_radius: None,
            gamma21: 0.975,
            gamma32: 0.975,
            min_neighbors: 5,
        }
    }
}

/// The keypoints and what decided them.
#[derive(Debug, Clone, PartialEq)]
pub struct IssResult {
    /// Indices into the input, ascending.
    pub indices: Vec<usize>,
    /// Per keypoint: the covariance eigenvalues λ1 ≥ λ2 ≥ λ3 of its salient neighbourhood.
    pub eigenvalues: Vec<[f64; 3]>,
    /// The radii used (after the model-resolution defaults).
    pub salient_radius: f64,
    pub non_max_radius: f64,
    /// Mean distance of a point to its nearest other point (Open3D's `ComputeModelResolution`);
    /// computed only when a radius was left to default.
    pub resolution: Option<f64>,
}

/// ISS keypoints as Open3D 0.20 computes them:
/// - a point's covariance is the population covariance of the points at d < salientRadius (itself
///   included), skipped below `minNeighbors` points or when every entry is ≤ 1e-12 (Eigen's
///   `isZero`); it is salient when λ2/λ1 < gamma21 and λ3/λ2 < gamma32, with score λ3 (0 when
///   λ3 ≤ [`FLAT`]·λ1: a flat neighbourhood, where Open3D scores the rounding noise);
/// - a salient point with λ3 > 0 is a keypoint when at least `minNeighbors` points lie at
///   d < nonMaxRadius and none of them has a larger score.
///
/// Covariances are taken about each neighbourhood's mean in coordinates centred on the cloud, where
/// Open3D sums raw products (which loses the small eigenvalue at UTM scale). Non-finite points take
/// no part.
pub fn iss_keypoints(
    positions: &[[f64; 3]],
    p: &IssParams,
    progress: &dyn Progress,
) -> Result<IssResult, AlgoError> {
    let invalid = |field: &'static str, message: String| AlgoError::InvalidParam { field, message };
    for (field, r) in [
        ("salientRadius", p.salient_radius),
        ("nonMaxRadius", p.non_max_radius),
    ] {
        if let Some(r) = r
            && !(r.is_finite() && r > 0.0)
        {
            return Err(invalid(
                field,
                format!("must be a finite number > 0, got {r}"),
            ));
        }
    }
    for (field, g) in [("gamma21", p.gamma21), ("gamma32", p.gamma32)] {
        if !(g.is_finite() && g > 0.0) {
            return Err(invalid(
                field,
                format!("must be a finite number > 0, got {g}"),
            ));
        }
    }
    let pts = centred(positions, shared_origin(&[positions]));
    let index = KdIndex::new(&pts)?;
    let resolution = if p.salient_radius.is_none() || p.non_max_radius.is_none() {
        Some(model_resolution(&pts, &index, progress)?)
    } else {
        None
    };
    let res = resolution.unwrap_or(0.0);
    let salient = p.salient_radius.unwrap_or(6.0 * res);
    let non_max = p.non_max_radius.unwrap_or(4.0 * res);
    if !(salient > 0.0 && non_max > 0.0) {
        // All points coincide (resolution 0): no neighbourhood has a shape.
        return Ok(IssResult {
            indices: vec![],
            eigenvalues: vec![],
            salient_radius: salient,
            non_max_radius: non_max,
            resolution,
        });
    }
    let shapes: Vec<Option<[f64; 3]>> =
        par_map_indexed(pts.len(), progress, "iss saliency", |i| {
            let q = pts[i];
            if !is_finite3(&q) {
                return None;
            }
            // Summed over the sorted neighbour set in one frame, so that points with the same
            // neighbourhood get bit-identical scores and tie in the suppression.
            let mut nb: Vec<usize> = Vec::new();
            index.radius_visit(&q, salient, |j, _| nb.push(j));
            if nb.len() < p.min_neighbors {
                return None;
            }
            nb.sort_unstable();
            let n = nb.len() as f64;
            let mean = nb
                .iter()
                .fold(Vector3::zeros(), |a, &j| a + Vector3::from(pts[j]))
                / n;
            let cov = nb.iter().fold(Matrix3::zeros(), |a, &j| {
                let d = Vector3::from(pts[j]) - mean;
                a + d * d.transpose()
            }) / n;
            if cov.iter().all(|v| v.abs() <= 1e-12) {
                return None;
            }
            let mut l: Vec<f64> = SymmetricEigen::new(cov)
                .eigenvalues
                .iter()
                .copied()
                .collect();
            l.sort_by(|a, b| b.total_cmp(a));
            let (l1, l2, l3) = (l[0], l[1], l[2]);
            // λ3 of a flat neighbourhood (three points, a plane) is rounding noise of either sign;
            // it scores 0 rather than a random small number.
            let l3 = if l3 > FLAT * l1 { l3 } else { 0.0 };
            (l2 / l1 < p.gamma21 && l3 / l2 < p.gamma32).then_some([l1, l2, l3])
        })?;
    let score = |i: usize| shapes[i].map_or(0.0, |l| l[2]);
    let keep: Vec<bool> = par_map_indexed(pts.len(), progress, "iss suppression", |i| {
        if score(i) <= 0.0 {
            return false;
        }
        let mut n = 0usize;
        let mut max = true;
        index.radius_visit(&pts[i], non_max, |j, _| {
            n += 1;
            max &= score(i) >= score(j);
        });
        n >= p.min_neighbors && max
    })?;
    let indices: Vec<usize> = (0..pts.len()).filter(|&i| keep[i]).collect();
    let eigenvalues = indices
        .iter()
        .map(|&i| shapes[i].unwrap_or([f64::NAN; 3]))
        .collect();
    Ok(IssResult {
        indices,
        eigenvalues,
        salient_radius: salient,
        non_max_radius: non_max,
        resolution,
    })
}

/// Mean over the finite points of the distance to the nearest other point (Open3D's
/// `ComputeModelResolution`: the second of a 2-NN search, so a duplicate counts as 0).
fn model_resolution(
    pts: &[[f64; 3]],
    index: &KdIndex,
    progress: &dyn Progress,
) -> Result<f64, AlgoError> {
    let d: Vec<Option<f64>> = par_map_indexed(pts.len(), progress, "iss resolution", |i| {
        if !is_finite3(&pts[i]) {
            return None;
        }
        let mut nb: Vec<Neighbor> = Vec::with_capacity(2);
        index.knn(&pts[i], 2, &mut nb);
        Some(nb.get(1).map_or(0.0, |n| n.dist2.sqrt()))
    })?;
    let finite: Vec<f64> = d.into_iter().flatten().collect();
    Ok(if finite.is_empty() {
        0.0
    } else {
        finite.iter().sum::<f64>() / finite.len() as f64
    })
}

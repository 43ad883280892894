//! Fast Point Feature Histograms (Rusu et al. 2009) with Open3D's `compute_fpfh_feature` semantics:
//! 33 bins (3 × 11), SPFH from the pair features of each point with its neighbours, FPFH = SPFH +
//! the 1/d²-weighted neighbour SPFHs, each 11-bin block rescaled to sum 100.
//!
//! Neighbourhoods are those of `SearchParams` (Open3D's hybrid search with a radius, kNN without),
//! sorted by distance; the first (nearest: the point itself) is skipped, as in Open3D. Memory is the
//! n × 33 SPFH table; neighbourhoods are re-queried for the second pass instead of stored.

use std::f64::consts::PI;

use super::features::{SearchParams, cross, dot};
use super::spatial::{KdIndex, SlotNeighbor, is_finite3};
use super::{AlgoError, Progress};

/// Bins per angle.
const BINS: usize = 11;
/// Descriptor length.
pub const FPFH_LEN: usize = 3 * BINS;

/// Open3D's `ComputePairFeatures`: (θ = atan2(w·n₂, u·n₂), α = v·n₂, φ = u·d/|d|, |d|) in the Darboux
/// frame of the pair, the source being the point whose normal makes the smaller angle with the
/// line. All zero for coincident points or a normal parallel to the line.
pub fn pair_features(p1: &[f64; 3], n1: &[f64; 3], p2: &[f64; 3], n2: &[f64; 3]) -> [f64; 4] {
    let mut dp = [p2[0] - p1[0], p2[1] - p1[1], p2[2] - p1[2]];
    let len = dot(&dp, &dp).sqrt();
    if len == 0.0 {
        return [0.0; 4];
    }
    let (mut a, mut b) = (n1, n2);
    let angle1 = dot(n1, &dp) / len;
    let angle2 = dot(n2, &dp) / len;
    let phi;
    if angle1.abs().acos() > angle2.abs().acos() {
        a = n2;
        b = n1;
        dp = dp.map(|c| -c);
        phi = -angle2;
    } else {
        phi = angle1;
    }
    let v = cross(&dp, a);
    let vn = dot(&v, &v).sqrt();
    if vn == 0.0 {
        return [0.0; 4];
    }
    let v = v.map(|c| c / vn);
    let w = cross(a, &v);
    [dot(&w, b).atan2(dot(a, b)), dot(&v, b), phi, len]
}

/// Bin of a value in [lo, lo + span], clamped like Open3D.
#[inline]
fn bin(x: f64) -> usize {
    let h = x.floor();
    if h < 0.0 {
        0
    } else if h >= BINS as f64 {
        BINS - 1
    } else {
        h as usize
    }
}

fn pair_bins(pf: &[f64; 4]) -> [usize; 3] {
    [
        bin(BINS as f64 * (pf[0] + PI) / (2.0 * PI)),
        BINS + bin(BINS as f64 * (pf[1] + 1.0) * 0.5),
        2 * BINS + bin(BINS as f64 * (pf[2] + 1.0) * 0.5),
    ]
}

fn search(index: &KdIndex, q: &[f64; 3], s: SearchParams, out: &mut Vec<SlotNeighbor>) {
    index.knn_slots(q, s.max_nn, s.radius.map(|r| r * r), out);
}

/// FPFH of every point, by original index: `FPFH_LEN` values per point. Points without neighbours
/// get zeros (Open3D); non-finite points, or points whose normal is not finite, get NaN.
/// Neighbours with a non-finite normal are skipped.
pub fn fpfh(
    positions: &[[f64; 3]],
    normals: &[[f64; 3]],
    search_params: SearchParams,
    progress: &dyn Progress,
) -> Result<Vec<[f64; FPFH_LEN]>, AlgoError> {
    if normals.len() != positions.len() {
        return Err(AlgoError::InvalidInput(
            "fpfh needs one normal per point".into(),
        ));
    }
    search_params.validate()?;
    let index = KdIndex::new(positions)?;
    let pts = index.points();
    let ids = index.slot_ids();
    let nrm: Vec<[f64; 3]> = ids.iter().map(|&i| normals[i as usize]).collect();
    thread_local! { static BUF: std::cell::RefCell<Vec<SlotNeighbor>> = const { std::cell::RefCell::new(Vec::new()) }; }
    // SPFH by slot.
    let spfh: Vec<[f64; FPFH_LEN]> =
        super::spatial::par_map_indexed(pts.len(), progress, "fpfh: spfh", |s| {
            let mut h = [0.0; FPFH_LEN];
            if !is_finite3(&nrm[s]) {
                return h;
            }
            BUF.with(|b| {
                let mut nb = b.borrow_mut();
                search(&index, &pts[s], search_params, &mut nb);
                if nb.len() > 1 {
                    let incr = 100.0 / (nb.len() - 1) as f64;
                    for m in &nb[1..] {
                        let t = m.slot as usize;
                        if !is_finite3(&nrm[t]) {
                            continue;
                        }
                        let pf = pair_features(&pts[s], &nrm[s], &pts[t], &nrm[t]);
                        for k in pair_bins(&pf) {
                            h[k] += incr;
                        }
                    }
                }
                h
            })
        })?;
    let nan = [f64::NAN; FPFH_LEN];
    index.par_map_slots(positions.len(), nan, progress, "fpfh", |s, q| {
        if !is_finite3(&nrm[s]) {
            return nan;
        }
        let mut f = [0.0; FPFH_LEN];
        BUF.with(|b| {
            let mut nb = b.borrow_mut();
            search(&index, q, search_params, &mut nb);
            if nb.len() <= 1 {
                return f;
            }
            let mut sum = [0.0; 3];
            for m in &nb[1..] {
                if m.dist2 == 0.0 || !is_finite3(&nrm[m.slot as usize]) {
                    continue;
                }
                let other = &spfh[m.slot as usize];
                for j in 0..FPFH_LEN {
                    let val = other[j] / m.dist2;
                    sum[j / BINS] += val;
                    f[j] += val;
                }
            }
            for s3 in sum.iter_mut() {
                if *s3 != 0.0 {
                    *s3 = 100.0 / *s3;
                }
            }
            for j in 0..FPFH_LEN {
                f[j] = f[j] * sum[j / BINS] + spfh[s][j];
            }
            f
        })
    })
}

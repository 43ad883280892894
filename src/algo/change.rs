//! Change detection between two captures: cloud-to-cloud distances (Open3D), M3C2 (py4dgeo's
//! conventions), distance statistics and change regions.

use super::features::covariance_eigen;
use super::segment::{DbscanParams, dbscan};
use super::spatial::{KdIndex, SlotNeighbor, finite_bounds, is_finite3, par_map_indexed};
use super::{AlgoError, Progress};

/// Open3D's `compute_point_cloud_distance`: for each point of `cloud`, the distance to its nearest
/// point of `reference`, on the raw coordinates (bit-compatible with Open3D's nanoflann search).
///
/// With `max_distance`, the search is bounded and a point with no reference point within it gets
/// exactly `max_distance` (capped, as CloudCompare's "max dist" does), so capped points still count
/// in the statistics. NaN for non-finite points and when the reference has no finite point.
pub fn c2c(
    cloud: &[[f64; 3]],
    reference: &[[f64; 3]],
    max_distance: Option<f64>,
    progress: &dyn Progress,
) -> Result<Vec<f64>, AlgoError> {
    if let Some(m) = max_distance
        && !(m.is_finite() && m > 0.0)
    {
        return Err(AlgoError::InvalidInput(format!(
            "maxDistance must be > 0, got {m}"
        )));
    }
    let index = KdIndex::new(reference)?;
    if index.is_empty() {
        return Ok(vec![f64::NAN; cloud.len()]);
    }
    c2c_with(&index, cloud, max_distance, progress)
}

/// [`c2c`] against a prebuilt index of the reference (series reuse one index per epoch).
pub fn c2c_with(
    index: &KdIndex,
    cloud: &[[f64; 3]],
    max_distance: Option<f64>,
    progress: &dyn Progress,
) -> Result<Vec<f64>, AlgoError> {
    thread_local! { static BUF: std::cell::RefCell<Vec<SlotNeighbor>> = const { std::cell::RefCell::new(Vec::new()) }; }
    let bound2 = max_distance.map(|m| m * m);
    if index.is_empty() {
        return Ok(vec![f64::NAN; cloud.len()]);
    }
    let order = leaf_order(cloud)?;
    par_map_in_order(
        &order,
        cloud.len(),
        f64::NAN,
        progress,
        "c2c: nearest neighbours",
        |i| {
            let p = &cloud[i];
            BUF.with(|b| {
                let mut nb = b.borrow_mut();
                index.knn_slots(p, 1, bound2, &mut nb);
                match (nb.first(), max_distance) {
                    (Some(n), _) => n.dist2.sqrt(),
                    (None, Some(m)) => m,
                    (None, None) => f64::NAN,
                }
            })
        },
    )
}

/// The indices of the finite points of `pts` in the leaf order of their own kd-tree. Queries
/// visited in this order walk the same leaves of the searched tree one after another and keep them
/// in cache.
fn leaf_order(pts: &[[f64; 3]]) -> Result<Vec<u32>, AlgoError> {
    Ok(KdIndex::new(pts)?.slot_ids().to_vec())
}

/// `f(i)` in parallel for every `i` of `order` (see [`leaf_order`]), `fill` for the other indices
/// below `n`; results do not depend on the order.
fn par_map_in_order<T, F>(
    order: &[u32],
    n: usize,
    fill: T,
    progress: &dyn Progress,
    stage: &str,
    f: F,
) -> Result<Vec<T>, AlgoError>
where
    T: Send + Clone,
    F: Fn(usize) -> T + Sync,
{
    let found = par_map_indexed(order.len(), progress, stage, |s| f(order[s] as usize))?;
    let mut out = vec![fill; n];
    for (&i, v) in order.iter().zip(found) {
        out[i as usize] = v;
    }
    Ok(out)
}

/// Number of histogram bins in [`DistanceStats`].
pub const HISTOGRAM_BINS: usize = 20;

/// Summary statistics of the finite values of a distance field.
#[derive(Debug, Clone, PartialEq)]
pub struct DistanceStats {
    /// Finite values counted.
    pub count: usize,
    /// Non-finite values skipped.
    pub nan_count: usize,
    pub mean: f64,
    /// Median and 95th percentile with linear interpolation between order statistics (numpy's default).
    pub median: f64,
    pub p95: f64,
    pub min: f64,
    pub max: f64,
    pub rms: f64,
    /// `HISTOGRAM_BINS` equal bins over [min, max]; the last bin includes max.
    pub histogram_edges: Vec<f64>,
    pub histogram_counts: Vec<u64>,
}

/// Statistics of the finite values of `values`; `None` when there are none.
pub fn distance_stats(values: &[f64]) -> Option<DistanceStats> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_unstable_by(f64::total_cmp);
    let n = v.len();
    let nf = n as f64;
    let mean = v.iter().sum::<f64>() / nf;
    let rms = (v.iter().map(|x| x * x).sum::<f64>() / nf).sqrt();
    let (min, max) = (v[0], v[n - 1]);
    let width = (max - min) / HISTOGRAM_BINS as f64;
    let histogram_edges: Vec<f64> = (0..=HISTOGRAM_BINS)
        .map(|k| min + width * k as f64)
        .collect();
    let mut histogram_counts = vec![0u64; HISTOGRAM_BINS];
    for &x in &v {
        let b = if width > 0.0 {
            (((x - min) / width) as usize).min(HISTOGRAM_BINS - 1)
        } else {
            0
        };
        histogram_counts[b] += 1;
    }
    Some(DistanceStats {
        count: n,
        nan_count: values.len() - n,
        mean,
        median: percentile_sorted(&v, 50.0),
        p95: percentile_sorted(&v, 95.0),
        min,
        max,
        rms,
        histogram_edges,
        histogram_counts,
    })
}

/// Percentile `q` (0..=100) of sorted, non-empty `v`, interpolating linearly (numpy's default).
fn percentile_sorted(v: &[f64], q: f64) -> f64 {
    let pos = q / 100.0 * (v.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(v.len() - 1);
    let t = pos - lo as f64;
    v[lo] + (v[hi] - v[lo]) * t
}

/// How M3C2 chooses the sign of each core point's normal.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Orientation {
    /// n · (0, 0, 1) ≥ 0: py4dgeo's default `orientation_vector`.
    #[default]
    Up,
    /// n · (viewpoint − core point) ≥ 0.
    Viewpoint([f64; 3]),
    /// Whatever the eigen-solver returns (deterministic, but with no physical meaning).
    None,
}

/// Most candidate scales a multi-scale normal may be chosen from (py4dgeo's examples use 3–5).
pub const MAX_NORMAL_SCALES: usize = 16;

/// The candidate normal radii of M3C2, in the order given: one radius, or several for the
/// multi-scale normal of Lague et al. 2013 (py4dgeo's `normal_radii`). Inline, so params stay Copy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalRadii {
    len: usize,
    radii: [f64; MAX_NORMAL_SCALES],
}

impl NormalRadii {
    /// The radii of `list`, which must hold 1..=[`MAX_NORMAL_SCALES`] values, each finite and > 0.
    pub fn new(list: &[f64]) -> Result<NormalRadii, AlgoError> {
        if list.is_empty() || list.len() > MAX_NORMAL_SCALES {
            return Err(AlgoError::InvalidInput(format!(
                "normalRadius must hold 1 to {MAX_NORMAL_SCALES} radii, got {}",
                list.len()
            )));
        }
        if let Some(bad) = list.iter().find(|r| !(r.is_finite() && **r > 0.0)) {
            return Err(AlgoError::InvalidInput(format!(
                "normalRadius must be > 0, got {bad}"
            )));
        }
        let mut radii = [0.0; MAX_NORMAL_SCALES];
        radii[..list.len()].copy_from_slice(list);
        Ok(NormalRadii {
            len: list.len(),
            radii,
        })
    }

    /// A single radius (not validated: [`M3c2Params::validate`] checks it).
    pub fn one(r: f64) -> NormalRadii {
        let mut radii = [0.0; MAX_NORMAL_SCALES];
        radii[0] = r;
        NormalRadii { len: 1, radii }
    }

    pub fn as_slice(&self) -> &[f64] {
        &self.radii[..self.len]
    }

    fn largest(&self) -> f64 {
        self.as_slice().iter().copied().fold(0.0, f64::max)
    }
}

impl From<f64> for NormalRadii {
    fn from(r: f64) -> NormalRadii {
        NormalRadii::one(r)
    }
}

/// Parameters of [`m3c2`] (all lengths are radii / half-lengths, as in py4dgeo).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct M3c2Params {
    /// Neighbourhood radii (strict d < r) in epoch 1 around each core point for its normal; with
    /// several, each core point uses the most planar one (see [`m3c2`]).
    pub normal_radii: NormalRadii,
    /// Cylinder radius (d_axis ≤ r).
    pub cylinder_radius: f64,
    /// Cylinder half-length along the normal; py4dgeo raises it to `cylinder_radius` when smaller.
    pub max_distance: f64,
    /// Added to the LoD95 before scaling by 1.96.
    pub registration_error: f64,
    pub orientation: Orientation,
}

impl Default for M3c2Params {
    fn default() -> Self {
        M3c2Params {
            normal_radii: NormalRadii::one(1.0),
            cylinder_radius: 0.5,
            max_distance: 2.0,
            registration_error: 0.0,
            orientation: Orientation::Up,
        }
    }
}

impl M3c2Params {
    pub fn validate(&self) -> Result<(), AlgoError> {
        NormalRadii::new(self.normal_radii.as_slice())?;
        for (name, v) in [
            ("cylinderRadius", self.cylinder_radius),
            ("maxDistance", self.max_distance),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(AlgoError::InvalidInput(format!(
                    "{name} must be > 0, got {v}"
                )));
            }
        }
        let e = self.registration_error;
        if !(e.is_finite() && e >= 0.0) {
            return Err(AlgoError::InvalidInput(format!(
                "registrationError must be >= 0, got {e}"
            )));
        }
        Ok(())
    }
}

/// M3C2 at every core point. Vectors are indexed like the core points; NaN where undefined.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct M3c2Result {
    /// Mean of epoch 2 minus mean of epoch 1 along the normal; NaN when a cylinder is empty.
    pub distance: Vec<f64>,
    /// LoD95 = 1.96·(√(σ1²/n1 + σ2²/n2) + registrationError); NaN when n1 or n2 < 2.
    pub lod: Vec<f64>,
    /// Sample standard deviations of the cylinder points along the normal.
    pub spread1: Vec<f64>,
    pub spread2: Vec<f64>,
    pub n1: Vec<u32>,
    pub n2: Vec<u32>,
    /// Unit normal per core point (NaN when no neighbourhood is planar enough to define one).
    pub normals: Vec<[f64; 3]>,
    /// The normal radius chosen per core point (NaN where the normal is undefined).
    pub normal_scale: Vec<f64>,
}

impl M3c2Result {
    /// |distance| > lod, false where either is NaN.
    pub fn significant(&self) -> Vec<bool> {
        self.distance
            .iter()
            .zip(&self.lod)
            .map(|(d, l)| d.abs() > *l)
            .collect()
    }
}

/// A shared origin for several clouds: the centre of the first cloud's finite bounds. Working in
/// coordinates relative to it keeps covariances and projections exact at UTM scale.
pub fn shared_origin(clouds: &[&[[f64; 3]]]) -> [f64; 3] {
    for c in clouds {
        if let Some((lo, hi)) = finite_bounds(c) {
            return [
                (lo[0] + hi[0]) / 2.0,
                (lo[1] + hi[1]) / 2.0,
                (lo[2] + hi[2]) / 2.0,
            ];
        }
    }
    [0.0; 3]
}

/// `points − origin`, non-finite points kept as they are (they stay non-finite).
pub fn centred(points: &[[f64; 3]], origin: [f64; 3]) -> Vec<[f64; 3]> {
    points
        .iter()
        .map(|p| [p[0] - origin[0], p[1] - origin[1], p[2] - origin[2]])
        .collect()
}

/// M3C2 (Lague et al. 2013) with py4dgeo 1.2's conventions, on the ALREADY CENTRED epochs and core
/// points (see [`shared_origin`]):
/// - the normal of a core point is the smallest eigenvector of the sample covariance of the epoch-1
///   points with d < r, for the radius r of `normal_radii` whose neighbourhood is the most planar:
///   the highest planarity (λ1−λ0)/λ2 (eigenvalues ascending), the first radius in the given
///   order on ties, and none at all unless the planarity is > 0 (py4dgeo's
///   `compute_multiscale_directions`); oriented by `orientation`, and its radius is reported;
/// - a cylinder holds the points with distance to the axis ≤ cylinderRadius and |projection| ≤
///   the half-length max(maxDistance, cylinderRadius);
/// - distance = mean projection in epoch 2 − mean projection in epoch 1, spread = sample standard
///   deviation of the projections, LoD95 as in [`M3c2Result::lod`].
pub fn m3c2(
    epoch1: &KdIndex,
    epoch2: &KdIndex,
    core: &[[f64; 3]],
    params: &M3c2Params,
    progress: &dyn Progress,
) -> Result<M3c2Result, AlgoError> {
    params.validate()?;
    // One visiting order serves both passes over the core points.
    let order = leaf_order(core)?;
    let (normals, normal_scale): (Vec<[f64; 3]>, Vec<f64>) =
        core_normals(epoch1, core, &order, params, progress)?
            .into_iter()
            .unzip();
    let per_core = par_map_in_order(
        &order,
        core.len(),
        [Moments::default(); 2],
        progress,
        "m3c2: cylinders",
        |i| {
            let n = normals[i];
            if !is_finite3(&n) {
                return [Moments::default(); 2];
            }
            [
                cylinder_moments(epoch1, &core[i], &n, params),
                cylinder_moments(epoch2, &core[i], &n, params),
            ]
        },
    )?;
    let mut out = M3c2Result {
        normals,
        normal_scale,
        ..Default::default()
    };
    for [a, b] in per_core {
        let (v1, v2) = (a.sample_variance(), b.sample_variance());
        out.distance.push(b.mean() - a.mean());
        out.lod
            .push(1.96 * ((v1 / a.n as f64 + v2 / b.n as f64).sqrt() + params.registration_error));
        out.spread1.push(v1.sqrt());
        out.spread2.push(v2.sqrt());
        out.n1.push(a.n);
        out.n2.push(b.n);
    }
    Ok(out)
}

/// py4dgeo's `compute_multiscale_directions`: per core point, (normal, chosen radius), NaN when no
/// scale defines one. One ball query at the largest radius serves every scale.
fn core_normals(
    epoch1: &KdIndex,
    core: &[[f64; 3]],
    order: &[u32],
    params: &M3c2Params,
    progress: &dyn Progress,
) -> Result<Vec<([f64; 3], f64)>, AlgoError> {
    const NONE: ([f64; 3], f64) = ([f64::NAN; 3], f64::NAN);
    let pts = epoch1.points();
    let radii = params.normal_radii.as_slice();
    let largest = params.normal_radii.largest();
    let ids = epoch1.slot_ids();
    par_map_in_order(order, core.len(), NONE, progress, "m3c2: normals", |i| {
        let q = &core[i];
        let mut hood = Vec::new();
        epoch1.radius_visit_slots(q, largest * largest, |s, d2| {
            hood.push((ids[s as usize], s, d2))
        });
        // Summed in input order, not the kd-tree's: a tile's own tree then gives the same sums
        // (tiled M3C2 equals the whole cloud's bit for bit).
        hood.sort_unstable_by_key(|h| h.0);
        let mut best: Option<(f64, [f64; 3], f64)> = None;
        for &r in radii {
            let r2 = r * r;
            let within = hood.iter().filter(|h| h.2 < r2).map(|h| pts[h.1 as usize]);
            // The population covariance has the sample covariance's eigenvectors and planarity.
            let Some((vals, vecs)) = covariance_eigen(within) else {
                continue;
            };
            let planarity = (vals[1] - vals[0]) / vals[2];
            // NaN planarity (a degenerate neighbourhood) defines no normal; ties keep the first.
            if planarity > best.map_or(0.0, |b| b.0) {
                best = Some((planarity, vecs[0], r));
            }
        }
        let Some((_, n, r)) = best else {
            return NONE;
        };
        let towards = match params.orientation {
            Orientation::Up => [0.0, 0.0, 1.0],
            Orientation::Viewpoint(v) => [v[0] - q[0], v[1] - q[1], v[2] - q[2]],
            Orientation::None => return (n, r),
        };
        if dot(&n, &towards) < 0.0 {
            ([-n[0], -n[1], -n[2]], r)
        } else {
            (n, r)
        }
    })
}

#[inline]
fn dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Count, mean and sum of squared deviations (Welford) of projections onto a normal.
#[derive(Debug, Clone, Copy, Default)]
struct Moments {
    n: u32,
    mean: f64,
    m2: f64,
}

impl Moments {
    fn push(&mut self, t: f64) {
        self.n += 1;
        let d = t - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d * (t - self.mean);
    }
    fn mean(&self) -> f64 {
        if self.n == 0 { f64::NAN } else { self.mean }
    }
    /// Sample variance (n − 1); NaN below two values, as py4dgeo's 0/0.
    fn sample_variance(&self) -> f64 {
        if self.n < 2 {
            f64::NAN
        } else {
            self.m2 / (self.n - 1) as f64
        }
    }
}

/// Projections of the cylinder points of `index` around core point `c` along unit normal `n`.
/// The cylinder is cut into N = ⌈L/r⌉ slabs (py4dgeo's scheme), each covered by one ball query; a
/// point is counted by the slab its projection falls in, so no point is counted twice.
fn cylinder_moments(index: &KdIndex, c: &[f64; 3], n: &[f64; 3], params: &M3c2Params) -> Moments {
    let r = params.cylinder_radius;
    let half = params.max_distance.max(r);
    let slabs = (half / r).ceil().max(1.0);
    let slab_half = half / slabs;
    // The ball must contain the whole slab; strict `d < ball` needs a hair of slack.
    let ball2 = (r * r + slab_half * slab_half) * (1.0 + 1e-12);
    let slab_count = slabs as usize;
    let pts = index.points();
    let ids = index.slot_ids();
    thread_local! { static HITS: std::cell::RefCell<Vec<(u32, f64)>> = const { std::cell::RefCell::new(Vec::new()) }; }
    HITS.with(|h| {
        let mut hits = h.borrow_mut();
        hits.clear();
        for k in 0..slab_count {
            let offset = (2.0 * k as f64 + 1.0 - slabs) * slab_half;
            let mid = [
                c[0] + offset * n[0],
                c[1] + offset * n[1],
                c[2] + offset * n[2],
            ];
            index.radius_visit_slots(&mid, ball2, |s, _| {
                let p = &pts[s as usize];
                let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
                let t = dot(&d, n);
                if t.abs() > half {
                    return;
                }
                let own = (((t + half) / (2.0 * slab_half)) as usize).min(slab_count - 1);
                if own != k {
                    return;
                }
                let axis2 = dot(&d, &d) - t * t;
                if axis2 <= r * r {
                    hits.push((ids[s as usize], t));
                }
            });
        }
        // Welford's sums depend on the order: input order, as for the normals.
        hits.sort_unstable_by_key(|h| h.0);
        let mut m = Moments::default();
        for &(_, t) in hits.iter() {
            m.push(t);
        }
        m
    })
}

/// Parameters of [`change_regions`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegionParams {
    /// DBSCAN radius over the significant core points (strict d < eps).
    pub eps: f64,
    /// DBSCAN minimum neighbourhood, the point itself included.
    pub min_points: usize,
}

/// One cluster of significant change.
#[derive(Debug, Clone, PartialEq)]
pub struct ChangeRegion {
    /// Cluster number (0.. in order of the first core point by index).
    pub id: usize,
    pub count: usize,
    pub min: [f64; 3],
    pub max: [f64; 3],
    pub centroid: [f64; 3],
    pub mean_change: f64,
    /// The change of largest magnitude, with its sign.
    pub max_change: f64,
}

/// Clusters of significant change: DBSCAN over the core points flagged `significant` (with a
/// finite distance), each reported with its bounding box, count, mean and largest change.
/// Regions come largest first; ties keep the DBSCAN numbering.
pub fn change_regions(
    core: &[[f64; 3]],
    distance: &[f64],
    significant: &[bool],
    params: RegionParams,
    progress: &dyn Progress,
) -> Result<Vec<ChangeRegion>, AlgoError> {
    let chosen: Vec<usize> = (0..core.len())
        .filter(|&i| significant[i] && distance[i].is_finite() && is_finite3(&core[i]))
        .collect();
    if chosen.is_empty() {
        return Ok(Vec::new());
    }
    let pts: Vec<[f64; 3]> = chosen.iter().map(|&i| core[i]).collect();
    let labels = dbscan(
        &pts,
        DbscanParams {
            eps: params.eps,
            min_points: params.min_points,
        },
        progress,
    )?;
    let clusters = labels.iter().copied().max().unwrap_or(-1) + 1;
    let mut regions: Vec<ChangeRegion> = (0..clusters as usize)
        .map(|id| ChangeRegion {
            id,
            count: 0,
            min: [f64::INFINITY; 3],
            max: [f64::NEG_INFINITY; 3],
            centroid: [0.0; 3],
            mean_change: 0.0,
            max_change: 0.0,
        })
        .collect();
    for (k, &l) in labels.iter().enumerate() {
        let Some(r) = usize::try_from(l).ok().and_then(|l| regions.get_mut(l)) else {
            continue;
        };
        let p = pts[k];
        let d = distance[chosen[k]];
        r.count += 1;
        for (a, &c) in p.iter().enumerate() {
            r.min[a] = r.min[a].min(c);
            r.max[a] = r.max[a].max(c);
            r.centroid[a] += c;
        }
        r.mean_change += d;
        if d.abs() > r.max_change.abs() {
            r.max_change = d;
        }
    }
    for r in &mut regions {
        let n = r.count as f64;
        r.centroid = r.centroid.map(|c| c / n);
        r.mean_change /= n;
    }
    regions.sort_by(|a, b| b.count.cmp(&a.count).then(a.id.cmp(&b.id)));
    Ok(regions)
}

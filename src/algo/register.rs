//! Rigid registration: Open3D 0.20's ICP (point-to-point, point-to-plane, generalized) with its
//! convergence rule and information matrix, and changeDetection's point-to-plane `icp`.

use nalgebra::{Matrix3, Matrix6, SymmetricEigen, Vector3, Vector6};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::change::{centred, shared_origin};
use super::features::{SearchParams, local_shapes};
use super::spatial::{CHUNK, KdIndex, SlotNeighbor, finite_bounds, is_finite3};
use super::{AlgoError, Progress};

/// A 4×4 rigid transform, row-major: `p' = R p + t` with R = m[0..3][0..3], t = m[0..3][3].
pub type Transform = [[f64; 4]; 4];

pub const IDENTITY: Transform = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

/// Parameters of [`icp`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpParams {
    /// Largest source–target distance of a correspondence (strict d < maxCorrespondence).
    pub max_correspondence: f64,
    pub max_iterations: usize,
    /// Stop when fitness and RMSE both change by less than these between iterations (Open3D's
    /// `relative_fitness` / `relative_rmse`, which are absolute differences despite the name).
    pub relative_fitness: f64,
    pub relative_rmse: f64,
    /// Target normals: the `normalNeighbors` nearest target points (the point included).
    pub normal_neighbors: usize,
}

impl Default for IcpParams {
    fn default() -> Self {
        IcpParams {
            max_correspondence: 1.0,
            max_iterations: 50,
            relative_fitness: 1e-9,
            relative_rmse: 1e-9,
            normal_neighbors: 30,
        }
    }
}

/// What ICP found.
#[derive(Debug, Clone, PartialEq)]
pub struct IcpResult {
    /// Maps the source onto the target, in the input coordinates.
    pub transform: Transform,
    /// Correspondences / finite source points, after the last iteration.
    pub fitness: f64,
    /// Point-to-plane RMSE of the correspondences after the last iteration (Open3D's `inlier_rmse`).
    pub rmse: f64,
    /// Iterations run (each one solves one linearised least-squares step).
    pub iterations: usize,
    /// True when the convergence criteria were met before `max_iterations`.
    pub converged: bool,
}

/// Applies `t` to every point (non-finite points stay non-finite).
pub fn apply(points: &[[f64; 3]], t: &Transform) -> Vec<[f64; 3]> {
    points.iter().map(|p| apply_one(t, p)).collect()
}

#[inline]
fn apply_one(t: &Transform, p: &[f64; 3]) -> [f64; 3] {
    let mut q = [0.0; 3];
    for (r, out) in q.iter_mut().enumerate() {
        *out = t[r][0] * p[0] + t[r][1] * p[1] + t[r][2] * p[2] + t[r][3];
    }
    q
}

/// `a · b`: `b` first, then `a`.
pub fn compose(a: &Transform, b: &Transform) -> Transform {
    let mut m = [[0.0; 4]; 4];
    for (r, row) in m.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = (0..4).map(|k| a[r][k] * b[k][c]).sum();
        }
    }
    m
}

/// Open3D's `TransformVector6dToMatrix4d`: R = Rz(γ)·Ry(β)·Rx(α), then the translation.
fn twist_to_transform(x: &Vector6<f64>) -> Transform {
    let r = nalgebra::Rotation3::from_euler_angles(x[0], x[1], x[2]);
    let m: Matrix3<f64> = *r.matrix();
    let mut t = IDENTITY;
    for (i, row) in t.iter_mut().enumerate().take(3) {
        for j in 0..3 {
            row[j] = m[(i, j)];
        }
        row[3] = x[3 + i];
    }
    t
}

/// Sums of one pass over the correspondences.
#[derive(Clone, Copy)]
struct Normal6 {
    ata: Matrix6<f64>,
    atb: Vector6<f64>,
    r2: f64,
    n: usize,
}

impl Normal6 {
    fn zero() -> Normal6 {
        Normal6 {
            ata: Matrix6::zeros(),
            atb: Vector6::zeros(),
            r2: 0.0,
            n: 0,
        }
    }
    fn add(mut self, o: Normal6) -> Normal6 {
        self.ata += o.ata;
        self.atb += o.atb;
        self.r2 += o.r2;
        self.n += o.n;
        self
    }
}

/// Point-to-plane ICP of `source` onto `target`, starting from the identity (changeDetection's
/// `align`). Both clouds are centred on the target's bounding-box centre, and each step is
/// linearised about it, so UTM coordinates lose nothing; the returned transform is in the input
/// coordinates. Unlike [`register`], `rmse` is the point-to-plane residual and the target normals
/// always come from `normalNeighbors` nearest points.
pub fn icp(
    source: &[[f64; 3]],
    target: &[[f64; 3]],
    params: &IcpParams,
    progress: &dyn Progress,
) -> Result<IcpResult, AlgoError> {
    let mc = params.max_correspondence;
    if !(mc.is_finite() && mc > 0.0) {
        return Err(AlgoError::InvalidInput(format!(
            "maxCorrespondence must be > 0, got {mc}"
        )));
    }
    if params.max_iterations == 0 {
        return Err(AlgoError::InvalidInput(
            "maxIterations must be >= 1, got 0".into(),
        ));
    }
    let setup = Setup {
        estimation: Estimation::PointToPlane,
        metric: Metric::PlaneResidual,
        pivot: Pivot::Centre,
        max_correspondence: mc,
        epsilon: 1e-3,
        normal_neighbors: params.normal_neighbors.max(3),
    };
    let run = Engine::new(&setup, Cloud::bare(source), Cloud::bare(target), progress)?.iterate(
        &IDENTITY,
        params.max_iterations,
        params.relative_fitness,
        params.relative_rmse,
        progress,
    )?;
    Ok(IcpResult {
        transform: run.transform,
        fitness: run.fitness,
        rmse: run.inlier_rmse,
        iterations: run.iterations,
        converged: run.converged,
    })
}

/// How each ICP step estimates its update from the correspondences (Open3D 0.20's estimations).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub enum Estimation {
    /// `TransformationEstimationPointToPoint` (Umeyama without scaling), Open3D's default.
    #[default]
    PointToPoint,
    /// `TransformationEstimationPointToPlane`: one linearised least-squares step on the
    /// point-to-plane residuals; needs target normals.
    PointToPlane,
    /// `registration_generalized_icp` (`TransformationEstimationForGeneralizedICP`): plane-to-plane,
    /// with per-point covariances made from the normals of both clouds.
    Generalized,
}

/// Parameters of [`register`] (Open3D's `registration_icp` / `registration_generalized_icp`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegisterParams {
    pub estimation: Estimation,
    /// Largest source–target distance of a correspondence, strict (d < maxCorrespondence).
    pub max_correspondence: f64,
    /// Applied to the source before the first iteration; the result includes it.
    pub initial: Transform,
    /// Stop once fitness and inlier RMSE both change by less than these (absolute differences, as
    /// in Open3D's `ICPConvergenceCriteria`; defaults 1e-6).
    pub relative_fitness: f64,
    pub relative_rmse: f64,
    /// Most updates (default 30); 0 only evaluates `initial`.
    pub max_iterations: usize,
    /// Generalized ICP: the covariance of a point is diag(epsilon, 1, 1) turned onto its normal
    /// (default 1e-3).
    pub epsilon: f64,
    /// Normals of a cloud that has none: its `normalNeighbors` nearest points, the point included
    /// (`None`: Open3D's 30 for the point-to-plane target, 20 for generalized ICP).
    pub normal_neighbors: Option<usize>,
}

impl Default for RegisterParams {
    fn default() -> Self {
        RegisterParams {
            estimation: Estimation::PointToPoint,
            max_correspondence: 1.0,
            initial: IDENTITY,
            relative_fitness: 1e-6,
            relative_rmse: 1e-6,
            max_iterations: 30,
            epsilon: 1e-3,
            normal_neighbors: None,
        }
    }
}

/// One input of [`register`]: positions and, when the cloud has them, normals.
#[derive(Debug, Clone, Copy)]
pub struct Cloud<'a> {
    pub positions: &'a [[f64; 3]],
    pub normals: Option<&'a [[f64; 3]]>,
}

impl<'a> Cloud<'a> {
    /// A cloud without normals.
    pub fn bare(positions: &'a [[f64; 3]]) -> Cloud<'a> {
        Cloud {
            positions,
            normals: None,
        }
    }
}

/// What [`register`] found, as Open3D's `RegistrationResult` plus what it does not report.
#[derive(Debug, Clone, PartialEq)]
pub struct Registration {
    /// Maps the source onto the target, in the input coordinates (`initial` included).
    pub transform: Transform,
    /// Correspondences / finite source points, at `transform`.
    pub fitness: f64,
    /// RMSE of the correspondence distances at `transform` (Open3D's `inlier_rmse`).
    pub inlier_rmse: f64,
    /// Size of the correspondence set at `transform`.
    pub correspondences: usize,
    /// Updates applied.
    pub iterations: usize,
    /// True when the convergence criteria stopped the loop (false: `maxIterations` did, or a step
    /// had no solution, such as point-to-plane with fewer than 6 correspondences).
    pub converged: bool,
    /// Open3D's `get_information_matrix_from_point_clouds` at `transform`, row-major: built from
    /// the target points of the correspondences in the input coordinates (so it depends on where
    /// the origin is, as Open3D's does).
    pub information: [[f64; 6]; 6],
}

/// Open3D 0.20's `registration_icp` (estimation point-to-point or point-to-plane) and
/// `registration_generalized_icp` of `source` onto `target`, with its convergence rule.
///
/// The arithmetic runs on coordinates centred on the target's bounding-box centre, so UTM inputs
/// keep their precision. Each step is linearised about the input's coordinate origin, as Open3D
/// does, while that origin lies within 10 bounding-box diagonals of the target; farther away (UTM)
/// about the bounding-box centre, where Open3D's steps fall apart (a small rotation about a pivot
/// thousands of kilometres away is a large translation error). Both converge to the same alignment.
/// Non-finite points take no part; fitness counts finite source points.
pub fn register(
    source: Cloud,
    target: Cloud,
    params: &RegisterParams,
    progress: &dyn Progress,
) -> Result<Registration, AlgoError> {
    let p = params;
    let invalid = |field: &'static str, message: String| AlgoError::InvalidParam { field, message };
    if !(p.max_correspondence.is_finite() && p.max_correspondence > 0.0) {
        return Err(invalid(
            "maxCorrespondence",
            format!("must be a finite number > 0, got {}", p.max_correspondence),
        ));
    }
    for (field, v) in [
        ("relativeFitness", p.relative_fitness),
        ("relativeRmse", p.relative_rmse),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(invalid(
                field,
                format!("must be a finite number >= 0, got {v}"),
            ));
        }
    }
    if !(p.epsilon.is_finite() && p.epsilon > 0.0) {
        return Err(invalid(
            "epsilon",
            format!("must be a finite number > 0, got {}", p.epsilon),
        ));
    }
    if !p.initial.iter().flatten().all(|v| v.is_finite()) {
        return Err(invalid("initial", "must be finite".into()));
    }
    let k = p.normal_neighbors.unwrap_or(match p.estimation {
        Estimation::Generalized => 20,
        _ => 30,
    });
    if k < 3 {
        return Err(invalid("normalNeighbors", format!("must be >= 3, got {k}")));
    }
    let setup = Setup {
        estimation: p.estimation,
        metric: Metric::Distance,
        pivot: Pivot::Open3d,
        max_correspondence: p.max_correspondence,
        epsilon: p.epsilon,
        normal_neighbors: k,
    };
    let engine = Engine::new(&setup, source, target, progress)?;
    let run = engine.iterate(
        &p.initial,
        p.max_iterations,
        p.relative_fitness,
        p.relative_rmse,
        progress,
    )?;
    let information = information_matrix(target.positions, engine.index.slot_ids(), &run.matches);
    Ok(Registration {
        transform: run.transform,
        fitness: run.fitness,
        inlier_rmse: run.inlier_rmse,
        correspondences: run.matches.pairs.len(),
        iterations: run.iterations,
        converged: run.converged,
        information,
    })
}

/// Open3D's `GetInformationMatrixFromPointClouds` from a correspondence set: Σ GᵀG over the target
/// points (x, y, z) of the correspondences, G's rows (0, z, −y, 1, 0, 0), (−z, 0, x, 0, 1, 0),
/// (y, −x, 0, 0, 0, 1).
fn information_matrix(target: &[[f64; 3]], slot_ids: &[u32], m: &Matches) -> [[f64; 6]; 6] {
    let mut gtg = Matrix6::<f64>::zeros();
    for &(_, slot) in &m.pairs {
        let [x, y, z] = target[slot_ids[slot as usize] as usize];
        for g in [
            Vector6::new(0.0, z, -y, 1.0, 0.0, 0.0),
            Vector6::new(-z, 0.0, x, 0.0, 1.0, 0.0),
            Vector6::new(y, -x, 0.0, 0.0, 0.0, 1.0),
        ] {
            gtg += g * g.transpose();
        }
    }
    std::array::from_fn(|i| std::array::from_fn(|j| gtg[(i, j)]))
}

/// What the inlier RMSE measures: Open3D's correspondence distance, or (changeDetection's `icp`)
/// the point-to-plane residual.
#[derive(Clone, Copy, PartialEq)]
enum Metric {
    Distance,
    PlaneResidual,
}

/// The point each step's rotation is linearised about.
#[derive(Clone, Copy, PartialEq)]
enum Pivot {
    /// The input's coordinate origin (Open3D's), unless it is far from the target (see [`register`]).
    Open3d,
    /// The target's bounding-box centre.
    Centre,
}

struct Setup {
    estimation: Estimation,
    metric: Metric,
    pivot: Pivot,
    max_correspondence: f64,
    epsilon: f64,
    normal_neighbors: usize,
}

/// A correspondence set: (finite source point, target slot), in source order.
struct Matches {
    pairs: Vec<(u32, u32)>,
    err2: f64,
}

struct Run {
    transform: Transform,
    fitness: f64,
    inlier_rmse: f64,
    iterations: usize,
    converged: bool,
    matches: Matches,
}

/// The clouds prepared once: centred, indexed, with the normals or covariances the estimation needs.
struct Engine {
    origin: [f64; 3],
    /// The linearisation pivot, in centred coordinates.
    pivot: [f64; 3],
    estimation: Estimation,
    metric: Metric,
    bound2: f64,
    /// Finite source points, centred, and (generalized) their covariances in the same order.
    src: Vec<[f64; 3]>,
    src_cov: Vec<Matrix3<f64>>,
    index: KdIndex,
    /// By target slot: normals (point-to-plane, or the residual metric) and covariances (generalized).
    slot_normals: Vec<[f64; 3]>,
    slot_cov: Vec<Matrix3<f64>>,
}

impl Engine {
    fn new(
        s: &Setup,
        source: Cloud,
        target: Cloud,
        progress: &dyn Progress,
    ) -> Result<Engine, AlgoError> {
        let origin = shared_origin(&[target.positions, source.positions]);
        let tgt = centred(target.positions, origin);
        let src_all = centred(source.positions, origin);
        let index = KdIndex::new(&tgt)?;
        if index.is_empty() || !src_all.iter().any(is_finite3) {
            return Err(AlgoError::InvalidInput(
                "registration needs finite points in both clouds".into(),
            ));
        }
        let far = match finite_bounds(target.positions) {
            Some((lo, hi)) => {
                let diag = Vector3::from(hi) - Vector3::from(lo);
                Vector3::from(origin).norm() > 10.0 * diag.norm()
            }
            None => true,
        };
        let pivot = if s.pivot == Pivot::Open3d && !far {
            [-origin[0], -origin[1], -origin[2]]
        } else {
            [0.0; 3]
        };
        let generalized = s.estimation == Estimation::Generalized;
        let target_normals = if generalized
            || s.estimation == Estimation::PointToPlane
            || s.metric == Metric::PlaneResidual
        {
            Some(normals_of(
                &tgt,
                target.normals,
                s.normal_neighbors,
                progress,
            )?)
        } else {
            None
        };
        let source_normals = if generalized {
            Some(normals_of(
                &src_all,
                source.normals,
                s.normal_neighbors,
                progress,
            )?)
        } else {
            None
        };
        let mut src = Vec::with_capacity(src_all.len());
        let mut src_cov = Vec::new();
        for (i, p) in src_all.iter().enumerate() {
            if is_finite3(p) {
                src.push(*p);
                if let Some(n) = &source_normals {
                    src_cov.push(gicp_covariance(&n[i], s.epsilon));
                }
            }
        }
        let by_slot = |v: &[[f64; 3]]| -> Vec<[f64; 3]> {
            index.slot_ids().iter().map(|&i| v[i as usize]).collect()
        };
        let slot_normals = target_normals.as_deref().map(by_slot).unwrap_or_default();
        let slot_cov = if generalized {
            slot_normals
                .iter()
                .map(|n| gicp_covariance(n, s.epsilon))
                .collect()
        } else {
            Vec::new()
        };
        Ok(Engine {
            origin,
            pivot,
            estimation: s.estimation,
            metric: s.metric,
            bound2: s.max_correspondence * s.max_correspondence,
            src,
            src_cov,
            index,
            slot_normals,
            slot_cov,
        })
    }

    /// Open3D's `RegistrationICP` loop from `initial` (input coordinates).
    fn iterate(
        &self,
        initial: &Transform,
        max_iterations: usize,
        relative_fitness: f64,
        relative_rmse: f64,
        progress: &dyn Progress,
    ) -> Result<Run, AlgoError> {
        let mut t = centre(initial, self.origin);
        let mut matches = self.correspond(&t, progress)?;
        let (mut fitness, mut rmse) = self.score(&matches);
        let mut iterations = 0;
        let mut converged = false;
        while iterations < max_iterations {
            let Some(update) = self.update(&t, &matches, progress)? else {
                break;
            };
            t = compose(&update, &t);
            iterations += 1;
            progress.report(iterations as f64 / max_iterations as f64, "icp");
            matches = self.correspond(&t, progress)?;
            let (f, r) = self.score(&matches);
            let done = (f - fitness).abs() < relative_fitness && (r - rmse).abs() < relative_rmse;
            (fitness, rmse) = (f, r);
            if done {
                converged = true;
                break;
            }
        }
        Ok(Run {
            transform: uncentre(&t, self.origin),
            fitness,
            inlier_rmse: rmse,
            iterations,
            converged,
            matches,
        })
    }

    fn score(&self, m: &Matches) -> (f64, f64) {
        let n = m.pairs.len();
        if n == 0 {
            (0.0, 0.0)
        } else {
            (n as f64 / self.src.len() as f64, (m.err2 / n as f64).sqrt())
        }
    }

    /// The nearest target point of every source point moved by `t`, if nearer than the bound.
    fn correspond(&self, t: &Transform, progress: &dyn Progress) -> Result<Matches, AlgoError> {
        thread_local! { static BUF: std::cell::RefCell<Vec<SlotNeighbor>> = const { std::cell::RefCell::new(Vec::new()) }; }
        let parts: Vec<Matches> = self
            .src
            .par_chunks(CHUNK)
            .enumerate()
            .map(|(c, chunk)| {
                progress.check()?;
                let mut m = Matches {
                    pairs: Vec::with_capacity(chunk.len()),
                    err2: 0.0,
                };
                BUF.with(|b| {
                    let mut nb = b.borrow_mut();
                    for (k, s) in chunk.iter().enumerate() {
                        let p = apply_one(t, s);
                        self.index.knn_slots(&p, 1, Some(self.bound2), &mut nb);
                        let Some(hit) = nb.first() else { continue };
                        m.err2 += match self.metric {
                            Metric::Distance => hit.dist2,
                            Metric::PlaneResidual => {
                                let q = self.index.points()[hit.slot as usize];
                                let n = self.slot_normals[hit.slot as usize];
                                let r = (p[0] - q[0]) * n[0]
                                    + (p[1] - q[1]) * n[1]
                                    + (p[2] - q[2]) * n[2];
                                r * r
                            }
                        };
                        m.pairs.push(((c * CHUNK + k) as u32, hit.slot));
                    }
                });
                Ok(m)
            })
            .collect::<Result<_, AlgoError>>()?;
        let mut all = Matches {
            pairs: Vec::with_capacity(parts.iter().map(|m| m.pairs.len()).sum()),
            err2: 0.0,
        };
        for m in parts {
            all.pairs.extend(m.pairs);
            all.err2 += m.err2;
        }
        Ok(all)
    }

    /// One estimation step on the correspondences of `t`: the update to compose onto it (centred
    /// coordinates), or `None` when the step has no solution.
    fn update(
        &self,
        t: &Transform,
        m: &Matches,
        progress: &dyn Progress,
    ) -> Result<Option<Transform>, AlgoError> {
        if m.pairs.is_empty() {
            return Ok(None);
        }
        let tpts = self.index.points();
        let moved = |i: u32| Vector3::from(apply_one(t, &self.src[i as usize]));
        let target = |s: u32| Vector3::from(tpts[s as usize]);
        if self.estimation == Estimation::PointToPoint {
            return Ok(Some(umeyama(m, moved, target)));
        }
        if self.estimation == Estimation::PointToPlane && m.pairs.len() < 6 {
            return Ok(None);
        }
        let q = Vector3::from(self.pivot);
        let rot = Matrix3::from_fn(|i, j| t[i][j]);
        let sums = m
            .pairs
            .par_chunks(CHUNK)
            .map(|chunk| {
                progress.check()?;
                let mut acc = Normal6::zero();
                for &(i, s) in chunk {
                    let p = moved(i);
                    let d = p - target(s);
                    let a = p - q;
                    if self.estimation == Estimation::PointToPlane {
                        let n = Vector3::from(self.slot_normals[s as usize]);
                        let c = a.cross(&n);
                        let j = Vector6::new(c[0], c[1], c[2], n[0], n[1], n[2]);
                        let r = d.dot(&n);
                        acc.ata += j * j.transpose();
                        acc.atb += j * r;
                    } else {
                        let cs = rot * self.src_cov[i as usize] * rot.transpose();
                        let Some(w) = inverse_sqrt(&(self.slot_cov[s as usize] + cs)) else {
                            continue;
                        };
                        let mut j = nalgebra::Matrix3x6::<f64>::zeros();
                        j.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-skew(&a)));
                        j.fixed_view_mut::<3, 3>(0, 3)
                            .copy_from(&Matrix3::identity());
                        let j = w * j;
                        let r = w * d;
                        acc.ata += j.transpose() * j;
                        acc.atb += j.transpose() * r;
                    }
                }
                Ok(acc)
            })
            .try_reduce(Normal6::zero, |a, b| Ok(a.add(b)))?;
        let Some(x) = sums.ata.cholesky().map(|c| c.solve(&(-sums.atb))) else {
            return Ok(None);
        };
        if !x.iter().all(|v| v.is_finite()) {
            return Ok(None);
        }
        // The twist moves points about the pivot: p ↦ R (p − q) + q + t.
        let mut u = twist_to_transform(&x);
        let r = Matrix3::from_fn(|i, j| u[i][j]);
        let shift = q - r * q;
        for (i, row) in u.iter_mut().enumerate().take(3) {
            row[3] += shift[i];
        }
        Ok(Some(u))
    }
}

/// Eigen's `umeyama` without scaling on the correspondences: R = U S Vᵀ of the cross-covariance
/// Σ (q − q̄)(p − p̄)ᵀ / n, S flipping the smallest singular direction when det U · det V < 0.
fn umeyama(
    m: &Matches,
    moved: impl Fn(u32) -> Vector3<f64>,
    target: impl Fn(u32) -> Vector3<f64>,
) -> Transform {
    let n = m.pairs.len() as f64;
    let (mut ps, mut qs) = (Vector3::zeros(), Vector3::zeros());
    for &(i, s) in &m.pairs {
        ps += moved(i);
        qs += target(s);
    }
    let (pm, qm) = (ps / n, qs / n);
    let mut sigma = Matrix3::<f64>::zeros();
    for &(i, s) in &m.pairs {
        sigma += (target(s) - qm) * (moved(i) - pm).transpose();
    }
    sigma /= n;
    let svd = sigma.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return IDENTITY;
    };
    let mut s = Vector3::new(1.0, 1.0, 1.0);
    if u.determinant() * v_t.determinant() < 0.0 {
        let sv = svd.singular_values;
        let smallest = (0..3).fold(0, |k, i| if sv[i] < sv[k] { i } else { k });
        s[smallest] = -1.0;
    }
    let r = u * Matrix3::from_diagonal(&s) * v_t;
    let t = qm - r * pm;
    let mut out = IDENTITY;
    for (i, row) in out.iter_mut().enumerate().take(3) {
        for j in 0..3 {
            row[j] = r[(i, j)];
        }
        row[3] = t[i];
    }
    out
}

/// Normals for every point: the given ones when they are finite wherever the point is, else
/// estimated from the `k` nearest points (sign as the eigen-solver leaves it).
fn normals_of(
    centred_positions: &[[f64; 3]],
    given: Option<&[[f64; 3]]>,
    k: usize,
    progress: &dyn Progress,
) -> Result<Vec<[f64; 3]>, AlgoError> {
    if let Some(n) = given
        && n.len() == centred_positions.len()
        && centred_positions
            .iter()
            .zip(n)
            .all(|(p, n)| !is_finite3(p) || is_finite3(n))
    {
        return Ok(n.to_vec());
    }
    let shapes = local_shapes(
        centred_positions,
        SearchParams {
            radius: None,
            max_nn: k,
        },
        progress,
    )?;
    Ok(shapes.iter().map(|s| s.normal).collect())
}

/// Open3D's generalized-ICP covariance of a point with normal `n`: Rx · diag(ε, 1, 1) · Rxᵀ with
/// Rx the rotation taking e1 onto n, and the identity for Rx when n is within ~8° of −e1 (Open3D's
/// `GetRotationFromE1ToX`, kept so that such points match it).
fn gicp_covariance(n: &[f64; 3], epsilon: f64) -> Matrix3<f64> {
    let c_diag = Matrix3::from_diagonal(&Vector3::new(epsilon, 1.0, 1.0));
    let x = Vector3::from(*n);
    let c = x[0];
    let rx = if c < -0.99 {
        Matrix3::identity()
    } else {
        let sv = skew(&Vector3::new(0.0, -x[2], x[1]));
        Matrix3::identity() + sv + (sv * sv) * (1.0 / (1.0 + c))
    };
    rx * c_diag * rx.transpose()
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v[2], v[1], v[2], 0.0, -v[0], -v[1], v[0], 0.0)
}

/// M^(−1/2) of a symmetric positive-definite M (Open3D's `M.inverse().sqrt()`), or `None`.
fn inverse_sqrt(m: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let e = SymmetricEigen::new(*m);
    if !e.eigenvalues.iter().all(|&l| l.is_finite() && l > 0.0) {
        return None;
    }
    let d = Matrix3::from_diagonal(&e.eigenvalues.map(|l| 1.0 / l.sqrt()));
    Some(e.eigenvectors * d * e.eigenvectors.transpose())
}

/// `t` (input coordinates) expressed in coordinates centred on `o`: p ↦ R p + (R o + t − o).
fn centre(t: &Transform, o: [f64; 3]) -> Transform {
    let mut m = *t;
    for (r, row) in m.iter_mut().enumerate().take(3) {
        row[3] = t[r][3] - o[r] + (t[r][0] * o[0] + t[r][1] * o[1] + t[r][2] * o[2]);
    }
    m
}

/// The transform `T` of centred coordinates expressed in the input ones: p ↦ R(p − o) + t + o.
fn uncentre(t: &Transform, o: [f64; 3]) -> Transform {
    let mut m = *t;
    for (r, row) in m.iter_mut().enumerate().take(3) {
        row[3] = t[r][3] + o[r] - (t[r][0] * o[0] + t[r][1] * o[1] + t[r][2] * o[2]);
    }
    m
}

/// Rotation angle (degrees) and translation length of `a⁻¹·b`: how far apart two transforms are.
pub fn transform_difference(a: &Transform, b: &Transform) -> (f64, f64) {
    let ra = Matrix3::from_fn(|i, j| a[i][j]);
    let rb = Matrix3::from_fn(|i, j| b[i][j]);
    let rel = ra.transpose() * rb;
    let cos = ((rel.trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    let ta = Vector3::new(a[0][3], a[1][3], a[2][3]);
    let tb = Vector3::new(b[0][3], b[1][3], b[2][3]);
    (cos.acos().to_degrees(), (ta - tb).norm())
}

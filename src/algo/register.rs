//! Rigid registration: point-to-plane ICP (Open3D's `registration_icp` with
//! `TransformationEstimationPointToPlane`).

use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};
use rayon::prelude::*;

use super::change::{centred, shared_origin};
use super::features::{SearchParams, local_shapes};
use super::spatial::{CHUNK, KdIndex, SlotNeighbor, is_finite3};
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

fn compose(a: &Transform, b: &Transform) -> Transform {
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

/// Point-to-plane ICP of `source` onto `target`, starting from the identity. Both clouds are
/// centred on the target's bounding-box centre first, so UTM coordinates lose nothing; the
/// returned transform is in the input coordinates.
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
    let origin = shared_origin(&[target, source]);
    let src: Vec<[f64; 3]> = centred(source, origin)
        .into_iter()
        .filter(is_finite3)
        .collect();
    let tgt = centred(target, origin);
    let shapes = local_shapes(
        &tgt,
        SearchParams {
            radius: None,
            max_nn: params.normal_neighbors.max(3),
        },
        progress,
    )?;
    let normals: Vec<[f64; 3]> = shapes.iter().map(|s| s.normal).collect();
    let index = KdIndex::new(&tgt)?;
    if src.is_empty() || index.is_empty() {
        return Err(AlgoError::InvalidInput(
            "ICP needs finite points in both clouds".into(),
        ));
    }
    // Normals are looked up by slot: the index keeps its own copy of the points in tree order.
    let slot_normals: Vec<[f64; 3]> = index
        .slot_ids()
        .iter()
        .map(|&i| normals[i as usize])
        .collect();
    let tpts = index.points();
    let bound2 = mc * mc;
    let mut t = IDENTITY;
    let mut iterations = 0;
    let mut converged = false;
    thread_local! { static BUF: std::cell::RefCell<Vec<SlotNeighbor>> = const { std::cell::RefCell::new(Vec::new()) }; }
    let step = |t: &Transform| -> Result<Normal6, AlgoError> {
        src.par_chunks(CHUNK)
            .map(|chunk| {
                progress.check()?;
                let mut acc = Normal6::zero();
                BUF.with(|b| {
                    let mut nb = b.borrow_mut();
                    for p in chunk {
                        let p = apply_one(t, p);
                        index.knn_slots(&p, 1, Some(bound2), &mut nb);
                        let Some(hit) = nb.first() else { continue };
                        let q = tpts[hit.slot as usize];
                        let n = slot_normals[hit.slot as usize];
                        let r = (p[0] - q[0]) * n[0] + (p[1] - q[1]) * n[1] + (p[2] - q[2]) * n[2];
                        let pv = Vector3::from(p);
                        let nv = Vector3::from(n);
                        let c = pv.cross(&nv);
                        let j = Vector6::new(c[0], c[1], c[2], n[0], n[1], n[2]);
                        acc.ata += j * j.transpose();
                        acc.atb += j * r;
                        acc.r2 += r * r;
                        acc.n += 1;
                    }
                });
                Ok(acc)
            })
            .try_reduce(Normal6::zero, |a, b| Ok(a.add(b)))
    };
    let mut sums = step(&t)?;
    let score = |s: &Normal6| -> (f64, f64) {
        if s.n == 0 {
            (0.0, 0.0)
        } else {
            (s.n as f64 / src.len() as f64, (s.r2 / s.n as f64).sqrt())
        }
    };
    let (mut fitness, mut rmse) = score(&sums);
    while iterations < params.max_iterations {
        if sums.n < 6 {
            break;
        }
        let Some(x) = sums.ata.cholesky().map(|c| c.solve(&(-sums.atb))) else {
            break;
        };
        t = compose(&twist_to_transform(&x), &t);
        iterations += 1;
        progress.report(iterations as f64 / params.max_iterations as f64, "icp");
        sums = step(&t)?;
        let (f, r) = score(&sums);
        let done = (f - fitness).abs() < params.relative_fitness
            && (r - rmse).abs() < params.relative_rmse;
        (fitness, rmse) = (f, r);
        if done {
            converged = true;
            break;
        }
    }
    Ok(IcpResult {
        transform: uncentre(&t, origin),
        fitness,
        rmse,
        iterations,
        converged,
    })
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

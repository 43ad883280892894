//! Affine 4×4 transforms of clouds: checks, composition, inverse, application in f64 about the
//! cloud's centroid (normals included, UTM coordinates kept to well under 0.1 mm), and the
//! transforms `normalize` makes (centre, unit scale, principal axes).

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::AlgoError;
pub use super::register::{IDENTITY, Transform, compose};
use super::spatial::{finite_bounds, is_finite3};

/// Why a matrix is not an affine transform that can be undone.
pub fn check_affine(t: &Transform) -> Result<(), String> {
    if !t.iter().flatten().all(|v| v.is_finite()) {
        return Err("must hold finite numbers".into());
    }
    if t[3] != [0.0, 0.0, 0.0, 1.0] {
        return Err(format!(
            "must be affine: its last row must be [0, 0, 0, 1], got {:?}",
            t[3]
        ));
    }
    let l = linear(t);
    // Relative to the scale of the matrix, so a tiny but honest scale (mm to km) still passes.
    let scale = l.norm().max(f64::MIN_POSITIVE);
    if l.determinant().abs() <= 1e-12 * scale * scale * scale {
        return Err("must be invertible (its 3×3 part is singular)".into());
    }
    Ok(())
}

/// True when the 3×3 part is a rotation (orthonormal, determinant +1) within `tol`.
pub fn is_rigid(t: &Transform, tol: f64) -> bool {
    let l = linear(t);
    (l.transpose() * l - Matrix3::identity()).amax() <= tol && (l.determinant() - 1.0).abs() <= tol
}

/// The inverse of an affine transform, `None` when its 3×3 part is singular.
pub fn inverse(t: &Transform) -> Option<Transform> {
    let li = linear(t).try_inverse()?;
    let ti = -(li * Vector3::new(t[0][3], t[1][3], t[2][3]));
    let mut m = IDENTITY;
    for (i, row) in m.iter_mut().enumerate().take(3) {
        for j in 0..3 {
            row[j] = li[(i, j)];
        }
        row[3] = ti[i];
    }
    Some(m)
}

fn linear(t: &Transform) -> Matrix3<f64> {
    Matrix3::from_fn(|i, j| t[i][j])
}

/// The mean of the finite points, summed as offsets from the first so UTM values lose nothing.
pub fn centroid(points: &[[f64; 3]]) -> Option<[f64; 3]> {
    let first = *points.iter().find(|p| is_finite3(p))?;
    let mut sum = [0.0; 3];
    let mut n = 0usize;
    for p in points.iter().filter(|p| is_finite3(p)) {
        for k in 0..3 {
            sum[k] += p[k] - first[k];
        }
        n += 1;
    }
    Some(std::array::from_fn(|k| first[k] + sum[k] / n as f64))
}

/// Applies `t` to `positions` (p ↦ L(p − c) + (L c + t), c the centroid, in f64) and, when given,
/// to `normals` (by the inverse transpose of L, renormalised; a rotation keeps them exactly).
/// Non-finite points and normals stay as they are.
pub fn apply_cloud(positions: &mut [[f64; 3]], normals: Option<&mut [[f64; 3]]>, t: &Transform) {
    let l = linear(t);
    let c = centroid(positions).unwrap_or([0.0; 3]);
    let cv = Vector3::from(c);
    let moved_c = l * cv + Vector3::new(t[0][3], t[1][3], t[2][3]);
    for p in positions.iter_mut().filter(|p| is_finite3(p)) {
        let q = l * (Vector3::from(*p) - cv) + moved_c;
        *p = [q[0], q[1], q[2]];
    }
    let Some(normals) = normals else { return };
    let rigid = is_rigid(t, 1e-12);
    let Some(nt) = l.try_inverse().map(|li| li.transpose()) else {
        return;
    };
    for n in normals.iter_mut().filter(|n| is_finite3(n)) {
        let v = Vector3::from(*n);
        let len = v.norm();
        if len == 0.0 {
            continue;
        }
        let w = if rigid { l * v } else { nt * v };
        // Keep the input's length (1 for unit normals) rather than forcing it.
        let w = if rigid { w } else { w * (len / w.norm()) };
        *n = [w[0], w[1], w[2]];
    }
}

/// What `normalize` does to a cloud.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = NormalizeMode)]
#[serde(rename_all = "camelCase")]
pub enum NormalizeMode {
    /// Translate the centre to the origin.
    #[default]
    Centre,
    /// Centre, then scale uniformly so the cloud fits the unit sphere or cube.
    UnitScale,
    /// Centre, then rotate the principal axes onto x, y, z (largest variance on x).
    Pca,
}

/// Which point of the cloud is its centre.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = NormalizeCentre)]
#[serde(rename_all = "camelCase")]
pub enum CentreOf {
    /// The mean of the finite points.
    #[default]
    Centroid,
    /// The centre of their bounding box.
    BboxCentre,
}

/// What `unitScale` fits the cloud into, around its centre.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = NormalizeFit)]
#[serde(rename_all = "camelCase")]
pub enum Fit {
    /// The farthest point lands at distance 1 (the unit sphere).
    #[default]
    Sphere,
    /// The farthest coordinate lands at ±0.5 (the unit cube [−0.5, 0.5]³).
    Cube,
}

/// The transform `normalize` applies to `points` (non-finite points ignored):
/// - `centre`: p ↦ p − c;
/// - `unitScale`: p ↦ s (p − c), s = 1 / max‖p − c‖ (sphere) or 1 / (2 max‖p − c‖∞) (cube); s = 1
///   when every point is at c;
/// - `pca`: p ↦ R (p − c), R's rows the eigenvectors of the population covariance by descending
///   eigenvalue. Signs: the x and y axes point where the points' third central moment along them
///   is positive (the longer tail), or, when it is zero within rounding (a symmetric cloud), where
///   their largest component is positive (the first of equal ones); z = x × y, so R is a rotation.
///   Repeated eigenvalues leave the axes in their eigenspace to the eigen-solver.
pub fn normalize_transform(
    points: &[[f64; 3]],
    mode: NormalizeMode,
    centre: CentreOf,
    fit: Fit,
) -> Result<Transform, AlgoError> {
    let Some(centroid) = centroid(points) else {
        return Err(AlgoError::InvalidInput(
            "normalize needs at least one finite point".into(),
        ));
    };
    let c = match centre {
        CentreOf::Centroid => centroid,
        CentreOf::BboxCentre => match finite_bounds(points) {
            Some((lo, hi)) => std::array::from_fn(|k| lo[k] + (hi[k] - lo[k]) / 2.0),
            None => centroid,
        },
    };
    let offsets = || {
        points
            .iter()
            .filter(|p| is_finite3(p))
            .map(move |p| Vector3::new(p[0] - c[0], p[1] - c[1], p[2] - c[2]))
    };
    let linear = match mode {
        NormalizeMode::Centre => Matrix3::identity(),
        NormalizeMode::UnitScale => {
            let r = offsets()
                .map(|d| match fit {
                    Fit::Sphere => d.norm(),
                    Fit::Cube => 2.0 * d.amax(),
                })
                .fold(0.0, f64::max);
            let s = if r > 0.0 { 1.0 / r } else { 1.0 };
            Matrix3::identity() * s
        }
        NormalizeMode::Pca => principal_axes(points, centroid),
    };
    let t = -(linear * Vector3::from(c));
    let mut m = IDENTITY;
    for (i, row) in m.iter_mut().enumerate().take(3) {
        for j in 0..3 {
            row[j] = linear[(i, j)];
        }
        row[3] = t[i];
    }
    Ok(m)
}

/// The rotation whose rows are the principal axes, signed as [`normalize_transform`] documents.
fn principal_axes(points: &[[f64; 3]], centroid: [f64; 3]) -> Matrix3<f64> {
    let cv = Vector3::from(centroid);
    let finite = || {
        points
            .iter()
            .filter(|p| is_finite3(p))
            .map(|p| Vector3::from(*p) - cv)
    };
    let n = finite().count() as f64;
    let cov = finite().fold(Matrix3::zeros(), |a, d| a + d * d.transpose()) / n;
    let e = nalgebra::SymmetricEigen::new(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| e.eigenvalues[b].total_cmp(&e.eigenvalues[a]));
    let mut axes: Vec<Vector3<f64>> = order
        .iter()
        .map(|&k| e.eigenvectors.column(k).into())
        .collect();
    for axis in axes.iter_mut().take(2) {
        let (m3, scale) = finite().fold((0.0, 0.0), |(m, s), d| {
            let x = axis.dot(&d);
            (m + x * x * x, s + (x * x * x).abs())
        });
        let flip = if m3.abs() > 1e-9 * scale {
            m3 < 0.0
        } else {
            let k = (0..3).fold(0, |k, i| if axis[i].abs() > axis[k].abs() { i } else { k });
            axis[k] < 0.0
        };
        if flip {
            *axis = -*axis;
        }
    }
    let z = axes[0].cross(&axes[1]);
    Matrix3::from_rows(&[axes[0].transpose(), axes[1].transpose(), z.transpose()])
}

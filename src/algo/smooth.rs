//! Surface smoothing: moving-least-squares projection (PCL `MovingLeastSquares`, SIMPLE projection)
//! and Gaussian RBF averaging.
//!
//! Both use the radius neighbours (d < radius, the point itself included) and Gaussian weights
//! exp(−d²/h²) with h = radius (PCL's default `sqrGaussParam` = radius²). Neighbours are processed
//! in ascending original index and every difference is taken relative to the query point, so the
//! result does not depend on the kd-tree's traversal, nor (beyond rounding) on a UTM-scale offset.
//! Non-finite points are returned unchanged (NaN normal); points with too few neighbours to define
//! a plane (< 3) are left where they are (PCL drops them instead).

use nalgebra::{DMatrix, DVector};
use serde::Deserialize;

use super::features::{covariance_eigen, cross, dot, unit_orthogonal};
use super::spatial::{KdIndex, is_finite3};
use super::{AlgoError, Progress};

/// Which smoother.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "camelCase")]
pub enum SmoothMethod {
    /// Moving least squares: project onto a weighted polynomial height field over the PCA plane.
    #[default]
    Mls,
    /// Gaussian radial-basis average of the neighbour positions.
    Rbf,
}

/// Parameters of [`smooth`].
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct SmoothParams {
    pub radius: f64,
    pub method: SmoothMethod,
    /// 1 or 2. PCL semantics: order 1 projects onto the (unweighted) PCA plane, order 2 fits
    /// z = c₀ + c₁v + c₂v² + c₃u + c₄uv + c₅u² with Gaussian weights and projects onto it.
    pub polynomial_order: u32,
}

impl Default for SmoothParams {
    fn default() -> Self {
        SmoothParams {
            radius: 0.1,
            method: SmoothMethod::Mls,
            polynomial_order: 2,
        }
    }
}

impl SmoothParams {
    pub fn validate(&self) -> Result<(), AlgoError> {
        if !(self.radius.is_finite() && self.radius > 0.0) {
            return Err(AlgoError::InvalidInput(format!(
                "radius must be > 0, got {}",
                self.radius
            )));
        }
        if !(1..=2).contains(&self.polynomial_order) {
            return Err(AlgoError::InvalidInput(format!(
                "polynomialOrder must be 1 or 2, got {}",
                self.polynomial_order
            )));
        }
        Ok(())
    }
}

/// One smoothed point: its new position and, for MLS, its surface normal (NaN when undefined:
/// RBF, too few neighbours, or a non-finite point).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Smoothed {
    pub position: [f64; 3],
    pub normal: [f64; 3],
}

const NAN3: [f64; 3] = [f64::NAN; 3];

#[inline]
fn sub(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn normalized(v: [f64; 3]) -> [f64; 3] {
    let l = dot(&v, &v).sqrt();
    v.map(|c| c / l)
}

/// Smooths one point `q` from its neighbours `nb` (positions, the point itself included, in the
/// order they should be summed). Public so brute-force tests can feed their own neighbourhoods.
pub fn smooth_point(q: &[f64; 3], nb: &[[f64; 3]], params: &SmoothParams) -> Smoothed {
    let unchanged = Smoothed {
        position: *q,
        normal: NAN3,
    };
    if !is_finite3(q) || nb.is_empty() {
        return unchanged;
    }
    let h2 = params.radius * params.radius;
    // Everything relative to q: exact-ish at UTM scale, and the same numbers after a shift.
    let rel: Vec<[f64; 3]> = nb.iter().map(|p| sub(p, q)).collect();
    match params.method {
        SmoothMethod::Rbf => {
            let (mut s, mut w) = ([0.0; 3], 0.0);
            for d in &rel {
                let wi = (-dot(d, d) / h2).exp();
                w += wi;
                s = [s[0] + wi * d[0], s[1] + wi * d[1], s[2] + wi * d[2]];
            }
            Smoothed {
                position: [q[0] + s[0] / w, q[1] + s[1] / w, q[2] + s[2] / w],
                normal: NAN3,
            }
        }
        SmoothMethod::Mls => mls_point(q, &rel, params.polynomial_order, h2).unwrap_or(unchanged),
    }
}

/// PCL `MLSResult::computeMLSSurface` + `projectPointSimpleToPolynomialSurface` on neighbours
/// given relative to the query point.
fn mls_point(q: &[f64; 3], rel: &[[f64; 3]], order: u32, h2: f64) -> Option<Smoothed> {
    if rel.len() < 3 {
        return None;
    }
    let (_, vecs) = covariance_eigen(rel.iter().copied())?;
    let n = vecs[0];
    if !is_finite3(&n) {
        return None;
    }
    let k = rel.len() as f64;
    let c = rel
        .iter()
        .fold([0.0; 3], |a, p| [a[0] + p[0], a[1] + p[1], a[2] + p[2]])
        .map(|v| v / k);
    // The query point projected on the PCA plane (q is the origin here).
    let dist = -dot(&n, &c);
    let mean = [-dist * n[0], -dist * n[1], -dist * n[2]];
    let mut out = Smoothed {
        position: [q[0] + mean[0], q[1] + mean[1], q[2] + mean[2]],
        normal: n,
    };
    let nr_coeff = 6;
    if order < 2 || rel.len() < nr_coeff {
        return Some(out);
    }
    let u = unit_orthogonal(&n);
    let v = cross(&n, &u);
    let mut p = DMatrix::<f64>::zeros(nr_coeff, rel.len());
    let mut f = DVector::<f64>::zeros(rel.len());
    let mut w = DVector::<f64>::zeros(rel.len());
    for (i, r) in rel.iter().enumerate() {
        let d = sub(r, &mean);
        w[i] = (-dot(&d, &d) / h2).exp();
        let (uc, vc) = (dot(&d, &u), dot(&d, &v));
        f[i] = dot(&d, &n);
        // PCL's term order: for ui in 0..=2, for vi in 0..=2-ui: u^ui v^vi.
        let terms = [1.0, vc, vc * vc, uc, uc * vc, uc * uc];
        for (j, t) in terms.iter().enumerate() {
            p[(j, i)] = *t;
        }
    }
    let pw = &p * DMatrix::from_diagonal(&w);
    let a = &pw * p.transpose();
    let b = &pw * f;
    let coef = a.cholesky()?.solve(&b);
    if coef.iter().any(|x| !x.is_finite()) {
        return Some(out);
    }
    // At the projected query point u = v = 0: height c₀, gradient (c₃, c₁).
    let (z, z_u, z_v) = (coef[0], coef[3], coef[1]);
    out.position = [
        q[0] + mean[0] + z * n[0],
        q[1] + mean[1] + z * n[1],
        q[2] + mean[2] + z * n[2],
    ];
    out.normal = normalized([
        n[0] - z_u * u[0] - z_v * v[0],
        n[1] - z_u * u[1] - z_v * v[1],
        n[2] - z_u * u[2] - z_v * v[2],
    ]);
    Some(out)
}

/// Smooths every point from its radius neighbours, in parallel. Non-finite points stay as they are.
pub fn smooth(
    positions: &[[f64; 3]],
    params: SmoothParams,
    progress: &dyn Progress,
) -> Result<Vec<Smoothed>, AlgoError> {
    params.validate()?;
    let index = KdIndex::new(positions)?;
    let r2 = params.radius * params.radius;
    let ids = index.slot_ids();
    let pts = index.points();
    thread_local! { static BUF: std::cell::RefCell<(Vec<u32>, Vec<[f64; 3]>)> = const { std::cell::RefCell::new((Vec::new(), Vec::new())) }; }
    let mut out = index.par_map_slots(
        positions.len(),
        Smoothed {
            position: NAN3,
            normal: NAN3,
        },
        progress,
        "smooth",
        |_, q| {
            BUF.with(|b| {
                let (slots, nb) = &mut *b.borrow_mut();
                slots.clear();
                index.radius_visit_slots(q, r2, |s, _| slots.push(s));
                // Original-index order: sums do not depend on the tree.
                slots.sort_unstable_by_key(|&s| ids[s as usize]);
                nb.clear();
                nb.extend(slots.iter().map(|&s| pts[s as usize]));
                smooth_point(q, nb, &params)
            })
        },
    )?;
    for (o, p) in out.iter_mut().zip(positions) {
        if !is_finite3(p) {
            o.position = *p;
        }
    }
    Ok(out)
}

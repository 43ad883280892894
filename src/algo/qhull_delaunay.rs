//! Delaunay tetrahedralisation by Qhull with Open3D's options, for Open3D-equal alpha shapes.
//! Qhull is C, built from source by the `qhull` crate.
//!
//! Open3D 0.20 (`Qhull::ComputeDelaunayTetrahedralization`) runs Qhull through libqhullcpp with
//! `"d Qbb Qt"`: libqhullcpp sets `PROJECTdelaunay`, so Qhull itself lifts the points to the
//! paraboloid and scales the lifted coordinate (`Qbb`); `Qt` triangulates non-simplicial facets,
//! which for cospherical cells gives fans that include flat tetrahedra. Open3D keeps the `good`
//! (lower Delaunay) facets in facet-list order, each with its vertices in Qhull's set order. We set
//! the same flags on the same coordinates and read the facets the same way, so the tetrahedra
//! (and their vertex order, which the rounding of Open3D's circumradius depends on) are Open3D's.
//! The crate's `new_delaunay` is not used: it lifts the points itself with per-axis scaling.
//!
//! Qhull reports errors by `longjmp`; the crate catches them (reentrant `qhT` per call, no global
//! state), so they come back as `Err` here, never as an abort, and concurrent jobs are safe.

use qhull::QhBuilder;

use super::AlgoError;

/// Qhull's exit codes for input it cannot triangulate robustly: `qh_ERRsingular` (the initial
/// simplex is flat: coplanar, collinear or identical points) and `qh_ERRprec` (precision error).
const PRECISION_EXITS: [i32; 2] = [2, 3];

/// A Qhull run that failed; the message is Qhull's (with its `QH6xxx` code).
#[derive(Debug, Clone, PartialEq)]
pub struct QhullFailure {
    /// Degenerate or ill-conditioned input (flat, cospherical initial simplex, precision): Qhull,
    /// and so Open3D, has no answer, but an exact Delaunay does.
    pub degenerate: bool,
    pub message: String,
}

impl QhullFailure {
    /// As an algorithm error. (Not a `From` impl: a second `From` for `AlgoError` would break
    /// `?` type inference in closures elsewhere.)
    pub fn into_algo_error(self) -> AlgoError {
        AlgoError::InvalidInput(format!("Delaunay (Qhull) failed: {}", self.message))
    }
}

/// The tetrahedra of Qhull's `d Qbb Qt` Delaunay of `points`, as Open3D reads them: good facets
/// in facet-list order, vertices in Qhull's order, as indices into `points`. Exactly 4 points are
/// Open3D's special case (see the caller), not Qhull's.
pub fn qhull_tetrahedra(points: &[[f64; 3]]) -> Result<Vec<[u32; 4]>, QhullFailure> {
    let n = points.len();
    let fail = |degenerate: bool, message: String| QhullFailure {
        degenerate,
        message,
    };
    if n < 5 || u32::try_from(n).is_err() {
        return Err(fail(
            true,
            format!("Qhull's Delaunay needs 5 to {} points, got {n}", u32::MAX),
        ));
    }
    let coords: Vec<f64> = points.iter().flatten().copied().collect();
    let qh = QhBuilder::default()
        .delaunay(true)
        .scale_last(true)
        .triangulate(true)
        .project_delaunay(true)
        .build_managed(3, coords);
    let qh = match qh {
        Ok(qh) => qh,
        Err(e) => return Err(qhull_failure(&e)),
    };
    let mut tets = Vec::with_capacity(qh.num_facets());
    for facet in qh.facets() {
        if !facet.good() {
            continue;
        }
        let Some(vertices) = facet.vertices() else {
            continue;
        };
        let mut tet = [0u32; 4];
        let mut k = 0;
        for v in vertices.iter() {
            let id = v.point_id(&qh).map_err(|e| qhull_failure(&e))?;
            let id = u32::try_from(id)
                .ok()
                .filter(|&i| (i as usize) < n)
                .ok_or_else(|| fail(false, format!("vertex {id} is not an input point")))?;
            if k < 4 {
                tet[k] = id;
            }
            k += 1;
        }
        if k != 4 {
            return Err(fail(
                false,
                format!("a Delaunay facet has {k} vertices (expected 4)"),
            ));
        }
        tets.push(tet);
    }
    Ok(tets)
}

fn qhull_failure(e: &qhull::QhError<'_>) -> QhullFailure {
    let message = e.error_message.clone().unwrap_or_else(|| e.to_string());
    // Input errors that are degenerate geometry: QH6019 (all sites equal, 'Qbb' cannot scale),
    // QH6239 (cospherical initial simplex; Qhull would need 'Qz', which Open3D does not pass),
    // QH6012/QH6013 (the lifted sites span fewer than 4 dimensions: every point shares a coordinate,
    // e.g. four copies of one point and one more point).
    let degenerate = PRECISION_EXITS.contains(&e.kind.error_code())
        || ["QH6012", "QH6013", "QH6019", "QH6239"]
            .iter()
            .any(|c| message.contains(c));
    QhullFailure {
        degenerate,
        message: message.trim().to_string(),
    }
}

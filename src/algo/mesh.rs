//! Alpha-shape surface reconstruction (Open3D `create_from_point_cloud_alpha_shape` semantics)
//! and triangle-mesh measures / checks.
//!
//! Semantics, as in Open3D 0.20: take the 3D Delaunay tetrahedralisation, keep the tetrahedra
//! whose circumradius is <= alpha, and emit the faces that belong to exactly one kept
//! tetrahedron. Two triangulations:
//! - [`Triangulation::Exact`] (default): our exact Delaunay (`delaunay.rs`) and an accurate,
//!   translation-free circumradius. Mathematically exact (empty spheres, no flat tetrahedra),
//!   deterministic and 7–9× faster than Qhull; on exactly cospherical cells and tiny cells it
//!   differs from Open3D's artefacts (see docs/jobs/alphaShape.md);
//! - [`Triangulation::Qhull`], the Open3D-parity mode, reproduces Open3D's numbers: Qhull with Open3D's options
//!   (`qhull_delaunay.rs`), Open3D's circumradius formula (4x4 determinants, Eigen's evaluation
//!   order) and its skip of tetrahedra whose determinant is exactly 0 ("invalid tetra"). On
//!   clouds far from the origin (UTM), where Open3D's determinants are noise and it returns an
//!   empty mesh, the points are first translated by minus their centroid ([`open3d_offset`]).
//!
//! Both: triangles are oriented outward (away from their kept tetrahedron) instead of Open3D's
//! sorted indices, so vertex normals are meaningful; vertices are the points the triangles use, in
//! input order (Open3D uses Qhull's order), with their input coordinates; non-finite points are
//! ignored; fewer than 4 usable points give an empty mesh instead of an exception.

use std::collections::HashMap;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::delaunay::{NONE, tetrahedralize};
use super::qhull_delaunay::{QhullFailure, qhull_tetrahedra};
use super::{AlgoError, Progress};
use crate::cloud::TriMesh;

/// Which Delaunay tetrahedralisation the alpha shape filters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Triangulation {
    /// Qhull as Open3D runs it: Open3D's vertex and triangle counts.
    Qhull,
    /// Our exact incremental Delaunay: no flat tetrahedra, accurate radii.
    #[default]
    Exact,
}

/// Parameters of the `alphaShape` job.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct AlphaShapeParams {
    /// Keep tetrahedra with circumradius <= alpha (same unit as the coordinates).
    pub alpha: f64,
    /// The tetrahedralisation to filter.
    pub triangulation: Triangulation,
}

impl Default for AlphaShapeParams {
    fn default() -> Self {
        // Open3D has no default; 1 (metre) is a sensible one for scans in metres.
        AlphaShapeParams {
            alpha: 1.0,
            triangulation: Triangulation::default(),
        }
    }
}

impl AlphaShapeParams {
    /// Checks the parameters once, at the edge.
    pub fn validate(&self) -> Result<(), AlgoError> {
        if self.alpha.is_nan() || self.alpha <= 0.0 {
            return Err(AlgoError::InvalidInput(format!(
                "alpha must be > 0, got {}",
                self.alpha
            )));
        }
        Ok(())
    }
}

/// Outward faces of a positively oriented tetrahedron: face `i` is opposite vertex `i`, wound so
/// that its normal points away from vertex `i`.
const FACES: [[usize; 3]; 4] = [[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]];

/// The alpha shape of `positions` with the default (exact) triangulation, outward triangles and
/// vertex normals.
pub fn alpha_shape(
    positions: &[[f64; 3]],
    alpha: f64,
    progress: &dyn Progress,
) -> Result<TriMesh, AlgoError> {
    alpha_shape_with(
        positions,
        &AlphaShapeParams {
            alpha,
            triangulation: Triangulation::Exact,
        },
        progress,
    )
}

/// The alpha shape of `positions` on the chosen triangulation (see the module doc).
pub fn alpha_shape_with(
    positions: &[[f64; 3]],
    params: &AlphaShapeParams,
    progress: &dyn Progress,
) -> Result<TriMesh, AlgoError> {
    alpha_shape_used(positions, params, progress).map(|(mesh, _)| mesh)
}

/// As [`alpha_shape_with`], also returning the triangulation used: `Qhull` falls back to `Exact`
/// when Qhull rejects the input as degenerate (flat, cospherical initial simplex, precision
/// error). Open3D raises an exception there, so there is no Open3D figure to equal, and the exact
/// Delaunay still gives the right answer (or no tetrahedra for flat input).
pub fn alpha_shape_used(
    positions: &[[f64; 3]],
    params: &AlphaShapeParams,
    progress: &dyn Progress,
) -> Result<(TriMesh, Triangulation), AlgoError> {
    params.validate()?;
    if params.triangulation == Triangulation::Qhull {
        match alpha_shape_open3d(positions, params.alpha, progress)? {
            Ok(mesh) => return Ok((mesh, Triangulation::Qhull)),
            Err(f) if f.degenerate => {}
            Err(f) => return Err(f.into_algo_error()),
        }
    }
    let mesh = alpha_shape_exact(positions, params.alpha, progress)?;
    Ok((mesh, Triangulation::Exact))
}

/// The alpha shape on our exact Delaunay, with an accurate circumradius.
fn alpha_shape_exact(
    positions: &[[f64; 3]],
    alpha: f64,
    progress: &dyn Progress,
) -> Result<TriMesh, AlgoError> {
    let dt = tetrahedralize(positions, progress)?;
    progress.check()?;
    progress.report(0.0, "alpha");

    // Circumradius from edge vectors at vertex a: translation-free, so UTM offsets cost nothing.
    let keep: Vec<bool> = dt
        .tets
        .par_iter()
        .map(|t| circumradius(t.map(|v| &positions[v as usize])) <= alpha)
        .collect();
    progress.check()?;

    let mut faces: Vec<[u32; 3]> = Vec::new();
    for (t, tet) in dt.tets.iter().enumerate() {
        if !keep[t] {
            continue;
        }
        for (i, f) in FACES.iter().enumerate() {
            let nb = dt.neighbors[t][i];
            if nb == NONE || !keep[nb as usize] {
                faces.push(f.map(|k| tet[k]));
            }
        }
    }
    progress.check()?;
    let mesh = compact_mesh(positions, &faces);
    progress.report(1.0, "alpha");
    Ok(mesh)
}

/// The mesh of `faces` (indices into `positions`): the used points become the vertices, in input
/// order, and get vertex normals.
fn compact_mesh(positions: &[[f64; 3]], faces: &[[u32; 3]]) -> TriMesh {
    let mut remap = vec![u32::MAX; positions.len()];
    for f in faces {
        for &v in f {
            remap[v as usize] = 0;
        }
    }
    let mut vertices = Vec::new();
    for (i, r) in remap.iter_mut().enumerate() {
        if *r == 0 {
            *r = vertices.len() as u32;
            vertices.push(positions[i]);
        }
    }
    let triangles: Vec<[u32; 3]> = faces.iter().map(|f| f.map(|v| remap[v as usize])).collect();
    let mut mesh = TriMesh {
        vertices,
        triangles,
        vertex_normals: None,
    };
    mesh.vertex_normals = Some(vertex_normals(&mesh));
    mesh
}

/// How far from the origin (in bounding-box diagonals) a cloud may lie before the Qhull route
/// centres it. Open3D's circumradius determinants hold |p|^2 terms, so their cancellation costs
/// about 4 log10(|p| / extent) digits: at 100 extents that is 8 of the double's 16, beyond it
/// Open3D's radii turn to noise (samp11 lies at 1.5e4 extents and Open3D returns an empty mesh
/// there). Closer clouds are triangulated as given, because centring changes Qhull's rounding and
/// hence Open3D's flat-tetra fans on degenerate clouds (airplane, lamppost, min_cut and milk all
/// give other counts when centred, and their references are Open3D on the raw coordinates).
pub const FAR_FROM_ORIGIN: f64 = 100.0;

/// The translation the Qhull route subtracts from `points`: their centroid (plain sequential sum
/// over n, as numpy's `mean(axis=0)`) when they lie more than [`FAR_FROM_ORIGIN`] bounding-box
/// diagonals from the origin, else `None`.
pub fn open3d_offset(points: &[[f64; 3]]) -> Option<[f64; 3]> {
    let first = points.first()?;
    let (mut lo, mut hi, mut far) = (*first, *first, 0.0f64);
    let mut sum = [0.0; 3];
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
            far = far.max(p[k].abs());
            sum[k] += p[k];
        }
    }
    let diag = dot(sub(&hi, &lo), sub(&hi, &lo)).sqrt();
    (far > FAR_FROM_ORIGIN * diag).then(|| sum.map(|s| s / points.len() as f64))
}

/// The alpha shape as Open3D computes it, on Qhull's tetrahedra (see the module doc); the inner
/// `Err` is Qhull's failure.
fn alpha_shape_open3d(
    positions: &[[f64; 3]],
    alpha: f64,
    progress: &dyn Progress,
) -> Result<Result<TriMesh, QhullFailure>, AlgoError> {
    let finite: Vec<u32> = (0..positions.len() as u32)
        .filter(|&i| positions[i as usize].iter().all(|c| c.is_finite()))
        .collect();
    let mut pts: Vec<[f64; 3]> = finite.iter().map(|&i| positions[i as usize]).collect();
    if let Some(c) = open3d_offset(&pts) {
        for p in &mut pts {
            *p = sub(p, &c);
        }
    }
    let tets = match pts.len() {
        0..4 => Vec::new(),
        // Open3D's own special case: Qhull is not called for exactly 4 points.
        4 => vec![[0, 1, 2, 3]],
        _ => match qhull_tetrahedra(&pts) {
            Ok(tets) => tets,
            Err(f) => return Ok(Err(f)),
        },
    };
    progress.check()?;
    progress.report(0.0, "alpha");

    // Open3D's |p|^2 is Eigen's squaredNorm: (x*x + y*y) + z*z.
    let sqn: Vec<f64> = pts
        .iter()
        .map(|p| p[0] * p[0] + p[1] * p[1] + p[2] * p[2])
        .collect();
    let keep: Vec<bool> = tets
        .par_iter()
        .map(|t| {
            open3d_circumradius(t.map(|v| &pts[v as usize]), t.map(|v| sqn[v as usize]))
                .is_some_and(|r| r <= alpha)
        })
        .collect();
    progress.check()?;

    // Open3D counts each kept tetrahedron's faces by vertex set and keeps those seen once.
    let mut faces: Vec<([u32; 3], [u32; 3])> = Vec::new();
    for (t, tet) in tets.iter().enumerate() {
        if !keep[t] {
            continue;
        }
        for (opposite, face) in FACES.iter().enumerate() {
            let f = face.map(|k| tet[k]);
            let mut key = f;
            key.sort_unstable();
            faces.push((key, orient_away(&pts, f, tet[opposite])));
        }
    }
    faces.par_sort_unstable_by_key(|&(key, _)| key);
    progress.check()?;
    let mut single: Vec<[u32; 3]> = Vec::new();
    let mut i = 0;
    while i < faces.len() {
        let mut j = i + 1;
        while j < faces.len() && faces[j].0 == faces[i].0 {
            j += 1;
        }
        if j == i + 1 {
            single.push(faces[i].1.map(|v| finite[v as usize]));
        }
        i = j;
    }
    let mesh = compact_mesh(positions, &single);
    progress.report(1.0, "alpha");
    Ok(Ok(mesh))
}

/// `f` wound so that its normal points away from `opposite` (any winding when they are coplanar).
fn orient_away(pts: &[[f64; 3]], f: [u32; 3], opposite: u32) -> [u32; 3] {
    let c = |v: u32| {
        let p = &pts[v as usize];
        robust::Coord3D {
            x: p[0],
            y: p[1],
            z: p[2],
        }
    };
    // orient3d > 0: `opposite` is below the plane of a, b, c seen counterclockwise from above.
    if robust::orient3d(c(f[0]), c(f[1]), c(f[2]), c(opposite)) < 0.0 {
        [f[0], f[2], f[1]]
    } else {
        f
    }
}

/// Eigen's fixed-size 4x4 determinant (cofactors of 2x2 minors, `pmadd` as a separate multiply
/// and add), in its exact evaluation order so the rounding is Open3D's.
fn eigen_det4(m: &[[f64; 4]; 4]) -> f64 {
    let det2 = |i0: usize, i1: usize| m[i0][0] * m[i1][1] - m[i1][0] * m[i0][1];
    let det3 = |i0: usize, d0: f64, i1: usize, d1: f64, i2: usize, d2: f64| {
        m[i0][2] * d0 + (-m[i1][2] * d1 + m[i2][2] * d2)
    };
    let (d01, d02, d03) = (det2(0, 1), det2(0, 2), det2(0, 3));
    let (d12, d13, d23) = (det2(1, 2), det2(1, 3), det2(2, 3));
    let d3_0 = det3(1, d23, 2, d13, 3, d12);
    let d3_1 = det3(0, d23, 2, d03, 3, d02);
    let d3_2 = det3(0, d13, 1, d03, 3, d01);
    let d3_3 = det3(0, d12, 1, d02, 2, d01);
    (-m[0][3] * d3_0 + m[1][3] * d3_1) + (-m[2][3] * d3_2 + m[3][3] * d3_3)
}

/// Open3D's circumradius (`CreateFromPointCloudAlphaShape`): sqrt(Dx^2 + Dy^2 + Dz^2 - 4ac) /
/// (2|a|) from 4x4 determinants on the coordinates as given; `None` when `a` is exactly 0, the
/// tetrahedra Open3D skips as invalid.
pub fn open3d_circumradius(p: [&[f64; 3]; 4], sqn: [f64; 4]) -> Option<f64> {
    let rows = |f: &dyn Fn(usize) -> [f64; 4]| [f(0), f(1), f(2), f(3)];
    let a = eigen_det4(&rows(&|i| [p[i][0], p[i][1], p[i][2], 1.0]));
    let c = eigen_det4(&rows(&|i| [sqn[i], p[i][0], p[i][1], p[i][2]]));
    let dx = eigen_det4(&rows(&|i| [sqn[i], p[i][1], p[i][2], 1.0]));
    let dy = eigen_det4(&rows(&|i| [sqn[i], p[i][0], p[i][2], 1.0]));
    let dz = eigen_det4(&rows(&|i| [sqn[i], p[i][0], p[i][1], 1.0]));
    if a == 0.0 {
        return None;
    }
    Some((dx * dx + dy * dy + dz * dz - 4.0 * a * c).sqrt() / (2.0 * a.abs()))
}

/// Circumradius of a tetrahedron; +inf when it is flat.
pub fn circumradius(p: [&[f64; 3]; 4]) -> f64 {
    let d = |q: &[f64; 3]| [q[0] - p[0][0], q[1] - p[0][1], q[2] - p[0][2]];
    let (a, b, c) = (d(p[1]), d(p[2]), d(p[3]));
    let det = dot(a, cross(b, c));
    if det == 0.0 {
        return f64::INFINITY;
    }
    // Circumcentre relative to p0: (|a|² b×c + |b|² c×a + |c|² a×b) / (2 a·(b×c)).
    let (bc, ca, ab) = (cross(b, c), cross(c, a), cross(a, b));
    let (la, lb, lc) = (dot(a, a), dot(b, b), dot(c, c));
    let x = [0, 1, 2].map(|k| (la * bc[k] + lb * ca[k] + lc * ab[k]) / (2.0 * det));
    dot(x, x).sqrt()
}

#[inline]
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline]
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
fn sub(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// Twice-area normal of triangle `t` (from edge vectors, so UTM offsets cancel first).
fn tri_cross(mesh: &TriMesh, t: &[u32; 3]) -> [f64; 3] {
    let v = |k: usize| &mesh.vertices[t[k] as usize];
    cross(sub(v(1), v(0)), sub(v(2), v(0)))
}

/// Vertex normals as Open3D's `compute_vertex_normals`: the sum of the unit normals of the
/// incident triangles, normalised. With outward triangles they point outward.
pub fn vertex_normals(mesh: &TriMesh) -> Vec<[f64; 3]> {
    let mut acc = vec![[0.0; 3]; mesh.vertices.len()];
    for t in &mesh.triangles {
        let n = tri_cross(mesh, t);
        let len = dot(n, n).sqrt();
        if len == 0.0 {
            continue;
        }
        for &v in t {
            for k in 0..3 {
                acc[v as usize][k] += n[k] / len;
            }
        }
    }
    for n in &mut acc {
        let len = dot(*n, *n).sqrt();
        if len > 0.0 {
            *n = n.map(|c| c / len);
        }
    }
    acc
}

/// Total triangle area (Open3D `get_surface_area`).
pub fn surface_area(mesh: &TriMesh) -> f64 {
    mesh.triangles
        .iter()
        .map(|t| {
            let n = tri_cross(mesh, t);
            0.5 * dot(n, n).sqrt()
        })
        .sum()
}

/// Undirected edge -> number of triangles using it.
fn edge_counts(mesh: &TriMesh) -> HashMap<(u32, u32), u32> {
    let mut m = HashMap::with_capacity(mesh.triangles.len() * 3 / 2);
    for t in &mesh.triangles {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            *m.entry((a.min(b), a.max(b))).or_insert(0) += 1;
        }
    }
    m
}

/// Edges shared by more than two triangles (Open3D `get_non_manifold_edges()` with boundary
/// edges allowed).
pub fn non_manifold_edges(mesh: &TriMesh) -> usize {
    edge_counts(mesh).values().filter(|&&c| c > 2).count()
}

/// Closed 2-manifold: every edge is shared by exactly two triangles and the triangles around
/// each vertex form a single fan. (Open3D also tests self-intersection; the faces of a
/// tetrahedralisation cannot intersect, so alpha shapes never need it.)
pub fn is_watertight(mesh: &TriMesh) -> bool {
    if mesh.triangles.is_empty() || edge_counts(mesh).values().any(|&c| c != 2) {
        return false;
    }
    // Vertex manifoldness: around vertex v, each triangle contributes the link edge of its two
    // other vertices. Every mesh edge being shared twice, each link vertex has degree 2, so the
    // link is a union of cycles, and v is manifold iff it is connected (a single fan).
    let mut link: Vec<Vec<[u32; 2]>> = vec![Vec::new(); mesh.vertices.len()];
    for t in &mesh.triangles {
        for k in 0..3 {
            link[t[k] as usize].push([t[(k + 1) % 3], t[(k + 2) % 3]]);
        }
    }
    link.iter().all(|edges| {
        if edges.is_empty() {
            return true;
        }
        let mut nbrs: HashMap<u32, Vec<u32>> = HashMap::new();
        for &[a, b] in edges {
            nbrs.entry(a).or_default().push(b);
            nbrs.entry(b).or_default().push(a);
        }
        let mut seen = std::collections::HashSet::new();
        let mut stack = vec![edges[0][0]];
        while let Some(x) = stack.pop() {
            if seen.insert(x) {
                stack.extend(nbrs.get(&x).into_iter().flatten().copied());
            }
        }
        seen.len() == nbrs.len()
    })
}

/// Enclosed volume of a watertight mesh (divergence theorem, relative to the first vertex so
/// UTM offsets cancel), or `None` when it is not watertight.
pub fn volume(mesh: &TriMesh) -> Option<f64> {
    if !is_watertight(mesh) {
        return None;
    }
    let o = mesh.vertices[mesh.triangles[0][0] as usize];
    let six: f64 = mesh
        .triangles
        .iter()
        .map(|t| {
            let v = |k: usize| sub(&mesh.vertices[t[k] as usize], &o);
            dot(v(0), cross(v(1), v(2)))
        })
        .sum();
    Some(six / 6.0)
}

/// A mesh's summary figures, as the `alphaShape` job reports them.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(rename_all = "camelCase")]
pub struct MeshStats {
    pub vertices: usize,
    pub triangles: usize,
    pub surface_area: f64,
    pub watertight: bool,
    pub non_manifold_edges: usize,
    pub volume: Option<f64>,
}

/// Computes [`MeshStats`].
pub fn mesh_stats(mesh: &TriMesh) -> MeshStats {
    let volume = volume(mesh);
    MeshStats {
        vertices: mesh.vertices.len(),
        triangles: mesh.triangles.len(),
        surface_area: surface_area(mesh),
        watertight: volume.is_some(),
        non_manifold_edges: non_manifold_edges(mesh),
        volume,
    }
}

/// Structural check for tests and debugging: indices in range, no repeated index, no zero-area
/// triangle (exactly collinear corners), no duplicate triangle (same vertex set), normals (if
/// any) one per vertex.
pub fn check_mesh(mesh: &TriMesh) -> Result<(), String> {
    let n = mesh.vertices.len();
    let mut seen = std::collections::HashSet::with_capacity(mesh.triangles.len());
    for (i, t) in mesh.triangles.iter().enumerate() {
        if let Some(&v) = t.iter().find(|&&v| v as usize >= n) {
            return Err(format!("triangle {i} {t:?}: index {v} >= {n} vertices"));
        }
        if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
            return Err(format!("triangle {i} {t:?} repeats a vertex"));
        }
        let p = t.map(|v| mesh.vertices[v as usize]);
        let proj = |q: &[f64; 3], x: usize, y: usize| robust::Coord { x: q[x], y: q[y] };
        let flat = [(0, 1), (1, 2), (0, 2)].iter().all(|&(x, y)| {
            robust::orient2d(proj(&p[0], x, y), proj(&p[1], x, y), proj(&p[2], x, y)) == 0.0
        });
        if flat {
            return Err(format!("triangle {i} {t:?} has zero area"));
        }
        let mut key = *t;
        key.sort_unstable();
        if !seen.insert(key) {
            return Err(format!("triangle {i} {t:?} is a duplicate"));
        }
    }
    if let Some(normals) = &mesh.vertex_normals
        && normals.len() != n
    {
        return Err(format!("{} normals for {n} vertices", normals.len()));
    }
    Ok(())
}

//! Alpha-shape surface reconstruction (Open3D `create_from_point_cloud_alpha_shape` semantics)
//! and triangle-mesh measures / checks. Pure math: no io, tokio, sqlx or axum.
//!
//! Semantics, as in Open3D 0.20: take the 3D Delaunay tetrahedralisation, keep the tetrahedra
//! whose circumradius is <= alpha, and emit the faces that belong to exactly one kept
//! tetrahedron. Differences, on purpose:
//! - the Delaunay is exact (see `delaunay.rs`), so raw UTM coordinates work (Open3D's Qhull plus
//!   its determinant-based circumradius returns an empty mesh there);
//! - triangles are oriented outward (away from their kept tetrahedron) instead of Open3D's sorted
//!   indices, so vertex normals are meaningful; vertices are the points the triangles use, in
//!   input order (Open3D uses Qhull's order); non-finite points are ignored;
//! - fewer than 4 usable points give an empty mesh instead of an exception.

use std::collections::HashMap;

use rayon::prelude::*;
use serde::Deserialize;

use super::delaunay::{NONE, tetrahedralize};
use super::{AlgoError, Progress};
use crate::cloud::TriMesh;

/// Parameters of the `alphaShape` job.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct AlphaShapeParams {
    /// Keep tetrahedra with circumradius <= alpha (same unit as the coordinates).
    pub alpha: f64,
}

impl Default for AlphaShapeParams {
    fn default() -> Self {
        // Open3D has no default; 1 (metre) is a sensible one for scans in metres.
        AlphaShapeParams { alpha: 1.0 }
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

/// The alpha shape of `positions` (Open3D semantics, see the module doc), with outward
/// triangles and vertex normals.
pub fn alpha_shape(
    positions: &[[f64; 3]],
    alpha: f64,
    progress: &dyn Progress,
) -> Result<TriMesh, AlgoError> {
    AlphaShapeParams { alpha }.validate()?;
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

    // Vertices: the used points, in input order.
    let mut remap = vec![u32::MAX; positions.len()];
    for f in &faces {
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
    progress.report(1.0, "alpha");
    Ok(mesh)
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

//! PLY triangle-mesh reading: the vertices through the cloud reader, then the `face` element's
//! `vertex_indices` lists (polygons are fanned into triangles).

use super::scalar::{parse_f64, read_f64};
use super::{Encoding, Header, PropertyKind, malformed, read, read_header};
use crate::cloud::TriMesh;
use crate::io::{DecodeLimits, FormatError};

/// Parses a PLY mesh held in memory. Every index must name one of the vertices.
pub fn read_mesh(bytes: &[u8], max_vertices: u64) -> Result<TriMesh, FormatError> {
    // The cloud reader checks the whole body's structure, so the walk below only meets sound data.
    let cloud = read(
        bytes,
        DecodeLimits {
            max_points: max_vertices,
            body_len: Some(bytes.len() as u64),
        },
    )?;
    let header = read_header(bytes)?;
    let body = bytes.get(header.len as usize..).unwrap_or_default();
    let mut polygons = Vec::new();
    match header.encoding {
        Encoding::Ascii => ascii_faces(body, &header, &mut polygons)?,
        Encoding::BinaryLittleEndian => binary_faces::<false>(body, &header, &mut polygons)?,
        Encoding::BinaryBigEndian => binary_faces::<true>(body, &header, &mut polygons)?,
    }
    let n = cloud.positions.len() as u64;
    let mut triangles = Vec::new();
    for poly in polygons {
        if let Some(&bad) = poly.iter().find(|&&i| i as u64 >= n) {
            return Err(malformed(
                format!("a face refers to vertex {bad} but there are only {n} vertices"),
                None,
                None,
                "vertex indices below the vertex count",
            ));
        }
        for k in 1..poly.len().saturating_sub(1) {
            triangles.push([poly[0], poly[k], poly[k + 1]]);
        }
    }
    Ok(TriMesh {
        vertices: cloud.positions,
        triangles,
        vertex_normals: None,
    })
}

fn is_index_list(name: &str) -> bool {
    name == "vertex_indices" || name == "vertex_index"
}

fn index(v: f64) -> Result<u32, FormatError> {
    if v >= 0.0 && v.fract() == 0.0 && v <= u32::MAX as f64 {
        Ok(v as u32)
    } else {
        Err(malformed(
            format!("invalid vertex index {v}"),
            None,
            None,
            "a non-negative whole vertex index",
        ))
    }
}

fn truncated() -> FormatError {
    malformed(
        "the face data ends early",
        None,
        None,
        "complete face records",
    )
}

fn binary_faces<const BE: bool>(
    body: &[u8],
    header: &Header,
    out: &mut Vec<Vec<u32>>,
) -> Result<(), FormatError> {
    let mut pos = 0usize;
    let take = |pos: &mut usize, n: usize| -> Result<&[u8], FormatError> {
        let s = body.get(*pos..*pos + n).ok_or_else(truncated)?;
        *pos += n;
        Ok(s)
    };
    for el in &header.elements {
        let is_face = el.name == "face";
        if let (Some(rs), false) = (el.fixed_size(), is_face) {
            let skip =
                usize::try_from(el.count.saturating_mul(rs as u64)).map_err(|_| truncated())?;
            take(&mut pos, skip)?;
            continue;
        }
        for _ in 0..el.count {
            for p in &el.properties {
                match p.kind {
                    PropertyKind::Scalar(ty) => {
                        take(&mut pos, ty.size())?;
                    }
                    PropertyKind::List { count, item } => {
                        let n = read_f64::<BE>(count, take(&mut pos, count.size())?);
                        let n = index(n)? as usize;
                        if is_face && is_index_list(&p.name) {
                            let mut poly = Vec::with_capacity(n);
                            for _ in 0..n {
                                poly.push(index(read_f64::<BE>(
                                    item,
                                    take(&mut pos, item.size())?,
                                ))?);
                            }
                            out.push(poly);
                        } else {
                            take(&mut pos, n.saturating_mul(item.size()))?;
                        }
                    }
                }
            }
        }
    }
    Ok(())
}

fn ascii_faces(body: &[u8], header: &Header, out: &mut Vec<Vec<u32>>) -> Result<(), FormatError> {
    let text = std::str::from_utf8(body).map_err(|_| truncated())?;
    let mut lines = text.lines().filter(|l| !l.trim_ascii().is_empty());
    for el in &header.elements {
        if el.properties.is_empty() {
            continue;
        }
        let is_face = el.name == "face";
        for _ in 0..el.count {
            let line = lines.next().ok_or_else(truncated)?;
            if !is_face {
                continue;
            }
            let mut toks = line.split_ascii_whitespace();
            let mut next = |ty| {
                toks.next()
                    .and_then(|t| parse_f64(ty, t))
                    .ok_or_else(truncated)
            };
            for p in &el.properties {
                match p.kind {
                    PropertyKind::Scalar(ty) => {
                        next(ty)?;
                    }
                    PropertyKind::List { count, item } => {
                        let n = index(next(count)?)? as usize;
                        let mut poly = Vec::new();
                        for _ in 0..n {
                            let v = next(item)?;
                            if is_index_list(&p.name) {
                                poly.push(index(v)?);
                            }
                        }
                        if is_index_list(&p.name) {
                            out.push(poly);
                        }
                    }
                }
            }
        }
    }
    Ok(())
}

//! PLY writing: clouds (every field, in its type) and triangle meshes, in ascii or binary LE/BE.
//! Output goes through one reusable chunk buffer, so the writer needs no `BufWriter`.

use std::io::{self, Write};

use super::scalar::{Scalar, with_column};
use super::{Encoding, type_name};
use crate::cloud::{Field, FieldData, PointCloud, ScalarType, TriMesh, names};
use crate::io::position_type;

/// Flush threshold of the output buffer.
const CHUNK: usize = 256 * 1024;

/// Writes a cloud as PLY with every field. Positions are `float` when the cloud was read as f32 and
/// every coordinate is f32-exact, otherwise `double`, so no precision is ever lost (an ascii
/// `float` file keeps its decimals' doubles, so it is re-encoded as `double`).
pub fn write(cloud: &PointCloud, encoding: Encoding, writer: impl Write) -> io::Result<()> {
    crate::io::check_field_lengths(cloud)?;
    let pos_ty = position_type(cloud.position_type, &cloud.positions);
    Body {
        positions: &cloud.positions,
        pos_ty,
        fields: &cloud.fields,
        faces: None,
        comments: super::meta_comments(&cloud.meta),
    }
    .write(encoding, writer)
}

/// Writes a triangle mesh: vertices (with `nx ny nz` when it has vertex normals) and a `face`
/// element of `list uchar int vertex_indices`.
pub fn write_mesh(mesh: &TriMesh, encoding: Encoding, writer: impl Write) -> io::Result<()> {
    let n = mesh.vertices.len();
    if mesh
        .triangles
        .iter()
        .flatten()
        .any(|&i| i as usize >= n || i > i32::MAX as u32)
    {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("a triangle refers to a vertex index past the {n} vertices"),
        ));
    }
    let mut fields = Vec::new();
    if let Some(normals) = &mesh.vertex_normals {
        if normals.len() != n {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("{} vertex normals for {n} vertices", normals.len()),
            ));
        }
        for (k, name) in names::NORMALS.iter().enumerate() {
            fields.push(Field {
                name: name.to_string(),
                data: FieldData::F32(normals.iter().map(|v| v[k] as f32).collect()),
            });
        }
    }
    Body {
        positions: &mesh.vertices,
        pos_ty: position_type(ScalarType::F32, &mesh.vertices),
        fields: &fields,
        faces: Some(&mesh.triangles),
        comments: Vec::new(),
    }
    .write(encoding, writer)
}

/// A binary little-endian PLY cloud written run by run, for results too large to hold: the point
/// count, the position type and the columns are fixed up front (the same header `write` would give
/// the gathered cloud, when `pos_ty` is what `write` would choose).
pub struct StreamWriter<W: Write> {
    w: W,
    pos_ty: ScalarType,
    columns: Vec<(String, ScalarType)>,
    remaining: u64,
    buf: Vec<u8>,
}

impl<W: Write> StreamWriter<W> {
    /// Writes the header of `count` points with the fields of `template` (its points are ignored).
    pub fn begin(
        mut w: W,
        count: u64,
        pos_ty: ScalarType,
        template: &PointCloud,
    ) -> io::Result<StreamWriter<W>> {
        let mut buf = Vec::with_capacity(CHUNK + 4096);
        Body {
            positions: &[],
            pos_ty,
            fields: &template.fields,
            faces: None,
            comments: super::meta_comments(&template.meta),
        }
        .header(Encoding::BinaryLittleEndian, count, &mut buf);
        w.write_all(&buf)?;
        buf.clear();
        Ok(StreamWriter {
            w,
            pos_ty,
            columns: template
                .fields
                .iter()
                .map(|f| (f.name.clone(), f.data.scalar_type()))
                .collect(),
            remaining: count,
            buf,
        })
    }

    /// Writes the next points; their fields must be the template's, in order and type.
    pub fn run(&mut self, run: &PointCloud) -> io::Result<()> {
        crate::io::check_field_lengths(run)?;
        let same = run.fields.len() == self.columns.len()
            && run
                .fields
                .iter()
                .zip(&self.columns)
                .all(|(f, (n, t))| f.name == *n && f.data.scalar_type() == *t);
        if !same {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "a run's fields differ from the header's",
            ));
        }
        if run.len() as u64 > self.remaining {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "more points than the header's count",
            ));
        }
        self.remaining -= run.len() as u64;
        Body {
            positions: &run.positions,
            pos_ty: self.pos_ty,
            fields: &run.fields,
            faces: None,
            comments: Vec::new(),
        }
        .binary::<false>(&mut self.buf, &mut self.w)
    }

    /// Checks that every announced point was written and flushes.
    pub fn finish(mut self) -> io::Result<W> {
        if self.remaining != 0 {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("{} points fewer than the header's count", self.remaining),
            ));
        }
        self.w.write_all(&self.buf)?;
        self.w.flush()?;
        Ok(self.w)
    }
}

struct Body<'a> {
    positions: &'a [[f64; 3]],
    pos_ty: ScalarType,
    fields: &'a [Field],
    faces: Option<&'a [[u32; 3]]>,
    /// Extra `comment` lines (format metadata that PLY has no keyword for).
    comments: Vec<String>,
}

impl Body<'_> {
    fn write(&self, encoding: Encoding, mut w: impl Write) -> io::Result<()> {
        let mut buf = Vec::with_capacity(CHUNK + 4096);
        self.header(encoding, self.positions.len() as u64, &mut buf);
        match encoding {
            Encoding::Ascii => self.ascii(&mut buf, &mut w)?,
            Encoding::BinaryLittleEndian => self.binary::<false>(&mut buf, &mut w)?,
            Encoding::BinaryBigEndian => self.binary::<true>(&mut buf, &mut w)?,
        }
        w.write_all(&buf)?;
        w.flush()
    }

    fn header(&self, encoding: Encoding, count: u64, buf: &mut Vec<u8>) {
        let mut h = format!(
            "ply\nformat {} 1.0\ncomment generated by pointd\nelement vertex {count}\n",
            encoding.keyword(),
        );
        // Comments go before `element` so the vertex count stays where readers look for it.
        if let Some(at) = h.find("element vertex") {
            let extra: String = self
                .comments
                .iter()
                .map(|c| format!("comment {c}\n"))
                .collect();
            h.insert_str(at, &extra);
        }
        let pos = type_name(self.pos_ty);
        for axis in ["x", "y", "z"] {
            h.push_str(&format!("property {pos} {axis}\n"));
        }
        for (i, f) in self.fields.iter().enumerate() {
            h.push_str(&format!(
                "property {} {}\n",
                type_name(f.data.scalar_type()),
                header_name(&f.name, i)
            ));
        }
        if let Some(faces) = self.faces {
            h.push_str(&format!(
                "element face {}\nproperty list uchar int vertex_indices\n",
                faces.len()
            ));
        }
        h.push_str("end_header\n");
        buf.extend_from_slice(h.as_bytes());
    }

    fn record_size(&self) -> usize {
        3 * self.pos_ty.size()
            + self
                .fields
                .iter()
                .map(|f| f.data.scalar_type().size())
                .sum::<usize>()
    }

    /// Fills whole runs of records column by column, mirroring the reader's fast path.
    fn binary<const BE: bool>(&self, buf: &mut Vec<u8>, w: &mut impl Write) -> io::Result<()> {
        let rs = self.record_size();
        let per_chunk = (CHUNK / rs).max(1);
        let mut start = 0;
        while start < self.positions.len() {
            let end = (start + per_chunk).min(self.positions.len());
            let base = buf.len();
            buf.resize(base + (end - start) * rs, 0);
            let out = &mut buf[base..];
            let pos = &self.positions[start..end];
            let ps = self.pos_ty.size();
            for k in 0..3 {
                if self.pos_ty == ScalarType::F32 {
                    put_column::<f32, BE>(out, rs, k * ps, pos.iter().map(|p| p[k] as f32));
                } else {
                    put_column::<f64, BE>(out, rs, k * ps, pos.iter().map(|p| p[k]));
                }
            }
            let mut off = 3 * ps;
            for f in self.fields {
                with_column!(&f.data, v => put_column::<_, BE>(out, rs, off, v[start..end].iter().copied()));
                off += f.data.scalar_type().size();
            }
            w.write_all(buf)?;
            buf.clear();
            start = end;
        }
        for t in self.faces.unwrap_or(&[]) {
            buf.push(3);
            for &i in t {
                let mut b = [0u8; 4];
                (i as i32).put::<BE>(&mut b);
                buf.extend_from_slice(&b);
            }
            flush_if_full(buf, w)?;
        }
        Ok(())
    }

    fn ascii(&self, buf: &mut Vec<u8>, w: &mut impl Write) -> io::Result<()> {
        for (i, p) in self.positions.iter().enumerate() {
            for (k, &c) in p.iter().enumerate() {
                if k > 0 {
                    buf.push(b' ');
                }
                // The double's shortest decimal even for `float`: positions are written as
                // `float` only when f32-exact, and an ascii reader keeps a coordinate's double, so
                // the f32's own shortest decimal would read back as a different value.
                c.format(buf);
            }
            for f in self.fields {
                buf.push(b' ');
                with_column!(&f.data, v => v[i].format(buf));
            }
            buf.push(b'\n');
            flush_if_full(buf, w)?;
        }
        for t in self.faces.unwrap_or(&[]) {
            buf.extend_from_slice(format!("3 {} {} {}\n", t[0], t[1], t[2]).as_bytes());
            flush_if_full(buf, w)?;
        }
        Ok(())
    }
}

#[inline(always)]
fn put_column<T: Scalar, const BE: bool>(
    out: &mut [u8],
    rs: usize,
    off: usize,
    values: impl Iterator<Item = T>,
) {
    for (r, v) in out.chunks_exact_mut(rs).zip(values) {
        v.put::<BE>(&mut r[off..]);
    }
}

fn flush_if_full(buf: &mut Vec<u8>, w: &mut impl Write) -> io::Result<()> {
    if buf.len() >= CHUNK {
        w.write_all(buf)?;
        buf.clear();
    }
    Ok(())
}

/// A field name must be one header token; anything else would corrupt the header.
fn header_name(name: &str, index: usize) -> String {
    let clean: String = name
        .chars()
        .map(|c| if c.is_ascii_graphic() { c } else { '_' })
        .collect();
    if clean.is_empty() {
        format!("field{index}")
    } else {
        clean
    }
}

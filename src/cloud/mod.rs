//! The data model: `PointCloud` (f64 positions plus typed named columns) and `TriMesh`. No I/O here.

pub mod image;

use serde::Serialize;

/// The scalar types a column can hold; they are PLY's eight types, and every other format maps onto them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ScalarType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl ScalarType {
    /// Size of one value in bytes.
    pub fn size(self) -> usize {
        match self {
            ScalarType::I8 | ScalarType::U8 => 1,
            ScalarType::I16 | ScalarType::U16 => 2,
            ScalarType::I32 | ScalarType::U32 | ScalarType::F32 => 4,
            ScalarType::F64 => 8,
        }
    }

    /// The name used in API metadata (`fields[].type`).
    pub fn name(self) -> &'static str {
        match self {
            ScalarType::I8 => "i8",
            ScalarType::U8 => "u8",
            ScalarType::I16 => "i16",
            ScalarType::U16 => "u16",
            ScalarType::I32 => "i32",
            ScalarType::U32 => "u32",
            ScalarType::F32 => "f32",
            ScalarType::F64 => "f64",
        }
    }

    pub fn is_float(self) -> bool {
        matches!(self, ScalarType::F32 | ScalarType::F64)
    }
}

/// One column of per-point values, stored in its own type so conversions keep it exactly.
#[derive(Debug, Clone, PartialEq)]
pub enum FieldData {
    I8(Vec<i8>),
    U8(Vec<u8>),
    I16(Vec<i16>),
    U16(Vec<u16>),
    I32(Vec<i32>),
    U32(Vec<u32>),
    F32(Vec<f32>),
    F64(Vec<f64>),
}

macro_rules! each_variant {
    ($self:expr, $v:ident => $body:expr) => {
        match $self {
            FieldData::I8($v) => $body,
            FieldData::U8($v) => $body,
            FieldData::I16($v) => $body,
            FieldData::U16($v) => $body,
            FieldData::I32($v) => $body,
            FieldData::U32($v) => $body,
            FieldData::F32($v) => $body,
            FieldData::F64($v) => $body,
        }
    };
}
pub(crate) use each_variant;

pub mod stats;

impl FieldData {
    /// An empty column of the given type with room for `cap` values.
    pub fn with_capacity(ty: ScalarType, cap: usize) -> FieldData {
        match ty {
            ScalarType::I8 => FieldData::I8(Vec::with_capacity(cap)),
            ScalarType::U8 => FieldData::U8(Vec::with_capacity(cap)),
            ScalarType::I16 => FieldData::I16(Vec::with_capacity(cap)),
            ScalarType::U16 => FieldData::U16(Vec::with_capacity(cap)),
            ScalarType::I32 => FieldData::I32(Vec::with_capacity(cap)),
            ScalarType::U32 => FieldData::U32(Vec::with_capacity(cap)),
            ScalarType::F32 => FieldData::F32(Vec::with_capacity(cap)),
            ScalarType::F64 => FieldData::F64(Vec::with_capacity(cap)),
        }
    }

    pub fn scalar_type(&self) -> ScalarType {
        match self {
            FieldData::I8(_) => ScalarType::I8,
            FieldData::U8(_) => ScalarType::U8,
            FieldData::I16(_) => ScalarType::I16,
            FieldData::U16(_) => ScalarType::U16,
            FieldData::I32(_) => ScalarType::I32,
            FieldData::U32(_) => ScalarType::U32,
            FieldData::F32(_) => ScalarType::F32,
            FieldData::F64(_) => ScalarType::F64,
        }
    }

    pub fn len(&self) -> usize {
        each_variant!(self, v => v.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Value `i` widened to f64 (exact for every type).
    #[allow(clippy::unnecessary_cast)] // the macro casts the f64 column too
    pub fn get_f64(&self, i: usize) -> f64 {
        each_variant!(self, v => v[i] as f64)
    }

    /// The column widened to f64.
    #[allow(clippy::unnecessary_cast)]
    pub fn to_f64_vec(&self) -> Vec<f64> {
        each_variant!(self, v => v.iter().map(|&x| x as f64).collect())
    }

    /// Appends `x`, converted to the column's type with `as` semantics (saturating for integers).
    pub fn push_f64(&mut self, x: f64) {
        match self {
            FieldData::I8(v) => v.push(x as i8),
            FieldData::U8(v) => v.push(x as u8),
            FieldData::I16(v) => v.push(x as i16),
            FieldData::U16(v) => v.push(x as u16),
            FieldData::I32(v) => v.push(x as i32),
            FieldData::U32(v) => v.push(x as u32),
            FieldData::F32(v) => v.push(x as f32),
            FieldData::F64(v) => v.push(x),
        }
    }

    /// True when every value is zero (or there is none).
    #[allow(clippy::unnecessary_cast)]
    pub fn all_zero(&self) -> bool {
        each_variant!(self, v => v.iter().all(|&x| x as f64 == 0.0))
    }

    /// Appends `other`'s values; `false` (and nothing appended) when its type differs.
    pub fn append(&mut self, other: FieldData) -> bool {
        match (self, other) {
            (FieldData::I8(a), FieldData::I8(b)) => a.extend(b),
            (FieldData::U8(a), FieldData::U8(b)) => a.extend(b),
            (FieldData::I16(a), FieldData::I16(b)) => a.extend(b),
            (FieldData::U16(a), FieldData::U16(b)) => a.extend(b),
            (FieldData::I32(a), FieldData::I32(b)) => a.extend(b),
            (FieldData::U32(a), FieldData::U32(b)) => a.extend(b),
            (FieldData::F32(a), FieldData::F32(b)) => a.extend(b),
            (FieldData::F64(a), FieldData::F64(b)) => a.extend(b),
            _ => return false,
        }
        true
    }

    /// Keeps the values where `keep` is true, in order, in place, and gives the freed tail back.
    pub fn retain_mask(&mut self, keep: &[bool]) {
        fn go<T>(v: &mut Vec<T>, keep: &[bool]) {
            let mut i = 0;
            v.retain(|_| {
                i += 1;
                keep[i - 1]
            });
            v.shrink_to_fit();
        }
        each_variant!(self, v => go(v, keep))
    }

    /// A new column holding the values at `indices`, in that order.
    pub fn select(&self, indices: &[usize]) -> FieldData {
        match self {
            FieldData::I8(v) => FieldData::I8(indices.iter().map(|&i| v[i]).collect()),
            FieldData::U8(v) => FieldData::U8(indices.iter().map(|&i| v[i]).collect()),
            FieldData::I16(v) => FieldData::I16(indices.iter().map(|&i| v[i]).collect()),
            FieldData::U16(v) => FieldData::U16(indices.iter().map(|&i| v[i]).collect()),
            FieldData::I32(v) => FieldData::I32(indices.iter().map(|&i| v[i]).collect()),
            FieldData::U32(v) => FieldData::U32(indices.iter().map(|&i| v[i]).collect()),
            FieldData::F32(v) => FieldData::F32(indices.iter().map(|&i| v[i]).collect()),
            FieldData::F64(v) => FieldData::F64(indices.iter().map(|&i| v[i]).collect()),
        }
    }
}

/// A named per-point column (normals, colours, intensity and any extra property are all fields).
#[derive(Debug, Clone, PartialEq)]
pub struct Field {
    pub name: String,
    pub data: FieldData,
}

/// Well-known field names. Normals are `nx ny nz`, colours `red green blue [alpha]`.
pub mod names {
    pub const NORMALS: [&str; 3] = ["nx", "ny", "nz"];
    pub const COLORS: [&str; 3] = ["red", "green", "blue"];
    pub const ALPHA: &str = "alpha";
    pub const INTENSITY: &str = "intensity";
}

/// A point cloud. Positions are f64 throughout, so UTM-scale coordinates keep sub-millimetre precision;
/// every other attribute is a typed column in `fields`, in file order.
#[derive(Debug, Clone, PartialEq)]
pub struct PointCloud {
    pub positions: Vec<[f64; 3]>,
    /// The type the positions were read as (F32 or F64); writers use it so conversions keep the type.
    pub position_type: ScalarType,
    pub fields: Vec<Field>,
    /// Format-level facts that must survive a round trip (organized grid, LAS quantisation).
    pub meta: CloudMeta,
}

/// Format metadata carried alongside the points; empty for clouds built in memory.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CloudMeta {
    /// An organized (image-like) cloud of `width × height` points in row order, as PCD and depth
    /// cameras produce; invalid pixels are NaN points. Dropped as soon as points are selected.
    pub organized: Option<Organized>,
    /// The LAS quantisation the positions came from, so a LAS download re-encodes the same integers.
    pub las: Option<LasMeta>,
    /// The sensor pose of a PCD file (`VIEWPOINT tx ty tz qw qx qy qz`) when it is not the identity.
    pub viewpoint: Option<[f64; 7]>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Organized {
    pub width: u32,
    pub height: u32,
}

/// The parts of a LAS header needed to write the points back bit-identically.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LasMeta {
    pub scale: [f64; 3],
    pub offset: [f64; 3],
    /// LAS point data record format, 0..=10.
    pub point_format: u8,
    /// (major, minor), e.g. (1, 4).
    pub version: (u8, u8),
}

impl Default for PointCloud {
    fn default() -> Self {
        PointCloud {
            positions: Vec::new(),
            position_type: ScalarType::F32,
            fields: Vec::new(),
            meta: CloudMeta::default(),
        }
    }
}

impl PointCloud {
    pub fn from_positions(positions: Vec<[f64; 3]>) -> PointCloud {
        PointCloud {
            positions,
            position_type: ScalarType::F64,
            fields: Vec::new(),
            meta: CloudMeta::default(),
        }
    }

    pub fn len(&self) -> usize {
        self.positions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    pub fn field(&self, name: &str) -> Option<&Field> {
        self.fields.iter().find(|f| f.name == name)
    }

    pub fn field_mut(&mut self, name: &str) -> Option<&mut Field> {
        self.fields.iter_mut().find(|f| f.name == name)
    }

    /// Adds a column, replacing any column of the same name (in place, keeping its position).
    pub fn set_field(&mut self, name: &str, data: FieldData) {
        debug_assert_eq!(data.len(), self.len());
        match self.field_mut(name) {
            Some(f) => f.data = data,
            None => self.fields.push(Field {
                name: name.to_string(),
                data,
            }),
        }
    }

    pub fn remove_field(&mut self, name: &str) -> Option<Field> {
        let i = self.fields.iter().position(|f| f.name == name)?;
        Some(self.fields.remove(i))
    }

    /// Normals as f64 triples, when all of `nx ny nz` are present.
    pub fn normals(&self) -> Option<Vec<[f64; 3]>> {
        self.triple(names::NORMALS)
    }

    /// Writes `nx ny nz` as f32 columns (keeping the existing type if they exist).
    pub fn set_normals(&mut self, normals: &[[f64; 3]]) {
        self.set_triple(names::NORMALS, normals, ScalarType::F32);
    }

    /// Colours as f64 triples in their stored scale (0..255 for u8, 0..65535 for u16, 0..1 for floats).
    pub fn colors(&self) -> Option<Vec<[f64; 3]>> {
        self.triple(names::COLORS)
    }

    fn triple(&self, names3: [&str; 3]) -> Option<Vec<[f64; 3]>> {
        let a = &self.field(names3[0])?.data;
        let b = &self.field(names3[1])?.data;
        let c = &self.field(names3[2])?.data;
        Some(
            (0..self.len())
                .map(|i| [a.get_f64(i), b.get_f64(i), c.get_f64(i)])
                .collect(),
        )
    }

    /// Writes three columns from triples; existing columns keep their type, new ones get `default_ty`.
    pub fn set_triple(&mut self, names3: [&str; 3], values: &[[f64; 3]], default_ty: ScalarType) {
        for (k, name) in names3.iter().enumerate() {
            let ty = self
                .field(name)
                .map(|f| f.data.scalar_type())
                .unwrap_or(default_ty);
            let mut col = FieldData::with_capacity(ty, values.len());
            for v in values {
                col.push_f64(round_for(ty, v[k]));
            }
            self.set_field(name, col);
        }
    }

    /// A new cloud with the points at `indices` (in that order) and every field carried along.
    pub fn select(&self, indices: &[usize]) -> PointCloud {
        PointCloud {
            positions: indices.iter().map(|&i| self.positions[i]).collect(),
            position_type: self.position_type,
            fields: self
                .fields
                .iter()
                .map(|f| Field {
                    name: f.name.clone(),
                    data: f.data.select(indices),
                })
                .collect(),
            // A selection is no longer a full grid; the quantisation still describes its points.
            meta: CloudMeta {
                organized: None,
                ..self.meta
            },
        }
    }

    /// Keeps the points where `keep` is true, in order, with every field: the same cloud as
    /// `select` of those indices, compacted in place so a filter's result needs no second copy.
    pub fn retain_mask(&mut self, keep: &[bool]) {
        assert_eq!(keep.len(), self.len(), "one flag per point");
        let mut i = 0;
        self.positions.retain(|_| {
            i += 1;
            keep[i - 1]
        });
        self.positions.shrink_to_fit();
        for f in &mut self.fields {
            f.data.retain_mask(keep);
        }
        self.meta.organized = None;
    }

    /// True when all three coordinates of point `i` are finite.
    pub fn is_finite(&self, i: usize) -> bool {
        self.positions[i].iter().all(|c| c.is_finite())
    }

    /// Number of points with a NaN or infinite coordinate.
    pub fn nan_count(&self) -> usize {
        self.positions
            .iter()
            .filter(|p| !p.iter().all(|c| c.is_finite()))
            .count()
    }

    /// Axis-aligned bounds of the finite points, or `None` if there are none.
    pub fn bounds(&self) -> Option<([f64; 3], [f64; 3])> {
        let mut bounds = None;
        stats::extend_bounds(&mut bounds, &self.positions);
        bounds
    }
}

/// Integer columns round to nearest when written from computed f64 values (e.g. averaged colours).
fn round_for(ty: ScalarType, x: f64) -> f64 {
    if ty.is_float() { x } else { x.round() }
}

/// A triangle mesh (alpha shapes, simulator scenes).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TriMesh {
    pub vertices: Vec<[f64; 3]>,
    pub triangles: Vec<[u32; 3]>,
    pub vertex_normals: Option<Vec<[f64; 3]>>,
}

//! Spill files of tiled jobs: runs of points, each point with a sort key (its index in the input, or
//! a voxel key), written column by column in native little-endian form and read back exactly. A
//! private scratch format in the data directory; it never leaves the process that wrote it.

use std::fs::File;
use std::io::{self, BufReader, BufWriter, Read, Write};
use std::path::Path;

use crate::cloud::{Field, FieldData, PointCloud, ScalarType, each_variant};

const MAGIC: &[u8; 8] = b"PDSPILL2";

/// The columns every run of a spill file has.
#[derive(Debug, Clone, PartialEq)]
pub struct Schema {
    /// 8 (an input index) or 16 (a voxel key).
    pub key_bytes: usize,
    /// Whether positions are stored (results that are values per input point need none: read back,
    /// their positions are zero).
    pub positions: bool,
    pub position_type: ScalarType,
    pub fields: Vec<(String, ScalarType)>,
}

impl Schema {
    /// The columns of `cloud`, with positions and keys of `key_bytes`.
    pub fn of(cloud: &PointCloud, key_bytes: usize) -> Schema {
        Schema {
            key_bytes,
            positions: true,
            position_type: cloud.position_type,
            fields: cloud
                .fields
                .iter()
                .map(|f| (f.name.clone(), f.data.scalar_type()))
                .collect(),
        }
    }

    /// The same columns without positions.
    pub fn without_positions(mut self) -> Schema {
        self.positions = false;
        self
    }

    /// Bytes per point on disk, key included.
    pub fn record_bytes(&self) -> usize {
        self.key_bytes
            + if self.positions { 24 } else { 0 }
            + self.fields.iter().map(|(_, t)| t.size()).sum::<usize>()
    }
}

const TYPES: [ScalarType; 8] = [
    ScalarType::I8,
    ScalarType::U8,
    ScalarType::I16,
    ScalarType::U16,
    ScalarType::I32,
    ScalarType::U32,
    ScalarType::F32,
    ScalarType::F64,
];

fn type_code(t: ScalarType) -> u8 {
    TYPES.iter().position(|&x| x == t).unwrap_or(7) as u8
}

fn bad(what: &str) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidData, format!("spill file: {what}"))
}

/// A column type read from its little-endian bytes.
trait Le: Sized {
    fn from_le(b: &[u8]) -> Self;
}

macro_rules! le {
    ($($t:ty),*) => {$(
        impl Le for $t {
            #[inline]
            fn from_le(b: &[u8]) -> $t {
                let mut a = [0u8; std::mem::size_of::<$t>()];
                a.copy_from_slice(b);
                <$t>::from_le_bytes(a)
            }
        }
    )*};
}
le!(i8, u8, i16, u16, i32, u32, u64, f32, f64, u128);

fn extend_le<T: Le>(v: &mut Vec<T>, raw: &[u8]) {
    v.extend(raw.chunks_exact(std::mem::size_of::<T>()).map(T::from_le));
}

/// Appends runs to a spill file.
pub struct SpillWriter {
    out: BufWriter<File>,
    schema: Schema,
    points: u64,
    buf: Vec<u8>,
}

impl SpillWriter {
    pub fn create(path: &Path, schema: &Schema, buffer: usize) -> io::Result<SpillWriter> {
        let mut out = BufWriter::with_capacity(buffer, File::create(path)?);
        if schema.key_bytes != 8 && schema.key_bytes != 16 {
            return Err(bad("keys are 8 or 16 bytes"));
        }
        out.write_all(MAGIC)?;
        out.write_all(&[
            schema.key_bytes as u8,
            u8::from(schema.positions),
            type_code(schema.position_type),
        ])?;
        out.write_all(&(schema.fields.len() as u32).to_le_bytes())?;
        for (name, ty) in &schema.fields {
            out.write_all(&[type_code(*ty)])?;
            out.write_all(&(name.len() as u32).to_le_bytes())?;
            out.write_all(name.as_bytes())?;
        }
        Ok(SpillWriter {
            out,
            schema: schema.clone(),
            points: 0,
            buf: Vec::new(),
        })
    }

    pub fn points(&self) -> u64 {
        self.points
    }

    /// Writes `cloud` (of this file's schema) with one key per point.
    pub fn push(&mut self, cloud: &PointCloud, keys: &[u128]) -> io::Result<()> {
        let n = cloud.len();
        if keys.len() != n || cloud.fields.len() != self.schema.fields.len() {
            return Err(bad("a run does not match its schema"));
        }
        if n == 0 {
            return Ok(());
        }
        let b = &mut self.buf;
        b.clear();
        b.extend_from_slice(&(n as u64).to_le_bytes());
        for k in keys {
            if self.schema.key_bytes == 8 {
                let k = u64::try_from(*k).map_err(|_| bad("a key does not fit 8 bytes"))?;
                b.extend_from_slice(&k.to_le_bytes());
            } else {
                b.extend_from_slice(&k.to_le_bytes());
            }
        }
        if self.schema.positions {
            for p in &cloud.positions {
                for c in p {
                    b.extend_from_slice(&c.to_le_bytes());
                }
            }
        }
        for (f, (name, ty)) in cloud.fields.iter().zip(&self.schema.fields) {
            if f.name != *name || f.data.scalar_type() != *ty || f.data.len() != n {
                return Err(bad("a run's field does not match its schema"));
            }
            each_variant!(&f.data, v => for x in v { b.extend_from_slice(&x.to_le_bytes()) });
        }
        self.out.write_all(b)?;
        self.points += n as u64;
        Ok(())
    }

    /// Flushes and closes the file (a spill is complete only once this returns).
    pub fn finish(mut self) -> io::Result<u64> {
        self.out.flush()?;
        self.out.get_ref().sync_data()?;
        Ok(self.points)
    }
}

/// Reads the runs of a spill file back, in the order written.
pub struct SpillReader {
    input: BufReader<File>,
    pub schema: Schema,
    buf: Vec<u8>,
}

fn read_u32(r: &mut impl Read) -> io::Result<u32> {
    let mut b = [0u8; 4];
    r.read_exact(&mut b)?;
    Ok(u32::from_le_bytes(b))
}

fn type_of(code: u8) -> io::Result<ScalarType> {
    TYPES
        .get(code as usize)
        .copied()
        .ok_or_else(|| bad("unknown type"))
}

impl SpillReader {
    pub fn open(path: &Path) -> io::Result<SpillReader> {
        let mut input = BufReader::with_capacity(1 << 20, File::open(path)?);
        let mut magic = [0u8; 8];
        input.read_exact(&mut magic)?;
        if &magic != MAGIC {
            return Err(bad("bad magic"));
        }
        let mut head = [0u8; 3];
        input.read_exact(&mut head)?;
        let (key_bytes, positions) = (head[0] as usize, head[1] != 0);
        if key_bytes != 8 && key_bytes != 16 {
            return Err(bad("bad key width"));
        }
        let position_type = type_of(head[2])?;
        let mut t = [0u8; 1];
        let nf = read_u32(&mut input)? as usize;
        let mut fields = Vec::with_capacity(nf.min(1024));
        for _ in 0..nf {
            input.read_exact(&mut t)?;
            let ty = type_of(t[0])?;
            let len = read_u32(&mut input)? as usize;
            let mut name = vec![0u8; len.min(1 << 16)];
            input.read_exact(&mut name)?;
            fields.push((
                String::from_utf8(name).map_err(|_| bad("bad field name"))?,
                ty,
            ));
        }
        Ok(SpillReader {
            input,
            schema: Schema {
                key_bytes,
                positions,
                position_type,
                fields,
            },
            buf: Vec::new(),
        })
    }

    /// The next run and its keys, or `None` at the end.
    pub fn next_run(&mut self) -> io::Result<Option<(PointCloud, Vec<u128>)>> {
        let mut nb = [0u8; 8];
        match self.input.read_exact(&mut nb) {
            Ok(()) => {}
            Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(None),
            Err(e) => return Err(e),
        }
        let n = u64::from_le_bytes(nb) as usize;
        let bytes = n * self.schema.record_bytes();
        self.buf.resize(bytes, 0);
        self.input.read_exact(&mut self.buf)?;
        let mut at = 0usize;
        let b = &self.buf;
        let mut take = |len: usize| {
            let s = &b[at..at + len];
            at += len;
            s
        };
        let kb = self.schema.key_bytes;
        let keys: Vec<u128> = take(kb * n)
            .chunks_exact(kb)
            .map(|c| {
                if kb == 8 {
                    <u64 as Le>::from_le(c) as u128
                } else {
                    <u128 as Le>::from_le(c)
                }
            })
            .collect();
        let positions: Vec<[f64; 3]> = if self.schema.positions {
            take(24 * n)
                .chunks_exact(24)
                .map(|c| {
                    let f = |k: usize| f64::from_le(&c[8 * k..8 * k + 8]);
                    [f(0), f(1), f(2)]
                })
                .collect()
        } else {
            vec![[0.0; 3]; n]
        };
        let mut fields = Vec::with_capacity(self.schema.fields.len());
        for (name, ty) in &self.schema.fields {
            let mut data = FieldData::with_capacity(*ty, n);
            let raw = take(ty.size() * n);
            each_variant!(&mut data, v => extend_le(v, raw));
            fields.push(Field {
                name: name.clone(),
                data,
            });
        }
        Ok(Some((
            PointCloud {
                positions,
                position_type: self.schema.position_type,
                fields,
                meta: Default::default(),
            },
            keys,
        )))
    }

    /// Every remaining run, gathered into one cloud with its keys.
    pub fn read_all(mut self) -> io::Result<(PointCloud, Vec<u128>)> {
        let mut cloud = PointCloud {
            position_type: self.schema.position_type,
            fields: self
                .schema
                .fields
                .iter()
                .map(|(name, ty)| Field {
                    name: name.clone(),
                    data: FieldData::with_capacity(*ty, 0),
                })
                .collect(),
            ..Default::default()
        };
        let mut keys = Vec::new();
        while let Some((run, k)) = self.next_run()? {
            cloud.positions.extend_from_slice(&run.positions);
            for (f, g) in cloud.fields.iter_mut().zip(run.fields) {
                f.data.append(g.data);
            }
            keys.extend_from_slice(&k);
        }
        Ok((cloud, keys))
    }
}

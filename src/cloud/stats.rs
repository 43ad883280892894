//! A cloud's summary (point count, non-finite count, bounds, per-field type and range), built run
//! by run so an upload is described without holding its points.

use super::{FieldData, PointCloud, ScalarType};

/// One field's type and the range of its finite values.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldStats {
    pub name: String,
    pub ty: ScalarType,
    /// The smallest and largest finite value; `None` while there is none.
    pub range: Option<(f64, f64)>,
    /// Every value is a finite whole number (true while there is none).
    pub whole: bool,
}

/// What the metadata of a stored cloud says about its points.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CloudStats {
    pub points: u64,
    /// Points with a NaN or infinite coordinate.
    pub non_finite: u64,
    /// Bounds of the finite points.
    pub bounds: Option<([f64; 3], [f64; 3])>,
    pub fields: Vec<FieldStats>,
}

impl CloudStats {
    /// The summary of a whole cloud: the same as adding it in any number of consecutive runs.
    pub fn of(cloud: &PointCloud) -> CloudStats {
        let mut s = CloudStats::default();
        s.add(cloud);
        s
    }

    /// Adds the next run of points. The first run names the fields; later runs must have the same
    /// fields in the same order (decoders guarantee it), else the extra ones are ignored.
    pub fn add(&mut self, run: &PointCloud) {
        if self.fields.is_empty() && self.points == 0 {
            self.fields = run
                .fields
                .iter()
                .map(|f| FieldStats {
                    name: f.name.clone(),
                    ty: f.data.scalar_type(),
                    range: None,
                    whole: true,
                })
                .collect();
        }
        self.points += run.len() as u64;
        self.non_finite += extend_bounds(&mut self.bounds, &run.positions);
        for (s, f) in self.fields.iter_mut().zip(&run.fields) {
            let (range, whole) = column_range(&f.data);
            s.whole &= whole;
            if let Some((a, b)) = range {
                s.range = Some(match s.range {
                    Some((lo, hi)) => (lo.min(a), hi.max(b)),
                    None => (a, b),
                });
            }
        }
    }

    /// The type of the f64 fields of `names` once narrowed as `io::Decoded::bytes_if_whole` says:
    /// u8 when every value is a whole number in 0..=255, else f32 (whose range is then rounded).
    pub fn bytes_if_whole(&mut self, names: &[&str]) {
        for f in &mut self.fields {
            if f.ty == ScalarType::F64 && names.contains(&f.name.as_str()) {
                if fits_bytes(f.whole, f.range) {
                    f.ty = ScalarType::U8;
                } else {
                    f.ty = ScalarType::F32;
                    // Rounding to f32 is monotonic, so the range of the rounded values is the
                    // rounded range; were an end past f32's range (an infinite colour), the
                    // finite range is not known here and is left out.
                    f.range = f.range.and_then(|(lo, hi)| {
                        let (a, b) = ((lo as f32) as f64, (hi as f32) as f64);
                        (a.is_finite() && b.is_finite()).then_some((a, b))
                    });
                }
            }
        }
    }

    /// Leaves out the fields of `names` whose every value is zero (LAS flags that no point sets).
    pub fn drop_if_zero(&mut self, names: &[&str]) {
        self.fields.retain(|f| {
            !(names.contains(&f.name.as_str()) && f.range.is_none_or(|r| r == (0.0, 0.0)))
        });
    }
}

/// Widens `bounds` to the finite points of `positions`; returns how many were not finite.
pub(crate) fn extend_bounds(
    bounds: &mut Option<([f64; 3], [f64; 3])>,
    positions: &[[f64; 3]],
) -> u64 {
    let (mut lo, mut hi) = bounds.unwrap_or(([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]));
    let mut non_finite = 0;
    for p in positions {
        if p.iter().all(|c| c.is_finite()) {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        } else {
            non_finite += 1;
        }
    }
    if non_finite < positions.len() as u64 {
        *bounds = Some((lo, hi));
    }
    non_finite
}

/// Whether a column with this wholeness and range is bytes: every value a whole number in 0..=255.
pub(crate) fn fits_bytes(whole: bool, range: Option<(f64, f64)>) -> bool {
    whole && range.is_none_or(|(lo, hi)| lo >= 0.0 && hi <= 255.0)
}

/// The smallest and largest finite value of a column, widened to f64 (exact for every type), and
/// whether every value is a finite whole number.
#[allow(clippy::unnecessary_cast)] // the macro casts the f64 column too
pub(crate) fn column_range(data: &FieldData) -> (Option<(f64, f64)>, bool) {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    let mut whole = true;
    each_variant!(data, v => for &x in v.iter() {
        let x = x as f64;
        whole &= x.fract() == 0.0;
        if x.is_finite() {
            lo = lo.min(x);
            hi = hi.max(x);
        }
    });
    ((lo <= hi).then_some((lo, hi)), whole)
}

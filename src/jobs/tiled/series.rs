//! `changeSeries` tiled: epoch 1 (the core points' cloud) is tiled, each tile gets every other
//! epoch within its halo and computes every pair at its owned core points as the whole run does;
//! the merge takes the per-pair statistics, the time series and `pairs.csv` from the merged values
//! in core-point order, as the whole run computes them.

use serde_json::{Value, json};

use super::{
    Merged, Other, Output, Rule, Scratch, TileWork, initial_halo, knn_halo, merge_rows,
    owned_core_points, result_rows,
};
use crate::algo::Progress;
use crate::algo::change::{M3c2Result, c2c_with};
use crate::algo::spatial::{KdIndex, is_finite3};
use crate::algo::tile::TilePlan;
use crate::cloud::stats::CloudStats;
use crate::cloud::{FieldData, PointCloud, ScalarType};
use crate::io::spill::Schema;
use crate::jobs::JobError;
use crate::jobs::change_detection::{self as cd, CorePoints, Method};
use crate::jobs::change_series::{self as cs, Mode, PairResult};

/// The rule of a `changeSeries` job, when it tiles: not with `align` (ICP moves whole epochs), and
/// for M3C2 only with core points "all" or `everyN` (a voxel grid or another cloud is not chosen
/// tile by tile).
pub(super) fn rule(p: &cs::Params) -> Option<Rule> {
    let m = &p.measure;
    let tiles = m.align.is_none()
        && match m.method {
            Method::C2c => true,
            Method::M3c2 => matches!(
                m.core_points,
                None | Some(CorePoints::All(_) | CorePoints::EveryN { .. })
            ),
        };
    tiles.then(|| Rule::Series(Box::new(p.clone())))
}

/// Whether epoch 1's non-finite points are core points (with undefined values), as they are for
/// c2c (every point of epoch 1) and M3C2 on all points.
pub(super) fn keeps_non_finite(p: &cs::Params) -> bool {
    match p.measure.method {
        Method::C2c => true,
        Method::M3c2 => matches!(p.measure.core_points, None | Some(CorePoints::All(_))),
    }
}

/// M3C2: the halo of `Rule::M3c2`, which holds every point of both epochs of any pair that a normal
/// or a cylinder counts. c2c: that of `Rule::C2c`; consecutive pairs after the first go through a
/// stand-in (a core point's nearest point of the earlier epoch), so their reach starts one nearest
/// distance further.
pub(super) fn halo(p: &cs::Params, plan: &TilePlan) -> f64 {
    let m = &p.measure;
    match m.method {
        Method::M3c2 => initial_halo(&Rule::M3c2(Box::new(m.clone())), plan, None),
        Method::C2c => {
            let pair = initial_halo(
                &Rule::C2c {
                    max_distance: m.max_distance,
                },
                plan,
                None,
            );
            match p.mode {
                Mode::Reference => pair,
                Mode::Consecutive => pair + knn_halo(plan, 1),
            }
        }
    }
}

/// What a tile gives: its rows (the result cloud's columns at its owned core points, keyed by
/// input index), or the halo it needs to be exact.
pub(super) enum TileOut {
    Rows(Box<(PointCloud, Vec<u128>, Schema)>),
    Grow(f64),
}

/// An empty result cloud with the whole run's columns: per pair (in pair order) the M3C2 fields
/// or the c2c distance, each suffixed `_a_b`, then `cumulative`.
fn columns(p: &cs::Params, pairs: &[(usize, usize)]) -> PointCloud {
    let mut c = PointCloud::from_positions(Vec::new());
    for &(a, b) in pairs {
        put_pair(&mut c, p.measure.method, a, b, &M3c2Result::default(), &[]);
    }
    c.set_field("cumulative", FieldData::F64(Vec::new()));
    c
}

/// Writes one pair's columns, as the whole run does (`m3c2` for M3C2; `distance` for c2c).
fn put_pair(
    c: &mut PointCloud,
    method: Method,
    a: usize,
    b: usize,
    m3c2: &M3c2Result,
    distance: &[f64],
) {
    let suffix = cs::suffix(a, b);
    match method {
        Method::M3c2 => cd::put_m3c2_fields(c, m3c2, &m3c2.significant(), &suffix),
        Method::C2c => c.set_field(
            &format!("distance{suffix}"),
            FieldData::F64(distance.to_vec()),
        ),
    }
}

/// One tile: every pair at the tile's owned core points. Epoch 1 is the tile's cloud (owned and
/// halo points), epoch k + 2 is `others[k]`.
pub(super) fn tile(
    p: &cs::Params,
    work: &TileWork,
    cloud: &PointCloud,
    keys: &[u128],
    owned: &[bool],
    others: &[Other],
    progress: &dyn Progress,
) -> Result<TileOut, JobError> {
    let m = &p.measure;
    let mine = match m.method {
        Method::M3c2 => owned_core_points(m, cloud, keys, owned),
        Method::C2c => (0..cloud.len()).filter(|&i| owned[i]).collect(),
    };
    let core: Vec<[f64; 3]> = mine.iter().map(|&i| cloud.positions[i]).collect();
    let epochs: Vec<&[[f64; 3]]> = std::iter::once(&cloud.positions[..])
        .chain(others.iter().map(|o| &o.cloud.positions[..]))
        .collect();
    let pairs = cs::pairs(p.mode, epochs.len());
    let mut out = PointCloud::from_positions(core.clone());
    let mut results = Vec::with_capacity(pairs.len());
    let mut needed: f64 = 0.0;
    let index = match m.method {
        Method::C2c => epochs
            .iter()
            .map(|e| KdIndex::new(e))
            .collect::<Result<Vec<_>, _>>()?,
        Method::M3c2 => Vec::new(),
    };
    for &(a, b) in &pairs {
        progress.check()?;
        let (res, distance) = match m.method {
            Method::M3c2 => {
                let res = cd::run_m3c2_about(
                    m,
                    epochs[a],
                    epochs[b],
                    &core,
                    pair_origin(work, a, b),
                    progress,
                )?;
                let d = res.distance.clone();
                (res, d)
            }
            Method::C2c => {
                let c = C2cPair {
                    work,
                    index: &index,
                    epochs: &epochs,
                    others,
                    max_distance: m.max_distance,
                };
                match c.distances(&core, a, b, progress)? {
                    Ok(d) => (M3c2Result::default(), d),
                    Err(need) => {
                        needed = needed.max(need);
                        continue;
                    }
                }
            }
        };
        put_pair(&mut out, m.method, a, b, &res, &distance);
        results.push(PairResult {
            from: a,
            to: b,
            distance,
            significant: None,
            summary: Value::Null,
        });
    }
    if needed > 0.0 {
        return Ok(TileOut::Grow(needed));
    }
    // Per core point, so a tile's values are the whole run's.
    let cumulative = cs::cumulative(p.mode, &results, core.len());
    out.set_field("cumulative", FieldData::F64(cumulative));
    let schema = Schema::of(&out, 8);
    let keys = mine.iter().map(|&i| keys[i]).collect();
    Ok(TileOut::Rows(Box::new((out, keys, schema))))
}

/// The origin the whole run centres pair (a, b) on (`cd::run_m3c2`'s shared origin: the centre
/// of epoch a's finite bounds, else epoch b's, else the core points'). Without a finite point in
/// either epoch every value of the pair is undefined, whatever the origin.
fn pair_origin(work: &TileWork, a: usize, b: usize) -> [f64; 3] {
    let of = |e: usize| match e {
        0 => Some(work.origin),
        k => work.other_origins[k - 1],
    };
    of(a).or_else(|| of(b)).unwrap_or(work.origin)
}

/// A c2c pair in a tile.
struct C2cPair<'a> {
    work: &'a TileWork<'a>,
    /// Each epoch's tile points, indexed.
    index: &'a [KdIndex],
    epochs: &'a [&'a [[f64; 3]]],
    others: &'a [Other],
    max_distance: Option<f64>,
}

impl C2cPair<'_> {
    /// Whether the tile holds every finite point of epoch `e` (its halo covers the whole epoch).
    fn all(&self, e: usize) -> bool {
        e > 0 && self.others[e - 1].all
    }

    /// The pair's distances at `core` (as `change_series::c2c_at_core`), or `Err(halo)` when a
    /// stand-in or a nearest point may lie past the tile's halo (the halo that would hold it).
    fn distances(
        &self,
        core: &[[f64; 3]],
        a: usize,
        b: usize,
        progress: &dyn Progress,
    ) -> Result<Result<Vec<f64>, f64>, JobError> {
        let TileWork { plan, t, halo, .. } = *self.work;
        let room = |q: &[f64; 3]| plan.room(t, q, halo);
        let mut needed: f64 = 0.0;
        // Where each core point's nearest point of epoch b is looked for from, and how far that
        // is from the core point.
        let (from, reach) = if a == 0 {
            (core.to_vec(), vec![0.0; core.len()])
        } else {
            let (s, d) = cs::stand_ins(core, &self.index[a], self.epochs[a], progress)?;
            if !self.all(a) {
                for (k, q) in core.iter().enumerate() {
                    if !is_finite3(q) {
                        continue;
                    }
                    if self.index[a].is_empty() {
                        needed = f64::INFINITY;
                    } else if d[k] > room(q) {
                        needed = needed.max(d[k]);
                    }
                }
            }
            (s, d)
        };
        if needed > 0.0 {
            return Ok(Err(needed));
        }
        let to = &self.index[b];
        let d = if !to.is_empty() {
            c2c_with(to, &from, self.max_distance, progress)?
        } else if self.all(b) {
            // Epoch b has no finite point at all: undefined, as in the whole run.
            vec![f64::NAN; from.len()]
        } else {
            match self.max_distance {
                // Nothing within the tile's reach; checked below against the cap.
                Some(cap) => from
                    .iter()
                    .map(|q| if is_finite3(q) { cap } else { f64::NAN })
                    .collect(),
                None => return Ok(Err(f64::INFINITY)),
            }
        };
        // From the core point itself with a cap, the halo (at least the cap) holds every point
        // that could count; else each answer must lie within the tile's reach of where it was
        // looked for from.
        let checked = !(self.all(b) || a == 0 && self.max_distance.is_some());
        if checked {
            for (k, q) in from.iter().enumerate() {
                if is_finite3(q) && d[k] > room(q) {
                    needed = needed.max(reach[k] + d[k]);
                }
            }
        }
        Ok(if needed > 0.0 { Err(needed) } else { Ok(d) })
    }
}

/// The final pass: the tiles' rows merged by input index into the result file, and the summary and
/// `pairs.csv` from the merged values (the change regions cluster the significant core points,
/// held in memory with every pair's distances: 8 B per core point and pair).
pub(super) fn merge(
    p: &cs::Params,
    epochs: usize,
    scratch: &Scratch,
    n_tiles: usize,
    path: &std::path::Path,
    progress: &dyn Progress,
) -> Result<(Value, CloudStats, String), JobError> {
    let m = &p.measure;
    let pairs = cs::pairs(p.mode, epochs);
    let template = columns(p, &pairs);
    let count = result_rows(scratch, n_tiles)?;
    let m3c2 = m.method == Method::M3c2;
    let mut cols = Vec::with_capacity(pairs.len());
    for &(a, b) in &pairs {
        cols.push(Merged::new(&template, &cs::suffix(a, b), m3c2, count)?);
    }
    let mut out = Output::create(path, count, ScalarType::F64, &template)?;
    merge_rows(
        scratch,
        n_tiles,
        &template,
        count,
        &mut out,
        progress,
        |run, r| cols.iter_mut().for_each(|c| c.add(run, r)),
    )?;
    let stats = out.finish(&template)?;
    let mut results = Vec::with_capacity(pairs.len());
    for (&(a, b), col) in pairs.iter().zip(cols) {
        progress.check()?;
        let mut summary = json!({"from": a + 1, "to": b + 1});
        let regions = if m3c2 {
            col.regions(m, progress)?
        } else {
            Vec::new()
        };
        let res = M3c2Result {
            distance: col.distance,
            ..Default::default()
        };
        let significant = m3c2.then(|| {
            cs::m3c2_pair_summary(&mut summary, &res, &col.significant, &regions);
            col.significant
        });
        summary["distance"] = cd::stats_json(&res.distance);
        results.push(PairResult {
            from: a,
            to: b,
            distance: res.distance,
            significant,
            summary,
        });
    }
    let (_, summary, csv) = cs::finish(p, &results, epochs, count as usize);
    Ok((summary, stats, csv))
}

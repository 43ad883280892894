//! Tiled execution of clouds too large to hold: the input is decoded in streaming passes, split into
//! x/y tiles (each with the halo its kind's neighbourhoods need) spilled to scratch files, every
//! tile processed on its own, and the results merged into one PLY written run by run. The result
//! equals the whole-cloud run's, point for point and bit for bit (see each `Rule`).
//!
//! Resumable: the split and each tile's result are committed to the scratch directory by rename,
//! under a fingerprint of the plan, so a run killed part way reuses what was finished.

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use serde_json::{Value, json};

use super::change_detection::{self as cd, CorePoints};
use super::{
    JobError, JobSpec, OutputArtifact, change_series, downsample, features as ft, filter, ground,
    segment,
};
use crate::algo::change::{M3c2Result, change_regions};
use crate::algo::filter::{self as f, SorThreshold, StatisticalParams};
use crate::algo::ground::{CELL_LOW, CELL_OBJECT, CELL_OCCUPIED, Frame, FrameBuilder, SmrfParams};
use crate::algo::spatial::{KdIndex, VoxelGrid, is_finite3, pack_key};
use crate::algo::tile::{CellGrid, TilePlan, count_cells};
use crate::algo::{self, Progress};
use crate::cloud::stats::{CloudStats, fits_bytes};
use crate::cloud::{CloudMeta, Field, FieldData, PointCloud, ScalarType};
use crate::code::Code;
use crate::io::spill::{Schema, SpillReader, SpillWriter};
use crate::io::{Decoded, FormatError, PointSink, RUN_POINTS, ply};

mod series;

/// A cloud that can be decoded again from its start, as often as a tiled job needs.
pub trait Source: Sync {
    /// Decodes every point into `sink`, run by run, in file order.
    fn decode(&self, sink: &mut dyn PointSink) -> Result<Decoded, JobError>;

    /// Decodes only the points of `ranges` (ascending, disjoint index ranges, each ending its
    /// run), or `None` when the source cannot seek to a point (then `decode` reads them all).
    fn decode_ranges(
        &self,
        _ranges: &[(u64, u64)],
        _sink: &mut dyn PointSink,
    ) -> Option<Result<Decoded, JobError>> {
        None
    }

    /// The bounds of the finite points as the source's metadata states them, if it does (a stored
    /// cloud's row, a LAS header): lets the first pass count cells too, saving a decode. Checked
    /// against the decoded bounds before it is relied on.
    fn bounds_hint(&self) -> Option<([f64; 3], [f64; 3])> {
        None
    }
}

/// Where and how finely to tile.
#[derive(Debug, Clone)]
pub struct Settings {
    /// Points a tile owns at most (halo not counted); also the threshold above which a job tiles.
    pub tile_points: u64,
    /// This job's scratch directory (kept across a restart of the same job, removed after it).
    pub dir: PathBuf,
    /// Free bytes on the scratch directory's disk, when known: spilling every tile's points needs
    /// about their size, and without the room the tiles are gathered in memory instead.
    pub free_bytes: Option<u64>,
    /// Points held in memory at once when tiles are gathered (one decode pass per batch).
    pub gather_points: u64,
    pub strategy: Strategy,
}

/// How tile inputs reach their tile.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Strategy {
    /// Spill when the disk has room for it, else gather.
    Auto,
    /// One decode pass writes every tile's points (owned and halo) to scratch files.
    Spill,
    /// A decode pass per batch of tiles gathers their points in memory: no scratch space, more
    /// decoding (for clouds whose spill would not fit on the disk).
    Gather,
}

/// How a kind runs tiled, and why the result is exact.
#[derive(Debug, Clone, PartialEq)]
pub enum Rule {
    /// Tiles are unions of whole voxels of the global grid (origin = min_bound − v/2), so no voxel is
    /// split and no halo is needed; tile outputs merge by voxel key, the whole-cloud order.
    Voxel { size: f64 },
    /// Halo = the radius: every neighbour of an owned point (d < radius) is in its tile.
    RadiusOutlier {
        nb_points: usize,
        radius: f64,
        mode: filter::Mode,
    },
    /// kNN halos grow: a tile's result stands once every owned point's k-th neighbour distance
    /// fits inside its halo (the ball of that radius then holds every point of the cloud that
    /// could be nearer); tiles that miss are redone with the halo their worst point needs. The
    /// threshold is then summed over the mean distances in index order, as the whole-cloud run.
    StatisticalOutlier {
        params: StatisticalParams,
        mode: filter::Mode,
    },
    /// `filter` `smooth` (MLS or RBF). Halo = the radius, as for radiusOutlier, and the smoother
    /// sums each point's neighbours in input-index order, which a tile keeps: the same sums.
    Smooth(filter::Params),
    /// `changeDetection` c2c: `cloud` is tiled, each tile gets the `reference` points within its
    /// halo. With `maxDistance` the halo is that distance (a nearer reference point is nearer in
    /// x/y too); without, halos grow as for statisticalOutlier (k = 1) until every owned point's
    /// nearest reference point is inside its tile's halo.
    C2c { max_distance: Option<f64> },
    /// `changeDetection` m3c2: the `reference` (epoch 1, the core points' cloud) is tiled, each
    /// tile gets both epochs within the halo max(largest normal radius, √(r² + h²)) (h the
    /// cylinder half-length): every point a normal or a cylinder counts is within it. Both sum
    /// in input order (see `algo::change::m3c2`), around the whole cloud's origin, so the sums are
    /// the whole cloud's. Core points "all" or `everyN`.
    M3c2(Box<cd::Params>),
    /// `features` normals, curvature and eigen features (not MST-oriented normals). The
    /// neighbourhoods are canonical (the maxNn nearest by distance, then input index, summed in
    /// that order; see `algo::features::local_shapes_ranked`), so a tile that holds every point
    /// within an owned point's k-th distance computes that point's covariance bit for bit. Hybrid
    /// search: halo = the radius. kNN: halos grow as for statisticalOutlier.
    Features(Box<ft::Params>),
    /// `segment` dbscan. Halo = 2·eps (and a rounding margin): every point within eps of the tile
    /// then has its whole eps-neighbourhood in the tile, so its core flag is exact, and so is
    /// every core–core link of an owned point. Tiles join their clusters through the core points
    /// they share; the joined clusters are numbered by their first core point's input index, and
    /// a border point takes the lowest number among the clusters within eps: Open3D's labels,
    /// which depend on nothing else (see `algo::segment::dbscan`).
    Dbscan(crate::algo::segment::DbscanParams),
    /// `changeSeries` (see `series`): epoch 1 (the core points' cloud) is tiled, each tile gets
    /// every other epoch within its halo, and each pair is computed as `C2c` or `M3c2` computes
    /// it; the merge takes the per-pair statistics from the merged values, in core-point order.
    Series(Box<change_series::Params>),
    /// `ground` (SMRF). Everything the whole run derives from the whole cloud is derived from it
    /// here too, in streaming passes: the frame (the bbox minimum every coordinate is taken from,
    /// the auto cell, the grid), so each tile's raster is a window of the whole run's. What is not
    /// local is the harmonic inpainting (a membrane depends on its whole boundary, and the
    /// coarse-to-fine solve on the grid), so equality is measured, not proven: see
    /// docs/large-clouds.md. `halo`: metres, overriding the default (for the measurements).
    Ground {
        params: SmrfParams,
        #[doc(hidden)]
        halo: Option<f64>,
    },
}

impl Rule {
    /// The rule of a job, when its kind and params tile.
    pub fn of(spec: &JobSpec) -> Option<Rule> {
        match spec {
            JobSpec::Downsample(p) if p.method == downsample::Method::Voxel => Some(Rule::Voxel {
                size: p.voxel_size.unwrap_or(1.0),
            }),
            JobSpec::Filter(p) if p.method == filter::Method::RadiusOutlier => {
                Some(Rule::RadiusOutlier {
                    nb_points: p.nb_points.unwrap_or(0),
                    radius: p.radius.unwrap_or(1.0),
                    mode: p.mode,
                })
            }
            JobSpec::Filter(p) if p.method == filter::Method::StatisticalOutlier => {
                Some(Rule::StatisticalOutlier {
                    params: StatisticalParams {
                        nb_neighbors: p.nb_neighbors.unwrap_or(20),
                        std_ratio: p.std_ratio.unwrap_or(2.0),
                        drop_zero_distance: p.drop_zero_distance.unwrap_or(false),
                    },
                    mode: p.mode,
                })
            }
            JobSpec::Filter(p) if p.method == filter::Method::Smooth => {
                Some(Rule::Smooth(p.clone()))
            }
            JobSpec::Features(p) if ft::tileable(p) => Some(Rule::Features(Box::new(p.clone()))),
            JobSpec::Ground(p) => Some(Rule::Ground {
                params: p.smrf(),
                halo: None,
            }),
            JobSpec::Segment(p) if p.method == segment::Method::Dbscan => {
                Some(Rule::Dbscan(crate::algo::segment::DbscanParams {
                    eps: p.eps.unwrap_or(1.0),
                    min_points: p.min_points.unwrap_or(10),
                }))
            }
            // ICP aligns the whole clouds, and core points from a voxel grid or another cloud are
            // not chosen tile by tile: those run whole.
            JobSpec::ChangeDetection(p) if p.align.is_none() => match p.method {
                cd::Method::C2c => Some(Rule::C2c {
                    max_distance: p.max_distance,
                }),
                cd::Method::M3c2 => match p.core_points {
                    None | Some(CorePoints::All(_) | CorePoints::EveryN { .. }) => {
                        Some(Rule::M3c2(Box::new(p.clone())))
                    }
                    _ => None,
                },
            },
            JobSpec::ChangeSeries(p) => series::rule(p),
            _ => None,
        }
    }

    fn needs_fields(&self) -> bool {
        matches!(self, Rule::Voxel { .. })
    }

    fn suffix(&self) -> &'static str {
        match self {
            Rule::Voxel { .. } => "voxel",
            Rule::Smooth(_) => "smoothed",
            Rule::C2c { .. } => "c2c",
            Rule::M3c2(_) => "m3c2",
            Rule::Features(_) => "features",
            Rule::Dbscan(_) => "segmented",
            Rule::Series(_) => "series",
            Rule::Ground { .. } => "ground",
            _ => "filtered",
        }
    }

    /// The input role that is tiled, and the role of the second input each tile also gets.
    fn roles(&self) -> (&'static str, Option<&'static str>) {
        match self {
            Rule::C2c { .. } => ("cloud", Some("reference")),
            Rule::M3c2(_) => ("reference", Some("cloud")),
            _ => ("cloud", None),
        }
    }

    /// From a job's inputs by role (`epoch0`, `epoch1`, ... for the epochs, in order): the one
    /// that is tiled, then those each tile also gets within its halo; `None` when one is missing.
    pub fn pick<'a, T>(&self, inputs: &'a [(String, T)]) -> Option<Vec<&'a T>> {
        let find = |want: &str| inputs.iter().find(|(role, _)| role == want).map(|i| &i.1);
        if let Rule::Series(_) = self {
            let epochs: Vec<&T> = (0..inputs.len())
                .map_while(|k| find(&format!("epoch{k}")))
                .collect();
            return (epochs.len() >= 2).then_some(epochs);
        }
        let (tiled, second) = self.roles();
        let mut v = vec![find(tiled)?];
        if let Some(r) = second {
            v.push(find(r)?);
        }
        Some(v)
    }

    /// Whether the tiled cloud's non-finite points are results too (M3C2 on all points keeps them
    /// as core points with undefined values); they go to tile 0.
    fn keeps_non_finite(&self) -> bool {
        match self {
            Rule::M3c2(p) => matches!(p.core_points, None | Some(CorePoints::All(_))),
            Rule::Series(p) => series::keeps_non_finite(p),
            _ => false,
        }
    }
}

/// What a tiled run produced: the result cloud as a binary PLY file in the scratch directory.
#[derive(Debug)]
pub struct Tiled {
    pub summary: Value,
    pub suffix: &'static str,
    pub path: PathBuf,
    pub stats: CloudStats,
    pub tiles: usize,
    /// Artifacts beside the cloud (changeSeries' `pairs.csv`).
    pub artifacts: Vec<OutputArtifact>,
}

fn internal(what: &str, e: impl std::fmt::Display) -> JobError {
    JobError::Failed {
        code: Code::Internal,
        message: format!("tiled execution: {what}: {e}"),
    }
}

fn io_err(e: std::io::Error) -> JobError {
    if e.raw_os_error() == Some(libc::ENOSPC) {
        JobError::Failed {
            code: Code::InsufficientStorage,
            message: "tiled execution: the scratch disk is full".into(),
        }
    } else {
        internal("scratch file", e)
    }
}

/// A sink adapter: calls `f` with each run, and stops the decode on its error.
struct Each<'a> {
    f: &'a mut dyn FnMut(PointCloud) -> Result<(), JobError>,
    err: Option<JobError>,
}

impl PointSink for Each<'_> {
    fn run_points(&self) -> usize {
        RUN_POINTS
    }

    fn run(&mut self, run: PointCloud) -> Result<(), FormatError> {
        (self.f)(run).map_err(|e| {
            self.err = Some(e);
            FormatError::Io("stopped".into())
        })
    }
}

/// One decode of `source`, each run passed to `f`.
fn each_run(
    source: &dyn Source,
    mut f: impl FnMut(PointCloud) -> Result<(), JobError>,
) -> Result<Decoded, JobError> {
    let mut sink = Each {
        f: &mut f,
        err: None,
    };
    let res = source.decode(&mut sink);
    if let Some(e) = sink.err {
        return Err(e);
    }
    res
}

/// `each_run` over the points of `ranges` only when the source can seek, with each run's first
/// index; otherwise every run, indexed from 0.
fn each_run_in(
    source: &dyn Source,
    ranges: &[(u64, u64)],
    mut f: impl FnMut(u64, PointCloud) -> Result<(), JobError>,
) -> Result<(), JobError> {
    let mut at = (0usize, 0u64);
    let mut g = |run: PointCloud| {
        let Some(&(start, end)) = ranges.get(at.0) else {
            return if run.is_empty() {
                Ok(())
            } else {
                Err(internal("ranged decode", "points past the last range"))
            };
        };
        let n = run.len() as u64;
        f(start + at.1, run)?;
        at.1 += n;
        if start + at.1 >= end {
            at = (at.0 + 1, 0);
        }
        Ok(())
    };
    let mut sink = Each {
        f: &mut g,
        err: None,
    };
    let res = source.decode_ranges(ranges, &mut sink);
    if let Some(e) = sink.err {
        return Err(e);
    }
    match res {
        Some(r) => r.map(|_| ()),
        None => {
            let mut index = 0u64;
            each_run(source, |run| {
                let n = run.len() as u64;
                f(index, run)?;
                index += n;
                Ok(())
            })
            .map(|_| ())
        }
    }
}

/// What the first pass learns: the statistics and the decode's whole-file decisions.
struct Survey {
    decoded: Decoded,
    raw: CloudStats,
    /// The position type the decoder gave (what the whole-cloud result carries).
    position_type: ScalarType,
    /// Every coordinate is f32-exact (so a writer given `position_type` f32 writes `float`).
    all_f32: bool,
}

impl Survey {
    /// One decode of `source`, counting its points into `counted` on the way.
    fn read(
        source: &dyn Source,
        counted: &mut Counting,
        progress: &dyn Progress,
    ) -> Result<Survey, JobError> {
        let mut raw = CloudStats::default();
        let mut position_type = None;
        let mut all_f32 = true;
        let decoded = each_run(source, |run| {
            progress.check()?;
            raw.add(&run);
            position_type.get_or_insert(run.position_type);
            all_f32 &= run.positions.iter().all(f32_exact);
            counted.add(&run);
            Ok(())
        })?;
        Ok(Survey {
            decoded,
            raw,
            position_type: position_type.unwrap_or(ScalarType::F32),
            all_f32,
        })
    }

    /// The run as the whole-cloud decode would have it: LAS flags no point sets dropped, text
    /// colours narrowed (see `io::Decoded`).
    fn finish_run(&self, mut run: PointCloud) -> PointCloud {
        let d = &self.decoded;
        let stat = |name: &str| self.raw.fields.iter().find(|s| s.name == name);
        run.fields.retain(|f| {
            !(d.drop_if_zero.contains(&f.name.as_str())
                && stat(&f.name).is_none_or(|s| s.range.is_none_or(|r| r == (0.0, 0.0))))
        });
        for fl in &mut run.fields {
            if d.bytes_if_whole.contains(&fl.name.as_str())
                && let FieldData::F64(v) = &fl.data
                && let Some(s) = stat(&fl.name)
            {
                fl.data = if fits_bytes(s.whole, s.range) {
                    FieldData::U8(v.iter().map(|&x| x as u8).collect())
                } else {
                    FieldData::F32(v.iter().map(|&x| x as f32).collect())
                };
            }
        }
        run
    }

    /// The position type the whole-cloud writer would choose for these positions.
    fn written(&self, f32_exact: bool) -> ScalarType {
        if self.position_type != ScalarType::F64 && f32_exact {
            ScalarType::F32
        } else {
            ScalarType::F64
        }
    }

    /// An empty cloud with the input's columns, position type and metadata, as the whole-cloud
    /// decode gives them: what a result that keeps every input point or field starts from.
    fn output_template(&self) -> PointCloud {
        PointCloud {
            position_type: self.position_type,
            fields: self
                .stats()
                .fields
                .iter()
                .map(|f| Field {
                    name: f.name.clone(),
                    data: FieldData::with_capacity(f.ty, 0),
                })
                .collect(),
            meta: self.decoded.meta.clone(),
            ..Default::default()
        }
    }

    /// The final statistics (what the stored cloud's metadata says).
    fn stats(&self) -> CloudStats {
        let mut s = self.raw.clone();
        s.drop_if_zero(self.decoded.drop_if_zero);
        s.bytes_if_whole(self.decoded.bytes_if_whole);
        s
    }
}

/// Per-kind scratch: `split.done` marks a complete split under a plan fingerprint; `in-T.spill` are
/// the tiles' points, `out-T.spill` their results (both committed by rename).
struct Scratch {
    dir: PathBuf,
}

impl Scratch {
    fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    fn input(&self, t: usize) -> PathBuf {
        self.path(&format!("in-{t}.spill"))
    }

    /// Tile `t`'s points of other input `k` (0: the first after the tiled one).
    fn other_input(&self, k: usize, t: usize) -> PathBuf {
        self.path(&format!("sec{k}-{t}.spill"))
    }

    fn output(&self, t: usize) -> PathBuf {
        self.path(&format!("out-{t}.spill"))
    }

    /// Whether `name` holds exactly `fingerprint` (a step finished under this plan).
    fn done(&self, name: &str, fingerprint: &str) -> bool {
        fs::read_to_string(self.path(name)).is_ok_and(|s| s == fingerprint)
    }

    fn mark(&self, name: &str, fingerprint: &str) -> Result<(), JobError> {
        let tmp = self.path(&format!("{name}.part"));
        fs::write(&tmp, fingerprint).map_err(io_err)?;
        fs::rename(&tmp, self.path(name)).map_err(io_err)
    }
}

/// Runs `rule` on `source` tiled. Reports progress per tile; checks cancel between and inside
/// tiles. `others` are the inputs every tile also gets within its halo (`Rule::pick`).
pub fn run(
    rule: &Rule,
    source: &dyn Source,
    others: &[&dyn Source],
    settings: &Settings,
    progress: &dyn Progress,
) -> Result<Tiled, JobError> {
    fs::create_dir_all(&settings.dir).map_err(io_err)?;
    let scratch = Scratch {
        dir: settings.dir.clone(),
    };
    // Pass 1: statistics (the bounds fix the grid; the field ranges, the decode's decisions) and,
    // on the grid of the source's stated bounds, the cell counts of pass 2.
    progress.report(0.0, "tiling: reading the input");
    let hinted = source
        .bounds_hint()
        .and_then(|(lo, hi)| grid_for(rule, lo, hi).ok());
    let mut counted = Counting::new(hinted.map(|g| g.0));
    let survey = Survey::read(source, &mut counted, progress)?;
    let stats = survey.stats();
    let Some((lo, hi)) = stats.bounds else {
        return Err(JobError::InvalidInput(
            "the cloud has no finite point".into(),
        ));
    };
    let (exact_grid, voxel) = grid_for(rule, lo, hi)?;
    // The stated bounds' grid stands when it is the decoded one, or (no voxel alignment needed)
    // when it covers the points without being much wider; else pass 2 counts on the decoded grid.
    let usable = hinted.is_some_and(|(g, _)| {
        g == exact_grid
            || (voxel.is_none() && covers(&g, lo, hi) && g.unit <= 1.5 * exact_grid.unit)
    });
    let (grid, counts, runs) = if usable {
        let grid = counted.grid.unwrap_or(exact_grid);
        (grid, counted.counts, counted.runs)
    } else {
        progress.report(0.0, "tiling: counting");
        let mut c = Counting::new(Some(exact_grid));
        each_run(source, |run| {
            progress.check()?;
            c.add(&run);
            Ok(())
        })?;
        (exact_grid, c.counts, c.runs)
    };
    let mut passes = if usable { 1usize } else { 2 };
    let plan = TilePlan::split(grid, &counts, settings.tile_points);
    drop(counts);
    let n_tiles = plan.tiles.len();
    let schema_cloud = template(&survey, rule.needs_fields());
    // The other inputs: their statistics, and their runs' boxes on this plan's grid for ranged
    // reads.
    let mut other = Vec::with_capacity(others.len());
    for (k, &src) in others.iter().enumerate() {
        progress.report(0.0, &format!("tiling: reading input {}", k + 2));
        passes += 1;
        let mut c = Counting::new(Some(grid));
        let survey = Survey::read(src, &mut c, progress)?;
        other.push((src, survey, c.runs));
    }
    let other_points: Vec<u64> = other.iter().map(|o| o.1.raw.points).collect();
    // The whole cloud's origin (M3C2 works around it: the same coordinates in every tile).
    let origin = [0, 1, 2].map(|a| (lo[a] + hi[a]) / 2.0);
    let other_origins: Vec<Option<[f64; 3]>> = other
        .iter()
        .map(|o| {
            o.1.raw
                .bounds
                .map(|(lo, hi)| [0, 1, 2].map(|a| (lo[a] + hi[a]) / 2.0))
        })
        .collect();
    let fingerprint = format!(
        "{rule:?}|{}|{:?}|{}|{:?}",
        stats.points,
        other_points,
        settings.tile_points,
        plan.tiles
            .iter()
            .map(|t| (t.lo, t.hi, t.points))
            .collect::<Vec<_>>()
    );
    // Ground's frame: from the bounds, and for the auto cell one more pass over the points.
    let ground = match rule {
        Rule::Ground { params, .. } => {
            let finite = (stats.points - stats.non_finite) as usize;
            let mut b = FrameBuilder::new(params, lo, hi, finite)?;
            if b.needs_points() {
                progress.report(0.0, "tiling: ground cell size");
                passes += 1;
                each_run(source, |run| {
                    progress.check()?;
                    run.positions
                        .iter()
                        .filter(|p| is_finite3(p))
                        .for_each(|p| b.add(p));
                    Ok(())
                })?;
            }
            Some(GroundPlan::new(b.finish()?, &plan))
        }
        _ => None,
    };
    let mut halo = vec![initial_halo(rule, &plan, ground.as_ref()); n_tiles];
    let schema = Schema::of(&schema_cloud, 8);
    let strategy = match settings.strategy {
        Strategy::Auto => {
            // The spill is about the points once (halo copies are a few per cent) plus a margin;
            // keep the result and the rest of the disk in reserve.
            let points = stats.points + other_points.iter().sum::<u64>();
            let need = points as f64 * schema.record_bytes() as f64 * 1.25;
            let room = settings
                .free_bytes
                .map_or(f64::INFINITY, |f| f as f64 * 0.5);
            if need <= room {
                Strategy::Spill
            } else {
                Strategy::Gather
            }
        }
        s => s,
    };
    let mut pending: Vec<usize> = (0..n_tiles).collect();
    let mut round = 0;
    let mut reused = 0usize;
    while !pending.is_empty() {
        let fp = format!("{fingerprint}|{halo:?}|{pending:?}");
        let done = |t: usize| scratch.done(&format!("out-{t}.done"), &format!("{fp}|{t}"));
        let todo: Vec<usize> = pending.iter().copied().filter(|&t| !done(t)).collect();
        reused += pending.len() - todo.len();
        // Batches of tiles whose inputs are read in one decode pass.
        let batches: Vec<Vec<usize>> = match strategy {
            Strategy::Gather => {
                let mut batches: Vec<Vec<usize>> = Vec::new();
                let mut held = 0u64;
                for &t in &todo {
                    // Owned points plus a halo allowance (and as many of each other input).
                    let est = (plan.tiles[t].points + plan.tiles[t].points / 4)
                        * (1 + other.len() as u64);
                    match batches.last_mut() {
                        Some(b) if held + est <= settings.gather_points.max(1) => b.push(t),
                        _ => {
                            batches.push(vec![t]);
                            held = 0;
                        }
                    }
                    held += est;
                }
                batches
            }
            _ => vec![todo.clone()],
        };
        let mut again = Vec::new();
        let mut finished = pending.len() - todo.len();
        for batch in batches {
            if batch.is_empty() {
                continue;
            }
            let inputs = [(source, &survey, &runs)]
                .into_iter()
                .chain(other.iter().map(|(src, sv, r)| (*src, sv, r)));
            let mut memory: Vec<Vec<Option<TileInput>>> = Vec::new();
            for (which, (src, sv, src_runs)) in inputs.enumerate() {
                let how = SplitAs {
                    other: which.checked_sub(1),
                    keep_non_finite: which == 0 && rule.keeps_non_finite(),
                };
                let split_to = |to: Option<&Scratch>, ranges: &[(u64, u64)]| {
                    split(
                        src,
                        sv,
                        &plan,
                        &halo,
                        &batch,
                        &schema_cloud,
                        to,
                        how,
                        ranges,
                        progress,
                    )
                };
                memory.push(match strategy {
                    Strategy::Gather => {
                        passes += 1;
                        let ranges = near_runs(&plan, &halo, &batch, src_runs);
                        let got = split_to(None, &ranges)?;
                        got.into_iter().map(Some).collect()
                    }
                    _ => {
                        let key = format!("split{which}-{round}.done");
                        if !scratch.done(&key, &fp) {
                            passes += 1;
                            split_to(Some(&scratch), &[(0, sv.raw.points)])?;
                            scratch.mark(&key, &fp)?;
                        }
                        vec![None; n_tiles]
                    }
                });
            }
            for &t in &batch {
                progress.check()?;
                let label = format!("tile {}/{n_tiles}", t + 1);
                progress.report(finished as f64 / pending.len() as f64, &label);
                finished += 1;
                let mut take = |which: usize, path: PathBuf| match memory[which]
                    .get_mut(t)
                    .and_then(Option::take)
                {
                    Some(m) => Ok(m),
                    None => SpillReader::open(&path)
                        .and_then(SpillReader::read_all)
                        .map_err(io_err),
                };
                let input = take(0, scratch.input(t))?;
                let mut tile_others = Vec::with_capacity(other.len());
                for (k, (_, sv, _)) in other.iter().enumerate() {
                    let (cloud, _) = take(k + 1, scratch.other_input(k, t))?;
                    tile_others.push(Other {
                        cloud,
                        all: covers_all(&plan, t, halo[t], sv.raw.bounds),
                    });
                }
                let tp = Prefixed {
                    inner: progress,
                    prefix: &label,
                };
                let out = scratch.output(t);
                let work = TileWork {
                    rule,
                    plan: &plan,
                    t,
                    halo: halo[t],
                    voxel,
                    origin,
                    other_origins: &other_origins,
                    ground: ground.as_ref(),
                };
                match process_tile(&work, input, tile_others, &out, &tp)? {
                    None => scratch.mark(&format!("out-{t}.done"), &format!("{fp}|{t}"))?,
                    Some(needed) => {
                        let grown = grow(&plan, needed, halo[t]);
                        // Growth stops at twice the plan's span: an input farther out than that
                        // (another epoch kilometres away) is then taken whole, which settles it.
                        halo[t] = if grown > halo[t] {
                            grown
                        } else {
                            other
                                .iter()
                                .map(|(_, sv, _)| cover_halo(&plan, t, sv.raw.bounds))
                                .fold(grown, f64::max)
                        };
                        if round >= MAX_ROUNDS {
                            return Err(internal(
                                "tiling",
                                format!("tile {t} still needed a larger halo after {round} rounds"),
                            ));
                        }
                        again.push(t);
                    }
                }
                let _ = fs::remove_file(scratch.input(t));
                for k in 0..other.len() {
                    let _ = fs::remove_file(scratch.other_input(k, t));
                }
            }
        }
        pending = again;
        round += 1;
    }
    progress.report(0.0, "merging tiles");
    let path = scratch.path("result.ply");
    let mut artifacts = Vec::new();
    let (summary, out_stats) = match rule {
        Rule::Voxel { .. } => merge_voxels(&scratch, n_tiles, &survey, &path, progress)?,
        Rule::RadiusOutlier { mode, .. } => {
            let decide = |v: f64| v != 0.0;
            merge_filter(
                source,
                &survey,
                &scratch,
                n_tiles,
                *mode,
                "radiusOutlier",
                &decide,
                &path,
                progress,
            )?
        }
        Rule::Smooth(p) => merge_smooth(source, &survey, &scratch, n_tiles, p, &path, progress)?,
        Rule::Features(p) => {
            merge_features(source, &survey, &scratch, n_tiles, p, &path, progress)?
        }
        Rule::Dbscan(_) => merge_dbscan(source, &survey, &scratch, n_tiles, &path, progress)?,
        Rule::Ground { .. } => {
            let frame = ground
                .as_ref()
                .map(|g| g.frame)
                .ok_or_else(|| internal("ground", "no frame"))?;
            merge_ground(source, &survey, &scratch, n_tiles, &frame, &path, progress)?
        }
        Rule::C2c { .. } => {
            let points = other_points.first().copied().unwrap_or(0);
            merge_c2c(source, &survey, points, &scratch, n_tiles, &path, progress)?
        }
        Rule::M3c2(p) => {
            let points = other_points.first().copied().unwrap_or(0);
            merge_m3c2(p, &survey, points, &scratch, n_tiles, &path, progress)?
        }
        Rule::Series(p) => {
            let epochs = 1 + other.len();
            let (summary, stats, csv) =
                series::merge(p, epochs, &scratch, n_tiles, &path, progress)?;
            artifacts.push(change_series::pairs_artifact(csv));
            (summary, stats)
        }
        Rule::StatisticalOutlier { params, mode } => {
            let thr = sor_threshold(&scratch, n_tiles, params, progress)?;
            let decide = |v: f64| thr.is_outlier(v);
            merge_filter(
                source,
                &survey,
                &scratch,
                n_tiles,
                *mode,
                "statisticalOutlier",
                &decide,
                &path,
                progress,
            )?
        }
    };
    let mut summary = summary;
    summary["tiles"] = json!(n_tiles);
    // Tiles a restart found finished and did not redo (0 on a run that was not interrupted).
    summary["tilesReused"] = json!(reused);
    // Decode passes over the input (statistics, counts, splits or gathers, and the final pass of
    // the filters): what a tiled job costs in I/O.
    summary["inputPasses"] = json!(passes + usize::from(!matches!(rule, Rule::Voxel { .. })));
    Ok(Tiled {
        summary,
        suffix: rule.suffix(),
        path,
        stats: out_stats,
        tiles: n_tiles,
        artifacts,
    })
}

/// The counting grid of a rule over bounds `lo..hi`, and the voxel grid for voxel.
fn grid_for(
    rule: &Rule,
    lo: [f64; 3],
    hi: [f64; 3],
) -> Result<(CellGrid, Option<VoxelGrid>), JobError> {
    Ok(match rule {
        Rule::Voxel { size } => {
            let grid = VoxelGrid::open3d(&[lo, hi], *size)?
                .ok_or_else(|| internal("voxel grid", "no finite point"))?;
            let origin = [grid.origin[0], grid.origin[1]];
            (CellGrid::new(origin, *size, [hi[0], hi[1]]), Some(grid))
        }
        _ => {
            let extent = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(f64::MIN_POSITIVE);
            (
                CellGrid::new([lo[0], lo[1]], extent / 1024.0, [hi[0], hi[1]]),
                None,
            )
        }
    })
}

/// Whether every point of `lo..hi` falls inside the grid's cells (none clamped).
fn covers(g: &CellGrid, lo: [f64; 3], hi: [f64; 3]) -> bool {
    (0..2).all(|a| g.origin[a] <= lo[a] && g.edge(a, g.dims[a]) > hi[a])
}

/// Cell counts and each run's index range and x/y box (a gathering pass reads only the runs near
/// its tiles), on `grid` when there is one yet.
struct Counting {
    grid: Option<CellGrid>,
    counts: Vec<u64>,
    runs: Vec<(u64, u64, [f64; 4])>,
    at: u64,
}

impl Counting {
    fn new(grid: Option<CellGrid>) -> Counting {
        Counting {
            counts: vec![0; grid.map_or(0, |g| g.cell_count())],
            grid,
            runs: Vec::new(),
            at: 0,
        }
    }

    fn add(&mut self, run: &PointCloud) {
        let Some(grid) = &self.grid else {
            return;
        };
        count_cells(grid, &run.positions, &mut self.counts);
        let mut b = [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ];
        for p in run.positions.iter().filter(|p| is_finite3(p)) {
            b = [
                b[0].min(p[0]),
                b[1].min(p[1]),
                b[2].max(p[0]),
                b[3].max(p[1]),
            ];
        }
        let n = run.len() as u64;
        if b[0] <= b[2] {
            self.runs.push((self.at, self.at + n, b));
        }
        self.at += n;
    }
}

/// A progress that names the tile in every stage.
struct Prefixed<'a> {
    inner: &'a dyn Progress,
    prefix: &'a str,
}

impl Progress for Prefixed<'_> {
    fn report(&self, fraction: f64, stage: &str) {
        self.inner
            .report(fraction, &format!("{}: {stage}", self.prefix));
    }
    fn is_canceled(&self) -> bool {
        self.inner.is_canceled()
    }
}

/// An empty cloud with the columns tile inputs carry: every field for kinds that output them,
/// positions alone for kinds that only decide per point.
fn template(survey: &Survey, fields: bool) -> PointCloud {
    let s = survey.stats();
    PointCloud {
        position_type: ScalarType::F64,
        fields: if fields {
            s.fields
                .iter()
                .map(|f| Field {
                    name: f.name.clone(),
                    data: FieldData::with_capacity(f.ty, 0),
                })
                .collect()
        } else {
            Vec::new()
        },
        ..Default::default()
    }
}

/// The first halo of every tile.
fn initial_halo(rule: &Rule, plan: &TilePlan, ground: Option<&GroundPlan>) -> f64 {
    match rule {
        // Without a frame (never: `run` makes one) the halo holds the whole cloud.
        Rule::Ground { params, halo } => match (halo, ground) {
            (Some(h), _) => *h,
            (None, Some(g)) => ground_halo(params, g.frame.cell),
            (None, None) => 2.0 * plan.span(),
        },
        Rule::Voxel { .. } => 0.0,
        Rule::RadiusOutlier { radius, .. } => *radius,
        Rule::Smooth(p) => filter::smooth_params(p).radius,
        Rule::StatisticalOutlier { params, .. } => knn_halo(plan, params.nb_neighbors),
        Rule::Features(p) => p.radius.unwrap_or_else(|| knn_halo(plan, p.max_nn)),
        Rule::Dbscan(p) => 2.0 * p.eps + dbscan_margin(plan, p.eps),
        Rule::C2c { max_distance } => max_distance.unwrap_or_else(|| knn_halo(plan, 1)),
        Rule::Series(p) => series::halo(p, plan),
        Rule::M3c2(p) => {
            let m = p.m3c2_params();
            let r = m.cylinder_radius;
            let half = m.max_distance.max(r);
            let largest = m
                .normal_radii
                .as_slice()
                .iter()
                .copied()
                .fold(0.0, f64::max);
            largest.max((r * r + half * half).sqrt())
        }
    }
}

/// What dbscan's halo adds to 2·eps: more than the halo tests' rounding margin anywhere in the
/// plan, so that every point within eps of a tile's box passes `room(...) >= eps` (is exact).
fn dbscan_margin(plan: &TilePlan, eps: f64) -> f64 {
    let g = &plan.grid;
    let far = g.origin[0].abs().max(g.origin[1].abs()) + plan.span();
    4e-9 * (1.0 + 3.0 * eps + 2.0 * far)
}

/// The radius holding k points at the mean x/y density, doubled: most points' k-th neighbour is
/// well inside it, and the few that are not are redone.
fn knn_halo(plan: &TilePlan, k: usize) -> f64 {
    let area: f64 = plan
        .tiles
        .iter()
        .map(|t| {
            let w = (plan.grid.edge(0, t.hi[0]) - plan.grid.edge(0, t.lo[0])).abs();
            let h = (plan.grid.edge(1, t.hi[1]) - plan.grid.edge(1, t.lo[1])).abs();
            w * h
        })
        .sum();
    let n: u64 = plan.tiles.iter().map(|t| t.points).sum();
    let per_point = area / n.max(1) as f64;
    2.0 * (k as f64 * per_point / std::f64::consts::PI).sqrt()
}

/// Whether tile `t`'s box grown by `halo` holds every point of a cloud with these finite bounds
/// (all of them when it has none): the tile then has the whole other input.
fn covers_all(plan: &TilePlan, t: usize, halo: f64, bounds: Option<([f64; 3], [f64; 3])>) -> bool {
    let Some((lo, hi)) = bounds else {
        return true;
    };
    let [blo, bhi] = plan.bounds(t);
    (0..2).all(|a| blo[a] - halo <= lo[a] && hi[a] <= bhi[a] + halo)
}

/// Rounds of halo growth after which a tile that still wants more is a bug, not a slow cloud
/// (growth is at least 1.5× a round and capped, then the other inputs are taken whole).
const MAX_ROUNDS: usize = 64;

/// The smallest halo with which tile `t` holds every point of an input with these bounds.
fn cover_halo(plan: &TilePlan, t: usize, bounds: Option<([f64; 3], [f64; 3])>) -> f64 {
    let Some((lo, hi)) = bounds else {
        return 0.0;
    };
    let [blo, bhi] = plan.bounds(t);
    let h = (0..2)
        .map(|a| (blo[a] - lo[a]).max(hi[a] - bhi[a]))
        .fold(0.0, f64::max);
    // Past the rounding of `blo − halo` in `covers_all`.
    (h * (1.0 + 1e-9)).next_up()
}

/// The halo a redone tile gets: what its worst point needed, and at least half again the last, so
/// the rounds end quickly even when the needed distance is not known (too few points in reach).
fn grow(plan: &TilePlan, needed: f64, last: f64) -> f64 {
    let g = &plan.grid;
    let span = (g.edge(0, g.dims[0]) - g.origin[0]).max(g.edge(1, g.dims[1]) - g.origin[1]);
    if needed.is_finite() {
        needed.max(last * 1.5).min(2.0 * span)
    } else {
        (last * 2.0).max(span / 64.0).min(2.0 * span)
    }
}

/// The index ranges of the runs whose x/y box meets a tile of `batch` grown by its halo, adjacent
/// ones joined.
fn near_runs(
    plan: &TilePlan,
    halo: &[f64],
    batch: &[usize],
    runs: &[(u64, u64, [f64; 4])],
) -> Vec<(u64, u64)> {
    let boxes: Vec<[f64; 4]> = batch
        .iter()
        .map(|&t| {
            let [lo, hi] = plan.bounds(t);
            // Wider than the halo test's rounding margin (relative to the coordinates; a side
            // at infinity has no magnitude, or the margin would be infinite too).
            let mag = |v: f64| if v.is_finite() { v.abs() } else { 0.0 };
            // Ten times the halo test's `slack` (1e-9 of the coordinates), a few centimetres at UTM.
            let m = |a: f64, b: f64| 1e-8 * (1.0 + mag(a).max(mag(b)));
            let h = halo[t] * (1.0 + 1e-8) + m(lo[0], hi[0]) + m(lo[1], hi[1]);
            [lo[0] - h, lo[1] - h, hi[0] + h, hi[1] + h]
        })
        .collect();
    let mut out: Vec<(u64, u64)> = Vec::new();
    for &(start, end, b) in runs {
        let meets = boxes
            .iter()
            .any(|t| b[0] <= t[2] && b[2] >= t[0] && b[1] <= t[3] && b[3] >= t[1]);
        if meets {
            match out.last_mut() {
                Some(last) if last.1 == start => last.1 = end,
                _ => out.push((start, end)),
            }
        }
    }
    out
}

/// Which points of an input a split delivers.
#[derive(Debug, Clone, Copy)]
struct SplitAs {
    /// Other input k (not the tiled one): every tile whose halo holds a point gets it (no owner;
    /// its positions only).
    other: Option<usize>,
    /// Non-finite points go to tile 0 (results of their own), rather than nowhere.
    keep_non_finite: bool,
}

/// One decode pass that delivers, for every tile in `which`, the points it owns and those in its
/// halo, keyed by input index: to scratch files (`to` given; returns nothing) or gathered in memory
/// (returned by tile index).
#[allow(clippy::too_many_arguments)]
fn split(
    source: &dyn Source,
    survey: &Survey,
    plan: &TilePlan,
    halo: &[f64],
    which: &[usize],
    template: &PointCloud,
    to: Option<&Scratch>,
    how: SplitAs,
    ranges: &[(u64, u64)],
    progress: &dyn Progress,
) -> Result<Vec<(PointCloud, Vec<u128>)>, JobError> {
    let file = |t: usize| match to {
        Some(scratch) => match how.other {
            Some(k) => scratch.other_input(k, t),
            None => scratch.input(t),
        },
        None => PathBuf::new(),
    };
    let schema = Schema::of(template, 8);
    let n_tiles = plan.tiles.len();
    let mut active = vec![false; n_tiles];
    let mut halo_of = vec![0.0; n_tiles];
    for &t in which {
        active[t] = true;
        halo_of[t] = halo[t];
    }
    let max_halo = halo_of.iter().copied().fold(0.0, f64::max);
    // Write buffers shrink with the tile count so that together they stay near 256 MiB.
    let buffer = ((256usize << 20) / which.len().max(1)).clamp(64 << 10, 8 << 20);
    let mut writers: Vec<Option<SpillWriter>> = (0..n_tiles).map(|_| None).collect();
    let mut gathered: Vec<(PointCloud, Vec<u128>)> = Vec::new();
    match to {
        Some(_) => {
            for &t in which {
                let part = file(t).with_extension("spill.part");
                writers[t] = Some(SpillWriter::create(&part, &schema, buffer).map_err(io_err)?);
            }
        }
        None => {
            // Reserved at the owned count plus a tenth for the halo, so a batch holds about what
            // it was planned for rather than up to twice that after the vectors double.
            gathered = (0..n_tiles)
                .map(|t| {
                    let cap = if active[t] {
                        (plan.tiles[t].points + plan.tiles[t].points / 10) as usize
                    } else {
                        0
                    };
                    (with_capacity(template, cap), Vec::with_capacity(cap))
                })
                .collect()
        }
    }
    let total = survey.raw.points.max(1);
    let mut rows: Vec<Vec<usize>> = vec![Vec::new(); n_tiles];
    let mut touched: Vec<usize> = Vec::new();
    each_run_in(source, ranges, |index, run| {
        progress.check()?;
        progress.report(index as f64 / total as f64, "tiling: splitting");
        let run = survey.finish_run(run);
        for (r, p) in run.positions.iter().enumerate() {
            let mut add = |t: usize| {
                if active[t] {
                    if rows[t].is_empty() {
                        touched.push(t);
                    }
                    rows[t].push(r);
                }
            };
            if !is_finite3(p) {
                if how.keep_non_finite {
                    add(0);
                }
                continue;
            }
            if how.other.is_some() {
                plan.tiles_within(p, &halo_of, max_halo, &mut add);
                continue;
            }
            let Some(owner) = plan.owner_of(p) else {
                continue;
            };
            add(owner);
            plan.halo_tiles(p, owner, &halo_of, max_halo, &mut add);
        }
        for &t in &touched {
            let sel = &rows[t];
            let keys = sel.iter().map(|&r| (index + r as u64) as u128);
            if let Some(w) = writers[t].as_mut() {
                let mut part = PointCloud {
                    positions: sel.iter().map(|&r| run.positions[r]).collect(),
                    position_type: ScalarType::F64,
                    fields: Vec::new(),
                    meta: CloudMeta::default(),
                };
                if !template.fields.is_empty() {
                    part.fields = run
                        .fields
                        .iter()
                        .map(|f| Field {
                            name: f.name.clone(),
                            data: f.data.select(sel),
                        })
                        .collect();
                }
                let keys: Vec<u128> = keys.collect();
                w.push(&part, &keys).map_err(io_err)?;
            } else if let Some((cloud, k)) = gathered.get_mut(t) {
                for &r in sel {
                    cloud.positions.push(run.positions[r]);
                }
                if !template.fields.is_empty() {
                    for (f, g) in cloud.fields.iter_mut().zip(&run.fields) {
                        f.data.append(g.data.select(sel));
                    }
                }
                k.extend(keys);
            }
            rows[t].clear();
        }
        touched.clear();
        Ok(())
    })?;
    if to.is_some() {
        for &t in which {
            if let Some(w) = writers[t].take() {
                w.finish().map_err(io_err)?;
                fs::rename(file(t).with_extension("spill.part"), file(t)).map_err(io_err)?;
            }
        }
    }
    Ok(gathered)
}

/// A tile's points and their input indices.
type TileInput = (PointCloud, Vec<u128>);

/// What a tile is processed with, besides its points.
struct TileWork<'a> {
    rule: &'a Rule,
    plan: &'a TilePlan,
    t: usize,
    halo: f64,
    voxel: Option<VoxelGrid>,
    /// The whole cloud's origin (see `run`).
    origin: [f64; 3],
    /// Each other input's origin (the centre of its finite bounds; `None`: it has none).
    other_origins: &'a [Option<[f64; 3]>],
    ground: Option<&'a GroundPlan>,
}

/// A tile's points of another input (positions, in input order).
struct Other {
    cloud: PointCloud,
    /// The tile has every finite point of it (its halo covers the whole cloud).
    all: bool,
}

/// Processes one tile into `out`: `Ok(None)` when its result stands, `Ok(Some(d))` when an owned
/// point's neighbourhood reached past the halo (`d`: the halo it needs; infinite if unknown).
fn process_tile(
    work: &TileWork,
    input: (PointCloud, Vec<u128>),
    others: Vec<Other>,
    out: &Path,
    progress: &dyn Progress,
) -> Result<Option<f64>, JobError> {
    let TileWork {
        rule,
        plan,
        t,
        halo,
        voxel,
        origin,
        ground,
        ..
    } = *work;
    let (cloud, keys) = input;
    let mut others = others.into_iter();
    let other = others.next();
    // Non-finite points reach a tile only when they are results (tile 0's, see `SplitAs`).
    let owned: Vec<bool> = cloud
        .positions
        .iter()
        .map(|p| {
            if is_finite3(p) {
                plan.owner_of(p) == Some(t)
            } else {
                t == 0
            }
        })
        .collect();
    let part = out.with_extension("part");
    let (result, result_keys, schema) = match rule {
        Rule::Voxel { .. } => {
            let grid = voxel.ok_or_else(|| internal("voxel grid", "missing"))?;
            let groups = algo::downsample::group_by_grid(&cloud.positions, grid, progress)?;
            progress.check()?;
            let keys: Vec<u128> = groups.keys.iter().map(|k| pack_key(k, 0)).collect();
            let result = downsample::average_groups(&cloud, &groups);
            let schema = Schema::of(&result, 16);
            (result, keys, schema)
        }
        Rule::RadiusOutlier {
            nb_points, radius, ..
        } => {
            let mask = f::radius_outlier(
                &cloud.positions,
                f::RadiusParams {
                    nb_points: *nb_points,
                    radius: *radius,
                },
                progress,
            )?;
            owned_values(&cloud, &owned, &keys, |i| f64::from(u8::from(mask[i])))
        }
        Rule::Smooth(p) => {
            let out =
                crate::algo::smooth::smooth(&cloud.positions, filter::smooth_params(p), progress)?;
            let mut positions = Vec::new();
            let mut normals = Vec::new();
            let mut out_keys = Vec::new();
            for (i, o) in out.iter().enumerate() {
                if owned[i] {
                    positions.push(o.position);
                    normals.push(o.normal);
                    out_keys.push(keys[i]);
                }
            }
            let mut result = PointCloud::from_positions(positions);
            result.position_type = ScalarType::F64;
            result.set_triple(crate::cloud::names::NORMALS, &normals, ScalarType::F64);
            let schema = Schema::of(&result, 8);
            (result, out_keys, schema)
        }
        Rule::StatisticalOutlier { params, .. } => {
            let (avg, kth) =
                f::mean_knn_distances(&cloud.positions, params.nb_neighbors, progress)?;
            let mut needed: f64 = 0.0;
            let mut short = false;
            // A halo as wide as the cloud holds every point: nothing can be missing.
            let everything = halo >= plan.span();
            for (i, p) in cloud.positions.iter().enumerate() {
                if owned[i] && !everything && kth[i] > plan.room(t, p, halo) {
                    short = true;
                    needed = needed.max(kth[i]);
                }
            }
            if short {
                return Ok(Some(needed));
            }
            owned_values(&cloud, &owned, &keys, |i| avg[i])
        }
        Rule::Features(p) => {
            let search = crate::algo::features::SearchParams {
                radius: p.radius,
                max_nn: p.max_nn,
            };
            let ranks: Vec<u64> = keys.iter().map(|&k| k as u64).collect();
            let (shapes, kth) = crate::algo::features::local_shapes_ranked(
                &cloud.positions,
                search,
                Some(&ranks),
                progress,
            )?;
            // A hybrid search reaches no farther than its radius, the halo; a kNN one must find
            // its k-th neighbour inside the tile's reach (infinite: fewer than k in the tile).
            if p.radius.is_none() && halo < plan.span() {
                let mut needed: f64 = 0.0;
                for (i, q) in cloud.positions.iter().enumerate() {
                    if owned[i] && kth[i] > plan.room(t, q, halo) {
                        needed = needed.max(kth[i]);
                    }
                }
                if needed > 0.0 {
                    return Ok(Some(needed));
                }
            }
            shape_rows(&shapes, &owned, &keys)
        }
        Rule::Ground { params, .. } => {
            let g = ground.ok_or_else(|| internal("ground", "no frame"))?;
            let r = crate::algo::ground::smrf_in(
                &cloud.positions,
                params,
                &g.frame,
                Some(g.window(plan, t, halo)),
                progress,
            )?;
            write_ground_side(&g.owned_cells(plan, t, &r), out)?;
            owned_values(&cloud, &owned, &keys, |i| {
                f64::from(ground::class(r.ground[i]))
            })
        }
        Rule::Dbscan(params) => {
            let parts = crate::algo::segment::dbscan_parts(&cloud.positions, *params, progress)?;
            progress.check()?;
            write_dbscan_side(
                &parts,
                &cloud.positions,
                &owned,
                &keys,
                work,
                params.eps,
                out,
            )?;
            dbscan_rows(&parts, &owned, &keys)
        }
        Rule::C2c { max_distance } => {
            let other = other.ok_or_else(|| internal("c2c", "no reference points"))?;
            let index = KdIndex::new(&other.cloud.positions)?;
            let mine: Vec<usize> = (0..cloud.len()).filter(|&i| owned[i]).collect();
            let pts: Vec<[f64; 3]> = mine.iter().map(|&i| cloud.positions[i]).collect();
            let d = if index.is_empty() {
                // No reference point here: farther than the halo. With a cap that is the cap;
                // with none, the halo must grow (unless the reference has no finite point at all,
                // when the whole-cloud run's answer is NaN too).
                match (max_distance, other.all) {
                    (_, true) => vec![f64::NAN; pts.len()],
                    (Some(m), false) => vec![*m; pts.len()],
                    (None, false) => return Ok(Some(f64::INFINITY)),
                }
            } else {
                crate::algo::change::c2c_with(&index, &pts, *max_distance, progress)?
            };
            if max_distance.is_none() && !other.all {
                let mut needed: f64 = 0.0;
                for (k, p) in pts.iter().enumerate() {
                    if d[k] > plan.room(t, p, halo) {
                        needed = needed.max(d[k]);
                    }
                }
                if needed > 0.0 {
                    return Ok(Some(needed));
                }
            }
            let mut value = vec![f64::NAN; cloud.len()];
            for (k, &i) in mine.iter().enumerate() {
                value[i] = d[k];
            }
            owned_values(&cloud, &owned, &keys, |i| value[i])
        }
        Rule::M3c2(p) => {
            let other = other.ok_or_else(|| internal("m3c2", "no epoch 2 points"))?;
            let mine = owned_core_points(p, &cloud, &keys, &owned);
            let core: Vec<[f64; 3]> = mine.iter().map(|&i| cloud.positions[i]).collect();
            let res = cd::run_m3c2_about(
                p,
                &cloud.positions,
                &other.cloud.positions,
                &core,
                origin,
                progress,
            )?;
            let result = cd::m3c2_cloud(core, &res);
            let schema = Schema::of(&result, 8);
            (result, mine.iter().map(|&i| keys[i]).collect(), schema)
        }
        Rule::Series(p) => {
            let others: Vec<Other> = other.into_iter().chain(others).collect();
            match series::tile(p, work, &cloud, &keys, &owned, &others, progress)? {
                series::TileOut::Rows(rows) => *rows,
                series::TileOut::Grow(needed) => return Ok(Some(needed)),
            }
        }
    };
    let mut w = SpillWriter::create(&part, &schema, 1 << 20).map_err(io_err)?;
    for start in (0..result.len()).step_by(RUN_POINTS) {
        let end = (start + RUN_POINTS).min(result.len());
        let idx: Vec<usize> = (start..end).collect();
        w.push(&result.select(&idx), &result_keys[start..end])
            .map_err(io_err)?;
    }
    w.finish().map_err(io_err)?;
    fs::rename(&part, out).map_err(io_err)?;
    Ok(None)
}

/// The owned points of an M3C2 tile that are whole-cloud core points: every point (non-finite
/// ones too), or the finite ones at indices 0, n, 2n, ... (`downsample::uniform`).
fn owned_core_points(
    p: &cd::Params,
    cloud: &PointCloud,
    keys: &[u128],
    owned: &[bool],
) -> Vec<usize> {
    let core_of = |i: usize| match p.core_points {
        Some(CorePoints::EveryN { every_n }) => {
            keys[i].is_multiple_of(every_n as u128) && is_finite3(&cloud.positions[i])
        }
        _ => true,
    };
    (0..cloud.len())
        .filter(|&i| owned[i] && core_of(i))
        .collect()
}

/// One f64 `value` per owned point and whether its position is f32-exact (for the result's
/// position type), keyed by input index (owned points are in index order, as split); no positions.
fn owned_values(
    cloud: &PointCloud,
    owned: &[bool],
    keys: &[u128],
    value: impl Fn(usize) -> f64,
) -> (PointCloud, Vec<u128>, Schema) {
    let mut vals = Vec::new();
    let mut exact = Vec::new();
    let mut out_keys = Vec::new();
    for (i, &o) in owned.iter().enumerate() {
        if o {
            vals.push(value(i));
            exact.push(u8::from(f32_exact(&cloud.positions[i])));
            out_keys.push(keys[i]);
        }
    }
    let cloud = PointCloud {
        positions: vec![[0.0; 3]; vals.len()],
        position_type: ScalarType::F64,
        fields: vec![
            Field {
                name: "value".into(),
                data: FieldData::F64(vals),
            },
            Field {
                name: "f32Exact".into(),
                data: FieldData::U8(exact),
            },
        ],
        meta: CloudMeta::default(),
    };
    let schema = Schema::of(&cloud, 8).without_positions();
    (cloud, out_keys, schema)
}

/// The rows a dbscan tile leaves for the final pass, keyed by input index, one per owned point
/// (`kind` 0 noise, 1 core with its tile cluster) or, for a border point, one per cluster with a
/// core point within eps (`kind` 2).
fn dbscan_rows(
    parts: &crate::algo::segment::DbscanParts,
    owned: &[bool],
    keys: &[u128],
) -> (PointCloud, Vec<u128>, Schema) {
    let (mut kind, mut cluster, mut out_keys) = (Vec::new(), Vec::new(), Vec::new());
    let mut border = parts.border.iter().peekable();
    for (i, &o) in owned.iter().enumerate() {
        let mut near = Vec::new();
        while let Some(&&(p, c)) = border.peek() {
            if p as usize != i {
                break;
            }
            near.push(c);
            border.next();
        }
        if !o {
            continue;
        }
        let core = parts.core_labels[i];
        if core >= 0 {
            kind.push(1u8);
            cluster.push(core);
            out_keys.push(keys[i]);
        } else if near.is_empty() {
            kind.push(0);
            cluster.push(-1);
            out_keys.push(keys[i]);
        } else {
            for c in near {
                kind.push(2);
                cluster.push(c);
                out_keys.push(keys[i]);
            }
        }
    }
    let cloud = dbscan_table(kind, cluster);
    let schema = Schema::of(&cloud, 8).without_positions();
    (cloud, out_keys, schema)
}

fn dbscan_table(kind: Vec<u8>, cluster: Vec<i32>) -> PointCloud {
    PointCloud {
        positions: vec![[0.0; 3]; kind.len()],
        position_type: ScalarType::F64,
        fields: vec![
            Field {
                name: "kind".into(),
                data: FieldData::U8(kind),
            },
            Field {
                name: "cluster".into(),
                data: FieldData::I32(cluster),
            },
        ],
        meta: CloudMeta::default(),
    }
}

/// Row kinds of a dbscan tile's side file: a tile cluster's first owned core point (key: its input
/// index, or `u64::MAX` when it has none), and a core point that other tiles may share (key: its
/// input index), through which the final pass joins clusters.
const DBSCAN_FIRST: u8 = 3;
const DBSCAN_LINK: u8 = 4;

/// A dbscan tile's side file (`side-T.spill`, written before its rows are committed): one row per
/// tile cluster with its first owned core point, and a link row for each exact core point that
/// another tile may also hold: halo points within eps of the box, and owned ones near its edge.
fn write_dbscan_side(
    parts: &crate::algo::segment::DbscanParts,
    positions: &[[f64; 3]],
    owned: &[bool],
    keys: &[u128],
    work: &TileWork,
    eps: f64,
    out: &Path,
) -> Result<(), JobError> {
    let clusters = parts
        .core_labels
        .iter()
        .map(|&c| c + 1)
        .max()
        .unwrap_or(0)
        .max(0) as usize;
    let mut first = vec![u64::MAX as u128; clusters];
    let (mut kind, mut cluster, mut side_keys) = (Vec::new(), Vec::new(), Vec::new());
    let near_edge = 2.0 * work.halo;
    for (i, &c) in parts.core_labels.iter().enumerate() {
        if c < 0 {
            continue;
        }
        let p = &positions[i];
        if owned[i] {
            first[c as usize] = first[c as usize].min(keys[i]);
        }
        let shared = if owned[i] {
            work.plan.room(work.t, p, 0.0) < near_edge
        } else {
            work.plan.room(work.t, p, work.halo) >= eps
        };
        if shared {
            kind.push(DBSCAN_LINK);
            cluster.push(c);
            side_keys.push(keys[i]);
        }
    }
    for (c, &k) in first.iter().enumerate() {
        kind.push(DBSCAN_FIRST);
        cluster.push(c as i32);
        side_keys.push(k);
    }
    let table = dbscan_table(kind, cluster);
    let schema = Schema::of(&table, 8).without_positions();
    let part = side_path(out).with_extension("part");
    let mut w = SpillWriter::create(&part, &schema, 1 << 20).map_err(io_err)?;
    w.push(&table, &side_keys).map_err(io_err)?;
    w.finish().map_err(io_err)?;
    fs::rename(&part, side_path(out)).map_err(io_err)?;
    Ok(())
}

/// The side file beside a tile's result file.
fn side_path(out: &Path) -> PathBuf {
    out.with_file_name(
        out.file_name()
            .map(|n| format!("side-{}", n.to_string_lossy()))
            .unwrap_or_default(),
    )
}

/// Each owned point's local shape (normal, eigenvalues, neighbour count), keyed by input index;
/// no positions.
fn shape_rows(
    shapes: &[crate::algo::features::LocalShape],
    owned: &[bool],
    keys: &[u128],
) -> (PointCloud, Vec<u128>, Schema) {
    let mine: Vec<usize> = (0..shapes.len()).filter(|&i| owned[i]).collect();
    let col = |f: &dyn Fn(&crate::algo::features::LocalShape) -> f64, name: &str| Field {
        name: name.into(),
        data: FieldData::F64(mine.iter().map(|&i| f(&shapes[i])).collect()),
    };
    let cloud = PointCloud {
        positions: vec![[0.0; 3]; mine.len()],
        position_type: ScalarType::F64,
        fields: vec![
            col(&|s| s.normal[0], "n0"),
            col(&|s| s.normal[1], "n1"),
            col(&|s| s.normal[2], "n2"),
            col(&|s| s.eigenvalues[0], "e0"),
            col(&|s| s.eigenvalues[1], "e1"),
            col(&|s| s.eigenvalues[2], "e2"),
            Field {
                name: "neighbors".into(),
                data: FieldData::U32(mine.iter().map(|&i| shapes[i].neighbors).collect()),
            },
        ],
        meta: CloudMeta::default(),
    };
    let schema = Schema::of(&cloud, 8).without_positions();
    (cloud, mine.iter().map(|&i| keys[i]).collect(), schema)
}

/// A k-way merge of the tiles' result files by key (ascending; keys are unique across tiles).
struct Merge {
    readers: Vec<Option<SpillReader>>,
    /// Each tile's current run (empty once the tile is exhausted).
    runs: Vec<(PointCloud, Vec<u128>)>,
    pos: Vec<usize>,
    heap: BinaryHeap<Reverse<(u128, usize)>>,
}

impl Merge {
    fn open(scratch: &Scratch, n_tiles: usize) -> Result<Merge, JobError> {
        let mut m = Merge {
            readers: Vec::with_capacity(n_tiles),
            runs: Vec::with_capacity(n_tiles),
            pos: vec![0; n_tiles],
            heap: BinaryHeap::new(),
        };
        for t in 0..n_tiles {
            let mut r = SpillReader::open(&scratch.output(t)).map_err(io_err)?;
            let run = r.next_run().map_err(io_err)?.unwrap_or_default();
            if let Some(&k) = run.1.first() {
                m.heap.push(Reverse((k, t)));
            }
            m.readers.push(Some(r));
            m.runs.push(run);
        }
        Ok(m)
    }

    /// The next (key, tile, row), advancing past it.
    fn next(&mut self) -> Result<Option<(u128, usize, usize)>, JobError> {
        let Some(Reverse((key, t))) = self.heap.pop() else {
            return Ok(None);
        };
        let row = self.pos[t];
        Ok(Some((key, t, row)))
    }

    /// The run that `next` named for tile `t`.
    fn run(&self, t: usize) -> &PointCloud {
        &self.runs[t].0
    }

    /// Moves tile `t` past the row `next` returned (call after reading it).
    fn advance(&mut self, t: usize) -> Result<(), JobError> {
        self.pos[t] += 1;
        if self.pos[t] >= self.runs[t].1.len() {
            self.pos[t] = 0;
            self.runs[t] = match self.readers[t].as_mut() {
                Some(r) => r.next_run().map_err(io_err)?.unwrap_or_default(),
                None => Default::default(),
            };
        }
        match self.runs[t].1.get(self.pos[t]) {
            Some(&k) => self.heap.push(Reverse((k, t))),
            None => self.readers[t] = None,
        }
        Ok(())
    }
}

/// Copies row `r` of every field of `src` onto the end of the same fields of `dst`.
fn push_row(dst: &mut PointCloud, src: &PointCloud, r: usize) {
    dst.positions.push(src.positions[r]);
    for (d, s) in dst.fields.iter_mut().zip(&src.fields) {
        macro_rules! pair {
            ($($v:ident),*) => {
                match (&mut d.data, &s.data) {
                    $((FieldData::$v(a), FieldData::$v(b)) => a.push(b[r]),)*
                    _ => {}
                }
            };
        }
        pair!(I8, U8, I16, U16, I32, U32, F32, F64);
    }
}

/// An empty cloud with `c`'s columns, room for `cap` points.
fn with_capacity(c: &PointCloud, cap: usize) -> PointCloud {
    PointCloud {
        positions: Vec::with_capacity(cap),
        position_type: c.position_type,
        fields: c
            .fields
            .iter()
            .map(|f| Field {
                name: f.name.clone(),
                data: FieldData::with_capacity(f.data.scalar_type(), cap),
            })
            .collect(),
        meta: c.meta.clone(),
    }
}

fn empty_like(c: &PointCloud) -> PointCloud {
    with_capacity(c, 0)
}

/// A PLY result file being written, with its statistics.
struct Output {
    writer: ply::StreamWriter<BufWriter<fs::File>>,
    stats: CloudStats,
}

impl Output {
    fn create(
        path: &Path,
        count: u64,
        pos_ty: ScalarType,
        template: &PointCloud,
    ) -> Result<Output, JobError> {
        let file = fs::File::create(path).map_err(io_err)?;
        let writer = ply::StreamWriter::begin(
            BufWriter::with_capacity(1 << 20, file),
            count,
            pos_ty,
            template,
        )
        .map_err(io_err)?;
        Ok(Output {
            writer,
            stats: CloudStats::default(),
        })
    }

    fn run(&mut self, run: &PointCloud) -> Result<(), JobError> {
        self.stats.add(run);
        self.writer.run(run).map_err(io_err)
    }

    fn finish(self, template: &PointCloud) -> Result<CloudStats, JobError> {
        let mut w = self.writer.finish().map_err(io_err)?;
        w.flush().map_err(io_err)?;
        w.get_ref().sync_data().map_err(io_err)?;
        let mut stats = self.stats;
        if stats.points == 0 {
            stats = CloudStats::of(template);
        }
        Ok(stats)
    }
}

/// Whether positions would be written as `float` by the whole-cloud writer (`io::position_type`).
fn f32_exact(p: &[f64; 3]) -> bool {
    p.iter().all(|c| c.is_nan() || (*c as f32) as f64 == *c)
}

/// Writes the tiles' result rows (`count` in all, columns as `template`) to `out` in key order,
/// showing each row to `each` first.
fn merge_rows(
    scratch: &Scratch,
    n_tiles: usize,
    template: &PointCloud,
    count: u64,
    out: &mut Output,
    progress: &dyn Progress,
    mut each: impl FnMut(&PointCloud, usize),
) -> Result<(), JobError> {
    let mut merge = Merge::open(scratch, n_tiles)?;
    let mut buf = empty_like(template);
    let mut written = 0u64;
    while let Some((_, t, r)) = merge.next()? {
        each(merge.run(t), r);
        push_row(&mut buf, merge.run(t), r);
        merge.advance(t)?;
        if buf.len() >= RUN_POINTS {
            progress.check()?;
            progress.report(written as f64 / count.max(1) as f64, "merging tiles");
            written += buf.len() as u64;
            out.run(&buf)?;
            buf = empty_like(template);
        }
    }
    if !buf.is_empty() {
        out.run(&buf)?;
    }
    Ok(())
}

/// Merges the voxel tiles by key into the result file.
fn merge_voxels(
    scratch: &Scratch,
    n_tiles: usize,
    survey: &Survey,
    path: &Path,
    progress: &dyn Progress,
) -> Result<(Value, CloudStats), JobError> {
    // First read: the count and the position type the gathered cloud would be written with.
    let mut count = 0u64;
    let mut exact = true;
    let mut first: Option<PointCloud> = None;
    for t in 0..n_tiles {
        let mut r = SpillReader::open(&scratch.output(t)).map_err(io_err)?;
        while let Some((run, _)) = r.next_run().map_err(io_err)? {
            count += run.len() as u64;
            exact &= run.positions.iter().all(f32_exact);
            if first.is_none() {
                first = Some(empty_like(&run));
            }
        }
    }
    let mut template = first.unwrap_or_else(|| template(survey, true));
    template.meta = CloudMeta {
        organized: None,
        ..survey.decoded.meta.clone()
    };
    let pos_ty = survey.written(exact);
    template.position_type = survey.position_type;
    let mut out = Output::create(path, count, pos_ty, &template)?;
    merge_rows(
        scratch,
        n_tiles,
        &template,
        count,
        &mut out,
        progress,
        |_, _| {},
    )?;
    let stats = out.finish(&template)?;
    let summary = json!({
        "inputPoints": survey.raw.points,
        "outputPoints": count,
        "method": downsample::Method::Voxel,
    });
    Ok((summary, stats))
}

/// The statistical-outlier threshold from the tiles' mean distances, summed in index order.
fn sor_threshold(
    scratch: &Scratch,
    n_tiles: usize,
    params: &StatisticalParams,
    progress: &dyn Progress,
) -> Result<SorThreshold, JobError> {
    let drop_zero = params.drop_zero_distance;
    let stream = |f: &mut dyn FnMut(f64)| -> Result<(), JobError> {
        let mut m = Merge::open(scratch, n_tiles)?;
        let mut i = 0u64;
        while let Some((_, t, r)) = m.next()? {
            f(m.run(t).fields[0].data.get_f64(r));
            m.advance(t)?;
            i += 1;
            if i.is_multiple_of(1 << 20) {
                progress.check()?;
            }
        }
        Ok(())
    };
    let mut valid = 0usize;
    // Non-finite points have no entry; their -1 would add nothing to either sum.
    let mut sum = 0.0;
    stream(&mut |a| {
        if a >= 0.0 {
            valid += 1;
        }
        if (drop_zero && a > 0.0) || (!drop_zero && a >= 0.0) {
            sum += a;
        }
    })?;
    if valid == 0 {
        return Ok(SorThreshold {
            threshold: f64::NEG_INFINITY,
            std: 0.0,
            drop_zero: true,
        });
    }
    let mean = sum / valid as f64;
    let mut sq = 0.0;
    stream(&mut |a| {
        if (drop_zero && a > 0.0) || (!drop_zero && a >= 0.0) {
            sq += (a - mean) * (a - mean);
        }
    })?;
    Ok(SorThreshold::new(
        mean,
        sq,
        valid,
        params.std_ratio,
        drop_zero,
    ))
}

/// The final pass of `smooth`: the input again, each point moved to its tile's result (and given
/// The tiles' result rows, read in key order alongside a pass over the input.
struct Rows {
    merge: Merge,
    next: Option<(u128, usize, usize)>,
    /// The input index of the current run's first point.
    base: u64,
}

impl Rows {
    /// Calls `f(result run, tile, row)` for every row keyed by the input index of the current run's
    /// point `r` (none for a point no tile returned, such as a non-finite one).
    fn at(
        &mut self,
        r: usize,
        mut f: impl FnMut(&PointCloud, usize, usize),
    ) -> Result<(), JobError> {
        let i = (self.base + r as u64) as u128;
        while let Some((key, t, row)) = self.next {
            if key != i {
                break;
            }
            f(self.merge.run(t), t, row);
            self.merge.advance(t)?;
            self.next = self.merge.next()?;
        }
        Ok(())
    }
}

/// The final pass of the kinds that keep every input point: the input again, each run as the
/// whole-cloud decode gives it, completed by `f` from the tiles' rows, then written to `out`.
#[allow(clippy::too_many_arguments)]
fn rewrite_input(
    source: &dyn Source,
    survey: &Survey,
    scratch: &Scratch,
    n_tiles: usize,
    out: &mut Output,
    progress: &dyn Progress,
    mut f: impl FnMut(&mut PointCloud, &mut Rows) -> Result<(), JobError>,
) -> Result<(), JobError> {
    let n = survey.raw.points;
    let mut merge = Merge::open(scratch, n_tiles)?;
    let next = merge.next()?;
    let mut rows = Rows {
        merge,
        next,
        base: 0,
    };
    each_run(source, |run| {
        progress.check()?;
        progress.report(rows.base as f64 / n.max(1) as f64, "writing the result");
        let mut run = survey.finish_run(run);
        f(&mut run, &mut rows)?;
        rows.base += run.len() as u64;
        out.run(&run)
    })?;
    Ok(())
}

/// its normal, for MLS) exactly as the whole-cloud job does it, run by run.
fn merge_smooth(
    source: &dyn Source,
    survey: &Survey,
    scratch: &Scratch,
    n_tiles: usize,
    p: &filter::Params,
    path: &Path,
    progress: &dyn Progress,
) -> Result<(Value, CloudStats), JobError> {
    let method = p.smooth_method.unwrap_or_default();
    // The moved positions decide the position type; non-finite points stay, and are exact.
    let mut exact = true;
    {
        let mut m = Merge::open(scratch, n_tiles)?;
        while let Some((_, t, r)) = m.next()? {
            exact &= f32_exact(&m.run(t).positions[r]);
            m.advance(t)?;
        }
    }
    let mut template = survey.output_template();
    if method == filter::SmoothMethod::Mls {
        template.set_triple(crate::cloud::names::NORMALS, &[], ScalarType::F32);
    }
    let n = survey.raw.points;
    let mut out = Output::create(path, n, survey.written(exact), &template)?;
    let mut shift = filter::Shift::default();
    rewrite_input(
        source,
        survey,
        scratch,
        n_tiles,
        &mut out,
        progress,
        |run, rows| {
            let mut moved = Vec::with_capacity(run.len());
            for (r, q) in run.positions.iter().enumerate() {
                // Non-finite: left as it is, with no normal (as the smoother does).
                let mut o = crate::algo::smooth::Smoothed {
                    position: *q,
                    normal: [f64::NAN; 3],
                };
                rows.at(r, |res, _, row| {
                    o = crate::algo::smooth::Smoothed {
                        position: res.positions[row],
                        normal: [0, 1, 2].map(|k| res.fields[k].data.get_f64(row)),
                    };
                })?;
                moved.push(o);
            }
            filter::apply_smoothed(run, &moved, method, &mut shift);
            Ok(())
        },
    )?;
    let stats = out.finish(&template)?;
    Ok((shift.summary(p, n as usize), stats))
}

/// The final pass of `features`: the input again, each run given its points' shapes from the
/// tiles (non-finite points: NaN, as the whole run) and its columns written as the whole run
/// writes them.
fn merge_features(
    source: &dyn Source,
    survey: &Survey,
    scratch: &Scratch,
    n_tiles: usize,
    p: &ft::Params,
    path: &Path,
    progress: &dyn Progress,
) -> Result<(Value, CloudStats), JobError> {
    use crate::algo::features::LocalShape;
    let missing = LocalShape {
        normal: [f64::NAN; 3],
        eigenvalues: [f64::NAN; 3],
        neighbors: 0,
    };
    let mut template = survey.output_template();
    for f in &p.features {
        ft::point_columns(*f, p, &mut template, &[], progress)?;
    }
    let n = survey.raw.points;
    let mut out = Output::create(path, n, survey.written(survey.all_f32), &template)?;
    let (mut total, mut undefined) = (0u64, 0usize);
    rewrite_input(
        source,
        survey,
        scratch,
        n_tiles,
        &mut out,
        progress,
        |run, rows| {
            let mut shapes = Vec::with_capacity(run.len());
            for r in 0..run.len() {
                let mut s = missing;
                rows.at(r, |res, _, row| {
                    let v = |k: usize| res.fields[k].data.get_f64(row);
                    s = LocalShape {
                        normal: [v(0), v(1), v(2)],
                        eigenvalues: [v(3), v(4), v(5)],
                        neighbors: v(6) as u32,
                    };
                })?;
                shapes.push(s);
            }
            total += shapes.iter().map(|s| u64::from(s.neighbors)).sum::<u64>();
            for f in &p.features {
                ft::point_columns(*f, p, run, &shapes, progress)?;
            }
            if p.features.contains(&ft::Feature::Normals) {
                undefined += shapes.iter().filter(|s| s.neighbors < 3).count();
            }
            Ok(())
        },
    )?;
    let stats = out.finish(&template)?;
    let mut summary = json!({"inputPoints": n, "features": p.features});
    ft::neighbor_summary(&mut summary, total, n as usize, undefined);
    Ok((summary, stats))
}

/// The final pass of dbscan. The tiles' clusters are joined through the core points they share
/// (a union-find over every tile's clusters, held in memory: 28 B per tile cluster and 24 B per
/// shared point), numbered by their first core point, then the input is read again and each point
/// labelled from its rows.
fn merge_dbscan(
    source: &dyn Source,
    survey: &Survey,
    scratch: &Scratch,
    n_tiles: usize,
    path: &Path,
    progress: &dyn Progress,
) -> Result<(Value, CloudStats), JobError> {
    progress.report(0.0, "joining the tiles' clusters");
    let mut offset = vec![0usize; n_tiles + 1];
    let mut first: Vec<u128> = Vec::new();
    let mut links: Vec<(u128, u32)> = Vec::new();
    for t in 0..n_tiles {
        progress.check()?;
        let (table, keys) = SpillReader::open(&side_path(&scratch.output(t)))
            .and_then(SpillReader::read_all)
            .map_err(io_err)?;
        let base = first.len();
        let (kinds, clusters) = (&table.fields[0].data, &table.fields[1].data);
        for (r, &k) in keys.iter().enumerate() {
            let c = base + clusters.get_f64(r) as usize;
            match kinds.get_f64(r) as u8 {
                DBSCAN_FIRST => {
                    if first.len() <= c {
                        first.resize(c + 1, u64::MAX as u128);
                    }
                    first[c] = k;
                }
                _ => links.push((k, c as u32)),
            }
        }
        offset[t + 1] = first.len();
    }
    let total = first.len();
    if total >= u32::MAX as usize {
        return Err(JobError::InvalidInput(format!(
            "dbscan found {total} clusters in its tiles, more than the merge can join"
        )));
    }
    let mut parent: Vec<u32> = (0..total as u32).collect();
    fn find(parent: &mut [u32], mut x: u32) -> u32 {
        while parent[x as usize] != x {
            let g = parent[parent[x as usize] as usize];
            parent[x as usize] = g;
            x = g;
        }
        x
    }
    links.sort_unstable();
    for w in links.windows(2) {
        if w[0].0 == w[1].0 {
            let (a, b) = (find(&mut parent, w[0].1), find(&mut parent, w[1].1));
            if a != b {
                parent[a.max(b) as usize] = a.min(b);
            }
        }
    }
    drop(links);
    // A joined cluster's first core point is the least of its tile clusters' firsts.
    let mut root_first = vec![u64::MAX as u128; total];
    for (g, &f) in first.iter().enumerate() {
        let r = find(&mut parent, g as u32) as usize;
        root_first[r] = root_first[r].min(f);
    }
    drop(first);
    let mut roots: Vec<(u128, u32)> = (0..total)
        .filter(|&g| parent[g] == g as u32 && root_first[g] != u64::MAX as u128)
        .map(|g| (root_first[g], g as u32))
        .collect();
    roots.sort_unstable();
    let mut label = vec![-1i32; total];
    for (l, &(_, r)) in roots.iter().enumerate() {
        label[r as usize] = l as i32;
    }
    let clusters = roots.len();
    drop(roots);
    drop(root_first);
    for g in 0..total {
        let r = find(&mut parent, g as u32) as usize;
        label[g] = label[r];
    }
    drop(parent);
    let mut template = survey.output_template();
    template.set_field("label", FieldData::I32(Vec::new()));
    let n = survey.raw.points;
    let mut out = Output::create(path, n, survey.written(survey.all_f32), &template)?;
    let mut sizes = vec![0u64; clusters];
    let mut noise = 0u64;
    let mut unjoined = false;
    rewrite_input(
        source,
        survey,
        scratch,
        n_tiles,
        &mut out,
        progress,
        |run, rows| {
            let mut labels = Vec::with_capacity(run.len());
            for r in 0..run.len() {
                let (mut core, mut border) = (-1i32, i32::MAX);
                rows.at(r, |res, t, row| {
                    let c = res.fields[1].data.get_f64(row);
                    let l = if c >= 0.0 {
                        label[offset[t] + c as usize]
                    } else {
                        -1
                    };
                    match res.fields[0].data.get_f64(row) as u8 {
                        1 => core = l,
                        2 => border = border.min(l),
                        _ => {}
                    }
                    unjoined |= c >= 0.0 && l < 0;
                })?;
                let l = if core >= 0 {
                    core
                } else if border != i32::MAX {
                    border
                } else {
                    -1
                };
                match usize::try_from(l) {
                    Ok(k) => sizes[k] += 1,
                    Err(_) => noise += 1,
                }
                labels.push(l);
            }
            run.set_field("label", FieldData::I32(labels));
            Ok(())
        },
    )?;
    if unjoined {
        return Err(internal(
            "dbscan",
            "a tile cluster joined no numbered cluster",
        ));
    }
    let stats = out.finish(&template)?;
    let mut summary = json!({});
    segment::label_summary(&mut summary, segment::Method::Dbscan, n, &sizes, noise);
    Ok((summary, stats))
}

/// The final pass of a filter: the input again, each point kept or labelled by its tile's value
/// (`decide` gives "outlier"; a point with no value is non-finite, always an outlier).
#[allow(clippy::too_many_arguments)]
fn merge_filter(
    source: &dyn Source,
    survey: &Survey,
    scratch: &Scratch,
    n_tiles: usize,
    mode: filter::Mode,
    method: &str,
    decide: &dyn Fn(f64) -> bool,
    path: &Path,
    progress: &dyn Progress,
) -> Result<(Value, CloudStats), JobError> {
    // Count the outliers first: the header needs the kept count.
    let mut outliers = survey.raw.non_finite;
    let mut kept_f32 = true;
    {
        let mut m = Merge::open(scratch, n_tiles)?;
        while let Some((_, t, r)) = m.next()? {
            let run = m.run(t);
            if decide(run.fields[0].data.get_f64(r)) {
                outliers += 1;
            } else {
                kept_f32 &= run.fields[1].data.get_f64(r) != 0.0;
            }
            m.advance(t)?;
        }
    }
    let n = survey.raw.points;
    let kept = n - outliers;
    let mut template = survey.output_template();
    match mode {
        filter::Mode::Remove => template.meta.organized = None,
        // As `set_field`: an input's own `outlier` column is replaced where it stands.
        filter::Mode::Label => match template.fields.iter_mut().find(|f| f.name == "outlier") {
            Some(f) => f.data = FieldData::U8(Vec::new()),
            None => template.fields.push(Field {
                name: "outlier".into(),
                data: FieldData::U8(Vec::new()),
            }),
        },
    }
    // Positions are the input's: all of them (label), or the kept ones (remove).
    let pos_ty = match mode {
        filter::Mode::Label => survey.written(survey.all_f32),
        filter::Mode::Remove => survey.written(kept_f32),
    };
    let count = match mode {
        filter::Mode::Remove => kept,
        filter::Mode::Label => n,
    };
    let mut out = Output::create(path, count, pos_ty, &template)?;
    let mut m = Merge::open(scratch, n_tiles)?;
    let mut next = m.next()?;
    let mut index = 0u64;
    each_run(source, |run| {
        progress.check()?;
        progress.report(index as f64 / n.max(1) as f64, "writing the result");
        let run = survey.finish_run(run);
        let mut outlier = Vec::with_capacity(run.len());
        for r in 0..run.len() {
            let i = (index + r as u64) as u128;
            let o = match next {
                Some((key, t, row)) if key == i => {
                    let v = m.run(t).fields[0].data.get_f64(row);
                    m.advance(t)?;
                    next = m.next()?;
                    decide(v)
                }
                _ => true,
            };
            outlier.push(o);
        }
        index += run.len() as u64;
        let part = match mode {
            filter::Mode::Remove => {
                let keep: Vec<usize> = (0..run.len()).filter(|&r| !outlier[r]).collect();
                run.select(&keep)
            }
            filter::Mode::Label => {
                let mut c = run;
                c.set_field(
                    "outlier",
                    FieldData::U8(outlier.iter().map(|&o| u8::from(o)).collect()),
                );
                c
            }
        };
        out.run(&part)
    })?;
    let stats = out.finish(&template)?;
    let summary = json!({
        "inputPoints": n,
        "outliers": outliers,
        "outputPoints": count,
        "method": method,
        "mode": mode,
    });
    Ok((summary, stats))
}

/// The final pass of c2c: the cloud again, each point given its tile's distance (NaN where it is
/// not finite, as in the whole-cloud run), and the statistics over the distances in index order.
fn merge_c2c(
    source: &dyn Source,
    survey: &Survey,
    reference_points: u64,
    scratch: &Scratch,
    n_tiles: usize,
    path: &Path,
    progress: &dyn Progress,
) -> Result<(Value, CloudStats), JobError> {
    let n = survey.raw.points;
    let mut template = survey.output_template();
    // As `set_field`: an input's own `distance` column is replaced where it stands.
    match template.fields.iter_mut().find(|f| f.name == "distance") {
        Some(f) => f.data = FieldData::F64(Vec::new()),
        None => template.fields.push(Field {
            name: "distance".into(),
            data: FieldData::F64(Vec::new()),
        }),
    }
    let mut out = Output::create(path, n, survey.written(survey.all_f32), &template)?;
    let mut all = Vec::with_capacity(n as usize);
    rewrite_input(
        source,
        survey,
        scratch,
        n_tiles,
        &mut out,
        progress,
        |run, rows| {
            let mut d = Vec::with_capacity(run.len());
            for r in 0..run.len() {
                let mut v = f64::NAN;
                rows.at(r, |res, _, row| v = res.fields[0].data.get_f64(row))?;
                d.push(v);
            }
            all.extend_from_slice(&d);
            run.set_field("distance", FieldData::F64(d));
            Ok(())
        },
    )?;
    let stats = out.finish(&template)?;
    let summary = json!({
        "method": cd::Method::C2c,
        "cloudPoints": n,
        "referencePoints": reference_points,
        "distance": cd::stats_json(&all),
    });
    Ok((summary, stats))
}

/// A change result's `distance` column (and M3C2's `significant`), gathered in key order from the
/// merged rows: what the whole run's statistics and change regions are computed from.
struct Merged {
    distance_col: usize,
    significant_col: Option<usize>,
    distance: Vec<f64>,
    significant: Vec<bool>,
    /// The significant core points and their distances, in key order (what the regions cluster).
    sig_points: Vec<[f64; 3]>,
    sig_distance: Vec<f64>,
}

impl Merged {
    /// The columns `distance{suffix}` (and `significant{suffix}` when `significance`) of
    /// `template`, for `count` rows.
    fn new(
        template: &PointCloud,
        suffix: &str,
        significance: bool,
        count: u64,
    ) -> Result<Merged, JobError> {
        let col = |name: String| {
            template
                .fields
                .iter()
                .position(|f| f.name == name)
                .ok_or_else(|| internal("change result", format!("no {name} column")))
        };
        let significant_col = match significance {
            true => Some(col(format!("significant{suffix}"))?),
            false => None,
        };
        Ok(Merged {
            distance_col: col(format!("distance{suffix}"))?,
            significant_col,
            distance: Vec::with_capacity(count as usize),
            significant: Vec::new(),
            sig_points: Vec::new(),
            sig_distance: Vec::new(),
        })
    }

    fn add(&mut self, run: &PointCloud, r: usize) {
        let d = run.fields[self.distance_col].data.get_f64(r);
        self.distance.push(d);
        if let Some(sc) = self.significant_col {
            let s = run.fields[sc].data.get_f64(r) != 0.0;
            self.significant.push(s);
            if s {
                self.sig_points.push(run.positions[r]);
                self.sig_distance.push(d);
            }
        }
    }

    /// The change regions: DBSCAN over the significant core points alone, in key order, which are
    /// the points the whole run's regions cluster, in its order.
    fn regions(
        &self,
        p: &cd::Params,
        progress: &dyn Progress,
    ) -> Result<Vec<crate::algo::change::ChangeRegion>, JobError> {
        let all = vec![true; self.sig_points.len()];
        Ok(change_regions(
            &self.sig_points,
            &self.sig_distance,
            &all,
            p.region_params(),
            progress,
        )?)
    }
}

/// The rows of every tile's result file.
fn result_rows(scratch: &Scratch, n_tiles: usize) -> Result<u64, JobError> {
    let mut count = 0u64;
    for t in 0..n_tiles {
        let mut r = SpillReader::open(&scratch.output(t)).map_err(io_err)?;
        while let Some((run, _)) = r.next_run().map_err(io_err)? {
            count += run.len() as u64;
        }
    }
    Ok(count)
}

/// Merges the m3c2 tiles (core points with their fields) by index into the result file; the
/// summary is the whole-cloud run's, from the distances in index order and the significant core
/// points (the change regions cluster those alone).
fn merge_m3c2(
    p: &cd::Params,
    survey: &Survey,
    cloud_points: u64,
    scratch: &Scratch,
    n_tiles: usize,
    path: &Path,
    progress: &dyn Progress,
) -> Result<(Value, CloudStats), JobError> {
    let template = cd::m3c2_cloud(Vec::new(), &M3c2Result::default());
    let count = result_rows(scratch, n_tiles)?;
    let mut col = Merged::new(&template, "", true, count)?;
    let mut out = Output::create(path, count, ScalarType::F64, &template)?;
    merge_rows(
        scratch,
        n_tiles,
        &template,
        count,
        &mut out,
        progress,
        |run, r| col.add(run, r),
    )?;
    let stats = out.finish(&template)?;
    progress.report(0.95, "change regions");
    let regions = col.regions(p, progress)?;
    let res = M3c2Result {
        distance: col.distance,
        ..Default::default()
    };
    let summary = json!({
        "method": cd::Method::M3c2,
        "cloudPoints": cloud_points,
        "referencePoints": survey.raw.points,
        "distance": cd::stats_json(&res.distance),
        "significant": cd::significance_json(&res, &col.significant),
        "regions": regions.iter().map(cd::region_json).collect::<Vec<_>>(),
    });
    Ok((summary, stats))
}

/// Ground's halo: the opening at a cell reads the surface up to twice the largest disk away
/// (an erosion, then a dilation of its result), the DTM and its gradient one cell more, the
/// refinement's planes a few point spacings; the margin over that is what the measurements
/// (docs/large-clouds.md) showed the inpainting needs.
fn ground_halo(p: &SmrfParams, cell: f64) -> f64 {
    2.0 * p.window_max + 4.0 * cell
}

/// What every ground tile shares: the whole cloud's frame, and which tile counts each raster
/// cell for the summary (the tile whose plan cell holds the raster cell's centre; plan cells that
/// no tile owns, being empty, go to the nearest tile's), with each tile's plan cells' box.
#[derive(Debug)]
struct GroundPlan {
    frame: Frame,
    owner: Vec<u32>,
    /// Per tile, `[x0, x1, y0, y1)` in plan cells: the box of the cells it counts.
    region: Vec<[usize; 4]>,
}

impl GroundPlan {
    fn new(frame: Frame, plan: &TilePlan) -> GroundPlan {
        let [w, h] = plan.grid.dims;
        let mut owner = plan.owner.clone();
        // Breadth first from the owned cells, so an empty cell goes to a nearest tile (4-steps),
        // the same one in every tile.
        let mut queue: std::collections::VecDeque<usize> =
            (0..owner.len()).filter(|&c| owner[c] != u32::MAX).collect();
        while let Some(c) = queue.pop_front() {
            let (x, y) = (c % w, c / w);
            let near = [
                (x > 0).then(|| c - 1),
                (x + 1 < w).then(|| c + 1),
                (y > 0).then(|| c - w),
                (y + 1 < h).then(|| c + w),
            ];
            for n in near.into_iter().flatten() {
                if owner[n] == u32::MAX {
                    owner[n] = owner[c];
                    queue.push_back(n);
                }
            }
        }
        let mut region = vec![[usize::MAX, 0, usize::MAX, 0]; plan.tiles.len()];
        for (c, &t) in owner.iter().enumerate() {
            if let Some(r) = region.get_mut(t as usize) {
                let (x, y) = (c % w, c / w);
                *r = [r[0].min(x), r[1].max(x + 1), r[2].min(y), r[3].max(y + 1)];
            }
        }
        GroundPlan {
            frame,
            owner,
            region,
        }
    }

    /// The raster cells (`[x0, x1, y0, y1)` of the frame's grid) tile `t` works on: its counted
    /// cells grown by the halo, to the grid's border where they reach it.
    fn window(&self, plan: &TilePlan, t: usize, halo: f64) -> [usize; 4] {
        let f = &self.frame;
        let g = &plan.grid;
        let r = self.region[t];
        let dims = [f.nx, f.ny];
        let side = |a: usize, lo: usize, hi: usize| {
            let to_cell = |c: f64| ((c - f.min[a]) / f.cell).floor().clamp(0.0, dims[a] as f64);
            let from = if lo == 0 {
                0
            } else {
                to_cell(g.edge(a, lo) - halo) as usize
            };
            let to = if hi >= g.dims[a] {
                dims[a]
            } else {
                (to_cell(g.edge(a, hi) + halo) as usize + 1).min(dims[a])
            };
            (from, to)
        };
        let (x0, x1) = side(0, r[0], r[1]);
        let (y0, y1) = side(1, r[2], r[3]);
        [x0, x1, y0, y1]
    }

    /// The occupied, low and object cells that tile `t` counts, from its windowed result.
    fn owned_cells(
        &self,
        plan: &TilePlan,
        t: usize,
        r: &crate::algo::ground::GroundResult,
    ) -> [u64; 3] {
        let f = &self.frame;
        let [x0, y0, nx, _] = r.window;
        let mut counts = [0u64; 3];
        for (c, &bits) in r.cells.iter().enumerate() {
            let (gx, gy) = (x0 + c % nx, y0 + c / nx);
            let centre = [
                f.min[0] + (gx as f64 + 0.5) * f.cell,
                f.min[1] + (gy as f64 + 0.5) * f.cell,
                0.0,
            ];
            if self.owner[plan.grid.id(plan.grid.cell(&centre))] as usize != t {
                continue;
            }
            for (k, bit) in [CELL_OCCUPIED, CELL_LOW, CELL_OBJECT]
                .into_iter()
                .enumerate()
            {
                counts[k] += u64::from(bits & bit != 0);
            }
        }
        counts
    }
}

/// A ground tile's side file: its counted cells (occupied, low, object), committed before its
/// rows.
fn write_ground_side(counts: &[u64; 3], out: &Path) -> Result<(), JobError> {
    let path = side_path(out).with_extension("json");
    let part = path.with_extension("part");
    fs::write(&part, json!(counts).to_string()).map_err(io_err)?;
    fs::rename(&part, &path).map_err(io_err)
}

/// The final pass of ground: the input again, each point given its tile's class (non-finite
/// points: 1, as the whole run), and the summary from the classes and the tiles' cell counts.
fn merge_ground(
    source: &dyn Source,
    survey: &Survey,
    scratch: &Scratch,
    n_tiles: usize,
    frame: &Frame,
    path: &Path,
    progress: &dyn Progress,
) -> Result<(Value, CloudStats), JobError> {
    let mut cells = [0u64; 3];
    for t in 0..n_tiles {
        let side = side_path(&scratch.output(t)).with_extension("json");
        let text = fs::read_to_string(&side).map_err(io_err)?;
        let c: [u64; 3] = serde_json::from_str(&text).map_err(|e| internal("ground side", e))?;
        (0..3).for_each(|k| cells[k] += c[k]);
    }
    let n = survey.raw.points;
    let mut template = survey.output_template();
    // An input's own `classification` column is replaced where it stands, as the whole run does.
    template.set_field("classification", FieldData::U8(Vec::new()));
    let mut out = Output::create(path, n, survey.written(survey.all_f32), &template)?;
    let mut ground_points = 0usize;
    rewrite_input(
        source,
        survey,
        scratch,
        n_tiles,
        &mut out,
        progress,
        |run, rows| {
            let mut class = Vec::with_capacity(run.len());
            for r in 0..run.len() {
                let mut c = ground::class(false);
                rows.at(r, |res, _, row| c = res.fields[0].data.get_f64(row) as u8)?;
                ground_points += usize::from(c == ground::class(true));
                class.push(c);
            }
            run.set_field("classification", FieldData::U8(class));
            Ok(())
        },
    )?;
    let stats = out.finish(&template)?;
    let r = crate::algo::ground::GroundResult {
        ground_points,
        non_finite_points: survey.raw.non_finite as usize,
        cell_size: frame.cell,
        grid_width: frame.nx,
        grid_height: frame.ny,
        occupied_cells: cells[0] as usize,
        low_cells: cells[1] as usize,
        object_cells: cells[2] as usize,
        ..Default::default()
    };
    Ok((ground::summary(n as usize, &r), stats))
}

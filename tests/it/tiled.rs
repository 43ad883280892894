//! Tiled execution equals the whole-cloud run: the same points, fields and summary, bit for bit,
//! on street scenes, ISPRS terrain, UTM coordinates and random clouds, with tiles forced tiny.

use std::path::PathBuf;

use pointd::algo::NoProgress;
use pointd::cloud::{FieldData, PointCloud, ScalarType};
use pointd::io::{self, DecodeLimits, Decoded, Format, PointSink};
use pointd::jobs::tiled::{self, Rule, Settings, Source, Strategy};
use pointd::jobs::{JobError, JobSpec, LoadedInputs};
use proptest::prelude::*;
use serde_json::{Value, json};

use crate::common::{data, encode_ply, synthetic_cloud};

/// An encoded cloud decoded afresh on every pass, in runs of `run` points (small runs exercise the
/// run boundaries).
struct Bytes {
    bytes: Vec<u8>,
    format: Format,
    run: usize,
    /// The bounds it states (a stored row's, a LAS header's).
    hint: Option<([f64; 3], [f64; 3])>,
    /// Ranged decodes, and the points they asked for.
    ranged: std::sync::atomic::AtomicU64,
    ranged_points: std::sync::atomic::AtomicU64,
}

struct Runs<'a> {
    sink: &'a mut dyn PointSink,
    run: usize,
}

impl PointSink for Runs<'_> {
    fn run_points(&self) -> usize {
        self.run
    }
    fn run(&mut self, run: PointCloud) -> Result<(), io::FormatError> {
        self.sink.run(run)
    }
}

impl Source for Bytes {
    fn decode(&self, sink: &mut dyn PointSink) -> Result<Decoded, JobError> {
        let mut runs = Runs {
            sink,
            run: self.run,
        };
        io::decode_seekable_into(
            self.format,
            std::io::Cursor::new(self.bytes.clone()),
            DecodeLimits::default(),
            &mut runs,
        )
        .map_err(|e| JobError::InvalidInput(e.to_string()))
    }

    fn decode_ranges(
        &self,
        ranges: &[(u64, u64)],
        sink: &mut dyn PointSink,
    ) -> Option<Result<Decoded, JobError>> {
        use std::sync::atomic::Ordering::Relaxed;
        let mut runs = Runs {
            sink,
            run: self.run,
        };
        let asked: u64 = ranges.iter().map(|r| r.1 - r.0).sum();
        if matches!(self.format, Format::Las | Format::Laz) {
            self.ranged.fetch_add(1, Relaxed);
            self.ranged_points.fetch_add(asked, Relaxed);
        }
        io::decode_ranges_into(
            self.format,
            std::io::Cursor::new(self.bytes.clone()),
            DecodeLimits::default(),
            ranges,
            &mut runs,
        )
        .map(|r| r.map_err(|e| JobError::InvalidInput(e.to_string())))
    }

    fn bounds_hint(&self) -> Option<([f64; 3], [f64; 3])> {
        self.hint
    }
}

fn scratch(name: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join(name);
    (dir, p)
}

/// Runs `job` whole and tiled on `cloud` (encoded as `format`); asserts they are equal and returns
/// the tile count.
fn same(cloud: &PointCloud, format: Format, job: Value, tile_points: u64, run: usize) -> usize {
    same_with(cloud, None, format, job, tile_points, run)
}

/// As [`same`], with each strategy once and no stated bounds: for jobs whose every tile costs
/// about a whole run on these small clouds (ground: its halo of 2·windowMax + 4 cells, 44 m by
/// default, holds most of them). The four cases on the street scene and the 40 000-point cloud
/// took 1002 s in the test build beside a compile; the stated-bounds cases are the same code for
/// every kind.
fn same_once(
    cloud: &PointCloud,
    format: Format,
    job: Value,
    tile_points: u64,
    run: usize,
) -> usize {
    let inputs = vec![("cloud".to_string(), cloud.clone())];
    same_cases(&inputs, format, job, tile_points, run, 2)
}

fn encoded(cloud: &PointCloud, format: Format) -> (Vec<u8>, PointCloud) {
    let mut bytes = Vec::new();
    io::encode(format, cloud, &mut bytes).unwrap();
    let decoded = io::decode_seekable(
        format,
        std::io::Cursor::new(bytes.clone()),
        DecodeLimits::default(),
    )
    .unwrap();
    (bytes, decoded)
}

/// As [`same`], for a job that also takes a `reference` (change detection).
fn same_with(
    cloud: &PointCloud,
    reference: Option<&PointCloud>,
    format: Format,
    job: Value,
    tile_points: u64,
    run: usize,
) -> usize {
    let mut inputs = vec![("cloud".to_string(), cloud.clone())];
    if let Some(r) = reference {
        inputs.push(("reference".to_string(), r.clone()));
    }
    same_inputs(&inputs, format, job, tile_points, run)
}

/// As [`same`], for a changeSeries over `epochs` (in time order).
fn same_series(
    epochs: &[PointCloud],
    format: Format,
    job: Value,
    tile_points: u64,
    run: usize,
) -> usize {
    let inputs: Vec<(String, PointCloud)> = epochs
        .iter()
        .enumerate()
        .map(|(k, e)| (format!("epoch{k}"), e.clone()))
        .collect();
    same_inputs(&inputs, format, job, tile_points, run)
}

/// As [`same`], with the inputs by role (`cloud`, `reference`, `epoch0`, ...); the artifacts
/// (changeSeries' `pairs.csv`) must be equal too.
fn same_inputs(
    inputs: &[(String, PointCloud)],
    format: Format,
    job: Value,
    tile_points: u64,
    run: usize,
) -> usize {
    same_cases(inputs, format, job, tile_points, run, 4)
}

/// As [`same_inputs`], with the first `cases` of its strategy and stated-bounds cases.
fn same_cases(
    inputs: &[(String, PointCloud)],
    format: Format,
    job: Value,
    tile_points: u64,
    run: usize,
    cases_wanted: usize,
) -> usize {
    let encoded: Vec<(String, (Vec<u8>, PointCloud))> = inputs
        .iter()
        .map(|(role, c)| (role.clone(), encoded(c, format)))
        .collect();
    let spec = JobSpec::parse(job["type"].as_str().unwrap(), &job["params"]).unwrap();
    let rule = Rule::of(&spec).expect("this job tiles");
    let mut loaded = LoadedInputs::default();
    for (role, (_, c)) in &encoded {
        match role.as_str() {
            "cloud" => loaded.cloud = Some(c.clone()),
            "reference" => loaded.reference = Some(c.clone()),
            _ => loaded.epochs.push(c.clone()),
        }
    }
    let whole = spec.run(loaded, &NoProgress).unwrap();
    // The tiled input and the others, by role.
    let picked = rule.pick(&encoded).expect("the inputs the rule takes");
    let (bytes, whole_in_copy) = picked[0].clone();
    let others: Vec<Vec<u8>> = picked[1..].iter().map(|e| e.0.clone()).collect();
    let mut tiles = 0;
    let exact = pointd::cloud::stats::CloudStats::of(&whole_in_copy).bounds;
    // Off by a little (a header rounded outwards) and by a lot (stale): the first pass's counts
    // stand on the first (for the filters) and are redone on the second.
    let near = exact.map(|(lo, hi)| (lo.map(|c| c - 0.013), hi.map(|c| c + 0.021)));
    let stale = exact.map(|(lo, hi)| (lo.map(|c| c + 0.3), hi.map(|c| c - 0.4)));
    let mut cases = vec![
        (Strategy::Spill, None),
        (Strategy::Gather, exact),
        (Strategy::Spill, near),
        (Strategy::Gather, stale),
    ];
    // The stated bounds are the tiled input's alone: with other inputs, both strategies once.
    if !others.is_empty() {
        cases.truncate(2);
    }
    cases.truncate(cases_wanted);
    for (strategy, hint) in cases {
        let (_keep, dir) = scratch("job");
        let src = Bytes {
            bytes: bytes.clone(),
            format,
            run,
            hint,
            ranged: Default::default(),
            ranged_points: Default::default(),
        };
        let settings = Settings {
            tile_points,
            dir: dir.clone(),
            free_bytes: None,
            // Several gathering passes: about three tiles each, or twelve when the passes read
            // other PLY inputs too (each batch then reads every input whole: at three tiles a
            // batch, one street changeSeries took 121 s in the test build beside a compile, 229
            // passes for 71 tiles). LAS keeps three: its check below, that a pass reads well under
            // half the cloud, needs small batches.
            gather_points: if others.is_empty() || matches!(format, Format::Las | Format::Laz) {
                3
            } else {
                12
            } * tile_points,
            strategy,
        };
        let other_sources: Vec<Bytes> = others
            .iter()
            .map(|b| Bytes {
                bytes: b.clone(),
                format,
                run,
                hint: None,
                ranged: Default::default(),
                ranged_points: Default::default(),
            })
            .collect();
        let refs: Vec<&dyn Source> = other_sources.iter().map(|s| s as &dyn Source).collect();
        let t = tiled::run(&rule, &src, &refs, &settings, &NoProgress).unwrap();
        let got = io::decode_seekable(
            Format::Ply,
            std::fs::File::open(&t.path).unwrap(),
            DecodeLimits::default(),
        )
        .unwrap();
        let want = &whole.clouds[0].cloud;
        // The result as stored: encoded by the whole-cloud writer and read back.
        let want = io::decode(Format::Ply, &encode_ply(want)[..], DecodeLimits::default()).unwrap();
        assert_eq!(got.len(), want.len(), "{strategy:?}: point count");
        assert_eq!(got.position_type, want.position_type, "position type");
        for (i, (a, b)) in got.positions.iter().zip(&want.positions).enumerate() {
            assert!(
                a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()),
                "{strategy:?}: point {i}: {a:?} vs {b:?}"
            );
        }
        assert_eq!(got.fields.len(), want.fields.len(), "fields");
        for (f, g) in got.fields.iter().zip(&want.fields) {
            assert_eq!(f.name, g.name);
            assert_eq!(f.data.scalar_type(), g.data.scalar_type(), "{}", f.name);
            for i in 0..f.data.len() {
                let (a, b) = (f.data.get_f64(i), g.data.get_f64(i));
                assert!(
                    a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()),
                    "{strategy:?}: field {} at {i}: {a} vs {b}",
                    f.name
                );
            }
        }
        // And the file itself: what the whole-cloud writer makes of the whole result.
        assert!(
            std::fs::read(&t.path).unwrap() == encode_ply(&whole.clouds[0].cloud),
            "{strategy:?}: the result files differ"
        );
        let mut summary = t.summary.clone();
        assert_eq!(summary["tiles"], json!(t.tiles));
        assert_eq!(summary["tilesReused"], json!(0));
        // Statistics, counts (in the first pass when the stated bounds serve), a split or gather.
        let passes = summary["inputPasses"].as_u64().unwrap();
        assert!(
            passes
                >= if hint.is_none() || hint == stale {
                    3
                } else {
                    2
                } + others.len() as u64,
            "{passes}"
        );
        for k in ["tiles", "tilesReused", "inputPasses"] {
            summary.as_object_mut().unwrap().remove(k);
        }
        assert_eq!(summary, whole.summary, "{strategy:?}");
        assert_eq!(t.artifacts.len(), whole.artifacts.len(), "artifacts");
        for (a, b) in t.artifacts.iter().zip(&whole.artifacts) {
            assert_eq!((&a.name, &a.media_type), (&b.name, &b.media_type));
            assert!(a.bytes == b.bytes, "{strategy:?}: {} differs", a.name);
        }
        assert_eq!(t.stats.points, want.len() as u64);
        let calls = src.ranged.load(std::sync::atomic::Ordering::Relaxed);
        if strategy == Strategy::Gather && matches!(format, Format::Las | Format::Laz) {
            assert!(calls > 1, "LAS gathering seeks: {calls} ranged passes");
            // Gathering passes read only the runs near their tiles, not the whole cloud each.
            // Each pass reads the runs near its batch: on these scan-ordered clouds well under
            // half the cloud on average, not all of it.
            let asked = src.ranged_points.load(std::sync::atomic::Ordering::Relaxed);
            assert!(
                2 * asked <= calls * whole_in_copy.len() as u64,
                "{asked} points read in {calls} passes over {}",
                whole_in_copy.len()
            );
        }
        tiles = t.tiles;
    }
    tiles
}

fn street() -> PointCloud {
    crate::common::load_ply("scenes/street_a.ply")
}

fn voxel(v: f64) -> Value {
    json!({"type": "downsample", "params": {"voxelSize": v}})
}

fn ror(nb: usize, r: f64, mode: &str) -> Value {
    json!({"type": "filter", "params": {"method": "radiusOutlier", "nbPoints": nb, "radius": r, "mode": mode}})
}

fn sor(k: usize, ratio: f64, mode: &str) -> Value {
    json!({"type": "filter", "params": {"method": "statisticalOutlier", "nbNeighbors": k, "stdRatio": ratio, "mode": mode}})
}

fn smooth(r: f64, method: &str) -> Value {
    json!({"type": "filter", "params": {"method": "smooth", "radius": r, "smoothMethod": method}})
}

/// `features` with kNN (`radius` None) or hybrid search, the listed features and an orientation.
fn features(radius: Option<f64>, max_nn: usize, which: &[&str], orient: &str) -> Value {
    let mut p = json!({"features": which, "maxNn": max_nn, "orient": orient, "viewpoint": [3.0, -2.0, 40.0]});
    if let Some(r) = radius {
        p["radius"] = json!(r);
    }
    json!({"type": "features", "params": p})
}

fn dbscan(eps: f64, min_points: usize) -> Value {
    json!({"type": "segment", "params": {"method": "dbscan", "eps": eps, "minPoints": min_points}})
}

#[test]
fn tiled_dbscan_equals_whole_on_a_street_scene() {
    let c = street();
    let budget = (c.len() / 60) as u64;
    // Clusters that span many tiles (the road, facades) and small ones cut by tile borders.
    assert!(same(&c, Format::Ply, dbscan(0.3, 10), budget, 3000) > 50);
    same(&c, Format::Ply, dbscan(0.12, 25), budget, 3000);
    // Most points noise or border: many border points near several clusters.
    same(&c, Format::Ply, dbscan(0.08, 40), budget, 3000);
}

const ALL_POINT_FEATURES: &[&str] = &["normals", "curvature", "eigen"];

#[test]
fn tiled_features_equal_whole_on_a_street_scene() {
    let c = street();
    let budget = (c.len() / 60) as u64;
    // kNN: the halos grow until every owned point's k-th neighbour is inside.
    assert!(
        same(
            &c,
            Format::Ply,
            features(None, 20, ALL_POINT_FEATURES, "viewpoint"),
            budget,
            3000
        ) > 50
    );
    // Hybrid search: the radius is the halo.
    same(
        &c,
        Format::Ply,
        features(Some(0.3), 30, &["curvature", "normals"], "direction"),
        budget,
        3000,
    );
}

#[test]
fn features_that_need_the_whole_cloud_do_not_tile() {
    for (which, orient) in [
        (&["normals"][..], "consistent"),
        (&["normals", "fpfh"][..], "none"),
        (&["edges"][..], "none"),
        (&["iss"][..], "none"),
    ] {
        let job = features(Some(0.5), 30, which, orient);
        let spec = JobSpec::parse("features", &job["params"]).unwrap();
        assert_eq!(Rule::of(&spec), None, "{which:?} {orient}");
    }
}

#[test]
fn tiled_features_break_ties_by_input_index() {
    // Points on a 0.5 grid, each one four times: at every k the k-th distance is shared by many
    // points, and which of them are neighbours decides the covariance.
    let mut pts = Vec::new();
    for rep in 0..4 {
        for i in 0..60 {
            for j in 0..25 {
                let z = if (i + j + rep) % 5 == 0 { 0.5 } else { 0.0 };
                pts.push([i as f64 * 0.5, j as f64 * 0.5, z]);
            }
        }
    }
    let c = PointCloud::from_positions(pts);
    for k in [3, 6, 7, 13] {
        assert!(
            same(
                &c,
                Format::Ply,
                features(None, k, ALL_POINT_FEATURES, "none"),
                150,
                700
            ) > 20
        );
    }
    same(
        &c,
        Format::Ply,
        features(Some(0.75), 9, ALL_POINT_FEATURES, "none"),
        150,
        700,
    );
}

#[test]
fn tiled_voxel_equals_whole_on_a_street_scene() {
    let c = street();
    let tiles = same(&c, Format::Ply, voxel(0.2), (c.len() / 60) as u64, 4096);
    assert!(tiles > 50, "{tiles} tiles");
    same(
        &c,
        Format::Ply,
        voxel(0.05),
        (c.len() / 8) as u64,
        io::RUN_POINTS,
    );
}

#[test]
fn tiled_filters_equal_whole_on_a_street_scene() {
    let c = street();
    let budget = (c.len() / 60) as u64;
    assert!(same(&c, Format::Ply, ror(8, 0.3, "remove"), budget, 3000) > 50);
    same(&c, Format::Ply, ror(4, 0.15, "label"), budget, 3000);
    assert!(same(&c, Format::Ply, sor(20, 2.0, "remove"), budget, 3000) > 50);
    same(&c, Format::Ply, sor(8, 1.0, "label"), budget, 3000);
    assert!(same(&c, Format::Ply, smooth(0.3, "mls"), budget, 3000) > 50);
    same(&c, Format::Ply, smooth(0.2, "rbf"), budget, 3000);
}

fn c2c(max_distance: Option<f64>) -> Value {
    let mut p = json!({"method": "c2c"});
    if let Some(m) = max_distance {
        p["maxDistance"] = json!(m);
    }
    json!({"type": "changeDetection", "params": p})
}

fn m3c2(normal: Value, r: f64, half: f64, core: Value) -> Value {
    json!({"type": "changeDetection", "params": {"method": "m3c2", "normalRadius": normal,
        "cylinderRadius": r, "maxDistance": half, "registrationError": 0.01, "corePoints": core}})
}

#[test]
fn tiled_change_detection_equals_whole_on_two_street_epochs() {
    // street_b is a second capture of the street: c2c and M3C2 between real epochs, 60+ tiles.
    let (a, b) = (street(), crate::common::load_ply("scenes/street_b.ply"));
    let budget = (a.len() / 60) as u64;
    assert!(same_with(&b, Some(&a), Format::Ply, c2c(None), budget, 3000) > 50);
    // M3C2 tiles the reference (epoch 1, the core points' cloud).
    let every = json!({"everyN": 10});
    assert!(
        same_with(
            &b,
            Some(&a),
            Format::Ply,
            m3c2(json!(0.5), 0.3, 2.0, every),
            budget,
            3000
        ) > 50
    );
}

#[test]
fn tiled_change_detection_keeps_nan_points_and_far_epochs() {
    let mut a = synthetic_cloud(20_000, [512_000.0, 5_400_000.0, 100.0]);
    for i in (0..a.len()).step_by(89) {
        a.positions[i] = [f64::NAN, 0.0, 0.0];
    }
    let mut b = synthetic_cloud(15_000, [512_000.0, 5_400_000.0, 100.2]);
    for i in (0..b.len()).step_by(61) {
        b.positions[i][2] = f64::INFINITY;
    }
    // Part of the compared cloud lies outside the reference's tiles (and far from it).
    for p in b.positions.iter_mut().take(500) {
        p[0] += 40.0;
    }
    let n = b.len();
    b.set_field("distance", FieldData::F32(vec![3.0; n]));
    same_with(&b, Some(&a), Format::Ply, c2c(None), 600, 2000);
    same_with(&b, Some(&a), Format::Ply, c2c(Some(0.2)), 600, 2000);
    same_with(&a, Some(&b), Format::Ply, c2c(None), 600, 2000);
    same_with(
        &b,
        Some(&a),
        Format::Laz,
        m3c2(json!(0.3), 0.2, 0.6, json!("all")),
        600,
        2000,
    );
    same_with(
        &b,
        Some(&a),
        Format::Ply,
        m3c2(json!([0.25, 0.5]), 0.25, 1.0, json!({"everyN": 7})),
        600,
        2000,
    );
}

/// An epoch farther from the tiled cloud than twice its extent: halo growth is capped there, so the
/// tiles must take that epoch whole rather than grow forever (they did, before the cap fell back
/// to covering the other input).
#[test]
fn tiled_change_detection_settles_against_an_epoch_kilometres_away() {
    let a = synthetic_cloud(6_000, [512_000.0, 5_400_000.0, 100.0]);
    let b = synthetic_cloud(4_000, [612_000.0, 5_400_000.0, 100.0]);
    same_with(&a, Some(&b), Format::Ply, c2c(None), 500, 2000);
    same_with(&b, Some(&a), Format::Ply, c2c(None), 500, 2000);
    same_series(
        &[a.clone(), b.clone(), a],
        Format::Ply,
        series("consecutive", c2c(None)),
        500,
        2000,
    );
}

/// `changeSeries` in `mode` with the method params of a `changeDetection` job.
fn series(mode: &str, measure: Value) -> Value {
    let mut p = measure["params"].clone();
    p["mode"] = json!(mode);
    json!({"type": "changeSeries", "params": p})
}

/// Epochs after `first`: the second capture, then a third made from it with a raised block
/// (0.25 m, a change), every 9th point gone and a few non-finite points; the first epoch gets
/// non-finite points too (core points with undefined values).
fn later_epochs(first: &PointCloud, second: &PointCloud) -> Vec<PointCloud> {
    let mut a = first.clone();
    for i in (0..a.len()).step_by(149) {
        a.positions[i] = [f64::NAN, 0.0, 0.0];
    }
    let keep: Vec<usize> = (0..second.len()).filter(|i| i % 9 != 4).collect();
    let mut c = second.select(&keep);
    let (lo, hi) = pointd::cloud::stats::CloudStats::of(&c).bounds.unwrap();
    let (x0, x1) = (lo[0] + (hi[0] - lo[0]) / 3.0, lo[0] + (hi[0] - lo[0]) / 2.0);
    for p in &mut c.positions {
        if p[0] > x0 && p[0] < x1 {
            p[2] += 0.25;
        }
    }
    for i in (0..c.len()).step_by(101) {
        c.positions[i][1] = f64::INFINITY;
    }
    vec![a, second.clone(), c]
}

#[test]
fn tiled_change_series_equals_whole_on_three_street_epochs() {
    let e = later_epochs(&street(), &crate::common::load_ply("scenes/street_b.ply"));
    let budget = (e[0].len() / 60) as u64;
    let every = json!({"everyN": 10});
    for mode in ["consecutive", "reference"] {
        assert!(same_series(&e, Format::Ply, series(mode, c2c(None)), budget, 3000) > 50);
        let m = m3c2(json!(0.5), 0.3, 1.0, every.clone());
        assert!(same_series(&e, Format::Ply, series(mode, m), budget, 3000) > 50);
    }
    // A maximum distance bounds the halo the same way in either mode: once.
    same_series(
        &e,
        Format::Ply,
        series("consecutive", c2c(Some(0.3))),
        budget,
        3000,
    );
    // All points as core points (non-finite ones too), two normal scales.
    let m = m3c2(json!([0.3, 0.6]), 0.25, 0.8, json!("all"));
    same_series(&e, Format::Ply, series("consecutive", m), budget, 3000);
}

#[test]
fn tiled_change_series_equals_whole_on_isprs_terrain_in_utm_as_laz() {
    // samp11 at its UTM-like offset, in LAZ: quantised coordinates (equally near stand-ins) and
    // halo tests at UTM magnitudes; in scan order (by y), as a strip is, so that gathering reads
    // only the runs near its tiles. The later epochs: raised and thinned copies.
    let a = crate::common::load_ply("fixtures/samp11-utm.ply");
    let mut order: Vec<usize> = (0..a.len()).collect();
    order.sort_by(|&i, &j| a.positions[i][1].total_cmp(&a.positions[j][1]));
    let a = a.select(&order);
    let mut b = a.clone();
    for (i, p) in b.positions.iter_mut().enumerate() {
        p[2] += 0.05 + 0.01 * (i % 5) as f64;
    }
    let e = later_epochs(&a, &b);
    let budget = (e[0].len() / 55) as u64;
    for mode in ["consecutive", "reference"] {
        assert!(same_series(&e, Format::Laz, series(mode, c2c(None)), budget, 5000) > 50);
        let m = m3c2(json!(2.0), 1.0, 2.0, json!({"everyN": 3}));
        same_series(&e, Format::Laz, series(mode, m), budget, 5000);
    }
    same_series(
        &e,
        Format::Laz,
        series("consecutive", c2c(Some(1.0))),
        budget,
        5000,
    );
}

/// A c2c stand-in among equally near points is the one with the lowest index, whatever the tree
/// (a tile's tree over a subset differs from the whole epoch's); quantised coordinates (LAS) make
/// such ties common, and the tree's own order broke tiled = whole on them.
#[test]
fn nearest_lowest_takes_the_lowest_index_among_equally_near_points() {
    use pointd::algo::spatial::KdIndex;
    let ring = [
        [1.0, 0.0, 0.0],
        [-1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, -1.0, 0.0],
        [0.0, 0.0, 1.0],
    ];
    // Many far points first, so the tied ones sit in different leaves.
    let mut pts: Vec<[f64; 3]> = (0..500)
        .map(|i| [5.0 + i as f64 * 0.01, 3.0, (i % 7) as f64])
        .collect();
    for k in 0..40 {
        pts.push(ring[k % ring.len()]);
    }
    let index = KdIndex::new(&pts).unwrap();
    let n = index.nearest_lowest(&[0.0; 3]).unwrap();
    assert_eq!((n.index, n.dist2), (500, 1.0));
    // Any subset in input order holding the tied points picks the same point.
    let subset: Vec<[f64; 3]> = pts[480..].to_vec();
    let n = KdIndex::new(&subset)
        .unwrap()
        .nearest_lowest(&[0.0; 3])
        .unwrap();
    assert_eq!(subset[n.index], pts[500]);
    assert!(
        KdIndex::new(&[])
            .unwrap()
            .nearest_lowest(&[0.0; 3])
            .is_none()
    );
}

#[test]
fn change_series_with_align_or_other_core_points_does_not_tile() {
    for params in [
        json!({"method": "c2c", "align": {"method": "icp"}}),
        json!({"method": "m3c2", "normalRadius": 0.5, "cylinderRadius": 0.3, "maxDistance": 1.0,
            "corePoints": {"voxelSize": 1.0}}),
        json!({"method": "m3c2", "normalRadius": 0.5, "cylinderRadius": 0.3, "maxDistance": 1.0,
            "corePoints": "cloud-1"}),
    ] {
        let spec =
            JobSpec::parse("changeSeries", &params).unwrap_or_else(|e| panic!("{params}: {e:?}"));
        assert!(Rule::of(&spec).is_none(), "{params}");
    }
}

#[test]
fn tiled_jobs_equal_whole_on_isprs_terrain_in_utm() {
    // samp11 at its UTM-like offset: a halo or key computed in single precision would show here.
    let c = crate::common::load_ply("fixtures/samp11-utm.ply");
    let budget = (c.len() / 40) as u64;
    assert!(same(&c, Format::Ply, voxel(1.0), budget, 5000) > 20);
    same(&c, Format::Ply, ror(3, 1.5, "remove"), budget, 5000);
    same(&c, Format::Ply, sor(12, 2.0, "remove"), budget, 5000);
    same(&c, Format::Ply, smooth(2.0, "mls"), budget, 5000);
    same(
        &c,
        Format::Ply,
        features(None, 12, ALL_POINT_FEATURES, "direction"),
        budget,
        5000,
    );
    same(
        &c,
        Format::Ply,
        features(Some(2.5), 16, &["normals"], "viewpoint"),
        budget,
        5000,
    );
    same(&c, Format::Ply, dbscan(1.5, 6), budget, 5000);
    let _ = data("fixtures/samp11-utm.ply");
}

/// 40 000 points on a 10 m square at UTM offsets, every 97th non-finite, with an integer
/// `classification` column.
fn nan_cloud() -> PointCloud {
    let mut c = synthetic_cloud(40_000, [512_000.0, 5_400_000.0, 100.0]);
    for i in (0..c.len()).step_by(97) {
        c.positions[i] = [f64::NAN, 0.0, 0.0];
    }
    let n = c.len();
    c.set_field(
        "classification",
        FieldData::U8((0..n).map(|i| (i % 7) as u8).collect()),
    );
    c
}

#[test]
fn tiled_jobs_keep_fields_nan_points_and_las_quantisation() {
    // Non-finite points, an integer field and LAS's quantised coordinates (many equal distances).
    let c = nan_cloud();
    let n = c.len();
    same(&c, Format::Ply, voxel(0.3), 700, 2000);
    // A cloud that already has an `outlier` column (a labelled result, filtered again).
    let mut labelled = c.clone();
    labelled.set_field("outlier", FieldData::F32(vec![7.0; n]));
    same(&labelled, Format::Ply, ror(5, 0.12, "label"), 700, 2000);
    same(&c, Format::Ply, sor(10, 1.5, "label"), 700, 2000);
    same(&c, Format::Ply, ror(5, 0.12, "remove"), 700, 2000);
    // Input normals: MLS turns its normals to agree with them, and keeps their type.
    let mut with_normals = c.clone();
    with_normals.set_triple(
        pointd::cloud::names::NORMALS,
        &vec![[0.0, 0.0, -1.0]; n],
        ScalarType::F64,
    );
    same(&with_normals, Format::Ply, smooth(0.15, "mls"), 700, 2000);
    // Normals computed over the input's, an existing `curvature` column replaced in place.
    let mut with_curvature = with_normals.clone();
    with_curvature.set_field("curvature", FieldData::F64(vec![1.5; n]));
    same(
        &with_curvature,
        Format::Ply,
        features(None, 10, ALL_POINT_FEATURES, "none"),
        700,
        2000,
    );
    // A strip along x, in scan order: its tiles span the whole y range (both sides infinite).
    let strip = PointCloud::from_positions(
        (0..30_000)
            .map(|i| {
                [
                    512_000.0 + i as f64 * 0.01,
                    5_400_000.0 + (i % 7) as f64 * 0.3,
                    0.0,
                ]
            })
            .collect(),
    );
    same(&strip, Format::Laz, voxel(0.05), 900, 2000);
    // Through LAS: the decode drops all-zero flags and quantises to 1 mm.
    same(&c, Format::Las, voxel(0.25), 900, 2000);
    same(&c, Format::Laz, sor(6, 1.0, "remove"), 900, 2000);
    same(
        &c,
        Format::Laz,
        features(None, 8, &["normals", "eigen"], "viewpoint"),
        900,
        2000,
    );
    // An existing `label` column is replaced in place; LAZ quantisation puts points at exactly eps.
    let mut labelled = c.clone();
    labelled.set_field("label", FieldData::I32(vec![9; n]));
    same(&labelled, Format::Ply, dbscan(0.1, 5), 700, 2000);
    same(&c, Format::Laz, dbscan(0.05, 3), 900, 2000);
}

#[test]
fn one_tile_and_duplicates() {
    let mut c = PointCloud::from_positions(vec![[1.0, 2.0, 3.0]; 50]);
    c.position_type = ScalarType::F32;
    assert_eq!(same(&c, Format::Ply, sor(5, 1.0, "remove"), 1000, 16), 1);
    assert_eq!(same(&c, Format::Ply, voxel(0.5), 1000, 16), 1);
    // Every point in one cell: the plan cannot split it, and the result is still exact.
    assert_eq!(same(&c, Format::Ply, ror(3, 0.1, "label"), 5, 16), 1);
    assert_eq!(
        same(
            &c,
            Format::Ply,
            features(None, 7, ALL_POINT_FEATURES, "none"),
            5,
            16
        ),
        1
    );
    assert_eq!(same(&c, Format::Ply, dbscan(0.1, 5), 5, 16), 1);
}

fn random_cloud(n: usize, seed: u64, clustered: bool) -> PointCloud {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut rnd = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let positions = (0..n)
        .map(|i| {
            let (cx, cy) = if clustered {
                (((i % 5) as f64) * 7.0, ((i % 3) as f64) * 11.0)
            } else {
                (0.0, 0.0)
            };
            [cx + rnd() * 20.0, cy + rnd() * 10.0, rnd() * 2.0]
        })
        .collect();
    let mut c = PointCloud::from_positions(positions);
    c.position_type = ScalarType::F64;
    c
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(12))]
    #[test]
    fn tiled_equals_whole_for_any_tile_size(
        n in 200usize..3000,
        seed in 0u64..1000,
        clustered in any::<bool>(),
        budget in 20u64..2000,
        run in 50usize..5000,
        k in 2usize..30,
    ) {
        let c = random_cloud(n, seed, clustered);
        same(&c, Format::Ply, voxel(0.7), budget, run);
        same(&c, Format::Ply, ror(k.min(10), 0.9, "remove"), budget, run);
        same(&c, Format::Ply, sor(k, 1.0, "remove"), budget, run);
        same(&c, Format::Ply, smooth(1.1, "mls"), budget, run);
        same(&c, Format::Ply, features(None, k, ALL_POINT_FEATURES, "viewpoint"), budget, run);
        same(&c, Format::Ply, features(Some(0.8), k, &["normals"], "none"), budget, run);
        same(&c, Format::Ply, dbscan(0.6, k.min(12)), budget, run);
        // A small windowMax so that the halo does not hold the whole cloud.
        same(&c, Format::Ply, json!({"type": "ground", "params": {"windowMax": 3.0}}), budget, run);
    }
}

/// Through the service: a server that tiles (POINTD_TILE_POINTS tiny) and one that does not give
/// byte-identical result files and the same metadata and summaries.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn tiled_jobs_through_the_service_give_the_same_bytes() {
    use crate::common::{TestServer, download, fetch_artifact, get_json, run_job, upload};
    let tiling = TestServer::start_with(|c| c.tile_points = Some(800)).await;
    let whole = TestServer::start().await;
    let bytes = std::fs::read(data("scenes/street_a.ply")).unwrap();
    let a = upload(&tiling, bytes.clone(), "street").await;
    let b = upload(&whole, bytes, "street").await;
    let epoch2 = std::fs::read(data("scenes/street_b.ply")).unwrap();
    let a2 = upload(&tiling, epoch2.clone(), "street_b").await;
    let b2 = upload(&whole, epoch2, "street_b").await;
    // A third epoch for changeSeries.
    let third = later_epochs(&street(), &crate::common::load_ply("scenes/street_b.ply"));
    let a3 = upload(&tiling, encode_ply(&third[2]), "street_c").await;
    let b3 = upload(&whole, encode_ply(&third[2]), "street_c").await;
    let m3c2 = json!({"method": "m3c2", "normalRadius": 0.5, "cylinderRadius": 0.3, "maxDistance": 1.0, "corePoints": {"everyN": 20}});
    let mut m3c2_reference = m3c2.clone();
    m3c2_reference["mode"] = json!("reference");
    for (kind, params) in [
        ("downsample", json!({"voxelSize": 0.1})),
        (
            "filter",
            json!({"method": "radiusOutlier", "nbPoints": 6, "radius": 0.25}),
        ),
        (
            "filter",
            json!({"method": "statisticalOutlier", "nbNeighbors": 16, "stdRatio": 1.5, "mode": "label"}),
        ),
        ("filter", json!({"method": "smooth", "radius": 0.3})),
        (
            "changeDetection",
            json!({"method": "c2c", "maxDistance": 1.0}),
        ),
        ("changeDetection", m3c2),
        ("changeSeries", json!({"method": "c2c", "maxDistance": 1.0})),
        (
            "changeSeries",
            json!({"method": "c2c", "mode": "reference"}),
        ),
        ("changeSeries", m3c2_reference),
        ("ground", json!({"method": "smrf", "windowMax": 4.0})),
    ] {
        // Change detection compares street_b with street_a; the series runs a, b, then c.
        let inputs = |e: [&Value; 3]| match kind {
            "changeDetection" => json!({"cloud": e[1]["id"], "reference": e[0]["id"]}),
            "changeSeries" => json!({"epochs": [e[0]["id"], e[1]["id"], e[2]["id"]]}),
            _ => json!({"cloud": e[0]["id"]}),
        };
        let ja = run_job(
            &tiling,
            json!({"type": kind, "params": params, "inputs": inputs([&a, &a2, &a3])}),
        )
        .await;
        let jb = run_job(
            &whole,
            json!({"type": kind, "params": params, "inputs": inputs([&b, &b2, &b3])}),
        )
        .await;
        assert_eq!(ja["status"], "succeeded", "{ja}");
        assert_eq!(jb["status"], "succeeded", "{jb}");
        let mut sa = ja["result"]["summary"].clone();
        let sb = jb["result"]["summary"].clone();
        assert!(sa["tiles"].as_u64().unwrap() > 20, "{sa}");
        assert_eq!(sb["tiles"], 1, "{sb}");
        sa["tiles"] = json!(1);
        sa.as_object_mut().unwrap().remove("tilesReused");
        sa.as_object_mut().unwrap().remove("inputPasses");
        assert_eq!(sa, sb);
        let ca = ja["result"]["clouds"][0].as_str().unwrap();
        let cb = jb["result"]["clouds"][0].as_str().unwrap();
        assert_eq!(
            download(&tiling, ca, None).await,
            download(&whole, cb, None).await,
            "{params}"
        );
        let (ma, mb) = (
            get_json(&tiling, &format!("/v1/clouds/{ca}")).await,
            get_json(&whole, &format!("/v1/clouds/{cb}")).await,
        );
        for k in [
            "pointCount",
            "nanCount",
            "bounds",
            "fields",
            "sizeBytes",
            "sha256",
            "format",
        ] {
            assert_eq!(ma[k], mb[k], "{k}");
        }
        // The artifacts (changeSeries' pairs.csv, one row per pair): stored, and the same bytes.
        let arts = |j: &Value| j["result"]["artifacts"].as_array().unwrap().clone();
        let (xa, xb) = (arts(&ja), arts(&jb));
        assert_eq!(xa.len(), xb.len(), "{ja}");
        assert_eq!(xa.len(), usize::from(kind == "changeSeries"), "{ja}");
        for (x, y) in xa.iter().zip(&xb) {
            assert_eq!(x["name"], y["name"]);
            let csv = fetch_artifact(&tiling, x).await;
            assert_eq!(csv, fetch_artifact(&whole, y).await, "{params}");
            assert_eq!(String::from_utf8(csv).unwrap().lines().count(), 3);
        }
    }
    // The scratch directories are gone once the jobs are.
    let tiles = tiling.dir.path().join("tiles");
    let left = std::fs::read_dir(&tiles).map(|d| d.count()).unwrap_or(0);
    assert_eq!(left, 0, "scratch left in {}", tiles.display());
    tiling.stop().await;
    whole.stop().await;
}

/// Over what a job may hold in memory: change detection and changeSeries with `align` (ICP moves
/// whole epochs, so they do not tile) fail with `payload_too_large`; without it they run tiled.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn change_jobs_with_align_over_the_memory_limit_fail_as_too_large() {
    use crate::common::{TestServer, run_job, upload};
    let srv = TestServer::start_with(|c| c.max_job_points = 1000).await;
    let one = upload(&srv, encode_ply(&synthetic_cloud(5000, [0.0; 3])), "one").await;
    let two = upload(
        &srv,
        encode_ply(&synthetic_cloud(4000, [0.0, 0.0, 0.1])),
        "two",
    )
    .await;
    let align = json!({"method": "icp", "maxCorrespondence": 0.5});
    let pair = json!({"cloud": two["id"], "reference": one["id"]});
    let epochs = json!({"epochs": [one["id"], two["id"], one["id"]]});
    for (kind, inputs, params, tiles) in [
        (
            "changeDetection",
            &pair,
            json!({"method": "c2c", "align": align}),
            false,
        ),
        (
            "changeSeries",
            &epochs,
            json!({"method": "c2c", "align": align}),
            false,
        ),
        (
            "changeSeries",
            &epochs,
            json!({"method": "m3c2", "align": align, "normalRadius": 0.2, "cylinderRadius": 0.1,
                "maxDistance": 0.5, "corePoints": {"everyN": 10}}),
            false,
        ),
        ("changeSeries", &epochs, json!({"method": "c2c"}), true),
        (
            "changeSeries",
            &epochs,
            json!({"method": "m3c2", "normalRadius": 0.2, "cylinderRadius": 0.1, "maxDistance": 0.5,
                "corePoints": {"everyN": 10}}),
            true,
        ),
    ] {
        let job = run_job(
            &srv,
            json!({"type": kind, "params": params, "inputs": inputs}),
        )
        .await;
        if tiles {
            assert_eq!(job["status"], "succeeded", "{job}");
            assert!(
                job["result"]["summary"]["tiles"].as_u64().unwrap() > 1,
                "{job}"
            );
            assert_eq!(job["result"]["artifacts"][0]["name"], "pairs.csv", "{job}");
            continue;
        }
        assert_eq!(job["status"], "failed", "{job}");
        assert_eq!(job["error"]["code"], "payload_too_large", "{job}");
        // The message names the first input over the limit.
        let message = job["error"]["message"].as_str().unwrap_or("");
        assert!(
            message.contains("000 points") && message.contains("POINTD_MAX_JOB_POINTS"),
            "{job}"
        );
    }
    srv.stop().await;
}

/// kill -9 in the middle of a tiled job: the restart reuses the tiles already finished
/// (`tilesReused` > 0) and the result equals the untiled one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tiled_job_killed_mid_run_resumes_from_its_finished_tiles() {
    use crate::cli_recovery::{free_port, spawn_server_with, wait_healthy};
    use crate::common::{download, get_json, submit_job, upload, wait_job};
    use std::time::Duration;
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let base = format!("http://127.0.0.1:{port}");
    let env = [("POINTD_TILE_POINTS", "20000")];
    let mut child = spawn_server_with(dir.path(), port, &env);
    wait_healthy(&base).await;
    let cloud = synthetic_cloud(1_500_000, [0.0; 3]);
    let rec = upload(&base, encode_ply(&cloud), "big").await;
    let job = json!({"type": "filter", "inputs": {"cloud": rec["id"]},
        "params": {"method": "statisticalOutlier", "nbNeighbors": 30}});
    let id = submit_job(&base, &job).await;
    // Wait until some tiles are done, then kill.
    let mut killed_at = String::new();
    for _ in 0..6000 {
        let j = get_json(&base, &format!("/v1/jobs/{id}")).await;
        let stage = j["progress"]["stage"].as_str().unwrap_or("").to_string();
        if let Some(rest) = stage.strip_prefix("tile ") {
            let k: usize = rest.split('/').next().unwrap_or("0").parse().unwrap_or(0);
            if k >= 5 {
                killed_at = stage;
                break;
            }
        }
        assert_ne!(
            j["status"], "succeeded",
            "finished before it could be killed; make it bigger"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(!killed_at.is_empty(), "never reached tile 5");
    child.kill().unwrap();
    let _ = child.wait();
    let scratch = dir.path().join("tiles").join(&id);
    assert!(scratch.is_dir(), "the scratch of the killed job survives");
    let mut child = spawn_server_with(dir.path(), port, &env);
    wait_healthy(&base).await;
    let done = wait_job(&base, &id).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let s = &done["result"]["summary"];
    assert!(
        s["tilesReused"].as_u64().unwrap() >= 4,
        "killed at {killed_at}: {s}"
    );
    // The worker removes it right after committing the result, which a waiter may see first.
    for _ in 0..200 {
        if !scratch.exists() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(!scratch.exists(), "scratch removed after success");
    // The result equals the whole-cloud run in this process.
    let out = done["result"]["clouds"][0].as_str().unwrap();
    let got = crate::common::decode_ply(&download(&base, out, None).await);
    let spec = JobSpec::parse("filter", &job["params"]).unwrap();
    let want = spec
        .run(
            LoadedInputs {
                cloud: Some(crate::common::decode_ply(&encode_ply(&cloud))),
                ..Default::default()
            },
            &NoProgress,
        )
        .unwrap();
    assert_eq!(got.positions, want.clouds[0].cloud.positions);
    let _ = child.kill();
    let _ = child.wait();
}

/// `pointd run` tiles a large input file (here: forced by --tile-points) and writes the same bytes
/// as the whole-cloud run; both strategies; a tiled result must be binary PLY.
#[test]
fn pointd_run_tiles_large_files_with_the_same_result() {
    use std::ffi::OsStr;
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("street.laz");
    let cloud = street();
    std::fs::write(&input, {
        let mut b = Vec::new();
        io::encode(Format::Laz, &cloud, &mut b).unwrap();
        b
    })
    .unwrap();
    // Change detection's reference, as PLY: each input keeps its own format.
    let reference = data("scenes/street_b.ply");
    let every = json!({"everyN": 10});
    for (i, job) in [
        voxel(0.1),
        sor(12, 2.0, "remove"),
        ror(5, 0.2, "label"),
        c2c(Some(0.5)),
        m3c2(json!(0.5), 0.3, 1.0, every),
    ]
    .iter()
    .enumerate()
    {
        let job_file = dir.path().join(format!("job{i}.json"));
        std::fs::write(&job_file, job.to_string()).unwrap();
        let run = |out: &str, extra: &[&str]| {
            let out = dir.path().join(out);
            let mut args: Vec<&OsStr> = vec![
                OsStr::new("--job"),
                job_file.as_os_str(),
                OsStr::new("--input"),
                input.as_os_str(),
                OsStr::new("--output"),
                out.as_os_str(),
                OsStr::new("--quiet"),
                OsStr::new("--scratch"),
                dir.path().as_os_str(),
            ];
            if job["type"] == "changeDetection" {
                args.extend([OsStr::new("--reference"), reference.as_os_str()]);
            }
            args.extend(extra.iter().map(OsStr::new));
            let o = crate::common::pointd_run(&args);
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            let summary: Value = serde_json::from_slice(&o.stdout).unwrap();
            (std::fs::read(&out).unwrap(), summary)
        };
        let (whole, s1) = run("whole.ply", &[]);
        assert_eq!(s1["tiles"], 1, "{s1}");
        for strategy in ["spill", "gather"] {
            let (tiled, s2) = run(
                "tiled.ply",
                &[
                    "--tile-points",
                    "700",
                    "--tile-memory",
                    "100000",
                    "--tile-strategy",
                    strategy,
                ],
            );
            assert!(s2["tiles"].as_u64().unwrap() > 20, "{s2}");
            assert_eq!(tiled, whole, "{job} {strategy}");
        }
    }
    // changeSeries over --epoch files (LAZ and PLY): the same result and pairs.csv.
    let third = dir.path().join("street_c.ply");
    let epochs = later_epochs(&cloud, &crate::common::load_ply("scenes/street_b.ply"));
    std::fs::write(&third, encode_ply(&epochs[2])).unwrap();
    let job_file = dir.path().join("series.json");
    std::fs::write(&job_file, series("consecutive", c2c(None)).to_string()).unwrap();
    let run = |out: &str, extra: &[&str]| {
        let out = dir.path().join(out);
        let mut args: Vec<&OsStr> = vec![OsStr::new("--job"), job_file.as_os_str()];
        for e in [&input, &reference, &third] {
            args.extend([OsStr::new("--epoch"), e.as_os_str()]);
        }
        args.extend([
            OsStr::new("--output"),
            out.as_os_str(),
            OsStr::new("--quiet"),
        ]);
        args.extend([OsStr::new("--scratch"), dir.path().as_os_str()]);
        args.extend(extra.iter().map(OsStr::new));
        let o = crate::common::pointd_run(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let summary: Value = serde_json::from_slice(&o.stdout).unwrap();
        let csv = std::fs::read(dir.path().join("pairs.csv")).unwrap();
        std::fs::remove_file(dir.path().join("pairs.csv")).unwrap();
        (std::fs::read(&out).unwrap(), csv, summary)
    };
    let (whole, whole_csv, s1) = run("whole.ply", &[]);
    assert_eq!(s1["tiles"], 1, "{s1}");
    let (tiled, tiled_csv, s2) = run("tiled.ply", &["--tile-points", "700"]);
    assert!(s2["tiles"].as_u64().unwrap() > 20, "{s2}");
    assert!(tiled == whole, "changeSeries: the result files differ");
    assert_eq!(tiled_csv, whole_csv);
    // Only the run's own scratch directory was made, and it is gone.
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with("pointd-run-"))
        .collect();
    assert!(left.is_empty());
    let job_file = dir.path().join("job0.json");
    let out = dir.path().join("tiled.laz");
    let o = crate::common::pointd_run(&[
        OsStr::new("--job"),
        job_file.as_os_str(),
        OsStr::new("--input"),
        input.as_os_str(),
        OsStr::new("--output"),
        out.as_os_str(),
        OsStr::new("--tile-points"),
        OsStr::new("700"),
        OsStr::new("--quiet"),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err: Value = serde_json::from_slice(&o.stderr).unwrap();
    assert_eq!(err["error"]["code"], "invalid_params", "{err}");
}

/// Tiled ground (halo `halo` metres, or the default) against the whole run on `cloud`: the points
/// whose class differs, the tile count and the whole run's cell.
fn ground_differences(
    cloud: &PointCloud,
    tile_points: u64,
    halo: Option<f64>,
) -> (usize, usize, f64) {
    let (bytes, decoded) = encoded(cloud, Format::Ply);
    let spec = JobSpec::parse("ground", &json!({})).unwrap();
    let Some(Rule::Ground { params, .. }) = Rule::of(&spec) else {
        panic!("ground tiles")
    };
    let rule = Rule::Ground { params, halo };
    let whole = spec
        .run(
            LoadedInputs {
                cloud: Some(decoded),
                ..Default::default()
            },
            &NoProgress,
        )
        .unwrap();
    let (_keep, dir) = scratch("ground");
    let src = Bytes {
        bytes,
        format: Format::Ply,
        run: 4096,
        hint: None,
        ranged: Default::default(),
        ranged_points: Default::default(),
    };
    let settings = Settings {
        tile_points,
        dir,
        free_bytes: None,
        gather_points: tile_points.saturating_mul(3),
        strategy: Strategy::Spill,
    };
    let t = tiled::run(&rule, &src, &[], &settings, &NoProgress).unwrap();
    let got = io::decode_seekable(
        Format::Ply,
        std::fs::File::open(&t.path).unwrap(),
        DecodeLimits::default(),
    )
    .unwrap();
    let class = |c: &PointCloud| c.field("classification").unwrap().data.clone();
    let (a, b) = (class(&got), class(&whole.clouds[0].cloud));
    let differ = (0..a.len())
        .filter(|&i| a.get_f64(i) != b.get_f64(i))
        .count();
    (differ, t.tiles, whole.summary["cellSize"].as_f64().unwrap())
}

fn ground_job() -> Value {
    json!({"type": "ground", "params": {}})
}

#[test]
fn tiled_ground_equals_whole_on_the_isprs_samples_in_utm() {
    // The five samples at their UTM coordinates, > 50 tiles each: every strategy and stated-bounds
    // case on samp11 (steep, built-up: the hardest), the class of every point on all five.
    let c = isprs("samp11");
    assert!(same(&c, Format::Ply, ground_job(), (c.len() / 60) as u64, 5000) > 50);
    for name in ["samp12", "samp21", "samp31", "samp51"] {
        let c = isprs(name);
        let (differ, tiles, _) = ground_differences(&c, (c.len() / 60) as u64, None);
        assert!(tiles > 50, "{name}: {tiles} tiles");
        assert_eq!(differ, 0, "{name}: points classified differently");
    }
}

#[test]
fn tiled_ground_needs_its_halo() {
    // The measured rule is not vacuous: windowMax / 4 and windowMax + one cell, less than the
    // default, classify points on tile borders differently.
    let c = isprs("samp11");
    let tp = (c.len() / 60) as u64;
    for halo in [5.0, 21.0] {
        let (differ, _, _) = ground_differences(&c, tp, Some(halo));
        assert!(differ > 0, "halo {halo} m: no difference");
    }
}

#[test]
fn tiled_ground_equals_whole_on_a_street_scene_nan_points_and_duplicates() {
    // About 16 tiles, each strategy once: the halo holds most of this street (the ISPRS test has
    // its > 50 tiles and every case).
    let c = street();
    assert!(same_once(&c, Format::Ply, ground_job(), (c.len() / 16) as u64, 3000) > 12);
    // Non-finite points (class 1), an existing integer `classification` column replaced in place.
    // (Not through LAZ: ground's default halo holds this 10 m cloud whole, so `same`'s check that
    // LAZ gathering reads well under half the cloud per pass cannot hold.)
    let c = nan_cloud();
    assert!(same_once(&c, Format::Ply, ground_job(), 5000, 2000) > 4);
    // A given cell size (no auto pass), and all-duplicate points in one tile.
    same_once(
        &c,
        Format::Ply,
        json!({"type": "ground", "params": {"cellSize": 0.25, "windowMax": 1.5}}),
        2000,
        2000,
    );
    let mut d = PointCloud::from_positions(vec![[1.0, 2.0, 3.0]; 50]);
    d.position_type = ScalarType::F32;
    assert_eq!(same(&d, Format::Ply, ground_job(), 5, 16), 1);
}

fn isprs(name: &str) -> PointCloud {
    crate::common::load_ply(&format!("fixtures/terrain/{name}.ply"))
}

/// The measurement behind ground's halo (docs/large-clouds.md): points whose class differs from
/// the whole run, per halo, with > 50 tiles. A tool, not a check: `--ignored --nocapture`.
#[test]
#[ignore]
fn ground_halo_sweep() {
    let survey = {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("survey.laz");
        pointd::bench::write_survey_laz(&path, 200_000, 7).unwrap();
        io::decode_seekable(
            Format::Laz,
            std::fs::File::open(&path).unwrap(),
            DecodeLimits::default(),
        )
        .unwrap()
    };
    let mut clouds: Vec<(String, PointCloud)> = ["samp11", "samp12", "samp21", "samp31", "samp51"]
        .iter()
        .map(|s| (s.to_string(), isprs(s)))
        .collect();
    clouds.push(("street_a".into(), street()));
    clouds.push(("survey200k".into(), survey));
    if let Ok(only) = std::env::var("CLOUDS") {
        clouds.retain(|(name, _)| only.split(',').any(|o| o == name));
    }
    let factors: Vec<f64> = std::env::var("HALOS")
        .map(|s| s.split(',').map(|v| v.parse().unwrap()).collect())
        .unwrap_or_else(|_| vec![0.0, 0.25, 1.0, 1.5, 2.0, 2.5, 3.0]);
    for (name, c) in &clouds {
        let tp = (c.len() / 60) as u64;
        // Halos in units of windowMax + one cell (the cell from a first run).
        let (_, _, cell) = ground_differences(c, u64::MAX, None);
        for &f in &factors {
            let halo = f * (20.0 + cell);
            let start = std::time::Instant::now();
            let (d, tiles, _) = ground_differences(c, tp, Some(halo));
            println!(
                "{name} n={} cell={cell:.3} tiles={tiles} halo={f}x({:.1} m) differ={d} ({:.1} s)",
                c.len(),
                halo,
                start.elapsed().as_secs_f64()
            );
        }
    }
}

//! tests: algo_ground — SMRF scored on the ISPRS samples, plus edge and property tests.
//!
//! Fixtures: `tests/data/fixtures/terrain/sampNN.ply`, made by `convert.py` next to them from
//! `tests/data/pcd/terrain/*.pcd` (binary little-endian, `double x y z`, `uchar ground`).
//! Run `cargo test --test it algo_ground -- --nocapture` to see the score table.
//! `SMRF_PARAMS='{"slope":0.2}' cargo test --release --test it algo_ground_score_params -- \
//! --ignored --nocapture` scores other parameters (e.g. on held-out samples dropped in the
//! fixture folder as extra `*.ply` files).

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a failed fixture read should panic

use std::time::Instant;

use pointd::algo::ground::{GroundResult, SmrfParams, smrf};
use pointd::algo::{AlgoError, FlagProgress, NoProgress};
use pointd::bench::ground_suite::{self, KINDS, score};

use crate::common::data;

const SAMPLES: [&str; 5] = ["samp11", "samp12", "samp21", "samp31", "samp51"];

/// Mean total error over the five samples with default parameters: measured 2.99% (2.998% before the
/// refinement's neighbours were chosen canonically; issue #3: ≤ 3.0%).
const MEAN_TOTAL_BOUND: f64 = 0.030;
/// No single sample may be worse than this (samp11, steep and built-up, is the hardest: 8.3%).
const SAMPLE_TOTAL_BOUND: f64 = 0.09;
/// Mean total error and kappa on the CI synthetic suite ([`CI_SUITE`]).
const SUITE_TOTAL_BOUND: f64 = 0.07; // measured 6.76% (defaults, 2026-12-17; unchanged 2026-12-18)
const SUITE_KAPPA_BOUND: f64 = 0.75; // measured 0.765

struct Sample {
    name: String,
    positions: Vec<[f64; 3]>,
    reference: Vec<bool>,
}

/// Reads the fixed fixture layout: ascii header, then 25-byte records (3 × f64 LE + u8).
fn read_fixture(path: &std::path::Path) -> (Vec<[f64; 3]>, Vec<bool>) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let marker = b"end_header\n";
    let end = bytes
        .windows(marker.len())
        .position(|w| w == marker)
        .expect("no end_header")
        + marker.len();
    let header = std::str::from_utf8(&bytes[..end]).expect("header not ascii");
    assert!(
        header.contains("format binary_little_endian 1.0"),
        "{header}"
    );
    let expected_props =
        "property double x\nproperty double y\nproperty double z\nproperty uchar ground\n";
    assert!(
        header.contains(expected_props),
        "unexpected layout: {header}"
    );
    let n: usize = header
        .lines()
        .find_map(|l| l.strip_prefix("element vertex "))
        .expect("no vertex element")
        .trim()
        .parse()
        .expect("bad vertex count");
    let body = &bytes[end..];
    assert_eq!(body.len(), n * 25, "{}: body size", path.display());
    let f = |b: &[u8]| f64::from_le_bytes(b.try_into().expect("8 bytes"));
    let mut pos = Vec::with_capacity(n);
    let mut gnd = Vec::with_capacity(n);
    for r in body.chunks_exact(25) {
        pos.push([f(&r[0..8]), f(&r[8..16]), f(&r[16..24])]);
        gnd.push(r[24] == 1);
    }
    (pos, gnd)
}

fn load(name: &str) -> Sample {
    let (positions, reference) = read_fixture(&data(&format!("fixtures/terrain/{name}.ply")));
    Sample {
        name: name.to_string(),
        positions,
        reference,
    }
}

fn score_all(params: &SmrfParams, names: &[String]) -> f64 {
    println!("SMRF {params:?}");
    println!(
        "{:<8} {:>7} {:>6} {:>8} {:>8} {:>8} {:>7} {:>8}",
        "sample", "points", "cell", "total%", "typeI%", "typeII%", "kappa", "ms"
    );
    let mut sum = 0.0;
    let mut ms_sum = 0.0;
    for name in names {
        let s = load(name);
        let t = Instant::now();
        let res = smrf(&s.positions, params, &NoProgress).expect("smrf");
        let ms = t.elapsed().as_secs_f64() * 1e3;
        ms_sum += ms;
        let sc = score(&s.reference, &res.ground);
        if let Ok(dir) = std::env::var("SMRF_DUMP") {
            // One byte per point (1 = ground), for looking at where the errors are.
            let bytes: Vec<u8> = res.ground.iter().map(|&g| g as u8).collect();
            std::fs::write(
                std::path::Path::new(&dir).join(format!("{name}.pred")),
                bytes,
            )
            .expect("dump");
        }
        println!(
            "{:<8} {:>7} {:>6.2} {:>8.2} {:>8.2} {:>8.2} {:>7.3} {:>8.1}",
            s.name,
            s.positions.len(),
            res.cell_size,
            100.0 * sc.total,
            100.0 * sc.type1,
            100.0 * sc.type2,
            sc.kappa,
            ms
        );
        assert!(
            sc.total <= SAMPLE_TOTAL_BOUND,
            "{}: total error {:.4}",
            s.name,
            sc.total
        );
        sum += sc.total;
    }
    let mean = sum / names.len() as f64;
    println!(
        "mean total error {:.2}%  ({:.0} ms for all)",
        100.0 * mean,
        ms_sum
    );
    mean
}

#[test]
fn algo_ground_isprs_default_params() {
    let names: Vec<String> = SAMPLES.iter().map(|s| s.to_string()).collect();
    let mean = score_all(&SmrfParams::default(), &names);
    assert!(
        mean <= MEAN_TOTAL_BOUND,
        "mean total error {mean:.4} > {MEAN_TOTAL_BOUND}"
    );
}

/// Scores the parameters in `SMRF_PARAMS` (camelCase JSON; missing fields = defaults) on every
/// `*.ply` fixture in the terrain folder. A tool, not a check: ignored by default.
#[test]
#[ignore]
fn algo_ground_score_params() {
    let params: SmrfParams = match std::env::var("SMRF_PARAMS") {
        Ok(s) => serde_json::from_str(&s).expect("SMRF_PARAMS is not SmrfParams JSON"),
        Err(_) => SmrfParams::default(),
    };
    let mut names: Vec<String> = std::fs::read_dir(data("fixtures/terrain"))
        .expect("fixture dir")
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            e.file_name()
                .to_str()?
                .strip_suffix(".ply")
                .map(str::to_string)
        })
        .collect();
    names.sort();
    score_all(&params, &names);
}

#[test]
fn algo_ground_params_json_and_validation() {
    let p: SmrfParams = serde_json::from_str(r#"{"cellSize": 2.0, "windowMax": 10}"#).unwrap();
    assert_eq!(p.cell_size, Some(2.0));
    assert_eq!(p.window_max, 10.0);
    assert_eq!(p.slope, SmrfParams::default().slope);
    let p: SmrfParams = serde_json::from_str("{}").unwrap();
    assert_eq!(p, SmrfParams::default());
    let pts = vec![[0.0, 0.0, 0.0]; 3];
    for bad in [
        SmrfParams {
            cell_size: Some(-1.0),
            ..Default::default()
        },
        SmrfParams {
            cell_size: Some(f64::NAN),
            ..Default::default()
        },
        SmrfParams {
            slope: -0.1,
            ..Default::default()
        },
        SmrfParams {
            window_max: 0.0,
            ..Default::default()
        },
        SmrfParams {
            elevation_threshold: f64::INFINITY,
            ..Default::default()
        },
        SmrfParams {
            elevation_scaler: -1.0,
            ..Default::default()
        },
    ] {
        assert!(
            matches!(
                smrf(&pts, &bad, &NoProgress),
                Err(AlgoError::InvalidParam { .. })
            ),
            "{bad:?}"
        );
    }
}

#[test]
fn algo_ground_empty_one_and_nan() {
    let r = smrf(&[], &SmrfParams::default(), &NoProgress).unwrap();
    assert!(r.ground.is_empty());
    assert_eq!(r.ground_points, 0);

    let r = smrf(
        &[[5.1e5, 5.4e6, 300.0]],
        &SmrfParams::default(),
        &NoProgress,
    )
    .unwrap();
    assert_eq!(r.ground, vec![true]);

    let nan = [f64::NAN, 0.0, 0.0];
    let inf = [0.0, f64::INFINITY, 0.0];
    let ninf = [0.0, 0.0, f64::NEG_INFINITY];
    let r = smrf(&[nan, inf, ninf, nan], &SmrfParams::default(), &NoProgress).unwrap();
    assert_eq!(r.ground, vec![false; 4]);
    assert_eq!(r.non_finite_points, 4);

    // Non-finite points mixed into a plane: they are never ground, the rest still are.
    let mut pts = plane(30, 30, 1.0, 0.0);
    pts.insert(7, nan);
    pts.push(inf);
    let r = smrf(&pts, &SmrfParams::default(), &NoProgress).unwrap();
    assert!(!r.ground[7] && !r.ground[pts.len() - 1]);
    assert_eq!(r.ground_points, pts.len() - 2);
}

#[test]
fn algo_ground_degenerate_footprints() {
    // Identical points, a line, a vertical stack: no panic; the lowest point is ground.
    let same = vec![[1.0, 2.0, 3.0]; 100];
    assert_eq!(
        smrf(&same, &SmrfParams::default(), &NoProgress)
            .unwrap()
            .ground_points,
        100
    );
    let line: Vec<[f64; 3]> = (0..200).map(|i| [i as f64 * 0.5, 0.0, 0.0]).collect();
    assert_eq!(
        smrf(&line, &SmrfParams::default(), &NoProgress)
            .unwrap()
            .ground_points,
        200
    );
    let stack: Vec<[f64; 3]> = (0..10).map(|i| [0.0, 0.0, i as f64]).collect();
    let r = smrf(&stack, &SmrfParams::default(), &NoProgress).unwrap();
    assert!(r.ground[0] && !r.ground[9]);
}

#[test]
fn algo_ground_huge_grid_is_an_error_not_oom() {
    let pts = [[0.0, 0.0, 0.0], [1e6, 1e6, 0.0]];
    let p = SmrfParams {
        cell_size: Some(0.01),
        ..Default::default()
    };
    assert!(matches!(
        smrf(&pts, &p, &NoProgress),
        Err(AlgoError::InvalidInput(_))
    ));
    // Auto cell size adapts to the extent instead.
    assert!(smrf(&pts, &SmrfParams::default(), &NoProgress).is_ok());
    // Auto also copes with a dense patch plus a far outlier, and with a thin strip.
    let mut patch: Vec<[f64; 3]> = (0..40_000)
        .map(|i| [(i % 200) as f64 * 0.005, (i / 200) as f64 * 0.005, 0.0])
        .collect();
    patch.push([1e5, 1e5, 0.0]);
    let r = smrf(&patch, &SmrfParams::default(), &NoProgress).unwrap();
    assert!(
        r.grid_width * r.grid_height <= 16 * patch.len() + 4096,
        "{}",
        summary(&r)
    );
    let strip: Vec<[f64; 3]> = (0..1000)
        .map(|i| [i as f64, (i % 3) as f64 * 1e-9, 0.0])
        .collect();
    let r = smrf(&strip, &SmrfParams::default(), &NoProgress).unwrap();
    assert_eq!(r.ground_points, 1000, "{}", summary(&r));
}

#[test]
fn algo_ground_cancel() {
    let pts = plane(50, 50, 1.0, 0.1);
    let p = FlagProgress::default();
    p.0.store(true, std::sync::atomic::Ordering::Relaxed);
    assert_eq!(
        smrf(&pts, &SmrfParams::default(), &p),
        Err(AlgoError::Canceled)
    );
}

/// A jittered grid of points on z = slope·x, spacing `step`, at UTM-like coordinates.
fn plane(nx: usize, ny: usize, step: f64, slope: f64) -> Vec<[f64; 3]> {
    let mut v = Vec::new();
    for j in 0..ny {
        for i in 0..nx {
            // Deterministic sub-cell jitter so cells are not perfectly aligned.
            let jx = ((i * 7 + j * 13) % 10) as f64 * 0.03 * step;
            let jy = ((i * 11 + j * 3) % 10) as f64 * 0.03 * step;
            let x = i as f64 * step + jx;
            v.push([
                512_000.0 + x,
                5_403_000.0 + j as f64 * step + jy,
                300.0 + slope * x,
            ]);
        }
    }
    v
}

#[test]
fn algo_ground_flat_and_sloped_planes_are_all_ground() {
    for slope in [0.0, 0.1] {
        let pts = plane(80, 60, 1.0, slope);
        let r = smrf(&pts, &SmrfParams::default(), &NoProgress).unwrap();
        assert_eq!(
            r.ground_points,
            pts.len(),
            "slope {slope}: {r:?}",
            r = summary(&r)
        );
    }
}

fn summary(r: &GroundResult) -> String {
    format!(
        "ground {} cell {} grid {}x{} objects {} low {}",
        r.ground_points, r.cell_size, r.grid_width, r.grid_height, r.object_cells, r.low_cells
    )
}

#[test]
fn algo_ground_plane_with_boxes() {
    // Ground plane at 0.5 m spacing plus three boxes (roofs sampled as densely), up to 20 m wide.
    let step = 0.5;
    let mut pts = plane(160, 120, step, 0.0);
    let n_ground = pts.len();
    let boxes = [
        (10.0, 10.0, 8.0, 6.0, 4.0),
        (40.0, 20.0, 20.0, 20.0, 10.0),
        (60.0, 45.0, 3.0, 3.0, 2.5),
    ];
    for &(x0, y0, w, h, top) in &boxes {
        let (nx, ny) = ((w / step) as usize, (h / step) as usize);
        for j in 0..=ny {
            for i in 0..=nx {
                let (x, y) = (x0 + i as f64 * step, y0 + j as f64 * step);
                pts.push([512_000.0 + x, 5_403_000.0 + y, 300.0 + top]);
            }
        }
    }
    let r = smrf(&pts, &SmrfParams::default(), &NoProgress).unwrap();
    let roofs_ground = r.ground[n_ground..].iter().filter(|&&g| g).count();
    assert_eq!(roofs_ground, 0, "{}", summary(&r));
    // Ground points hidden under a box are in the cloud too (they are the minimum there), so
    // all the plane is ground except maybe a few at the box walls.
    let plane_missed = r.ground[..n_ground].iter().filter(|&&g| !g).count();
    assert!(
        plane_missed * 200 < n_ground,
        "{plane_missed} of {n_ground} plane points missed; {}",
        summary(&r)
    );
}

#[test]
fn algo_ground_utm_offset_invariance() {
    let s = load("samp11");
    let origin = [512_000.0, 5_403_000.0, 0.0];
    let shifted: Vec<[f64; 3]> = s
        .positions
        .iter()
        .map(|p| [p[0] - origin[0], p[1] - origin[1], p[2] - origin[2]])
        .collect();
    let a = smrf(&s.positions, &SmrfParams::default(), &NoProgress).unwrap();
    let b = smrf(&shifted, &SmrfParams::default(), &NoProgress).unwrap();
    assert_eq!(a.cell_size, b.cell_size);
    let differ = a
        .ground
        .iter()
        .zip(&b.ground)
        .filter(|(x, y)| x != y)
        .count();
    assert_eq!(
        differ, 0,
        "{differ} points classified differently after the shift"
    );
}

#[test]
fn algo_ground_permutation_invariance() {
    // The grid minimum and the per-point test do not depend on point order.
    let s = load("samp21");
    let n = s.positions.len();
    let perm: Vec<usize> = (0..n).map(|i| (i * 7919) % n).collect();
    assert_ne!(
        n % 7919,
        0,
        "7919 must be coprime to n for this to be a permutation"
    );
    let permuted: Vec<[f64; 3]> = perm.iter().map(|&i| s.positions[i]).collect();
    let a = smrf(&s.positions, &SmrfParams::default(), &NoProgress).unwrap();
    let b = smrf(&permuted, &SmrfParams::default(), &NoProgress).unwrap();
    for (k, &i) in perm.iter().enumerate() {
        assert_eq!(a.ground[i], b.ground[k]);
    }
}

#[test]
fn algo_ground_embankment_narrower_than_the_window_stays_ground() {
    // A 2 m embankment with a 10 m crown and 1:2 flanks on flat ground, plus a 10 m box
    // building 4 m high. The openings cut the crown (it is narrower than the 40 m disk), and
    // the provisional DTM spans it about a metre low; the second DTM, built from the ground
    // points step 5 still accepts on it, recovers the crown (measured: 1.8% of the ground
    // missed, 10% without the second DTM) while the roof stays off the ground.
    let step = 0.5;
    let (height, crown, flank) = (2.0, 10.0, 0.5);
    let mut pts = Vec::new();
    for j in 0..160usize {
        for i in 0..160usize {
            let x = i as f64 * step + ((i * 7 + j * 13) % 10) as f64 * 0.03 * step;
            let y = j as f64 * step + ((i * 11 + j * 3) % 10) as f64 * 0.03 * step;
            let d = (x - 40.0).abs();
            let z = if d <= crown / 2.0 {
                height
            } else {
                (height - (d - crown / 2.0) * flank).max(0.0)
            };
            pts.push([512_000.0 + x, 5_403_000.0 + y, 300.0 + z]);
        }
    }
    let n_ground = pts.len();
    for j in 0..=20 {
        for i in 0..=20 {
            let (x, y) = (10.0 + i as f64 * step, 10.0 + j as f64 * step);
            pts.push([512_000.0 + x, 5_403_000.0 + y, 304.0]);
        }
    }
    let r = smrf(&pts, &SmrfParams::default(), &NoProgress).unwrap();
    let missed = r.ground[..n_ground].iter().filter(|&&g| !g).count();
    assert!(
        missed * 100 < 3 * n_ground,
        "{missed} of {n_ground} ground points missed; {}",
        summary(&r)
    );
    let roof_ground = r.ground[n_ground..].iter().filter(|&&g| g).count();
    assert_eq!(roof_ground, 0, "{}", summary(&r));
}

/// Per-tile scores of `params` on tiles `0..count` of the suite with `seed` (edge `size` m).
fn suite_scores(
    params: &[SmrfParams],
    count: usize,
    seed: u64,
    size: f64,
    verbose: bool,
) -> Vec<Vec<(ground_suite::Kind, ground_suite::Score)>> {
    let mut out = vec![Vec::new(); params.len()];
    for i in 0..count {
        let (kind, s) = ground_suite::tile_spec(i, seed);
        let t = ground_suite::tile(kind, s, size);
        for (k, p) in params.iter().enumerate() {
            let r = smrf(&t.positions, p, &NoProgress).expect("smrf");
            let sc = score(&t.ground, &r.ground);
            if verbose {
                println!(
                    "tile {i:>4} {:<10} {:>7} pts {:>5.1}/m² set {k}: total {:>6.2}% I {:>6.2}% II {:>6.2}% kappa {:.3}",
                    kind.name(),
                    t.positions.len(),
                    t.density,
                    100.0 * sc.total,
                    100.0 * sc.type1,
                    100.0 * sc.type2,
                    sc.kappa
                );
            }
            out[k].push((kind, sc));
        }
    }
    out
}

/// Mean total error and mean kappa of a list of tile scores, overall and per kind (printed).
fn suite_summary(label: &str, scores: &[(ground_suite::Kind, ground_suite::Score)]) -> (f64, f64) {
    let mean = |f: &dyn Fn(&ground_suite::Score) -> f64, kind: Option<ground_suite::Kind>| {
        let v: Vec<f64> = scores
            .iter()
            .filter(|(k, _)| kind.is_none_or(|w| w == *k))
            .map(|(_, s)| f(s))
            .collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    };
    let mut line = format!("{label}:");
    for k in KINDS {
        line += &format!(
            " {} {:.2}%/{:.3}",
            k.name(),
            100.0 * mean(&|s| s.total, Some(k)),
            mean(&|s| s.kappa, Some(k))
        );
    }
    let (t, kap) = (mean(&|s| s.total, None), mean(&|s| s.kappa, None));
    println!(
        "{line} | mean total {:.3}% typeI {:.2}% typeII {:.2}% kappa {:.4}",
        100.0 * t,
        100.0 * mean(&|s| s.type1, None),
        100.0 * mean(&|s| s.type2, None),
        kap
    );
    (t, kap)
}

/// Seed and size of the CI suite: 12 tiles (two of each kind), 96 m.
const CI_SUITE: (usize, u64, f64) = (12, 20261217, 96.0);

#[test]
fn algo_ground_synthetic_suite_default_params() {
    let (count, seed, size) = CI_SUITE;
    let scores = suite_scores(&[SmrfParams::default()], count, seed, size, true);
    let (total, kappa) = suite_summary("defaults", &scores[0]);
    assert!(total <= SUITE_TOTAL_BOUND, "suite mean total {total:.4}");
    assert!(kappa >= SUITE_KAPPA_BOUND, "suite mean kappa {kappa:.4}");
}

/// The tuning suite: `SUITE_TILES` (240) tiles of `SUITE_SIZE` (128) m with `SUITE_SEED` (1),
/// scored with every parameter set of `SMRF_PARAMS` (a JSON object or array; default: the
/// defaults). A tool, not a check: run it in release.
#[test]
#[ignore]
fn algo_ground_synthetic_suite_score_params() {
    let env = |k: &str, d: &str| std::env::var(k).unwrap_or_else(|_| d.to_string());
    let count: usize = env("SUITE_TILES", "240").parse().unwrap();
    let size: f64 = env("SUITE_SIZE", "128").parse().unwrap();
    let seed: u64 = env("SUITE_SEED", "1").parse().unwrap();
    let raw = env("SMRF_PARAMS", "{}");
    let params: Vec<SmrfParams> = if raw.trim_start().starts_with('[') {
        serde_json::from_str(&raw).unwrap()
    } else {
        vec![serde_json::from_str(&raw).unwrap()]
    };
    let verbose = std::env::var("SUITE_VERBOSE").is_ok();
    let scores = suite_scores(&params, count, seed, size, verbose);
    for (p, s) in params.iter().zip(&scores) {
        suite_summary(&format!("{p:?}"), s);
    }
}

/// Times `smrf` on the `pointd bench` street scene (`GROUND_TIME_POINTS`, default 1M) with the
/// defaults and with the pre-suite defaults (issue #3's parameters and constants, none of the new
/// mechanisms), `GROUND_TIME_REPEAT` (3) runs each, interleaved so that load from other processes
/// hits both alike. A tool for the 1.5× speed budget; prints every run and the median, asserts
/// nothing.
#[test]
#[ignore]
fn algo_ground_time_against_previous_tuning() {
    let env = |k: &str, d: &str| std::env::var(k).unwrap_or_else(|_| d.to_string());
    let n: usize = env("GROUND_TIME_POINTS", "1000000").parse().unwrap();
    let repeat: usize = env("GROUND_TIME_REPEAT", "3").parse().unwrap();
    let cloud = pointd::bench::lidar_cloud(n, 42);
    let sets = [
        ("previous", SmrfParams::previous()),
        ("defaults", SmrfParams::default()),
    ];
    let mut times = vec![Vec::new(); sets.len()];
    for _ in 0..repeat.max(1) {
        for ((_, p), t) in sets.iter().zip(&mut times) {
            let start = Instant::now();
            let r = smrf(&cloud.positions, p, &NoProgress).unwrap();
            t.push(start.elapsed().as_secs_f64());
            std::hint::black_box(r);
        }
    }
    for ((label, _), t) in sets.iter().zip(&mut times) {
        t.sort_by(f64::total_cmp);
        println!(
            "{label}: {n} points, median of {} runs {:.3} s (runs {t:.3?})",
            t.len(),
            t[t.len() / 2]
        );
    }
}

/// The tuning tool (`bench::ground_tune`). `TUNE_SPLIT` = `tune` (default) or `holdout`;
/// `TUNE_SETS` = a JSON array of parameter sets to score, or `TUNE_SEARCH` = `{"start": {..},
/// "axes": [["slope", [0.1, 0.2]], ["tuning.refineThreshold", [0.3, 0.5]]], "rounds": 2}` for a
/// coordinate descent. Tiles are cached in `TUNE_CACHE` (default: none). Run in release:
/// `cargo test --release --test it algo_ground_tune -- --ignored --nocapture`.
#[test]
#[ignore]
fn algo_ground_tune() {
    use pointd::bench::ground_tune as tune;
    let env = |k: &str| std::env::var(k).ok();
    let split = match env("TUNE_SPLIT").as_deref() {
        Some("holdout") => tune::holdout_split(),
        _ => tune::tuning_split(),
    };
    let cache = env("TUNE_CACHE").map(std::path::PathBuf::from);
    let t = Instant::now();
    let tiles = tune::tiles(&split, cache.as_deref());
    let points: usize = tiles.iter().map(|t| t.positions.len()).sum();
    println!(
        "{split:?}: {} tiles, {points} points, {:.1} s",
        tiles.len(),
        t.elapsed().as_secs_f64()
    );
    if let Some(tol) = env("TUNE_NEAR") {
        let tol: f64 = tol.parse().unwrap();
        for (k, (near, objects)) in KINDS.iter().zip(tune::near_ground_objects(&tiles, tol)) {
            println!(
                "{:<10} {near} of {objects} object points within {tol} m of the reference ground",
                k.name()
            );
        }
    }
    if let Some(search) = env("TUNE_SEARCH") {
        let v: serde_json::Value = serde_json::from_str(&search).unwrap();
        let axes: Vec<(String, Vec<serde_json::Value>)> =
            serde_json::from_value(v["axes"].clone()).unwrap();
        let rounds = v["rounds"].as_u64().unwrap_or(2) as usize;
        let start = v.get("start").cloned().unwrap_or(serde_json::json!({}));
        let (best, s) =
            tune::coordinate_descent(&tiles, start, &axes, rounds, &mut |l| println!("{l}"))
                .unwrap();
        println!("BEST {best}: {}", s.line());
        return;
    }
    let sets: Vec<serde_json::Value> =
        serde_json::from_str(&env("TUNE_SETS").unwrap_or_else(|| "[{}]".to_string())).unwrap();
    for v in &sets {
        let t = Instant::now();
        let p = tune::params_from(v).unwrap();
        let s = tune::summarise(&tune::scores(&tiles, &p));
        println!("{v}: {} ({:.1} s)", s.line(), t.elapsed().as_secs_f64());
        if env("TUNE_FAMILIES").is_some() {
            for (k, f) in KINDS.iter().zip(&s.families) {
                println!(
                    "  {:<10} total {:.2}% I {:.2}% II {:.2}% k {:.3}",
                    k.name(),
                    100.0 * f.total,
                    100.0 * f.type1,
                    100.0 * f.type2,
                    f.kappa
                );
            }
        }
    }
}

/// Jittered 0.5 m samples of `z(x, y)` over `w` × `h` m, at UTM-like coordinates.
fn heightfield(w: f64, h: f64, z: impl Fn(f64, f64) -> Option<f64>) -> Vec<[f64; 3]> {
    let step = 0.5;
    let mut v = Vec::new();
    for j in 0..(h / step) as usize {
        for i in 0..(w / step) as usize {
            let x = i as f64 * step + ((i * 7 + j * 13) % 10) as f64 * 0.03 * step;
            let y = j as f64 * step + ((i * 11 + j * 3) % 10) as f64 * 0.03 * step;
            if let Some(z) = z(x, y) {
                v.push([512_000.0 + x, 5_403_000.0 + y, 300.0 + z]);
            }
        }
    }
    v
}

/// A road embankment 4 m high with 1:2.5 flanks and a 12 m crown, across an 100 m tile, and a
/// 24 m bridge deck in it over an underpass (the deck's points replace the crown's; no returns
/// under the deck, as in last-pulse data).
fn embankment_with_deck() -> (Vec<[f64; 3]>, Vec<bool>) {
    let crown = |x: f64| {
        let d = (x - 50.0).abs();
        if d <= 6.0 {
            4.0
        } else {
            (4.0 - (d - 6.0) * 0.4).max(0.0)
        }
    };
    let on_deck = |x: f64, y: f64| (x - 50.0).abs() <= 6.0 && (y - 50.0).abs() <= 12.0;
    let under = |x: f64, y: f64| (x - 50.0).abs() <= 16.0 && (y - 50.0).abs() <= 12.0;
    let mut pts = Vec::new();
    let mut ground = Vec::new();
    for p in heightfield(100.0, 100.0, |x, y| {
        if under(x, y) && !on_deck(x, y) {
            Some(0.0) // the underpass road beside the deck
        } else if on_deck(x, y) {
            None
        } else {
            Some(crown(x))
        }
    }) {
        pts.push(p);
        ground.push(true);
    }
    for p in heightfield(100.0, 100.0, |x, y| on_deck(x, y).then_some(4.15)) {
        pts.push(p);
        ground.push(false);
    }
    (pts, ground)
}

#[test]
fn algo_ground_grow_recovers_the_crown_and_plateaus_keep_the_deck_off() {
    use pointd::algo::ground::Tuning;
    let (pts, truth) = embankment_with_deck();
    let with = |grow: f64, plateau: f64| SmrfParams {
        tuning: Tuning {
            grow_slope: grow,
            plateau_drop: plateau,
            ..Tuning::default()
        },
        ..SmrfParams::default()
    };
    let count = |p: &SmrfParams| {
        let r = smrf(&pts, p, &NoProgress).unwrap();
        let crown_missed = (0..pts.len())
            .filter(|&i| truth[i] && pts[i][2] > 303.5 && !r.ground[i])
            .count();
        let deck_ground = (0..pts.len()).filter(|&i| !truth[i] && r.ground[i]).count();
        (crown_missed, deck_ground)
    };
    let crown = (0..pts.len())
        .filter(|&i| truth[i] && pts[i][2] > 303.5)
        .count();
    let deck = truth.iter().filter(|g| !**g).count();
    let (off_missed, _) = count(&with(0.0, 0.0));
    let (grow_missed, grow_deck) = count(&with(0.7, 0.0));
    let (both_missed, both_deck) = count(&with(0.7, 1.5));
    println!(
        "crown {crown}, deck {deck}: no growth misses {off_missed} crown points; growth misses \
         {grow_missed}, accepts {grow_deck} deck points; with plateaus {both_missed} / {both_deck}"
    );
    // Measured: without growth 3123 of 4405 crown points are missed; growth misses none but
    // walks onto the whole deck (1160 of 1160); the plateau test (deck edges above the underpass
    // on both sides) takes about two thirds of the deck off again (373 left ground), the crown
    // staying ground.
    assert!(
        grow_missed * 4 < off_missed.max(1),
        "{grow_missed} vs {off_missed}"
    );
    assert!(grow_missed * 20 < crown, "{grow_missed} of {crown}");
    assert!(both_missed * 20 < crown, "{both_missed} of {crown}");
    assert!(
        both_deck * 5 < deck * 2 && both_deck < grow_deck,
        "{both_deck} of {deck} deck points ground"
    );
}

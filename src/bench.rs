//! The benchmark harness behind `pointd bench`: named cases timed on generated clouds, as a table.
//! May use every library module; nothing but the CLI uses it.
//!
//! A case is a name, a group (for `--only`) and a `prepare` function that gets the generated
//! cloud and returns the closure to time, so a new operation is one more entry in `CASES`.

use std::cell::OnceCell;
use std::hint::black_box;
use std::io::Write;
use std::time::Instant;

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

use crate::cloud::{Field, FieldData, PointCloud, ScalarType};
use crate::io::ply::{self, Encoding};
use crate::io::{DecodeLimits, Format};

#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// Generated cloud sizes, e.g. `100k,1m,10m`.
    #[arg(long, value_delimiter = ',', default_value = "1m,10m", value_parser = parse_size)]
    pub sizes: Vec<usize>,
    /// Run only the cases whose name or group contains one of these words (e.g. `ply`, `ply-read`).
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Runs per case; the best is reported.
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
    /// Seed of the generated clouds.
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Also write each generated input (`lidar_N.ply`) and the results (`pointd.json`) here, for
    /// `benches/compare_open3d.py`.
    #[arg(long)]
    pub out_dir: Option<std::path::PathBuf>,
    /// Instead of timing, write a survey-like LAZ of the first `--sizes` points to this path,
    /// streaming (no cloud in memory), for the large-upload measurements (`benches/ingest_rss.sh`).
    #[arg(long)]
    pub write_laz: Option<std::path::PathBuf>,
    /// The scene `--write-laz` writes: `airborne` (a strip, 80 points/m²) or `street` (a
    /// mobile-mapping run: road, curbs, facades and poles, thousands of points/m²).
    #[arg(long, default_value = "airborne")]
    pub scene: String,
}

impl Default for BenchArgs {
    fn default() -> Self {
        BenchArgs {
            sizes: vec![1_000_000, 10_000_000],
            only: Vec::new(),
            repeat: 3,
            seed: 42,
            out_dir: None,
            write_laz: None,
            scene: "airborne".into(),
        }
    }
}

/// Parses `100k`, `1m`, `2.5M`, `10000`.
pub fn parse_size(s: &str) -> Result<usize, String> {
    let t = s.trim().to_ascii_lowercase();
    let (num, mult) = match t.as_bytes().last() {
        Some(b'k') => (&t[..t.len() - 1], 1e3),
        Some(b'm') => (&t[..t.len() - 1], 1e6),
        Some(b'g') => (&t[..t.len() - 1], 1e9),
        _ => (t.as_str(), 1.0),
    };
    let n: f64 = num
        .parse()
        .map_err(|_| format!("bad size '{s}': use e.g. 100k, 1m, 10m"))?;
    if !(n.is_finite() && n > 0.0) {
        return Err(format!("bad size '{s}': must be positive"));
    }
    Ok((n * mult).round() as usize)
}

#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error("no benchmark case matches --only {0:?}")]
    NoCase(Vec<String>),
    #[error("case {case} failed: {message}")]
    Case { case: &'static str, message: String },
    #[error("i/o error: {0}")]
    Io(#[from] std::io::Error),
}

/// One line of the result table.
#[derive(Debug, Clone)]
pub struct Row {
    pub operation: &'static str,
    pub input: String,
    pub points: usize,
    /// Best of the runs.
    pub seconds: f64,
    /// Bytes processed per run, for MB/s (parsers and writers).
    pub bytes: Option<u64>,
}

impl Row {
    pub fn points_per_second(&self) -> f64 {
        self.points as f64 / self.seconds
    }

    pub fn mb_per_second(&self) -> Option<f64> {
        self.bytes.map(|b| b as f64 / 1e6 / self.seconds)
    }
}

/// The generated input of one size, with its encodings made on first use and shared by cases.
pub struct Fixture {
    pub cloud: PointCloud,
    ply_le: OnceCell<Vec<u8>>,
    ply_ascii: OnceCell<Vec<u8>>,
}

impl Fixture {
    pub fn new(points: usize, seed: u64) -> Fixture {
        Fixture {
            cloud: lidar_cloud(points, seed),
            ply_le: OnceCell::new(),
            ply_ascii: OnceCell::new(),
        }
    }

    pub fn ply(&self, encoding: Encoding) -> Result<&[u8], String> {
        let cell = match encoding {
            Encoding::Ascii => &self.ply_ascii,
            _ => &self.ply_le,
        };
        if let Some(b) = cell.get() {
            return Ok(b);
        }
        let mut out = Vec::new();
        ply::write(&self.cloud, encoding, &mut out).map_err(|e| e.to_string())?;
        Ok(cell.get_or_init(|| out))
    }
}

/// What a case's `prepare` returns: a description of the input and the closure to time.
pub struct Prepared<'a> {
    pub input: String,
    pub bytes: Option<u64>,
    pub run: Box<dyn FnMut() -> Result<(), String> + 'a>,
}

pub struct Case {
    pub name: &'static str,
    pub group: &'static str,
    pub prepare: for<'a> fn(&'a Fixture) -> Result<Prepared<'a>, String>,
}

/// A `CASES` entry.
const fn case(
    name: &'static str,
    group: &'static str,
    prepare: for<'a> fn(&'a Fixture) -> Result<Prepared<'a>, String>,
) -> Case {
    Case {
        name,
        group,
        prepare,
    }
}

pub mod ground_suite;
pub mod ground_tune;
mod raycast;

/// Every benchmark, in the order they run.
pub const CASES: &[Case] = &[
    case("ply-read-binary", "ply", |f| {
        ply_read(f, Encoding::BinaryLittleEndian)
    }),
    case("ply-read-ascii", "ply", |f| ply_read(f, Encoding::Ascii)),
    case("ply-write-binary", "ply", |f| {
        ply_write(f, Encoding::BinaryLittleEndian)
    }),
    case("ply-write-ascii", "ply", |f| ply_write(f, Encoding::Ascii)),
    case("pcd-read-compressed", "formats", |f| {
        format_read(f, Format::PcdCompressed)
    }),
    case("pcd-write-compressed", "formats", |f| {
        format_write(f, Format::PcdCompressed)
    }),
    case("las-read", "formats", |f| format_read(f, Format::Las)),
    case("laz-read", "formats", |f| format_read(f, Format::Laz)),
    case("laz-write", "formats", |f| format_write(f, Format::Laz)),
    case("voxel", "downsample", |f| {
        Ok(timed(
            format!("lidar scene, voxelSize {VOXEL_SIZE}"),
            None,
            move || {
                crate::jobs::downsample::voxel_cloud(&f.cloud, VOXEL_SIZE, &crate::algo::NoProgress)
            },
        ))
    }),
    case("sor", "filter", |f| {
        algo_case(f, "statisticalOutlier 20 / 2.0", |p| {
            let params = crate::algo::filter::StatisticalParams::default();
            crate::algo::filter::statistical_outlier(p, params, &crate::algo::NoProgress).map(drop)
        })
    }),
    case("ror", "filter", |f| {
        algo_case(f, "radiusOutlier 8 / 0.3", |p| {
            let params = crate::algo::filter::RadiusParams {
                nb_points: ROR_POINTS,
                radius: ROR_RADIUS,
            };
            crate::algo::filter::radius_outlier(p, params, &crate::algo::NoProgress).map(drop)
        })
    }),
    case("plane", "segment", |f| {
        algo_case(f, "segment_plane t 0.05, 1000 iterations", |p| {
            let params = crate::algo::segment::PlaneParams {
                distance_threshold: PLANE_DISTANCE,
                ..Default::default()
            };
            crate::algo::segment::segment_plane(p, params, &crate::algo::NoProgress).map(drop)
        })
    }),
    case("ground", "segment", |f| {
        algo_case(f, "ground SMRF, default params", |p| {
            let params = crate::algo::ground::SmrfParams::default();
            crate::algo::ground::smrf(p, &params, &crate::algo::NoProgress).map(drop)
        })
    }),
    case("dbscan", "segment", |f| {
        algo_case(f, "dbscan eps 0.4, minPoints 10", |p| {
            let params = crate::algo::segment::DbscanParams {
                eps: DBSCAN_EPS,
                min_points: DBSCAN_MIN_POINTS,
            };
            crate::algo::segment::dbscan(p, params, &crate::algo::NoProgress).map(drop)
        })
    }),
    case("normals", "features", |f| {
        algo_case(f, "normals+curvature radius 0.3, maxNn 30", |p| {
            let params = crate::algo::features::NormalParams {
                search: crate::algo::features::SearchParams {
                    radius: Some(NORMALS_RADIUS),
                    max_nn: NORMALS_MAX_NN,
                },
                ..Default::default()
            };
            crate::algo::features::normals(p, params, &crate::algo::NoProgress).map(drop)
        })
    }),
    case("smooth-mls", "filter", |f| {
        algo_case(f, "smooth mls order 2, radius 0.3", |p| {
            let params = crate::algo::smooth::SmoothParams {
                radius: NORMALS_RADIUS,
                ..Default::default()
            };
            crate::algo::smooth::smooth(p, params, &crate::algo::NoProgress).map(drop)
        })
    }),
    case("fpfh", "features", |f| {
        algo_case(f, "fpfh radius 0.3, maxNn 30 (+ normals)", |p| {
            let search = crate::algo::features::SearchParams {
                radius: Some(NORMALS_RADIUS),
                max_nn: NORMALS_MAX_NN,
            };
            let shapes = crate::algo::features::local_shapes(p, search, &crate::algo::NoProgress)?;
            let n: Vec<[f64; 3]> = shapes.iter().map(|s| s.normal).collect();
            crate::algo::fpfh::fpfh(p, &n, search, &crate::algo::NoProgress).map(drop)
        })
    }),
    case("c2c", "change", |f| {
        let later = second_epoch(&f.cloud.positions);
        Ok(timed(
            "lidar scene vs its second epoch (see `second_epoch`)".into(),
            None,
            move || {
                crate::algo::change::c2c(&f.cloud.positions, &later, None, &crate::algo::NoProgress)
            },
        ))
    }),
    case("m3c2", "change", |f| {
        let later = second_epoch(&f.cloud.positions);
        Ok(timed(
            format!(
                "lidar scene vs its second epoch, core every {M3C2_EVERY}th point, normal r {M3C2_NORMAL}, cylinder r {M3C2_CYLINDER}, half-length {M3C2_MAX}"
            ),
            None,
            move || {
                let p = crate::jobs::change_detection::Params {
                    method: crate::jobs::change_detection::Method::M3c2,
                    normal_radius: Some(M3C2_NORMAL.into()),
                    cylinder_radius: Some(M3C2_CYLINDER),
                    max_distance: Some(M3C2_MAX),
                    ..Default::default()
                };
                let core: Vec<[f64; 3]> = f
                    .cloud
                    .positions
                    .iter()
                    .step_by(M3C2_EVERY)
                    .copied()
                    .collect();
                crate::jobs::change_detection::run_m3c2(
                    &p,
                    &f.cloud.positions,
                    &later,
                    &core,
                    &crate::algo::NoProgress,
                )
            },
        ))
    }),
    case("icp-point-to-point", "register", |f| {
        icp_case(f, crate::algo::register::Estimation::PointToPoint)
    }),
    case("icp-point-to-plane", "register", |f| {
        icp_case(f, crate::algo::register::Estimation::PointToPlane)
    }),
    case("icp-generalized", "register", |f| {
        icp_case(f, crate::algo::register::Estimation::Generalized)
    }),
    case("raycast-primitives", "raycast", |f| raycast::case(f, false)),
    case("raycast-mesh", "raycast", |f| raycast::case(f, true)),
    case("stereo-sgm", "stereo", |_| {
        let pair = stereo_fixture();
        let cells = STEREO_W * STEREO_H * STEREO_D;
        Ok(timed(
            format!(
                "rendered {STEREO_W}x{STEREO_H} pair, {STEREO_D} disp = {:.1} M px*disp",
                cells as f64 / 1e6
            ),
            None,
            move || {
                crate::algo::stereo::sgm(
                    &pair.left,
                    &pair.right,
                    STEREO_W,
                    STEREO_H,
                    &stereo_params(),
                    &crate::algo::NoProgress,
                )
            },
        ))
    }),
    case("depth-to-cloud", "stereo", |_| {
        let cam = stereo_camera();
        let depth: Vec<f32> = crate::algo::render::scenes::boxes(STEREO_SEED)
            .render_depth(&cam)
            .iter()
            .map(|&z| {
                if z.is_finite() {
                    (z * 1000.0).round() as f32
                } else {
                    0.0
                }
            })
            .collect();
        let params = crate::algo::depth::DepthParams {
            intrinsics: crate::algo::depth::Intrinsics {
                fx: cam.f,
                fy: cam.f,
                cx: cam.cx,
                cy: cam.cy,
            },
            depth_scale: 1000.0,
            depth_trunc: 10.0,
            stride: 1,
            extrinsic: None,
        };
        Ok(timed(
            format!("rendered {STEREO_W}x{STEREO_H} 16-bit depth"),
            None,
            move || {
                crate::algo::depth::depth_to_points(
                    &depth,
                    STEREO_W,
                    STEREO_H,
                    &params,
                    &crate::algo::NoProgress,
                )
            },
        ))
    }),
];

const M3C2_EVERY: usize = 10;
const M3C2_NORMAL: f64 = 0.5;
const M3C2_CYLINDER: f64 = 0.3;
const M3C2_MAX: f64 = 2.0;

/// The change-detection cases' second epoch: everything 2 cm higher, and the strip 0 ≤ x < 10
/// moved 0.5 m along x. `compare_open3d.py` builds the same one.
fn second_epoch(p: &[[f64; 3]]) -> Vec<[f64; 3]> {
    p.iter()
        .map(|q| {
            let dx = if (0.0..10.0).contains(&q[0]) {
                0.5
            } else {
                0.0
            };
            [q[0] + dx, q[1], q[2] + 0.02]
        })
        .collect()
}

const ICP_MAX_CORRESPONDENCE: f64 = 0.5;

/// The ICP cases' source: the scene turned 0.2° about z and moved (0.1, 0.05, 0.02) m.
/// `compare_open3d.py` builds the same one.
fn icp_source(p: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let (s, c) = 0.2f64.to_radians().sin_cos();
    p.iter()
        .map(|q| {
            [
                c * q[0] - s * q[1] + 0.1,
                s * q[0] + c * q[1] + 0.05,
                q[2] + 0.02,
            ]
        })
        .collect()
}

/// ICP of the moved scene onto the scene with Open3D's default criteria (30 iterations, 1e-6);
/// normals (where the estimation needs them) estimated inside the timing, as Open3D's side does.
fn icp_case(
    f: &Fixture,
    estimation: crate::algo::register::Estimation,
) -> Result<Prepared<'_>, String> {
    use crate::algo::register::{Cloud, RegisterParams, register};
    let source = icp_source(&f.cloud.positions);
    Ok(timed(
        format!(
            "lidar scene onto itself turned 0.2° and moved 0.11 m, maxCorrespondence {ICP_MAX_CORRESPONDENCE}"
        ),
        None,
        move || {
            let p = RegisterParams {
                estimation,
                max_correspondence: ICP_MAX_CORRESPONDENCE,
                ..RegisterParams::default()
            };
            register(
                Cloud::bare(&source),
                Cloud::bare(&f.cloud.positions),
                &p,
                &crate::algo::NoProgress,
            )
        },
    ))
}

/// The stereo cases' rendered pair (`algo::render::scenes::boxes`); `compare_opencv.py` reads the
/// same pair and settings from `--out-dir`.
pub const STEREO_W: usize = 640;
pub const STEREO_H: usize = 480;
pub const STEREO_D: usize = 128;
const STEREO_SEED: u64 = 7;
const STEREO_BASELINE: f64 = 0.12;

fn stereo_camera() -> crate::algo::render::Camera {
    crate::algo::render::Camera {
        width: STEREO_W,
        height: STEREO_H,
        f: 600.0,
        cx: (STEREO_W as f64 - 1.0) / 2.0,
        cy: (STEREO_H as f64 - 1.0) / 2.0,
    }
}

fn stereo_params() -> crate::algo::stereo::SgmParams {
    crate::algo::stereo::SgmParams {
        num_disparities: STEREO_D,
        ..Default::default()
    }
}

fn stereo_fixture() -> crate::algo::render::StereoRender {
    let mut r = crate::algo::render::scenes::boxes(STEREO_SEED).render_stereo(
        &stereo_camera(),
        STEREO_BASELINE,
        3,
    );
    // What an 8-bit PNG holds, so pointd here and OpenCV in the script see the same pixels.
    for v in r.left.iter_mut().chain(r.right.iter_mut()) {
        *v = v.round().clamp(0.0, 255.0);
    }
    r
}

/// Writes the stereo pair, its ground truth and pointd's disparity for `benches/compare_opencv.py`.
fn write_stereo_fixture(dir: &std::path::Path) -> Result<serde_json::Value, String> {
    use crate::cloud::image::{Image, Pixels};
    let r = stereo_fixture();
    let grey = |v: &[f32]| {
        Image::grey(
            STEREO_W,
            STEREO_H,
            Pixels::U8(v.iter().map(|&x| x as u8).collect()),
        )
    };
    let mask: Vec<f32> = r
        .occluded
        .iter()
        .map(|&o| if o { 255.0 } else { 0.0 })
        .collect();
    let d = crate::algo::stereo::sgm(
        &r.left,
        &r.right,
        STEREO_W,
        STEREO_H,
        &stereo_params(),
        &crate::algo::NoProgress,
    )
    .map_err(|e| e.to_string())?;
    let write = |name: &str, img: Option<Image>, pfm: bool| -> Result<(), String> {
        let img = img.ok_or("image size")?;
        let mut out = Vec::new();
        if pfm {
            crate::io::image::encode_pfm(&img, &mut out)
        } else {
            crate::io::image::encode_png(&img, &mut out)
        }
        .map_err(|e| e.to_string())?;
        std::fs::write(dir.join(name), out).map_err(|e| e.to_string())
    };
    write("stereo_left.png", grey(&r.left), false)?;
    write("stereo_right.png", grey(&r.right), false)?;
    write("stereo_occluded.png", grey(&mask), false)?;
    write(
        "stereo_truth.pfm",
        Image::grey(STEREO_W, STEREO_H, Pixels::F32(r.disparity.clone())),
        true,
    )?;
    write(
        "stereo_pointd.pfm",
        Image::grey(STEREO_W, STEREO_H, Pixels::F32(d.values)),
        true,
    )?;
    let p = stereo_params();
    Ok(serde_json::json!({
        "width": STEREO_W, "height": STEREO_H, "numDisparities": STEREO_D,
        "minDisparity": p.min_disparity, "blockSize": p.block_size, "uniqueness": p.uniqueness,
        "disp12MaxDiff": p.lr_max_diff,
    }))
}

/// Parameters of the algorithm cases; `compare_open3d.py` reads them from `pointd.json`.
pub const VOXEL_SIZE: f64 = 0.2;
const ROR_POINTS: usize = 8;
const ROR_RADIUS: f64 = 0.3;
const PLANE_DISTANCE: f64 = 0.05;
const DBSCAN_EPS: f64 = 0.4;
const DBSCAN_MIN_POINTS: usize = 10;
const NORMALS_RADIUS: f64 = 0.3;
const NORMALS_MAX_NN: usize = 30;

fn params_json() -> serde_json::Value {
    serde_json::json!({
        "voxelSize": VOXEL_SIZE, "sorNeighbors": 20, "sorStdRatio": 2.0,
        "rorPoints": ROR_POINTS, "rorRadius": ROR_RADIUS, "planeDistance": PLANE_DISTANCE,
        "dbscanEps": DBSCAN_EPS, "dbscanMinPoints": DBSCAN_MIN_POINTS,
        "normalsRadius": NORMALS_RADIUS, "normalsMaxNn": NORMALS_MAX_NN,
        "m3c2Every": M3C2_EVERY, "m3c2NormalRadius": M3C2_NORMAL,
        "m3c2CylinderRadius": M3C2_CYLINDER, "m3c2MaxDistance": M3C2_MAX,
        "icpMaxCorrespondence": ICP_MAX_CORRESPONDENCE,
    })
}

/// A case timing one algorithm on the fixture's positions.
/// A case whose run yields a value, kept from the optimiser by `black_box`, or an error.
fn timed<'a, T, E: std::fmt::Display>(
    input: String,
    bytes: Option<u64>,
    mut run: impl FnMut() -> Result<T, E> + 'a,
) -> Prepared<'a> {
    Prepared {
        input,
        bytes,
        run: Box::new(move || {
            black_box(run().map_err(|e| e.to_string())?);
            Ok(())
        }),
    }
}

fn algo_case<'a>(
    f: &'a Fixture,
    what: &str,
    op: fn(&[[f64; 3]]) -> Result<(), crate::algo::AlgoError>,
) -> Result<Prepared<'a>, String> {
    Ok(Prepared {
        input: format!("lidar scene, {what}"),
        bytes: None,
        run: Box::new(move || op(&f.cloud.positions).map_err(|e| e.to_string())),
    })
}

fn describe(what: &str, bytes: usize) -> String {
    format!(
        "lidar xyz+intensity f32, {what} ({:.1} MB)",
        bytes as f64 / 1e6
    )
}

fn encoding_name(e: Encoding) -> &'static str {
    match e {
        Encoding::Ascii => "ascii PLY",
        Encoding::BinaryLittleEndian => "binary LE PLY",
        Encoding::BinaryBigEndian => "binary BE PLY",
    }
}

fn ply_read(f: &Fixture, encoding: Encoding) -> Result<Prepared<'_>, String> {
    let bytes = f.ply(encoding)?;
    let limits = DecodeLimits {
        max_points: u64::MAX,
        body_len: Some(bytes.len() as u64),
    };
    Ok(timed(
        describe(encoding_name(encoding), bytes.len()),
        Some(bytes.len() as u64),
        move || ply::read(bytes, limits),
    ))
}

fn ply_write(f: &Fixture, encoding: Encoding) -> Result<Prepared<'_>, String> {
    let size = f.ply(encoding)?.len();
    let mut out = Vec::with_capacity(size);
    Ok(timed(
        describe(encoding_name(encoding), size),
        Some(size as u64),
        move || {
            out.clear();
            ply::write(&f.cloud, encoding, &mut out)?;
            black_box(&out);
            Ok::<_, std::io::Error>(())
        },
    ))
}

/// Decoding `f.cloud` as encoded in `format` (PCD, LAS, LAZ...).
fn format_read(f: &Fixture, format: Format) -> Result<Prepared<'_>, String> {
    let mut bytes = Vec::new();
    crate::io::encode(format, &f.cloud, &mut bytes).map_err(|e| e.to_string())?;
    let limits = DecodeLimits {
        max_points: u64::MAX,
        body_len: Some(bytes.len() as u64),
    };
    Ok(timed(
        describe(format.as_str(), bytes.len()),
        Some(bytes.len() as u64),
        move || crate::io::decode(format, &bytes[..], limits),
    ))
}

fn format_write(f: &Fixture, format: Format) -> Result<Prepared<'_>, String> {
    let mut out = Vec::new();
    crate::io::encode(format, &f.cloud, &mut out).map_err(|e| e.to_string())?;
    let size = out.len();
    Ok(timed(
        describe(format.as_str(), size),
        Some(size as u64),
        move || {
            out.clear();
            crate::io::encode(format, &f.cloud, &mut out)?;
            black_box(&out);
            Ok::<_, std::io::Error>(())
        },
    ))
}

/// A street-like scan: ground with noise, a few box "buildings", intensity in [0, 1); all f32.
pub fn lidar_cloud(points: usize, seed: u64) -> PointCloud {
    let mut rng = SmallRng::seed_from_u64(seed);
    let mut positions = Vec::with_capacity(points);
    let mut intensity = Vec::with_capacity(points);
    for _ in 0..points {
        let x: f32 = rng.random_range(-50.0..50.0);
        let y: f32 = rng.random_range(-50.0..50.0);
        let on_box = (x.rem_euclid(20.0) < 6.0) && (y.rem_euclid(25.0) < 8.0);
        let z: f32 = if on_box {
            rng.random_range(0.0..12.0)
        } else {
            rng.random_range(-0.03..0.03)
        };
        positions.push([x as f64, y as f64, z as f64]);
        intensity.push(rng.random::<f32>());
    }
    PointCloud {
        positions,
        position_type: ScalarType::F32,
        fields: vec![Field {
            name: "intensity".into(),
            data: FieldData::F32(intensity),
        }],
        meta: Default::default(),
    }
}

fn selected(case: &Case, only: &[String]) -> bool {
    only.is_empty()
        || only
            .iter()
            .any(|w| case.name.contains(w.as_str()) || case.group.contains(w.as_str()))
}

/// Runs the selected cases on every size and prints the table to stdout (or writes the LAZ that
/// `--write-laz` asks for).
pub fn run(args: BenchArgs) -> Result<Vec<Row>, BenchError> {
    if let Some(path) = &args.write_laz {
        let points = args.sizes.first().copied().unwrap_or(1_000_000) as u64;
        let written = match args.scene.as_str() {
            "airborne" => write_survey_laz(path, points, args.seed),
            "street" => write_street_laz(path, points, args.seed),
            other => Err(format!("unknown --scene {other}: airborne or street")),
        };
        let bytes = written.map_err(|message| BenchError::Case {
            case: "write-laz",
            message,
        })?;
        println!(
            "wrote {points} points, {bytes} bytes, to {}",
            path.display()
        );
        return Ok(Vec::new());
    }
    run_to(&args, &mut std::io::stdout().lock())
}

/// A LAS 1.2 writer of point format 1 (GPS time), LAZ-compressed, at 1 mm around `offset`.
fn laz_writer(
    path: &std::path::Path,
    offset: [f64; 2],
) -> Result<las::Writer<std::io::BufWriter<std::fs::File>>, String> {
    let err = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let mut builder = las::Builder::from((1, 2));
    let mut format = las::point::Format::new(1).map_err(|e| err(&e))?;
    format.is_compressed = true;
    builder.point_format = format;
    let t = |offset: f64| las::Transform {
        scale: 0.001,
        offset,
    };
    builder.transforms = las::Vector {
        x: t(offset[0]),
        y: t(offset[1]),
        z: t(0.0),
    };
    builder.generating_software = "pointd bench".into();
    let header = builder.into_header().map_err(|e| err(&e))?;
    let file = std::fs::File::create(path).map_err(|e| err(&e))?;
    let out = std::io::BufWriter::with_capacity(1 << 20, file);
    las::Writer::new(out, header).map_err(|e| err(&e))
}

/// Streams a mobile-mapping-like LAZ of `points` points to `path`, one point at a time: a profile
/// scanner on a vehicle driving along x, one 2000-point profile every 2 cm, sweeping a cross-section
/// of road (12 m, cambered), curbs, sidewalks and facades 9 m either side, 14 m tall, with poles
/// every 25 m and scanner noise; UTM coordinates at 1 mm, GPS time, intensity and class.
pub fn write_street_laz(path: &std::path::Path, points: u64, seed: u64) -> Result<u64, String> {
    let err = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let mut w = laz_writer(path, [600_000.0, 5_300_000.0])?;
    let mut rng = SmallRng::seed_from_u64(seed);
    const PER_PROFILE: u64 = 2000;
    for i in 0..points {
        let profile = i / PER_PROFILE;
        let k = (i % PER_PROFILE) as f64 / PER_PROFILE as f64;
        let x = profile as f64 * 0.02;
        // The beam angle sweeps the full circle; the range is the cross-section's nearest hit.
        let a = k * std::f64::consts::TAU;
        let (dy, dz) = (a.cos(), a.sin());
        let h = 2.2; // scanner height
        let (mut y, mut z, mut class) = if dz < -0.05 {
            // Down: road (|y| < 6), then curb-raised sidewalk.
            let t = h / -dz;
            let y = t * dy;
            if y.abs() < 6.0 {
                (y, -0.02 * y.abs(), las::point::Classification::Ground)
            } else {
                let t = (h - 0.15) / -dz;
                (t * dy, 0.15, las::point::Classification::Ground)
            }
        } else {
            // Level or up: the facade at |y| = 9, unless the beam passes over it (sky: no return,
            // so it is placed on the facade top edge).
            let t = 9.0 / dy.abs().max(1e-3);
            let z = h + t * dz;
            (
                9.0f64.copysign(dy),
                z.min(14.0),
                las::point::Classification::Building,
            )
        };
        // A pole every 25 m at y = 6.5.
        if x.rem_euclid(25.0) < 0.2 && y > 6.0 && z < 8.0 {
            y = 6.5;
            class = las::point::Classification::Unclassified;
        }
        z += rng.random_range(-0.005..0.005);
        y += rng.random_range(-0.005..0.005);
        let point = las::Point {
            x: 600_000.0 + x + rng.random_range(-0.005..0.005),
            y: 5_300_000.0 + y,
            z,
            intensity: rng.random_range(0..4096),
            classification: class,
            gps_time: Some(i as f64 * 1e-6),
            ..Default::default()
        };
        w.write_point(point).map_err(|e| err(&e))?;
    }
    w.close().map_err(|e| err(&e))?;
    std::fs::metadata(path)
        .map(|m| m.len())
        .map_err(|e| err(&e))
}

/// Streams an airborne-strip-like LAZ of `points` points to `path`, one point at a time: zigzag
/// scan lines 100 m wide, 0.25 m apart, over sloping, rolling ground with box buildings, UTM
/// coordinates at 1 mm, GPS time, intensity and class. Returns the file's size.
pub fn write_survey_laz(path: &std::path::Path, points: u64, seed: u64) -> Result<u64, String> {
    let err = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let mut w = laz_writer(path, [500_000.0, 4_000_000.0])?;
    let mut rng = SmallRng::seed_from_u64(seed);
    const PER_LINE: u64 = 2000;
    for i in 0..points {
        let line = i / PER_LINE;
        let k = i % PER_LINE;
        let across = if line.is_multiple_of(2) {
            k
        } else {
            PER_LINE - 1 - k
        };
        let x = line as f64 * 0.25 + rng.random_range(-0.02..0.02);
        let y = across as f64 * 0.05 + rng.random_range(-0.02..0.02);
        let ground = 0.02 * x + 2.0 * (y / 30.0).sin() + rng.random_range(-0.03..0.03);
        let building = x.rem_euclid(40.0) < 12.0 && y.rem_euclid(50.0) < 15.0;
        let z = if building { ground + 8.0 } else { ground };
        let point = las::Point {
            x: 500_000.0 + x,
            y: 4_000_000.0 + y,
            z,
            intensity: rng.random_range(0..4096),
            classification: if building {
                las::point::Classification::Building
            } else {
                las::point::Classification::Ground
            },
            gps_time: Some(i as f64 * 1e-5),
            ..Default::default()
        };
        w.write_point(point).map_err(|e| err(&e))?;
    }
    w.close().map_err(|e| err(&e))?;
    std::fs::metadata(path)
        .map(|m| m.len())
        .map_err(|e| err(&e))
}

/// Like `run`, printing to `out` (one line per case as it finishes).
pub fn run_to(args: &BenchArgs, out: &mut impl Write) -> Result<Vec<Row>, BenchError> {
    let cases: Vec<&Case> = CASES.iter().filter(|c| selected(c, &args.only)).collect();
    if cases.is_empty() {
        return Err(BenchError::NoCase(args.only.clone()));
    }
    writeln!(
        out,
        "{:<18} {:<52} {:>11} {:>10} {:>14} {:>9}",
        "operation", "input", "points", "seconds", "points/s", "MB/s"
    )?;
    let mut rows = Vec::new();
    let mut files = Vec::new();
    for &size in &args.sizes {
        let fixture = Fixture::new(size, args.seed);
        if let Some(dir) = &args.out_dir {
            std::fs::create_dir_all(dir)?;
            let name = format!("lidar_{size}.ply");
            let bytes =
                fixture
                    .ply(Encoding::BinaryLittleEndian)
                    .map_err(|m| BenchError::Case {
                        case: "write inputs",
                        message: m,
                    })?;
            std::fs::write(dir.join(&name), bytes)?;
            files.push((size, name));
        }
        for case in &cases {
            let fail = |message: String| BenchError::Case {
                case: case.name,
                message,
            };
            let mut prepared = (case.prepare)(&fixture).map_err(fail)?;
            let mut best = f64::INFINITY;
            for _ in 0..args.repeat.max(1) {
                let t = Instant::now();
                (prepared.run)().map_err(fail)?;
                best = best.min(t.elapsed().as_secs_f64());
            }
            let row = Row {
                operation: case.name,
                input: prepared.input,
                points: size,
                seconds: best,
                bytes: prepared.bytes,
            };
            let mbs = row
                .mb_per_second()
                .map(|m| format!("{m:.0}"))
                .unwrap_or_else(|| "-".into());
            writeln!(
                out,
                "{:<18} {:<52} {:>11} {:>10.4} {:>14.0} {:>9}",
                row.operation,
                row.input,
                row.points,
                row.seconds,
                row.points_per_second(),
                mbs
            )?;
            rows.push(row);
        }
    }
    let mut stereo = serde_json::Value::Null;
    if let Some(dir) = &args.out_dir
        && cases.iter().any(|c| c.name == "stereo-sgm")
    {
        std::fs::create_dir_all(dir)?;
        stereo = write_stereo_fixture(dir).map_err(|message| BenchError::Case {
            case: "stereo-sgm",
            message,
        })?;
    }
    if let Some(dir) = &args.out_dir {
        let json_rows: Vec<serde_json::Value> = rows
            .iter()
            .map(|r| {
                let file = files.iter().find(|(n, _)| *n == r.points).map(|(_, f)| f.clone());
                serde_json::json!({"operation": r.operation, "points": r.points, "seconds": r.seconds,
                    "pointsPerSecond": r.points_per_second(), "mbPerSecond": r.mb_per_second(), "inputFile": file})
            })
            .collect();
        let threads = rayon::current_num_threads();
        let report = serde_json::json!({"threads": threads, "params": params_json(), "stereo": stereo, "rows": json_rows});
        std::fs::write(
            dir.join("pointd.json"),
            serde_json::to_string_pretty(&report).unwrap_or_default(),
        )?;
    }
    Ok(rows)
}

//! Shared test helpers: fixture paths, loading clouds.
#![allow(dead_code)]

use std::path::PathBuf;

/// Path of a file under `tests/data`.
pub fn data(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(rel)
}

/// The eight reference clouds: (name in `tests/data/reference`, path under `tests/data`).
pub const REFERENCE_CLOUDS: [(&str, &str); 8] = [
    ("airplane", "ply/airplane.ply"),
    ("cow", "ply/cow.ply"),
    ("big_porsche", "ply/big_porsche.ply"),
    ("lamppost", "fixtures/lamppost.ply"),
    (
        "min_cut_segmentation_tutorial",
        "fixtures/min_cut_segmentation_tutorial.ply",
    ),
    ("milk", "fixtures/milk.ply"),
    ("samp11-utm", "fixtures/samp11-utm.ply"),
    ("street_a", "scenes/street_a.ply"),
];

/// Reads a reference JSON from `tests/data/reference`.
pub fn reference(name: &str, op: &str) -> serde_json::Value {
    let p = data(&format!("reference/{name}.{op}.json"));
    let s = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&s).unwrap()
}

/// Positions of a PLY under `tests/data`, read with the service's reader.
/// Note: it stores ASCII `float` properties as f32, whereas Open3D (rply) keeps the parsed doubles;
/// the reference tests pass either way.
pub fn load_positions(rel: &str) -> Vec<[f64; 3]> {
    load_ply(rel).positions
}

/// Reads a PLY under `tests/data` with the service's reader.
pub fn load_ply(rel: &str) -> pointd::cloud::PointCloud {
    let f = std::fs::File::open(data(rel)).unwrap();
    pointd::io::ply::read(
        std::io::BufReader::new(f),
        pointd::io::DecodeLimits::default(),
    )
    .unwrap()
}

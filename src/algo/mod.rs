//! Pure point-cloud algorithms. Only math crates (nalgebra, kiddo, rayon): no io, tokio, sqlx or axum
//! (enforced by `tests/it/architecture.rs`).

pub mod cellgrid;
pub mod change;
pub mod delaunay;
pub mod depth;
pub mod downsample;
pub mod features;
pub mod filter;
pub mod fpfh;
pub mod ground;
pub mod iss;
pub mod mesh;
pub mod qhull_delaunay;
pub mod raycast;
pub mod register;
pub mod render;
pub mod segment;
pub mod simulate;
pub mod smooth;
pub mod spatial;
pub mod stereo;
pub mod tile;
pub mod transform;

use std::sync::atomic::{AtomicBool, Ordering};

/// Errors an algorithm can return. User input never panics; it returns one of these.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AlgoError {
    #[error("canceled")]
    Canceled,
    #[error("{0}")]
    InvalidInput(String),
    /// A parameter is out of its range: `field` is its camelCase name, `message` the rule it breaks.
    #[error("{field} {message}")]
    InvalidParam {
        field: &'static str,
        message: String,
    },
}

/// What a running algorithm sees of its job: it reports progress and asks whether to stop.
/// Long loops call `check` at least every ~50 ms of work.
pub trait Progress: Sync {
    /// Reports a fraction in 0..=1 of the current stage.
    fn report(&self, fraction: f64, stage: &str);
    /// True once the job has been canceled (or has run out of wall time).
    fn is_canceled(&self) -> bool;
    /// `Err(Canceled)` once canceled, for use with `?`.
    fn check(&self) -> Result<(), AlgoError> {
        if self.is_canceled() {
            Err(AlgoError::Canceled)
        } else {
            Ok(())
        }
    }
}

/// A `Progress` that reports nowhere and never cancels (tests, `pointd bench`).
pub struct NoProgress;

impl Progress for NoProgress {
    fn report(&self, _fraction: f64, _stage: &str) {}
    fn is_canceled(&self) -> bool {
        false
    }
}

/// A `Progress` canceled by flipping a flag; handy in tests.
#[derive(Default)]
pub struct FlagProgress(pub AtomicBool);

impl Progress for FlagProgress {
    fn report(&self, _fraction: f64, _stage: &str) {}
    fn is_canceled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

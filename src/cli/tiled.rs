//! `pointd run` of a tileable job on a cloud file larger than the tile size: the file is decoded in
//! streaming passes (`jobs::tiled`), never held, and the result PLY is moved to `--output`.

use std::io::BufReader;
use std::path::{Path, PathBuf};

use serde_json::Value;

use super::progress::ProgressHandle;
use super::{RunError, unwritable};
use crate::algo::Progress;
use crate::code::Code;
use crate::config::{DEFAULT_TILE_MEMORY, GATHER_BYTES_PER_POINT, TILE_BYTES_PER_POINT};
use crate::io::{self, DecodeLimits, Decoded, Format, PointSink};
use crate::jobs::JobError;
use crate::jobs::tiled::{self, Rule, Settings, Source, Strategy};

/// Tiling flags of `pointd run` (the same settings as `pointd serve`'s).
#[derive(clap::Args, Debug, Clone)]
pub struct TileArgs {
    /// Points a tile owns at most; a voxel downsample, radius/statistical outlier filter or smooth
    /// of a larger input runs tiled, in bounded memory (default: --tile-memory / 256 B).
    #[arg(long, env = "POINTD_TILE_POINTS")]
    pub tile_points: Option<u64>,
    /// Memory budget of one tile, in bytes.
    #[arg(long, env = "POINTD_TILE_MEMORY", default_value_t = DEFAULT_TILE_MEMORY)]
    pub tile_memory: u64,
    /// Where a tiled run keeps its scratch files, in a directory of its own that it removes
    /// afterwards (default: the system's temp dir).
    #[arg(long)]
    pub scratch: Option<PathBuf>,
    /// How tiles get their points: auto (spill to the scratch disk when it has room, else
    /// gather in memory, a decode pass per batch), spill or gather.
    #[arg(long, default_value = "auto", value_parser = ["auto", "spill", "gather"])]
    pub tile_strategy: String,
}

impl TileArgs {
    pub fn tile_points(&self) -> u64 {
        self.tile_points
            .unwrap_or(self.tile_memory / TILE_BYTES_PER_POINT)
            .max(1)
    }
}

/// A cloud file, decoded afresh on every pass.
struct FileSource {
    path: PathBuf,
    format: Format,
}

impl FileSource {
    fn open(&self) -> Result<(BufReader<std::fs::File>, DecodeLimits), JobError> {
        let file = std::fs::File::open(&self.path).map_err(|e| {
            JobError::InvalidInput(format!("cannot read {}: {e}", self.path.display()))
        })?;
        let body_len = file.metadata().map(|m| m.len()).ok();
        let limits = DecodeLimits {
            max_points: u64::MAX,
            body_len,
        };
        Ok((BufReader::with_capacity(1 << 20, file), limits))
    }

    fn failed(&self, e: io::FormatError) -> JobError {
        JobError::InvalidInput(format!("{}: {e}", self.path.display()))
    }
}

impl Source for FileSource {
    fn decode(&self, sink: &mut dyn PointSink) -> Result<Decoded, JobError> {
        let (reader, limits) = self.open()?;
        io::decode_seekable_into(self.format, reader, limits, sink).map_err(|e| self.failed(e))
    }

    fn decode_ranges(
        &self,
        ranges: &[(u64, u64)],
        sink: &mut dyn PointSink,
    ) -> Option<Result<Decoded, JobError>> {
        let (reader, limits) = match self.open() {
            Ok(r) => r,
            Err(e) => return Some(Err(e)),
        };
        io::decode_ranges_into(self.format, reader, limits, ranges, sink)
            .map(|r| r.map_err(|e| self.failed(e)))
    }

    fn bounds_hint(&self) -> Option<([f64; 3], [f64; 3])> {
        let (reader, _) = self.open().ok()?;
        io::las::header_bounds(self.format, reader)
    }
}

/// Runs `rule` tiled on the first of `inputs` (each tile also gets the others), moves the
/// result to `output` (and its artifacts beside it) (binary PLY only: it is written as it is computed) and returns the summary.
pub fn run(
    rule: &Rule,
    inputs: &[(PathBuf, Format)],
    output: Option<(&Path, Format)>,
    args: &TileArgs,
    pool: &rayon::ThreadPool,
    progress: &ProgressHandle,
) -> Result<Value, RunError> {
    if let Some((_, f)) = output
        && f != Format::Ply
    {
        return Err(RunError {
            exit: Code::InvalidParams.exit_code(),
            ..RunError::new(
                Code::InvalidParams,
                format!(
                    "{} is over the tile size, so this job runs tiled and writes its result as binary PLY while it computes; use a .ply --output (not {})",
                    inputs
                        .iter()
                        .map(|i| i.0.display().to_string())
                        .collect::<Vec<_>>()
                        .join(" or "),
                    f.as_str()
                ),
            )
        });
    }
    let base = args.scratch.clone().unwrap_or_else(std::env::temp_dir);
    let dir = base.join(format!("pointd-run-{}", std::process::id()));
    let settings = Settings {
        tile_points: args.tile_points(),
        dir: dir.clone(),
        free_bytes: crate::store::space::statvfs(&base).map(|f| f.0),
        gather_points: args.tile_memory / GATHER_BYTES_PER_POINT,
        strategy: match args.tile_strategy.as_str() {
            "spill" => Strategy::Spill,
            "gather" => Strategy::Gather,
            _ => Strategy::Auto,
        },
    };
    let sources: Vec<FileSource> = inputs
        .iter()
        .map(|(path, format)| FileSource {
            path: path.clone(),
            format: *format,
        })
        .collect();
    let others: Vec<&dyn Source> = sources[1..].iter().map(|s| s as &dyn Source).collect();
    let res = pool.install(|| tiled::run(rule, &sources[0], &others, &settings, progress));
    let out = match res {
        Ok(t) => {
            if let Some((path, _)) = output {
                progress.report(0.0, &super::file_stage("writing", path));
                // Same disk: a rename; another: a streaming copy.
                if std::fs::rename(&t.path, path).is_err() {
                    std::fs::copy(&t.path, path).map_err(|e| unwritable(path, e))?;
                }
                // Beside it, as a whole run writes them.
                for a in &t.artifacts {
                    let to = path.with_file_name(&a.name);
                    std::fs::write(&to, &a.bytes).map_err(|e| unwritable(&to, e))?;
                }
            }
            Ok(t.summary)
        }
        Err(e) => Err(RunError::failed(e)),
    };
    let _ = std::fs::remove_dir_all(&dir);
    out
}

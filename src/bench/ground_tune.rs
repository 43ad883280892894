//! Parameter search for `ground` on the synthetic suite: tiles generated once (and cached on
//! disk, ray casting dominates), scored in parallel over tiles, with a tuning split and a held-out
//! split of different seeds so that the optimism of the chosen defaults can be measured.
//!
//! Driven by the ignored test `algo_ground_tune` (see `tests/it/algo_ground.rs`); parameter sets
//! are JSON (`SmrfParams`, camelCase, `tuning.*` for the hidden constants), so a sweep needs no
//! rebuild.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde_json::Value;

use super::ground_suite::{self, KINDS, Kind, Score, Tile};
use crate::algo::NoProgress;
use crate::algo::ground::{SmrfParams, smrf};

/// Which tiles: `tiles_per_seed` tiles (kinds cycling) of `size` m for each seed.
#[derive(Debug, Clone)]
pub struct Split {
    pub seeds: Vec<u64>,
    pub tiles_per_seed: usize,
    pub size: f64,
}

/// The tuning split: 6 seeds × 60 tiles (60 per family) of 96 m.
pub fn tuning_split() -> Split {
    Split {
        seeds: (101..107).collect(),
        tiles_per_seed: 60,
        size: 96.0,
    }
}

/// The held-out split: other seeds, the same shape (never used to choose anything).
pub fn holdout_split() -> Split {
    Split {
        seeds: (901..905).collect(),
        tiles_per_seed: 60,
        size: 96.0,
    }
}

/// Generates (or reads from `cache`) every tile of `split`, in parallel.
pub fn tiles(split: &Split, cache: Option<&Path>) -> Vec<Tile> {
    let specs: Vec<(u64, usize)> = split
        .seeds
        .iter()
        .flat_map(|&s| (0..split.tiles_per_seed).map(move |i| (s, i)))
        .collect();
    specs
        .par_iter()
        .map(|&(seed, i)| {
            let (kind, s) = ground_suite::tile_spec(i, seed);
            let file: Option<PathBuf> =
                cache.map(|d| d.join(format!("{}_{s:016x}_{}.tile", kind.name(), split.size)));
            if let Some(f) = &file
                && let Some(t) = read_tile(f, kind, s)
            {
                return t;
            }
            let t = ground_suite::tile(kind, s, split.size);
            if let Some(f) = &file {
                // A cache that cannot be written only costs the next run time.
                let _ = write_tile(f, &t);
            }
            t
        })
        .collect()
}

fn write_tile(path: &Path, t: &Tile) -> std::io::Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d)?;
    }
    let mut buf = Vec::with_capacity(16 + 25 * t.positions.len());
    buf.extend_from_slice(&t.density.to_le_bytes());
    buf.extend_from_slice(&(t.positions.len() as u64).to_le_bytes());
    for (p, &g) in t.positions.iter().zip(&t.ground) {
        for v in p {
            buf.extend_from_slice(&v.to_le_bytes());
        }
        buf.push(g as u8);
    }
    // Write then rename, so that a concurrent or interrupted run never reads half a tile.
    let tmp = path.with_extension("part");
    std::fs::File::create(&tmp)?.write_all(&buf)?;
    std::fs::rename(tmp, path)
}

fn read_tile(path: &Path, kind: Kind, seed: u64) -> Option<Tile> {
    let mut buf = Vec::new();
    std::fs::File::open(path).ok()?.read_to_end(&mut buf).ok()?;
    let f = |b: &[u8]| -> Option<f64> { Some(f64::from_le_bytes(b.try_into().ok()?)) };
    let density = f(buf.get(0..8)?)?;
    let n = u64::from_le_bytes(buf.get(8..16)?.try_into().ok()?) as usize;
    let body = buf.get(16..)?;
    if body.len() != 25 * n {
        return None;
    }
    let mut positions = Vec::with_capacity(n);
    let mut ground = Vec::with_capacity(n);
    for r in body.chunks_exact(25) {
        positions.push([f(&r[0..8])?, f(&r[8..16])?, f(&r[16..24])?]);
        ground.push(r[24] == 1);
    }
    Some(Tile {
        kind,
        seed,
        density,
        positions,
        ground,
    })
}

/// Mean per-tile scores, overall and per family (in [`KINDS`] order).
#[derive(Debug, Clone, Copy, Default)]
pub struct Summary {
    pub all: Score,
    pub families: [Score; 6],
}

impl Summary {
    /// The search objective: mean total error plus a tenth of the mean kappa shortfall, so that
    /// of two sets with the same error the one that balances type I and type II wins.
    pub fn objective(&self) -> f64 {
        self.all.total + 0.1 * (1.0 - self.all.kappa)
    }

    /// One line: overall total / type I / type II / kappa, then total/kappa per family.
    pub fn line(&self) -> String {
        let mut s = format!(
            "total {:.3}% I {:.2}% II {:.2}% k {:.4} |",
            100.0 * self.all.total,
            100.0 * self.all.type1,
            100.0 * self.all.type2,
            self.all.kappa
        );
        for (k, f) in KINDS.iter().zip(&self.families) {
            s += &format!(" {} {:.2}%/{:.3}", k.name(), 100.0 * f.total, f.kappa);
        }
        s
    }
}

/// Scores every tile with `params`, in parallel over tiles.
pub fn scores(tiles: &[Tile], params: &SmrfParams) -> Vec<(Kind, Score)> {
    tiles
        .par_iter()
        .map(|t| {
            let r = smrf(&t.positions, params, &NoProgress);
            let ground = r.map(|r| r.ground).unwrap_or_default();
            (t.kind, ground_suite::score(&t.ground, &ground))
        })
        .collect()
}

/// Mean scores overall and per family.
pub fn summarise(scores: &[(Kind, Score)]) -> Summary {
    let mean = |kind: Option<Kind>| {
        let v: Vec<&Score> = scores
            .iter()
            .filter(|(k, _)| kind.is_none_or(|w| w == *k))
            .map(|(_, s)| s)
            .collect();
        let n = v.len().max(1) as f64;
        Score {
            total: v.iter().map(|s| s.total).sum::<f64>() / n,
            type1: v.iter().map(|s| s.type1).sum::<f64>() / n,
            type2: v.iter().map(|s| s.type2).sum::<f64>() / n,
            kappa: v.iter().map(|s| s.kappa).sum::<f64>() / n,
        }
    };
    let mut families = [Score::default(); 6];
    for (f, k) in families.iter_mut().zip(KINDS) {
        *f = mean(Some(k));
    }
    Summary {
        all: mean(None),
        families,
    }
}

/// Parses a parameter set from JSON (missing fields = defaults).
pub fn params_from(v: &Value) -> Result<SmrfParams, String> {
    serde_json::from_value(v.clone()).map_err(|e| format!("{v}: {e}"))
}

/// Sets `path` (dot-separated, e.g. `tuning.refineThreshold`) in a JSON object to `value`.
pub fn set_path(obj: &mut Value, path: &str, value: Value) {
    let mut cur = obj;
    let parts: Vec<&str> = path.split('.').collect();
    for (i, p) in parts.iter().enumerate() {
        if !cur.is_object() {
            *cur = Value::Object(Default::default());
        }
        let Value::Object(m) = cur else { return };
        if i + 1 == parts.len() {
            m.insert((*p).to_string(), value);
            return;
        }
        cur = m
            .entry((*p).to_string())
            .or_insert_with(|| Value::Object(Default::default()));
    }
}

/// Coordinate descent: for each axis (a JSON path and its candidate values) in turn, every value
/// is scored with the other axes at the best so far, and the best objective is kept; `rounds`
/// passes over the axes (stops early when a pass changes nothing). Prints every evaluation.
/// Returns the best parameter JSON and its summary.
pub fn coordinate_descent(
    tiles: &[Tile],
    start: Value,
    axes: &[(String, Vec<Value>)],
    rounds: usize,
    out: &mut dyn FnMut(&str),
) -> Result<(Value, Summary), String> {
    let eval =
        |v: &Value| -> Result<Summary, String> { Ok(summarise(&scores(tiles, &params_from(v)?))) };
    let mut best = start;
    let mut best_sum = eval(&best)?;
    out(&format!("start {best}: {}", best_sum.line()));
    for round in 0..rounds {
        let mut changed = false;
        for (path, values) in axes {
            for val in values {
                let mut cand = best.clone();
                set_path(&mut cand, path, val.clone());
                if cand == best {
                    continue;
                }
                let s = eval(&cand)?;
                out(&format!(
                    "round {round} {path}={val}: obj {:.4} {}",
                    s.objective(),
                    s.line()
                ));
                if s.objective() < best_sum.objective() - 1e-6 {
                    best = cand;
                    best_sum = s;
                    changed = true;
                    out(&format!("  best now {best}"));
                }
            }
        }
        if !changed {
            break;
        }
    }
    Ok((best, best_sum))
}

/// Object points (reference: not ground) lying within `tol` of the least-squares plane through
/// their 8 nearest reference-ground points (xy), per family: points that no filter, and no human
/// editor of a reference, can tell from the ground by height. A check of the suite's labels.
pub fn near_ground_objects(tiles: &[Tile], tol: f64) -> [(usize, usize); 6] {
    use kiddo::{ImmutableKdTree, SquaredEuclidean};
    let per: Vec<(Kind, usize, usize)> = tiles
        .par_iter()
        .map(|t| {
            let g: Vec<[f64; 3]> = t
                .positions
                .iter()
                .zip(&t.ground)
                .filter(|(_, g)| **g)
                .map(|(p, _)| *p)
                .collect();
            let objects = t.ground.iter().filter(|g| !**g).count();
            if g.len() < 8 {
                return (t.kind, 0, objects);
            }
            let xy: Vec<[f64; 2]> = g.iter().map(|p| [p[0], p[1]]).collect();
            let Ok(tree) = ImmutableKdTree::<f64, 2>::new_from_slice(&xy) else {
                return (t.kind, 0, objects);
            };
            let k = std::num::NonZeroUsize::new(8).unwrap_or(std::num::NonZeroUsize::MIN);
            let near = t
                .positions
                .iter()
                .zip(&t.ground)
                .filter(|(_, g)| !**g)
                .filter(|(p, _)| {
                    let nb = tree
                        .query(&[p[0], p[1]])
                        .nearest_n::<SquaredEuclidean<f64>>(k)
                        .execute();
                    crate::algo::ground::local_plane(p, nb.iter().map(|r| g[r.item as usize]))
                        .is_some_and(|(h, _)| (p[2] - h).abs() <= tol)
                })
                .count();
            (t.kind, near, objects)
        })
        .collect();
    let mut out = [(0, 0); 6];
    for (kind, near, objects) in per {
        if let Some(i) = KINDS.iter().position(|k| *k == kind) {
            out[i].0 += near;
            out[i].1 += objects;
        }
    }
    out
}

//! Downsampling: voxel grid (Open3D `voxel_down_sample` semantics), nearest-to-centroid voxel,
//! uniform, random and farthest-point sampling.
//!
//! Non-finite points (NaN/inf) are ignored everywhere: they belong to no voxel and are never selected.

use rayon::prelude::*;
use serde::Deserialize;

use super::spatial::{CHUNK, SplitMix64, VoxelGrid, dist2, is_finite3, pack_key, unpack_key};
use super::{AlgoError, Progress};

/// Points grouped by voxel, in CSR form (O(n) memory): group `g` holds the input indices
/// `indices[offsets[g]..offsets[g + 1]]`, ascending. Groups are ordered by voxel key (x, y, z
/// lexicographic), so the output order is deterministic (Open3D's is hash order).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Groups {
    pub offsets: Vec<usize>,
    pub indices: Vec<u32>,
    /// The voxel key of each group (relative to the grid origin, so every component is ≥ 0).
    pub keys: Vec<[i64; 3]>,
    /// The grid that produced the groups; `None` when there was no finite point.
    pub grid: Option<VoxelGrid>,
}

impl Groups {
    /// Number of groups (output voxels).
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Input indices of group `g`, ascending.
    pub fn group(&self, g: usize) -> &[u32] {
        &self.indices[self.offsets[g]..self.offsets[g + 1]]
    }

    fn empty() -> Groups {
        Groups {
            offsets: vec![0],
            ..Groups::default()
        }
    }
}

/// Groups the finite points by Open3D's voxel grid: origin = min_bound − voxel/2 (min over finite
/// points), key = floor((p − origin) / voxel).
pub fn voxel_groups(
    positions: &[[f64; 3]],
    voxel_size: f64,
    progress: &dyn Progress,
) -> Result<Groups, AlgoError> {
    let Some(grid) = VoxelGrid::open3d(positions, voxel_size)? else {
        return Ok(Groups::empty());
    };
    group_by_grid(positions, grid, progress)
}

/// Groups the finite points by an explicit grid (keys must come out non-negative and below 2^32,
/// which holds for any grid whose origin is at or below the minimum and passed Open3D's size check).
pub fn group_by_grid(
    positions: &[[f64; 3]],
    grid: VoxelGrid,
    progress: &dyn Progress,
) -> Result<Groups, AlgoError> {
    if positions.len() > u32::MAX as usize {
        return Err(AlgoError::InvalidInput(format!(
            "too many points: {}",
            positions.len()
        )));
    }
    progress.report(0.0, "voxel keys");
    // One u128 per point (key, index): sorting it gives groups by key with indices ascending inside,
    // with no hash map and no per-group allocation. Written in place (16 B per point, not twice
    // that for per-chunk vectors and their concatenation); a non-finite point gets `SKIP`, which
    // sorts last and is cut off (no real entry is all ones: its index would be u32::MAX).
    const SKIP: u128 = u128::MAX;
    let mut packed = vec![SKIP; positions.len()];
    packed
        .par_chunks_mut(CHUNK)
        .zip(positions.par_chunks(CHUNK))
        .enumerate()
        .try_for_each(|(c, (out, chunk))| {
            progress.check()?;
            let base = c * CHUNK;
            for (j, (o, p)) in out.iter_mut().zip(chunk).enumerate() {
                if is_finite3(p) {
                    let k = grid.key(p);
                    if k.iter().any(|&x| !(0..=u32::MAX as i64).contains(&x)) {
                        return Err(AlgoError::InvalidInput(
                            "point outside the voxel grid".into(),
                        ));
                    }
                    *o = pack_key(&k, (base + j) as u32);
                }
            }
            Ok(())
        })?;
    progress.check()?;
    progress.report(0.4, "voxel sort");
    packed.par_sort_unstable();
    let finite = packed.partition_point(|&pk| pk != SKIP);
    packed.truncate(finite);
    progress.check()?;
    let mut offsets = Vec::new();
    let mut keys = Vec::new();
    let mut indices = Vec::with_capacity(packed.len());
    let mut last: Option<u128> = None;
    for (pos, &pk) in packed.iter().enumerate() {
        let kbits = pk >> 32;
        if last != Some(kbits) {
            offsets.push(pos);
            keys.push(unpack_key(pk).0);
            last = Some(kbits);
        }
        indices.push(pk as u32);
    }
    offsets.push(indices.len());
    progress.report(1.0, "voxel groups");
    Ok(Groups {
        offsets,
        indices,
        keys,
        grid: Some(grid),
    })
}

/// Mean of `values` over each group. Sums deviations from the group's first value, so large
/// offsets (UTM coordinates ≈ 5e5) cost no precision.
pub fn group_mean(values: &[f64], groups: &Groups) -> Vec<f64> {
    (0..groups.len())
        .into_par_iter()
        .map(|g| {
            let idx = groups.group(g);
            let r = values[idx[0] as usize];
            let s: f64 = idx.iter().map(|&i| values[i as usize] - r).sum();
            r + s / idx.len() as f64
        })
        .collect()
}

/// Mean of 3-vectors (positions, normals, colours) over each group, offset-safe like [`group_mean`].
pub fn group_mean3(values: &[[f64; 3]], groups: &Groups) -> Vec<[f64; 3]> {
    (0..groups.len())
        .into_par_iter()
        .map(|g| {
            let idx = groups.group(g);
            let r = values[idx[0] as usize];
            let mut s = [0.0; 3];
            for &i in idx {
                let v = values[i as usize];
                s[0] += v[0] - r[0];
                s[1] += v[1] - r[1];
                s[2] += v[2] - r[2];
            }
            let n = idx.len() as f64;
            [r[0] + s[0] / n, r[1] + s[1] / n, r[2] + s[2] / n]
        })
        .collect()
}

/// Scales each vector to unit length; zero or non-finite vectors are left as they are.
/// Averaged normals need this (Open3D's `voxel_down_sample` forgets to renormalise).
pub fn renormalize(normals: &mut [[f64; 3]]) {
    normals.par_iter_mut().for_each(|n| {
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        if len > 0.0 && len.is_finite() {
            n[0] /= len;
            n[1] /= len;
            n[2] /= len;
        }
    });
}

/// For each group, the input index of the point nearest the group's centroid (ties: lowest index).
/// Ordered like the groups.
pub fn nearest_to_centroid(positions: &[[f64; 3]], groups: &Groups) -> Vec<usize> {
    let centroids = group_mean3(positions, groups);
    (0..groups.len())
        .into_par_iter()
        .map(|g| {
            let c = &centroids[g];
            let mut best = (f64::INFINITY, usize::MAX);
            for &i in groups.group(g) {
                let d = dist2(&positions[i as usize], c);
                if d < best.0 {
                    best = (d, i as usize);
                }
            }
            best.1
        })
        .collect()
}

/// `voxelNearest`: the real point nearest each voxel centroid, ordered by voxel key.
pub fn voxel_nearest(
    positions: &[[f64; 3]],
    voxel_size: f64,
    progress: &dyn Progress,
) -> Result<Vec<usize>, AlgoError> {
    let groups = voxel_groups(positions, voxel_size, progress)?;
    Ok(nearest_to_centroid(positions, &groups))
}

/// `uniform(everyK)`: the input indices 0, k, 2k, … (Open3D's `uniform_down_sample`), skipping the
/// non-finite ones among them.
pub fn uniform(positions: &[[f64; 3]], every_k: usize) -> Result<Vec<usize>, AlgoError> {
    if every_k == 0 {
        return Err(AlgoError::InvalidInput("everyK must be >= 1, got 0".into()));
    }
    Ok((0..positions.len())
        .step_by(every_k)
        .filter(|&i| is_finite3(&positions[i]))
        .collect())
}

/// Parameters of [`random`].
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct RandomParams {
    /// Fraction of the finite points to keep, in [0, 1].
    pub ratio: f64,
    pub seed: u64,
}

impl Default for RandomParams {
    fn default() -> Self {
        RandomParams {
            ratio: 0.5,
            seed: 0,
        }
    }
}

/// `random(ratio, seed)`: keeps `floor(ratio · finite_count)` finite points chosen uniformly without
/// replacement (partial Fisher–Yates), returned in ascending input order. Deterministic per seed.
pub fn random(positions: &[[f64; 3]], params: RandomParams) -> Result<Vec<usize>, AlgoError> {
    let RandomParams { ratio, seed } = params;
    if !(0.0..=1.0).contains(&ratio) {
        return Err(AlgoError::InvalidInput(format!(
            "ratio must be in [0, 1], got {ratio}"
        )));
    }
    let mut idx: Vec<usize> = (0..positions.len())
        .filter(|&i| is_finite3(&positions[i]))
        .collect();
    let m = ((ratio * idx.len() as f64).floor() as usize).min(idx.len());
    let mut rng = SplitMix64(seed);
    for i in 0..m {
        let j = i + rng.below(idx.len() - i);
        idx.swap(i, j);
    }
    idx.truncate(m);
    idx.sort_unstable();
    Ok(idx)
}

/// Parameters of [`farthest_point`].
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct FarthestParams {
    /// Number of points to keep (capped at the number of finite points).
    pub count: usize,
    /// `None`: start at the first finite point (Open3D's `start_index = 0`); `Some(s)`: a finite
    /// point drawn with seed `s`.
    pub seed: Option<u64>,
}

/// Farthest-point sampling (Open3D `farthest_point_down_sample`): repeatedly adds the point whose
/// distance to the selected set is largest (ties: lowest index). Returns indices in selection order.
/// O(n · count) time, O(n) memory; the distance update is parallel.
pub fn farthest_point(
    positions: &[[f64; 3]],
    params: FarthestParams,
    progress: &dyn Progress,
) -> Result<Vec<usize>, AlgoError> {
    let finite: Vec<usize> = (0..positions.len())
        .filter(|&i| is_finite3(&positions[i]))
        .collect();
    let count = params.count.min(finite.len());
    if count == 0 {
        return Ok(Vec::new());
    }
    let start = match params.seed {
        None => 0,
        Some(s) => SplitMix64(s).below(finite.len()),
    };
    let pts: Vec<[f64; 3]> = finite.iter().map(|&i| positions[i]).collect();
    let mut dist = vec![f64::INFINITY; pts.len()];
    let mut out = Vec::with_capacity(count);
    let mut cur = start;
    for s in 0..count {
        out.push(finite[cur]);
        // Below any real distance, so a selected point is never picked again (even among duplicates).
        dist[cur] = -1.0;
        if s + 1 == count {
            break;
        }
        if s.is_multiple_of(16) {
            progress.check()?;
            progress.report(s as f64 / count as f64, "farthest point");
        }
        let c = pts[cur];
        // Update the distance to the selected set and find the arg-max in one parallel pass;
        // the reduction prefers the lower index on ties so the result does not depend on threads.
        let best = dist
            .par_chunks_mut(CHUNK)
            .zip(pts.par_chunks(CHUNK))
            .enumerate()
            .map(|(ci, (dc, pc))| {
                let mut best = (f64::NEG_INFINITY, usize::MAX);
                for (j, (d, p)) in dc.iter_mut().zip(pc).enumerate() {
                    let e = dist2(p, &c);
                    if e < *d {
                        *d = e;
                    }
                    if *d > best.0 {
                        best = (*d, ci * CHUNK + j);
                    }
                }
                best
            })
            .reduce(
                || (f64::NEG_INFINITY, usize::MAX),
                |a, b| {
                    if b.0 > a.0 || (b.0 == a.0 && b.1 < a.1) {
                        b
                    } else {
                        a
                    }
                },
            );
        cur = best.1;
    }
    Ok(out)
}

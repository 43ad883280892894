//! Spatial indexing shared by all algorithms: kd-trees (kiddo ImmutableKdTree) and voxel hashing.
//! Pure math: no io, tokio, sqlx or axum.
//!
//! Distance semantics follow Open3D (nanoflann): squared distances are `dx²+dy²+dz²` computed in
//! f64 on the raw coordinates, and every radius test is strict (`d² < r²`). Non-finite points
//! (NaN/inf in any coordinate) are never put in the index, so they are never anyone's neighbour.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use super::{AlgoError, Progress};

/// Points per parallel work unit. Large enough to amortise rayon overhead, small enough that
/// a chunk of radius queries stays well under the ~50 ms cancel-check budget.
pub const CHUNK: usize = 2048;

/// True when all three coordinates are finite.
#[inline]
pub fn is_finite3(p: &[f64; 3]) -> bool {
    p[0].is_finite() && p[1].is_finite() && p[2].is_finite()
}

/// Squared Euclidean distance, summed in x, y, z order like nanoflann so results match Open3D bit for bit.
#[inline]
pub fn dist2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}

/// One neighbour: the ORIGINAL index of the point in the input slice and its squared distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbor {
    pub index: usize,
    pub dist2: f64,
}

/// A kd-tree over the finite points of a slice. Tree items are positions in `finite`, which maps
/// them back to indices in the caller's slice.
pub struct KdIndex {
    tree: Option<ImmutableKdTree<f64, 3>>,
    finite: Vec<u32>,
}

impl KdIndex {
    /// Builds the index over the finite points of `positions`.
    /// Fails only if there are more than `u32::MAX` points (kiddo stores u32 items).
    pub fn new(positions: &[[f64; 3]]) -> Result<KdIndex, AlgoError> {
        if positions.len() > u32::MAX as usize {
            return Err(AlgoError::InvalidInput(format!(
                "too many points for the kd-tree: {}",
                positions.len()
            )));
        }
        let finite: Vec<u32> = (0..positions.len())
            .filter(|&i| is_finite3(&positions[i]))
            .map(|i| i as u32)
            .collect();
        if finite.is_empty() {
            return Ok(KdIndex { tree: None, finite });
        }
        let tree = if finite.len() == positions.len() {
            ImmutableKdTree::new_from_slice(positions)
        } else {
            let pts: Vec<[f64; 3]> = finite.iter().map(|&i| positions[i as usize]).collect();
            ImmutableKdTree::new_from_slice(&pts)
        }
        .map_err(|e| AlgoError::InvalidInput(format!("kd-tree construction failed: {e:?}")))?;
        Ok(KdIndex {
            tree: Some(tree),
            finite,
        })
    }

    /// Number of indexed (finite) points.
    pub fn len(&self) -> usize {
        self.finite.len()
    }

    pub fn is_empty(&self) -> bool {
        self.finite.is_empty()
    }

    /// Original indices of the finite points, ascending.
    pub fn finite_indices(&self) -> &[u32] {
        &self.finite
    }

    #[inline]
    fn orig(&self, item: u32) -> usize {
        self.finite[item as usize] as usize
    }

    /// The `k` nearest indexed points to `q` (the query point itself included if indexed),
    /// ascending by distance, written into `out` (cleared first).
    pub fn knn(&self, q: &[f64; 3], k: usize, out: &mut Vec<Neighbor>) {
        out.clear();
        let (Some(tree), Some(k)) = (&self.tree, NonZeroUsize::new(k.min(self.finite.len())))
        else {
            return;
        };
        let res = tree
            .query(q)
            .nearest_n::<SquaredEuclidean<f64>>(k)
            .execute();
        out.extend(res.iter().map(|r| Neighbor {
            index: self.orig(r.item),
            dist2: r.distance,
        }));
    }

    /// Open3D's hybrid search: the `k` nearest, truncated to those with `d < radius`, ascending.
    pub fn hybrid(&self, q: &[f64; 3], k: usize, radius: f64, out: &mut Vec<Neighbor>) {
        self.knn(q, k, out);
        let r2 = radius * radius;
        // Open3D truncates with lower_bound(r²) on the sorted distances: keeps d² < r².
        let keep = out.partition_point(|n| n.dist2 < r2);
        out.truncate(keep);
    }

    /// Calls `f(original_index, d²)` for every indexed point with `d < radius`, in no particular order.
    #[inline]
    pub fn radius_visit(&self, q: &[f64; 3], radius: f64, mut f: impl FnMut(usize, f64)) {
        let Some(tree) = &self.tree else { return };
        if radius.is_nan() || radius <= 0.0 {
            return;
        }
        let r2 = radius * radius;
        tree.query(q)
            .within::<SquaredEuclidean<f64>>(r2)
            .unsorted()
            .exclusive_boundaries()
            .visit(|r| f(self.finite[r.item as usize] as usize, r.distance));
    }

    /// Number of indexed points with `d < radius` (the query point itself counts if indexed).
    #[inline]
    pub fn radius_count(&self, q: &[f64; 3], radius: f64) -> usize {
        let mut n = 0usize;
        self.radius_visit(q, radius, |_, _| n += 1);
        n
    }

    /// All indexed points with `d < radius`, ascending by distance then index, into `out`.
    pub fn radius(&self, q: &[f64; 3], radius: f64, out: &mut Vec<Neighbor>) {
        out.clear();
        self.radius_visit(q, radius, |index, dist2| {
            out.push(Neighbor { index, dist2 })
        });
        out.sort_unstable_by(|a, b| a.dist2.total_cmp(&b.dist2).then(a.index.cmp(&b.index)));
    }

    /// The nearest indexed point to `q`, if any.
    pub fn nearest(&self, q: &[f64; 3]) -> Option<Neighbor> {
        let tree = self.tree.as_ref()?;
        let r = tree
            .query(q)
            .nearest_one::<SquaredEuclidean<f64>>()
            .execute();
        Some(Neighbor {
            index: self.orig(r.item),
            dist2: r.distance,
        })
    }
}

/// Runs `f(i)` for every `i` in `0..n` in parallel chunks of [`CHUNK`], collecting the results in
/// order. Checks `progress` once per chunk and reports the fraction done under `stage`.
pub fn par_map_indexed<T, F>(
    n: usize,
    progress: &dyn Progress,
    stage: &str,
    f: F,
) -> Result<Vec<T>, AlgoError>
where
    T: Send,
    F: Fn(usize) -> T + Sync,
{
    use std::sync::atomic::{AtomicUsize, Ordering};
    let done = AtomicUsize::new(0);
    let chunks: Vec<Vec<T>> = (0..n.div_ceil(CHUNK))
        .into_par_iter()
        .map(|c| {
            progress.check()?;
            let lo = c * CHUNK;
            let hi = (lo + CHUNK).min(n);
            let v: Vec<T> = (lo..hi).map(&f).collect();
            let d = done.fetch_add(hi - lo, Ordering::Relaxed) + (hi - lo);
            progress.report(d as f64 / n as f64, stage);
            Ok(v)
        })
        .collect::<Result<_, AlgoError>>()?;
    let mut out = Vec::with_capacity(n);
    for c in chunks {
        out.extend(c);
    }
    Ok(out)
}

/// Voxel grid geometry: Open3D's `origin = min_bound − voxel/2` and `key = floor((p − origin) / voxel)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelGrid {
    pub origin: [f64; 3],
    pub size: f64,
}

impl VoxelGrid {
    /// The grid Open3D's `voxel_down_sample` uses for these points (min over finite points).
    /// `Ok(None)` if there is no finite point. Errors on a bad size, or a grid too fine for i32 keys
    /// (Open3D's "voxel_size is too small" check).
    pub fn open3d(positions: &[[f64; 3]], size: f64) -> Result<Option<VoxelGrid>, AlgoError> {
        if !(size.is_finite() && size > 0.0) {
            return Err(AlgoError::InvalidInput(format!(
                "voxelSize must be > 0, got {size}"
            )));
        }
        let Some((lo, hi)) = finite_bounds(positions) else {
            return Ok(None);
        };
        let half = size * 0.5;
        let origin = [lo[0] - half, lo[1] - half, lo[2] - half];
        let extent = (0..3)
            .map(|a| (hi[a] + half) - origin[a])
            .fold(0.0, f64::max);
        if size * (i32::MAX as f64) < extent {
            return Err(AlgoError::InvalidInput(format!(
                "voxelSize {size} is too small for a cloud of extent {extent}"
            )));
        }
        Ok(Some(VoxelGrid { origin, size }))
    }

    /// Voxel key of a (finite) point. Divides rather than multiplying by the inverse, as Open3D does,
    /// so points on voxel boundaries land in the same voxel.
    #[inline]
    pub fn key(&self, p: &[f64; 3]) -> [i64; 3] {
        [
            ((p[0] - self.origin[0]) / self.size).floor() as i64,
            ((p[1] - self.origin[1]) / self.size).floor() as i64,
            ((p[2] - self.origin[2]) / self.size).floor() as i64,
        ]
    }

    /// The corner of voxel `key` with the smallest coordinates.
    #[inline]
    pub fn corner(&self, key: &[i64; 3]) -> [f64; 3] {
        [
            self.origin[0] + key[0] as f64 * self.size,
            self.origin[1] + key[1] as f64 * self.size,
            self.origin[2] + key[2] as f64 * self.size,
        ]
    }
}

/// Packs a non-negative voxel key (each component < 2^32) and a point index into one sortable u128,
/// ordered by key (x, y, z lexicographic) then index.
#[inline]
pub fn pack_key(key: &[i64; 3], index: u32) -> u128 {
    ((key[0] as u32 as u128) << 96)
        | ((key[1] as u32 as u128) << 64)
        | ((key[2] as u32 as u128) << 32)
        | index as u128
}

/// Inverse of [`pack_key`].
#[inline]
pub fn unpack_key(packed: u128) -> ([i64; 3], u32) {
    (
        [
            (packed >> 96) as u32 as i64,
            (packed >> 64) as u32 as i64,
            (packed >> 32) as u32 as i64,
        ],
        packed as u32,
    )
}

/// Min and max corners over the finite points, or `None` if there are none.
pub fn finite_bounds(positions: &[[f64; 3]]) -> Option<([f64; 3], [f64; 3])> {
    positions
        .par_iter()
        .filter(|p| is_finite3(p))
        .fold(
            || None,
            |acc: Option<([f64; 3], [f64; 3])>, p| {
                Some(match acc {
                    None => (*p, *p),
                    Some((lo, hi)) => (
                        [lo[0].min(p[0]), lo[1].min(p[1]), lo[2].min(p[2])],
                        [hi[0].max(p[0]), hi[1].max(p[1]), hi[2].max(p[2])],
                    ),
                })
            },
        )
        .reduce(
            || None,
            |a, b| match (a, b) {
                (None, x) | (x, None) => x,
                (Some((l1, h1)), Some((l2, h2))) => Some((
                    [l1[0].min(l2[0]), l1[1].min(l2[1]), l1[2].min(l2[2])],
                    [h1[0].max(h2[0]), h1[1].max(h2[1]), h1[2].max(h2[2])],
                )),
            },
        )
}

/// SplitMix64: a tiny, portable, seedable generator. Used instead of `rand`'s `SmallRng`, whose
/// stream is documented as not portable across versions, so a seed gives the same answer forever.
#[derive(Debug, Clone)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (n > 0), by Lemire's multiply-shift (bias < n/2^64, irrelevant here).
    #[inline]
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }
}

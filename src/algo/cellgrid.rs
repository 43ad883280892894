//! A uniform grid of cubic cells for fixed-radius queries over every point (DBSCAN): the finite
//! points sorted by cell, each cell's tight bounding box, and the cells near a cell found by
//! walking the sorted cell keys. No hash map and no neighbour list is stored: O(n) memory.
//!
//! Exactness does not rest on the cell geometry: callers prune and accept with the cells' actual
//! bounding boxes (whose bounds are exact for f64 `dist2`, see `spatial::box_min2`), and the cell
//! walk only has to be generous enough to reach every cell that can hold a point within the radius.

use std::sync::atomic::{AtomicUsize, Ordering};

use rayon::prelude::*;

use super::spatial::{box_box_min2, finite_bounds, is_finite3};
use super::{AlgoError, Progress};

/// Most bits per axis of a cell key; a key packs x, y, z into one u64.
const MAX_BITS: u32 = 21;
/// Points per parallel work unit (whole columns of cells are never split).
const CHUNK_POINTS: usize = 4096;

/// The finite points of a cloud sorted by cell, for queries of one radius.
pub struct CellGrid {
    /// Finite points, cell by cell (a point's position here is its "slot").
    pts: Vec<[f64; 3]>,
    /// Original index of each slot.
    ids: Vec<u32>,
    /// First slot of each cell, plus the end.
    cell_start: Vec<u32>,
    /// Packed (x, y, z) key of each cell, ascending.
    cell_key: Vec<u64>,
    /// Tight bounding box of each cell's points: [lo, hi].
    cell_box: Vec<[[f64; 3]; 2]>,
    /// Packed (x, y) of each column (cells sharing x and y), ascending.
    col_key: Vec<u64>,
    /// First cell of each column, plus the end.
    col_start: Vec<u32>,
    /// Column ranges `[lo, hi)` of the parallel work units.
    chunks: Vec<(usize, usize)>,
    /// Cells whose keys differ by more than this on some axis hold no pair within the radius.
    reach: u64,
    /// Bits of y in a column key (x above them).
    ybits: u32,
    /// The z bits of a cell key (x, y above them).
    zmask: u64,
    r2: f64,
}

/// The tight bounding box `[lo, hi]` of `pts`; inverted (lo = +inf, hi = −inf) when empty, so
/// every box distance to it is infinite.
pub fn tight_box(pts: &[[f64; 3]]) -> [[f64; 3]; 2] {
    let mut b = [[f64::INFINITY; 3], [f64::NEG_INFINITY; 3]];
    for p in pts {
        for a in 0..3 {
            b[0][a] = b[0][a].min(p[a]);
            b[1][a] = b[1][a].max(p[a]);
        }
    }
    b
}

/// Bits needed to hold `v`.
fn bits_for(v: u64) -> u32 {
    64 - v.leading_zeros()
}

/// Sorts `keys` ascending, carrying `idx` along, by an LSD radix sort over the low `bits` bits:
/// stable (equal keys keep their input order) and O(n) per digit.
fn radix_sort(keys: &mut Vec<u64>, idx: &mut Vec<u32>, bits: u32) {
    // As few passes of at most 12-bit digits as cover the key (a 24-bit key takes two passes,
    // not three of 11 bits); 4096 counters still fit in L1.
    let passes = bits.div_ceil(12).max(1);
    let digit_bits = bits.div_ceil(passes).max(1);
    let n = keys.len();
    let (mut k2, mut i2) = (vec![0u64; n], vec![0u32; n]);
    let mut count = vec![0usize; 1 << digit_bits];
    let mut shift = 0;
    while shift < bits {
        let digit = |k: u64| ((k >> shift) & ((1 << digit_bits) - 1)) as usize;
        count.iter_mut().for_each(|c| *c = 0);
        for &k in keys.iter() {
            count[digit(k)] += 1;
        }
        if count.contains(&n) {
            shift += digit_bits;
            continue;
        }
        let mut sum = 0;
        for c in count.iter_mut() {
            let t = *c;
            *c = sum;
            sum += t;
        }
        for (&k, &i) in keys.iter().zip(idx.iter()) {
            let d = digit(k);
            k2[count[d]] = k;
            i2[count[d]] = i;
            count[d] += 1;
        }
        std::mem::swap(keys, &mut k2);
        std::mem::swap(idx, &mut i2);
        shift += digit_bits;
    }
}

impl CellGrid {
    /// Sorts the finite points of `positions` into cells of side `radius / √3` (so the points of
    /// one cell are pairwise within the radius, up to rounding), coarser only when the cloud would
    /// need more than 2^21 cells along an axis.
    pub fn new(positions: &[[f64; 3]], radius: f64) -> Result<CellGrid, AlgoError> {
        if !(radius.is_finite() && radius > 0.0) {
            return Err(AlgoError::InvalidInput(format!(
                "radius must be > 0, got {radius}"
            )));
        }
        if positions.len() >= u32::MAX as usize {
            return Err(AlgoError::InvalidInput(format!(
                "too many points: {}",
                positions.len()
            )));
        }
        let r2 = radius * radius;
        let Some((lo, hi)) = finite_bounds(positions) else {
            return Ok(CellGrid {
                pts: Vec::new(),
                ids: Vec::new(),
                cell_start: vec![0],
                cell_key: Vec::new(),
                cell_box: Vec::new(),
                col_key: Vec::new(),
                col_start: vec![0],
                chunks: Vec::new(),
                reach: 1,
                ybits: 0,
                zmask: 0,
                r2,
            });
        };
        let extent = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
        let side = (radius / 3f64.sqrt()).max(extent / ((1u64 << MAX_BITS) - 16) as f64);
        // Two points closer than the radius are less than radius/side (≤ √3) cells apart on every
        // axis; the rounding of the keys (relative 2^-52 of at most 2^21) cannot add a whole cell,
        // so floor-keys differ by at most floor(radius/side + tiny) + 1.
        let reach = (radius / side * (1.0 + 1e-9)).floor() as u64 + 1;
        // Keys are offset by `reach` and every field holds key + reach, so neighbour keys never
        // underflow or carry into the next field. The largest key is the key of the maximum.
        let raw = |v: f64, a: usize| ((v - lo[a]) / side).floor().max(0.0) as u64;
        let top = [raw(hi[0], 0), raw(hi[1], 1), raw(hi[2], 2)].map(|t| t + reach);
        let [xb, yb, zb] = top.map(|t| bits_for(t + reach));
        let axis_key = |v: f64, a: usize| (raw(v, a) + reach).min(top[a]);
        // Two indexed collects: an unzip of a filtered parallel iterator costs several times more.
        let mut ids: Vec<u32> = (0..positions.len() as u32)
            .into_par_iter()
            .filter(|&i| is_finite3(&positions[i as usize]))
            .collect();
        let mut keys: Vec<u64> = ids
            .par_iter()
            .map(|&i| {
                let p = &positions[i as usize];
                (axis_key(p[0], 0) << (yb + zb)) | (axis_key(p[1], 1) << zb) | axis_key(p[2], 2)
            })
            .collect();
        radix_sort(&mut keys, &mut ids, xb + yb + zb);
        let pts: Vec<[f64; 3]> = ids.par_iter().map(|&i| positions[i as usize]).collect();
        let mut cell_start = Vec::new();
        let mut cell_key = Vec::new();
        for (s, &k) in keys.iter().enumerate() {
            if cell_key.last() != Some(&k) {
                cell_key.push(k);
                cell_start.push(s as u32);
            }
        }
        cell_start.push(keys.len() as u32);
        drop(keys);
        let cell_box: Vec<[[f64; 3]; 2]> = cell_start
            .par_windows(2)
            .map(|w| tight_box(&pts[w[0] as usize..w[1] as usize]))
            .collect();
        let mut col_key = Vec::new();
        let mut col_start = Vec::new();
        for (c, &k) in cell_key.iter().enumerate() {
            if col_key.last() != Some(&(k >> zb)) {
                col_key.push(k >> zb);
                col_start.push(c as u32);
            }
        }
        col_start.push(cell_key.len() as u32);
        let mut chunks = Vec::new();
        let mut first = 0;
        for col in 0..col_key.len() {
            let slots =
                cell_start[col_start[col + 1] as usize] - cell_start[col_start[first] as usize];
            if slots as usize >= CHUNK_POINTS {
                chunks.push((first, col + 1));
                first = col + 1;
            }
        }
        if first < col_key.len() {
            chunks.push((first, col_key.len()));
        }
        Ok(CellGrid {
            pts,
            ids,
            cell_start,
            cell_key,
            cell_box,
            col_key,
            col_start,
            chunks,
            reach,
            ybits: yb,
            zmask: (1 << zb) - 1,
            r2,
        })
    }

    /// The finite points in slot (cell) order.
    pub fn points(&self) -> &[[f64; 3]] {
        &self.pts
    }

    /// The original index of each slot.
    pub fn slot_ids(&self) -> &[u32] {
        &self.ids
    }

    pub fn cell_count(&self) -> usize {
        self.cell_key.len()
    }

    /// Slot range `[lo, hi)` of cell `c`.
    #[inline]
    pub fn cell_range(&self, c: usize) -> (usize, usize) {
        (self.cell_start[c] as usize, self.cell_start[c + 1] as usize)
    }

    /// Tight bounding box of cell `c`'s points.
    #[inline]
    pub fn cell_box(&self, c: usize) -> &[[f64; 3]; 2] {
        &self.cell_box[c]
    }

    /// Reorders the slots of every cell so the flagged ones (by slot) come first, keeping the order
    /// within each group; returns the number of flagged slots per cell. Cells and boxes unchanged.
    pub fn flagged_first(&mut self, flag: &[bool]) -> Vec<u32> {
        let w = &self.cell_start;
        let counts: Vec<u32> = (0..self.cell_key.len())
            .into_par_iter()
            .map(|c| {
                flag[w[c] as usize..w[c + 1] as usize]
                    .iter()
                    .filter(|&&f| f)
                    .count() as u32
            })
            .collect();
        let order: Vec<u32> = (0..self.cell_key.len())
            .into_par_iter()
            .flat_map_iter(|c| {
                let (lo, hi) = (w[c] as usize, w[c + 1] as usize);
                let first = (lo..hi).filter(|&s| flag[s]);
                first
                    .chain((lo..hi).filter(|&s| !flag[s]))
                    .map(|s| s as u32)
            })
            .collect();
        // Permuted in place (slot `order[t]` moves to `t`), not gathered into second copies: the
        // points are most of the grid's memory.
        let mut dest = vec![0u32; order.len()];
        for (t, &s) in order.iter().enumerate() {
            dest[s as usize] = t as u32;
        }
        drop(order);
        let m = dest.len();
        self.pts = super::spatial::to_original(std::mem::take(&mut self.pts), &dest, m, [0.0; 3]);
        self.ids = super::spatial::to_original(std::mem::take(&mut self.ids), &dest, m, 0);
        counts
    }

    /// Runs `f(cell, near, out)` for every cell in parallel units of whole columns; `f` pushes
    /// its results (any number) to `out`, and the results come back concatenated in cell order.
    /// `near` lists, for the cells with `wants(cell)` (empty otherwise), the cell itself first and
    /// then every other cell `b` with `keep(cell, b)` whose box is closer than the radius to its
    /// box: every point within the radius of a point of `cell` is in one of the cells kept. The
    /// nearer columns come first (counts reach their cap soonest).
    /// Checks `progress` once per unit and reports the fraction of slots done under `stage`.
    pub fn par_map_cells<T, W, K, F>(
        &self,
        progress: &dyn Progress,
        stage: &str,
        wants: W,
        keep: K,
        f: F,
    ) -> Result<Vec<T>, AlgoError>
    where
        T: Send,
        W: Fn(usize) -> bool + Sync,
        K: Fn(usize, usize) -> bool + Sync,
        F: Fn(usize, &[u32], &mut Vec<T>) + Sync,
    {
        let m = self.pts.len().max(1);
        let done = AtomicUsize::new(0);
        let mut all = Vec::new();
        super::spatial::in_waves(self.chunks.len(), &mut all, |u| {
            let (c0, c1) = self.chunks[u];
            progress.check()?;
            let mut out = Vec::new();
            let mut walk = Walk::new(self, c0);
            let mut near = Vec::new();
            for col in c0..c1 {
                walk.column(self, col);
                for c in self.col_start[col] as usize..self.col_start[col + 1] as usize {
                    near.clear();
                    if wants(c) {
                        walk.cells_near(self, c, &keep, &mut near);
                    }
                    f(c, &near, &mut out);
                }
            }
            let slots = self.cell_start[self.col_start[c1] as usize]
                - self.cell_start[self.col_start[c0] as usize];
            let d = done.fetch_add(slots as usize, Ordering::Relaxed) + slots as usize;
            progress.report(d as f64 / m as f64, stage);
            Ok(out)
        })?;
        Ok(all)
    }

    /// Reorders per-slot results into ORIGINAL index order, with `missing` for non-finite points.
    pub fn slots_to_original<T: Clone>(&self, by_slot: Vec<T>, n: usize, missing: T) -> Vec<T> {
        super::spatial::to_original(by_slot, &self.ids, n, missing)
    }
}

/// The state of walking the columns of one work unit in key order: every lookup target only grows,
/// so each pointer moves forward and finding the neighbours costs O(1) amortised per cell.
struct Walk {
    /// Per x offset (nearest first, see `dx_order`), the first column not below the current
    /// column's lowest neighbour key.
    col_ptr: Vec<usize>,
    /// x offsets + reach, nearest first: 0, −1, +1, −2, +2…
    dx_order: Vec<u64>,
    /// The current column's neighbour columns: (next candidate cell, end cell).
    cols: Vec<(usize, usize)>,
}

impl Walk {
    fn new(g: &CellGrid, first_col: usize) -> Walk {
        let ck = g.col_key[first_col];
        let (x, y) = (ck >> g.ybits, ck & ((1 << g.ybits) - 1));
        let mut dx_order = vec![g.reach];
        for d in 1..=g.reach {
            dx_order.push(g.reach - d);
            dx_order.push(g.reach + d);
        }
        let col_ptr = dx_order
            .iter()
            .map(|&dx| {
                let target = ((x + dx - g.reach) << g.ybits) | (y - g.reach);
                g.col_key.partition_point(|&k| k < target)
            })
            .collect();
        Walk {
            col_ptr,
            dx_order,
            cols: Vec::new(),
        }
    }

    /// Finds the neighbour columns of column `col` (columns must come in ascending order).
    fn column(&mut self, g: &CellGrid, col: usize) {
        let ck = g.col_key[col];
        let ymask = (1 << g.ybits) - 1;
        let (x, y) = (ck >> g.ybits, ck & ymask);
        self.cols.clear();
        for (&dx, ptr) in self.dx_order.iter().zip(self.col_ptr.iter_mut()) {
            let xx = (x + dx - g.reach) << g.ybits;
            let (lo, hi) = (xx | (y - g.reach), xx | (y + g.reach));
            while *ptr < g.col_key.len() && g.col_key[*ptr] < lo {
                *ptr += 1;
            }
            let mut j = *ptr;
            while j < g.col_key.len() && g.col_key[j] <= hi {
                self.cols
                    .push((g.col_start[j] as usize, g.col_start[j + 1] as usize));
                j += 1;
            }
        }
    }

    /// The cells near cell `c` of the current column (cells must come in ascending order).
    #[inline]
    fn cells_near(
        &mut self,
        g: &CellGrid,
        c: usize,
        keep: &impl Fn(usize, usize) -> bool,
        out: &mut Vec<u32>,
    ) {
        let z = g.cell_key[c] & g.zmask;
        let b = &g.cell_box[c];
        out.push(c as u32);
        for (next, end) in self.cols.iter_mut() {
            while *next < *end && (g.cell_key[*next] & g.zmask) + g.reach < z {
                *next += 1;
            }
            let mut q = *next;
            while q < *end && (g.cell_key[q] & g.zmask) <= z + g.reach {
                if q != c && keep(c, q) && box_box_min2(b, &g.cell_box[q]) < g.r2 {
                    out.push(q as u32);
                }
                q += 1;
            }
        }
    }
}

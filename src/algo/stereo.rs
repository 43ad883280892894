//! Semi-global matching (Hirschmüller 2008) on a rectified pair: 9×7 census transform, Hamming cost
//! averaged over a `block_size` box, 8 aggregation paths with P1/P2 penalties, winner-take-all with a
//! uniqueness test, parabola subpixel refinement, left-right consistency check (the right disparity
//! is read off the same aggregated volume), and an optional 3×3 median filter.
//!
//! Memory: the matching cost is one u8 per (pixel, disparity) and the aggregated sum one u16, so
//! 3·W·H·D bytes plus a few rows of path buffers. Rows (horizontal paths) or pixels within a row
//! (vertical and diagonal paths) run in parallel with rayon.

use rayon::prelude::*;

use super::{AlgoError, Progress};

/// Census window: 9 wide, 7 high, 62 neighbours (fits a u64).
const CENSUS_W: usize = 9;
const CENSUS_H: usize = 7;

/// Largest matching cost: the Hamming distance (0..62) in quarter bits.
pub const MAX_COST: u16 = 62 * 4;

/// SGM settings. Costs (P1, P2) are in the matching cost's unit: a quarter bit of mean Hamming distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SgmParams {
    pub min_disparity: usize,
    pub num_disparities: usize,
    /// Odd side of the box over which Hamming distances are averaged (1 = per pixel).
    pub block_size: usize,
    /// Penalty for a disparity change of one pixel between neighbours.
    pub p1: u16,
    /// Penalty for larger changes (divided by 1 + |ΔI|/16 along the path when `adaptive_p2`).
    pub p2: u16,
    pub adaptive_p2: bool,
    /// Percent by which the best cost must beat the second best (away from ±1).
    pub uniqueness: u32,
    /// Largest |d_left − d_right| kept by the consistency check; `None` disables it.
    pub lr_max_diff: Option<f32>,
    pub median: bool,
    /// Pixels whose 9×7 census window in the left image spans fewer intensity levels than this are
    /// left invalid: without texture every disparity matches equally well.
    pub texture_threshold: f32,
}

impl Default for SgmParams {
    fn default() -> Self {
        SgmParams {
            min_disparity: 0,
            num_disparities: 64,
            block_size: 5,
            p1: 8,
            p2: 96,
            adaptive_p2: true,
            uniqueness: 5,
            lr_max_diff: Some(1.0),
            median: true,
            texture_threshold: 2.0,
        }
    }
}

/// A disparity map: NaN where invalid.
#[derive(Debug, Clone, PartialEq)]
pub struct Disparity {
    pub width: usize,
    pub height: usize,
    pub values: Vec<f32>,
}

impl Disparity {
    /// Fraction of finite values.
    pub fn density(&self) -> f64 {
        let n = self.values.iter().filter(|d| d.is_finite()).count();
        n as f64 / self.values.len().max(1) as f64
    }
}

/// The census signature of every pixel: bit k is set when neighbour k is darker than the centre.
/// Coordinates outside the image are clamped to the border.
pub fn census(img: &[f32], width: usize, height: usize) -> Vec<u64> {
    let (rx, ry) = ((CENSUS_W / 2) as isize, (CENSUS_H / 2) as isize);
    (0..width * height)
        .into_par_iter()
        .with_min_len(256)
        .map(|i| {
            let (x, y) = ((i % width) as isize, (i / width) as isize);
            let c = img[i];
            let mut bits = 0u64;
            for dy in -ry..=ry {
                let yy = (y + dy).clamp(0, height as isize - 1) as usize;
                for dx in -rx..=rx {
                    if dx == 0 && dy == 0 {
                        continue;
                    }
                    let xx = (x + dx).clamp(0, width as isize - 1) as usize;
                    bits = (bits << 1) | u64::from(img[yy * width + xx] < c);
                }
            }
            bits
        })
        .collect()
}

/// True for each pixel whose census window spans at least `threshold` intensity levels.
fn textured(img: &[f32], width: usize, height: usize, threshold: f32) -> Vec<bool> {
    let (rx, ry) = (CENSUS_W / 2, CENSUS_H / 2);
    (0..width * height)
        .into_par_iter()
        .with_min_len(256)
        .map(|i| {
            let (x, y) = (i % width, i / width);
            let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
            for yy in y.saturating_sub(ry)..=(y + ry).min(height - 1) {
                for xx in x.saturating_sub(rx)..=(x + rx).min(width - 1) {
                    let v = img[yy * width + xx];
                    lo = lo.min(v);
                    hi = hi.max(v);
                }
            }
            hi - lo >= threshold
        })
        .collect()
}

/// Matching cost volume, u8 per (pixel, disparity index): the Hamming distance of the census
/// signatures, averaged over the block (clipped at the image border), in quarter bits. Pairs whose
/// right pixel falls outside the image get the largest cost. Rows are computed independently, so
/// no intermediate volume is kept.
fn cost_volume(
    cl: &[u64],
    cr: &[u64],
    w: usize,
    h: usize,
    p: &SgmParams,
    progress: &dyn Progress,
) -> Vec<u8> {
    let dn = p.num_disparities;
    let r = p.block_size / 2;
    // Per-pixel Hamming distances, once; the box then only adds (there is no hardware popcount in
    // the baseline x86-64 target, so recomputing them per block row would dominate).
    let mut raw = vec![0u8; w * h * dn];
    raw.par_chunks_mut(w * dn).enumerate().for_each(|(y, out)| {
        // After a cancel the rest is skipped; the caller's check then returns Canceled.
        if progress.is_canceled() {
            return;
        }
        let (lrow, rrow) = (&cl[y * w..][..w], &cr[y * w..][..w]);
        for (x, col) in out.chunks_exact_mut(dn).enumerate() {
            let l = lrow[x];
            let valid = (x + 1).saturating_sub(p.min_disparity).min(dn);
            for (k, c) in col[..valid].iter_mut().enumerate() {
                *c = (l ^ rrow[x - p.min_disparity - k]).count_ones() as u8;
            }
            col[valid..].fill(62);
        }
    });
    let mut cost = vec![0u8; w * h * dn];
    cost.par_chunks_mut(w * dn)
        .enumerate()
        .for_each(|(y, out)| {
            if progress.is_canceled() {
                return;
            }
            let (ya, yb) = (y.saturating_sub(r), (y + r).min(h - 1));
            // Column sums over the block's rows, then a sliding window along the row.
            let mut vsum = vec![0u16; w * dn];
            for yy in ya..=yb {
                for (c, v) in vsum.iter_mut().zip(&raw[yy * w * dn..][..w * dn]) {
                    *c += *v as u16;
                }
            }
            let rows = (yb - ya + 1) as u32;
            let mut win = vec![0u32; dn];
            for x in 0..=r.min(w - 1) {
                for (s, v) in win.iter_mut().zip(&vsum[x * dn..][..dn]) {
                    *s += *v as u32;
                }
            }
            for x in 0..w {
                let (xa, xb) = (x.saturating_sub(r), (x + r).min(w - 1));
                let n = rows * (xb - xa + 1) as u32;
                for (o, s) in out[x * dn..][..dn].iter_mut().zip(&win) {
                    *o = ((s * 4 + n / 2) / n).min(MAX_COST as u32) as u8;
                }
                if x + r + 1 < w {
                    for (s, v) in win.iter_mut().zip(&vsum[(x + r + 1) * dn..][..dn]) {
                        *s += *v as u32;
                    }
                }
                if x >= r {
                    for (s, v) in win.iter_mut().zip(&vsum[(x - r) * dn..][..dn]) {
                        *s -= *v as u32;
                    }
                }
            }
        });
    cost
}

/// One path step: L(p, ·) from the cost at p and L(p − r, ·) (with its minimum). Returns min L(p, ·).
/// The interior disparities run branch-free so the loop vectorises.
#[inline]
fn path_step(c: &[u8], prev: Option<(&[u16], u16)>, p1: u16, p2: u16, out: &mut [u16]) -> u16 {
    let dn = c.len();
    match prev {
        None => {
            for (o, &cv) in out.iter_mut().zip(c) {
                *o = cv as u16;
            }
        }
        Some((pl, pmin)) => {
            let jump = pmin + p2;
            if dn == 1 {
                out[0] = c[0] as u16 + pl[0].min(jump) - pmin;
            } else {
                out[0] = c[0] as u16 + pl[0].min(pl[1] + p1).min(jump) - pmin;
                for ((o, &cv), w) in out[1..dn - 1]
                    .iter_mut()
                    .zip(&c[1..dn - 1])
                    .zip(pl.windows(3))
                {
                    let v = w[1].min(w[0] + p1).min(w[2] + p1).min(jump);
                    *o = cv as u16 + v - pmin;
                }
                out[dn - 1] = c[dn - 1] as u16 + pl[dn - 1].min(pl[dn - 2] + p1).min(jump) - pmin;
            }
        }
    }
    out.iter().copied().min().unwrap_or(0)
}

fn p2_at(p: &SgmParams, img: &[f32], a: usize, b: usize) -> u16 {
    if !p.adaptive_p2 {
        return p.p2;
    }
    let g = (img[a] - img[b]).abs();
    let scaled = (p.p2 as f32 / (1.0 + g / 16.0)) as u16;
    scaled.max(p.p1 + 1)
}

/// Adds the two horizontal paths of every row into `sum`.
fn horizontal_paths(
    cost: &[u8],
    img: &[f32],
    w: usize,
    dn: usize,
    p: &SgmParams,
    sum: &mut [u16],
    progress: &dyn Progress,
) {
    sum.par_chunks_mut(w * dn)
        .zip(cost.par_chunks(w * dn))
        .enumerate()
        .for_each(|(y, (srow, crow))| {
            if progress.is_canceled() {
                return;
            }
            let mut prev = vec![0u16; dn];
            let mut cur = vec![0u16; dn];
            for forward in [true, false] {
                let mut pmin = 0u16;
                for step in 0..w {
                    let x = if forward { step } else { w - 1 - step };
                    let before = if forward { x.wrapping_sub(1) } else { x + 1 };
                    let link = (step > 0)
                        .then(|| (&prev[..], pmin, p2_at(p, img, y * w + x, y * w + before)));
                    let m = match link {
                        Some((pl, pm, p2)) => {
                            path_step(&crow[x * dn..][..dn], Some((pl, pm)), p.p1, p2, &mut cur)
                        }
                        None => path_step(&crow[x * dn..][..dn], None, p.p1, p.p2, &mut cur),
                    };
                    for (s, l) in srow[x * dn..][..dn].iter_mut().zip(&cur) {
                        *s += *l;
                    }
                    std::mem::swap(&mut prev, &mut cur);
                    pmin = m;
                }
            }
        });
}

/// Adds the three paths that arrive from the previous row (straight, and both diagonals), sweeping
/// rows top-down (`down`) or bottom-up. Pixels within a row run in parallel.
#[allow(clippy::too_many_arguments)]
fn vertical_paths(
    cost: &[u8],
    img: &[f32],
    w: usize,
    h: usize,
    dn: usize,
    p: &SgmParams,
    down: bool,
    sum: &mut [u16],
    progress: &dyn Progress,
    base: f64,
) -> Result<(), AlgoError> {
    // prev[dir][x * dn + k] and prev_min[dir][x] for the three directions dx = 0, −1, +1.
    let mut prev = vec![vec![0u16; w * dn]; 3];
    let mut prev_min = vec![vec![0u16; w]; 3];
    let mut cur = vec![vec![0u16; w * dn]; 3];
    let mut cur_min = vec![vec![0u16; w]; 3];
    for step in 0..h {
        if step % 16 == 0 {
            progress.check()?;
            progress.report(base + 0.25 * step as f64 / h as f64, "aggregating paths");
        }
        let y = if down { step } else { h - 1 - step };
        let py = if down { y.wrapping_sub(1) } else { y + 1 };
        let crow = &cost[y * w * dn..][..w * dn];
        let srow = &mut sum[y * w * dn..][..w * dn];
        let (c0, rest) = cur.split_at_mut(1);
        let (c1, c2) = rest.split_at_mut(1);
        let (m0, mrest) = cur_min.split_at_mut(1);
        let (m1, m2) = mrest.split_at_mut(1);
        let (prev_ref, prev_min_ref) = (&prev, &prev_min);
        srow.par_chunks_mut(dn)
            .zip(c0[0].par_chunks_mut(dn))
            .zip(c1[0].par_chunks_mut(dn))
            .zip(c2[0].par_chunks_mut(dn))
            .zip(m0[0].par_iter_mut())
            .zip(m1[0].par_iter_mut())
            .zip(m2[0].par_iter_mut())
            .enumerate()
            .with_min_len(16)
            .for_each(|(x, ((((((s, o0), o1), o2), n0), n1), n2))| {
                let c = &crow[x * dn..][..dn];
                let outs: [(&mut [u16], &mut u16, isize); 3] =
                    [(o0, n0, 0), (o1, n1, -1), (o2, n2, 1)];
                for (dir, (out, nmin, dx)) in outs.into_iter().enumerate() {
                    let sx = x as isize + dx;
                    let link = (step > 0 && sx >= 0 && (sx as usize) < w).then(|| {
                        let sx = sx as usize;
                        (
                            &prev_ref[dir][sx * dn..][..dn],
                            prev_min_ref[dir][sx],
                            p2_at(p, img, y * w + x, py * w + sx),
                        )
                    });
                    *nmin = match link {
                        Some((pl, pm, p2)) => path_step(c, Some((pl, pm)), p.p1, p2, out),
                        None => path_step(c, None, p.p1, p.p2, out),
                    };
                    for (sv, l) in s.iter_mut().zip(out.iter()) {
                        *sv += *l;
                    }
                }
            });
        std::mem::swap(&mut prev, &mut cur);
        std::mem::swap(&mut prev_min, &mut cur_min);
    }
    Ok(())
}

fn median3x3(d: &[f32], w: usize, h: usize) -> Vec<f32> {
    (0..w * h)
        .into_par_iter()
        .with_min_len(256)
        .map(|i| {
            if !d[i].is_finite() {
                return d[i];
            }
            let (x, y) = (i % w, i / w);
            let mut v = [0f32; 9];
            let mut n = 0;
            for yy in y.saturating_sub(1)..=(y + 1).min(h - 1) {
                for xx in x.saturating_sub(1)..=(x + 1).min(w - 1) {
                    let e = d[yy * w + xx];
                    if e.is_finite() {
                        v[n] = e;
                        n += 1;
                    }
                }
            }
            let v = &mut v[..n];
            v.sort_by(f32::total_cmp);
            v[n / 2]
        })
        .collect()
}

/// Computes the left view's disparity of a rectified pair of grey images (same size, row-major).
pub fn sgm(
    left: &[f32],
    right: &[f32],
    width: usize,
    height: usize,
    p: &SgmParams,
    progress: &dyn Progress,
) -> Result<Disparity, AlgoError> {
    let (w, h, dn) = (width, height, p.num_disparities);
    if left.len() != w * h || right.len() != w * h {
        return Err(AlgoError::InvalidInput(format!(
            "the left and right images must both be {w}×{h}"
        )));
    }
    if w == 0 || h == 0 || dn == 0 || p.block_size.is_multiple_of(2) {
        return Err(AlgoError::InvalidInput(
            "empty image, no disparities or an even block size".into(),
        ));
    }
    progress.report(0.0, "census transform");
    let cl = census(left, w, h);
    let cr = census(right, w, h);
    progress.check()?;
    progress.report(0.05, "matching cost");
    let cost = cost_volume(&cl, &cr, w, h, p, progress);
    progress.check()?;
    let mut sum = vec![0u16; w * h * dn];
    progress.report(0.15, "aggregating paths");
    horizontal_paths(&cost, left, w, dn, p, &mut sum, progress);
    progress.check()?;
    vertical_paths(&cost, left, w, h, dn, p, true, &mut sum, progress, 0.3)?;
    vertical_paths(&cost, left, w, h, dn, p, false, &mut sum, progress, 0.55)?;
    drop(cost);
    progress.report(0.85, "selecting disparities");
    let min_d = p.min_disparity as f32;
    let uniq = p.uniqueness;
    // Winner-take-all per left pixel, with uniqueness and parabola refinement.
    let mut disp: Vec<f32> = sum
        .par_chunks(dn)
        .with_min_len(64)
        .map(|s| {
            let (mut best, mut bk) = (u16::MAX, 0usize);
            for (k, &v) in s.iter().enumerate() {
                if v < best {
                    best = v;
                    bk = k;
                }
            }
            let second = s
                .iter()
                .enumerate()
                .filter(|(k, _)| k.abs_diff(bk) > 1)
                .map(|(_, &v)| v)
                .min();
            if let Some(s2) = second
                && (best as u32) * (100 + uniq) >= (s2 as u32) * 100
            {
                return f32::NAN;
            }
            let mut d = bk as f32;
            if bk > 0 && bk + 1 < dn {
                let (a, b, c) = (s[bk - 1] as f32, s[bk] as f32, s[bk + 1] as f32);
                let den = a - 2.0 * b + c;
                if den > 0.0 {
                    d += ((a - c) / (2.0 * den)).clamp(-0.5, 0.5);
                }
            }
            d + min_d
        })
        .collect();
    if p.texture_threshold > 0.0 {
        let ok = textured(left, w, h, p.texture_threshold);
        disp.par_iter_mut().zip(ok).for_each(|(d, ok)| {
            if !ok {
                *d = f32::NAN;
            }
        });
    }
    if let Some(max_diff) = p.lr_max_diff {
        progress.check()?;
        // Right-view disparity: for right pixel xr, the best k over S(y, xr + d(k), k).
        let right_disp: Vec<i32> = (0..w * h)
            .into_par_iter()
            .with_min_len(256)
            .map(|i| {
                let (xr, y) = (i % w, i / w);
                let mut best = (u16::MAX, -1i32);
                for k in 0..dn {
                    let x = xr + p.min_disparity + k;
                    if x >= w {
                        break;
                    }
                    let v = sum[(y * w + x) * dn + k];
                    if v < best.0 {
                        best = (v, (p.min_disparity + k) as i32);
                    }
                }
                best.1
            })
            .collect();
        disp.par_iter_mut().enumerate().for_each(|(i, d)| {
            if !d.is_finite() {
                return;
            }
            let (x, y) = (i % w, i / w);
            let xr = x as f32 - *d;
            let xr = xr.round();
            if xr < 0.0 || xr >= w as f32 {
                *d = f32::NAN;
                return;
            }
            let dr = right_disp[y * w + xr as usize];
            if dr < 0 || (dr as f32 - *d).abs() > max_diff {
                *d = f32::NAN;
            }
        });
    }
    drop(sum);
    if p.median {
        disp = median3x3(&disp, w, h);
    }
    progress.report(1.0, "selecting disparities");
    Ok(Disparity {
        width: w,
        height: h,
        values: disp,
    })
}

/// Back-projects a disparity map: z = f·B/d, x = (u − cx)·z/f, y = (v − cy)·z/f. Returns the points
/// and the pixel index of each; pixels with no (or a non-positive) disparity are skipped.
pub fn disparity_to_points(
    d: &Disparity,
    focal: f64,
    baseline: f64,
    cx: f64,
    cy: f64,
) -> (Vec<[f64; 3]>, Vec<usize>) {
    let mut pts = Vec::new();
    let mut pix = Vec::new();
    for (i, &v) in d.values.iter().enumerate() {
        if !(v.is_finite() && v > 0.0) {
            continue;
        }
        let z = focal * baseline / v as f64;
        let (u, vv) = ((i % d.width) as f64, (i / d.width) as f64);
        pts.push([(u - cx) * z / focal, (vv - cy) * z / focal, z]);
        pix.push(i);
    }
    (pts, pix)
}

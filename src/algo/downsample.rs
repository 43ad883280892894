//! Downsampling: voxel grid (Open3D `voxel_down_sample` semantics). TEMPORARY: replaced by branch `algo`.

use super::{AlgoError, Progress};

/// Points grouped by voxel (CSR).
pub struct Groups {
    pub offsets: Vec<usize>,
    pub indices: Vec<usize>,
}

pub fn voxel_groups(
    positions: &[[f64; 3]],
    voxel: f64,
    _p: &dyn Progress,
) -> Result<Groups, AlgoError> {
    let mut lo = [f64::INFINITY; 3];
    for p in positions.iter().filter(|p| p.iter().all(|c| c.is_finite())) {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
        }
    }
    let origin = lo.map(|c| c - voxel / 2.0);
    let mut keyed: Vec<([i64; 3], usize)> = positions
        .iter()
        .enumerate()
        .filter(|(_, p)| p.iter().all(|c| c.is_finite()))
        .map(|(i, p)| {
            (
                [0, 1, 2].map(|k| ((p[k] - origin[k]) / voxel).floor() as i64),
                i,
            )
        })
        .collect();
    keyed.sort();
    let mut offsets = vec![0];
    let mut indices = Vec::with_capacity(keyed.len());
    for (j, (key, i)) in keyed.iter().enumerate() {
        if j > 0 && keyed[j - 1].0 != *key {
            offsets.push(j);
        }
        indices.push(*i);
    }
    if !indices.is_empty() {
        offsets.push(indices.len());
    }
    Ok(Groups { offsets, indices })
}

pub fn group_mean(values: &[f64], g: &Groups) -> Vec<f64> {
    g.offsets
        .windows(2)
        .map(|w| {
            g.indices[w[0]..w[1]]
                .iter()
                .map(|&i| values[i])
                .sum::<f64>()
                / (w[1] - w[0]) as f64
        })
        .collect()
}

pub fn group_mean3(values: &[[f64; 3]], g: &Groups) -> Vec<[f64; 3]> {
    g.offsets
        .windows(2)
        .map(|w| {
            let n = (w[1] - w[0]) as f64;
            let mut s = [0.0; 3];
            for &i in &g.indices[w[0]..w[1]] {
                for k in 0..3 {
                    s[k] += values[i][k];
                }
            }
            s.map(|c| c / n)
        })
        .collect()
}

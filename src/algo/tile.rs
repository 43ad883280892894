//! Tile plans for clouds too large to process at once: a 2-D grid of counting cells over x/y, split
//! into rectangles of at most a point budget; who owns a point, which tiles' halos hold it, and
//! whether a neighbourhood fits inside a tile's halo. Pure geometry; the engine that streams points
//! through a plan is `jobs::tiled`.
//!
//! Tiles partition x/y only (clouds of survey size are 2.5-D; z stays unbounded), and every tile is
//! a union of whole cells. A cell index is `floor((c − origin) / unit)` divided (floor) by `per_cell`,
//! so that with `unit` = a voxel size and the voxel origin, no voxel straddles two cells: the voxel
//! key and the cell come from the same division.

/// The counting grid: `dims` cells of `per_cell` × `unit` per side, from `origin`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellGrid {
    pub origin: [f64; 2],
    pub unit: f64,
    pub per_cell: i64,
    pub dims: [usize; 2],
}

/// Cells per side at most: a 1024² histogram is 4 MiB of counts.
pub const MAX_CELLS_PER_SIDE: usize = 1024;

impl CellGrid {
    /// A grid from `origin` (at or below every point) to `hi` (x, y) whose cells are whole
    /// multiples of `unit`, at most `MAX_CELLS_PER_SIDE` per side.
    pub fn new(origin: [f64; 2], unit: f64, hi: [f64; 2]) -> CellGrid {
        let units = |a: usize| (((hi[a] - origin[a]) / unit).floor().max(0.0) as i64) + 1;
        let most = units(0).max(units(1));
        let per_cell = (most + MAX_CELLS_PER_SIDE as i64 - 1) / MAX_CELLS_PER_SIDE as i64;
        let per_cell = per_cell.max(1);
        let dims = [0, 1].map(|a| ((units(a) + per_cell - 1) / per_cell).max(1) as usize);
        CellGrid {
            origin,
            unit,
            per_cell,
            dims,
        }
    }

    /// The cell index along axis `a` of coordinate `c`, not clamped.
    #[inline]
    pub fn raw_cell(&self, a: usize, c: f64) -> i64 {
        let u = ((c - self.origin[a]) / self.unit).floor();
        // Saturating: far outside is just "beyond the last cell".
        let u = u.clamp(-(1i64 << 60) as f64, (1i64 << 60) as f64) as i64;
        u.div_euclid(self.per_cell)
    }

    /// The (clamped) cell of a finite point.
    #[inline]
    pub fn cell(&self, p: &[f64; 3]) -> [usize; 2] {
        [0, 1].map(|a| self.raw_cell(a, p[a]).clamp(0, self.dims[a] as i64 - 1) as usize)
    }

    /// The coordinate where cell `i` starts along axis `a`.
    #[inline]
    pub fn edge(&self, a: usize, i: usize) -> f64 {
        self.origin[a] + (i as i64 * self.per_cell) as f64 * self.unit
    }

    pub fn cell_count(&self) -> usize {
        self.dims[0] * self.dims[1]
    }

    /// Row-major cell id.
    #[inline]
    pub fn id(&self, c: [usize; 2]) -> usize {
        c[1] * self.dims[0] + c[0]
    }
}

/// One tile: the cells `[lo, hi)` on each axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tile {
    pub lo: [usize; 2],
    pub hi: [usize; 2],
    /// Points counted in its cells.
    pub points: u64,
}

/// A partition of the grid into tiles, and the tile of every cell.
#[derive(Debug, Clone, PartialEq)]
pub struct TilePlan {
    pub grid: CellGrid,
    pub tiles: Vec<Tile>,
    /// Tile index of each cell (row-major).
    pub owner: Vec<u32>,
}

impl TilePlan {
    /// Splits the counted cells (row-major `counts`) into tiles of at most `budget` points: a
    /// rectangle over budget is cut across its longer side (in length, not cells) at the cell line
    /// nearest its count's median, until it fits or is one cell (which then holds more than
    /// `budget`: nothing finer is known). Empty rectangles are dropped. Tiles come out in a fixed
    /// order, so the same counts always give the same plan.
    pub fn split(grid: CellGrid, counts: &[u64], budget: u64) -> TilePlan {
        assert_eq!(counts.len(), grid.cell_count());
        let budget = budget.max(1);
        let [w, h] = grid.dims;
        // Summed-area table for O(1) rectangle counts.
        let mut sat = vec![0u64; (w + 1) * (h + 1)];
        for y in 0..h {
            let mut row = 0u64;
            for x in 0..w {
                row += counts[y * w + x];
                sat[(y + 1) * (w + 1) + x + 1] = sat[y * (w + 1) + x + 1] + row;
            }
        }
        let count = |lo: [usize; 2], hi: [usize; 2]| -> u64 {
            sat[hi[1] * (w + 1) + hi[0]] + sat[lo[1] * (w + 1) + lo[0]]
                - sat[lo[1] * (w + 1) + hi[0]]
                - sat[hi[1] * (w + 1) + lo[0]]
        };
        let mut tiles = Vec::new();
        let mut stack = vec![([0usize, 0usize], [w, h])];
        while let Some((lo, hi)) = stack.pop() {
            let n = count(lo, hi);
            if n == 0 {
                continue;
            }
            let cells = [hi[0] - lo[0], hi[1] - lo[1]];
            if n <= budget || (cells[0] == 1 && cells[1] == 1) {
                tiles.push(Tile { lo, hi, points: n });
                continue;
            }
            let len = |a: usize| grid.edge(a, hi[a]) - grid.edge(a, lo[a]);
            let a = if cells[1] < 2 || (cells[0] >= 2 && len(0) >= len(1)) {
                0
            } else {
                1
            };
            // The cut with the most even halves (ties to the lower cut).
            let mut best = (u64::MAX, lo[a] + 1);
            for cut in lo[a] + 1..hi[a] {
                let mut mid_hi = hi;
                mid_hi[a] = cut;
                let left = count(lo, mid_hi);
                let diff = left.abs_diff(n - left);
                if diff < best.0 {
                    best = (diff, cut);
                }
            }
            let mut left_hi = hi;
            left_hi[a] = best.1;
            let mut right_lo = lo;
            right_lo[a] = best.1;
            // Right first, so the left half pops (and is numbered) first.
            stack.push((right_lo, hi));
            stack.push((lo, left_hi));
        }
        let mut owner = vec![u32::MAX; grid.cell_count()];
        for (t, tile) in tiles.iter().enumerate() {
            for y in tile.lo[1]..tile.hi[1] {
                for x in tile.lo[0]..tile.hi[0] {
                    owner[grid.id([x, y])] = t as u32;
                }
            }
        }
        TilePlan { grid, tiles, owner }
    }

    /// The tile that owns a finite point (`None` only for a point in an empty cell, which a plan
    /// made from this cloud's counts never sees).
    #[inline]
    pub fn owner_of(&self, p: &[f64; 3]) -> Option<usize> {
        let t = self.owner[self.grid.id(self.grid.cell(p))];
        (t != u32::MAX).then_some(t as usize)
    }

    /// The x/y box of tile `t`; sides on the grid's border reach to infinity, so clamped points
    /// belong to it.
    pub fn bounds(&self, t: usize) -> [[f64; 2]; 2] {
        let tile = &self.tiles[t];
        let mut lo = [0.0; 2];
        let mut hi = [0.0; 2];
        for a in 0..2 {
            lo[a] = if tile.lo[a] == 0 {
                f64::NEG_INFINITY
            } else {
                self.grid.edge(a, tile.lo[a])
            };
            hi[a] = if tile.hi[a] == self.grid.dims[a] {
                f64::INFINITY
            } else {
                self.grid.edge(a, tile.hi[a])
            };
        }
        [lo, hi]
    }

    /// Calls `f` with every tile other than `owner` whose box, grown by `halo[t]`, holds `p` (x/y).
    /// Generous by a rounding margin: a halo that holds a few points too many costs a little work,
    /// one that misses a neighbour would break exactness.
    pub fn halo_tiles(
        &self,
        p: &[f64; 3],
        owner: usize,
        halo: &[f64],
        max_halo: f64,
        mut f: impl FnMut(usize),
    ) {
        if max_halo <= 0.0 {
            return;
        }
        let reach = max_halo + slack(max_halo, p);
        // Most points are deep inside their own tile: no other tile's halo reaches them.
        if self.room(owner, p, 0.0) > 2.0 * reach {
            return;
        }
        self.near_tiles(p, reach, |t| {
            if t != owner && self.within(t, p, halo[t]) {
                f(t)
            }
        });
    }

    /// Calls `f` with every tile whose box, grown by `halo[t]`, holds `p` (x/y), its owner
    /// included: for the points of a second cloud, which may lie in cells this plan's cloud left
    /// empty or outside its grid.
    pub fn tiles_within(
        &self,
        p: &[f64; 3],
        halo: &[f64],
        max_halo: f64,
        mut f: impl FnMut(usize),
    ) {
        let reach = max_halo + slack(max_halo, p);
        self.near_tiles(p, reach, |t| {
            if self.within(t, p, halo[t]) {
                f(t)
            }
        });
    }

    /// Every tile with a cell within `reach` of `p` (x/y; clamped to the grid, whose border tiles
    /// reach to infinity), each once, ascending.
    fn near_tiles(&self, p: &[f64; 3], reach: f64, f: impl FnMut(usize)) {
        let g = &self.grid;
        let range = |a: usize| {
            let lo = g.raw_cell(a, p[a] - reach) - 1;
            let hi = g.raw_cell(a, p[a] + reach) + 1;
            (
                lo.clamp(0, g.dims[a] as i64 - 1) as usize,
                hi.clamp(0, g.dims[a] as i64 - 1) as usize,
            )
        };
        let (x0, x1) = range(0);
        let (y0, y1) = range(1);
        let near: Vec<usize> = if (x1 - x0 + 1) * (y1 - y0 + 1) > 4 * self.tiles.len() + 64 {
            (0..self.tiles.len()).collect()
        } else {
            let mut v = Vec::new();
            for y in y0..=y1 {
                for x in x0..=x1 {
                    let t = self.owner[g.id([x, y])];
                    if t != u32::MAX {
                        v.push(t as usize);
                    }
                }
            }
            v.sort_unstable();
            v.dedup();
            v
        };
        near.into_iter().for_each(f);
    }

    /// The larger side of the grid: a halo this wide holds every point.
    pub fn span(&self) -> f64 {
        let g = &self.grid;
        (g.edge(0, g.dims[0]) - g.origin[0]).max(g.edge(1, g.dims[1]) - g.origin[1])
    }

    /// Whether `p` lies in tile `t`'s box grown by `halo` (x/y), with the rounding margin.
    #[inline]
    pub fn within(&self, t: usize, p: &[f64; 3], halo: f64) -> bool {
        let [lo, hi] = self.bounds(t);
        let reach = halo + slack(halo, p);
        (0..2).all(|a| p[a] >= lo[a] - reach && p[a] <= hi[a] + reach)
    }

    /// How far `p` (owned by `t`) is from the edge of `t`'s box grown by `halo`, less the rounding
    /// margin: every point within this distance of `p` is in the tile's halo set.
    #[inline]
    pub fn room(&self, t: usize, p: &[f64; 3], halo: f64) -> f64 {
        let [lo, hi] = self.bounds(t);
        let mut room = f64::INFINITY;
        for a in 0..2 {
            room = room.min(p[a] - (lo[a] - halo)).min((hi[a] + halo) - p[a]);
        }
        room - slack(halo, p)
    }
}

/// Rounding margin of halo tests at `p`: relative to the coordinates' magnitude (UTM ≈ 5e6).
#[inline]
fn slack(halo: f64, p: &[f64; 3]) -> f64 {
    1e-9 * (1.0 + halo + p[0].abs() + p[1].abs())
}

/// Counts finite points per cell (row-major) into `counts`.
pub fn count_cells(grid: &CellGrid, positions: &[[f64; 3]], counts: &mut [u64]) {
    for p in positions {
        if p.iter().all(|c| c.is_finite()) {
            counts[grid.id(grid.cell(p))] += 1;
        }
    }
}

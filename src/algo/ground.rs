//! Ground classification: an SMRF-class (Pingel et al. 2013) morphological filter on plain slices.
//!
//! # Algorithm
//! 1. **Minimum surface.** Rasterise the finite points into a grid of `cellSize` cells holding
//!    the lowest z; empty cells are inpainted (harmonic / Laplace membrane, solved coarse to fine).
//! 2. **Low outliers.** A one-cell morphological test on the inverted surface marks pits deeper
//!    than 5 · `cellSize` (slope 5 over one cell, Pingel's negative-blunder step); they are
//!    re-inpainted so that they cannot drag the openings below the terrain.
//! 3. **Objects.** Morphological openings with disk radii r = 1..=⌈windowMax/cellSize⌉ cells.
//!    A cell is an object when the radius-r opening lowers it by more than `slope · r · cellSize`:
//!    terrain whose slope is at most `slope` can never drop that much (see
//!    `progressive_filter`), a building or tree does once the disk outgrows it.
//! 4. **Provisional DTM.** The minimum surface restricted to non-empty, non-object, non-low cells,
//!    inpainted again.
//! 5. **Points.** A point is ground iff `|z − DTM(x, y)| ≤ elevationThreshold +
//!    elevationScaler · |∇DTM(x, y)|`, both bilinearly interpolated between cell centres. The
//!    slope term forgives the larger error of a minimum-based DTM on steep terrain (the cell
//!    minimum sits on the downhill side of its cell). Non-finite points are never ground.
//! 6. **Second DTM.** The provisional DTM is a membrane across every object cell, and a
//!    harmonic membrane has no interior maxima: over a ridge, embankment or terrace rim that the
//!    openings cut (narrower than the disk) it runs metres below the ground. Step 5 still
//!    accepts some real ground points inside those cells (where the cut is shallow), so the DTM
//!    is rebuilt from the cell minima of the accepted points that also pass the refinement's
//!    drop test (step 7, so that low vegetation does not become support), inpainted, and every
//!    point is classified again with the same slope term and the point-level threshold
//!    min(`elevationThreshold`, 0.4 m): this surface is made of points, not spanned across
//!    objects. Once only: repeating it lets acceptance creep up walls (each accepted wall point
//!    steepens the DTM, and the slope term then forgives the next one).
//! 7. **Refinement** (`refine`). Every point is re-tested against a least-squares plane through
//!    its 12 nearest accepted neighbours (ties by input order, so a tile finds the same ones): accepted points more than 0.4 m + 1.0 · slope above it
//!    are dropped (low vegetation that the slope term of step 5 let through), rejected points
//!    within 0.4 m of it are taken back (ground at the rim of cut terrain). The plane is a
//!    surface at the point spacing with no cell-minimum bias, so it can be stricter than step 5.
//!
//! Differences from PDAL's `filters.smrf` (own code, same idea): disks rather than iterated
//! diamonds; the drop of step 3 is measured against the input surface rather than the previous
//! opening (the exact bound for slope-limited terrain; it also catches dome-shaped crowns that
//! sink only a little per radius step); inpainting is a harmonic membrane.
//!
//! # Defaults and why (one parameter set for all data; nothing is fitted to particular samples)
//! - `cellSize`: auto = the mean point spacing, √(occupied area / n), with the occupied area
//!   counted on a grid of twice the naive bbox spacing so that holes and irregular footprints
//!   do not inflate it. About one point per cell is the finest grid that still has a real
//!   minimum in most cells; finer grids mostly hold inpainted values, coarser ones blur edges.
//!   The grid is capped at 16 cells per point (far outliers coarsen it rather than exhaust memory),
//!   and the auto cell is at least 0.5 m ([`MIN_AUTO_CELL`]: dense ground-based scans would
//!   otherwise pay the fourth power of a tiny cell in the openings).
//! - `windowMax` = 20 m: the radius of the largest object to remove, i.e. a 40 m building
//!   footprint (a large apartment block, school or hall; industrial halls beyond that need a
//!   larger value). A property of the scene type, not of the sensor, so it is given in metres.
//!   Cost grows with its square (disk radii 1..=windowMax/cellSize).
//! - `slope` = 0.15 (rise/run), `elevationThreshold` = 0.5 m, `elevationScaler` = 1.25: the
//!   published SMRF defaults (PDAL's). The threshold is a few times the vertical noise of
//!   airborne LiDAR plus the grid error; the scaler adds the height error of a DTM read about one
//!   cell from the point's true minimum on a sloped surface.
//! - Refinement (constants, not parameters: they describe LiDAR noise and the fit, not the
//!   scene): 12 neighbours, 0.4 m, 1.0 m per unit slope; see [`REFINE_THRESHOLD`] and its
//!   neighbours for the reasons.
//!
//! # Score (ISPRS filter test, samples 11, 12, 21, 31, 51, these defaults)
//! Mean total error 2.99% (samp11 8.29, samp12 2.59, samp21 0.99, samp31 1.66, samp51 1.43;
//! before the refinement's neighbours were chosen canonically, 2.998% with samp11 8.31 and samp12
//! 2.60); see `tests/it/algo_ground.rs`. Without step 6 it is 3.14% (3.56% without steps 6
//! and 7). The defaults sit on a flat optimum: moving any one of slope, threshold, scaler,
//! window or the refinement constants by ±25% changes the mean by −0.013 to +0.14 points
//! (slope ±25% costs +0.11/+0.14, windowMax 15 m +0.05; everything else stays within +0.08).
//! Leave-one-out (choosing the point-level threshold and the refinement slope scaler on four
//! samples, scoring the fifth) gives 3.03%; choosing windowMax (18/20/25 m) as well, 3.06%.
//! Tried and not kept (each helps one sample and costs another as much): a terrain-derived
//! `slope` (global, or the local DTM slope added to the opening threshold: samp11's type I
//! falls from 10% to 5% but its type II doubles, the steep ground and the buildings standing
//! on it are not separable by the openings), a biharmonic DTM membrane, a noise allowance in
//! the opening threshold, iterating step 6 or 7, a robust (trimmed) refinement plane.
//! Measured on the synthetic suite (`bench::ground_suite`, 360 tuning tiles; issue #12) and kept
//! off by default because the ISPRS five disagree (hidden [`Tuning`] fields, not job parameters):
//! - `growSlope` (`grow_ground`): object cells joined to terrain without a step are taken back.
//!   Suite 4.95 % → 1.92 % (κ 0.814 → 0.912) at 0.7, type I 4.4 % → 0.1 %; ISPRS five 3.00 % →
//!   worse on four of five samples at every setting tried (0.3–1.0; samp11 15 % at 0.7, mean
//!   3.62 % at 0.4 without gaps): real vegetation edges, pitched roofs and ramps join the terrain
//!   gradually, the suite's spheres and flat-roofed boxes with tall walls do not.
//! - `plateauDrop` (`plateaus`): grown cells between two cliffs (a deck, a roof reached from
//!   uphill) are objects again. Suite with growth 1.92 % → 1.71 % (bridge 3.24 % → 2.30 %); ISPRS
//!   with growth 0.5: 4.36 %.
//! - `lowPointDepth` 0.5 (suite 4.96 %, ISPRS 3.00 %) and `slopeAdapt` 1.0 (suite 4.93 %, samp11
//!   11.6 %): no gain.
//!
//! What remains is mostly samp11 (a steep, built-up hillside): ground ridges and terrace rims
//! narrower than the opening disk are cut by the openings (type I), and low objects within
//! 0.4 m of the ground cannot be told from it by height alone (type II, all samples).
//!
//! Coordinates are shifted to the bounding-box minimum before any arithmetic, so UTM-scale
//! input (x≈5e5, y≈5.4e6) classifies the same as the same cloud moved to the origin.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use serde::Deserialize;

use crate::algo::{AlgoError, Progress};

/// Parameters of [`smrf`]. JSON is camelCase; missing fields take the defaults below.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct SmrfParams {
    /// Grid cell size in metres. `None` (or 0) = auto: the mean point spacing.
    pub cell_size: Option<f64>,
    /// Maximum terrain slope (rise/run) that the openings keep as ground.
    pub slope: f64,
    /// Radius in metres of the largest object to remove (the largest opening disk).
    pub window_max: f64,
    /// Height (m) above or below the provisional DTM within which a point is ground.
    pub elevation_threshold: f64,
    /// Extra height tolerance per unit of DTM slope.
    pub elevation_scaler: f64,
    /// Internal constants, exposed for the suite's sweeps only (not part of the job API).
    #[doc(hidden)]
    pub tuning: Tuning,
}

/// The filter's internal constants. Not a job parameter: they describe LiDAR and the method, and
/// the defaults were chosen on the synthetic suite (`bench::ground_suite`).
#[doc(hidden)]
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase", default)]
pub struct Tuning {
    pub low_slope: f64,
    pub low_radius: usize,
    pub slope_adapt: f64,
    pub refine_threshold: f64,
    pub refine_scaler: f64,
    pub second_threshold: f64,
    pub low_point_depth: f64,
    pub grow_slope: f64,
    pub grow_gap: usize,
    pub plateau_drop: f64,
    pub plateau_slope: f64,
}

impl Tuning {
    /// The constants before the suite (issue #3): for before/after comparisons.
    pub fn previous() -> Tuning {
        Tuning {
            low_slope: 5.0,
            low_radius: 1,
            slope_adapt: 0.0,
            refine_threshold: 0.4,
            refine_scaler: 1.0,
            second_threshold: 0.4,
            low_point_depth: 0.0,
            grow_slope: 0.0,
            grow_gap: 2,
            plateau_drop: 0.0,
            plateau_slope: 2.0,
        }
    }
}

impl Default for Tuning {
    fn default() -> Self {
        Tuning {
            low_slope: LOW_SLOPE,
            low_radius: 1,
            slope_adapt: 0.0,
            refine_threshold: REFINE_THRESHOLD,
            refine_scaler: REFINE_SCALER,
            second_threshold: REFINE_THRESHOLD,
            low_point_depth: 0.0,
            grow_slope: 0.0,
            grow_gap: 2,
            plateau_drop: 0.0,
            plateau_slope: 2.0,
        }
    }
}

impl Default for SmrfParams {
    fn default() -> Self {
        Self {
            cell_size: None,
            slope: 0.15,
            window_max: 20.0,
            elevation_threshold: 0.5,
            elevation_scaler: 1.25,
            tuning: Tuning::default(),
        }
    }
}

impl SmrfParams {
    /// The defaults before the suite (issue #3): for before/after comparisons.
    pub fn previous() -> SmrfParams {
        SmrfParams {
            cell_size: None,
            slope: 0.15,
            window_max: 20.0,
            elevation_threshold: 0.5,
            elevation_scaler: 1.25,
            tuning: Tuning::previous(),
        }
    }

    /// Checks every field; the error names the camelCase field.
    pub fn validate(&self) -> Result<(), AlgoError> {
        fn bad(field: &'static str, rule: &str, v: f64) -> AlgoError {
            AlgoError::InvalidParam {
                field,
                message: format!("must be {rule}, got {v}"),
            }
        }
        if let Some(c) = self.cell_size
            && !(c.is_finite() && c >= 0.0)
        {
            return Err(bad(
                "cellSize",
                "a finite number > 0 (or 0/absent for auto)",
                c,
            ));
        }
        if !(self.slope.is_finite() && self.slope >= 0.0) {
            return Err(bad("slope", "finite and >= 0", self.slope));
        }
        if !(self.window_max.is_finite() && self.window_max > 0.0) {
            return Err(bad("windowMax", "finite and > 0", self.window_max));
        }
        if !(self.elevation_threshold.is_finite() && self.elevation_threshold >= 0.0) {
            return Err(bad(
                "elevationThreshold",
                "finite and >= 0",
                self.elevation_threshold,
            ));
        }
        if !(self.elevation_scaler.is_finite() && self.elevation_scaler >= 0.0) {
            return Err(bad(
                "elevationScaler",
                "finite and >= 0",
                self.elevation_scaler,
            ));
        }
        Ok(())
    }
}

/// Output of [`smrf`]: one flag per input point, plus what the filter saw.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GroundResult {
    /// `ground[i]` is true iff point `i` is ground (always false for non-finite points).
    pub ground: Vec<bool>,
    /// Number of `true` entries in `ground`.
    pub ground_points: usize,
    /// Number of input points with a NaN or infinite coordinate.
    pub non_finite_points: usize,
    /// The cell size actually used (the auto value when `cellSize` was not given).
    pub cell_size: f64,
    /// Grid dimensions (columns along x, rows along y); 0×0 when there were no finite points.
    pub grid_width: usize,
    pub grid_height: usize,
    /// Grid cells that held at least one point.
    pub occupied_cells: usize,
    /// Cells flagged as low outliers.
    pub low_cells: usize,
    /// Cells flagged as objects by the progressive openings.
    pub object_cells: usize,
    /// A windowed run's ([`smrf_in`]) raster: its first cell and size on the frame's grid
    /// (`[x0, y0, nx, ny]`), and one byte per cell of it, row-major: [`CELL_OCCUPIED`],
    /// [`CELL_LOW`], [`CELL_OBJECT`] bits. Empty for a whole run.
    pub window: [usize; 4],
    pub cells: Vec<u8>,
}

/// Bits of [`GroundResult::cells`].
pub const CELL_OCCUPIED: u8 = 1;
pub const CELL_LOW: u8 = 2;
pub const CELL_OBJECT: u8 = 4;

/// Largest grid we build. 2^26 cells is 512 MiB per f64 layer; beyond that the caller should
/// pass a larger `cellSize` (or crop) rather than have the job exhaust memory.
const MAX_CELLS: usize = 1 << 26;

/// The finest automatic cell (m). The openings cost cells × (windowMax / cellSize)², i.e. the
/// inverse fourth power of the cell: a terrestrial or mobile scan at 100 points/m² would get
/// 0.1 m cells and spend minutes resolving ground detail
/// that object removal at metre scale does not need. Airborne surveys (the ISPRS samples, about
/// 1 m spacing) are above this floor and unaffected.
const MIN_AUTO_CELL: f64 = 0.5;

/// Slope (per cell of radius) of the one-cell low-outlier test, as in Pingel et al.
const LOW_SLOPE: f64 = 5.0;

/// The raster lattice of a run, fixed by the whole cloud: the finite points' bounding-box minimum
/// (every coordinate is taken relative to it), the cell, and the grid's dimensions. A tile of a
/// tiled run works on a window of its owner cloud's frame, so that its cells are the whole run's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    pub min: [f64; 3],
    pub cell: f64,
    pub nx: usize,
    pub ny: usize,
}

/// Resolves a cloud's [`Frame`] from its finite points' bounds and count, and (for the auto
/// cell) the points themselves, one at a time in any order: the whole run and a streaming pass
/// over a cloud too large to hold get the same bits.
#[derive(Debug, Clone)]
pub struct FrameBuilder {
    min: [f64; 3],
    extent: [f64; 2],
    finite: usize,
    given: Option<f64>,
    auto: Option<AutoCell>,
}

impl FrameBuilder {
    /// `lo`/`hi`: the bounds of the `finite` finite points.
    pub fn new(
        params: &SmrfParams,
        lo: [f64; 3],
        hi: [f64; 3],
        finite: usize,
    ) -> Result<FrameBuilder, AlgoError> {
        params.validate()?;
        let extent = [hi[0] - lo[0], hi[1] - lo[1]];
        if !(extent[0].is_finite() && extent[1].is_finite()) {
            return Err(AlgoError::InvalidInput(
                "point extent overflows f64".to_string(),
            ));
        }
        let given = params.cell_size.filter(|&c| c > 0.0);
        Ok(FrameBuilder {
            min: lo,
            extent,
            finite,
            given,
            auto: given.is_none().then(|| AutoCell::new(extent, finite)),
        })
    }

    /// Whether [`FrameBuilder::add`] must see the points (the cell is auto).
    pub fn needs_points(&self) -> bool {
        self.auto.is_some()
    }

    /// One finite point (global coordinates).
    pub fn add(&mut self, p: &[f64; 3]) {
        if let Some(a) = self.auto.as_mut() {
            a.add(&[p[0] - self.min[0], p[1] - self.min[1], p[2] - self.min[2]]);
        }
    }

    pub fn finish(&self) -> Result<Frame, AlgoError> {
        let extent = self.extent;
        let cell = match (self.given, &self.auto) {
            (Some(c), _) => c,
            (None, auto) => {
                // Auto must always work and stay proportional to the input: a few far outliers
                // around a dense patch would otherwise ask for a huge, nearly empty grid. Real
                // surveys have about one cell per point (holes and water add a few), so coarsen
                // until the grid has at most 16 cells per point.
                let cap = (16 * self.finite + 4096).min(MAX_CELLS) as f64;
                let mut c = auto
                    .as_ref()
                    .map_or(1.0, AutoCell::spacing)
                    .max(MIN_AUTO_CELL);
                while ((extent[0] / c).floor() + 1.0) * ((extent[1] / c).floor() + 1.0) > cap {
                    c *= 2.0;
                }
                c
            }
        };
        let nx = (extent[0] / cell).floor() as usize + 1;
        let ny = (extent[1] / cell).floor() as usize + 1;
        if nx.checked_mul(ny).is_none_or(|c| c > MAX_CELLS) {
            return Err(AlgoError::InvalidInput(format!(
                "cellSize {cell} gives a {nx}×{ny} grid over a {:.1}×{:.1} extent; \
                 the limit is {MAX_CELLS} cells, use a larger cellSize",
                extent[0], extent[1]
            )));
        }
        Ok(Frame {
            min: self.min,
            cell,
            nx,
            ny,
        })
    }
}

/// Classifies ground points with the Simple Morphological Filter. See the module docs.
pub fn smrf(
    positions: &[[f64; 3]],
    params: &SmrfParams,
    progress: &dyn Progress,
) -> Result<GroundResult, AlgoError> {
    params.validate()?;
    let finite = positions.iter().filter(|p| p.iter().all(|v| v.is_finite()));
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    let mut count = 0usize;
    for p in finite.clone() {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
        count += 1;
    }
    if count == 0 {
        return Ok(GroundResult {
            ground: vec![false; positions.len()],
            non_finite_points: positions.len(),
            ..GroundResult::default()
        });
    }
    let mut frame = FrameBuilder::new(params, lo, hi, count)?;
    if frame.needs_points() {
        finite.for_each(|p| frame.add(p));
    }
    smrf_in(positions, params, &frame.finish()?, None, progress)
}

/// [`smrf`] on a part of a cloud (a tile and its halo) in the whole cloud's `frame`. With
/// `window` (cell ranges `[x0, x1, y0, y1)` of the frame's grid), the raster is that window,
/// widened to hold every point's cell, and the result's `cells` holds its per-cell flags; without,
/// the whole frame. Away from the window's edges it is the whole run's raster, cell for cell.
pub fn smrf_in(
    positions: &[[f64; 3]],
    params: &SmrfParams,
    frame: &Frame,
    window: Option<[usize; 4]>,
    progress: &dyn Progress,
) -> Result<GroundResult, AlgoError> {
    params.validate()?;
    let n = positions.len();
    let finite: Vec<usize> = (0..n)
        .filter(|&i| positions[i].iter().all(|v| v.is_finite()))
        .collect();
    let mut out = GroundResult {
        ground: vec![false; n],
        non_finite_points: n - finite.len(),
        cell_size: frame.cell,
        grid_width: frame.nx,
        grid_height: frame.ny,
        ..GroundResult::default()
    };
    if finite.is_empty() {
        return Ok(out);
    }
    progress.report(0.0, "grid");

    // Local coordinates relative to the whole cloud's bbox minimum: exact for float32-sourced
    // UTM values and the reason the result does not depend on where the cloud sits.
    let min = frame.min;
    let local: Vec<[f64; 3]> = finite
        .iter()
        .map(|&i| {
            let p = positions[i];
            [p[0] - min[0], p[1] - min[1], p[2] - min[2]]
        })
        .collect();
    let cell = frame.cell;
    let lattice = Lattice::new(frame, window, &local);
    let grid = lattice.grid;
    let (nx, ny) = (grid.nx, grid.ny);

    let tun = params.tuning;
    let low_points = if tun.low_point_depth > 0.0 {
        low_points(&local, tun.low_point_depth, progress)?
    } else {
        vec![false; local.len()]
    };

    // 1. Minimum surface.
    let zmin = cell_minima(
        local
            .iter()
            .zip(&low_points)
            .filter(|(_, l)| !**l)
            .map(|(p, _)| p),
        &lattice,
    );
    let occupied: Vec<bool> = zmin.iter().map(|v| v.is_finite()).collect();
    out.occupied_cells = occupied.iter().filter(|&&o| o).count();
    let mut surface = zmin.clone();
    inpaint(&mut surface, &grid, progress)?;
    progress.report(0.15, "low outliers");

    // 2. Low outliers: pits in the minimum surface (opening of the inverted surface).
    let inverted: Vec<f64> = surface.iter().map(|v| -v).collect();
    let low = progressive_filter(
        &inverted,
        &grid,
        tun.low_slope,
        None,
        tun.low_radius.max(1),
        (progress, 0.0, 0.0),
    )?;
    out.low_cells = low.iter().filter(|&&l| l).count();
    if out.low_cells > 0 {
        for (c, s) in surface.iter_mut().enumerate() {
            if low[c] || !occupied[c] {
                *s = f64::NAN;
            } else {
                *s = zmin[c];
            }
        }
        if surface.iter().any(|v| v.is_finite()) {
            inpaint(&mut surface, &grid, progress)?;
        } else {
            // Every occupied cell low is impossible (the highest cell never is); keep going
            // on the unfiltered surface rather than fail.
            surface.clone_from(&zmin);
            inpaint(&mut surface, &grid, progress)?;
        }
    }
    progress.report(0.25, "objects");

    // 3. Objects by progressive opening.
    let max_radius = ((params.window_max / cell).ceil() as usize).max(1);
    let regional = if tun.slope_adapt > 0.0 {
        let e = morph(&surface, &grid, max_radius, Extremum::Min, progress)?;
        let o = morph(&e, &grid, max_radius, Extremum::Max, progress)?;
        let mut s = slope_magnitude(&o, &grid);
        s.iter_mut().for_each(|v| *v *= tun.slope_adapt);
        Some(s)
    } else {
        None
    };
    let mut object = progressive_filter(
        &surface,
        &grid,
        params.slope,
        regional.as_deref(),
        max_radius,
        (progress, 0.25, 0.6),
    )?;
    if tun.grow_slope > 0.0 {
        let before = object.clone();
        grow_ground(
            &zmin,
            &mut object,
            &low,
            &grid,
            tun.grow_slope,
            tun.grow_gap,
        );
        if tun.plateau_drop > 0.0 {
            let grown: Vec<bool> = before.iter().zip(&object).map(|(&b, &o)| b && !o).collect();
            let reach = max_radius;
            for c in plateaus(
                &zmin,
                &grown,
                &grid,
                tun.plateau_drop,
                tun.plateau_slope,
                reach,
            ) {
                object[c] = true;
            }
        }
    }
    out.object_cells = object.iter().filter(|&&o| o).count();
    progress.report(0.85, "dtm");

    // 4. Provisional DTM from the cells that are neither empty, low nor object.
    let mut dtm: Vec<f64> = (0..nx * ny)
        .map(|c| {
            if occupied[c] && !low[c] && !object[c] {
                zmin[c]
            } else {
                f64::NAN
            }
        })
        .collect();
    if dtm.iter().any(|v| v.is_finite()) {
        inpaint(&mut dtm, &grid, progress)?;
    } else {
        dtm = surface;
    }
    let gradient = slope_magnitude(&dtm, &grid);
    progress.report(0.95, "classify");

    // 5. Points against the DTM.
    let scaler = params.elevation_scaler;
    let flags = classify(
        &local,
        &lattice,
        &dtm,
        &gradient,
        params.elevation_threshold,
        scaler,
    );
    progress.report(0.96, "second dtm");

    // 6. Second DTM from the accepted points themselves.
    let support = refine(&local, &flags, RefineMode::DropOnly, &tun, progress)?;
    let mut dtm2 = cell_minima(
        local
            .iter()
            .zip(&support)
            .filter(|(_, g)| **g)
            .map(|(p, _)| p),
        &lattice,
    );
    let flags = if dtm2.iter().any(|v| v.is_finite()) {
        inpaint(&mut dtm2, &grid, progress)?;
        let gradient2 = slope_magnitude(&dtm2, &grid);
        let thr2 = params.elevation_threshold.min(tun.second_threshold);
        classify(&local, &lattice, &dtm2, &gradient2, thr2, scaler)
    } else {
        flags
    };
    progress.report(0.98, "refine");

    // 7. Point-level refinement.
    let flags = refine(&local, &flags, RefineMode::DropAndTakeBack, &tun, progress)?;
    let flags: Vec<bool> = flags
        .iter()
        .zip(&low_points)
        .map(|(&g, &l)| g && !l)
        .collect();
    for (&i, &g) in finite.iter().zip(&flags) {
        out.ground[i] = g;
    }
    out.ground_points = flags.iter().filter(|&&g| g).count();
    if window.is_some() {
        out.window = [lattice.x0, lattice.y0, nx, ny];
        out.cells = (0..nx * ny)
            .map(|c| {
                [
                    (occupied[c], CELL_OCCUPIED),
                    (low[c], CELL_LOW),
                    (object[c], CELL_OBJECT),
                ]
                .iter()
                .filter(|(on, _)| *on)
                .fold(0, |bits, (_, bit)| bits | bit)
            })
            .collect();
    }
    progress.report(1.0, "done");
    Ok(out)
}

/// Takes object cells back as terrain where they join terrain without a step: breadth-first
/// from every occupied non-object, non-low cell into 8-neighbouring object cells whose lowest
/// point differs from the accepted neighbour's by at most `max_slope` times their distance.
/// Terrain is continuous (an embankment flank, a ramp, a cut terrace rim rises at a finite
/// slope) while buildings and canopy stand behind a wall or crown edge metres high; the
/// openings cannot tell the two apart once the feature is narrower than the disk, continuity
/// can. Only cell minima are compared, never inpainted values: a membrane across the empty
/// cells of a wall's scan shadow is a gentle ramp onto the roof. Up to `max_gap` empty cells
/// may lie between two compared cells (sparse data leave gaps on a crown), the allowed step
/// growing with the distance.
fn grow_ground(
    zmin: &[f64],
    object: &mut [bool],
    low: &[bool],
    g: &Grid,
    max_slope: f64,
    max_gap: usize,
) {
    let (nx, ny) = (g.nx, g.ny);
    let step = max_slope * g.cell;
    let mut seen: Vec<bool> = (0..nx * ny).map(|c| !object[c] || low[c]).collect();
    let mut queue: std::collections::VecDeque<(usize, f64, usize)> = (0..nx * ny)
        .filter(|&c| !object[c] && !low[c] && zmin[c].is_finite())
        .map(|c| (c, zmin[c], 0))
        .collect();
    while let Some((c, h, gap)) = queue.pop_front() {
        let (x, y) = (c % nx, c / nx);
        for (dx, dy) in [
            (-1, 0),
            (1, 0),
            (0, -1),
            (0, 1),
            (-1, -1),
            (1, -1),
            (-1, 1),
            (1, 1),
        ] {
            let (Some(xn), Some(yn)) = (x.checked_add_signed(dx), y.checked_add_signed(dy)) else {
                continue;
            };
            if xn >= nx || yn >= ny {
                continue;
            }
            let n = yn * nx + xn;
            if seen[n] {
                continue;
            }
            let dist = gap as f64 + if dx != 0 && dy != 0 { 1.414 } else { 1.0 };
            if zmin[n].is_finite() {
                if (zmin[n] - h).abs() <= step * dist {
                    seen[n] = true;
                    object[n] = false;
                    queue.push_back((n, zmin[n], 0));
                }
            } else if gap < max_gap {
                seen[n] = true;
                queue.push_back((n, h, gap + 1));
            }
        }
    }
}

/// Grown cells (see [`grow_ground`]) that lie between two cliffs: walking from the cell along
/// one of four axes, in both directions, through grown (or empty) cells only, a cliff top is met within
/// `reach` cells on each side. A cliff top is an occupied cell with an occupied cell within two
/// cells that is more than `drop` lower and lower by more than `slope` times the distance (a
/// wall or a deck edge, not an embankment flank). A bridge deck reached from its ramps, or a
/// roof reached from the uphill side of a slope, has its edges on both sides; a terrace has its
/// rim on one side only, an embankment none.
fn plateaus(
    zmin: &[f64],
    grown: &[bool],
    g: &Grid,
    drop: f64,
    slope: f64,
    reach: usize,
) -> Vec<usize> {
    let (nx, ny) = (g.nx, g.ny);
    let at = |x: isize, y: isize| -> Option<usize> {
        (x >= 0 && y >= 0 && (x as usize) < nx && (y as usize) < ny)
            .then(|| y as usize * nx + x as usize)
    };
    let cliff: Vec<bool> = (0..nx * ny)
        .into_par_iter()
        .map(|c| {
            if !grown[c] || !zmin[c].is_finite() {
                return false;
            }
            let (x, y) = ((c % nx) as isize, (c / nx) as isize);
            (-2..=2isize).any(|dy| {
                (-2..=2isize).any(|dx| {
                    at(x + dx, y + dy).is_some_and(|n| {
                        let d = zmin[c] - zmin[n];
                        let dist = ((dx * dx + dy * dy) as f64).sqrt() * g.cell;
                        d > drop && d > slope * dist
                    })
                })
            })
        })
        .collect();
    let hits = |c: usize, dx: isize, dy: isize| -> bool {
        let (mut x, mut y) = ((c % nx) as isize, (c / nx) as isize);
        for _ in 0..=reach {
            let Some(n) = at(x, y) else { return false };
            if cliff[n] {
                return true;
            }
            // Empty cells (scan gaps on a deck) are walked over; terrain or objects end it.
            if zmin[n].is_finite() && !grown[n] {
                return false;
            }
            x += dx;
            y += dy;
        }
        false
    };
    (0..nx * ny)
        .into_par_iter()
        .filter(|&c| {
            grown[c]
                && [(1, 0), (0, 1), (1, 1), (1, -1)]
                    .iter()
                    .any(|&(dx, dy)| hits(c, dx, dy) && hits(c, -dx, -dy))
        })
        .collect()
}

/// The lowest z of the points in each cell; NaN where a cell has none.
fn cell_minima<'a>(points: impl Iterator<Item = &'a [f64; 3]>, lattice: &Lattice) -> Vec<f64> {
    let mut zmin = vec![f64::NAN; lattice.grid.nx * lattice.grid.ny];
    for p in points {
        let c = lattice.index_of(p[0], p[1]);
        // NaN.min(z) == z, so the first point initialises the cell.
        zmin[c] = zmin[c].min(p[2]);
    }
    zmin
}

/// A point is ground iff `|z − dtm| ≤ thr + scaler · |∇dtm|` at its position, both
/// interpolated bilinearly between cell centres.
fn classify(
    local: &[[f64; 3]],
    lattice: &Lattice,
    dtm: &[f64],
    gradient: &[f64],
    thr: f64,
    scaler: f64,
) -> Vec<bool> {
    local
        .par_iter()
        .map(|p| {
            let h = lattice.bilinear(dtm, p[0], p[1]);
            let s = lattice.bilinear(gradient, p[0], p[1]);
            (p[2] - h).abs() <= thr + scaler * s
        })
        .collect()
}

/// Neighbours of the local ground plane in [`refine`]. A count rather than a radius so that it
/// adapts to the point density: 12 neighbours span about two point spacings around the point,
/// local enough to follow breaklines, enough to average the vertical noise of a plane fit.
const REFINE_NEIGHBORS: usize = 12;
/// Height (m) above the local ground plane beyond which a grid-accepted point is rejected, and
/// within which a grid-rejected point is taken back: a few times the vertical noise of airborne
/// LiDAR (≈ 0.1 m), below the 0.5 m grid tolerance because the plane has no grid error. Also
/// the tolerance against the second DTM (step 6), a surface of point minima.
const REFINE_THRESHOLD: f64 = 0.4;
/// Extra allowance (m per unit slope) above the local plane: on steep terrain a plane through
/// ~12 points misses the surface's curvature and roughness in proportion to the slope.
const REFINE_SCALER: f64 = 1.0;
/// Points per parallel work unit of [`each_point`] (well under the cancel-check budget).
const REFINE_CHUNK: usize = 4096;

/// Point-level second pass. The grid DTM is a cell-minimum surface: on slopes (and on coarse
/// grids, when the data are sparse) it lies up to slope · cell below the terrain, which the
/// `elevationScaler` term must forgive, and that tolerance lets low vegetation on slopes
/// through. Here every point is re-tested against a least-squares plane through its
/// [`REFINE_NEIGHBORS`] nearest (in xy) grid-accepted points, itself excluded: a surface at the
/// point spacing rather than the cell size, without the minimum's downhill bias.
/// - An accepted point stays ground iff it is at most `REFINE_THRESHOLD + REFINE_SCALER · slope`
///   above that plane. Below is always fine: a low point among ground points is ground (real
///   pits were removed on the grid).
/// - A rejected point becomes ground iff it is within `REFINE_THRESHOLD` of the plane: a ground
///   point the grid missed next to accepted ground, e.g. at the rim of a cut terrace.
///
/// One pass only: iterating lets the re-acceptance creep into low objects step by step.
/// With [`RefineMode::DropOnly`] rejected points stay rejected (the second DTM's support).
fn refine(
    local: &[[f64; 3]],
    ground: &[bool],
    mode: RefineMode,
    tun: &Tuning,
    progress: &dyn Progress,
) -> Result<Vec<bool>, AlgoError> {
    let idx: Vec<usize> = (0..local.len()).filter(|&i| ground[i]).collect();
    // Fewer than 3 ground points define no plane; kiddo stores u32 items.
    if idx.len() < 3 || idx.len() > u32::MAX as usize {
        return Ok(ground.to_vec());
    }
    let pts: Vec<[f64; 2]> = idx.iter().map(|&i| [local[i][0], local[i][1]]).collect();
    let tree = xy_tree(&pts)?;
    // One extra neighbour because an accepted point finds itself.
    let kq = (REFINE_NEIGHBORS + 1).min(idx.len());
    each_point(local, progress, |i, p| {
        let nb = canonical_nearest(&tree, p, kq, &idx)
            .into_iter()
            .filter(|&q| q != i)
            .take(REFINE_NEIGHBORS)
            .map(|q| local[q]);
        match local_plane(p, nb) {
            Some((h, slope)) if ground[i] => {
                p[2] - h <= tun.refine_threshold + tun.refine_scaler * slope
            }
            Some((h, _)) if mode == RefineMode::DropAndTakeBack => {
                (p[2] - h).abs() <= tun.refine_threshold
            }
            Some(_) => false,
            None => ground[i],
        }
    })
}

/// The `k` nearest (in xy) of the points `idx` indexes (`tree` holds them in that order) to `p`,
/// by distance, then index: the same set and order whatever else the tree holds (a tile of a
/// larger cloud, whose points keep the cloud's order), where the tree alone would break ties at
/// the k-th distance, and order equal distances, by its own layout.
fn canonical_nearest(
    tree: &ImmutableKdTree<f64, 2>,
    p: &[f64; 3],
    k: usize,
    idx: &[usize],
) -> Vec<usize> {
    let query = |m: usize| {
        let m = NonZeroUsize::new(m.min(idx.len())).unwrap_or(NonZeroUsize::MIN);
        tree.query(&[p[0], p[1]])
            .nearest_n::<SquaredEuclidean<f64>>(m)
            .execute()
    };
    let mut m = k + 1;
    let mut found = query(m);
    // Widen until a neighbour beyond the k-th distance shows that every point at it was found.
    while k > 0
        && found.len() == m
        && found.len() < idx.len()
        && found[m - 1].distance == found[k - 1].distance
    {
        m *= 2;
        found = query(m);
    }
    let mut nb: Vec<(f64, usize)> = found
        .iter()
        .map(|r| (r.distance, idx[r.item as usize]))
        .collect();
    nb.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    nb.truncate(k);
    nb.into_iter().map(|(_, q)| q).collect()
}

/// A kd-tree over xy points (callers keep to `u32::MAX` points: kiddo stores u32 items).
fn xy_tree(pts: &[[f64; 2]]) -> Result<ImmutableKdTree<f64, 2>, AlgoError> {
    ImmutableKdTree::new_from_slice(pts)
        .map_err(|e| AlgoError::InvalidInput(format!("kd-tree construction failed: {e:?}")))
}

/// `test(i, point)` for every point, in parallel chunks of [`REFINE_CHUNK`] so that a cancel is
/// noticed between chunks.
fn each_point(
    local: &[[f64; 3]],
    progress: &dyn Progress,
    test: impl Fn(usize, &[f64; 3]) -> bool + Sync,
) -> Result<Vec<bool>, AlgoError> {
    let chunks: Result<Vec<Vec<bool>>, AlgoError> = local
        .par_chunks(REFINE_CHUNK)
        .enumerate()
        .map(|(ci, chunk)| {
            progress.check()?;
            Ok(chunk
                .iter()
                .enumerate()
                .map(|(j, p)| test(ci * REFINE_CHUNK + j, p))
                .collect())
        })
        .collect();
    Ok(chunks?.concat())
}

/// Neighbours of the point-level low-outlier test.
const LOW_NEIGHBORS: usize = 8;
/// Slope allowance (rise/run) of that test: a real pit's wall may be this steep.
const LOW_POINT_SLOPE: f64 = 1.0;

/// Points lying more than `depth` below every one of their [`LOW_NEIGHBORS`] nearest (xy)
/// neighbours, each allowed [`LOW_POINT_SLOPE`] times its distance: multipath and other returns
/// from under the surface. Terrain is continuous, so a true ground point has ground neighbours at
/// its level; a low outlier has nothing near it. Found before the minimum surface, which they
/// would otherwise pull down (and the openings with it).
fn low_points(
    local: &[[f64; 3]],
    depth: f64,
    progress: &dyn Progress,
) -> Result<Vec<bool>, AlgoError> {
    if local.len() <= LOW_NEIGHBORS || local.len() > u32::MAX as usize {
        return Ok(vec![false; local.len()]);
    }
    let pts: Vec<[f64; 2]> = local.iter().map(|p| [p[0], p[1]]).collect();
    let tree = xy_tree(&pts)?;
    let kq = NonZeroUsize::new(LOW_NEIGHBORS + 1).unwrap_or(NonZeroUsize::MIN);
    each_point(local, progress, |i, p| {
        let found = tree
            .query(&[p[0], p[1]])
            .nearest_n::<SquaredEuclidean<f64>>(kq)
            .execute();
        found
            .iter()
            .filter(|r| r.item as usize != i)
            .map(|r| {
                let q = local[r.item as usize];
                q[2] - LOW_POINT_SLOPE * r.distance.sqrt()
            })
            .fold(f64::INFINITY, f64::min)
            - p[2]
            > depth
    })
}

/// What [`refine`] may change: drop accepted points only, or also take rejected ones back.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RefineMode {
    DropOnly,
    DropAndTakeBack,
}

/// Least-squares plane z = a + b·dx + c·dy through `nb`, in coordinates relative to `p` (well
/// conditioned whatever the cloud's offset): returns the plane's height at `p` and its slope
/// √(b² + c²), or `None` with fewer than 3 neighbours.
pub fn local_plane(p: &[f64; 3], nb: impl Iterator<Item = [f64; 3]>) -> Option<(f64, f64)> {
    let (mut n, mut sx, mut sy, mut sxx, mut sxy, mut syy, mut sz, mut sxz, mut syz) =
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for q in nb {
        let (x, y, z) = (q[0] - p[0], q[1] - p[1], q[2] - p[2]);
        n += 1.0;
        sx += x;
        sy += y;
        sxx += x * x;
        sxy += x * y;
        syy += y * y;
        sz += z;
        sxz += x * z;
        syz += y * z;
    }
    if n < 3.0 {
        return None;
    }
    // Collinear (a road centre line, a scan line) or coincident neighbours leave the slope along
    // one direction undetermined; the ridge makes it 0 there instead of dividing by ~0.
    let ridge = 1e-9 * (sxx + syy) + 1e-12;
    let m = [[n, sx, sy], [sx, sxx + ridge, sxy], [sy, sxy, syy + ridge]];
    let v = [sz, sxz, syz];
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(&m);
    if !(d.is_finite() && d.abs() > 0.0) {
        return Some((p[2] + sz / n, 0.0));
    }
    let col = |k: usize| {
        let mut mk = m;
        for r in 0..3 {
            mk[r][k] = v[r];
        }
        det(&mk) / d
    };
    let (a, b, c) = (col(0), col(1), col(2));
    Some((p[2] + a, (b * b + c * c).sqrt()))
}

/// Mean point spacing √(area / n) of the (local, finite) points, with the area counted as the
/// occupied cells of a grid twice as coarse as the naive bbox spacing: about four points per
/// cell, so few cells inside the footprint are empty by chance, while holes and a
/// non-rectangular outline are not counted as area. Fed one point at a time (any order gives the
/// same count), so a cloud too large to hold gets the value its whole run would.
#[derive(Debug, Clone)]
struct AutoCell {
    n: usize,
    /// The coarse cell and grid, or `None` for a degenerate footprint.
    coarse: Option<(f64, usize, usize)>,
    /// One bit per coarse cell (as many as the bound below), set once occupied.
    seen: Vec<u64>,
    cells: usize,
    occupied: usize,
}

impl AutoCell {
    fn new(extent: [f64; 2], n: usize) -> AutoCell {
        let nf = n as f64;
        let w = extent[0].max(0.0);
        let h = extent[1].max(0.0);
        let long = w.max(h);
        // Degenerate footprints (a line or a point) have no area: any positive cell works, and
        // 1 m keeps the grid small.
        if long <= 0.0 {
            return AutoCell {
                n,
                coarse: None,
                seen: Vec::new(),
                cells: 0,
                occupied: 0,
            };
        }
        // The 2-D spacing, but never below the 1-D spacing along the long side: a strip narrower
        // than its point spacing is a line, and this also bounds the count grid below.
        let naive = (w * h / nf).sqrt().max(long / nf);
        let coarse = 2.0 * naive;
        let cx = (w / coarse).floor() as usize + 1;
        let cy = (h / coarse).floor() as usize + 1;
        // With naive ≥ √(wh/n) and ≥ long/n, cx·cy ≤ n/4 + n/2 + n/2 + 1: bounded by the input.
        let cells = cx.saturating_mul(cy).min(2 * n + 16);
        AutoCell {
            n,
            coarse: Some((coarse, cx, cy)),
            seen: vec![0; cells.div_ceil(64)],
            cells,
            occupied: 0,
        }
    }

    fn add(&mut self, p: &[f64; 3]) {
        let Some((coarse, cx, cy)) = self.coarse else {
            return;
        };
        let ix = ((p[0] / coarse) as usize).min(cx - 1);
        let iy = ((p[1] / coarse) as usize).min(cy - 1);
        let c = iy * cx + ix;
        if c < self.cells && self.seen[c / 64] & (1 << (c % 64)) == 0 {
            self.seen[c / 64] |= 1 << (c % 64);
            self.occupied += 1;
        }
    }

    fn spacing(&self) -> f64 {
        let Some((coarse, _, _)) = self.coarse else {
            return 1.0;
        };
        let area = self.occupied as f64 * coarse * coarse;
        let spacing = (area / self.n as f64).sqrt();
        if spacing.is_finite() && spacing > 0.0 {
            spacing
        } else {
            1.0
        }
    }
}

/// A regular grid over the local (bbox-min-relative) xy plane; row-major, rows along y.
#[derive(Debug, Clone, Copy)]
pub struct Grid {
    pub nx: usize,
    pub ny: usize,
    pub cell: f64,
}

/// Windows start (and end, inside the grid) at multiples of this many cells: the pyramid levels
/// of [`inpaint`] that a window shares with the whole grid (2⁶: holes up to about 64 cells wide,
/// a 40 m building at 0.6 m cells).
const WINDOW_ALIGN: usize = 64;

/// A window of a [`Frame`]'s grid (cells `x0..x0 + grid.nx`, `y0..y0 + grid.ny`): points are
/// binned and interpolated on the frame's lattice, clamped at the frame's borders as the whole
/// run does, then read from the window, so the window's cells are the whole run's cells.
#[derive(Debug, Clone, Copy)]
struct Lattice {
    grid: Grid,
    x0: usize,
    y0: usize,
    /// The frame's dimensions.
    full: [usize; 2],
}

impl Lattice {
    /// The window of `frame` covering `window` (clamped to the frame) and the cell of every
    /// local point; the whole frame without one.
    fn new(frame: &Frame, window: Option<[usize; 4]>, local: &[[f64; 3]]) -> Lattice {
        let whole = Lattice {
            grid: Grid {
                nx: frame.nx,
                ny: frame.ny,
                cell: frame.cell,
            },
            x0: 0,
            y0: 0,
            full: [frame.nx, frame.ny],
        };
        let Some([x0, x1, y0, y1]) = window else {
            return whole;
        };
        let (mut x0, mut x1) = (x0.min(frame.nx - 1), x1.clamp(1, frame.nx));
        let (mut y0, mut y1) = (y0.min(frame.ny - 1), y1.clamp(1, frame.ny));
        for p in local {
            let (ix, iy) = whole.global_cell(p[0], p[1]);
            (x0, x1) = (x0.min(ix), x1.max(ix + 1));
            (y0, y1) = (y0.min(iy), y1.max(iy + 1));
        }
        // Aligned to the inpainting's pyramid: the window's 2×2 blocks, at each of the first
        // levels, are the whole grid's, and its red–black colours too. A hole that the window
        // holds with its rim then fills exactly as in the whole grid (a coarse cell is unknown
        // only when all its children are, so each level's holes lie inside the finer level's,
        // and the values are the hole's rim's alone) until it has vanished, which takes
        // log2(its width) levels.
        let align = |lo: usize, hi: usize, n: usize| {
            let lo = lo / WINDOW_ALIGN * WINDOW_ALIGN;
            let hi = hi
                .div_ceil(WINDOW_ALIGN)
                .saturating_mul(WINDOW_ALIGN)
                .min(n);
            (lo, hi.max(lo + 1))
        };
        let (x0, x1) = align(x0, x1, frame.nx);
        let (y0, y1) = align(y0, y1, frame.ny);
        Lattice {
            grid: Grid {
                nx: x1 - x0,
                ny: y1 - y0,
                cell: frame.cell,
            },
            x0,
            y0,
            full: whole.full,
        }
    }

    fn global_cell(&self, x: f64, y: f64) -> (usize, usize) {
        // `as usize` saturates negatives to 0; min() keeps the max edge in the last cell.
        let ix = ((x / self.grid.cell) as usize).min(self.full[0] - 1);
        let iy = ((y / self.grid.cell) as usize).min(self.full[1] - 1);
        (ix, iy)
    }

    fn index_of(&self, x: f64, y: f64) -> usize {
        let (ix, iy) = self.global_cell(x, y);
        let (ix, iy) = (ix - self.x0, iy - self.y0);
        iy * self.grid.nx + ix.min(self.grid.nx - 1)
    }

    /// Bilinear interpolation between cell centres on the frame's lattice (clamped at its
    /// borders, as the whole run), reading the window (clamped at its edges).
    fn bilinear(&self, v: &[f64], x: f64, y: f64) -> f64 {
        let g = &self.grid;
        let (i0, i1, tx) = axis_weights(x / g.cell - 0.5, self.full[0]);
        let (j0, j1, ty) = axis_weights(y / g.cell - 0.5, self.full[1]);
        let wx = |i: usize| i.saturating_sub(self.x0).min(g.nx - 1);
        let wy = |j: usize| j.saturating_sub(self.y0).min(g.ny - 1);
        let (i0, i1, j0, j1) = (wx(i0), wx(i1), wy(j0), wy(j1));
        let a = v[j0 * g.nx + i0] * (1.0 - tx) + v[j0 * g.nx + i1] * tx;
        let b = v[j1 * g.nx + i0] * (1.0 - tx) + v[j1 * g.nx + i1] * tx;
        a * (1.0 - ty) + b * ty
    }
}

fn axis_weights(f: f64, n: usize) -> (usize, usize, f64) {
    if f <= 0.0 || n == 1 {
        return (0, 0, 0.0);
    }
    let i0 = (f.floor() as usize).min(n - 1);
    if i0 + 1 >= n {
        return (n - 1, n - 1, 0.0);
    }
    (i0, i0 + 1, f - i0 as f64)
}

/// |∇z| per cell by central differences (one-sided at the borders), in rise/run.
fn slope_magnitude(z: &[f64], g: &Grid) -> Vec<f64> {
    let (nx, ny) = (g.nx, g.ny);
    let mut out = vec![0.0; nx * ny];
    out.par_chunks_mut(nx).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            let d = |a: usize, b: usize, steps: usize| {
                if steps == 0 {
                    0.0
                } else {
                    (z[b] - z[a]) / (steps as f64 * g.cell)
                }
            };
            let (xl, xr) = (x.saturating_sub(1), (x + 1).min(nx - 1));
            let (yl, yr) = (y.saturating_sub(1), (y + 1).min(ny - 1));
            let gx = d(y * nx + xl, y * nx + xr, xr - xl);
            let gy = d(yl * nx + x, yr * nx + x, yr - yl);
            *o = (gx * gx + gy * gy).sqrt();
        }
    });
    out
}

/// Progressive opening (Pingel's step 3): for r = 1..=max_radius, open the input surface with
/// a disk of radius r and flag cells that the opening lowers by more than `slope · r · cell`.
///
/// Comparing with the input rather than with the previous step's opening (as PDAL does) is the
/// exact bound for terrain: where the surface has slope ≤ `slope`, every value within r cells
/// is at least `z − slope·r·cell`, so the opening (≥ the erosion) cannot drop further and such
/// terrain is never flagged. Anything dropping more stands out of slope-limited terrain, even a
/// dome-shaped tree crown that the per-step comparison lets through because it sinks only a
/// little at each radius. Reports progress in `[base, base + span]` of `(progress, base, span)`.
fn progressive_filter(
    z: &[f64],
    g: &Grid,
    slope: f64,
    extra: Option<&[f64]>,
    max_radius: usize,
    (progress, base, span): (&dyn Progress, f64, f64),
) -> Result<Vec<bool>, AlgoError> {
    let mut flagged = vec![false; z.len()];
    for r in 1..=max_radius {
        progress.check()?;
        let eroded = morph(z, g, r, Extremum::Min, progress)?;
        let opened = morph(&eroded, g, r, Extremum::Max, progress)?;
        let step = r as f64 * g.cell;
        let thr = slope * step;
        match extra {
            None => flagged
                .par_iter_mut()
                .zip(z.par_iter().zip(opened.par_iter()))
                .for_each(|(f, (a, b))| {
                    if a - b > thr {
                        *f = true;
                    }
                }),
            Some(extra) => flagged
                .par_iter_mut()
                .zip(z.par_iter().zip(opened.par_iter()).zip(extra.par_iter()))
                .for_each(|(f, ((a, b), e))| {
                    if a - b > thr + e * step {
                        *f = true;
                    }
                }),
        }
        if span > 0.0 {
            progress.report(base + span * r as f64 / max_radius as f64, "objects");
        }
    }
    Ok(flagged)
}

#[derive(Clone, Copy)]
pub enum Extremum {
    Min,
    Max,
}

impl Extremum {
    pub fn pick(self, a: f64, b: f64) -> f64 {
        match self {
            Extremum::Min => a.min(b),
            Extremum::Max => a.max(b),
        }
    }
    pub fn identity(self) -> f64 {
        match self {
            Extremum::Min => f64::INFINITY,
            Extremum::Max => f64::NEG_INFINITY,
        }
    }
}

/// Grey erosion (Min) or dilation (Max) with the disk dx² + dy² ≤ r², cells outside the grid
/// ignored. The disk is a stack of horizontal spans; each span is a 1-D sliding extremum
/// (van Herk / Gil–Werman, O(1) per cell whatever its width), so the cost is O(cells · r)
/// rather than O(cells · r²).
pub fn morph(
    z: &[f64],
    g: &Grid,
    r: usize,
    ext: Extremum,
    progress: &dyn Progress,
) -> Result<Vec<f64>, AlgoError> {
    let (nx, ny) = (g.nx, g.ny);
    let half: Vec<usize> = (0..=r)
        .map(|dy| ((r * r - dy * dy) as f64).sqrt().floor() as usize)
        .collect();
    let mut out = vec![ext.identity(); nx * ny];
    out.par_chunks_mut(nx).enumerate().try_for_each_init(
        || (Vec::new(), Vec::new(), Vec::new()),
        |(pad, pre, suf), (y, row)| {
            if y % 64 == 0 {
                progress.check()?;
            }
            let y0 = y.saturating_sub(r);
            let y1 = (y + r).min(ny - 1);
            for sy in y0..=y1 {
                let w = half[sy.abs_diff(y)];
                sliding(&z[sy * nx..(sy + 1) * nx], w, ext, row, pad, pre, suf);
            }
            Ok(())
        },
    )?;
    Ok(out)
}

/// `acc[x] = ext(acc[x], ext over src[x−w..=x+w])` for a row, in O(len) via block prefix and
/// suffix extrema over the row padded by `w` identity values on both sides.
pub fn sliding(
    src: &[f64],
    w: usize,
    ext: Extremum,
    acc: &mut [f64],
    pad: &mut Vec<f64>,
    pre: &mut Vec<f64>,
    suf: &mut Vec<f64>,
) {
    if w == 0 {
        for (a, &s) in acc.iter_mut().zip(src) {
            *a = ext.pick(*a, s);
        }
        return;
    }
    let k = 2 * w + 1;
    let id = ext.identity();
    pad.clear();
    pad.resize(w, id);
    pad.extend_from_slice(src);
    // Pad to a whole number of blocks so every block has a full prefix/suffix.
    let len = (src.len() + 2 * w).div_ceil(k) * k;
    pad.resize(len, id);
    pre.clear();
    pre.resize(len, id);
    suf.clear();
    suf.resize(len, id);
    for b in (0..len).step_by(k) {
        let mut m = id;
        for i in b..b + k {
            m = ext.pick(m, pad[i]);
            pre[i] = m;
        }
        let mut m = id;
        for i in (b..b + k).rev() {
            m = ext.pick(m, pad[i]);
            suf[i] = m;
        }
    }
    // Output x covers padded [x, x + 2w]: the suffix of its block from x and the prefix of
    // the next block up to x + 2w (the same block when x is a block start).
    for (x, a) in acc.iter_mut().enumerate() {
        let v = ext.pick(suf[x], pre[x + 2 * w]);
        *a = ext.pick(*a, v);
    }
}

/// Fills the NaN cells of `v` with a harmonic (Laplace) membrane through the finite cells.
/// Coarse to fine: the coarser level (2×2 means of the known cells) is solved first, upsampled
/// bilinearly as the initial guess, then smoothed by red–black Gauss–Seidel on the unknown
/// cells only, so large holes (buildings, water) converge in O(cells) work.
pub fn inpaint(v: &mut [f64], g: &Grid, progress: &dyn Progress) -> Result<(), AlgoError> {
    progress.check()?;
    let (nx, ny) = (g.nx, g.ny);
    let known: Vec<bool> = v.iter().map(|x| x.is_finite()).collect();
    let known_count = known.iter().filter(|&&k| k).count();
    if known_count == known.len() {
        return Ok(());
    }
    if known_count == 0 {
        // Nothing to interpolate from: the callers never ask, but a flat zero surface is a
        // harmless answer.
        v.iter_mut().for_each(|x| *x = 0.0);
        return Ok(());
    }
    if nx <= 2 && ny <= 2 {
        let mean = v.iter().filter(|x| x.is_finite()).sum::<f64>() / known_count as f64;
        v.iter_mut()
            .filter(|x| !x.is_finite())
            .for_each(|x| *x = mean);
        return Ok(());
    }
    // Coarse level.
    let (cx, cy) = (nx.div_ceil(2), ny.div_ceil(2));
    let mut coarse = vec![f64::NAN; cx * cy];
    for j in 0..cy {
        for i in 0..cx {
            let mut s = 0.0;
            let mut c = 0usize;
            for y in 2 * j..(2 * j + 2).min(ny) {
                for x in 2 * i..(2 * i + 2).min(nx) {
                    let val = v[y * nx + x];
                    if val.is_finite() {
                        s += val;
                        c += 1;
                    }
                }
            }
            if c > 0 {
                coarse[j * cx + i] = s / c as f64;
            }
        }
    }
    let cg = Grid {
        nx: cx,
        ny: cy,
        cell: g.cell * 2.0,
    };
    inpaint(&mut coarse, &cg, progress)?;
    // Initial guess: bilinear from the coarse cell centres (fine centre (x+0.5) in coarse
    // units is (x+0.5)/2, i.e. coarse index (x+0.5)/2 − 0.5).
    v.par_chunks_mut(nx).enumerate().for_each(|(y, row)| {
        let (j0, j1, ty) = axis_weights((y as f64 + 0.5) / 2.0 - 0.5, cy);
        for (x, val) in row.iter_mut().enumerate() {
            if !val.is_finite() {
                let (i0, i1, tx) = axis_weights((x as f64 + 0.5) / 2.0 - 0.5, cx);
                let a = coarse[j0 * cx + i0] * (1.0 - tx) + coarse[j0 * cx + i1] * tx;
                let b = coarse[j1 * cx + i0] * (1.0 - tx) + coarse[j1 * cx + i1] * tx;
                *val = a * (1.0 - ty) + b * ty;
            }
        }
    });
    // Smoothing: enough sweeps to converge the wavelengths the coarse level cannot represent.
    const SWEEPS: usize = 40;
    for _ in 0..SWEEPS {
        for colour in 0..2 {
            relax(v, &known, nx, ny, colour);
        }
    }
    Ok(())
}

/// One red–black Gauss–Seidel half-sweep of the Laplace equation on the unknown cells
/// (mean of the in-grid 4-neighbours; missing neighbours = reflecting border).
fn relax(v: &mut [f64], known: &[bool], nx: usize, ny: usize, colour: usize) {
    // Cells of one colour depend only on the other colour, so a snapshot of the other colour
    // makes the rows independent and parallel.
    let snapshot = v.to_vec();
    v.par_chunks_mut(nx).enumerate().for_each(|(y, row)| {
        let start = (y + colour) % 2;
        for x in (start..nx).step_by(2) {
            let c = y * nx + x;
            if known[c] {
                continue;
            }
            let mut s = 0.0;
            let mut k = 0.0;
            if x > 0 {
                s += snapshot[c - 1];
                k += 1.0;
            }
            if x + 1 < nx {
                s += snapshot[c + 1];
                k += 1.0;
            }
            if y > 0 {
                s += snapshot[c - nx];
                k += 1.0;
            }
            if y + 1 < ny {
                s += snapshot[c + nx];
                k += 1.0;
            }
            if k > 0.0 {
                row[x] = s / k;
            }
        }
    });
}

//! Synthetic clouds: the seed course's uniform random cube, and a spinning multi-beam LiDAR ray-cast
//! against a `raycast::Scene`.
//!
//! Determinism: every random draw of a ray comes from its own SplitMix64 stream keyed by
//! (seed, frame, ring, azimuth index), and rays are cut into blocks whose results are concatenated in
//! order, so the output is the same bytes whatever the thread count.

use rayon::prelude::*;

use super::raycast::{GROUND_ID, Scene, V3, unit};
use super::spatial::SplitMix64;
use super::{AlgoError, Progress};

/// Range below which intensity does not grow any more (see `intensity`).
pub const INTENSITY_REFERENCE_RANGE: f64 = 10.0;

/// `count` points uniform in [0, size)³: `numpy.random.rand(count, 3) * size` with a portable
/// generator (SplitMix64, 53-bit uniforms), so a seed gives the same cloud forever.
pub fn random_cube(count: usize, size: f64, seed: u64) -> Vec<V3> {
    let mut rng = SplitMix64(seed);
    (0..count)
        .map(|_| {
            let x = unit(&mut rng) * size;
            let y = unit(&mut rng) * size;
            let z = unit(&mut rng) * size;
            [x, y, z]
        })
        .collect()
}

/// A spinning LiDAR: one beam per elevation, fired at `azimuth_steps` evenly spaced azimuths per turn.
#[derive(Debug, Clone, PartialEq)]
pub struct Sensor {
    pub elevations_deg: Vec<f64>,
    pub azimuth_steps: usize,
    pub min_range: f64,
    pub max_range: f64,
    /// Standard deviation of the Gaussian noise added to each measured range (metres).
    pub range_noise_std: f64,
    /// Probability that a return is lost.
    pub dropout: f64,
}

impl Sensor {
    pub fn rays_per_frame(&self) -> u64 {
        self.elevations_deg.len() as u64 * self.azimuth_steps as u64
    }
}

/// A sensor pose: position of the optical centre and heading (degrees, counter-clockwise from +x).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub position: V3,
    pub yaw_deg: f64,
}

/// What the surfaces look like to the sensor: a reflectivity per shape id, and the ground's.
#[derive(Debug, Clone, PartialEq)]
pub struct Materials {
    pub shapes: Vec<f32>,
    pub ground: f32,
}

/// A simulated scan, one entry per return, ordered by frame, azimuth, then ring.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Scan {
    pub positions: Vec<V3>,
    pub intensity: Vec<f32>,
    pub ring: Vec<u16>,
    pub frame: Vec<u32>,
    pub range: Vec<f32>,
    pub stats: ScanStats,
}

#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
#[serde(rename_all = "camelCase")]
pub struct ScanStats {
    pub rays: u64,
    pub returns: u64,
    /// Hits lost to `dropout`.
    pub dropouts: u64,
    /// Rays that hit nothing within `maxRange`.
    pub misses: u64,
    /// Rays whose first surface is closer than `minRange`, or whose noisy range left the window.
    pub out_of_window: u64,
    pub returns_per_frame: Vec<u64>,
}

/// Intensity in [0, 1]: reflectivity × |cos incidence| × min(1, (R₀ / range)²) with
/// R₀ = `INTENSITY_REFERENCE_RANGE`, i.e. Lambertian, with inverse-square falloff beyond R₀.
pub fn intensity(reflectivity: f64, cos_incidence: f64, range: f64) -> f64 {
    let falloff = if range > INTENSITY_REFERENCE_RANGE {
        (INTENSITY_REFERENCE_RANGE / range).powi(2)
    } else {
        1.0
    };
    reflectivity * cos_incidence.abs() * falloff
}

/// The random stream of one ray. Frames and azimuth indices stay below 2^24 and rings below 2^16
/// (the caller validates), so keys never collide.
#[inline]
fn ray_rng(seed: u64, frame: u32, ring: usize, azimuth: usize) -> SplitMix64 {
    let key = ((frame as u64) << 40) ^ ((azimuth as u64) << 16) ^ ring as u64;
    let mut mix = SplitMix64(seed ^ key.wrapping_mul(0xD6E8_FEB8_6659_FD93));
    SplitMix64(mix.next_u64())
}

/// A standard normal draw (Box–Muller).
#[inline]
fn gaussian(rng: &mut SplitMix64) -> f64 {
    let u1 = 1.0 - unit(rng); // (0, 1]
    let u2 = unit(rng);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Azimuth columns per parallel block.
const BLOCK_COLUMNS: usize = 32;

#[derive(Default)]
struct Block {
    positions: Vec<V3>,
    intensity: Vec<f32>,
    ring: Vec<u16>,
    range: Vec<f32>,
    dropouts: u64,
    misses: u64,
    out_of_window: u64,
}

/// Casts every beam of every pose into the scene.
pub fn lidar(
    scene: &Scene,
    materials: &Materials,
    sensor: &Sensor,
    poses: &[Pose],
    seed: u64,
    progress: &dyn Progress,
) -> Result<Scan, AlgoError> {
    let rings = sensor.elevations_deg.len();
    let steps = sensor.azimuth_steps;
    if rings == 0 || steps == 0 {
        return Err(AlgoError::InvalidInput(
            "the sensor has no beams or no azimuth steps".into(),
        ));
    }
    let elev: Vec<(f64, f64)> = sensor
        .elevations_deg
        .iter()
        .map(|e| {
            let r = e.to_radians();
            (r.cos(), r.sin())
        })
        .collect();
    let blocks_per_frame = steps.div_ceil(BLOCK_COLUMNS);
    let total_blocks = blocks_per_frame * poses.len();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let blocks: Vec<Block> = (0..total_blocks)
        .into_par_iter()
        .map(|b| {
            progress.check()?;
            let frame = b / blocks_per_frame;
            let pose = &poses[frame];
            let first = (b % blocks_per_frame) * BLOCK_COLUMNS;
            let last = (first + BLOCK_COLUMNS).min(steps);
            let mut out = Block::default();
            let o = pose.position;
            for az in first..last {
                let a =
                    pose.yaw_deg.to_radians() + std::f64::consts::TAU * az as f64 / steps as f64;
                let (sa, ca) = a.sin_cos();
                for (ring, &(ce, se)) in elev.iter().enumerate() {
                    let d = [ce * ca, ce * sa, se];
                    let mut rng = ray_rng(seed, frame as u32, ring, az);
                    let u_drop = unit(&mut rng);
                    let noise = gaussian(&mut rng);
                    let Some(hit) = scene.closest_hit(&o, &d, 0.0, sensor.max_range) else {
                        out.misses += 1;
                        continue;
                    };
                    let r = hit.t + sensor.range_noise_std * noise;
                    if hit.t < sensor.min_range || r < sensor.min_range || r > sensor.max_range {
                        out.out_of_window += 1;
                        continue;
                    }
                    if u_drop < sensor.dropout {
                        out.dropouts += 1;
                        continue;
                    }
                    let refl = if hit.id == GROUND_ID {
                        materials.ground
                    } else {
                        materials
                            .shapes
                            .get(hit.id as usize)
                            .copied()
                            .unwrap_or(0.0)
                    };
                    let cos = hit.normal[0] * d[0] + hit.normal[1] * d[1] + hit.normal[2] * d[2];
                    out.positions
                        .push([o[0] + r * d[0], o[1] + r * d[1], o[2] + r * d[2]]);
                    out.intensity
                        .push(intensity(refl as f64, cos, hit.t) as f32);
                    out.ring.push(ring as u16);
                    out.range.push(r as f32);
                }
            }
            let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            if n.is_multiple_of(64) {
                progress.report(n as f64 / total_blocks as f64, "casting rays");
            }
            Ok(out)
        })
        .collect::<Result<_, AlgoError>>()?;
    progress.check()?;
    let returns: usize = blocks.iter().map(|b| b.positions.len()).sum();
    let mut scan = Scan {
        positions: Vec::with_capacity(returns),
        intensity: Vec::with_capacity(returns),
        ring: Vec::with_capacity(returns),
        frame: Vec::with_capacity(returns),
        range: Vec::with_capacity(returns),
        stats: ScanStats {
            rays: sensor.rays_per_frame() * poses.len() as u64,
            returns_per_frame: vec![0; poses.len()],
            ..Default::default()
        },
    };
    for (b, block) in blocks.into_iter().enumerate() {
        let frame = b / blocks_per_frame;
        let n = block.positions.len();
        scan.stats.returns_per_frame[frame] += n as u64;
        scan.stats.dropouts += block.dropouts;
        scan.stats.misses += block.misses;
        scan.stats.out_of_window += block.out_of_window;
        scan.positions.extend(block.positions);
        scan.intensity.extend(block.intensity);
        scan.ring.extend(block.ring);
        scan.range.extend(block.range);
        scan.frame.extend(std::iter::repeat_n(frame as u32, n));
    }
    scan.stats.returns = returns as u64;
    Ok(scan)
}

/// A sensor model's nominal geometry.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorModel {
    pub elevations_deg: Vec<f64>,
    pub azimuth_resolution_deg: f64,
    pub min_range: f64,
    pub max_range: f64,
}

/// `n` angles evenly spaced from `first` to `last` inclusive.
fn linspace(first: f64, last: f64, n: usize) -> Vec<f64> {
    (0..n)
        .map(|i| first + (last - first) * i as f64 / (n - 1) as f64)
        .collect()
}

/// The published vertical angle tables, listed bottom beam first (ring 0 = lowest).
/// - `vlp16`: Velodyne VLP-16 user manual (rev. D), laser table: −15°..+15° in 2° steps; 0.2° azimuth
///   at 10 Hz; 100 m range.
/// - `hdl32`: Velodyne HDL-32E user manual: −30.67°..+10.67° in 4/3° steps; 0.16° at 10 Hz; 100 m.
/// - `hdl64`: Velodyne HDL-64E S2/S3 manual: an upper block of 32 lasers from −8.33° to +2.0° (≈1/3°
///   apart) and a lower block of 32 from −24.33° to −8.83° (≈1/2° apart); 0.17° at 10 Hz; 120 m.
/// - `os1-64` / `os1-128`: Ouster OS1 (rev. 6/7) datasheet: 45° vertical field of view (±22.5°),
///   beams uniformly spaced; 1024 columns (0.3515625°) at 10 Hz; 120 m.
pub fn sensor_model(preset: &str) -> Option<SensorModel> {
    let (elevations_deg, azimuth_resolution_deg, min_range, max_range) = match preset {
        "vlp16" => (linspace(-15.0, 15.0, 16), 0.2, 0.5, 100.0),
        "hdl32" => (
            (0..32).map(|i| -30.67 + i as f64 * 4.0 / 3.0).collect(),
            0.16,
            1.0,
            100.0,
        ),
        "hdl64" => {
            let mut e = linspace(-24.33, -8.83, 32);
            e.extend(linspace(-8.33, 2.0, 32));
            (e, 0.17, 1.0, 120.0)
        }
        "os1-64" => (linspace(-22.5, 22.5, 64), 360.0 / 1024.0, 0.3, 120.0),
        "os1-128" => (linspace(-22.5, 22.5, 128), 360.0 / 1024.0, 0.3, 120.0),
        _ => return None,
    };
    Some(SensorModel {
        elevations_deg,
        azimuth_resolution_deg,
        min_range,
        max_range,
    })
}

//! `simulate` job: makes a new cloud from nothing — the seed course's random cube, or a multi-beam
//! LiDAR ray-cast against a scene of ground, boxes, spheres, cylinders and meshes from earlier jobs.

use serde::{Deserialize, Serialize};
use serde_json::json;
use utoipa::ToSchema;

use super::{ArtifactRef, JobError, JobOutput, JobResult, LoadedInputs, OutputCloud, positive};
use crate::algo::Progress;
use crate::algo::raycast::{Ground, Scene, Shape, Terrain};
use crate::algo::simulate::{Materials, Pose, Sensor, lidar, random_cube, sensor_model};
use crate::cloud::{FieldData, PointCloud, ScalarType};
use crate::io::ply::read_mesh;

/// How to make the cloud.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "camelCase")]
pub enum SimulateMethod {
    /// `count` points uniform in [0, size)³ (the seed course's `numpy.random.rand(N, 3) * size`).
    #[default]
    Random,
    /// A spinning multi-beam LiDAR ray-cast against `scene` from each of `poses`.
    Lidar,
}

/// Sensor models with published vertical angle tables (see docs/jobs/simulate.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub enum SensorPreset {
    #[serde(rename = "vlp16")]
    Vlp16,
    #[serde(rename = "hdl32")]
    Hdl32,
    #[serde(rename = "hdl64")]
    Hdl64,
    #[serde(rename = "os1-64")]
    Os1_64,
    #[serde(rename = "os1-128")]
    Os1_128,
}

impl SensorPreset {
    fn name(self) -> &'static str {
        match self {
            SensorPreset::Vlp16 => "vlp16",
            SensorPreset::Hdl32 => "hdl32",
            SensorPreset::Hdl64 => "hdl64",
            SensorPreset::Os1_64 => "os1-64",
            SensorPreset::Os1_128 => "os1-128",
        }
    }
}

/// The sensor: a `preset`, or custom `elevationsDeg`; the other fields override the preset's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = SimulateSensor)]
#[serde(rename_all = "camelCase", default, deny_unknown_fields)]
pub struct SensorParams {
    /// vlp16 (default when `elevationsDeg` is absent), hdl32, hdl64, os1-64 or os1-128.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub preset: Option<SensorPreset>,
    /// Beam elevations in degrees, ring 0 first (instead of a preset).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub elevations_deg: Option<Vec<f64>>,
    /// Degrees between firings; 360 / it is rounded to whole steps. Default: the preset's, or 0.2.
    pub azimuth_resolution_deg: Option<f64>,
    /// Metres; closer surfaces block the beam and give no return. Default: the preset's, or 0.5.
    pub min_range: Option<f64>,
    /// Metres. Default: the preset's, or 100.
    pub max_range: Option<f64>,
    /// Standard deviation of Gaussian range noise, metres.
    pub range_noise_std: f64,
    /// Probability that a return is lost.
    pub dropout: f64,
}

impl Default for SensorParams {
    fn default() -> Self {
        SensorParams {
            preset: None,
            elevations_deg: None,
            azimuth_resolution_deg: None,
            min_range: None,
            max_range: None,
            range_noise_std: 0.01,
            dropout: 0.0,
        }
    }
}

/// Seeded gentle terrain on the ground plane (a sum of four sinusoids).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = SimulateTerrain)]
#[serde(rename_all = "camelCase", default, deny_unknown_fields)]
pub struct TerrainParams {
    /// Largest height deviation from `z`, metres.
    pub amplitude: f64,
    /// Typical horizontal wavelength, metres (waves are 0.75..1.5 × it).
    pub wavelength: f64,
    pub seed: u64,
}

impl Default for TerrainParams {
    fn default() -> Self {
        TerrainParams {
            amplitude: 0.3,
            wavelength: 20.0,
            seed: 0,
        }
    }
}

/// The ground plane z = `z`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = SimulateGround)]
#[serde(rename_all = "camelCase", default, deny_unknown_fields)]
pub struct GroundParams {
    pub z: f64,
    pub reflectivity: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub terrain: Option<TerrainParams>,
}

impl Default for GroundParams {
    fn default() -> Self {
        GroundParams {
            z: 0.0,
            reflectivity: 0.2,
            terrain: None,
        }
    }
}

fn default_reflectivity() -> f64 {
    0.5
}

fn default_artifact() -> String {
    "mesh.ply".into()
}

/// A box (a car, a building): centre, full sizes, heading.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = SimulateBox)]
#[serde(rename_all = "camelCase", deny_unknown_fields)]
pub struct BoxParams {
    pub center: [f64; 3],
    /// Full extents along its own x, y, z.
    pub size: [f64; 3],
    /// Rotation about the vertical, degrees counter-clockwise.
    #[serde(default)]
    pub yaw_deg: f64,
    #[serde(default = "default_reflectivity")]
    pub reflectivity: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = SimulateSphere)]
#[serde(rename_all = "camelCase", deny_unknown_fields)]
pub struct SphereParams {
    pub center: [f64; 3],
    pub radius: f64,
    #[serde(default = "default_reflectivity")]
    pub reflectivity: f64,
}

/// A vertical cylinder with caps (a pole, a trunk).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = SimulateCylinder)]
#[serde(rename_all = "camelCase", deny_unknown_fields)]
pub struct CylinderParams {
    /// Centre of the bottom cap.
    pub base: [f64; 3],
    pub radius: f64,
    pub height: f64,
    #[serde(default = "default_reflectivity")]
    pub reflectivity: f64,
}

/// A PLY mesh artifact of an earlier job (e.g. an alphaShape job's `mesh.ply`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = SimulateMesh)]
#[serde(rename_all = "camelCase", deny_unknown_fields)]
pub struct MeshParams {
    pub job: String,
    #[serde(default = "default_artifact")]
    pub artifact: String,
    /// Added to every vertex.
    #[serde(default)]
    pub offset: [f64; 3],
    #[serde(default = "default_reflectivity")]
    pub reflectivity: f64,
}

/// What the sensor sees.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = SimulateScene)]
#[serde(rename_all = "camelCase", default, deny_unknown_fields)]
pub struct SceneParams {
    /// The ground plane; null for none. Default: z = 0, reflectivity 0.2.
    pub ground: Option<GroundParams>,
    pub boxes: Vec<BoxParams>,
    pub spheres: Vec<SphereParams>,
    pub cylinders: Vec<CylinderParams>,
    pub meshes: Vec<MeshParams>,
}

impl Default for SceneParams {
    fn default() -> Self {
        SceneParams {
            ground: Some(GroundParams::default()),
            boxes: vec![],
            spheres: vec![],
            cylinders: vec![],
            meshes: vec![],
        }
    }
}

/// One sensor pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = SimulatePose)]
#[serde(rename_all = "camelCase", deny_unknown_fields)]
pub struct PoseParams {
    pub position: [f64; 3],
    /// Heading, degrees counter-clockwise from +x (azimuth 0 of the sensor).
    #[serde(default)]
    pub yaw_deg: f64,
}

/// `frames` poses evenly spaced from `start` to `end` (both included).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = SimulateTrajectory)]
#[serde(rename_all = "camelCase", deny_unknown_fields)]
pub struct TrajectoryParams {
    pub start: [f64; 3],
    pub end: [f64; 3],
    pub frames: u32,
    /// Heading; default: the direction of travel.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub yaw_deg: Option<f64>,
}

/// Parameters of `simulate`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = SimulateParams)]
#[serde(rename_all = "camelCase", default, deny_unknown_fields)]
pub struct Params {
    pub method: SimulateMethod,
    /// Seeds every random draw (points, range noise, dropout).
    pub seed: u64,
    /// random: number of points (default 1000).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub count: Option<u64>,
    /// random: edge of the cube, metres (default 10).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub size: Option<f64>,
    /// lidar: the sensor (default preset vlp16).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sensor: Option<SensorParams>,
    /// lidar: the scene (default: a ground plane at z = 0).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scene: Option<SceneParams>,
    /// lidar: sensor poses (default one at [0, 0, 1.8]); or `trajectory`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub poses: Option<Vec<PoseParams>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trajectory: Option<TrajectoryParams>,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            method: SimulateMethod::Random,
            seed: 0,
            count: None,
            size: None,
            sensor: None,
            scene: None,
            poses: None,
            trajectory: None,
        }
    }
}

/// Frames and azimuth steps stay below 2^24 so per-ray random keys never collide.
const MAX_INDEX: u64 = 1 << 24;

fn finite3(name: &str, v: &[f64; 3]) -> Result<(), JobError> {
    if v.iter().all(|c| c.is_finite()) {
        Ok(())
    } else {
        Err(JobError::invalid(
            name,
            format!("params.{name} must be three finite numbers"),
        ))
    }
}

fn unit_interval(name: &str, v: f64) -> Result<(), JobError> {
    if (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        Err(JobError::invalid(
            name,
            format!("params.{name} must be within [0, 1], got {v}"),
        ))
    }
}

impl Params {
    /// Rejects fields of the other method, fills defaults, and validates every value.
    pub fn normalise(&mut self) -> Result<(), JobError> {
        let given = super::given_fields(&*self, &["method", "seed"]);
        match self.method {
            SimulateMethod::Random => {
                super::only_fields("random", &["count", "size"], &given)?;
                let size = *self.size.get_or_insert(10.0);
                self.count.get_or_insert(1000);
                positive("size", size)
            }
            SimulateMethod::Lidar => {
                super::only_fields("lidar", &["sensor", "scene", "poses", "trajectory"], &given)?;
                self.normalise_sensor()?;
                self.validate_scene()?;
                if self.poses.is_some() && self.trajectory.is_some() {
                    return Err(JobError::invalid(
                        "trajectory",
                        "params.poses and params.trajectory exclude each other",
                    ));
                }
                if self.trajectory.is_none() && self.poses.is_none() {
                    self.poses = Some(vec![PoseParams {
                        position: [0.0, 0.0, 1.8],
                        yaw_deg: 0.0,
                    }]);
                }
                if let Some(t) = &self.trajectory {
                    finite3("trajectory.start", &t.start)?;
                    finite3("trajectory.end", &t.end)?;
                    if t.frames == 0 || t.frames as u64 >= MAX_INDEX {
                        return Err(JobError::invalid(
                            "trajectory.frames",
                            format!("params.trajectory.frames must be within 1..{MAX_INDEX}"),
                        ));
                    }
                    if t.yaw_deg.is_some_and(|y| !y.is_finite()) {
                        return Err(JobError::invalid(
                            "trajectory.yawDeg",
                            "params.trajectory.yawDeg must be finite",
                        ));
                    }
                }
                if let Some(poses) = &self.poses {
                    if poses.is_empty() || poses.len() as u64 >= MAX_INDEX {
                        return Err(JobError::invalid(
                            "poses",
                            format!("params.poses must hold 1..{MAX_INDEX} poses"),
                        ));
                    }
                    for (i, p) in poses.iter().enumerate() {
                        finite3(&format!("poses[{i}].position"), &p.position)?;
                        if !p.yaw_deg.is_finite() {
                            let f = format!("poses[{i}].yawDeg");
                            return Err(JobError::invalid(
                                &f,
                                format!("params.{f} must be finite"),
                            ));
                        }
                    }
                }
                Ok(())
            }
        }
    }

    fn normalise_sensor(&mut self) -> Result<(), JobError> {
        let s = self.sensor.get_or_insert_with(SensorParams::default);
        let model = match (&s.preset, &s.elevations_deg) {
            (Some(_), Some(_)) => {
                return Err(JobError::invalid(
                    "sensor.elevationsDeg",
                    "params.sensor.elevationsDeg and params.sensor.preset exclude each other",
                ));
            }
            (None, Some(e)) => {
                if e.is_empty() || e.len() > u16::MAX as usize + 1 {
                    return Err(JobError::invalid(
                        "sensor.elevationsDeg",
                        "params.sensor.elevationsDeg must hold 1..65536 angles",
                    ));
                }
                if let Some(bad) = e.iter().find(|a| !(a.is_finite() && a.abs() <= 90.0)) {
                    return Err(JobError::invalid(
                        "sensor.elevationsDeg",
                        format!("params.sensor.elevationsDeg must be within [-90, 90], got {bad}"),
                    ));
                }
                None
            }
            (p, None) => {
                let p = *s.preset.get_or_insert(p.unwrap_or(SensorPreset::Vlp16));
                sensor_model(p.name())
            }
        };
        let (res, min, max) = match &model {
            Some(m) => (m.azimuth_resolution_deg, m.min_range, m.max_range),
            None => (0.2, 0.5, 100.0),
        };
        let res = *s.azimuth_resolution_deg.get_or_insert(res);
        let min = *s.min_range.get_or_insert(min);
        let max = *s.max_range.get_or_insert(max);
        if !(res.is_finite() && res > 0.0 && res <= 360.0 && 360.0 / res < MAX_INDEX as f64) {
            return Err(JobError::invalid(
                "sensor.azimuthResolutionDeg",
                format!(
                    "params.sensor.azimuthResolutionDeg must be within (0, 360] with fewer than {MAX_INDEX} steps, got {res}"
                ),
            ));
        }
        if !(min.is_finite() && min >= 0.0) {
            return Err(JobError::invalid(
                "sensor.minRange",
                format!("params.sensor.minRange must be a finite number >= 0, got {min}"),
            ));
        }
        if !(max.is_finite() && max > min) {
            return Err(JobError::invalid(
                "sensor.maxRange",
                format!("params.sensor.maxRange must be finite and > minRange ({min}), got {max}"),
            ));
        }
        if !(s.range_noise_std.is_finite() && s.range_noise_std >= 0.0) {
            return Err(JobError::invalid(
                "sensor.rangeNoiseStd",
                "params.sensor.rangeNoiseStd must be a finite number >= 0",
            ));
        }
        unit_interval("sensor.dropout", s.dropout)
    }

    fn validate_scene(&mut self) -> Result<(), JobError> {
        let scene = self.scene.get_or_insert_with(SceneParams::default);
        if let Some(g) = &scene.ground {
            if !g.z.is_finite() {
                return Err(JobError::invalid(
                    "scene.ground.z",
                    "params.scene.ground.z must be finite",
                ));
            }
            unit_interval("scene.ground.reflectivity", g.reflectivity)?;
            if let Some(t) = &g.terrain {
                if !(t.amplitude.is_finite() && t.amplitude >= 0.0) {
                    return Err(JobError::invalid(
                        "scene.ground.terrain.amplitude",
                        "params.scene.ground.terrain.amplitude must be a finite number >= 0",
                    ));
                }
                positive("scene.ground.terrain.wavelength", t.wavelength)?;
            }
        }
        for (i, b) in scene.boxes.iter().enumerate() {
            let f = |s: &str| format!("scene.boxes[{i}].{s}");
            finite3(&f("center"), &b.center)?;
            for &s in &b.size {
                positive(&f("size"), s)?;
            }
            if !b.yaw_deg.is_finite() {
                return Err(JobError::invalid(
                    &f("yawDeg"),
                    format!("params.{} must be finite", f("yawDeg")),
                ));
            }
            unit_interval(&f("reflectivity"), b.reflectivity)?;
        }
        for (i, s) in scene.spheres.iter().enumerate() {
            let f = |n: &str| format!("scene.spheres[{i}].{n}");
            finite3(&f("center"), &s.center)?;
            positive(&f("radius"), s.radius)?;
            unit_interval(&f("reflectivity"), s.reflectivity)?;
        }
        for (i, c) in scene.cylinders.iter().enumerate() {
            let f = |n: &str| format!("scene.cylinders[{i}].{n}");
            finite3(&f("base"), &c.base)?;
            positive(&f("radius"), c.radius)?;
            positive(&f("height"), c.height)?;
            unit_interval(&f("reflectivity"), c.reflectivity)?;
        }
        for (i, m) in scene.meshes.iter().enumerate() {
            let f = |n: &str| format!("scene.meshes[{i}].{n}");
            if m.job.is_empty() {
                return Err(JobError::invalid(
                    &f("job"),
                    format!("params.{} must name a job", f("job")),
                ));
            }
            finite3(&f("offset"), &m.offset)?;
            unit_interval(&f("reflectivity"), m.reflectivity)?;
        }
        Ok(())
    }

    /// The sensor with defaults resolved (after `normalise`).
    pub fn sensor(&self) -> Sensor {
        let s = self.sensor.clone().unwrap_or_default();
        let elevations_deg = match (&s.elevations_deg, s.preset) {
            (Some(e), _) => e.clone(),
            (None, p) => sensor_model(p.unwrap_or(SensorPreset::Vlp16).name())
                .map(|m| m.elevations_deg)
                .unwrap_or_default(),
        };
        let res = s.azimuth_resolution_deg.unwrap_or(0.2);
        Sensor {
            elevations_deg,
            azimuth_steps: ((360.0 / res).round() as usize).max(1),
            min_range: s.min_range.unwrap_or(0.5),
            max_range: s.max_range.unwrap_or(100.0),
            range_noise_std: s.range_noise_std,
            dropout: s.dropout,
        }
    }

    /// The poses (after `normalise`).
    pub fn poses(&self) -> Vec<Pose> {
        if let Some(t) = &self.trajectory {
            let heading = t.yaw_deg.unwrap_or_else(|| {
                let (dx, dy) = (t.end[0] - t.start[0], t.end[1] - t.start[1]);
                if dx == 0.0 && dy == 0.0 {
                    0.0
                } else {
                    dy.atan2(dx).to_degrees()
                }
            });
            let n = t.frames.max(1);
            return (0..n)
                .map(|i| {
                    let f = if n == 1 {
                        0.0
                    } else {
                        i as f64 / (n - 1) as f64
                    };
                    Pose {
                        position: std::array::from_fn(|k| t.start[k] + f * (t.end[k] - t.start[k])),
                        yaw_deg: heading,
                    }
                })
                .collect();
        }
        self.poses
            .iter()
            .flatten()
            .map(|p| Pose {
                position: p.position,
                yaw_deg: p.yaw_deg,
            })
            .collect()
    }

    /// Points the job can produce at most: rays for lidar, `count` for random.
    pub fn max_output_points(&self) -> u64 {
        match self.method {
            SimulateMethod::Random => self.count.unwrap_or(1000),
            SimulateMethod::Lidar => {
                let frames = match &self.trajectory {
                    Some(t) => t.frames as u64,
                    None => self.poses.as_ref().map_or(1, |p| p.len() as u64),
                };
                self.sensor().rays_per_frame().saturating_mul(frames)
            }
        }
    }

    /// The mesh artifacts the scene reads.
    pub fn artifact_inputs(&self) -> Vec<ArtifactRef> {
        self.scene
            .iter()
            .flat_map(|s| &s.meshes)
            .map(|m| ArtifactRef {
                job: m.job.clone(),
                name: m.artifact.clone(),
            })
            .collect()
    }
}

/// Builds the ray-casting scene and its materials; meshes come from the loaded artifacts.
pub fn build_scene(
    scene: &SceneParams,
    inputs: &LoadedInputs,
    max_vertices: u64,
) -> Result<(Scene, Materials), JobError> {
    let mut shapes = Vec::new();
    let mut refl = Vec::new();
    for b in &scene.boxes {
        shapes.push(Shape::Box {
            center: b.center,
            half: b.size.map(|s| s / 2.0),
            yaw: b.yaw_deg.to_radians(),
        });
        refl.push(b.reflectivity as f32);
    }
    for s in &scene.spheres {
        shapes.push(Shape::Sphere {
            center: s.center,
            radius: s.radius,
        });
        refl.push(s.reflectivity as f32);
    }
    for c in &scene.cylinders {
        shapes.push(Shape::Cylinder {
            base: c.base,
            radius: c.radius,
            height: c.height,
        });
        refl.push(c.reflectivity as f32);
    }
    for (i, m) in scene.meshes.iter().enumerate() {
        let bytes = inputs.artifact(&m.job, &m.artifact).ok_or_else(|| {
            JobError::InvalidInput(format!(
                "scene.meshes[{i}]: artifact {} of job {} was not loaded",
                m.artifact, m.job
            ))
        })?;
        let mesh = read_mesh(bytes, max_vertices).map_err(|e| {
            JobError::InvalidInput(format!(
                "scene.meshes[{i}]: artifact {} of job {} is not a PLY mesh: {e}",
                m.artifact, m.job
            ))
        })?;
        let v = |k: u32| {
            let p = mesh.vertices[k as usize];
            [p[0] + m.offset[0], p[1] + m.offset[1], p[2] + m.offset[2]]
        };
        for t in &mesh.triangles {
            shapes.push(Shape::Triangle {
                a: v(t[0]),
                b: v(t[1]),
                c: v(t[2]),
            });
            refl.push(m.reflectivity as f32);
        }
    }
    let ground = scene.ground.map(|g| Ground {
        z: g.z,
        terrain: g
            .terrain
            .map(|t| Terrain::new(t.amplitude, t.wavelength, t.seed)),
    });
    let ground_refl = scene.ground.map_or(0.0, |g| g.reflectivity as f32);
    Ok((
        Scene::new(shapes, ground),
        Materials {
            shapes: refl,
            ground: ground_refl,
        },
    ))
}

fn bounds_json(cloud: &PointCloud) -> serde_json::Value {
    match cloud.bounds() {
        Some((min, max)) => json!({"min": min, "max": max}),
        None => serde_json::Value::Null,
    }
}

pub fn run(p: &Params, inputs: LoadedInputs, progress: &dyn Progress) -> JobResult {
    match p.method {
        SimulateMethod::Random => {
            let count = usize::try_from(p.count.unwrap_or(1000))
                .map_err(|_| JobError::invalid("count", "params.count is too large"))?;
            let cloud =
                PointCloud::from_positions(random_cube(count, p.size.unwrap_or(10.0), p.seed));
            Ok(JobOutput {
                summary: json!({
                    "method": "random",
                    "points": cloud.len(),
                    "bounds": bounds_json(&cloud),
                }),
                clouds: vec![OutputCloud {
                    suffix: "random".into(),
                    cloud,
                }],
                artifacts: vec![],
            })
        }
        SimulateMethod::Lidar => {
            progress.report(0.0, "building the scene");
            let scene_params = p.scene.clone().unwrap_or_default();
            let (scene, materials) = build_scene(&scene_params, &inputs, u64::MAX)?;
            let sensor = p.sensor();
            let poses = p.poses();
            let scan = lidar(&scene, &materials, &sensor, &poses, p.seed, progress)?;
            let stats = scan.stats;
            let mut cloud = PointCloud::from_positions(scan.positions);
            cloud.position_type = ScalarType::F64;
            cloud.set_field("intensity", FieldData::F32(scan.intensity));
            cloud.set_field("ring", FieldData::U16(scan.ring));
            cloud.set_field("frame", FieldData::U32(scan.frame));
            cloud.set_field("range", FieldData::F32(scan.range));
            let triangles = scene
                .shapes()
                .iter()
                .filter(|s| matches!(s, Shape::Triangle { .. }))
                .count();
            Ok(JobOutput {
                summary: json!({
                    "method": "lidar",
                    "rays": stats.rays,
                    "returns": stats.returns,
                    "dropouts": stats.dropouts,
                    "misses": stats.misses,
                    "outOfWindow": stats.out_of_window,
                    "frames": poses.len(),
                    "returnsPerFrame": stats.returns_per_frame,
                    "rings": sensor.elevations_deg.len(),
                    "azimuthSteps": sensor.azimuth_steps,
                    "primitives": scene.shapes().len(),
                    "triangles": triangles,
                    "bvhNodes": scene.node_count(),
                    "bounds": bounds_json(&cloud),
                }),
                clouds: vec![OutputCloud {
                    suffix: "lidar".into(),
                    cloud,
                }],
                artifacts: vec![],
            })
        }
    }
}

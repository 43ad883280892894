//! `changeSeries` job: change detection over survey epochs (consecutive pairs, or every epoch
//! against the first) in one job: one result cloud on the core points with a field set per pair
//! and `cumulative`, per-pair statistics, a per-epoch time series and a `pairs.csv` artifact.

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use utoipa::ToSchema;

use super::change_detection::{
    self as cd, Method, align, finite_object, put_m3c2_fields, run_m3c2, significance_json,
    stats_json,
};
use super::pipeline::StepProgress;
use super::{
    JobError, JobOutput, JobResult, LoadedInputs, OutputArtifact, OutputCloud, parse_params,
};
use crate::algo::change::{ChangeRegion, M3c2Result, c2c, change_regions, distance_stats};
use crate::algo::spatial::{KdIndex, is_finite3, par_map_indexed};
use crate::algo::{AlgoError, Progress};
use crate::cloud::{FieldData, PointCloud};

/// Which pairs of epochs are compared.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[schema(as = SeriesMode)]
#[serde(rename_all = "camelCase")]
pub enum Mode {
    /// (1,2), (2,3), …; `cumulative` is the sum of the pair distances.
    #[default]
    Consecutive,
    /// (1,2), (1,3), …; `cumulative` is the distance of the last pair.
    Reference,
}

/// Parameters of `changeSeries`: `mode` plus every `changeDetection` parameter (same defaults
/// and rules); the core points come from the first epoch.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
#[schema(as = ChangeSeriesParams)]
#[serde(rename_all = "camelCase")]
pub struct Params {
    #[serde(default)]
    pub mode: Mode,
    #[serde(flatten)]
    pub measure: cd::Params,
}

impl super::KindParams for Params {
    /// Parses strictly: `mode`, then the rest exactly as `changeDetection` params.
    fn parse(params: &Value) -> Result<Params, JobError> {
        let mut rest = match params {
            Value::Null => serde_json::Map::new(),
            Value::Object(m) => m.clone(),
            _ => {
                return Err(JobError::InvalidParams {
                    message: "params: expected an object".into(),
                    field: None,
                });
            }
        };
        let mode = match rest.remove("mode") {
            None => Mode::default(),
            Some(v) => serde_json::from_value(v)
                .map_err(|e| JobError::invalid("mode", format!("params.mode: {e}")))?,
        };
        let mut measure: cd::Params = parse_params(&Value::Object(rest))?;
        measure.normalise()?;
        Ok(Params { mode, measure })
    }

    fn to_json(&self) -> Value {
        super::to_json(self)
    }
}

/// One compared pair, 0-based epoch numbers.
pub(crate) struct PairResult {
    pub from: usize,
    pub to: usize,
    pub distance: Vec<f64>,
    pub significant: Option<Vec<bool>>,
    pub summary: Value,
}

/// The compared pairs of `epochs` epochs, 0-based.
pub(crate) fn pairs(mode: Mode, epochs: usize) -> Vec<(usize, usize)> {
    match mode {
        Mode::Consecutive => (1..epochs).map(|k| (k - 1, k)).collect(),
        Mode::Reference => (1..epochs).map(|k| (0, k)).collect(),
    }
}

/// The field-name suffix of pair (a, b).
pub(crate) fn suffix(a: usize, b: usize) -> String {
    format!("_{}_{}", a + 1, b + 1)
}

/// A pair's M3C2 summary entries: significance, and the change regions (clustered over the
/// significant core points in core-point order: regions are numbered by their first point).
pub(crate) fn m3c2_pair_summary(
    summary: &mut Value,
    res: &M3c2Result,
    sig: &[bool],
    regions: &[ChangeRegion],
) {
    summary["significant"] = significance_json(res, sig);
    summary["regions"] = regions.len().into();
    summary["largestRegion"] = regions
        .first()
        .map(|r| json!({"count": r.count, "bbox": {"min": r.min, "max": r.max}}))
        .unwrap_or(Value::Null);
}

/// The result cloud's cumulative column, the summary and `pairs.csv`, from the pairs' values at
/// every core point (in core-point order): what a whole run and a tiled merge both finish with.
pub(crate) fn finish(
    p: &Params,
    results: &[PairResult],
    epochs: usize,
    core_points: usize,
) -> (Vec<f64>, Value, String) {
    let cumulative = cumulative(p.mode, results, core_points);
    let summary = json!({
        "method": p.measure.method,
        "mode": p.mode,
        "epochs": epochs,
        "corePoints": core_points,
        "pairs": results.iter().map(|r| r.summary.clone()).collect::<Vec<_>>(),
        "cumulative": stats_json(&cumulative),
        "timeSeries": time_series(p.mode, results, epochs),
    });
    let csv = pairs_csv(p.measure.method, results);
    (cumulative, summary, csv)
}

/// The job's output from its finished parts.
pub(crate) fn output(summary: Value, cloud: PointCloud, csv: String) -> JobOutput {
    JobOutput {
        summary,
        clouds: vec![OutputCloud {
            suffix: "series".into(),
            cloud,
        }],
        artifacts: vec![pairs_artifact(csv)],
    }
}

/// The `pairs.csv` artifact.
pub(crate) fn pairs_artifact(csv: String) -> OutputArtifact {
    OutputArtifact {
        name: "pairs.csv".into(),
        media_type: "text/csv".into(),
        bytes: csv.into_bytes(),
    }
}

pub fn run(p: &Params, mut inputs: LoadedInputs, progress: &dyn Progress) -> JobResult {
    let mut epochs = std::mem::take(&mut inputs.epochs);
    if epochs.len() < 2 {
        return Err(JobError::InvalidInput(format!(
            "changeSeries needs at least 2 epochs, got {}",
            epochs.len()
        )));
    }
    let m = &p.measure;
    let core = match m.method {
        Method::M3c2 => m.core_points(&epochs[0], &mut inputs, progress)?,
        Method::C2c => PointCloud::from_positions(epochs[0].positions.clone()),
    };
    let pairs = pairs(p.mode, epochs.len());
    let mut out_cloud = PointCloud::from_positions(core.positions.clone());
    let mut results = Vec::with_capacity(pairs.len());
    for (k, &(a, b)) in pairs.iter().enumerate() {
        progress.check()?;
        let pp = StepProgress {
            inner: progress,
            index: k,
            count: pairs.len(),
            stage: format!("pair {}-{}", a + 1, b + 1),
        };
        pp.report(0.0, "starting");
        // Epoch b is aligned onto epoch a, which is already aligned (consecutive) or the first.
        let aligned = align(
            m.align.as_ref(),
            &epochs[b].positions,
            &epochs[a].positions,
            &pp,
        )?;
        let suffix = suffix(a, b);
        let mut summary = json!({"from": a + 1, "to": b + 1});
        if let Some(al) = aligned {
            epochs[b].positions = al.positions;
            summary["align"] = al.report;
        }
        let (distance, significant) = match m.method {
            Method::M3c2 => {
                let res = run_m3c2(
                    m,
                    &epochs[a].positions,
                    &epochs[b].positions,
                    &core.positions,
                    &pp,
                )?;
                let sig = res.significant();
                let regions =
                    change_regions(&core.positions, &res.distance, &sig, m.region_params(), &pp)?;
                m3c2_pair_summary(&mut summary, &res, &sig, &regions);
                put_m3c2_fields(&mut out_cloud, &res, &sig, &suffix);
                (res.distance, Some(sig))
            }
            Method::C2c => {
                let d = c2c_at_core(
                    &core.positions,
                    &epochs[a].positions,
                    a,
                    &epochs[b].positions,
                    m.max_distance,
                    &pp,
                )?;
                out_cloud.set_field(&format!("distance{suffix}"), FieldData::F64(d.clone()));
                (d, None)
            }
        };
        summary["distance"] = stats_json(&distance);
        results.push(PairResult {
            from: a,
            to: b,
            distance,
            significant,
            summary,
        });
    }
    progress.check()?;
    let (cumulative, summary, csv) = finish(p, &results, epochs.len(), core.len());
    out_cloud.set_field("cumulative", FieldData::F64(cumulative));
    Ok(output(summary, out_cloud, csv))
}

/// c2c of a pair on the core points (the points of epoch 1): each core point stands for its
/// nearest point of epoch `a`, whose distance to epoch `b` is reported. For a = first epoch that
/// is the core point itself, i.e. plain c2c.
fn c2c_at_core(
    core: &[[f64; 3]],
    from: &[[f64; 3]],
    a: usize,
    to: &[[f64; 3]],
    max_distance: Option<f64>,
    progress: &dyn Progress,
) -> Result<Vec<f64>, AlgoError> {
    if a == 0 {
        return c2c(core, to, max_distance, progress);
    }
    let index = KdIndex::new(from)?;
    let (stand_in, _) = stand_ins(core, &index, from, progress)?;
    c2c(&stand_in, to, max_distance, progress)
}

/// Each core point's stand-in in epoch `from` (its nearest point; the lowest index among equally
/// near ones, so that any subset holding every point within that distance, in input order, picks
/// the same one) and its distance; NaN for a non-finite core point or an empty epoch.
pub(crate) fn stand_ins(
    core: &[[f64; 3]],
    index: &KdIndex,
    from: &[[f64; 3]],
    progress: &dyn Progress,
) -> Result<(Vec<[f64; 3]>, Vec<f64>), AlgoError> {
    let found = par_map_indexed(core.len(), progress, "c2c: stand-in points", |i| {
        let q = &core[i];
        if !is_finite3(q) {
            return ([f64::NAN; 3], f64::NAN);
        }
        match index.nearest_lowest(q) {
            Some(n) => (from[n.index], n.dist2.sqrt()),
            None => ([f64::NAN; 3], f64::NAN),
        }
    })?;
    Ok(found.into_iter().unzip())
}

/// Consecutive: the sum of the pair distances (NaN if any is); reference: the last pair's.
pub(crate) fn cumulative(mode: Mode, results: &[PairResult], n: usize) -> Vec<f64> {
    match mode {
        Mode::Reference => results
            .last()
            .map(|r| r.distance.clone())
            .unwrap_or_else(|| vec![f64::NAN; n]),
        Mode::Consecutive => (0..n)
            .map(|i| results.iter().map(|r| r.distance[i]).sum())
            .collect(),
    }
}

/// Per epoch: the change since the first epoch at the core points (mean, median, valid count),
/// and the share of significant points of the pair that ends there.
fn time_series(mode: Mode, results: &[PairResult], epochs: usize) -> Vec<Value> {
    let n = results.first().map_or(0, |r| r.distance.len());
    let mut since_first = vec![0.0f64; n];
    let mut rows =
        vec![json!({"epoch": 1, "meanChange": 0.0, "medianChange": 0.0, "validPoints": n})];
    for e in 1..epochs {
        let Some(r) = results.iter().find(|r| r.to == e) else {
            continue;
        };
        match mode {
            Mode::Consecutive => {
                for (s, d) in since_first.iter_mut().zip(&r.distance) {
                    *s += d;
                }
            }
            Mode::Reference => since_first.clone_from(&r.distance),
        }
        let stats = distance_stats(&since_first);
        let mut row = finite_object(&[
            ("meanChange", stats.as_ref().map_or(f64::NAN, |s| s.mean)),
            (
                "medianChange",
                stats.as_ref().map_or(f64::NAN, |s| s.median),
            ),
        ]);
        row["epoch"] = (e + 1).into();
        row["validPoints"] = stats.as_ref().map_or(0, |s| s.count).into();
        if let Some(sig) = &r.significant {
            let k = sig.iter().filter(|&&s| s).count();
            row["significantPercent"] = json!(100.0 * k as f64 / sig.len().max(1) as f64);
        }
        rows.push(row);
    }
    rows
}

/// The per-pair summary as CSV: one row per pair; empty cells where a value is undefined.
fn pairs_csv(method: Method, results: &[PairResult]) -> String {
    let mut s = String::from(
        "from,to,method,count,nan_count,mean,median,p95,min,max,rms,significant_count,significant_percent,significant_mean_change,icp_fitness,icp_rmse\n",
    );
    let method = match method {
        Method::C2c => "c2c",
        Method::M3c2 => "m3c2",
    };
    let cell = |v: &Value| match v {
        Value::Null => String::new(),
        other => other.to_string(),
    };
    for r in results {
        let d = &r.summary["distance"];
        let sig = &r.summary["significant"];
        let icp = &r.summary["align"];
        let cells = [
            (r.from + 1).to_string(),
            (r.to + 1).to_string(),
            method.to_string(),
            cell(&d["count"]),
            cell(&d["nanCount"]),
            cell(&d["mean"]),
            cell(&d["median"]),
            cell(&d["p95"]),
            cell(&d["min"]),
            cell(&d["max"]),
            cell(&d["rms"]),
            cell(&sig["count"]),
            cell(&sig["percent"]),
            cell(&sig["meanChange"]),
            cell(&icp["fitness"]),
            cell(&icp["rmse"]),
        ];
        s.push_str(&cells.join(","));
        s.push('\n');
    }
    s
}

//! `dyad validate`: the paper's §IV — random configurations, each under ±20 N along x, y
//! and z (six runs), the static phase compared with the model at the nominal and at the
//! current configuration.
//!
//! Filters (the paper kept 767 of 1000 after removing self-collisions, joint limits and
//! poses the robot could not hold; there is no collision model here):
//! 1. sampling stays `margin` inside every joint limit;
//! 2. the flange is above the floor plane of the base (z > `min_height`);
//! 3. away from singularities: λ_min/λ_max of J M⁻¹ Jᵀ (1-norm estimate) ≥ `min_rcond`;
//! 4. a stable hold: in every one of its six runs no joint leaves its limits and every
//!    joint speed is below `settled_speed` at the end.

use std::collections::BTreeMap;

use dyad_control::{ControllerKind, ControllerOptions, KpSpec};
use dyad_deviation::apparent_mass;
use dyad_model::{Data, Model};
use nalgebra::{DMatrix, DVector, Vector6};
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::Serialize;

use crate::single_arm::{SingleArmCase, simulate};
use dyad_scenario::Result;

/// What to sweep.
#[derive(Clone, Debug)]
pub struct SweepOptions {
    pub configs: usize,
    pub seed: u64,
    pub kind: ControllerKind,
    /// K_P = k·I (1/s²).
    pub kp: f64,
    /// Force magnitude (N).
    pub force: f64,
    /// Simulated time per run (s); the static phase is its end.
    pub duration: f64,
    /// Distance kept from every joint limit when sampling (rad).
    pub margin: f64,
    /// Lowest flange height above the base plane (m).
    pub min_height: f64,
    /// Smallest reciprocal condition number of J M⁻¹ Jᵀ.
    pub min_rcond: f64,
    /// Largest joint speed at the end of a run for the hold to count as stable (rad/s).
    pub settled_speed: f64,
    /// Record the error profile of the runs along x every this many seconds.
    pub profile_period: Option<f64>,
}

impl Default for SweepOptions {
    fn default() -> Self {
        Self {
            configs: 1000,
            seed: 1,
            kind: ControllerKind::Cartesian,
            kp: 500.0,
            force: 20.0,
            duration: 1.0,
            margin: 0.1,
            min_height: 0.05,
            min_rcond: 1e-5,
            settled_speed: 1e-3,
            profile_period: None,
        }
    }
}

/// Median, interquartile range and the 5th/95th percentiles (m).
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Stats {
    pub median: f64,
    pub iqr: f64,
    pub p5: f64,
    pub p95: f64,
    pub count: usize,
}

/// Linear-interpolation percentile of sorted values.
fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let x = p / 100.0 * (sorted.len() - 1) as f64;
    let (i, frac) = (x.floor() as usize, x - x.floor());
    let j = (i + 1).min(sorted.len() - 1);
    sorted[i] + (sorted[j] - sorted[i]) * frac
}

impl Stats {
    pub fn of(values: &[f64]) -> Stats {
        let mut v: Vec<f64> = values.to_vec();
        v.sort_by(f64::total_cmp);
        Stats {
            median: percentile(&v, 50.0),
            iqr: percentile(&v, 75.0) - percentile(&v, 25.0),
            p5: percentile(&v, 5.0),
            p95: percentile(&v, 95.0),
            count: v.len(),
        }
    }
}

/// ‖ε̂‖ − ‖ε_s‖ statistics per axis and overall, for one kind of prediction.
#[derive(Clone, Debug, Serialize)]
pub struct ErrorTable {
    pub median: f64,
    pub iqr: f64,
    pub p5: f64,
    pub p95: f64,
    pub per_axis: BTreeMap<String, Stats>,
}

/// One run.
#[derive(Clone, Debug, Serialize)]
pub struct RunRecord {
    pub config: usize,
    /// 0, 1, 2 for x, y, z.
    pub axis: usize,
    /// ±1.
    pub sign: f64,
    /// ‖ε_s‖ (m).
    pub simulated_norm: f64,
    /// ‖ε̂‖ − ‖ε_s‖ with the model at the nominal and at the final configuration (m).
    pub error_nominal: f64,
    pub error_actual: f64,
}

/// The error profile over time of the runs along x (Fig. 2).
#[derive(Clone, Debug, Serialize)]
pub struct Profile {
    pub t: Vec<f64>,
    /// Per run (rows) and time (columns): ‖ε̂‖ − ‖ε_s(t)‖ with ε̂ at the current configuration.
    pub actual: Vec<Vec<f64>>,
    /// Same with ε̂ at the nominal configuration.
    pub nominal: Vec<Vec<f64>>,
}

/// What a sweep gives.
#[derive(Clone, Debug, Serialize)]
pub struct SweepReport {
    pub tried: usize,
    pub kept: usize,
    /// Configurations dropped, by filter.
    pub rejected: BTreeMap<String, usize>,
    pub nominal: ErrorTable,
    pub actual: ErrorTable,
    #[serde(skip)]
    pub runs: Vec<RunRecord>,
    #[serde(skip)]
    pub profile: Option<Profile>,
}

enum Outcome {
    Kept(Vec<RunRecord>, Option<Profile>),
    Rejected(&'static str),
}

/// Configurations drawn uniformly inside the joint limits less the margin, reproducibly
/// from `seed` (ChaCha8: the same stream on every platform and version).
pub fn random_configurations(
    model: &Model,
    count: usize,
    seed: u64,
    margin: f64,
) -> Vec<DVector<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|_| {
            DVector::from_iterator(
                model.nq(),
                model.joints.iter().map(|j| {
                    let (lo, hi) = (j.limits.lower + margin, j.limits.upper - margin);
                    let u = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
                    lo + (hi - lo) * u
                }),
            )
        })
        .collect()
}

fn norm3(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn evaluate(model: &Model, index: usize, q: &DVector<f64>, o: &SweepOptions) -> Result<Outcome> {
    let mut data = Data::new(model);
    model.forward_kinematics(&mut data, q)?;
    let pose = model.frame_placement(&data, model.end_effector);
    if pose.translation.z < o.min_height {
        return Ok(Outcome::Rejected("flange below the floor"));
    }
    let j = model.frame_jacobian(&data, model.end_effector);
    let j = DMatrix::from_column_slice(6, model.nq(), j.as_slice());
    let m = model.crba(&mut data, q)?;
    let lambda = match apparent_mass(&j, &m) {
        Ok(l) => l,
        Err(_) => return Ok(Outcome::Rejected("singular")),
    };
    let Some(mobility) = lambda.clone().try_inverse() else {
        return Ok(Outcome::Rejected("singular"));
    };
    let norm1 = |a: &DMatrix<f64>| a.column_iter().map(|c| c.abs().sum()).fold(0.0, f64::max);
    if 1.0 / (norm1(&mobility) * norm1(&lambda)) < o.min_rcond {
        return Ok(Outcome::Rejected("near a singularity"));
    }
    let options = ControllerOptions::default();
    let mut runs = Vec::with_capacity(6);
    let mut profile: Option<Profile> = None;
    for axis in 0..3 {
        for sign in [1.0, -1.0] {
            let mut wrench = Vector6::zeros();
            wrench[axis] = sign * o.force;
            let mut case =
                SingleArmCase::new(q.clone(), o.kind, KpSpec::Scalar(o.kp), wrench, o.duration);
            if axis == 0 {
                case.trace_period = o.profile_period;
            }
            let run = match simulate(model, &case, &options) {
                Ok(run) => run,
                Err(_) => return Ok(Outcome::Rejected("unstable hold")),
            };
            if run.left_limits {
                return Ok(Outcome::Rejected("left its joint limits"));
            }
            if run.final_speed.is_nan() || run.final_speed >= o.settled_speed {
                return Ok(Outcome::Rejected("did not settle"));
            }
            let s = norm3(&run.deviation_simulated);
            if !run.trace.is_empty() {
                let p = profile.get_or_insert_with(|| Profile {
                    t: run.trace.iter().map(|t| t.t).collect(),
                    actual: vec![],
                    nominal: vec![],
                });
                let nominal = norm3(&run.deviation_predicted_nominal);
                p.actual.push(
                    run.trace
                        .iter()
                        .map(|t| norm3(&t.predicted_actual) - norm3(&t.simulated))
                        .collect(),
                );
                p.nominal.push(
                    run.trace
                        .iter()
                        .map(|t| nominal - norm3(&t.simulated))
                        .collect(),
                );
            }
            runs.push(RunRecord {
                config: index,
                axis,
                sign,
                simulated_norm: s,
                error_nominal: norm3(&run.deviation_predicted_nominal) - s,
                error_actual: norm3(&run.deviation_predicted_actual) - s,
            });
        }
    }
    Ok(Outcome::Kept(runs, profile))
}

fn table(runs: &[RunRecord], pick: fn(&RunRecord) -> f64) -> ErrorTable {
    let all: Vec<f64> = runs.iter().map(pick).collect();
    let overall = Stats::of(&all);
    let per_axis = ["x", "y", "z"]
        .iter()
        .enumerate()
        .map(|(a, name)| {
            let v: Vec<f64> = runs.iter().filter(|r| r.axis == a).map(pick).collect();
            (name.to_string(), Stats::of(&v))
        })
        .collect();
    ErrorTable {
        median: overall.median,
        iqr: overall.iqr,
        p5: overall.p5,
        p95: overall.p95,
        per_axis,
    }
}

/// Runs the sweep on both cores; `progress` is called once per configuration done.
pub fn sweep(
    model: &Model,
    options: &SweepOptions,
    progress: &(dyn Fn() + Sync),
) -> Result<SweepReport> {
    let configs = random_configurations(model, options.configs, options.seed, options.margin);
    let outcomes: Vec<Outcome> = configs
        .par_iter()
        .enumerate()
        .map(|(i, q)| {
            let out = evaluate(model, i, q, options);
            progress();
            out
        })
        .collect::<Result<_>>()?;
    let mut rejected = BTreeMap::new();
    let mut runs = Vec::new();
    let mut profile: Option<Profile> = None;
    let mut kept = 0;
    for outcome in outcomes {
        match outcome {
            Outcome::Kept(r, p) => {
                kept += 1;
                runs.extend(r);
                if let Some(p) = p {
                    let pr = profile.get_or_insert_with(|| Profile {
                        t: p.t,
                        actual: vec![],
                        nominal: vec![],
                    });
                    pr.actual.extend(p.actual);
                    pr.nominal.extend(p.nominal);
                }
            }
            Outcome::Rejected(why) => *rejected.entry(why.to_string()).or_insert(0) += 1,
        }
    }
    Ok(SweepReport {
        tried: configs.len(),
        kept,
        rejected,
        nominal: table(&runs, |r| r.error_nominal),
        actual: table(&runs, |r| r.error_actual),
        runs,
        profile,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_interpolate() {
        let s = Stats::of(&[4.0, 1.0, 3.0, 2.0, 5.0]);
        assert_eq!(s.median, 3.0);
        assert_eq!(s.iqr, 2.0);
        assert!((s.p5 - 1.2).abs() < 1e-12);
        assert!((s.p95 - 4.8).abs() < 1e-12);
    }
}

//! What an arm's commanded torques did, against what a real arm accepts: the largest
//! torque and torque rate per joint over every control tick, and the ticks over the
//! robot's rate limit. Franka's control interface refuses a commanded torque changing
//! faster than 1000 N·m/s on any joint (libfranka `kMaxTorqueRate`); what it receives
//! is τ − g(q) (it adds gravity itself), so that is what is watched, and what
//! [`TorqueLimiter`] keeps within the limits at every controller's output.

use dyad_model::JointLimits;
use nalgebra::DVector;
use serde::Serialize;

use crate::error::ControlError;

/// The output stage of a controller, so that every torque it sends is one a real arm
/// accepts: the commanded torque τ − g changes by at most `torque_rate · period` per
/// tick on each joint (the clamp libfranka's own `limitRate` applies, 1000 N·m/s on a
/// Panda), and τ stays within the joints' effort limits. Its state (the last command)
/// is part of the control law: the agents and the offline runner run the same limiter,
/// so a prediction and the plant see the same torque.
#[derive(Clone, Debug)]
pub struct TorqueLimiter {
    /// Largest change of τ − g per tick (N·m), per joint.
    step: DVector<f64>,
    /// |τ| ≤ effort (N·m).
    effort: DVector<f64>,
    /// τ − g of the last tick (N·m), once there was one: the limiter's own last output,
    /// or what the robot says it holds ([`TorqueLimiter::hold`]).
    last: DVector<f64>,
    has_last: bool,
    /// Whether `last` is the robot's f32 report rather than the limiter's own output.
    last_reported: bool,
    /// The rate its output has used lately, per joint (N·m/s): a peak of |Δ(τ − g)| /
    /// period that decays by `recent_decay` per tick, of the motion's changes only: a
    /// tick counts the smaller of its change and the one before (a one-tick jump is a
    /// step), and ticks the rate limit clamped, with the one after, do not count (a
    /// larger step spread over a few ticks). Steps of the law — a gain step, a new
    /// reference — are over before a ramp planned from them starts.
    recent_rate: DVector<f64>,
    /// Per joint: the rate limit clamped the last tick (a step's tail follows).
    clamped: Vec<bool>,
    /// Per joint: |Δ(τ − g)| of the last tick (N·m).
    last_change: DVector<f64>,
    period: f64,
    recent_decay: f64,
    stats: LimiterStats,
}

/// How long the limiter remembers a torque rate its output used (s, the time constant of
/// [`TorqueLimiter::recent_rate`]'s decay): a ramp's length (10–20 ms on a Panda), so a
/// plan made now sees the rate the motion of the last ramp's span took.
pub const RECENT_RATE_MEMORY: f64 = 0.02;

/// What the limiter did over a run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct LimiterStats {
    /// Ticks whose torque it changed (a rate or an effort limit bound), and the first (s).
    pub limited_ticks: u64,
    pub first_limited: Option<f64>,
    /// The largest correction it made on any joint (N·m).
    pub max_correction: f64,
}

/// Relative excess of a measured rate over its limit that is rounding, not a breach.
const RATE_TOLERANCE: f64 = 1e-9;

/// Corrections below this are rounding, not a binding limit (N·m).
const LIMITER_TOLERANCE: f64 = 1e-9;

impl TorqueLimiter {
    /// For an arm with joint `limits`, commanded every `period` (s). Infinite limits do
    /// not bind.
    pub fn new(limits: &[JointLimits], period: f64) -> Result<Self, ControlError> {
        if !(period.is_finite() && period > 0.0) {
            return Err(ControlError::InvalidParameter {
                what: "torque limiter period",
                value: period,
                reason: "must be finite and > 0 (s)",
            });
        }
        for l in limits {
            for (what, v) in [
                ("joint torque-rate limit", l.torque_rate),
                ("joint effort limit", l.effort),
            ] {
                if v.is_nan() || v <= 0.0 {
                    return Err(ControlError::InvalidParameter {
                        what,
                        value: v,
                        reason: "must be > 0 (N·m, N·m/s; infinite: none)",
                    });
                }
            }
        }
        Ok(Self {
            step: DVector::from_iterator(
                limits.len(),
                limits.iter().map(|l| l.torque_rate * period),
            ),
            effort: DVector::from_iterator(limits.len(), limits.iter().map(|l| l.effort)),
            last: DVector::zeros(limits.len()),
            has_last: false,
            last_reported: false,
            recent_rate: DVector::zeros(limits.len()),
            clamped: vec![false; limits.len()],
            last_change: DVector::zeros(limits.len()),
            period,
            recent_decay: (-period / RECENT_RATE_MEMORY).exp(),
            stats: LimiterStats::default(),
        })
    }

    /// The robot holds `tau_j_d` (τ − g, N·m: libfranka's `RobotState::tau_J_d`, the last
    /// command it received, published as f32): the next tick is limited from it, as
    /// libfranka's `limitRate` limits against the state's `tau_J_d`. After a command the
    /// robot never got (late, lost), the next then changes by one tick's step from what
    /// the robot applied, not two — which its torque-discontinuity reflex would stop.
    /// The step shrinks by half an f32 ulp of `tau_j_d`, the rounding the robot's own
    /// double may differ by (franka-rs's `torque_rate_margin`).
    pub fn hold(&mut self, tau_j_d: &DVector<f64>) {
        if tau_j_d.len() != self.last.len() {
            return;
        }
        self.last.copy_from(tau_j_d);
        self.has_last = true;
        self.last_reported = true;
    }

    /// The torque to send at `time` (s) for the law's `tau` (N·m, gravity included) with
    /// gravity torque `gravity` (N·m): within the rate limits from the last tick's, then
    /// within the effort limits.
    pub fn apply(&mut self, time: f64, tau: &DVector<f64>, gravity: &DVector<f64>) -> DVector<f64> {
        let mut out = tau.clone();
        self.apply_in_place(time, &mut out, gravity);
        out
    }

    /// [`TorqueLimiter::apply`] on `tau` itself, without allocating.
    pub fn apply_in_place(&mut self, time: f64, tau: &mut DVector<f64>, gravity: &DVector<f64>) {
        if tau.len() != self.step.len() || gravity.len() != tau.len() {
            // A model of another size: nothing to limit against (the law reports it).
            return;
        }
        let mut correction: f64 = 0.0;
        for i in 0..tau.len() {
            let mut cmd = tau[i] - gravity[i];
            // A law's step the rate limit spreads over ticks: its rate is the limiter's.
            let mut stepping = false;
            if self.has_last {
                // Half an f32 ulp of a reported `last` off the step.
                let margin = if self.last_reported {
                    0.5 * f64::from(f32::EPSILON) * self.last[i].abs()
                } else {
                    0.0
                };
                let step = (self.step[i] - margin).max(0.0);
                let asked = cmd;
                cmd = cmd.clamp(self.last[i] - step, self.last[i] + step);
                stepping = cmd != asked;
            }
            let out = (cmd + gravity[i]).clamp(-self.effort[i], self.effort[i]);
            correction = correction.max((out - tau[i]).abs());
            // A step's last tick, the remainder, is the step's too; a change is the
            // motion's when the tick before changed as much (a one-tick jump is a step).
            let change = if self.has_last {
                (out - gravity[i] - self.last[i]).abs()
            } else {
                0.0
            };
            let counted = self.has_last && !stepping && !self.clamped[i];
            self.clamped[i] = stepping;
            let rate = if counted {
                change.min(self.last_change[i]) / self.period
            } else {
                0.0
            };
            self.last_change[i] = change;
            self.recent_rate[i] = rate.max(self.recent_rate[i] * self.recent_decay);
            self.last[i] = out - gravity[i];
            tau[i] = out;
        }
        if correction > LIMITER_TOLERANCE {
            self.stats.limited_ticks += 1;
            self.stats.first_limited.get_or_insert(time);
        }
        self.stats.max_correction = self.stats.max_correction.max(correction);
        self.has_last = true;
        self.last_reported = false;
    }

    pub fn stats(&self) -> LimiterStats {
        self.stats
    }

    /// The torque rate its output used lately, per joint (N·m/s of τ − g): the largest
    /// tick-to-tick rate the rate limit did not clamp, fading with time constant
    /// [`RECENT_RATE_MEMORY`]. What a gain ramp planned now may not count on
    /// (docs/decisions.md §Torque rate).
    pub fn recent_rate(&self) -> &DVector<f64> {
        &self.recent_rate
    }
}

/// Extremes of one arm's commanded torque τ − g(q) over a run.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TorqueExtremes {
    /// max |τ_i − g_i| per joint (N·m).
    pub max_torque: Vec<f64>,
    /// max |Δ(τ_i − g_i)| / Δt per joint between consecutive ticks (N·m/s).
    pub max_torque_rate: Vec<f64>,
    /// The robot's limits (N·m, N·m/s; `null` in JSON where it has none).
    pub torque_limit: Vec<f64>,
    pub torque_rate_limit: Vec<f64>,
    /// Ticks on which some joint's rate exceeded its limit, and the first (s).
    pub ticks_over_rate_limit: u64,
    pub first_over_rate_limit: Option<f64>,
}

/// One arm's torque figures in a run's report: the extremes of what it commanded and,
/// where the reporter ran its controller, what its limiter changed.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ArmTorques {
    pub name: String,
    #[serde(flatten)]
    pub extremes: TorqueExtremes,
    /// What its torque limiter changed (the extremes are of the limited torques).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub limiter: Option<LimiterStats>,
    /// Its energy tank's books, where the reporter ran its controller.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tank: Option<crate::tank::TankStats>,
}

/// Watches one arm's torques tick by tick.
#[derive(Clone, Debug)]
pub struct TorqueWatch {
    last: Option<(f64, DVector<f64>)>,
    extremes: TorqueExtremes,
}

impl TorqueWatch {
    /// For an arm with joint `limits`.
    pub fn new(limits: &[JointLimits]) -> Self {
        let n = limits.len();
        Self {
            last: None,
            extremes: TorqueExtremes {
                max_torque: vec![0.0; n],
                max_torque_rate: vec![0.0; n],
                torque_limit: limits.iter().map(|l| l.effort).collect(),
                torque_rate_limit: limits.iter().map(|l| l.torque_rate).collect(),
                ticks_over_rate_limit: 0,
                first_over_rate_limit: None,
            },
        }
    }

    /// The torque `tau` (N·m, gravity included) commanded at `t` (s) with gravity torque
    /// `gravity` (N·m).
    pub fn observe(&mut self, t: f64, tau: &DVector<f64>, gravity: &DVector<f64>) {
        let cmd = tau - gravity;
        let e = &mut self.extremes;
        for (m, x) in e.max_torque.iter_mut().zip(cmd.iter()) {
            *m = m.max(x.abs());
        }
        if let Some((t0, last)) = &self.last
            && t > *t0
        {
            let dt = t - t0;
            let mut over = false;
            for ((m, limit), (x, x0)) in e
                .max_torque_rate
                .iter_mut()
                .zip(&e.torque_rate_limit)
                .zip(cmd.iter().zip(last.iter()))
            {
                let rate = (x - x0).abs() / dt;
                *m = m.max(rate);
                // A limiter's output at the limit is not over it: rounding of Δ/Δt.
                over |= rate > *limit * (1.0 + RATE_TOLERANCE);
            }
            if over {
                e.ticks_over_rate_limit += 1;
                e.first_over_rate_limit.get_or_insert(t);
            }
        }
        self.last = Some((t, cmd));
    }

    pub fn extremes(&self) -> &TorqueExtremes {
        &self.extremes
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A step of the law's torque reaches the arm as a ramp at the rate limit, and the
    /// limiter's output never breaks a limit the watch measures; gravity moving is not
    /// limited.
    #[test]
    fn a_torque_step_leaves_the_limiter_as_a_ramp() {
        let period = 0.001;
        let mut l = TorqueLimiter::new(&limits(1000.0), period).expect("limiter");
        let mut w = TorqueWatch::new(&limits(1000.0));
        let g = DVector::from_vec(vec![10.0, -5.0]);
        let mut sent = Vec::new();
        for k in 0..6 {
            let t = k as f64 * period;
            // 2.3 N·m more on joint 0 from tick 1 on: 2300 N·m/s as a step.
            let tau = DVector::from_vec(vec![if k == 0 { 10.0 } else { 12.3 }, -5.0]);
            let out = l.apply(t, &tau, &g);
            w.observe(t, &out, &g);
            sent.push(out[0]);
        }
        for (got, want) in sent.iter().zip([10.0, 11.0, 12.0, 12.3, 12.3, 12.3]) {
            assert!((got - want).abs() < 1e-12, "{sent:?}");
        }
        let s = l.stats();
        assert_eq!(s.limited_ticks, 2);
        assert_eq!(s.first_limited, Some(0.001));
        assert!((s.max_correction - 1.3).abs() < 1e-12);
        assert_eq!(w.extremes().ticks_over_rate_limit, 0);
        assert!(w.extremes().max_torque_rate[0] <= 1000.0 + 1e-9);
        // Gravity doubling in one tick is the arm's, not the command's.
        let mut l = TorqueLimiter::new(&limits(1000.0), period).expect("limiter");
        l.apply(0.0, &g, &g);
        let g2 = &g * 2.0;
        assert_eq!(l.apply(0.001, &g2, &g2), g2);
        // The effort limit (87 N·m) holds whatever the law asks.
        let big = DVector::from_vec(vec![200.0, -200.0]);
        let mut l = TorqueLimiter::new(&limits(f64::INFINITY), period).expect("limiter");
        assert_eq!(l.apply(0.0, &big, &g), DVector::from_vec(vec![87.0, -87.0]));
        assert!(TorqueLimiter::new(&limits(0.0), period).is_err());
        assert!(TorqueLimiter::new(&limits(1000.0), 0.0).is_err());
    }

    /// A command the robot never got (late) leaves it holding the one before: limited
    /// from what the robot reports holding, the next command is one step from that, not
    /// two — and within the limit judged against the robot's double, though the report is
    /// an f32 rounded up (here by 2.6e-6 N·m, 2.6e-3 N·m/s over 1 ms).
    #[test]
    fn after_a_missed_command_the_next_is_one_step_from_what_the_robot_holds() {
        let period = 0.001;
        let g = DVector::from_vec(vec![0.0, 0.0]);
        let mut l = TorqueLimiter::new(&limits(1000.0), period).expect("limiter");
        let start = DVector::from_vec(vec![70.000_005, -5.0]);
        let applied = l.apply(0.0, &start, &g);
        // The law steps 3 N·m up: ticks 1 and 2 each move 1 N·m; tick 1's never arrives.
        let law = DVector::from_vec(vec![73.5, -5.0]);
        let lost = l.apply(0.001, &law, &g);
        assert!((lost[0] - applied[0] - 1.0).abs() < 1e-9);
        let reported = applied.map(|t| f64::from(t as f32));
        assert!(reported[0] > applied[0], "the report is rounded up");
        l.hold(&reported);
        let next = l.apply(0.002, &law, &g);
        let rate = (next[0] - applied[0]) / period;
        assert!(rate <= 1000.0, "{rate} N·m/s from what the robot applied");
        assert!(rate > 999.9, "{rate}: still the whole step");
        // Without the report, two ticks' change at once.
        let mut blind = TorqueLimiter::new(&limits(1000.0), period).expect("limiter");
        blind.apply(0.0, &start, &g);
        blind.apply(0.001, &law, &g);
        let two = blind.apply(0.002, &law, &g);
        assert!(((two[0] - applied[0]) / period - 2000.0).abs() < 1e-6);
    }

    /// The rate the output used is remembered, then fades with RECENT_RATE_MEMORY: after
    /// a ramp at 600 N·m/s the joint reads 600, one memory later 600/e; a step the rate
    /// limit spreads over ticks is not counted, nor a one-tick jump, nor gravity's own
    /// change.
    #[test]
    fn the_rate_used_lately_is_remembered_and_fades() {
        let period = 0.001;
        let mut l = TorqueLimiter::new(&limits(1000.0), period).expect("limiter");
        let g = DVector::from_vec(vec![0.0, 3.0]);
        l.apply(0.0, &DVector::from_vec(vec![0.0, 3.0]), &g);
        assert_eq!(l.recent_rate().as_slice(), &[0.0, 0.0]);
        // A 2.3 N·m step asked at once: two ticks at the limit and the rest, counted as none.
        let step = DVector::from_vec(vec![2.3, 3.0]);
        let mut t = 0.0;
        for _ in 0..3 {
            t += period;
            l.apply(t, &step, &g);
        }
        assert_eq!(l.recent_rate().as_slice(), &[0.0, 0.0]);
        // At rest, then a 0.7 N·m jump in one tick, within the limit.
        for _ in 0..2 {
            t += period;
            l.apply(t, &step, &g);
        }
        t += period;
        l.apply(t, &DVector::from_vec(vec![3.0, 3.0]), &g);
        t += period;
        l.apply(t, &DVector::from_vec(vec![3.0, 3.0]), &g);
        assert_eq!(l.recent_rate().as_slice(), &[0.0, 0.0]);
        // 0.6 N·m per tick on joint 0 for three ticks, gravity moving on joint 1.
        for k in 1..=3 {
            t += period;
            let g2 = DVector::from_vec(vec![0.0, 3.0 + k as f64]);
            let tau = DVector::from_vec(vec![3.0 + 0.6 * k as f64, 3.0 + k as f64]);
            l.apply(t, &tau, &g2);
        }
        assert!(
            (l.recent_rate()[0] - 600.0).abs() < 1e-9,
            "{}",
            l.recent_rate()
        );
        assert!(l.recent_rate()[1].abs() < 1e-9, "{}", l.recent_rate());
        let ticks = (RECENT_RATE_MEMORY / period).round() as usize;
        let g2 = DVector::from_vec(vec![0.0, 6.0]);
        for _ in 0..ticks {
            t += period;
            l.apply(t, &DVector::from_vec(vec![4.8, 6.0]), &g2);
        }
        let faded = l.recent_rate()[0];
        assert!((faded - 600.0 / std::f64::consts::E).abs() < 0.5, "{faded}");
    }

    fn limits(rate: f64) -> Vec<JointLimits> {
        vec![
            JointLimits {
                lower: -1.0,
                upper: 1.0,
                velocity: 1.0,
                effort: 87.0,
                torque_rate: rate,
            };
            2
        ]
    }

    /// Rates from consecutive ticks of τ − g; a step of 2.3 N·m in 1 ms is 2300 N·m/s,
    /// over a 1000 N·m/s limit once.
    #[test]
    fn a_torque_step_is_a_rate_over_the_limit() {
        let mut w = TorqueWatch::new(&limits(1000.0));
        let g = DVector::from_vec(vec![10.0, -5.0]);
        w.observe(0.0, &DVector::from_vec(vec![10.0, -5.0]), &g);
        w.observe(0.001, &DVector::from_vec(vec![10.5, -5.0]), &g);
        w.observe(0.002, &DVector::from_vec(vec![12.8, -5.0]), &g);
        w.observe(0.003, &DVector::from_vec(vec![12.8, -5.0]), &g);
        let e = w.extremes();
        assert!((e.max_torque[0] - 2.8).abs() < 1e-12);
        assert_eq!(e.max_torque[1], 0.0);
        assert!((e.max_torque_rate[0] - 2300.0).abs() < 1e-6);
        assert_eq!(e.ticks_over_rate_limit, 1);
        assert_eq!(e.first_over_rate_limit, Some(0.002));
        // A moving gravity torque is the arm's, not the command's.
        let mut w = TorqueWatch::new(&limits(1000.0));
        w.observe(0.0, &g, &g);
        let g2 = &g * 2.0;
        w.observe(0.001, &g2, &g2);
        assert_eq!(w.extremes().max_torque_rate[0], 0.0);
    }
}

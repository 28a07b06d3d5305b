//! What an arm's commanded torques did, against what a real arm accepts: the largest
//! torque and torque rate per joint over every control tick, and the ticks over the
//! robot's rate limit. Franka's control interface refuses a commanded torque changing
//! faster than 1000 N·m/s on any joint (libfranka `kMaxTorqueRate`); what it receives
//! is τ − g(q) (it adds gravity itself), so that is what is watched.

use dyad_model::JointLimits;
use nalgebra::DVector;
use serde::Serialize;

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
                over |= rate > *limit;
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

//! A controller whose torques pass through a [`TorqueLimiter`]: what every agent runs on
//! an arm with torque-rate limits, and the offline runner with it.

use dyad_model::{AllTerms, Model};
use nalgebra::{DVector, Matrix6};

use crate::controller::{ArmController, ControllerKind, ScheduleMut, ScheduleRef};
use crate::error::ControlError;
use crate::gains::TaskGains;
use crate::qp::QpStats;
use crate::reference::Reference;
use crate::tank::{EnergyTank, TankStats};
use crate::torque::{LimiterStats, TorqueLimiter};

/// `inner`'s law, then the limiter on its output.
pub struct Limited {
    inner: Box<dyn ArmController>,
    limiter: TorqueLimiter,
}

impl Limited {
    pub fn new(inner: Box<dyn ArmController>, limiter: TorqueLimiter) -> Self {
        Self { inner, limiter }
    }
}

impl ArmController for Limited {
    fn torque_into(
        &mut self,
        time: f64,
        q: &DVector<f64>,
        v: &DVector<f64>,
        tau: &mut DVector<f64>,
    ) -> Result<(), ControlError> {
        self.inner.torque_into(time, q, v, tau)?;
        if let Some(terms) = self.inner.last_terms() {
            self.limiter
                .apply_in_place(time, tau, &terms.gravity_torque);
        }
        Ok(())
    }

    fn gain_schedule(&self) -> ScheduleRef<'_> {
        self.inner.gain_schedule()
    }

    fn gain_schedule_mut(&mut self) -> ScheduleMut<'_> {
        self.inner.gain_schedule_mut()
    }

    fn last_terms(&self) -> Option<&AllTerms> {
        self.inner.last_terms()
    }

    fn last_task_inertia(&self) -> Option<&Matrix6<f64>> {
        self.inner.last_task_inertia()
    }

    fn kind(&self) -> ControllerKind {
        self.inner.kind()
    }

    fn model(&self) -> &Model {
        self.inner.model()
    }

    fn reference(&self) -> Reference {
        self.inner.reference()
    }

    fn set_reference(&mut self, reference: Reference) -> Result<(), ControlError> {
        self.inner.set_reference(reference)
    }

    fn qp_stats(&self) -> Option<&QpStats> {
        self.inner.qp_stats()
    }

    fn robot_holds(&mut self, tau_j_d: &DVector<f64>) {
        self.limiter.hold(tau_j_d);
    }

    fn limiter_stats(&self) -> Option<LimiterStats> {
        Some(self.limiter.stats())
    }

    fn recent_torque_rate(&self) -> Option<&DVector<f64>> {
        Some(self.limiter.recent_rate())
    }

    fn task_gains_at(&self, time: f64) -> Option<TaskGains> {
        self.inner.task_gains_at(time)
    }

    fn set_tank(&mut self, tank: EnergyTank) -> Result<(), ControlError> {
        self.inner.set_tank(tank)
    }

    fn tank_stats(&self) -> Option<TankStats> {
        self.inner.tank_stats()
    }
}

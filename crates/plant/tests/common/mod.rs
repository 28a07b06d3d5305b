//! Shared helpers of the plant's integration tests: the reference-scenario plant, a
//! deterministic random generator and the joint-space hold controller the tests use (not
//! the project's controllers: those live in dyad-control and are judged on this plant).

#![allow(dead_code)]

use dyad_plant::reference::{REFERENCE_Q0, two_pandas};
use dyad_plant::{ObjectSpec, Plant, PlantConfig};
use nalgebra::{DVector, Vector6};

/// A small linear congruential generator: deterministic, uniform in [−1, 1).
pub struct Lcg(pub u64);

impl Lcg {
    pub fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }
    pub fn vector(&mut self, n: usize, scale: f64) -> DVector<f64> {
        DVector::from_fn(n, |_, _| scale * self.next())
    }
    pub fn vector6(&mut self, scale: f64) -> Vector6<f64> {
        Vector6::from_fn(|_, _| scale * self.next())
    }
}

pub fn q0() -> DVector<f64> {
    DVector::from_row_slice(&REFERENCE_Q0)
}

pub fn reference_config(object: ObjectSpec) -> PlantConfig {
    match two_pandas(object) {
        Ok(c) => c,
        Err(e) => panic!("reference plant: {e}"),
    }
}

pub fn build(config: PlantConfig) -> Plant {
    match Plant::new(config) {
        Ok(p) => p,
        Err(e) => panic!("plant: {e}"),
    }
}

/// Joint-space hold about q0: τ = g(q) + M(q) (kp (q0 − q) − kd q̇), with kp = 400 1/s²
/// and kd = 40 1/s (critically damped at 20 rad/s for the arm alone; kd·1 ms ≪ 1 keeps
/// the 1 kHz zero-order hold stable).
pub fn hold_torques(plant: &Plant) -> Vec<DVector<f64>> {
    let (kp, kd) = (400.0, 40.0);
    plant
        .arms()
        .iter()
        .map(|a| {
            let accel = (q0() - a.q()) * kp - a.qdot() * kd;
            &a.terms().gravity_torque + &a.terms().mass_matrix * accel
        })
        .collect()
}

/// Runs the hold controller at 1 kHz, zero-order hold, `substeps` plant steps per period,
/// until `until` (s); calls `each` after every plant step.
pub fn run_held(plant: &mut Plant, substeps: usize, until: f64, mut each: impl FnMut(&Plant)) {
    let periods = (until * 1000.0).round() as usize;
    let dt = 1e-3 / substeps as f64;
    for _ in 0..periods {
        let tau = hold_torques(plant);
        for _ in 0..substeps {
            if let Err(e) = plant.step(&tau, dt) {
                panic!("step at t = {}: {e}", plant.time());
            }
            each(plant);
        }
    }
}

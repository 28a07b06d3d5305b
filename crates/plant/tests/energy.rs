//! The passive plant conserves kinetic energy (docs/architecture.md §Plant): two Pandas
//! welded to an object with mass, gravity off, τ = 0, no friction, set moving with a random
//! weld-consistent velocity. Any error in the object's Newton–Euler terms at o, in J̇_c u
//! or in the sign of λ injects or removes energy at O(1), independent of the step; what
//! semi-implicit Euler itself does is O(dt). One simulated second twice: ignored in debug
//! builds (`--release`).

mod common;

use common::{Lcg, build, reference_config};
use dyad_plant::{ObjectSpec, Plant, PlantError};
use nalgebra::{DVector, Matrix3, Vector3};

struct Run {
    /// max_t |E(t) − E(0)| / E(0) over 1 s.
    energy_error: f64,
    /// Largest weld drift over the run (m, rad).
    drift: (f64, f64),
    initial_energy: f64,
}

fn object() -> ObjectSpec {
    // A 1.5 kg object whose centre of mass is off o, with an anisotropic inertia: every
    // term of the Newton–Euler equations at a non-CoM point is exercised.
    ObjectSpec {
        mass: 1.5,
        com: Vector3::new(0.03, -0.02, -0.04),
        inertia: Matrix3::new(0.010, 0.001, 0.0, 0.001, 0.020, -0.002, 0.0, -0.002, 0.015),
    }
}

fn passive(dt: f64) -> Result<Run, PlantError> {
    let mut config = reference_config(object());
    config.gravity = Vector3::zeros();
    let mut plant = build(config);
    // Joint speeds up to 0.5 rad/s and an object twist, projected on the welds' null space.
    let mut rng = Lcg(20240611);
    let qdots = vec![rng.vector(7, 0.5), rng.vector(7, 0.5)];
    let twist = rng.vector6(0.2);
    plant.set_velocities(&qdots, Some(twist))?;
    for i in 0..2 {
        let gap = plant.weld_error(i)?;
        assert!(gap.norm() < 1e-15, "weld error at start {gap}");
    }
    assert_consistent(&plant);
    let e0 = plant.kinetic_energy();
    let zero = vec![DVector::zeros(7), DVector::zeros(7)];
    let mut energy_error: f64 = 0.0;
    let mut drift = (0.0f64, 0.0f64);
    let steps = (1.0 / dt).round() as usize;
    for _ in 0..steps {
        plant.step(&zero, dt)?;
        energy_error = energy_error.max((plant.kinetic_energy() - e0).abs() / e0);
        let d = plant.weld_drift();
        drift = (drift.0.max(d.0), drift.1.max(d.1));
    }
    Ok(Run {
        energy_error,
        drift,
        initial_energy: e0,
    })
}

/// The projected velocities satisfy the welds: each EE twist is the object's twist
/// transported to it.
fn assert_consistent(plant: &Plant) {
    let Some(object) = plant.object() else {
        panic!("no object");
    };
    let nu = object.twist();
    let o = object.pose().translation;
    for arm in plant.arms() {
        let r = arm.ee_pose().translation - o;
        let w = nu.fixed_rows::<3>(3).into_owned();
        let v = nu.fixed_rows::<3>(0) + w.cross(&r);
        let twist = arm.ee_twist();
        assert!(
            (twist.fixed_rows::<3>(0) - v).norm() < 1e-12,
            "EE velocity off the weld"
        );
        assert!(
            (twist.fixed_rows::<3>(3) - w).norm() < 1e-12,
            "EE angular velocity off the weld"
        );
    }
}

#[test]
#[cfg_attr(debug_assertions, ignore = "seconds of physics: run with --release")]
fn passive_welded_pandas_conserve_kinetic_energy() -> Result<(), PlantError> {
    let coarse = passive(0.5e-3)?;
    let fine = passive(0.25e-3)?;
    eprintln!(
        "E0 = {:.6} J; energy error over 1 s: {:.3e} (0.5 ms), {:.3e} (0.25 ms); drift {:.2e} m {:.2e} rad (0.5 ms)",
        coarse.initial_energy,
        coarse.energy_error,
        fine.energy_error,
        coarse.drift.0,
        coarse.drift.1
    );
    assert!(coarse.initial_energy > 0.05, "the arms must actually move");
    // Semi-implicit Euler is first order: the relative energy error after time t is
    // ~ c·dt·t with c ~ |u|/(length scale) ~ 1 1/s at these speeds (≤ 0.5 rad/s per
    // joint), i.e. ~5e-4 at 0.5 ms. Measured 3.1e-4; bound 1e-3. A wrong dynamics term
    // would give an O(1) error that does not shrink with the step.
    assert!(
        coarse.energy_error < 1e-3,
        "energy error {:.3e}",
        coarse.energy_error
    );
    // First order: halving dt halves the error (measured ratio 0.50).
    let ratio = fine.energy_error / coarse.energy_error;
    assert!(
        (0.4..0.6).contains(&ratio),
        "error ratio {ratio:.3} when dt halves"
    );
    // At these (fast) speeds the welds still hold to O(dt³ |u|³): measured 7e-11 m,
    // 4e-10 rad.
    assert!(
        coarse.drift.0 < 1e-9 && coarse.drift.1 < 1e-8,
        "drift {:?}",
        coarse.drift
    );
    Ok(())
}

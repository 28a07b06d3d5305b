//! Measures the cost of one plant step in the reference scenario (two Pandas, massless
//! interface, the 2 kg load), and of a free arm. Not a test: timings depend on the machine.
//!
//! `cargo run --release -p dyad-plant --example step_cost`

use std::time::Instant;

use dyad_model::Se3;
use dyad_plant::reference::{REFERENCE_Q0, panda, reference_load, two_pandas};
use dyad_plant::{KktSolver, ObjectSpec, Plant, PlantConfig, Result};
use nalgebra::DVector;

/// Joint hold about q0 (gravity compensation + M (kp e − kd q̇)) at 1 kHz, two plant steps
/// per period; only the plant steps are timed.
fn time_steps(plant: &mut Plant, periods: usize) -> Result<f64> {
    let q0 = DVector::from_row_slice(&REFERENCE_Q0);
    let mut spent = 0.0;
    for _ in 0..periods {
        let tau: Vec<DVector<f64>> = plant
            .arms()
            .iter()
            .map(|a| {
                let accel = (&q0 - a.q()) * 400.0 - a.qdot() * 40.0;
                &a.terms().gravity_torque + &a.terms().mass_matrix * accel
            })
            .collect();
        let start = Instant::now();
        plant.step(&tau, 0.5e-3)?;
        plant.step(&tau, 0.5e-3)?;
        spent += start.elapsed().as_secs_f64();
    }
    Ok(spent / (2 * periods) as f64)
}

fn main() -> Result<()> {
    let mut config = two_pandas(ObjectSpec::massless())?;
    config.loads.push(reference_load());
    let periods = 100_000; // 100 simulated seconds
    for _ in 0..3 {
        let mut plant = Plant::new(config.clone())?;
        let cost = time_steps(&mut plant, periods)?;
        println!(
            "two Pandas welded: {:.2} µs per step ({:.1} ms per simulated second at 0.5 ms)",
            cost * 1e6,
            cost * 2000.0 * 1e3
        );
    }
    let mut lu = config.clone();
    lu.solver = KktSolver::DenseLu;
    let cost = time_steps(&mut Plant::new(lu)?, periods / 10)?;
    println!(
        "two Pandas, dense LU of the KKT matrix instead: {:.2} µs per step",
        cost * 1e6
    );
    let arm = panda(
        "solo",
        Se3::identity(),
        DVector::from_row_slice(&REFERENCE_Q0),
    )?;
    let mut free = Plant::new(PlantConfig::new(vec![arm], None))?;
    let cost = time_steps(&mut free, periods)?;
    println!("one free Panda: {:.2} µs per step", cost * 1e6);
    Ok(())
}

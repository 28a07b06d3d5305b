//! The QP controller of eq. (25) at 1 kHz (issue: p99 per cycle ≤ 50 µs): every cycle of
//! a closed-loop run on a Panda, its distribution printed per phase — 2 s tracking a
//! moving reference (no limit near), then 0.5 s after a 30 cm / 0.5 rad reference step
//! (torque limits active) — and criterion's estimate of one cycle in each regime.
//! Run: `cargo bench --bench qp`.

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group, criterion_main};
use dyad_control::{
    ArmController, ControllerKind, ControllerOptions, KpSpec, PoseReference, Reference,
    build_controller,
};
use dyad_model::{Data, Model, RobotConfig, Se3};
use nalgebra::{DVector, Matrix3, Rotation3, Vector3, Vector6};

const Q0: [f64; 7] = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785];
const DT: f64 = 1e-3;

fn panda() -> Model {
    RobotConfig::builtin("panda")
        .and_then(|c| c.model())
        .expect("the built-in Panda")
}

/// The QP controller at K_Px = 500·I (1/s²) holding the pose at `q0`, and that pose.
fn qp_controller(model: &Model, q0: &DVector<f64>) -> (Box<dyn ArmController>, PoseReference) {
    let c = build_controller(
        ControllerKind::CartesianQp,
        model.clone(),
        q0,
        KpSpec::Scalar(500.0),
        &ControllerOptions::default(),
    )
    .expect("the QP controller");
    let Reference::Pose(start) = c.reference() else {
        panic!("a pose reference");
    };
    (c, start)
}

/// `pose` moved by e = [dp; rotation vector] (m, rad, base axes).
fn displaced(pose: &Se3, e: &Vector6<f64>) -> Se3 {
    let r: Matrix3<f64> = Rotation3::new(Vector3::new(e[3], e[4], e[5])).into_inner();
    Se3::new(
        r * pose.rotation,
        pose.translation + Vector3::new(e[0], e[1], e[2]),
    )
}

/// The reference offset of `phase` at time `t` (s).
fn offset(phase: &str, t: f64) -> Vector6<f64> {
    if phase == "tracking" {
        let s = (2.0 * std::f64::consts::PI * t).sin();
        Vector6::new(0.05 * s, 0.03 * s, 0.04 * s, 0.1 * s, 0.0, 0.05 * s)
    } else {
        Vector6::new(0.3, -0.2, 0.1, 0.5, 0.0, 0.3)
    }
}

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// One closed-loop run, with each cycle's wall time and whether the solver ran.
fn distribution() {
    let model = panda();
    let mut data = Data::new(&model);
    let q0 = DVector::from_column_slice(&Q0);
    let (mut c, start) = qp_controller(&model, &q0);
    let (mut q, mut v) = (q0.clone(), DVector::zeros(7));
    let mut t = 0.0;
    for (phase, steps) in [("tracking", 2000), ("saturated step", 500)] {
        let mut times = Vec::with_capacity(steps);
        let (mut active_set, mut clarabel, mut unpolished) = (0, 0, 0);
        for _ in 0..steps {
            let reference = PoseReference::at_rest(displaced(&start.pose, &offset(phase, t)));
            c.set_reference(Reference::Pose(reference))
                .expect("reference");
            let counts = |c: &dyn ArmController| {
                c.qp_stats().map_or((0, 0, 0), |s| {
                    (
                        s.active_set,
                        s.solves - s.unconstrained - s.active_set,
                        s.unpolished,
                    )
                })
            };
            let before = counts(c.as_ref());
            let started = Instant::now();
            let tau = c.torque(t, &q, &v).expect("QP torque");
            times.push(started.elapsed());
            let after = counts(c.as_ref());
            active_set += after.0 - before.0;
            clarabel += after.1 - before.1;
            unpolished += after.2 - before.2;
            let qdd = model
                .forward_dynamics(&mut data, &q, &v, &tau)
                .expect("forward dynamics");
            v += qdd * DT;
            q += &v * DT;
            t += DT;
        }
        times.sort();
        let mean = times.iter().sum::<Duration>() / steps as u32;
        println!(
            "{phase}: {steps} cycles ({active_set} with a binding limit solved by NNLS, {unpolished} of them optimal without polishing; clarabel called on {clarabel}): per cycle p50 {:?}, p90 {:?}, p99 {:?}, max {:?}, mean {mean:?}",
            percentile(&times, 0.5),
            percentile(&times, 0.9),
            percentile(&times, 0.99),
            times[steps - 1],
        );
    }
}

fn bench(cr: &mut Criterion) {
    distribution();
    let model = panda();
    let q0 = DVector::from_column_slice(&Q0);
    let v = DVector::from_column_slice(&[0.1, -0.05, 0.08, 0.1, -0.1, 0.05, 0.2]);
    for (name, phase) in [
        ("qp cycle, no limit near", "tracking"),
        ("qp cycle, torque limits active", "saturated step"),
    ] {
        let (mut c, start) = qp_controller(&model, &q0);
        let reference = PoseReference::at_rest(displaced(&start.pose, &offset(phase, 0.2)));
        c.set_reference(Reference::Pose(reference))
            .expect("reference");
        let mut t = 0.0;
        cr.bench_function(name, |b| {
            b.iter(|| {
                t += DT;
                black_box(c.torque(t, black_box(&q0), black_box(&v)).ok())
            })
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);

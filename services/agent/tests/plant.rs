//! The agent on its in-process plant (`PlantLink`): the shipped left-arm config, no
//! simulator. A constant push on the end effector deflects it by what the agent's own
//! published stiffness predicts (f = K δ at the grasp point, world axes), before and
//! after the arm's own planned step 500 → 250 1/s² at 2 s. A real zenoh session on
//! loopback carries the agent's states to this test; every wait is bounded.

mod support;

use std::time::Duration;

use dyad_bus::SubscribeOptions;
use dyad_model::log3;
use dyad_proto::convert::FromWire;
use dyad_proto::{Id, PartnerState, keys};
use nalgebra::{Matrix6, Vector6};
use support::plant_link::{PlantSample, ee_wrench};
use tokio::sync::watch;

/// The push (world axes, N): sideways and down, no moment.
fn push() -> Vector6<f64> {
    Vector6::new(3.0, -2.0, -5.0, 0.0, 0.0, 0.0)
}
const PUSH_FROM: f64 = 0.2;
/// The run (s of robot clock); the config's own event steps K_Px 500 → 250 at 2 s.
const DURATION: f64 = 3.5;

/// Mean end-effector displacement from the first sample, over `[from, to)` (s):
/// translation (m) and rotation vector (rad), world axes.
fn mean_deflection(samples: &[PlantSample], from: f64, to: f64) -> Vector6<f64> {
    let start = &samples[0].ee_pose;
    let window: Vec<_> = samples
        .iter()
        .filter(|s| s.time >= from && s.time < to)
        .collect();
    assert!(!window.is_empty(), "no samples in [{from}, {to})");
    let sum = window.iter().fold(Vector6::zeros(), |acc, s| {
        let dp = s.ee_pose.translation - start.translation;
        let dr = log3(&(s.ee_pose.rotation * start.rotation.transpose()));
        acc + Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
    });
    sum / window.len() as f64
}

/// The stiffness of the newest state stamped in `[from, to)`.
fn stiffness_at(states: &[PartnerState], from: f64, to: f64) -> Matrix6<f64> {
    let s = states
        .iter()
        .rfind(|s| s.header.stamp >= from && s.header.stamp < to)
        .unwrap_or_else(|| panic!("no partner state stamped in [{from}, {to})"));
    Matrix6::from_wire(&s.stiffness)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_push_deflects_the_arm_by_its_published_compliance() {
    dyad_testkit::init_tracing("info");
    let (config, hub) = support::plant_link::shipped_left_on_a_hub().await;
    let team = Id::team(config.team.clone()).expect("team id");
    let arm = Id::new(config.id.clone()).expect("arm id");
    let mut states = dyad_bus::subscribe_with::<PartnerState>(
        &hub,
        &keys::partner_state(&team, &arm),
        SubscribeOptions::default().capacity(4096),
    )
    .await
    .expect("subscribe to the agent's states");

    let robot = support::plant_link::plant_link(
        &config,
        DURATION,
        vec![ee_wrench(push(), PUSH_FROM, f64::INFINITY)],
    )
    .expect("in-process plant");
    let log = robot.log();
    let (_stop, stop_rx) = watch::channel(false);
    let summary = dyad_testkit::within(
        "the agent's run on its plant",
        Duration::from_secs(300),
        dyad_agent::run_on(config, robot, stop_rx),
    )
    .await
    .expect("the agent ran");
    let samples = log.samples();
    let ticks = (DURATION * 1000.0).round() as u64 + 1;
    assert_eq!(summary.cycles, ticks, "every tick answered");
    assert_eq!(samples.len() as u64, ticks);

    // Let the last states arrive, then take them all.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut received = Vec::new();
    while let Some(r) = states.try_recv() {
        received.push(r.msg);
    }
    // The in-process plant runs faster than real time (3.5 s in ~35 ms) and the team side
    // publishes the newest tick it sees, dropping the rest: how many of the 351 states
    // arrive depends on the host (98 in a full test run beside a build, more alone). Each
    // measured window needs one (`stiffness_at` says which has none).
    assert!(!received.is_empty(), "no states");

    let f = push();
    for (from, to, k_nominal) in [(1.5, 2.0, 500.0), (3.0, 3.5, 250.0)] {
        let k = stiffness_at(&received, from, to);
        let predicted = k.try_inverse().expect("K invertible") * f;
        let measured = mean_deflection(&samples, from, to);
        let error = (measured - predicted).norm() / predicted.norm();
        println!(
            "K_Px = {k_nominal} 1/s²: deflection {:.4e} m (measured {:.4e} m), relative error {error:.2e}",
            predicted.fixed_rows::<3>(0).norm(),
            measured.fixed_rows::<3>(0).norm()
        );
        // Static (≥ 1.3 s after each change, ω = 16–22 rad/s critically damped) and
        // linear: the push moves the flange by millimetres.
        assert!(error < 1e-4, "measured {measured:?} vs K⁻¹f {predicted:?}");
    }
    // The own step halved the stiffness: the deflection doubled.
    let before = mean_deflection(&samples, 1.5, 2.0);
    let after = mean_deflection(&samples, 3.0, 3.5);
    let ratio = after.fixed_rows::<3>(0).norm() / before.fixed_rows::<3>(0).norm();
    assert!((ratio - 2.0).abs() < 0.02, "ratio {ratio}");
    // Without the push, the arm held its start pose.
    let unloaded = mean_deflection(&samples, 0.0, PUSH_FROM);
    assert!(unloaded.norm() < 1e-9, "{unloaded:?}");
}

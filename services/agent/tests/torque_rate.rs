//! The agent on its in-process plant (`PlantLink`) when a command is lost while the
//! torque ramps at the rate limit: the shipped left-arm config, a push on the end
//! effector, the config's own step 500 → 250 1/s² at 2 s. Limited from the torque the
//! robot reports holding (libfranka's `tau_J_d`), the command after the lost one changes
//! the applied torque by one tick's step; limited from what it sent, by two — which a
//! Franka stops (`controller_torque_discontinuity`, 1000 N·m/s).

mod support;

use std::time::Duration;

use dyad_agent::AgentConfig;
use nalgebra::Vector6;
use support::plant_link::{PlantLink, PlantSample, ee_wrench};
use tokio::sync::watch;

const DURATION: f64 = 2.2;
/// A Panda's torque-rate limit (N·m/s) and its control period (s).
const RATE_LIMIT: f64 = 1000.0;
const PERIOD: f64 = 0.001;

/// The applied τ − g's largest rate per tick (N·m/s) from tick `from` on, and the ticks at
/// the limit.
fn rates(samples: &[PlantSample], from: usize) -> (f64, Vec<usize>) {
    let mut max: f64 = 0.0;
    let mut at_limit = Vec::new();
    for k in from.max(1)..samples.len() {
        let r = (&samples[k].applied - &samples[k - 1].applied).amax() / PERIOD;
        if r > 0.999 * RATE_LIMIT {
            at_limit.push(k);
        }
        max = max.max(r);
    }
    (max, at_limit)
}

/// One run of the agent on its plant, made by `link`.
async fn run(link: impl FnOnce(&AgentConfig) -> PlantLink) -> Vec<PlantSample> {
    let (config, _hub) = support::plant_link::shipped_left_on_a_hub().await;
    let robot = link(&config);
    let log = robot.log();
    let (_stop, stop_rx) = watch::channel(false);
    dyad_testkit::within(
        "the agent's run on its plant",
        Duration::from_secs(300),
        dyad_agent::run_on(config, robot, stop_rx),
    )
    .await
    .expect("the agent ran");
    log.samples()
}

fn plant(config: &AgentConfig) -> PlantLink {
    // Sideways and down, as in plant.rs but larger: the own step moves the torque by
    // more than a tick's rate allows.
    let push = Vector6::new(15.0, -10.0, -25.0, 0.0, 0.0, 0.0);
    support::plant_link::plant_link(config, DURATION, vec![ee_wrench(push, 0.2, f64::INFINITY)])
        .expect("in-process plant")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lost_command_does_not_double_the_next_torque_step() {
    dyad_testkit::init_tracing("warn");
    let step_at = (2.0 / PERIOD).round() as usize;
    // Where the own step makes the limiter bind.
    let whole = run(plant).await;
    let (max, at_limit) = rates(&whole, step_at);
    println!("no command lost: {max:.1} N·m/s at most, at the limit on ticks {at_limit:?}");
    assert!(max <= RATE_LIMIT * (1.0 + 1e-9), "{max}");
    let binding = at_limit
        .windows(2)
        .find(|w| w[1] == w[0] + 1)
        .map(|w| w[0])
        .expect("two ticks in a row at the rate limit after the own step");
    let lost = binding as u64;
    for (reports, bound) in [(true, RATE_LIMIT * (1.0 + 1e-9)), (false, f64::INFINITY)] {
        let samples = run(|c| {
            let p = plant(c).losing(lost);
            if reports { p.reporting_held() } else { p }
        })
        .await;
        let (max, _) = rates(&samples, step_at);
        println!(
            "the answer to tick {lost} lost, the robot's tau_J_d {}: {max:.1} N·m/s at most",
            if reports { "reported" } else { "not reported" }
        );
        assert!(max <= bound, "{max} N·m/s");
        if !reports {
            assert!(
                max > 1.5 * RATE_LIMIT,
                "limited from what it sent: two steps, {max}"
            );
        }
    }
}

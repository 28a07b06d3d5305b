//! No heap allocation on the agent's tick path once warm (issue 26): a counting global
//! allocator (this test binary's own) counts what the control loop's thread allocates
//! between its 200th and 3000th tick of `dyad_agent::control::run_loop` — state read,
//! `ArmLoop` (own gain change, an admitted command applied at a tick boundary, the
//! controller's torque), the torque sent, the snapshot published, events queued, the
//! doorbell rung, the watchdog beaten — on the reference scenario's left arm, whose own
//! gain step comes at 2 s. The robot link here is a test double that replays a fixed
//! state and allocates nothing itself.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use dyad_agent::control::{LoopEnd, channels, run_loop};
use dyad_agent::{JointSample, LinkError, RobotLink};
use dyad_arm::{ArmSetup, ArmsFile};
use dyad_decide::{AgentTiming, Apply, Arm};
use dyad_proto::CommandRef;
use nalgebra::{DVector, Matrix6, Vector3};

#[global_allocator]
static GLOBAL: dyad_testkit::alloc::Counting = dyad_testkit::alloc::Counting;

const PERIOD: f64 = 1e-3;
/// Ticks before counting starts (the controller's and the buffers' first uses).
const WARM: u64 = 200;
const TICKS: u64 = 3000;

/// A robot that holds the arm at `q` (a small sway on joint 1, so that the torque moves)
/// and records the loop thread's allocation count at `WARM` and at the end.
struct Replay {
    q0: DVector<f64>,
    tick: Option<u64>,
    counts: Arc<Mutex<(u64, u64)>>,
}

impl RobotLink for Replay {
    fn next_state(&mut self, sample: &mut JointSample) -> Result<bool, LinkError> {
        let tick = self.tick.map_or(0, |t| t + 1);
        self.tick = Some(tick);
        let now = dyad_testkit::alloc::allocations();
        if tick == WARM {
            self.counts.lock().map(|mut c| c.0 = now).ok();
        }
        if tick == TICKS {
            self.counts.lock().map(|mut c| c.1 = now).ok();
            return Ok(false);
        }
        sample.tick = tick;
        sample.time = tick as f64 * PERIOD;
        sample.q.copy_from(&self.q0);
        sample.q[1] += 1e-3 * (sample.time * 3.0).sin();
        sample.v.fill(0.0);
        sample.v[1] = 3e-3 * (sample.time * 3.0).cos();
        sample.tau_ext.fill(0.0);
        Ok(true)
    }

    fn send(&mut self, _tau: &DVector<f64>, _gravity: &DVector<f64>) -> Result<(), LinkError> {
        Ok(())
    }

    fn finish(&mut self) -> Result<(), LinkError> {
        Ok(())
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_control_loop_allocates_nothing_per_tick_once_warm() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/scenarios/two-pandas.toml");
    let f = ArmsFile::load(&path).expect("the reference scenario's arms");
    let left = f
        .robots
        .iter()
        .position(|r| r.name == "left")
        .expect("left");
    let setup = ArmSetup::from_spec(
        &f.robots[left],
        &Vector3::from(f.gravity),
        f.control_rate,
        path.parent().expect("its directory"),
        "robots[0]",
    )
    .expect("the left arm");
    let own: Vec<_> = f
        .events
        .iter()
        .filter(|e| e.robot == "left")
        .cloned()
        .collect();
    assert!(!own.is_empty(), "the left arm's own step");
    let arm = Arm::from_setup(&setup, &own, setup.envelope.clone(), AgentTiming::default())
        .expect("its machines");
    let snap = arm.snapshot();
    let (mut side, mut team) = channels(&snap).expect("the loop's buffers");
    let mut control = arm.control;
    // An admitted command, waiting at the loop's door: applied at a tick boundary after
    // the warm-up, a 0.5 s ramp to K_Px = 600 I.
    let apply = Apply {
        command: CommandRef {
            epoch: 1,
            command_id: 1,
        },
        target: Matrix6::identity() * 600.0,
        ramp_start: 0.5,
        ramp_duration: 0.5,
        ramp_shape: Default::default(),
        base: Matrix6::identity() * 500.0,
    };
    let counts = Arc::new(Mutex::new((0, 0)));
    let link = Replay {
        q0: setup.q0.clone(),
        tick: None,
        counts: counts.clone(),
    };
    let beats = Arc::new(AtomicU64::new(0));
    let beat = beats.clone();
    let apply_at = Arc::new(AtomicU64::new(0));
    let thread = std::thread::spawn(move || {
        let mut link = link;
        let watchdog = move || {
            beat.fetch_add(1, Ordering::Relaxed);
        };
        run_loop(&mut link, &mut control, &mut side, 10, &watchdog)
    });
    // Hand the command over once the loop is past its warm-up (the team side's push).
    loop {
        let ticks = team.stats.ticks.load(Ordering::Acquire);
        if ticks > WARM + 50 {
            apply_at.store(ticks, Ordering::Relaxed);
            team.inputs.push(apply).expect("room for a command");
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(1)).await;
    }
    let end = tokio::task::spawn_blocking(move || thread.join())
        .await
        .expect("joined")
        .expect("the loop ran");
    assert!(matches!(end, LoopEnd::RobotEnded), "{end:?}");
    let mut events = Vec::new();
    while let Ok(e) = team.events.pop() {
        events.push(e);
    }
    let last = team.snapshots.read().clone();
    let (at_warm, at_end) = *counts.lock().expect("the counts");
    println!(
        "{} ticks counted: {} allocations on the loop's thread; the command handed over at tick {}; events {events:?}",
        TICKS - WARM,
        at_end - at_warm,
        apply_at.load(Ordering::Relaxed)
    );
    // It did the work counted: the own step at 2 s started, the command applied.
    assert!(
        events
            .iter()
            .any(|e| matches!(e, dyad_decide::LoopEvent::OwnChange { .. })),
        "{events:?}"
    );
    assert!(
        events
            .iter()
            .any(|e| matches!(e, dyad_decide::LoopEvent::Applied { .. })),
        "{events:?}"
    );
    assert_eq!(last.applied, Some(apply.command));
    assert_eq!(beats.load(Ordering::Relaxed), TICKS);
    assert_eq!(at_end - at_warm, 0, "allocations on the tick path");
}

//! The agent's team side: its arm simulated in-process (`PlantLink`, paced at the robot's
//! 1 kHz), its gain commands and states over real zenoh sessions in peer mode on loopback,
//! multicast scouting off, explicit endpoints. Every wait is bounded.

mod support;

use dyad_testkit::within as bounded;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use dyad_agent::{AgentConfig, Envelope};
use dyad_bus::{Session, SubscribeOptions, TypedSubscriber, ZenohSettings, free_local_port};
use dyad_proto::{
    CommandRef, Event, EventKind, GainCommand, Header, Id, Mat6, PartnerConfig, PartnerState, keys,
};
use tokio::sync::watch;

fn init_tracing() {
    dyad_testkit::init_tracing("info");
}

/// One Panda; an announced event far in the future (shown in planned_ramps thanks to a
/// long lead) and an unannounced one (never shown).
const SCENARIO: &str = r#"
name = "agent-test"
duration = 1000.0

[[robots]]
name = "arm"
robot = "panda"
q0 = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
controller = "cartesian"
kp = 500.0

[[events]]
at = 500.0
robot = "arm"
kp = 250.0
duration = 1.0
announced = true

[[events]]
at = 600.0
robot = "arm"
kp = 300.0
announced = false
"#;

fn diag6(k: f64) -> Mat6 {
    let mut m = [[0.0; 6]; 6];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = k;
    }
    m
}

fn command(target: &str, epoch: u64, id: u64, k: f64, stamp: f64, duration: f64) -> GainCommand {
    GainCommand {
        header: Header::new(&Id::new("coordinator").unwrap(), stamp, id),
        target: target.into(),
        command_id: id,
        epoch,
        kp: diag6(k),
        ramp_start: stamp,
        ramp_duration: duration,
        ramp_shape: Default::default(),
        reason: "test".into(),
    }
}

/// The newest state within `wait`.
async fn newest(states: &mut TypedSubscriber<PartnerState>, wait: Duration) -> PartnerState {
    let first = bounded("a partner state", wait, states.recv())
        .await
        .unwrap();
    states.latest().map(|r| r.msg).unwrap_or(first.msg)
}

/// Waits (bounded) for a state satisfying `f`.
async fn until(
    what: &str,
    states: &mut TypedSubscriber<PartnerState>,
    f: impl Fn(&PartnerState) -> bool,
) -> PartnerState {
    bounded(what, Duration::from_secs(10), async {
        loop {
            let s = states.recv().await.unwrap().msg;
            if f(&s) {
                return s;
            }
        }
    })
    .await
}

use dyad_testkit::coordinator_presence;

/// The scenario in a file of its own per test (tests run concurrently).
fn temp_scenario(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dyad-agent-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(format!("agent-test-{tag}.toml"));
    std::fs::write(&path, SCENARIO).unwrap();
    path
}

/// A hub session, an agent of arm "arm" in team `team` / world `world` connected to it
/// (its config adjusted by `tweak`) and a subscription to its states; the agent starts on
/// its in-process arm with [`Rig::start_sim`].
struct Rig {
    hub: Arc<Session>,
    team: Id,
    arm: Id,
    states: TypedSubscriber<PartnerState>,
    stop: watch::Sender<bool>,
    stop_rx: watch::Receiver<bool>,
    config: Option<AgentConfig>,
    scenario: PathBuf,
    agent:
        Option<tokio::task::JoinHandle<Result<dyad_agent::AgentSummary, dyad_agent::AgentError>>>,
}

async fn rig(team: &str, world: &str, tweak: impl FnOnce(&mut AgentConfig)) -> Rig {
    let scenario = temp_scenario(team);
    let port = free_local_port().unwrap();
    let hub = Arc::new(
        dyad_bus::open(&ZenohSettings::listen_on(port))
            .await
            .unwrap(),
    );
    let arm = Id::new("arm").unwrap();
    let mut config = AgentConfig::new("arm", team, &scenario);
    config.world = world.into();
    config.zenoh = ZenohSettings::connect_to(port);
    tweak(&mut config);
    let (stop, stop_rx) = watch::channel(false);
    let team = Id::team(team).unwrap();
    let states = dyad_bus::subscribe_with::<PartnerState>(
        &hub,
        &keys::partner_state(&team, &arm),
        SubscribeOptions::default(),
    )
    .await
    .unwrap();
    Rig {
        hub,
        team,
        arm,
        states,
        stop,
        stop_rx,
        config: Some(config),
        scenario,
        agent: None,
    }
}

impl Rig {
    /// Starts the agent on its arm, simulated in-process for the scenario's 1000 s.
    fn start_sim(&mut self, world: &str) {
        let config = self.config.take().expect("started once");
        assert_eq!(config.world, world);
        let link = support::plant_link::plant_link(&config, 1000.0, Vec::new())
            .expect("the in-process arm")
            .paced();
        self.agent = Some(tokio::spawn(dyad_agent::run_on(
            config,
            link,
            self.stop_rx.clone(),
        )));
    }

    /// Stops the agent (bounded); its summary.
    async fn stop(self) -> dyad_agent::AgentSummary {
        self.stop.send(true).unwrap();
        let agent = self.agent.expect("the agent was started");
        let summary = bounded("the agent to stop", Duration::from_secs(10), agent)
            .await
            .unwrap()
            .unwrap();
        let _ = std::fs::remove_file(&self.scenario);
        summary
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn agent_refuses_bad_gain_commands_and_applies_a_valid_one() {
    init_tracing();
    let mut rig = rig("t2", "w2", |config| {
        config.announce_lead = 1000.0;
        config.command_max_age = 0.5;
        config.envelope = Some(Envelope {
            kp_min: [100.0; 6],
            kp_max: [1500.0; 6],
            off_diagonal_max: 400.0,
            max_rate: Some(1000.0),
            omega_max: None,
            grasp_stiffness_max: None,
        });
    })
    .await;
    let (hub, team, arm) = (rig.hub.clone(), rig.team.clone(), rig.arm.clone());
    let mut events =
        dyad_bus::subscribe_with::<Event>(&hub, &keys::events(&team), SubscribeOptions::default())
            .await
            .unwrap();
    rig.start_sim("w2");

    // Running: states at nominal gains, the announced event planned, the other not.
    let s = until("a state after 1 s", &mut rig.states, |s| {
        s.header.stamp >= 1.0
    })
    .await;
    assert_eq!(s.kp.unwrap()[0][0], 500.0);
    assert_eq!(s.own_kp.unwrap(), diag6(500.0));
    assert_eq!(s.planned_ramps.len(), 1, "{:?}", s.planned_ramps);
    assert_eq!(s.planned_ramps[0].start, 500.0);
    assert_eq!(s.planned_ramps[0].target_kp, diag6(250.0));
    assert!(s.applied_command.is_none());
    assert!(s.apparent_mass.is_some() && s.pose_error.is_some());

    // Its configuration on request.
    let reply: dyad_bus::Received<PartnerConfig> = dyad_bus::get_json(
        &hub,
        &keys::query_partner_config(&team, &arm),
        Duration::from_secs(2),
    )
    .await
    .unwrap();
    assert_eq!(reply.msg.nominal_kp, Some(diag6(500.0)));
    assert_eq!(reply.msg.dof, Some(7));

    let gains = keys::partner_gains(&team, &arm);
    let _coordinator = coordinator_presence(&hub, &team, 10).await;
    let now = s.header.stamp;
    // Malformed: not a gain command.
    hub.put(
        gains.clone(),
        r#"{"header": {"schema": 1}, "target": "arm"}"#,
    )
    .await
    .unwrap();
    // Outside the envelope.
    dyad_bus::put_json(&hub, &gains, &command("arm", 10, 1, 5000.0, now, 10.0))
        .await
        .unwrap();
    // Stale (older than command_max_age).
    dyad_bus::put_json(&hub, &gains, &command("arm", 10, 2, 700.0, 0.0, 0.5))
        .await
        .unwrap();
    // For another partner.
    dyad_bus::put_json(&hub, &gains, &command("other", 10, 3, 700.0, now, 0.5))
        .await
        .unwrap();
    // Faster than max_rate allows: 500 → 1000 in 0.1 s is 5000/s > 1000/s.
    dyad_bus::put_json(&hub, &gains, &command("arm", 10, 4, 1000.0, now, 0.1))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let s = newest(&mut rig.states, Duration::from_secs(2)).await;
    assert_eq!(s.kp.unwrap(), diag6(500.0), "nothing refused was applied");
    assert!(s.applied_command.is_none());

    // A valid one: ramps to the target.
    let now = s.header.stamp;
    dyad_bus::put_json(&hub, &gains, &command("arm", 10, 5, 700.0, now, 0.5))
        .await
        .unwrap();
    let s = until("the gains to reach 700", &mut rig.states, |s| {
        s.kp.is_some_and(|k| (k[0][0] - 700.0).abs() < 1e-9)
    })
    .await;
    assert_eq!(
        s.applied_command,
        Some(CommandRef {
            epoch: 10,
            command_id: 5
        })
    );
    assert_eq!(s.own_kp.unwrap(), diag6(500.0), "own gains stay nominal");

    // Not newer than the one applied: refused, gains stay. Another epoch than the live
    // coordinator's: refused, whatever its command id.
    let now = s.header.stamp;
    dyad_bus::put_json(&hub, &gains, &command("arm", 10, 4, 900.0, now, 1.0))
        .await
        .unwrap();
    dyad_bus::put_json(&hub, &gains, &command("arm", 9, 100, 900.0, now, 1.0))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let s = newest(&mut rig.states, Duration::from_secs(2)).await;
    assert_eq!(s.kp.unwrap(), diag6(700.0));

    let summary = rig.stop().await;
    println!("agent: {summary:?}");
    assert_eq!(summary.commands_applied, 1);
    let r = &summary.rejected;
    assert_eq!(r.get("malformed"), Some(&1), "{r:?}");
    assert_eq!(r.get("out_of_bounds"), Some(&2), "{r:?}");
    assert_eq!(r.get("stale"), Some(&1), "{r:?}");
    assert_eq!(r.get("wrong_target"), Some(&1), "{r:?}");
    assert_eq!(r.get("old_command"), Some(&1), "{r:?}");
    assert_eq!(r.get("no_coordinator"), Some(&1), "{r:?}");
    assert!(summary.cycles > 100, "{summary:?}");

    // Each refusal was announced, and the application too.
    let mut rejected = 0;
    let mut applied = 0;
    while let Some(e) = events.try_recv() {
        match e.msg.kind {
            EventKind::Rejected => {
                rejected += e
                    .msg
                    .data
                    .as_ref()
                    .and_then(|d| d["count"].as_u64())
                    .unwrap_or(1)
            }
            EventKind::CommandApplied => applied += 1,
            _ => {}
        }
    }
    assert_eq!(rejected, 7);
    assert_eq!(applied, 1);
}

/// A command is applied when it arrives and the state saying so goes out at once, not at
/// the agent's next state period: the compensation latency ends there.
#[tokio::test(flavor = "multi_thread")]
async fn an_applied_command_is_published_at_once() {
    init_tracing();
    // One periodic state every 2 s of robot time: at k · 2 s exactly (ticks of 1 ms).
    let mut rig = rig("t3", "w3", |config| {
        config.state_rate = 0.5;
        config.command_max_age = 5.0;
    })
    .await;
    rig.start_sim("w3");

    // A first state tells the agent is running; its arm is paced at 1 kHz, so robot time
    // goes on as the wall clock from it.
    let first = until("a first state", &mut rig.states, |_| true).await;
    let since_first = std::time::Instant::now();
    assert!(first.applied_command.is_none());
    let _coordinator = coordinator_presence(&rig.hub, &rig.team, 1).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    let gains = keys::partner_gains(&rig.team, &rig.arm);
    let now = first.header.stamp + since_first.elapsed().as_secs_f64();
    dyad_bus::put_json(&rig.hub, &gains, &command("arm", 1, 1, 800.0, now, 0.0))
        .await
        .unwrap();
    let s = until("the applied command", &mut rig.states, |s| {
        s.applied_command.is_some()
    })
    .await;
    assert_eq!(
        s.kp.unwrap(),
        diag6(800.0),
        "the state shows the gains applied"
    );
    // Off the periodic grid: sent when the loop applied it.
    let phase = (s.header.stamp / 2.0).fract();
    assert!(
        phase > 1e-6 && phase < 1.0 - 1e-6,
        "published at robot time {}, a periodic state's",
        s.header.stamp
    );
    rig.stop().await;
}

/// No command without a coordinator: before one is seen alive with its status, a command
/// waits and is not applied; one from another epoch is refused once a coordinator is
/// seen; an epoch from the future (the lock-out attack) is refused and the genuine
/// coordinator's next command still applies.
#[tokio::test(flavor = "multi_thread")]
async fn commands_need_the_live_coordinators_epoch() {
    init_tracing();
    let mut rig = rig("t4", "w4", |config| config.command_max_age = 5.0).await;
    rig.start_sim("w4");
    let first = until("a state", &mut rig.states, |s| s.header.stamp > 0.1).await;
    let gains = keys::partner_gains(&rig.team, &rig.arm);
    let now = first.header.stamp;
    // Epoch 1, id 1: "newer than nothing" used to be enough.
    dyad_bus::put_json(&rig.hub, &gains, &command("arm", 1, 1, 800.0, now, 0.0))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let s = newest(&mut rig.states, Duration::from_secs(2)).await;
    assert_eq!(
        s.kp.unwrap(),
        diag6(500.0),
        "nothing applied without a coordinator"
    );
    assert!(s.applied_command.is_none());

    let epoch = dyad_testkit::epoch_now();
    let _coordinator = coordinator_presence(&rig.hub, &rig.team, epoch).await;
    // The held command (epoch 1) is now refused; a future epoch too.
    let s = until("a later state", &mut rig.states, |st| {
        st.rejected.get("no_coordinator") == Some(&1)
    })
    .await;
    assert_eq!(s.kp.unwrap(), diag6(500.0));
    let now = s.header.stamp;
    let future = epoch + 3_600_000;
    dyad_bus::put_json(
        &rig.hub,
        &gains,
        &command("arm", future, 1, 900.0, now, 0.0),
    )
    .await
    .unwrap();
    let s = until("the future epoch refused", &mut rig.states, |st| {
        st.rejected.get("from_future") == Some(&1)
    })
    .await;
    assert_eq!(s.kp.unwrap(), diag6(500.0));
    // The genuine coordinator is not locked out.
    dyad_bus::put_json(
        &rig.hub,
        &gains,
        &command("arm", epoch, 1, 700.0, s.header.stamp, 0.0),
    )
    .await
    .unwrap();
    applied_alone(rig, "the genuine command applied", epoch, 700.0).await;
}

/// Waits for the state that shows command 1 of `epoch` applied (`what`), at K_Px = `k`·I;
/// stops the agent, which applied that one command only.
async fn applied_alone(mut rig: Rig, what: &str, epoch: u64, k: f64) {
    let s = until(what, &mut rig.states, |st| st.applied_command.is_some()).await;
    assert_eq!(s.kp.unwrap(), diag6(k));
    assert_eq!(
        s.applied_command,
        Some(CommandRef {
            epoch,
            command_id: 1
        })
    );
    let summary = rig.stop().await;
    assert_eq!(summary.commands_applied, 1, "{summary:?}");
}

/// A command of the coordinator's epoch that comes before the coordinator is seen (its
/// command overtook its status on the way) waits, unapplied, and applies once the
/// coordinator's liveliness and status are heard — as `ArmAgent::decide` holds it for the
/// offline runner's agents too (`held_commands_wait_for_the_first_tick_and_a_coordinator`,
/// crates/decide).
#[tokio::test(flavor = "multi_thread")]
async fn an_early_command_of_the_live_epoch_waits_for_its_coordinator() {
    init_tracing();
    let mut rig = rig("t5", "w5", |config| config.command_max_age = 5.0).await;
    rig.start_sim("w5");
    let first = until("a state", &mut rig.states, |s| s.header.stamp > 0.1).await;
    let gains = keys::partner_gains(&rig.team, &rig.arm);
    let epoch = dyad_testkit::epoch_now();
    dyad_bus::put_json(
        &rig.hub,
        &gains,
        &command("arm", epoch, 1, 650.0, first.header.stamp, 0.0),
    )
    .await
    .unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let s = newest(&mut rig.states, Duration::from_secs(2)).await;
    assert_eq!(s.kp.unwrap(), diag6(500.0), "held: no coordinator seen");
    assert!(s.applied_command.is_none());
    assert!(s.rejected.is_empty(), "held, not refused: {:?}", s.rejected);
    let _coordinator = coordinator_presence(&rig.hub, &rig.team, epoch).await;
    applied_alone(rig, "the held command applied", epoch, 650.0).await;
}

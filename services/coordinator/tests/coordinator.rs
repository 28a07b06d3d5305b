//! The coordinator daemon on real zenoh sessions (peer mode, loopback, multicast scouting
//! off, explicit endpoints on free ports): the test session is the hub, the coordinator
//! connects to it; two fake robot partners ("left", "right") are published from the test
//! with the real Panda's apparent mass. Every wait is bounded.

use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use dyad_bus::{Session, ZenohSettings, free_local_port, open};
use dyad_coordinator::{CoordinatorConfig, CoordinatorSummary, Policy, run};
use dyad_deviation::{Partner, Team, apparent_mass, robot_world_stiffness};
use dyad_proto::{
    AlarmKind, Event, EventKind, GainCommand, GainEnvelope, HeaderSource, Id, Mat6, PartnerKind,
    PartnerState, PlannedRamp, TeamStatus, keys,
};
use nalgebra::{DMatrix, DVector, Matrix3, Matrix6, Rotation3, Vector3};
use tokio::sync::watch;

const DEADLINE: Duration = Duration::from_secs(60);
const WAIT: Duration = Duration::from_secs(5);

fn init_tracing() {
    dyad_testkit::init_tracing("info");
}

async fn bounded<F: Future>(f: F) -> F::Output {
    dyad_testkit::within("the whole test", DEADLINE, f).await
}

async fn within<F: Future>(what: &str, f: F) -> F::Output {
    dyad_testkit::within(what, WAIT, f).await
}

fn id(s: &str) -> Id {
    Id::new(s).unwrap()
}

fn to_mat6(m: &Matrix6<f64>) -> Mat6 {
    let mut out = [[0.0; 6]; 6];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = m[(i, j)];
        }
    }
    out
}

fn mat6(m: &Mat6) -> Matrix6<f64> {
    Matrix6::from_fn(|i, j| m[i][j])
}

fn to_mat3(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    let mut out = [[0.0; 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = m[(i, j)];
        }
    }
    out
}

/// One fake arm: the real Panda at q = [0, −0.3, 0, −2.2, 0, 2.0, 0.785], based as in
/// docs/reference-scenario.md.
#[derive(Clone)]
struct Arm {
    name: &'static str,
    lambda: Matrix6<f64>,
    rotation: Matrix3<f64>,
    grasp: Vector3<f64>,
}

fn two_pandas() -> (Arm, Arm) {
    let config = dyad_model::RobotConfig::builtin("panda").unwrap();
    let model = config.model().unwrap();
    let mut data = dyad_model::Data::new(&model);
    let q = DVector::from_vec(vec![0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]);
    let v = DVector::zeros(7);
    let terms = model.compute_all_terms(&mut data, &q, &v).unwrap();
    let j = DMatrix::from_column_slice(6, terms.jacobian.ncols(), terms.jacobian.as_slice());
    let l = apparent_mass(&j, &terms.mass_matrix).unwrap();
    let lambda = Matrix6::from_fn(|r, c| l[(r, c)]);
    let p = terms.pose.translation;
    let left = Arm {
        name: "left",
        lambda,
        rotation: Matrix3::identity(),
        grasp: p,
    };
    let rz = *Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI).matrix();
    let right = Arm {
        name: "right",
        lambda,
        rotation: rz,
        grasp: Vector3::new(1.3, 0.0, 0.0) + rz * p,
    };
    (left, right)
}

/// What a fake arm reports.
#[derive(Clone)]
struct Gains {
    own: Matrix6<f64>,
    kp: Matrix6<f64>,
    ramps: Vec<PlannedRamp>,
}

fn nominal() -> Matrix6<f64> {
    Matrix6::identity() * 500.0
}

fn at_nominal() -> Gains {
    Gains {
        own: nominal(),
        kp: nominal(),
        ramps: vec![],
    }
}

fn state(arm: &Arm, g: &Gains, hdr: &mut HeaderSource, stamp: f64) -> PartnerState {
    PartnerState {
        header: hdr.next(stamp),
        kind: PartnerKind::Robot,
        controller: "cartesian_computed_torque".into(),
        base_rotation: to_mat3(&arm.rotation),
        grasp_point: [arm.grasp.x, arm.grasp.y, arm.grasp.z],
        grasp_rotation: to_mat3(&Matrix3::identity()),
        apparent_mass: Some(to_mat6(&arm.lambda)),
        kp: Some(to_mat6(&g.kp)),
        kd: None,
        own_kp: Some(to_mat6(&g.own)),
        nominal_kp: Some(to_mat6(&nominal())),
        stiffness: to_mat6(&robot_world_stiffness(&arm.lambda, &arm.rotation, &g.kp)),
        stiffness_position: None,
        nominal_stiffness_position: None,
        external_wrench: None,
        pose_error: None,
        applied_command: None,
        envelope: Some(GainEnvelope {
            kp_min: [50.0; 6],
            kp_max: [1e6; 6],
            off_diagonal_max: 1e6,
            max_rate: 1e6,
            omega_max: None,
            grasp_stiffness_max: None,
        }),
        planned_ramps: g.ramps.clone(),
        rejected: Default::default(),
        safe_hold: false,
        jacobian: None,
        torque_rate_limit: None,
        torque_rate_used: None,
        tank: None,
    }
}

/// K_team (full form, at the grasp-point centroid) for the two arms' gains.
fn k_team(left: &Arm, kl: &Matrix6<f64>, right: &Arm, kr: &Matrix6<f64>) -> Matrix6<f64> {
    let o = (left.grasp + right.grasp) / 2.0;
    let partners = vec![
        Partner::robot(
            "left",
            left.grasp,
            robot_world_stiffness(&left.lambda, &left.rotation, kl),
        )
        .unwrap(),
        Partner::robot(
            "right",
            right.grasp,
            robot_world_stiffness(&right.lambda, &right.rotation, kr),
        )
        .unwrap(),
    ];
    Team::with_reference_point(partners, o)
        .unwrap()
        .team_stiffness()
}

/// The test's world: a hub session, two fake arms publishing at 50 Hz with stamps on a
/// clock that starts with the test, and their liveliness tokens.
struct World {
    team: Id,
    port: u16,
    session: Session,
    left: Arm,
    right: Arm,
    gains: Arc<Mutex<(Gains, Gains)>>,
    start: Instant,
    tokens: Vec<Option<dyad_bus::LivelinessToken>>,
    publisher: tokio::task::JoinHandle<()>,
}

impl World {
    async fn new(team: &str) -> World {
        init_tracing();
        let port = free_local_port().unwrap();
        let session = open(&ZenohSettings::listen_on(port)).await.unwrap();
        let team = id(team);
        let (left, right) = two_pandas();
        let gains = Arc::new(Mutex::new((at_nominal(), at_nominal())));
        let start = Instant::now();
        let tokens = vec![
            Some(
                dyad_bus::declare_alive(&session, &team, &id("left"))
                    .await
                    .unwrap(),
            ),
            Some(
                dyad_bus::declare_alive(&session, &team, &id("right"))
                    .await
                    .unwrap(),
            ),
        ];
        let publisher = {
            let (session, team, left, right, gains) = (
                session.clone(),
                team.clone(),
                left.clone(),
                right.clone(),
                gains.clone(),
            );
            tokio::spawn(async move {
                let mut hl = HeaderSource::new(id("left"));
                let mut hr = HeaderSource::new(id("right"));
                loop {
                    let stamp = start.elapsed().as_secs_f64();
                    let (gl, gr) = gains.lock().unwrap().clone();
                    for (arm, g, h) in [(&left, &gl, &mut hl), (&right, &gr, &mut hr)] {
                        let msg = state(arm, g, h, stamp);
                        let key = keys::partner_state(&team, &id(arm.name));
                        dyad_bus::put_json(&session, &key, &msg).await.unwrap();
                    }
                    tokio::time::sleep(Duration::from_millis(20)).await;
                }
            })
        };
        World {
            team,
            port,
            session,
            left,
            right,
            gains,
            start,
            tokens,
            publisher,
        }
    }

    fn now(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    fn set(&self, f: impl FnOnce(&mut Gains, &mut Gains)) {
        let mut g = self.gains.lock().unwrap();
        let (l, r) = &mut *g;
        f(l, r);
    }

    fn coordinator(
        &self,
    ) -> (
        watch::Sender<bool>,
        tokio::task::JoinHandle<Result<CoordinatorSummary, dyad_coordinator::CoordinatorError>>,
    ) {
        let config = CoordinatorConfig {
            zenoh: ZenohSettings {
                listen: vec![],
                ..ZenohSettings::connect_to(self.port)
            },
            grace: 0.3,
            status_rate: 20.0,
            policy: Policy {
                // The fake arms publish at 50 Hz on a wall-clock stamp.
                stale_after: 0.5,
                ..Policy::default()
            },
            ..CoordinatorConfig::new(self.team.to_string())
        };
        let (tx, rx) = watch::channel(false);
        (tx, tokio::spawn(run(config, rx)))
    }

    async fn subscribe_right_gains(&self) -> dyad_bus::TypedSubscriber<GainCommand> {
        dyad_bus::subscribe(
            &self.session,
            &keys::partner_gains(&self.team, &id("right")),
            Arc::new(dyad_bus::RejectCounters::new()),
        )
        .await
        .unwrap()
    }

    async fn subscribe_events(&self) -> dyad_bus::TypedSubscriber<Event> {
        dyad_bus::subscribe(
            &self.session,
            &keys::events(&self.team),
            Arc::new(dyad_bus::RejectCounters::new()),
        )
        .await
        .unwrap()
    }

    async fn subscribe_status(&self) -> dyad_bus::TypedSubscriber<TeamStatus> {
        dyad_bus::subscribe(
            &self.session,
            &keys::team_status(&self.team),
            Arc::new(dyad_bus::RejectCounters::new()),
        )
        .await
        .unwrap()
    }
}

impl Drop for World {
    fn drop(&mut self) {
        self.publisher.abort();
    }
}

/// Waits for a status in which both arms are alive and fresh and planning has had time
/// to start (the grace period is 0.3 s).
async fn wait_team_seen(status: &mut dyad_bus::TypedSubscriber<TeamStatus>) -> TeamStatus {
    within("a status with both partners alive", async {
        loop {
            let s = status.recv().await.unwrap().msg;
            if s.partners.len() == 2 && s.partners.iter().all(|p| p.alive && !p.stale) {
                return s;
            }
        }
    })
    .await
}

async fn next_command(
    gains: &mut dyad_bus::TypedSubscriber<GainCommand>,
    what: &str,
) -> GainCommand {
    within(what, gains.recv()).await.unwrap().msg
}

fn assert_team_kept(w: &World, kl: &Matrix6<f64>, kr: &Matrix6<f64>) {
    let before = k_team(&w.left, &nominal(), &w.right, &nominal());
    let after = k_team(&w.left, kl, &w.right, kr);
    let rel = (after - before).norm() / before.norm();
    assert!(rel < 1e-6, "K_team changed by {rel:e} (relative)");
}

#[tokio::test(flavor = "multi_thread")]
async fn weakening_recovery_and_announced_ramp_are_compensated() {
    bounded(async {
        let w = World::new("coord-weaken").await;
        let mut gains = w.subscribe_right_gains().await;
        let mut status = w.subscribe_status().await;
        let (stop, task) = w.coordinator();
        let s = wait_team_seen(&mut status).await;
        assert!(!s.compensation.active);
        // Past the grace period with everyone at nominal: nothing to command.
        tokio::time::sleep(Duration::from_millis(500)).await;
        assert!(gains.try_recv().is_none(), "no command at nominal strength");

        // Unannounced drop of left to 250·I.
        w.set(|l, _| {
            l.own = Matrix6::identity() * 250.0;
            l.kp = l.own;
        });
        let cmd = next_command(&mut gains, "the compensating command").await;
        assert_eq!(cmd.target, "right");
        assert_eq!(cmd.ramp_duration, 0.0);
        assert!((cmd.ramp_start - w.now()).abs() < 0.5, "ramp starts now");
        let kr = mat6(&cmd.kp);
        assert!(kr.trace() > 6.0 * 500.0, "right stiffens");
        assert_team_kept(&w, &(Matrix6::identity() * 250.0), &kr);
        let first_id = cmd.command_id;
        w.set(|_, r| r.kp = kr);
        // The states keep coming, unchanged: no flood of commands.
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(gains.try_recv().is_none(), "one command per change");
        let s = within("a status with compensation active", async {
            loop {
                let s = status.recv().await.unwrap().msg;
                if s.compensation.active {
                    return s;
                }
            }
        })
        .await;
        assert_eq!(s.compensation.weakened, vec!["left".to_string()]);
        assert_eq!(s.compensation.compensators, vec!["right".to_string()]);
        let predicted = nalgebra::Vector6::from_column_slice(&s.predicted_deviation);
        assert!(predicted.fixed_rows::<3>(0).norm() > 0.0);

        // Recovery: right goes back to 500·I.
        w.set(|l, _| {
            l.own = nominal();
            l.kp = nominal();
        });
        let cmd = next_command(&mut gains, "the relaxing command").await;
        assert!(cmd.command_id > first_id);
        assert!(
            (mat6(&cmd.kp) - nominal()).norm() < 1e-9,
            "right relaxes to 500·I"
        );
        w.set(|_, r| r.kp = nominal());

        // An announced ramp: the compensation has the same start and duration.
        let start = w.now() + 1.0;
        w.set(|l, _| {
            l.ramps = vec![PlannedRamp {
                start,
                duration: 0.5,
                target_kp: to_mat6(&(Matrix6::identity() * 250.0)),
                reason: "test: left derates".into(),
            }]
        });
        let cmd = next_command(&mut gains, "the command for the announced ramp").await;
        assert_eq!(cmd.ramp_start, start);
        assert_eq!(cmd.ramp_duration, 0.5);
        assert_team_kept(&w, &(Matrix6::identity() * 250.0), &mat6(&cmd.kp));

        stop.send(true).unwrap();
        let summary = within("the coordinator to stop", task)
            .await
            .unwrap()
            .unwrap();
        // Compensate, relax, and for the announced ramp two: the right arm's share and
        // the left arm's own target (a weakened robot is commanded its own gains).
        assert_eq!(summary.commands_sent, 4);
        assert!(summary.rejected.is_empty(), "{:?}", summary.rejected);
    })
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn a_lost_partner_raises_an_alarm_within_200_ms() {
    bounded(async {
        let mut w = World::new("coord-lost").await;
        let mut events = w.subscribe_events().await;
        let mut status = w.subscribe_status().await;
        let (stop, task) = w.coordinator();
        wait_team_seen(&mut status).await;
        while events.try_recv().is_some() {}
        let t0 = Instant::now();
        w.tokens[0] = None; // left's token vanishes
        let alarm = within("the partner_lost alarm", async {
            loop {
                let e = events.recv().await.unwrap().msg;
                if e.kind == EventKind::Alarm && e.partner.as_deref() == Some("left") {
                    return e;
                }
            }
        })
        .await;
        let latency = t0.elapsed();
        assert!(
            latency < Duration::from_millis(200),
            "alarm after {latency:?}"
        );
        assert!(alarm.message.contains("left"));
        let s = within("a status carrying the alarm", async {
            loop {
                let s = status.recv().await.unwrap().msg;
                if s.alarms.iter().any(|a| a.kind == AlarmKind::PartnerLost) {
                    return s;
                }
            }
        })
        .await;
        let left = s.partners.iter().find(|p| p.id == "left").unwrap();
        assert!(!left.alive && left.stale);
        stop.send(true).unwrap();
        let summary = within("the coordinator to stop", task)
            .await
            .unwrap()
            .unwrap();
        assert!(summary.alarms >= 1);
    })
    .await;
}

#[tokio::test(flavor = "multi_thread")]
async fn a_restarted_coordinator_does_not_jolt_the_gains() {
    bounded(async {
        let w = World::new("coord-restart").await;
        let mut gains = w.subscribe_right_gains().await;
        let mut status = w.subscribe_status().await;
        let (stop, task) = w.coordinator();
        wait_team_seen(&mut status).await;
        tokio::time::sleep(Duration::from_millis(400)).await;
        w.set(|l, _| {
            l.own = Matrix6::identity() * 250.0;
            l.kp = l.own;
        });
        let cmd = next_command(&mut gains, "the first coordinator's command").await;
        let first_epoch = cmd.epoch;
        let kr = mat6(&cmd.kp);
        w.set(|_, r| r.kp = kr);
        stop.send(true).unwrap();
        within("the first coordinator to stop", task)
            .await
            .unwrap()
            .unwrap();
        tokio::time::sleep(Duration::from_millis(200)).await;

        // A new coordinator (new session, new epoch) sees the compensated gains.
        let (stop, task) = w.coordinator();
        tokio::time::sleep(Duration::from_millis(1500)).await;
        let status: TeamStatus = dyad_bus::get_json(
            &w.session,
            &keys::query_team(&w.team),
            Duration::from_secs(2),
        )
        .await
        .unwrap()
        .msg;
        assert!(status.epoch > first_epoch, "a new epoch");
        assert_eq!(status.compensation.weakened, vec!["left".to_string()]);
        assert!(status.compensation.active);
        while let Some(c) = gains.try_recv() {
            let change = (mat6(&c.msg.kp) - kr).norm() / kr.norm();
            assert!(
                change < 1e-3,
                "the restarted coordinator changed right's gains by {change:e}"
            );
        }
        stop.send(true).unwrap();
        let summary = within("the second coordinator to stop", task)
            .await
            .unwrap()
            .unwrap();
        assert_eq!(summary.commands_sent, 0, "nothing to send after a restart");
        assert!(summary.epoch > first_epoch);
    })
    .await;
}

//! Trust on the bus and floods, over real processes: `dyad demo` in its secure mode with
//! credentials this test made (`dyad_certs::init`), and this test's own sessions as a
//! stranger, as members presenting their certificates, and as the observer. Real time,
//! so that latencies are wall-clock ones.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use dyad_bus::{Session, ZenohSettings};
use dyad_proto::keys::{self, Id};
use dyad_proto::messages::{Event, EventKind, GainCommand, PartnerState, TeamStatus};
use dyad_proto::validate::RejectCounters;
use dyad_testkit::mutate::Mutator;
use serde_json::Value;

mod flood;
mod mutations;
mod observers;
mod strangers;

/// The reference scenario, long enough for the attacks: `duration` s, the left arm
/// weakens 2 s before the end.
fn long_scenario(dir: &Path, duration: f64) -> PathBuf {
    let base = std::fs::read_to_string(format!(
        "{}/config/scenarios/two-pandas.toml",
        env!("CARGO_MANIFEST_DIR")
    ))
    .expect("the reference scenario");
    let text = base
        .replace("duration = 4.0 ", &format!("duration = {duration:.1} "))
        .replace("at = 2.0 ", &format!("at = {:.1} ", duration - 2.0));
    assert!(text.contains(&format!("duration = {duration:.1}")));
    let path = dir.join("scenario.toml");
    std::fs::write(&path, text).expect("write the scenario");
    path
}

/// A directory for this test, its credentials for team two-pandas (world dyad, left and
/// right), the long scenario, and the hub's port.
struct Setup {
    dir: PathBuf,
    certs: PathBuf,
    scenario: PathBuf,
    port: u16,
    /// Every service a client of a router (`dyad demo --router`) instead of a peer.
    router: bool,
    /// Held for the test's life: one real-time demo at a time. Two beside each other on
    /// two cores (the flood's with another) starved the agents: in a CI run the simulator
    /// stepped 8849 of 12 000 ticks with a repeated torque, and the load moved 175 µm.
    _alone: std::sync::MutexGuard<'static, ()>,
}

static ONE_DEMO: std::sync::Mutex<()> = std::sync::Mutex::new(());

impl Setup {
    fn new(tag: &str) -> Setup {
        Setup::lasting(tag, 12.0)
    }

    /// A setup whose scenario lasts `duration` s (the weakening 2 s before its end).
    fn lasting(tag: &str, duration: f64) -> Setup {
        // A test that failed still let the next one run alone.
        let alone = ONE_DEMO.lock().unwrap_or_else(|e| e.into_inner());
        let dir = std::env::temp_dir().join(format!("dyad-sec-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("temp dir");
        let certs = dir.join("certs");
        dyad_certs::init(&certs, &dyad_certs::InitOptions::default()).expect("credentials");
        Setup {
            scenario: long_scenario(&dir, duration),
            certs,
            port: dyad_bus::free_local_port().expect("a free port"),
            dir,
            router: false,
            _alone: alone,
        }
    }

    /// The same, with every service a client of a Zenoh router that enforces the access
    /// control.
    fn through_router(mut self) -> Setup {
        self.router = true;
        self
    }

    /// `dyad demo` of the long scenario with our credentials, in real time, JSON out.
    fn demo(&self) -> std::process::Child {
        Command::new(env!("CARGO_BIN_EXE_dyad"))
            .args(["demo", "--json", "--no-trace", "--port"])
            .arg(self.port.to_string())
            .arg("--scenario")
            .arg(&self.scenario)
            .arg("--certs")
            .arg(&self.certs)
            .args(self.router.then_some("--router"))
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("dyad demo starts")
    }

    /// A session on the demo's hub presenting `identity`'s certificate, once it is linked
    /// to the right arm's agent (peers do not forward for one another: a put before the
    /// link would reach nobody).
    async fn member(&self, identity: &str) -> Session {
        let settings = if self.router {
            ZenohSettings::client_of("127.0.0.1", self.port)
        } else {
            ZenohSettings::connect_to(self.port)
        }
        .with_tls(&self.certs, Some(identity.to_string()));
        // A member speaking as a team service links as one (low_latency): on the normal
        // transport its own queue dropped most of a flood before it left (245 refusals
        // counted of 23 994 sent, none over budget).
        let settings = ZenohSettings {
            low_latency: identity != "observer",
            ..settings
        };
        let session = dyad_bus::open(&settings)
            .await
            .unwrap_or_else(|e| panic!("a session as {identity}: {e}"));
        let probe = dyad_bus::JsonPublisher::<GainCommand>::declare(
            &session,
            keys::partner_gains(&team(), &id("right")),
        )
        .await
        .expect("publisher");
        assert!(
            probe
                .wait_for_subscribers(Duration::from_secs(20))
                .await
                .expect("matching status"),
            "{identity} never linked to the right arm"
        );
        session
    }
}

impl Drop for Setup {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn team() -> Id {
    Id::team("two-pandas").expect("team")
}

fn id(s: &str) -> Id {
    Id::new(s).expect("id")
}

/// The weakening at 10 s was compensated: the load is back within 5 µm of where it was
/// (phase deviations), and on the way it moved at most 5 % of the ≈ 1.9 mm it moves
/// uncompensated (in real time a compensating step may land a control tick after the
/// partner's: ≈ 9.5 µm, seen in 2 of 7 runs; 0.0034 µm otherwise).
fn compensated(r: &Value, moved: f64) {
    let deviation = |k: usize| -> [f64; 3] {
        std::array::from_fn(|i| r["phases"][k]["deviation"][i].as_f64().unwrap_or(f64::NAN))
    };
    let (before, after) = (deviation(1), deviation(2));
    let back = (0..3)
        .map(|i| (before[i] - after[i]).powi(2))
        .sum::<f64>()
        .sqrt();
    // Within the few micrometres the plan's binding bound (the right arm's ω_max) costs.
    assert!(back < 5e-6, "the load ended {back:e} m from where it was");
    assert!(
        moved < 0.05 * 1.9e-3,
        "the weakening moved the load {moved:e} m"
    );
}

/// What a test watches through the observer's session.
struct Watch {
    states: dyad_bus::TypedSubscriber<PartnerState>,
    status: dyad_bus::TypedSubscriber<TeamStatus>,
    events: dyad_bus::TypedSubscriber<Event>,
}

async fn watch(observer: &Session) -> Watch {
    let counters = std::sync::Arc::new(RejectCounters::new());
    let t = team();
    Watch {
        states: dyad_bus::subscribe(observer, &keys::all_partner_states(&t), counters.clone())
            .await
            .expect("subscribe"),
        status: dyad_bus::subscribe(observer, &keys::team_status(&t), counters.clone())
            .await
            .expect("subscribe"),
        events: dyad_bus::subscribe(observer, &keys::events(&t), counters)
            .await
            .expect("subscribe"),
    }
}

/// The demo's report once it exits.
fn report(child: std::process::Child) -> Value {
    let out = child.wait_with_output().expect("the demo ends");
    assert!(out.status.success(), "the demo failed");
    serde_json::from_slice(&out.stdout).expect("the demo prints JSON")
}

/// Waits for the first team status (the coordinator's epoch) and for the right arm's
/// states, as the observer sees them.
async fn running(
    states: &mut dyad_bus::TypedSubscriber<PartnerState>,
    status: &mut dyad_bus::TypedSubscriber<TeamStatus>,
) -> (u64, PartnerState, PartnerState) {
    let epoch = dyad_testkit::within("a team status", Duration::from_secs(30), status.recv())
        .await
        .expect("status")
        .msg
        .epoch;
    let (mut left, mut right) = (None, None);
    dyad_testkit::within("states of both arms", Duration::from_secs(30), async {
        while left.is_none() || right.is_none() {
            let s = states.recv().await.expect("states").msg;
            if s.header.stamp > 0.5 {
                match s.header.sender.as_str() {
                    "left" => left = Some(s),
                    "right" => right = Some(s),
                    _ => {}
                }
            }
        }
    })
    .await;
    (epoch, right.expect("right"), left.expect("left"))
}

/// The observer's session (as [`Setup::member`]) and its watch, once the team runs: the
/// coordinator's epoch and fresh states of the right and the left arm ([`running`]).
async fn observing(setup: &Setup) -> (Session, Watch, u64, PartnerState, PartnerState) {
    let observer = setup.member("observer").await;
    let mut w = watch(&observer).await;
    let (epoch, right, left) = running(&mut w.states, &mut w.status).await;
    (observer, w, epoch, right, left)
}

/// How late each state of `sender` arrives, relative to the earliest one: arrival (wall,
/// s since `t0`) minus its stamp (sim time, real time), minus the smallest such offset
/// seen. Collected for `span`.
async fn delays(
    states: &mut dyad_bus::TypedSubscriber<PartnerState>,
    sender: &str,
    t0: Instant,
    span: Duration,
    applied: &mut Vec<dyad_proto::messages::CommandRef>,
) -> Vec<f64> {
    let end = Instant::now() + span;
    let mut offsets = Vec::new();
    while Instant::now() < end {
        if let Ok(Some(r)) = tokio::time::timeout(Duration::from_millis(50), states.recv()).await
            && r.msg.header.sender == sender
        {
            offsets.push(r.arrived.duration_since(t0).as_secs_f64() - r.msg.header.stamp);
            applied.extend(r.msg.applied_command);
        }
    }
    offsets
}

fn p99(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() as f64 * 0.99) as usize).min(v.len() - 1)]
}

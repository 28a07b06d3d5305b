//! Real zenoh sessions on loopback: peer mode, multicast scouting off, explicit
//! endpoints (one session listens on a free port, the other connects). Every test runs
//! under a deadline so a failure cannot hang the suite.

use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use dyad_bus::*;
use dyad_proto::{
    GainCommand, Header, Id, PartnerConfig, PartnerKind, PartnerState, PredictionModel, TeamStatus,
    check_fresh, encode, keys,
};
use zenoh::bytes::Encoding;

const DEADLINE: Duration = Duration::from_secs(30);
/// Longest wait for one message that should arrive.
const WAIT: Duration = Duration::from_secs(5);

fn init_tracing() {
    dyad_testkit::init_tracing("warn");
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

/// Two sessions: `a` listens on a free loopback port, `b` connects to it (and does not
/// listen). Returns once they see each other.
async fn pair() -> (Session, Session) {
    init_tracing();
    let port = free_local_port().unwrap();
    let a = open(&ZenohSettings::listen_on(port)).await.unwrap();
    let b = open(&ZenohSettings {
        listen: vec![],
        ..ZenohSettings::connect_to(port)
    })
    .await
    .unwrap();
    within("the sessions to connect", async {
        loop {
            if b.info().peers_zid().await.count() > 0 && a.info().peers_zid().await.count() > 0 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await;
    (a, b)
}

fn diag6(k: f64) -> [[f64; 6]; 6] {
    let mut m = [[0.0; 6]; 6];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = k;
    }
    m
}

fn eye3() -> [[f64; 3]; 3] {
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
}

fn state(sender: &str, seq: u64) -> PartnerState {
    let lambda = [
        [3.2, 0.1, -0.2, 0.0, 0.05, 0.01],
        [0.1, 2.9, 0.15, -0.04, 0.0, 0.02],
        [-0.2, 0.15, 4.1, 0.01, -0.03, 0.0],
        [0.0, -0.04, 0.01, 0.05, 0.0, 0.0],
        [0.05, 0.0, -0.03, 0.0, 0.06, 0.0],
        [0.01, 0.02, 0.0, 0.0, 0.0, 0.03],
    ];
    let mut stiffness = lambda;
    for row in stiffness.iter_mut() {
        for x in row.iter_mut() {
            *x *= 500.0;
        }
    }
    PartnerState {
        header: Header::new(&id(sender), 1.0 + seq as f64 * 0.01, seq),
        kind: PartnerKind::Robot,
        controller: "cartesian_computed_torque".into(),
        base_rotation: eye3(),
        grasp_point: [0.47, 0.0, 0.59],
        grasp_rotation: [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
        apparent_mass: Some(lambda),
        kp: Some(diag6(500.0)),
        kd: Some(diag6(44.72)),
        own_kp: Some(diag6(500.0)),
        nominal_kp: Some(diag6(500.0)),
        stiffness,
        stiffness_position: None,
        nominal_stiffness_position: None,
        external_wrench: Some([0.1, -0.05, -9.78, 0.02, 0.3, 0.0]),
        pose_error: Some([1e-4, 0.0, 6.1e-3, 0.0, -1.2e-3, 0.0]),
        applied_command: None,
        envelope: None,
        planned_ramps: vec![],
        rejected: Default::default(),
        safe_hold: false,
        jacobian: None,
        torque_rate_limit: None,
        torque_rate_used: None,
        tank: None,
    }
}

fn team_status(team_seq: u64) -> TeamStatus {
    TeamStatus {
        header: Header::new(&id("coordinator"), 2.0, team_seq),
        epoch: 42,
        model: PredictionModel::Full,
        reference_point: [0.65, 0.0, 0.54],
        reference_wrench: [0.0, 0.0, -19.62, 0.0, 0.0, 0.0],
        partners: vec![],
        team_stiffness: diag6(1000.0),
        predicted_deviation: [0.0, 0.0, -0.0196, 0.0, 0.0, 0.0],
        polytope: None,
        compensation: dyad_proto::CompensationStatus::default(),
        alarms: vec![],
        rejected: Default::default(),
    }
}

fn config(sender: &str) -> PartnerConfig {
    PartnerConfig {
        header: Header::new(&id(sender), 0.0, 0),
        kind: PartnerKind::Robot,
        controller: "cartesian_computed_torque".into(),
        dof: Some(7),
        base_position: Some([0.0; 3]),
        base_rotation: eye3(),
        state_rate: 100.0,
        nominal_kp: Some(diag6(500.0)),
        envelope: None,
        compensates: true,
        weight: 1.0,
    }
}

async fn put_raw(session: &Session, key: &str, bytes: Vec<u8>) {
    session
        .put(key, bytes)
        .encoding(Encoding::APPLICATION_JSON)
        .await
        .unwrap();
}

/// A PartnerState published by one session is received, decoded and validated by the
/// other, with the key it came on; closing the receiving session ends the stream.
#[tokio::test(flavor = "multi_thread")]
async fn partner_state_crosses_the_bus() {
    bounded(async {
        let (a, b) = pair().await;
        let team = id("lab");
        let counters = Arc::new(RejectCounters::new());
        let mut sub = subscribe::<PartnerState>(&a, &keys::all_partner_states(&team), counters)
            .await
            .unwrap();
        let key = keys::partner_state(&team, &id("left"));
        let publisher = JsonPublisher::<PartnerState>::declare(&b, key.clone())
            .await
            .unwrap();
        assert!(
            publisher.wait_for_subscribers(WAIT).await.unwrap(),
            "no subscriber matched"
        );
        for seq in 0..3 {
            publisher.put(&state("left", seq)).await.unwrap();
        }
        for seq in 0..3 {
            let got = within("a state", sub.recv()).await.unwrap();
            assert_eq!(got.key, key);
            assert_eq!(got.msg, state("left", seq));
        }
        // One-shot put_json works too.
        put_json(&b, &key, &state("left", 3)).await.unwrap();
        let got = within("a put_json state", sub.recv()).await.unwrap();
        assert_eq!(got.msg.header.seq, 3);
        assert_eq!(sub.counters().total(), 0);
        assert_eq!(sub.dropped(), 0);
        a.close().await.unwrap();
        assert!(
            within("the stream to end", sub.recv()).await.is_none(),
            "closing the session closes the subscription"
        );
        b.close().await.unwrap();
    })
    .await;
}

/// Malformed, NaN-ish (1e999), other-schema and misaddressed payloads are refused,
/// counted per reason, and never delivered; the valid message after them is.
#[tokio::test(flavor = "multi_thread")]
async fn invalid_payloads_are_counted_and_not_delivered() {
    bounded(async {
        let (a, b) = pair().await;
        let team = id("lab");
        let counters = Arc::new(RejectCounters::new());
        let mut sub =
            subscribe::<PartnerState>(&a, &keys::all_partner_states(&team), counters.clone())
                .await
                .unwrap();
        let key = keys::partner_state(&team, &id("left"));
        // Wait until b sees a's subscriber, using a throwaway publisher.
        let probe = JsonPublisher::<PartnerState>::declare(&b, key.clone())
            .await
            .unwrap();
        assert!(probe.wait_for_subscribers(WAIT).await.unwrap());

        let valid = String::from_utf8(encode(&state("left", 0))).unwrap();
        assert!(valid.contains("\"stamp\":1.0"), "{valid}");
        put_raw(&b, &key, b"{ this is not json".to_vec()).await;
        put_raw(
            &b,
            &key,
            valid.replace("\"stamp\":1.0", "\"stamp\":1e999").into(),
        )
        .await;
        put_raw(
            &b,
            &key,
            valid.replace("\"schema\":1", "\"schema\":7").into(),
        )
        .await;
        put_raw(&b, &key, valid.replace("500.0", "-500.0").into()).await;
        // Valid on its own, but "right" speaking on left's key.
        put_raw(&b, &key, encode(&state("right", 0))).await;
        put_raw(&b, &key, encode(&state("left", 9))).await;

        let got = within("the valid state", sub.recv()).await.unwrap();
        assert_eq!(
            got.msg,
            state("left", 9),
            "the first delivered is the valid one"
        );
        assert!(sub.try_recv().is_none(), "nothing invalid was delivered");
        assert_eq!(counters.get(RejectReason::Malformed), 1);
        assert_eq!(counters.get(RejectReason::NonFinite), 1);
        assert_eq!(counters.get(RejectReason::Schema), 1);
        assert_eq!(counters.get(RejectReason::NotPositive), 1);
        assert_eq!(counters.get(RejectReason::WrongSender), 1);
        assert_eq!(counters.total(), 5);
        let snap = counters.snapshot();
        assert_eq!(snap.get("non_finite"), Some(&1));

        // Outgoing messages are validated too: an invalid one never leaves.
        let mut bad = state("left", 10);
        bad.stiffness[0][0] = f64::NAN;
        match put_json(&b, &key, &bad).await {
            Err(BusError::Invalid { rejection, .. }) => {
                assert_eq!(rejection.reason, RejectReason::NonFinite)
            }
            other => panic!("expected Invalid, got {other:?}"),
        }
        match probe.put(&bad).await {
            Err(BusError::Invalid { .. }) => {}
            other => panic!("expected Invalid, got {other:?}"),
        }
        a.close().await.unwrap();
        b.close().await.unwrap();
    })
    .await;
}

/// A callback subscription with an extra check (freshness against the receiver's clock):
/// a stale command is counted as `stale`, a command for another agent as `wrong_sender`
/// (its target disagrees with the key), and only the good one reaches the callback.
#[tokio::test(flavor = "multi_thread")]
async fn callback_subscription_with_a_freshness_check() {
    bounded(async {
        let (a, b) = pair().await;
        let team = id("lab");
        let me = id("right");
        let now = 10.0;
        let options = SubscribeOptions::<GainCommand>::default()
            .check(move |_key, cmd| check_fresh(cmd.header.stamp, now, 0.5));
        let got = Arc::new(Mutex::new(Vec::new()));
        let sink = got.clone();
        let sub = subscribe_callback(&a, &keys::partner_gains(&team, &me), options, move |r| {
            sink.lock().unwrap().push(r.msg)
        })
        .await
        .unwrap();
        let key = keys::partner_gains(&team, &me);
        let publisher = JsonPublisher::<GainCommand>::declare(&b, key.clone())
            .await
            .unwrap();
        assert!(publisher.wait_for_subscribers(WAIT).await.unwrap());
        let cmd = |stamp: f64, target: &str, command_id: u64| GainCommand {
            header: Header::new(&id("coordinator"), stamp, command_id),
            target: target.into(),
            command_id,
            epoch: 1,
            kp: diag6(750.0),
            ramp_start: stamp,
            ramp_duration: 0.5,
            ramp_shape: Default::default(),
            reason: "test".into(),
        };
        publisher.put(&cmd(2.0, "right", 1)).await.unwrap(); // stale
        put_raw(&b, &key, encode(&cmd(9.9, "left", 2))).await; // for another agent
        publisher.put(&cmd(9.9, "right", 3)).await.unwrap(); // good
        within("the good command", async {
            while got.lock().unwrap().is_empty() {
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
        })
        .await;
        // Give any wrongly accepted message time to arrive too.
        tokio::time::sleep(Duration::from_millis(100)).await;
        let got = got.lock().unwrap().clone();
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].command_id, 3);
        assert_eq!(sub.counters().get(RejectReason::Stale), 1);
        assert_eq!(sub.counters().get(RejectReason::WrongSender), 1);
        a.close().await.unwrap();
        b.close().await.unwrap();
    })
    .await;
}

/// Liveliness: a token declared before the watch is reported (history), a new token
/// appears, a dropped token disappears, and a token disappears when its session closes.
#[tokio::test(flavor = "multi_thread")]
async fn liveliness_tokens_come_and_go() {
    bounded(async {
        let (a, b) = pair().await;
        let team = id("lab");
        let early = declare_alive(&b, &team, &id("early")).await.unwrap();
        // Let the early token's declaration reach a before the watch starts.
        tokio::time::sleep(Duration::from_millis(200)).await;
        let mut watch = watch_alive(&a, &team).await.unwrap();
        assert_eq!(
            within("history", watch.recv()).await,
            Some(Liveness::Alive(id("early")))
        );

        let left = declare_alive(&b, &team, &id("left")).await.unwrap();
        assert_eq!(
            within("left alive", watch.recv()).await,
            Some(Liveness::Alive(id("left")))
        );
        drop(left);
        assert_eq!(
            within("left gone on drop", watch.recv()).await,
            Some(Liveness::Gone(id("left")))
        );

        // Another team's tokens are not reported.
        let _other = declare_alive(&b, &id("other"), &id("x")).await.unwrap();

        let _right = declare_alive(&b, &team, &id("right")).await.unwrap();
        assert_eq!(
            within("right alive", watch.recv()).await,
            Some(Liveness::Alive(id("right")))
        );
        b.close().await.unwrap();
        let mut gone = Vec::new();
        for _ in 0..2 {
            gone.push(within("tokens gone on close", watch.recv()).await);
        }
        gone.sort_by_key(|c| format!("{c:?}"));
        assert_eq!(
            gone,
            vec![
                Some(Liveness::Gone(id("early"))),
                Some(Liveness::Gone(id("right")))
            ]
        );
        assert!(watch.try_recv().is_none());
        drop(early);
        a.close().await.unwrap();
    })
    .await;
}

/// A queryable answers a get with a validated JSON message; an error reply, a missing
/// queryable and a wildcard get over several queryables behave as documented.
#[tokio::test(flavor = "multi_thread")]
async fn queryables_answer_gets() {
    bounded(async {
        let (a, b) = pair().await;
        let team = id("lab");
        let status = Arc::new(Mutex::new(team_status(5)));
        let shared = status.clone();
        let _team_q = serve_json(&a, &keys::query_team(&team), move |_key| {
            Ok(shared.lock().unwrap().clone())
        })
        .await
        .unwrap();
        let _left_q = serve_json(
            &a,
            &keys::query_partner_config(&team, &id("left")),
            |_key| Ok(config("left")),
        )
        .await
        .unwrap();
        let _right_q = serve_json(
            &b,
            &keys::query_partner_config(&team, &id("right")),
            |_key| Ok(config("right")),
        )
        .await
        .unwrap();
        let _broken_q = serve_json::<PartnerConfig>(
            &a,
            &keys::query_partner_config(&team, &id("broken")),
            |_key| Err("not configured yet".into()),
        )
        .await
        .unwrap();
        // Declarations travel asynchronously: retry the first get until it lands.
        let got = within("the team status", async {
            loop {
                match get_json::<TeamStatus>(&b, &keys::query_team(&team), Duration::from_secs(1))
                    .await
                {
                    Ok(r) => break r,
                    Err(BusError::NoReply { .. }) => continue,
                    Err(e) => panic!("{e}"),
                }
            }
        })
        .await;
        assert_eq!(got.key, keys::query_team(&team));
        assert_eq!(got.msg, team_status(5));
        // The closure is evaluated per query.
        *status.lock().unwrap() = team_status(6);
        let got = get_json::<TeamStatus>(&b, &keys::query_team(&team), WAIT)
            .await
            .unwrap();
        assert_eq!(got.msg.header.seq, 6);

        match get_json::<PartnerConfig>(&b, &keys::query_partner_config(&team, &id("broken")), WAIT)
            .await
        {
            Err(BusError::ReplyError { message, .. }) => {
                assert!(message.contains("not configured"), "{message}")
            }
            other => panic!("expected an error reply, got {other:?}"),
        }
        match get_json::<PartnerConfig>(
            &b,
            &keys::query_partner_config(&team, &id("nobody")),
            Duration::from_millis(300),
        )
        .await
        {
            Err(BusError::NoReply { .. }) => {}
            other => panic!("expected no reply, got {other:?}"),
        }

        let counters = Arc::new(RejectCounters::new());
        let mut all = get_json_all::<PartnerConfig>(
            &b,
            &keys::query_all_partner_configs(&team),
            Duration::from_secs(2),
            &counters,
        )
        .await
        .unwrap();
        all.sort_by(|x, y| x.key.cmp(&y.key));
        let senders: Vec<_> = all.iter().map(|r| r.msg.header.sender.as_str()).collect();
        assert_eq!(senders, ["left", "right"]);
        a.close().await.unwrap();
        b.close().await.unwrap();
    })
    .await;
}

/// The default topology: a hub listens, spokes connect to it and listen on ephemeral
/// loopback ports; gossip tells the spokes of each other. A message from one spoke
/// reaches the other.
#[tokio::test(flavor = "multi_thread")]
async fn spokes_talk_through_a_hub() {
    bounded(async {
        init_tracing();
        let port = free_local_port().unwrap();
        let hub = open(&ZenohSettings::listen_on(port)).await.unwrap();
        let s1 = open(&ZenohSettings::connect_to(port)).await.unwrap();
        let s2 = open(&ZenohSettings::connect_to(port)).await.unwrap();
        let team = id("lab");
        let mut sub = subscribe::<PartnerState>(
            &s2,
            &keys::all_partner_states(&team),
            Arc::new(RejectCounters::new()),
        )
        .await
        .unwrap();
        let publisher =
            JsonPublisher::<PartnerState>::declare(&s1, keys::partner_state(&team, &id("left")))
                .await
                .unwrap();
        assert!(publisher.wait_for_subscribers(WAIT).await.unwrap());
        // Resend until it arrives: the spokes may still be meshing.
        let got = within("a state across spokes", async {
            let mut seq = 0;
            loop {
                publisher.put(&state("left", seq)).await.unwrap();
                seq += 1;
                if let Ok(Some(r)) =
                    tokio::time::timeout(Duration::from_millis(100), sub.recv()).await
                {
                    break r;
                }
            }
        })
        .await;
        assert_eq!(got.msg.header.sender, "left");
        for s in [s1, s2, hub] {
            s.close().await.unwrap();
        }
    })
    .await;
}

/// A spoke whose hub is not up yet still opens at once (it retries in the background),
/// so services can start in any order.
#[tokio::test(flavor = "multi_thread")]
async fn opening_without_a_hub_does_not_block() {
    bounded(async {
        init_tracing();
        let port = free_local_port().unwrap();
        let session = tokio::time::timeout(
            Duration::from_secs(5),
            open(&ZenohSettings::connect_to(port)),
        )
        .await
        .expect("open blocked without a hub")
        .unwrap();
        session.close().await.unwrap();
    })
    .await;
}

/// Everything a service holds can move into a spawned task.
#[test]
fn handles_are_send() {
    fn send<T: Send + 'static>() {}
    send::<TypedSubscriber<PartnerState>>();
    send::<CallbackSubscriber>();
    send::<JsonPublisher<GainCommand>>();
    send::<AliveWatcher>();
    send::<Served>();
    send::<LivelinessToken>();
    send::<Arc<RejectCounters>>();
    // Compiles only if the future of recv() is Send (never called).
    fn _recv_is_send(
        sub: &mut TypedSubscriber<PartnerState>,
    ) -> impl Future<Output = Option<Received<PartnerState>>> + Send + '_ {
        sub.recv()
    }
}

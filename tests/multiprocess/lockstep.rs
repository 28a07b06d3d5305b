//! A lock-step world and its team: it steps no further than `follow_team` past how far the
//! coordinator has decided (`TeamClock` on `dyad/<team>/clock`).

use super::*;

/// A simulator in lock-step with two agents, and this test as the coordinator's clock:
/// while the clock moves (every 100 ms of wall time, under the simulator's 0.2 s
/// patience) the world's time, as the agents' states stamp it, stays within
/// `follow_team` (+ one 100 Hz state) of it and reaches it; once the clock stops, the
/// world gives it up and runs on, in real time, to its end, and its summary counts the
/// waits and the giving up.
#[test]
fn a_lockstep_world_waits_for_its_coordinators_clock() {
    let _serial = serial();
    let rig = Rig::new("follow");
    let scen = scenario("two-pandas.toml");
    let sim_text = std::fs::read_to_string(rig.sim(&scen, true)).expect("sim config");
    let summary = rig.path("summary.json");
    let sim = rig.write(
        "lockstep.toml",
        sim_text.replace(
            "lockstep = false",
            &format!("lockstep = true\nsummary = \"{}\"", summary.display()),
        ),
    );
    let slack = dyad_sim::DEFAULT_FOLLOW_TEAM;
    let (left, right) = (rig.agent("left", &scen, ""), rig.agent("right", &scen, ""));
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    rt.block_on(async {
        let mut sim = spawn("sim", &sim);
        tokio::time::sleep(Duration::from_millis(300)).await;
        let (session, team) = rig.session().await;
        let counters = std::sync::Arc::new(dyad_proto::validate::RejectCounters::new());
        let left_id = dyad_proto::keys::Id::new("left").expect("id");
        let mut states = dyad_bus::subscribe_with::<dyad_proto::messages::PartnerState>(
            &session,
            &dyad_proto::keys::partner_state(&team, &left_id),
            dyad_bus::SubscribeOptions::new(counters).capacity(8192),
        )
        .await
        .expect("subscribe to the left arm's states");
        let key = dyad_proto::keys::team_clock(&team);
        let mut header =
            dyad_proto::HeaderSource::new(dyad_proto::Id::new("coordinator").expect("id"));
        let mut clock = async |heard: f64| {
            let msg = dyad_proto::messages::TeamClock {
                header: header.next(heard),
                heard,
            };
            dyad_bus::put_json(&session, &key, &msg)
                .await
                .expect("put the clock");
        };
        // The clock first, so that the world waits from its first step.
        for _ in 0..5 {
            clock(0.0).await;
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let _left = spawn("agent", &left);
        let _right = spawn("agent", &right);
        // The newest state stamp heard so far (s, sim time).
        let mut newest = f64::NEG_INFINITY;
        let mut drain = async |newest: &mut f64, wait: Duration| {
            let until = tokio::time::Instant::now() + wait;
            while let Ok(Some(s)) = tokio::time::timeout_at(until, states.recv()).await {
                *newest = newest.max(s.msg.header.stamp);
            }
        };
        // Until the world runs (the agents connect, the simulator releases them).
        let started = Instant::now();
        while newest < 0.0 && started.elapsed() < Duration::from_secs(20) {
            clock(0.0).await;
            drain(&mut newest, Duration::from_millis(100)).await;
        }
        assert!(newest >= 0.0, "no state from the left agent");
        for k in 1..=8 {
            let heard = 0.1 * f64::from(k);
            clock(heard).await;
            drain(&mut newest, Duration::from_millis(100)).await;
            println!("clock at {heard:.1} s: the world's newest state {newest:.3} s");
            assert!(
                newest <= heard + slack + 0.011,
                "the world at {newest} s ran past the clock's {heard} s + {slack} s"
            );
            assert!(
                newest >= heard,
                "the world at {newest} s did not reach the clock's {heard} s"
            );
        }
        // The clock stops: the world gives it up and steps on to its end.
        drain(&mut newest, Duration::from_millis(1500)).await;
        println!("clock stopped at 0.8 s: the world's newest state {newest:.3} s");
        assert!(newest > 1.5, "the world stayed at {newest} s");
        let status = sim.0.wait().expect("the simulator's end");
        assert!(status.success(), "dyad sim ended with {status}");
    });
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&summary).expect("summary"))
        .expect("summary JSON");
    println!("waited_for_team: {}", s["waited_for_team"]);
    assert!(s["waited_for_team"]["ticks"].as_u64().unwrap_or(0) > 0);
    assert!(s["waited_for_team"]["given_up"].as_u64().unwrap_or(0) >= 1);
}

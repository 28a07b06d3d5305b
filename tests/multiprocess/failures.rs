//! A partner fails: a killed agent's alarm, a stalled agent's safe hold.

use super::*;

/// e. An agent killed (SIGKILL): the coordinator raises a partner-lost alarm within
/// 200 ms.
#[test]
fn a_killed_agent_raises_an_alarm_within_200_ms() {
    let _serial = serial();
    let rig = Rig::new("kill");
    let scen = scenario("two-pandas.toml");
    let coord = rig.coordinator();
    let sim = rig.sim(&scen, false);
    let (left, right) = (rig.agent("left", &scen, ""), rig.agent("right", &scen, ""));
    let _coordinator = spawn("coordinator", &coord);
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    rt.block_on(async {
        let (session, team) = rig.session().await;
        let counters = std::sync::Arc::new(dyad_proto::validate::RejectCounters::new());
        let mut events = dyad_bus::subscribe::<dyad_proto::messages::Event>(
            &session,
            &dyad_proto::keys::events(&team),
            counters,
        )
        .await
        .expect("subscribe");
        let _sim = spawn("sim", &sim);
        let mut victim = spawn("agent", &left);
        let _right = spawn("agent", &right);
        // Let the system run, then kill the left agent without warning.
        tokio::time::sleep(Duration::from_secs(3)).await;
        victim.0.kill().expect("SIGKILL");
        let killed = Instant::now();
        let deadline = killed + Duration::from_secs(5);
        let mut seen = None;
        while Instant::now() < deadline {
            match tokio::time::timeout(Duration::from_millis(100), events.recv()).await {
                Ok(Some(e)) => {
                    let lost = matches!(e.msg.kind, dyad_proto::messages::EventKind::PartnerLost)
                        || (matches!(e.msg.kind, dyad_proto::messages::EventKind::Alarm)
                            && e.msg.message.contains("lost"));
                    if lost && e.msg.partner.as_deref() == Some("left") {
                        seen = Some(killed.elapsed());
                        break;
                    }
                }
                Ok(None) => break,
                Err(_) => {}
            }
        }
        let seen = seen.expect("a partner-lost alarm for the killed agent");
        assert!(seen < Duration::from_millis(200), "alarm after {seen:?}");
    });
}

/// f. An agent process stalled (SIGSTOP) for 0.3 s of a real-time run: its robot — the
/// simulator's arm, as a Franka — repeats its last torque for 20 ticks, then stops the
/// motion (`communication_constraints_violation`) and holds the arm on its brakes.
/// Resumed, the agent finds its motion ended by the robot and enters its safe hold: a
/// `safe_hold` alarm within 200 ms of resuming, for a hold engaged after the stall began,
/// and a `robot_stopped` alarm naming the robot's error; its last state says it is held.
#[test]
fn a_stalled_agent_engages_its_safe_hold() {
    let _serial = serial();
    // The premise is a robot that ran until the stall. On a loaded 2-core machine an arm's
    // link can miss 20 ticks on its own while the five processes start (its robot then
    // stops it, as a real Franka would): such a run says nothing about the stall and is
    // run again, at most three times in all.
    for attempt in 1..=3 {
        match stall_the_left_agent(attempt) {
            Stalled::Held => return,
            Stalled::HeldBeforeTheStall(why) => {
                println!("attempt {attempt}: the left arm was held before the stall ({why})");
            }
        }
    }
    panic!("the left arm was held before the stall in each of 3 runs");
}

enum Stalled {
    /// The stall engaged the safe hold, as the assertions checked.
    Held,
    /// The left agent was already held before the stall: the run tested nothing.
    HeldBeforeTheStall(String),
}

fn is_left_alarm(e: &dyad_proto::messages::Event, alarm: &str) -> bool {
    matches!(e.kind, dyad_proto::messages::EventKind::Alarm)
        && e.partner.as_deref() == Some("left")
        && e.data.as_ref().is_some_and(|d| d["alarm"] == alarm)
}

fn stall_the_left_agent(attempt: u32) -> Stalled {
    let rig = Rig::new(&format!("stall-{attempt}"));
    let scen = scenario("two-pandas.toml");
    let coord = rig.coordinator();
    let sim = rig.sim(&scen, false);
    let (left, right) = (
        rig.agent("left", &scen, "safe_hold = true"),
        rig.agent("right", &scen, ""),
    );
    let _coordinator = spawn("coordinator", &coord);
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    rt.block_on(async {
        let (session, team) = rig.session().await;
        let counters = std::sync::Arc::new(dyad_proto::validate::RejectCounters::new());
        let mut events = dyad_bus::subscribe::<dyad_proto::messages::Event>(
            &session,
            &dyad_proto::keys::events(&team),
            counters.clone(),
        )
        .await
        .expect("subscribe to events");
        let left_id = dyad_proto::keys::Id::new("left").expect("id");
        let mut states = dyad_bus::subscribe_with::<dyad_proto::messages::PartnerState>(
            &session,
            &dyad_proto::keys::partner_state(&team, &left_id),
            dyad_bus::SubscribeOptions::new(counters).capacity(4096),
        )
        .await
        .expect("subscribe to the left arm's states");
        let _sim = spawn("sim", &sim);
        let victim = spawn("agent", &left);
        let _right = spawn("agent", &right);
        // Stall the left agent well before its own step (2 s of sim time).
        tokio::time::sleep(Duration::from_millis(800)).await;
        let signal = |s: &str| dyad_testkit::signal(victim.0.id(), s);
        // The newest state the agent sent before it stops (sim time, s).
        let mut before_stop = f64::NEG_INFINITY;
        while let Ok(Some(s)) = tokio::time::timeout(Duration::from_millis(2), states.recv()).await
        {
            before_stop = before_stop.max(s.msg.header.stamp);
        }
        assert!(
            before_stop.is_finite(),
            "no state from the left agent before the stall"
        );
        // Every alarm so far: one from the left arm means it was held before the stall.
        while let Ok(Some(e)) = tokio::time::timeout(Duration::from_millis(2), events.recv()).await
        {
            if is_left_alarm(&e.msg, "safe_hold") || is_left_alarm(&e.msg, "robot_stopped") {
                return Stalled::HeldBeforeTheStall(e.msg.data.unwrap_or_default().to_string());
            }
        }
        signal("-STOP");
        tokio::time::sleep(Duration::from_millis(300)).await;
        signal("-CONT");
        let resumed = Instant::now();
        // The left arm's alarms after resuming, each with when it arrived: the safe hold
        // and the robot's own stop, in whichever order they come.
        let (mut hold, mut stopped) = (None, None);
        while resumed.elapsed() < Duration::from_secs(5) && (hold.is_none() || stopped.is_none()) {
            match tokio::time::timeout(Duration::from_millis(100), events.recv()).await {
                Ok(Some(e)) if is_left_alarm(&e.msg, "safe_hold") && hold.is_none() => {
                    hold = Some((resumed.elapsed(), e.msg.data.unwrap_or_default()));
                }
                Ok(Some(e)) if is_left_alarm(&e.msg, "robot_stopped") && stopped.is_none() => {
                    stopped = e.msg.data;
                }
                Ok(Some(_)) | Err(_) => {}
                Ok(None) => break,
            }
        }
        let (after, data) = hold.expect("a safe-hold alarm from the stalled agent");
        println!("safe hold after {after:?}: {data}");
        assert!(
            after < Duration::from_millis(200),
            "alarm {after:?} after resuming"
        );
        // Engaged by the stall, not before it.
        let since = data["since"].as_f64().expect("since");
        assert!(
            since >= before_stop,
            "hold since {since} s, before the stall ({before_stop} s)"
        );
        // The robot's own stop, named.
        let stopped = stopped.expect("a robot_stopped alarm from the stalled agent");
        println!("robot stopped: {stopped}");
        assert!(
            stopped["why"]
                .as_str()
                .is_some_and(|w| w.contains("communication_constraints_violation")),
            "{stopped}"
        );
        // Its newest state says it is held, at its gains (the own step at 2 s never came).
        tokio::time::sleep(Duration::from_millis(300)).await;
        let mut last = None;
        while let Ok(Some(s)) = tokio::time::timeout(Duration::from_millis(50), states.recv()).await
        {
            last = Some(s.msg);
        }
        let last = last.expect("a state of the left arm after the stall");
        assert!(last.safe_hold, "its states say it is held");
        let kp = last.kp.expect("its K_Px");
        assert_eq!(kp[0][0], 500.0, "held at its gains");
        Stalled::Held
    })
}

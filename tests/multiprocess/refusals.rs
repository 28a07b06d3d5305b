//! Bad gain commands to an agent process are refused, each with its reason.

use super::*;

/// f. Malformed, out-of-envelope, NaN, wrong-team and stale gain commands published on a
/// running agent's key: each refused with a logged, counted reason (an `Event` of kind
/// rejected), none applied (its published gains stay at their nominal 500).
#[test]
fn bad_gain_commands_to_an_agent_process_are_refused() {
    use dyad_proto::messages::{Event, EventKind, GainCommand, Header, PartnerState};
    let _serial = serial();
    let rig = Rig::new("refuse");
    let base = std::fs::read_to_string(scenario("two-pandas.toml")).expect("scenario");
    // No coordinator process: the test stands in for it, and nobody else commands the
    // right arm.
    let scen = rig.write(
        "scenario.toml",
        base.replace("duration = 4.0", "duration = 30.0"),
    );
    let sim = rig.sim(&scen, true);
    let envelope = "[envelope]\nkp_min = [100.0, 100.0, 100.0, 100.0, 100.0, 100.0]\nkp_max = [1500.0, 1500.0, 1500.0, 1500.0, 1500.0, 1500.0]\noff_diagonal_max = 100.0\n";
    let (left, right) = (
        rig.agent("left", &scen, envelope),
        rig.agent("right", &scen, envelope),
    );
    let _sim = spawn("sim", &sim);
    let _left = spawn("agent", &left);
    let _right = spawn("agent", &right);
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    rt.block_on(async {
        let (session, team) = rig.session().await;
        let right_id = dyad_proto::keys::Id::new("right").expect("id");
        let counters = std::sync::Arc::new(dyad_proto::validate::RejectCounters::new());
        let mut states =
            dyad_bus::subscribe::<PartnerState>(&session, &dyad_proto::keys::all_partner_states(&team), counters.clone())
                .await
                .expect("subscribe");
        let mut events = dyad_bus::subscribe::<Event>(&session, &dyad_proto::keys::events(&team), counters)
            .await
            .expect("subscribe");
        // Wait for the right arm to run, and read its clock (sim time).
        let mut now = None;
        let end = Instant::now() + Duration::from_secs(20);
        while Instant::now() < end && now.is_none() {
            if let Ok(Some(s)) = tokio::time::timeout(Duration::from_millis(100), states.recv()).await
                && s.msg.header.sender == "right"
                && s.msg.header.stamp > 2.5
            {
                now = Some(s.msg.header.stamp);
            }
        }
        let now = now.expect("the right arm publishes its state");
        let key = dyad_proto::keys::partner_gains(&team, &right_id);
        let coordinator = dyad_proto::keys::Id::new("coordinator").expect("id");
        // The test stands in for the coordinator the agents must see.
        let epoch = dyad_testkit::epoch_now();
        let _presence = dyad_testkit::coordinator_presence(&session, &team, epoch).await;
        tokio::time::sleep(Duration::from_millis(300)).await;
        let command = |kp: [[f64; 6]; 6], stamp: f64, target: &str, id: u64| GainCommand {
            header: Header::new(&coordinator, stamp, id),
            target: target.into(),
            command_id: id,
            epoch,
            kp,
            ramp_start: stamp,
            ramp_duration: 0.0,
            ramp_shape: Default::default(),
            reason: "test".into(),
        };
        let diag = |k: f64| {
            let mut m = [[0.0; 6]; 6];
            for (i, row) in m.iter_mut().enumerate() {
                row[i] = k;
            }
            m
        };
        let raw = |bytes: Vec<u8>| {
            let (session, key) = (&session, key.clone());
            async move { session.put(&key, bytes).await.expect("put") }
        };
        // Malformed JSON, and a NaN-like number.
        raw(b"{\"header\": not json".to_vec()).await;
        let mut nan = serde_json::to_value(command(diag(700.0), now, "right", 10)).expect("json");
        nan["kp"][0][0] = serde_json::json!(1.0);
        let text = nan.to_string().replacen("[1.0,", "[1e999,", 1);
        raw(text.into_bytes()).await;
        // Out of the envelope (kp_max 1500), wrong target, stale.
        let encode = |c: &GainCommand| serde_json::to_vec(c).expect("json");
        raw(encode(&command(diag(5000.0), now, "right", 11))).await;
        raw(encode(&command(diag(700.0), now, "left", 12))).await;
        // Stale: two seconds old (the agent accepts 1 s).
        raw(encode(&command(diag(700.0), now - 2.0, "right", 13))).await;
        // Valid but of another epoch than the live coordinator's (the "epoch 1 is newer
        // than nothing" hole), and of an epoch an hour ahead (the lock-out attack).
        let mut other = command(diag(700.0), now, "right", 14);
        other.epoch = 1;
        raw(encode(&other)).await;
        other.epoch = epoch + 3_600_000;
        raw(encode(&other)).await;
        // Collect the refusals and watch the gains for a while.
        let mut reasons = std::collections::BTreeSet::new();
        let mut kp_seen = Vec::new();
        let end = Instant::now() + Duration::from_secs(3);
        while Instant::now() < end {
            tokio::select! {
                Some(e) = events.recv() => {
                    if matches!(e.msg.kind, EventKind::Rejected) && e.msg.partner.as_deref() == Some("right")
                        && let Some(r) = e.msg.data.as_ref().and_then(|d| d["reason"].as_str())
                    {
                        reasons.insert(r.to_string());
                    }
                }
                Some(s) = states.recv() => {
                    if s.msg.header.sender == "right" && let Some(kp) = s.msg.kp {
                        kp_seen.push(kp[0][0]);
                    }
                }
                _ = tokio::time::sleep(Duration::from_millis(50)) => {}
            }
        }
        assert!(kp_seen.len() > 10, "the right arm kept publishing");
        assert!(kp_seen.iter().all(|&k| (k - 500.0).abs() < 1e-9), "a refused command was applied: {kp_seen:?}");
        for reason in ["malformed", "non_finite", "out_of_bounds", "wrong_target", "stale", "no_coordinator", "from_future"] {
            assert!(reasons.contains(reason), "no refusal for {reason}: {reasons:?}");
        }
    });
}

//! Strangers and wrong members change nothing, peer to peer and through a router.

use super::*;

/// Issue 8, over real processes: a session without a certificate links to nobody; the
/// observer's forged command and forged state are not applied; an authenticated agent
/// `left` cannot publish as `right`; a future-epoch command with the real coordinator's
/// certificate is refused and the next normal one still applies; and the team keeps
/// compensating (the load within 1 µm after the weakening).
#[test]
fn strangers_and_wrong_members_change_nothing() {
    strangers_and_wrong_members(Setup::new("trust"));
}

/// The same attacks at a team whose services are all clients of a router: the router
/// enforces the access control, and its clients take only what it forwards.
#[test]
fn strangers_and_wrong_members_change_nothing_through_a_router() {
    strangers_and_wrong_members(Setup::new("trust-router").through_router());
}

fn strangers_and_wrong_members(setup: Setup) {
    let demo = setup.demo();
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    // Forged gains carry 300 or 100 on the diagonal: the right arm's genuine gains are 500
    // until the weakening at 10 s.
    let (reasons, kp_seen, applied, epoch) = rt.block_on(async {
        let observer = setup.member("observer").await;
        let Watch {
            mut states,
            mut status,
            mut events,
        } = watch(&observer).await;
        let (epoch, _right, _left) = running(&mut states, &mut status).await;
        // Every forger linked first (a put before its link reaches nobody), then a fresh
        // state of right for the stamps: the agents refuse commands older than 1 s.
        let left = setup.member("left").await;
        let coordinator = setup.member("coordinator").await;
        let right = dyad_testkit::within("a fresh state of right", Duration::from_secs(5), async {
            while states.try_recv().is_some() {}
            loop {
                let s = states.recv().await.expect("states").msg;
                if s.header.sender == "right" {
                    return s;
                }
            }
        })
        .await;
        let now = right.header.stamp;
        let gains = keys::partner_gains(&team(), &id("right"));
        let command = |epoch: u64, command_id: u64, k: f64| GainCommand {
            header: dyad_proto::messages::Header::new(&id("coordinator"), now, command_id),
            target: "right".into(),
            command_id,
            epoch,
            kp: std::array::from_fn(|i| std::array::from_fn(|j| if i == j { k } else { 0.0 })),
            ramp_start: now,
            ramp_duration: 0.0,
            ramp_shape: Default::default(),
            reason: "test".into(),
        };
        // No certificate: nothing listens on TCP, and QUIC wants a certificate.
        let stranger = dyad_bus::open(&ZenohSettings::connect_to(setup.port))
            .await
            .expect("a plain session opens");
        // The observer: a gain command of the live epoch, and a state as left.
        dyad_bus::put_json(&observer, &gains, &command(epoch, 1_000_000, 300.0))
            .await
            .expect("put");
        let mut forged = right.clone();
        forged.header.sender = "left".into();
        forged.kp = Some(command(0, 0, 100.0).kp);
        forged.own_kp = forged.kp;
        dyad_bus::put_json(
            &observer,
            &keys::partner_state(&team(), &id("left")),
            &forged,
        )
        .await
        .expect("put");
        // Agent left's certificate speaking for right.
        let mut as_right = right.clone();
        as_right.kp = Some(command(0, 0, 100.0).kp);
        as_right.own_kp = as_right.kp;
        dyad_bus::put_json(
            &left,
            &keys::partner_state(&team(), &id("right")),
            &as_right,
        )
        .await
        .expect("put");
        dyad_bus::put_json(&left, &gains, &command(epoch, 1_000_001, 300.0))
            .await
            .expect("put");
        // The real coordinator's certificate: an epoch an hour ahead (the lock-out).
        dyad_bus::put_json(&coordinator, &gains, &command(epoch + 3_600_000, 1, 300.0))
            .await
            .expect("put");
        // The real coordinator's next command (its compensation of the weakening at 10 s)
        // must still apply: the report's excursion below says so.
        let mut kp_seen = Vec::new();
        let mut applied = Vec::new();
        let mut reasons = std::collections::BTreeSet::new();
        let end = Instant::now() + Duration::from_secs(2);
        while Instant::now() < end {
            tokio::select! {
                Some(e) = events.recv() => {
                    if e.msg.kind == EventKind::Rejected
                        && let Some(r) = e.msg.data.as_ref().and_then(|d| d["reason"].as_str())
                    {
                        reasons.insert(r.to_string());
                    }
                    if e.msg.kind == EventKind::Compensation {
                        panic!("a forged state made the coordinator compensate: {:?}", e.msg);
                    }
                }
                Some(s) = states.recv() => {
                    // The observer has no access control of its own (it reads), so it
                    // also sees the forgeries this test sent (kp 100): what matters is
                    // that no service acted on them.
                    let kp = s.msg.kp.map(|k| k[0][0]).unwrap_or(f64::NAN);
                    if s.msg.header.sender == "right" && kp != 100.0 {
                        kp_seen.push(kp);
                        applied.extend(s.msg.applied_command);
                    }
                }
                _ = tokio::time::sleep(Duration::from_millis(50)) => {}
            }
        }
        assert_eq!(
            stranger.info().peers_zid().await.count(),
            0,
            "the stranger got a link"
        );
        (reasons, kp_seen, applied, epoch)
    });
    let r = report(demo);
    println!("refusals announced by right: {reasons:?}; commands it applied: {applied:?}");
    assert!(kp_seen.len() > 10, "the right arm kept publishing");
    assert!(
        kp_seen.iter().all(|&k| (k - 500.0).abs() < 1e-9),
        "a forged command was applied: {kp_seen:?}"
    );
    assert!(reasons.contains("from_future"), "{reasons:?}");
    assert!(
        !applied
            .iter()
            .any(|c| c.command_id >= 1_000_000 || c.epoch != epoch),
        "a forged command applied: {applied:?}"
    );
    // The genuine coordinator was not locked out: its compensation of the weakening at
    // 10 s applied, and the load stayed put.
    let moved = r["events"][0]["max_excursion"]
        .as_f64()
        .expect("max_excursion");
    println!(
        "the weakening after the attacks moved the load {:.4} µm",
        moved * 1e6
    );
    compensated(&r, moved);
    let right = &r["phases"][2]["gains"]["right"];
    assert!(
        right[5][5].as_f64().unwrap_or(0.0) > 1000.0,
        "the right arm stiffened: {right}"
    );
}

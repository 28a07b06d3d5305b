//! A flood does not silence the team.

use super::*;

/// Issue 13: during a run, a member (the left agent's own certificate) floods its own
/// state key with up to 6 000 mutated states a second for 4 s, and a stranger (plain TCP, no
/// certificate) floods the right arm's gains. Nothing invalid is applied, the right
/// arm's genuine states keep their delay, every dropped message is counted by reason in
/// the coordinator's status, and the genuine weakening at 10 s is compensated after it
/// (the load within 1 µm).
#[test]
fn a_flood_does_not_silence_the_team() {
    let setup = Setup::new("flood");
    let demo = setup.demo();
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let (sent, quiet, flooded, rejected, applied, epoch) = rt.block_on(async {
        let observer = setup.member("observer").await;
        let Watch {
            mut states,
            mut status,
            ..
        } = watch(&observer).await;
        let (epoch, _right, left_state) = running(&mut states, &mut status).await;
        let t0 = Instant::now();
        let mut applied = Vec::new();
        // The right arm's delay when all is quiet (its stamps are sim time in real time).
        let quiet = delays(
            &mut states,
            "right",
            t0,
            Duration::from_secs(2),
            &mut applied,
        )
        .await;

        // The flood: left's own certificate on left's own key, and a stranger.
        let left = setup.member("left").await;
        let stranger = dyad_bus::open(&ZenohSettings::connect_to(setup.port))
            .await
            .expect("a plain session opens (and links to nobody)");
        let state_text = serde_json::to_string(&left_state).expect("json");
        let command_text = serde_json::to_string(&GainCommand {
            header: dyad_proto::messages::Header::new(&id("coordinator"), 1.0, 1),
            target: "right".into(),
            command_id: 1,
            epoch: 1,
            kp: [[0.0; 6]; 6].map(|_| [100.0; 6]),
            ramp_start: 1.0,
            ramp_duration: 0.0,
            ramp_shape: Default::default(),
            reason: "flood".into(),
        })
        .expect("json");
        let left_key = keys::partner_state(&team(), &id("left"));
        let gains_key = keys::partner_gains(&team(), &id("right"));
        let flood = tokio::spawn(async move {
            let mut m = Mutator::new(13);
            let mut sent = 0_u64;
            let end = Instant::now() + Duration::from_secs(4);
            let mut tick = tokio::time::interval(Duration::from_millis(1));
            while Instant::now() < end {
                tick.tick().await;
                for _ in 0..6 {
                    let _ = left.put(&left_key, m.mutate(&state_text)).await;
                    let _ = stranger.put(&gains_key, m.mutate(&command_text)).await;
                    sent += 1;
                }
            }
            (sent, left, stranger)
        });
        let flooded = delays(
            &mut states,
            "right",
            t0,
            Duration::from_secs(4),
            &mut applied,
        )
        .await;
        let (sent, left, stranger) = flood.await.expect("the flood ran");
        assert_eq!(
            stranger.info().peers_zid().await.count() + stranger.info().routers_zid().await.count(),
            0,
            "the stranger got a link"
        );
        // After the flood: the latest status's refusals, and the gains up to the end.
        tokio::time::sleep(Duration::from_millis(500)).await;
        let mut rejected = Value::Null;
        while let Some(s) = status.try_recv() {
            rejected = serde_json::to_value(&s.msg.rejected).expect("json");
        }
        let _ = delays(
            &mut states,
            "right",
            t0,
            Duration::from_secs(1),
            &mut applied,
        )
        .await;
        drop((left, stranger));
        (sent, quiet, flooded, rejected, applied, epoch)
    });
    let r = report(demo);
    let (q, f) = (p99(quiet.clone()), p99(flooded.clone()));
    let base = quiet.iter().copied().fold(f64::INFINITY, f64::min);
    println!(
        "flood: {sent} mutated left states at ≈ {:.0}/s and as many stranger gain commands; right's state delay p99 {:.3} ms quiet, {:.3} ms flooded ({} and {} states); coordinator refusals {rejected}",
        sent as f64 / 4.0,
        (q - base) * 1e3,
        (f - base) * 1e3,
        quiet.len(),
        flooded.len()
    );
    // A flood: ten times a partner's 100 Hz state rate at least, over its sender's
    // message budget (the coordinator dropped some unread as `flooding`). How far over
    // depends on the flooder's share of two cores: 7 000–15 000 messages in 4 s here,
    // fewer while the other tests of this file run beside it.
    assert!(sent > 4_000, "the flood was a flood: {sent}");
    assert!(
        rejected["flooding"].as_u64().is_some_and(|n| n > 0),
        "the flood went over the sender's budget: {rejected}"
    );
    // Genuine states kept coming (100 Hz: ≈ 200 in the 2 s quiet, ≈ 400 in the 4 s
    // flood), not starved behind the flood: their delay is printed above against the
    // quiet one; bounded here only coarsely, by what starving behind the flood would
    // cost (seconds), since a 2-core machine's scheduling decides the tens of
    // milliseconds (this reader decodes the flood too: 102 ms p99 flooded against 16.6 ms
    // quiet in one CI run, 2026-12-23).
    assert!(
        flooded.len() * 2 > quiet.len() * 3,
        "{} vs {}",
        flooded.len(),
        quiet.len()
    );
    assert!(
        f - base <= 2.0 * (q - base) + 0.25,
        "flooded p99 {f} vs quiet {q} (base {base})"
    );
    // Nothing but the live coordinator's commands was applied (the stranger's never
    // reached the right arm).
    assert!(applied.iter().all(|c| c.epoch == epoch), "{applied:?}");
    // The member's flood was counted: over its budget, or refused when read.
    let count = |k: &str| rejected[k].as_u64().unwrap_or(0);
    assert!(count("flooding") > 0, "{rejected}");
    assert!(count("malformed") + count("non_finite") > 0, "{rejected}");
    // The genuine weakening after the flood is compensated as without it.
    let e = &r["events"][0];
    assert_eq!(e["at"].as_f64(), Some(10.0));
    let moved = e["max_excursion"].as_f64().expect("max_excursion");
    println!(
        "after the flood the weakening moved the load {:.4} µm; phases {}; latencies {}",
        moved * 1e6,
        r["phases"],
        r["compensation_latency_s"]
    );
    compensated(&r, moved);
}

//! Mutated messages on every key crash nothing (the roles' memory read before and after).

use super::*;

/// Resident memory (kB) of each of the demo's child processes with `role` in their command
/// line (`agent-right`, `coordinator`, …), read from /proc.
fn rss_kb(demo_pid: u32, role: &str) -> Option<u64> {
    let marker = format!("dyad-demo-{demo_pid}/{role}");
    for entry in std::fs::read_dir("/proc").ok()?.flatten() {
        let cmdline = std::fs::read(entry.path().join("cmdline")).unwrap_or_default();
        if String::from_utf8_lossy(&cmdline).contains(&marker) {
            let status = std::fs::read_to_string(entry.path().join("status")).ok()?;
            return status
                .lines()
                .find_map(|l| l.strip_prefix("VmRSS:"))
                .and_then(|v| v.trim().trim_end_matches(" kB").trim().parse().ok());
        }
    }
    None
}

/// Issue 8.6b: mutated messages on every key a member may write, each with its own valid
/// credential, at a running agent and coordinator — gain commands (coordinator's), the left
/// state (left's), the right arm's joint states (the simulator's) and torques (right's).
/// No process dies, memory stays bounded, and every refusal is counted by reason.
/// `DYAD_FLOOD_PER_KEY` messages per key (default 5 000; the note reports a 10⁵ run).
#[test]
fn mutated_messages_on_every_key_crash_nothing() {
    let per_key: u64 = std::env::var("DYAD_FLOOD_PER_KEY")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5_000);
    // Long enough for the flood (≈ 2 300 messages a second per key here) and the checks.
    let setup = Setup::lasting("fuzz", (12.0 + per_key as f64 / 2000.0).round());
    let demo = setup.demo();
    let pid = demo.id();
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let (before, after, agent_rejected, coordinator_rejected, took, clock_lag) =
        rt.block_on(async {
            let (
                _observer,
                Watch {
                    mut states,
                    mut status,
                    ..
                },
                epoch,
                right,
                left,
            ) = observing(&setup).await;
            let rss = || {
                ["coordinator", "agent-right", "agent-left", "sim"]
                    .map(|r| rss_kb(pid, r).unwrap_or(0))
            };
            let before = rss();
            let command = GainCommand {
                header: dyad_proto::messages::Header::new(
                    &id("coordinator"),
                    right.header.stamp,
                    1,
                ),
                target: "right".into(),
                command_id: 1,
                epoch,
                kp: std::array::from_fn(|i| {
                    std::array::from_fn(|j| if i == j { 500.0 } else { 0.0 })
                }),
                ramp_start: right.header.stamp,
                ramp_duration: 0.0,
                ramp_shape: Default::default(),
                reason: "fuzz".into(),
            };
            let joint = dyad_proto::messages::JointState {
                header: dyad_proto::messages::Header::new(&id("sim"), right.header.stamp, 1),
                arm: "right".into(),
                tick: 1,
                sim_time: right.header.stamp,
                q: vec![0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785],
                v: vec![0.0; 7],
                tau_ext: vec![0.0; 7],
                repeated_in_a_row: 0,
            };
            let world = id("dyad");
            let floods = [
                (
                    "coordinator",
                    keys::partner_gains(&team(), &id("right")),
                    serde_json::to_string(&command),
                ),
                (
                    "left",
                    keys::partner_state(&team(), &id("left")),
                    serde_json::to_string(&left),
                ),
                (
                    "sim",
                    keys::joint_state(&world, &id("right")),
                    serde_json::to_string(&joint),
                ),
            ];
            let started = Instant::now();
            let mut tasks = Vec::new();
            for (k, (identity, key, text)) in floods.into_iter().enumerate() {
                let session = setup.member(identity).await;
                let text = text.expect("json");
                tasks.push(tokio::spawn(async move {
                    let mut m = Mutator::new(100 + k as u64);
                    for i in 0..per_key {
                        let _ = session.put(&key, m.mutate(&text)).await;
                        if i % 8 == 7 {
                            tokio::time::sleep(Duration::from_millis(1)).await;
                        }
                    }
                    session
                }));
            }
            for t in tasks {
                drop(t.await.expect("a flood task"));
            }
            let took = started.elapsed();
            tokio::time::sleep(Duration::from_millis(500)).await;
            let after = rss();
            // The refusals as the services report them.
            let mut agent_rejected = Value::Null;
            let mut coordinator_rejected = Value::Null;
            // The coordinator's clock against the right arm's latest stamp once it is
            // over: a coordinator that stopped admitting states would fall behind for
            // good. Right's key was not flooded; the observer (no access control) also
            // hears the mutated left states, whose stamps may be anything.
            let mut latest_state = f64::NEG_INFINITY;
            let mut latest_status = f64::NEG_INFINITY;
            let end = Instant::now() + Duration::from_secs(2);
            while Instant::now() < end {
                tokio::select! {
                    Some(s) = states.recv() => if s.msg.header.sender == "right" {
                        latest_state = latest_state.max(s.msg.header.stamp);
                        agent_rejected = serde_json::to_value(&s.msg.rejected).expect("json");
                    },
                    Some(s) = status.recv() => {
                        coordinator_rejected = serde_json::to_value(&s.msg.rejected).expect("json");
                        latest_status = latest_status.max(s.msg.header.stamp);
                    },
                    _ = tokio::time::sleep(Duration::from_millis(50)) => {}
                }
            }
            let clock_lag = latest_state - latest_status;
            (
                before,
                after,
                agent_rejected,
                coordinator_rejected,
                took,
                clock_lag,
            )
        });
    let r = report(demo);
    println!(
        "mutated messages: {per_key} per key × 4 keys in {:.1} s; RSS kB (coordinator, right, left, sim) before {before:?} after {after:?}; right refused {agent_rejected}; coordinator refused {coordinator_rejected}",
        took.as_secs_f64()
    );
    assert!(
        before.iter().all(|&k| k > 0),
        "every process found: {before:?}"
    );
    for (b, a) in before.iter().zip(&after) {
        assert!(*a > 0, "a process died: {after:?}");
        assert!(*a < b + 64 * 1024, "memory grew from {b} to {a} kB");
    }
    let total = |v: &Value| {
        v.as_object()
            .map(|o| o.values().filter_map(Value::as_u64).sum::<u64>())
            .unwrap_or(0)
    };
    // Converged back: the coordinator's latest status within its own period (0.1 s) and
    // a state period of the right arm's latest stamp.
    assert!(
        clock_lag < 0.15,
        "the coordinator's clock is {clock_lag} s behind the partners' after the flood"
    );
    assert!(total(&agent_rejected) > 0, "{agent_rejected}");
    assert!(total(&coordinator_rejected) > 0, "{coordinator_rejected}");
    assert!(
        r["phases"].as_array().is_some_and(|p| p.len() == 3),
        "the run completed"
    );
}

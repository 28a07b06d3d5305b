//! Observers: a Python one reads the team and cannot write; a stopped one does not stall
//! the arms.

use super::*;

/// The Python of the interop test (the project's own install step: `dyad_testkit::python`).
fn python() -> PathBuf {
    dyad_testkit::python(Path::new(env!("CARGO_MANIFEST_DIR")))
}

/// Issue 8, interop: a real Python client (eclipse-zenoh from PyPI) with the observer's
/// credential reads the team status; the gain command and the partner state it forges
/// are not applied (no service acts on them).
#[test]
fn a_python_observer_reads_the_team_and_cannot_write() {
    let python = python();
    let setup = Setup::new("python");
    dyad_bus::write_role_configs(&setup.certs, &dyad_bus::Deployment::mesh(setup.port))
        .expect("role configs");
    let demo = setup.demo();
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let (client, kp_seen, compensations) = rt.block_on(async {
        let observer = setup.member("observer").await;
        let Watch {
            mut states,
            mut events,
            ..
        } = watch(&observer).await;
        let script = Command::new(&python)
            .arg(format!(
                "{}/tests/python/observer.py",
                env!("CARGO_MANIFEST_DIR")
            ))
            .arg(setup.certs.join("observer.json5"))
            .arg("two-pandas")
            .arg("20")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("the python client starts");
        let mut kp_seen = Vec::new();
        let mut compensations = 0;
        let end = Instant::now() + Duration::from_secs(8);
        while Instant::now() < end {
            tokio::select! {
                Some(e) = events.recv() => {
                    compensations += usize::from(e.msg.kind == EventKind::Compensation);
                }
                Some(s) = states.recv() => {
                    let kp = s.msg.kp.map(|k| k[0][0]).unwrap_or(f64::NAN);
                    // This test's observer sees the client's forged left states (it reads
                    // everything); the right arm's gains are what a command would change.
                    if s.msg.header.sender == "right" {
                        kp_seen.push(kp);
                    }
                }
                _ = tokio::time::sleep(Duration::from_millis(50)) => {}
            }
        }
        let out = script.wait_with_output().expect("the python client ends");
        assert!(out.status.success(), "the python client failed");
        let client: Value =
            serde_json::from_slice(&out.stdout).expect("the python client prints JSON");
        (client, kp_seen, compensations)
    });
    let r = report(demo);
    println!("python observer: {client}");
    let status = &client["status"];
    assert_eq!(status["sender"], "coordinator", "{client}");
    assert!(
        status["epoch"].as_u64().unwrap_or(0) > 1_700_000_000_000,
        "{client}"
    );
    assert_eq!(
        status["partners"],
        serde_json::json!(["left", "right"]),
        "{client}"
    );
    assert_eq!(client["forged_commands"], 20);
    assert_eq!(
        client["forged_states"], 20,
        "the client saw left's states to copy"
    );
    assert!(kp_seen.len() > 10, "the right arm kept publishing");
    assert!(
        kp_seen.iter().all(|&k| (k - 500.0).abs() < 1e-9),
        "a forged command was applied: {kp_seen:?}"
    );
    assert_eq!(
        compensations, 0,
        "a forged state made the coordinator compensate"
    );
    let moved = r["events"][0]["max_excursion"]
        .as_f64()
        .expect("max_excursion");
    compensated(&r, moved);
}

/// An observer that stops reading cannot stall the team: `dyad status`, watching with the
/// observer's certificate, is stopped (SIGSTOP, as Ctrl-Z would) for 4 s mid-run. The
/// agents keep answering the simulator — no run of repeated torques near the 2.3 s one
/// seen while observers asked for the low-latency transport, on which a reader that
/// stops blocks every put to it — and the weakening after it is compensated.
#[test]
fn a_stopped_observer_does_not_stall_the_arms() {
    let setup = Setup::new("stopped");
    let demo = setup.demo();
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    // The team runs (its states reach an observer) before the watcher starts.
    rt.block_on(observing(&setup));
    let mut watcher = Command::new(env!("CARGO_BIN_EXE_dyad"))
        .args(["status", "--interval", "0.1", "--certs"])
        .arg(&setup.certs)
        .arg("--port")
        .arg(setup.port.to_string())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("dyad status starts");
    // Linked and subscribed, then stopped while the arms publish to it.
    std::thread::sleep(Duration::from_millis(1500));
    dyad_testkit::signal(watcher.id(), "-STOP");
    std::thread::sleep(Duration::from_secs(4));
    dyad_testkit::signal(watcher.id(), "-CONT");
    let r = report(demo);
    let _ = watcher.kill();
    let _ = watcher.wait();
    println!("repeated torques: {}", r["repeated_torques"]);
    for arm in ["left", "right"] {
        let longest = r["repeated_torques"][arm]["longest_run"]
            .as_u64()
            .expect("the simulator's count");
        // 1 s of ticks: far above a loaded host's longest runs here (≤ 400), far below
        // the stall (2310).
        assert!(
            longest < 1000,
            "{arm} went {longest} ticks without a torque while the observer was stopped"
        );
    }
    let moved = r["events"][0]["max_excursion"]
        .as_f64()
        .expect("max_excursion");
    compensated(&r, moved);
}

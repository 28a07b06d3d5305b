//! Recordings (docs/usage.md §Recording a run), over real processes on loopback: `dyad demo
//! --record` in the secure mode (the observer's credential records), read back with the
//! `mcap` crate and with Python's `mcap` reader (schemas checked by `jsonschema`); the
//! recording replayed by `dyad replay` onto a fresh bus whose hub is a `dyad coordinator
//! --record` (a coordinator tested against a recorded run, its own recording read back);
//! `dyad sim --record` stopped by SIGTERM still leaves a finished file.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use dyad_testkit::ScratchDir;
use serde_json::Value;

const TEAM: &str = "two-pandas";

/// One test's processes at a time: a simulator stepping beside the demo's on two cores
/// would starve both.
static ALONE: Mutex<()> = Mutex::new(());

fn alone() -> std::sync::MutexGuard<'static, ()> {
    ALONE.lock().unwrap_or_else(|e| e.into_inner())
}

fn dyad() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dyad"));
    c.env("RUST_LOG", "warn").stdin(Stdio::null());
    c
}

/// One message as the Rust reader gives it.
struct Recorded {
    topic: String,
    schema: Option<(String, String, Value)>,
    encoding: String,
    log_time: u64,
    publish_time: u64,
    json: Value,
}

/// Every message of a finished recording, with the summary's channel count.
fn read(path: &Path) -> (Vec<Recorded>, usize) {
    let bytes = std::fs::read(path).expect("the recording");
    let summary = mcap::Summary::read(&bytes)
        .expect("a readable summary")
        .expect("a finished file has a summary");
    let messages = mcap::MessageStream::new(&bytes)
        .expect("an MCAP file")
        .map(|m| {
            let m = m.expect("a readable message");
            let schema = m.channel.schema.as_ref().map(|s| {
                let doc: Value = serde_json::from_slice(&s.data).expect("the schema is JSON");
                (s.name.clone(), s.encoding.clone(), doc)
            });
            Recorded {
                topic: m.channel.topic.clone(),
                schema,
                encoding: m.channel.message_encoding.clone(),
                log_time: m.log_time,
                publish_time: m.publish_time,
                json: serde_json::from_slice(&m.data).expect("the message is JSON"),
            }
        })
        .collect();
    (messages, summary.channels.len())
}

fn counts(messages: &[Recorded]) -> BTreeMap<String, u64> {
    let mut c = BTreeMap::new();
    for m in messages {
        *c.entry(m.topic.clone()).or_default() += 1;
    }
    c
}

/// Checks `v` against the subset of JSON Schema that schemars emits (type, properties,
/// required, additionalProperties, items and prefixItems, min/maxItems, enum, const,
/// oneOf/anyOf, minimum); `Err` names the first mismatch and its path.
fn check(schema: &Value, v: &Value, at: &str) -> Result<(), String> {
    let fail = |what: String| Err(format!("{at}: {what}"));
    if schema == &Value::Bool(true) {
        return Ok(());
    }
    let Some(s) = schema.as_object() else {
        return fail(format!("unexpected schema {schema}"));
    };
    if let Some(t) = s.get("type") {
        let types: Vec<&str> = match t {
            Value::String(x) => vec![x.as_str()],
            Value::Array(xs) => xs.iter().filter_map(Value::as_str).collect(),
            _ => vec![],
        };
        let ok = types.iter().any(|t| match *t {
            "object" => v.is_object(),
            "array" => v.is_array(),
            "string" => v.is_string(),
            "number" => v.is_number(),
            "integer" => v.is_i64() || v.is_u64(),
            "boolean" => v.is_boolean(),
            "null" => v.is_null(),
            _ => false,
        });
        if !ok {
            return fail(format!("{v} is not of type {t}"));
        }
    }
    if let Some(e) = s.get("enum").and_then(Value::as_array)
        && !e.contains(v)
    {
        return fail(format!("{v} not in {e:?}"));
    }
    if let Some(c) = s.get("const")
        && c != v
    {
        return fail(format!("{v} ≠ {c}"));
    }
    if let (Some(min), Some(x)) = (s.get("minimum").and_then(Value::as_f64), v.as_f64())
        && x < min
    {
        return fail(format!("{x} < {min}"));
    }
    for key in ["oneOf", "anyOf"] {
        if let Some(alts) = s.get(key).and_then(Value::as_array) {
            let passing = alts.iter().filter(|a| check(a, v, at).is_ok()).count();
            if passing == 0 || (key == "oneOf" && passing > 1) {
                return fail(format!("{passing} alternatives of {key} match {v}"));
            }
        }
    }
    if let Some(obj) = v.as_object() {
        let props = s.get("properties").and_then(Value::as_object);
        for r in s
            .get("required")
            .and_then(Value::as_array)
            .into_iter()
            .flatten()
        {
            let r = r.as_str().unwrap_or_default();
            if !obj.contains_key(r) {
                return fail(format!("required field {r} missing"));
            }
        }
        for (k, x) in obj {
            match props.and_then(|p| p.get(k)) {
                Some(sub) => check(sub, x, &format!("{at}.{k}"))?,
                None if s.get("additionalProperties") == Some(&Value::Bool(false)) => {
                    return fail(format!("field {k} not allowed"));
                }
                None => {}
            }
        }
    }
    if let Some(items) = v.as_array() {
        if let Some(n) = s.get("minItems").and_then(Value::as_u64)
            && (items.len() as u64) < n
        {
            return fail(format!("{} items < {n}", items.len()));
        }
        if let Some(n) = s.get("maxItems").and_then(Value::as_u64)
            && (items.len() as u64) > n
        {
            return fail(format!("{} items > {n}", items.len()));
        }
        let prefix = s.get("prefixItems").and_then(Value::as_array);
        for (i, x) in items.iter().enumerate() {
            let sub = prefix.and_then(|p| p.get(i)).or_else(|| s.get("items"));
            if let Some(sub) = sub {
                check(sub, x, &format!("{at}[{i}]"))?;
            }
        }
    }
    Ok(())
}

/// `dyad demo --record` of the reference scenario in lock-step, secure (fresh credentials:
/// the demo records with the observer's); its JSON report.
fn demo(dir: &Path, file: &Path) -> Value {
    let out = dyad()
        // At most twice real time: a lock-step world runs 8–18× real time now that no
        // tick crosses the bus, and the recording (wall clock) would span under a second.
        .args(["demo", "--lockstep", "--max-real-time-factor", "2"])
        .args(["--json", "--no-trace", "--port"])
        .arg(dyad_bus::free_local_port().expect("a port").to_string())
        .arg("--scenario")
        .arg(format!(
            "{}/config/scenarios/two-pandas.toml",
            env!("CARGO_MANIFEST_DIR")
        ))
        .arg("--record")
        .arg(file)
        .current_dir(dir)
        .stderr(Stdio::inherit())
        .output()
        .expect("dyad demo runs");
    assert!(out.status.success(), "dyad demo --record failed");
    serde_json::from_slice(&out.stdout).expect("the demo's JSON report")
}

/// Issue 12, part 3: the demo's recording holds both arms' states, the team status, the
/// commands, the events and the simulator's status, each channel with its JSON Schema,
/// every message valid against it, log times nondecreasing, publish time = the header's
/// stamp; Python's reader sees the same; a replay onto a coordinator's bus delivers every
/// message, and the coordinator's own recording holds them.
#[test]
fn a_demo_recording_reads_back_validates_and_replays() {
    dyad_testkit::init_tracing("warn");
    let _alone = alone();
    let python = dyad_testkit::python(Path::new(env!("CARGO_MANIFEST_DIR")));
    let dir = ScratchDir::new("dyad-record-demo");
    let file = dir.0.join("run.mcap");
    let report = demo(&dir.0, &file);
    let sim_time = report["sim_time"].as_f64().expect("sim_time");
    let (messages, channels) = read(&file);
    let per_topic = counts(&messages);
    let key = |rest: &str| format!("dyad/{TEAM}/{rest}");
    let states = ["left", "right"].map(|a| key(&format!("partner/{a}/state")));
    let expected: Vec<(String, &str)> = vec![
        (states[0].clone(), "PartnerState"),
        (states[1].clone(), "PartnerState"),
        (key("team"), "TeamStatus"),
        (key("partner/right/gains"), "GainCommand"),
        (key("events"), "Event"),
        ("dyad/sim/dyad/status".into(), "SimStatus"),
    ];
    for (topic, name) in &expected {
        let m = messages
            .iter()
            .find(|m| &m.topic == topic)
            .unwrap_or_else(|| panic!("no {topic} in {per_topic:?}"));
        let (schema_name, encoding, doc) = m.schema.as_ref().expect("a schema");
        assert_eq!(schema_name, name, "{topic}");
        assert_eq!(encoding, "jsonschema", "{topic}");
        assert_eq!(m.encoding, "json", "{topic}");
        assert_eq!(
            doc["$schema"], "https://json-schema.org/draft/2020-12/schema",
            "{topic}"
        );
        assert_eq!(doc["type"], "object", "{topic}");
    }
    assert_eq!(channels, per_topic.len(), "one channel per topic seen");
    // The agents publish their state at 100 Hz of sim time (a lock-step run heard in
    // full: the observer's subscription drops nothing on loopback at this rate).
    for s in &states {
        let n = per_topic[s];
        assert!(
            n as f64 >= 0.8 * 100.0 * sim_time,
            "{n} states on {s} over {sim_time} s"
        );
    }
    let mut last = 0;
    for m in &messages {
        assert!(m.log_time >= last, "log times go back on {}", m.topic);
        last = m.log_time;
        if let Some((name, _, doc)) = &m.schema
            && let Err(e) = check(doc, &m.json, name)
        {
            panic!("{} does not match its schema: {e}", m.topic);
        }
        if m.topic.starts_with("dyad/") {
            let stamp = m.json["header"]["stamp"].as_f64().expect("a stamp");
            assert_eq!(m.publish_time, (stamp * 1e9).round() as u64, "{}", m.topic);
        }
    }
    // K_Px and the stiffness at the paths Foxglove plots, and the compensation timed.
    let right = messages
        .iter()
        .rev()
        .find(|m| m.topic == states[1])
        .expect("a right state");
    assert!(right.json["kp"][0][0].as_f64().expect("kp[0][0]") > 500.0);
    assert!(right.json["stiffness"][2][2].is_number());
    let latency = format!("dyad-record/{TEAM}/compensation_latency");
    let timed: Vec<&Recorded> = messages.iter().filter(|m| m.topic == latency).collect();
    assert!(
        !timed.is_empty(),
        "no compensation latency in {per_topic:?}"
    );
    for t in &timed {
        let l = t.json["latency_s"].as_f64().expect("latency_s");
        assert!((0.0..5.0).contains(&l), "latency {l} s");
        let by = t.json["applied_by"].as_str().expect("applied_by");
        assert!(by == "left" || by == "right", "applied by {by}");
    }

    // Python's reader: the same topics and counts, every message valid (jsonschema).
    let out = Command::new(&python)
        .arg(format!(
            "{}/tests/python/read_mcap.py",
            env!("CARGO_MANIFEST_DIR")
        ))
        .arg(&file)
        .stderr(Stdio::inherit())
        .output()
        .expect("read_mcap.py runs");
    assert!(out.status.success(), "read_mcap.py failed");
    let py: Value = serde_json::from_slice(&out.stdout).expect("read_mcap.py's JSON");
    let py_counts: BTreeMap<String, u64> =
        serde_json::from_value(py["topics"].clone()).expect("per-topic counts");
    assert_eq!(py_counts, per_topic, "Python's reader counts otherwise");
    assert_eq!(py["invalid"], 0, "{}", py["errors"]);
    assert_eq!(py["schemas"][&states[0]], "PartnerState");

    replay_onto_a_coordinator(&dir.0, &file, &per_topic);
}

/// A child we spawned, stopped with SIGTERM (as Ctrl-C would) and waited for.
fn terminate(child: &mut std::process::Child) -> std::process::ExitStatus {
    // SAFETY: kill(2) on a child we spawned and still own; no memory is touched.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
    }
    child.wait().expect("the child exits")
}

/// `dyad replay --speed 4` of the partner states and the simulator's status onto a fresh
/// bus (a `dyad router` child, which forwards for every session, so no put depends on
/// peers having found each other) where `dyad coordinator --record` runs: a subscriber of
/// ours and the coordinator's recording each hear every replayed message.
fn replay_onto_a_coordinator(dir: &Path, file: &Path, recorded: &BTreeMap<String, u64>) {
    let port = dyad_bus::free_local_port().expect("a port");
    let router_config = dir.join("router.toml");
    std::fs::write(
        &router_config,
        format!("[zenoh]\nmode = \"router\"\nlisten = [\"tcp/127.0.0.1:{port}\"]\nconnect = []\n"),
    )
    .expect("the router's config");
    let mut router = dyad()
        .args(["router", "--config"])
        .arg(&router_config)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("dyad router starts");
    let config = dir.join("coordinator.toml");
    std::fs::write(
        &config,
        format!(
            "team = \"{TEAM}\"\nsim_world = \"dyad\"\nexpected_partners = [\"left\", \"right\"]\n\
             [zenoh]\nmode = \"client\"\nlisten = []\nconnect = [\"tcp/127.0.0.1:{port}\"]\n"
        ),
    )
    .expect("the coordinator's config");
    let coordinator_file = dir.join("coordinator.mcap");
    let mut coordinator = dyad()
        .args(["coordinator", "--config"])
        .arg(&config)
        .arg("--record")
        .arg(&coordinator_file)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("dyad coordinator starts");
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let heard: Arc<Mutex<BTreeMap<String, u64>>> = Arc::default();
    let team_key = format!("dyad/{TEAM}/team");
    let (session, _subscriber) = rt.block_on(async {
        let settings = dyad_bus::ZenohSettings::client_of("127.0.0.1", port);
        let session = dyad_bus::open(&settings).await.expect("a session");
        let h = heard.clone();
        let sub = session
            .declare_subscriber("dyad/**")
            .callback(move |s| {
                let mut h = h.lock().expect("counts");
                *h.entry(s.key_expr().as_str().to_string()).or_default() += 1;
            })
            .await
            .expect("a subscriber");
        // The coordinator's status reaches us: it is up, its subscriptions declared.
        dyad_testkit::within("the coordinator's status", Duration::from_secs(30), async {
            while !heard.lock().expect("counts").contains_key(&team_key) {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
        .await;
        (session, sub)
    });
    let speed = 4.0;
    let out = dyad()
        .args(["replay", "--json", "--speed", "4", "--port"])
        .arg(port.to_string())
        .args(["--only", "dyad/*/partner/*/state", "--only", "dyad/sim/**"])
        .arg(file)
        .stderr(Stdio::inherit())
        .output()
        .expect("dyad replay runs");
    assert!(out.status.success(), "dyad replay failed");
    let summary: Value = serde_json::from_slice(&out.stdout).expect("the replay's JSON");
    let replayed: BTreeMap<String, u64> =
        serde_json::from_value(summary["topics"].clone()).expect("per-topic counts");
    let wanted: BTreeMap<String, u64> = recorded
        .iter()
        .filter(|(t, _)| {
            t.contains("/partner/") && t.ends_with("/state") || t.starts_with("dyad/sim/")
        })
        .map(|(t, n)| (t.clone(), *n))
        .collect();
    assert_eq!(replayed, wanted, "the replay published otherwise");
    // The spacing divided by 4: never faster (each put waits for its time), and far
    // quicker than the recorded span (loosely: a loaded host may lag).
    let (rec_s, wall_s) = (
        summary["recorded_s"].as_f64().expect("recorded_s"),
        summary["wall_s"].as_f64().expect("wall_s"),
    );
    assert!(rec_s > 1.0, "a recorded span of {rec_s} s");
    assert!(
        wall_s >= rec_s / speed * 0.99,
        "{wall_s} s for {rec_s} s at ×{speed}"
    );
    assert!(wall_s < rec_s, "{wall_s} s for {rec_s} s at ×{speed}");
    // Our subscriber heard every replayed message (the puts block, never drop).
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    loop {
        let h = heard.lock().expect("counts").clone();
        let ours: BTreeMap<String, u64> = h
            .into_iter()
            .filter(|(t, _)| wanted.contains_key(t))
            .collect();
        if ours == wanted {
            break;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "heard {ours:?}, replayed {wanted:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    rt.block_on(async {
        let _ = session.close().await;
    });
    // The coordinator stops on SIGTERM and finishes its recording: every replayed state
    // is in it, with its own team status.
    let status = terminate(&mut coordinator);
    assert!(status.success(), "the coordinator exited with {status}");
    terminate(&mut router);
    let (messages, _) = read(&coordinator_file);
    let theirs = counts(&messages);
    for (topic, n) in &wanted {
        assert_eq!(
            theirs.get(topic),
            Some(n),
            "{topic} in the coordinator's recording"
        );
    }
    assert!(theirs.get(&team_key).is_some_and(|n| *n > 0), "{theirs:?}");
}

/// `dyad sim --record`, stopped by SIGTERM while it waits for its arms: a finished file
/// with the simulator's own statuses.
#[test]
fn a_simulator_recording_is_finished_on_sigterm() {
    let _alone = alone();
    let dir = ScratchDir::new("dyad-record-sim");
    let file = dir.0.join("sim.mcap");
    let port = dyad_bus::free_local_port().expect("a port");
    let config = dir.0.join("sim.toml");
    std::fs::write(
        &config,
        format!(
            "scenario = \"{}/config/scenarios/two-pandas.toml\"\nstatus_rate = 50.0\n\
             [zenoh]\nlisten = [\"tcp/127.0.0.1:{port}\"]\nconnect = []\n",
            env!("CARGO_MANIFEST_DIR")
        ),
    )
    .expect("the simulator's config");
    let mut sim = recording("sim", &config, &file);
    // Its statuses reach a subscriber of ours: it is up and publishing.
    hear::<dyad_proto::messages::SimStatus>(port, "dyad/sim/dyad/status", 5);
    terminate(&mut sim);
    let (messages, _) = read(&file);
    let statuses: Vec<&Recorded> = messages
        .iter()
        .filter(|m| m.topic == "dyad/sim/dyad/status")
        .collect();
    assert!(statuses.len() >= 5, "{} statuses", statuses.len());
    let (name, _, doc) = statuses[0].schema.as_ref().expect("a schema");
    assert_eq!(name, "SimStatus");
    for s in &statuses {
        check(doc, &s.json, name).expect("a valid status");
    }
}

/// `dyad <role> --config CONFIG --record FILE` started.
fn recording(role: &str, config: &Path, file: &Path) -> std::process::Child {
    dyad()
        .args([role, "--config"])
        .arg(config)
        .arg("--record")
        .arg(file)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap_or_else(|e| panic!("dyad {role} starts: {e}"))
}

/// Waits until `count` messages on `key` reached a session of ours connected to `port`.
fn hear<T: dyad_proto::messages::Message>(port: u16, key: &str, count: usize) {
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    rt.block_on(async {
        let settings = dyad_bus::ZenohSettings {
            listen: vec![],
            ..dyad_bus::ZenohSettings::connect_to(port)
        };
        let session = dyad_bus::open(&settings).await.expect("a session");
        let mut messages = dyad_bus::subscribe::<T>(
            &session,
            key,
            Arc::new(dyad_proto::validate::RejectCounters::new()),
        )
        .await
        .expect("a subscriber");
        for _ in 0..count {
            dyad_testkit::within(key, Duration::from_secs(30), messages.recv())
                .await
                .expect("a message");
        }
        let _ = session.close().await;
    });
}

/// A recorder killed outright (SIGKILL: no summary written) leaves a file whose closed
/// chunks read back: the chunks are closed every second.
#[test]
fn a_killed_recorders_file_reads_up_to_its_last_closed_chunk() {
    let _alone = alone();
    let dir = ScratchDir::new("dyad-record-killed");
    let file = dir.0.join("killed.mcap");
    let port = dyad_bus::free_local_port().expect("a port");
    let config = dir.0.join("coordinator.toml");
    std::fs::write(
        &config,
        format!(
            "team = \"{TEAM}\"\nstatus_rate = 20.0\n\
             [zenoh]\nlisten = [\"tcp/127.0.0.1:{port}\"]\nconnect = []\n"
        ),
    )
    .expect("the coordinator's config");
    let mut coordinator = recording("coordinator", &config, &file);
    // 60 of its statuses (3 s at 20 Hz) reach us: it has recorded them too, and closed
    // chunks on the way.
    hear::<dyad_proto::messages::TeamStatus>(port, &format!("dyad/{TEAM}/team"), 60);
    coordinator.kill().expect("SIGKILL");
    let _ = coordinator.wait();
    let bytes = std::fs::read(&file).expect("the recording");
    assert!(
        mcap::Summary::read(&bytes).map_or(true, |s| s.is_none()),
        "a killed recorder wrote no summary"
    );
    let mut readable = 0;
    for m in mcap::MessageStream::new(&bytes).expect("an MCAP file's start") {
        match m {
            Ok(m) => {
                assert_eq!(m.channel.topic, format!("dyad/{TEAM}/team"));
                readable += 1;
            }
            Err(_) => break,
        }
    }
    // At least the first second's chunk: ≥ 20 statuses of the 60.
    assert!(readable >= 20, "{readable} statuses readable");
}

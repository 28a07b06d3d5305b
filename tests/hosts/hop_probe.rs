//! The raw hop across hosts (`dyad_bus::probe`), through the router with mTLS, against
//! loopback.

use super::*;

/// The raw hop ([`dyad_bus::probe`]), a joint state's size, one every `HOP_PERIOD` with
/// the control loop's QoS: across hosts (the simulator's host to the left arm's, each a
/// client of the router with its own credential, mTLS over QUIC, the access control
/// enforced), the same deployment on loopback (both clients in the router's own host), and
/// the probe's in-process loopback pair (peer TCP, no TLS: the network bench's
/// figure). p50/p90/p99 printed, not judged.
pub(super) fn hops(hosts: &mut Hosts, certs: &Path, mount: &[(&str, &str)]) {
    let dir = hosts.dir.clone();
    let router = rewrite(
        &root().join("config/zenoh/router.json5"),
        &dir,
        "router.json5",
        mount,
    );
    let sim = rewrite(&certs.join("sim.json5"), &dir, "sim.json5", mount);
    let left = rewrite(&certs.join("left.json5"), &dir, "left.json5", mount);
    let dyad = env!("CARGO_BIN_EXE_dyad");
    hosts.start(
        "router",
        "hop-router",
        &[dyad, "router", "--config", &path(&router)],
        &[],
    );
    let up = Instant::now();
    while !hosts.log("hop-router").contains("router up") {
        assert!(
            up.elapsed() < Duration::from_secs(20),
            "the router did not start:\n{}",
            hosts.log("hop-router")
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let exe = std::env::current_exe().expect("this test's binary");
    let exe = exe.to_str().expect("UTF-8");
    let mut measure = |tag: &str, from: &str, to: &str| -> Vec<Duration> {
        let out = dir.join(format!("hop-{tag}.json"));
        let n = HOPS.to_string();
        for (host, role, id, config) in
            [(to, "receive", "left", &left), (from, "send", "sim", &sim)]
        {
            let name = format!("hop-{tag}-{role}");
            hosts.start(
                host,
                &name,
                &[
                    exe,
                    "hop_on_its_host",
                    "--exact",
                    "--ignored",
                    "--nocapture",
                ],
                &[
                    ("DYAD_HOP_ROLE", role),
                    ("DYAD_HOP_ID", id),
                    ("DYAD_HOP_CONFIG", &path(config)),
                    ("DYAD_HOP_N", &n),
                    ("DYAD_HOP_OUT", &path(&out)),
                ],
            );
            if role == "receive" {
                // Subscribed before the sender starts (it also waits for a match).
                let ready = Instant::now();
                while !std::fs::read_to_string(dir.join(format!("{name}.out")))
                    .unwrap_or_default()
                    .contains("subscribed")
                {
                    assert!(
                        ready.elapsed() < Duration::from_secs(20),
                        "{name} never subscribed:\n{}",
                        hosts.log(&name)
                    );
                    std::thread::sleep(Duration::from_millis(20));
                }
            }
        }
        for role in ["send", "receive"] {
            let name = format!("hop-{tag}-{role}");
            let status = hosts
                .service(&name)
                .wait(Duration::from_secs(60))
                .unwrap_or_else(|| panic!("{name} did not end"));
            assert!(status.success(), "{name} failed:\n{}", hosts.log(&name));
        }
        let text = std::fs::read_to_string(&out).expect("the receiver's hops");
        let us: Vec<f64> = serde_json::from_str(&text).expect("hops as JSON");
        us.iter()
            .map(|u| Duration::from_secs_f64(u * 1e-6))
            .collect()
    };
    let across = measure("across", "sim", "left");
    let local = measure("loopback", "router", "router");
    for s in hosts.services.iter_mut().rev() {
        s.stop(Duration::from_secs(3));
    }
    hosts.services.clear();
    let payload = hop_payload();
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let pair = rt
        .block_on(dyad_bus::probe::hop(
            HOPS,
            HOP_PERIOD,
            &payload,
            dyad_bus::Qos::Command,
        ))
        .expect("the probe's loopback hops");
    let line = |what: &str, d: &[Duration]| {
        let p =
            |q: f64| dyad_bus::probe::percentile(d, q).map_or(f64::NAN, |x| x.as_secs_f64() * 1e6);
        println!(
            "hop {what}: n = {} of {HOPS}, p50 {:.1} µs, p90 {:.1} µs, p99 {:.1} µs",
            d.len(),
            p(50.0),
            p(90.0),
            p(99.0)
        );
    };
    println!(
        "raw hop, {} B (a joint state), one every {:?}, control-loop QoS:",
        payload.len(),
        HOP_PERIOD
    );
    line(
        "across hosts (sim → router → left, mTLS/QUIC, ACL)",
        &across,
    );
    line(
        "same deployment on loopback (both in the router's host)",
        &local,
    );
    line("in-process loopback pair (peer TCP, no TLS)", &pair);
    for (what, d) in [("across hosts", &across), ("loopback", &local)] {
        assert!(
            d.len() * 10 >= HOPS * 9,
            "{what}: only {} of {HOPS} hops arrived",
            d.len()
        );
    }
}

/// A joint state of a Panda as the simulator sends it, encoded.
pub(super) fn hop_payload() -> Vec<u8> {
    let arm = dyad_proto::Id::new("left").expect("id");
    let msg = dyad_proto::JointState {
        header: dyad_proto::Header::new(&arm, 1.234, 1234),
        arm: "left".into(),
        tick: 1234,
        sim_time: 1.234,
        q: vec![
            0.0123456, -0.3012345, 0.0012345, -2.2012345, 0.0001234, 2.0012345, 0.7851234,
        ],
        v: vec![1.2345e-4; 7],
        tau_ext: vec![0.123456; 7],
        repeated_in_a_row: 0,
    };
    dyad_proto::encode(&msg)
}

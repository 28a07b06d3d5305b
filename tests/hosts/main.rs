//! dyad across hosts (issue 12, parts 1 and 2): one Linux network namespace per host —
//! router, coordinator, left arm, right arm, simulator, and an observer of this test's —
//! each joined by a veth link to a bridge in a namespace of its own (the switch), on a
//! private subnet that never leaves the namespaces. The real services run there with the
//! shipped compose configs (`config/compose/*`, `config/zenoh/router.json5`) and the
//! credentials compose's `certs` service makes: every link mutual TLS over QUIC, the
//! access control enforced at Zenoh's own router (`dyad router`). Only the paths differ
//! (the certificates' directory, the scenario's): `quic/router:7447` resolves through the
//! namespace's own `/etc/hosts` (`ip netns exec` binds `/etc/netns/<ns>/hosts` over it),
//! so the router's certificate is checked against the name "router" as compose has it.
//!
//! Three runs and a hop. A, the two-Panda reference lengthened to 20 s with the simulator
//! in lock-step (the one setting changed, asserted): the weakening at 2 s compensated (the
//! load back within 1 µm of what the plan says its binding bounds cost, the compensation latency across hosts measured), then at 5 s
//! the coordinator's link cut for 0.5 s (`ip link set … down` at the switch): the agents
//! keep their gains and control, each raises the coordinator-lost alarm (within 200 ms),
//! and the coordinator resumes with its epoch without a gain jump. B, the reference
//! lengthened to 20 s in real time, the coordinator compensating for a lost robot
//! (`lost_robot = "compensate"`, declared): at 2.5 s the left arm's team link cut for 2 s.
//! Each arm's robot link (libfranka's FCI to the simulator's served arm) is a cable of its
//! own between its host and the simulator's, never the switch, as a Franka's: the left arm
//! keeps its ticks (no torque repeated, no safe hold) while the coordinator's
//! partner-silent alarm and the left agent's coordinator-lost alarm come before the link
//! returns, the right arm is commanded and applies stiffer gains while the left is silent,
//! and is relaxed once the left is heard again (the torques the simulator repeated are
//! printed: in real time they measure this shared host's scheduling). C, real time with
//! every config as shipped, 1 s, no cut: a smoke check, the torques the simulator repeated
//! and the safe holds printed. Then the raw hop (`dyad_bus::probe`) across hosts,
//! through the router with mTLS as deployed, against loopback: p50/p90/p99 printed. The
//! delays and the load's largest excursions are printed; no timing is asserted.
//!
//! Needs root and `ip netns` (CI runs as root); without them it says why and passes.
//! Namespace names carry the test's pid and are removed on every exit, panics included,
//! as are those a crashed earlier run of this test left behind.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{Value, json};

mod checks;
mod hop_probe;
mod netns;
mod observe;
mod runs;

use checks::*;
use hop_probe::*;
use netns::*;
use observe::*;
use runs::*;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Namespace prefixes of this test: hosts `dyad-h<pid>-<host>`, the switch
/// `dyad-sw-<pid>`.
const HOST_PREFIX: &str = "dyad-h";
const SWITCH_PREFIX: &str = "dyad-sw-";
/// The hosts and their addresses on the private subnet.
const HOSTS: [(&str, &str); 6] = [
    ("router", "10.47.0.1"),
    ("coordinator", "10.47.0.2"),
    ("left", "10.47.0.3"),
    ("right", "10.47.0.4"),
    ("sim", "10.47.0.5"),
    ("observer", "10.47.0.6"),
];
/// Each arm's robot link (the arm's host to the simulator's): 10.48.<n>.3 ↔ 10.48.<n>.2.
const ROBOT_LINKS: [(&str, u8); 2] = [("left", 1), ("right", 2)];
/// Where compose mounts the credentials, as the shipped configs name them.
const MOUNT: &str = "/etc/dyad/certs";
/// Runs A and B: the reference scenario lengthened to this (s): in lock-step the world
/// runs 5–18× real time, and the run must outlast the coordinator's cut.
const LONG: f64 = 20.0;
/// The coordinator's link is cut at this sim time (s) of run A, the left arm's host at
/// this one of run B (the reference, 4 s),
/// for `COORDINATOR_CUT` and `ARM_CUT`.
const COORDINATOR_CUT_AT: f64 = 5.0;
const ARM_CUT_AT: f64 = 2.5;
const COORDINATOR_CUT: Duration = Duration::from_millis(500);
/// Run B (real time): the left arm's team link is down this long (wall; its robot link
/// stays up).
const ARM_CUT: Duration = Duration::from_secs(2);
/// Run C (real time, the configs as shipped): the reference's first this many seconds.
const SMOKE: f64 = 1.0;
/// Hops timed across hosts and on loopback, one every `HOP_PERIOD` (the control rate).
const HOPS: usize = 2000;
const HOP_PERIOD: Duration = Duration::from_millis(1);

/// The runs (see the module's comment).
#[test]
fn hosts_as_namespaces_compensate_and_survive_partitions() {
    if let Some(why) = unsupported() {
        println!("skipped: {why}");
        return;
    }
    let dyad = env!("CARGO_BIN_EXE_dyad");
    let dir = std::env::temp_dir().join(format!("dyad-hosts-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    println!("logs in {}", dir.display());

    // The credentials, as compose's `certs` service makes them (its command, verbatim but
    // for the directory).
    let certs = dir.join("certs");
    let certs_s = path(&certs);
    let made = Command::new(dyad)
        .args(["certs", "init", &certs_s, "--router", "router"])
        .args([
            "--listen",
            "0.0.0.0",
            "--san",
            "router",
            "--paths-as",
            MOUNT,
        ])
        .output()
        .expect("dyad certs init");
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    let mount = [(MOUNT, certs_s.as_str())];
    let compose = root().join("config/compose");
    let shipped = |n: &str| compose.join(format!("{n}.toml"));
    let configs = |tag: &str, sim_swaps: &[(&str, &str)], coordinator_swaps: &[(&str, &str)]| {
        let mut coordinator = vec![(MOUNT, certs_s.as_str())];
        coordinator.extend_from_slice(coordinator_swaps);
        Configs {
            router: rewrite(
                &root().join("config/zenoh/router.json5"),
                &dir,
                "router.json5",
                &mount,
            ),
            // The read-only identity compose leaves in the credentials.
            observer: rewrite(
                &certs.join("observer.json5"),
                &dir,
                "observer.json5",
                &mount,
            ),
            coordinator: rewrite(
                &shipped("coordinator"),
                &dir,
                &format!("{tag}-coordinator.toml"),
                &coordinator,
            ),
            left: rewrite(&shipped("agent-left"), &dir, "agent-left.toml", &mount),
            right: rewrite(&shipped("agent-right"), &dir, "agent-right.toml", &mount),
            sim: rewrite(&shipped("sim"), &dir, &format!("{tag}-sim.toml"), sim_swaps),
        }
    };

    let mut hosts = Hosts::new(dir.clone());
    // The name "router" resolves in every host to the router's address.
    let resolved = Command::new("ip")
        .args([
            "netns",
            "exec",
            &hosts.ns("left"),
            "getent",
            "hosts",
            "router",
        ])
        .output()
        .expect("getent");
    assert!(
        String::from_utf8_lossy(&resolved.stdout).starts_with("10.47.0.1 "),
        "router resolves to {:?}",
        String::from_utf8_lossy(&resolved.stdout)
    );

    // Run A, lock-step: the reference lengthened to 20 s, the coordinator cut at 5 s.
    let reference = std::fs::read_to_string(root().join("config/scenarios/two-pandas.toml"))
        .expect("the reference scenario");
    assert!(reference.contains("duration = 4.0 "));
    let long = dir.join("two-pandas-10s.toml");
    std::fs::write(
        &long,
        reference.replacen("duration = 4.0 ", &format!("duration = {LONG} "), 1),
    )
    .expect("the scenario");
    let long_s = path(&long);
    let a = run(
        &mut hosts,
        &configs(
            "a",
            &[
                (MOUNT, &certs_s),
                ("../scenarios/two-pandas.toml", &long_s),
                ("lockstep = false", "lockstep = true"),
            ],
            &[],
        ),
        "a",
        &[("coordinator", COORDINATOR_CUT_AT, COORDINATOR_CUT)],
    );
    coordinator_cut(&a);

    // Run B, real time, the coordinator compensating for a lost robot (its one setting):
    // the reference lengthened to 20 s, the left arm's team link cut at 2.5 s for 2 s (its
    // robot link, a cable of its own, stays up).
    let b = run(
        &mut hosts,
        &configs(
            "b",
            &[(MOUNT, &certs_s), ("../scenarios/two-pandas.toml", &long_s)],
            &[(
                "sim_world = \"dyad\"",
                "sim_world = \"dyad\"\n\n[policy]\nlost_robot = \"compensate\"",
            )],
        ),
        "b",
        &[("left", ARM_CUT_AT, ARM_CUT)],
    );
    arm_cut(&b);

    // Run C, real time, every config as shipped (the paths aside): the reference's first
    // second, no cut — a smoke check of the real-time path across hosts.
    let smoke = dir.join("two-pandas-smoke.toml");
    std::fs::write(
        &smoke,
        reference.replacen("duration = 4.0 ", &format!("duration = {SMOKE:.1} "), 1),
    )
    .expect("the scenario");
    let c = run(
        &mut hosts,
        &configs(
            "c",
            &[
                (MOUNT, &certs_s),
                ("../scenarios/two-pandas.toml", &path(&smoke)),
            ],
            &[],
        ),
        "c",
        &[],
    );
    real_time(&c);

    // The raw hop, across hosts and on loopback.
    hops(&mut hosts, &certs, &mount);
    drop(hosts);
    let _ = std::fs::remove_dir_all(&dir);
}

/// One end of [`hops`], run by it in a host's namespace (`--ignored`): `DYAD_HOP_ROLE`
/// `send` or `receive`, as `DYAD_HOP_ID` with the Zenoh config `DYAD_HOP_CONFIG`, on the
/// left arm's joint-state key (the simulator may put it, every role read it);
/// `DYAD_HOP_N` timed hops after the probe's warm-up; the receiver writes them (µs, JSON)
/// to `DYAD_HOP_OUT`.
#[test]
#[ignore = "run by hosts_as_namespaces_compensate_and_survive_partitions on a host"]
fn hop_on_its_host() {
    let (Ok(role), Ok(id), Ok(config), Ok(n), Ok(out)) = (
        std::env::var("DYAD_HOP_ROLE"),
        std::env::var("DYAD_HOP_ID"),
        std::env::var("DYAD_HOP_CONFIG"),
        std::env::var("DYAD_HOP_N"),
        std::env::var("DYAD_HOP_OUT"),
    ) else {
        println!("a helper of hosts_as_namespaces_compensate_and_survive_partitions: no hops");
        return;
    };
    let n: usize = n.parse().expect("DYAD_HOP_N");
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    rt.block_on(async {
        let settings = dyad_bus::ZenohSettings {
            config_file: Some(PathBuf::from(config)),
            ..dyad_bus::ZenohSettings::default()
        };
        let session = dyad_bus::open_as(&settings, &id).await.expect("a session");
        let world = dyad_proto::keys::Id::new("dyad").expect("world");
        let arm = dyad_proto::keys::Id::new("left").expect("arm");
        let key = dyad_proto::keys::joint_state(&world, &arm);
        if role == "receive" {
            let sink = dyad_bus::probe::receive_hops(&session, &key, n)
                .await
                .expect("the receiver");
            println!("subscribed");
            // Until all arrived, or none for 3 s once they started (60 s at most).
            let total = dyad_bus::probe::WARMUP + n;
            let end = Instant::now() + Duration::from_secs(60);
            let (mut last, mut since) = (0, Instant::now());
            while sink.received() < total && Instant::now() < end {
                tokio::time::sleep(Duration::from_millis(50)).await;
                let got = sink.received();
                if got != last {
                    (last, since) = (got, Instant::now());
                } else if got > 0 && since.elapsed() > Duration::from_secs(3) {
                    break;
                }
            }
            let us: Vec<f64> = sink.hops().iter().map(|d| d.as_secs_f64() * 1e6).collect();
            std::fs::write(&out, serde_json::to_string(&us).expect("JSON")).expect("write");
            println!("received {} of {total}", sink.received());
        } else {
            dyad_bus::probe::send_hops(
                &session,
                &key,
                n,
                HOP_PERIOD,
                &hop_payload(),
                dyad_bus::Qos::Command,
            )
            .await
            .expect("the sender");
        }
        let _ = session.close().await;
    });
}

/// The observer host of [`hosts_as_namespaces_compensate_and_survive_partitions`], run by
/// it in the observer's namespace (`--ignored`, with `DYAD_HOSTS_OBSERVER` = its Zenoh
/// config and `DYAD_HOSTS_OUT` = where to write): the observer's credential, a client of
/// the router; every event, partner state and team status heard, one JSON line each with
/// its arrival time (UNIX s — one clock for every namespace of a machine).
#[test]
#[ignore = "run by hosts_as_namespaces_compensate_and_survive_partitions on its observer host"]
fn observer_on_its_host() {
    use dyad_proto::messages::{Event, GainCommand, PartnerState, TeamStatus};
    use std::io::Write;
    let (Ok(config), Ok(out)) = (
        std::env::var("DYAD_HOSTS_OBSERVER"),
        std::env::var("DYAD_HOSTS_OUT"),
    ) else {
        println!(
            "a helper of hosts_as_namespaces_compensate_and_survive_partitions: nothing to observe"
        );
        return;
    };
    let file = std::fs::File::create(&out).expect("the observer's output");
    let mut out = std::io::LineWriter::new(file);
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    rt.block_on(async {
        let settings = dyad_bus::ZenohSettings {
            config_file: Some(PathBuf::from(config)),
            ..dyad_bus::ZenohSettings::default()
        };
        let session = dyad_bus::open_as(&settings, "observer")
            .await
            .expect("the observer's session");
        let team = dyad_proto::keys::Id::team("two-pandas").expect("team");
        let counters = std::sync::Arc::new(dyad_proto::validate::RejectCounters::new());
        let mut events =
            dyad_bus::subscribe_with::<Event>(&session, &dyad_proto::keys::events(&team), dyad_bus::SubscribeOptions::new(counters.clone()).capacity(8192))
                .await
                .expect("events");
        let mut states = dyad_bus::subscribe_with::<PartnerState>(
            &session,
            &dyad_proto::keys::all_partner_states(&team),
            dyad_bus::SubscribeOptions::new(counters.clone()).capacity(8192),
        )
        .await
        .expect("states");
        let mut statuses = dyad_bus::subscribe_with::<TeamStatus>(
            &session,
            &dyad_proto::keys::team_status(&team),
            dyad_bus::SubscribeOptions::new(counters.clone()).capacity(8192),
        )
        .await
        .expect("statuses");
        let mut gains = dyad_bus::subscribe_with::<GainCommand>(
            &session,
            &dyad_proto::keys::all_partner_gains(&team),
            dyad_bus::SubscribeOptions::new(counters.clone()).capacity(8192),
        )
        .await
        .expect("gain commands");
        let mut write = |v: Value| {
            writeln!(out, "{v}").expect("write");
        };
        write(json!({"k": "ready", "t": dyad_proto::unix_now()}));
        loop {
            tokio::select! {
                Some(e) = events.recv() => {
                    let e = e.msg;
                    write(json!({
                        "k": "event", "t": dyad_proto::unix_now(), "kind": e.kind, "partner": e.partner,
                        "sender": e.header.sender, "stamp": e.header.stamp,
                        "message": e.message, "data": e.data,
                    }));
                }
                Some(s) = states.recv() => {
                    let s = s.msg;
                    let kp: Vec<f64> = s.kp.map(|k| (0..6).map(|i| k[i][i]).collect()).unwrap_or_default();
                    write(json!({
                        "k": "state", "t": dyad_proto::unix_now(), "sender": s.header.sender,
                        "seq": s.header.seq, "stamp": s.header.stamp, "kp": kp,
                        "safe_hold": s.safe_hold,
                        "applied": s.applied_command.map(|c| [c.epoch, c.command_id]),
                    }));
                }
                Some(g) = gains.recv() => {
                    let g = g.msg;
                    let kp: Vec<f64> = (0..6).map(|i| g.kp[i][i]).collect();
                    write(json!({
                        "k": "gains", "t": dyad_proto::unix_now(), "target": g.target,
                        "epoch": g.epoch, "command_id": g.command_id, "kp": kp,
                        "ramp_start": g.ramp_start, "ramp_duration": g.ramp_duration,
                    }));
                }
                Some(s) = statuses.recv() => {
                    let s = s.msg;
                    write(json!({
                        "k": "status", "t": dyad_proto::unix_now(), "epoch": s.epoch,
                        "alarms": s.alarms.iter().map(|a| (a.kind, a.partner.clone())).collect::<Vec<_>>(),
                    }));
                }
                else => break,
            }
        }
    });
}

//! The networked system decides as the offline runner does: every shipped scenario, and
//! the measured gain pairs against their predictions.

use super::*;

/// `dyad scenario run --json` of scenario file `path` (the offline runner), with `extra`
/// arguments.
pub(super) fn offline(path: &str, extra: &[&str]) -> Value {
    let out = dyad()
        .args(["scenario", "run", "--json", path])
        .args(extra)
        .stderr(Stdio::inherit())
        .output()
        .expect("dyad scenario run runs");
    assert!(out.status.success(), "scenario run {path} failed");
    serde_json::from_slice(&out.stdout).expect("scenario run prints JSON")
}

/// The coordinator's command lead of the comparison (s of sim time): a compensation takes
/// effect this long after its cause, so that a coordinator slowed by a loaded machine
/// still gives the result the offline runner computes. Lock-step does not wait for the
/// coordinator: on this 2-core machine its answer took up to ≈ 35 ms of wall time with
/// TLS at a real-time factor of 1.3 (≈ 45 ms of sim time), and a 50 ms lead left the
/// unannounced ramp's compensation late in 3 runs of 4 (1.25–1.56 µm over the network
/// against 1.12 µm offline). The scenarios' own lead (3 ms) is what a quiet machine
/// answers within; the comparison must not depend on the machine's load (the demos here
/// step at most twice real time: [`demo`]).
pub(super) const LEAD: &str = "0.2";

/// Offline and networked runs of one scenario decide the same: each phase's deviation
/// within 20 nm, each gain event's largest excursion within 10 % (or 40 nm), and each
/// arm's steepest torque rate within 5 % (and no tick over a Panda's limit). Returns the
/// largest phase difference (m).
pub(super) fn agree(name: &str) -> f64 {
    let net = demo(name, &["--no-trace", "--command-lead", LEAD]);
    let off = offline(&scenario(name), &["--command-lead", LEAD]);
    let (pn, po) = (
        net["phases"].as_array().expect("phases"),
        off["phases"].as_array().expect("phases"),
    );
    assert_eq!(pn.len(), po.len(), "{name}: phases");
    let mut worst = 0.0_f64;
    for (a, b) in pn.iter().zip(po) {
        let d = dist(vec3(&a["deviation"]), vec3(&b["deviation"]));
        worst = worst.max(d);
        // 20 nm: a networked run's joint states differ from the runner's in the last
        // digits (the f32 positions of the FCI dither across an ulp), so the plans where
        // a bound binds differ by what that changes (seen: 0.7 nm in
        // two-pandas-asymmetric-b, 0.4 nm in -c; a 1e-13 rad nudge moves the load ≤ 5 nm
        // offline, crates/offline/tests/scenarios.rs). With a person, up to 3.5 nm on a
        // loaded host, once each plan is made from the team of one instant
        // (docs/decisions.md §Ramp timing).
        assert!(
            d < 2e-8,
            "{name}: the phase from {} s differs by {:.4} µm; {}",
            a["from"],
            d * 1e6,
            plans_differ(&net, &off)
        );
    }
    let (en, eo) = (
        net["events"].as_array().expect("events"),
        off["events"].as_array().expect("events"),
    );
    assert_eq!(en.len(), eo.len(), "{name}: events");
    for (a, b) in en.iter().zip(eo) {
        let (x, y) = (
            a["max_excursion"].as_f64().expect("max_excursion"),
            b["max_excursion"].as_f64().expect("max_excursion"),
        );
        println!(
            "{name}: event at {} s moves the load {:.4} µm over the network, {:.4} µm offline",
            a["at"],
            x * 1e6,
            y * 1e6
        );
        // 10 %, and an excursion is the difference of two positions that each agree
        // within the phases' 20 nm (seen: two-pandas-weave's 7 s event, 2.49 nm over the
        // network, 2.20 nm offline).
        assert!(
            (x - y).abs() <= 0.1 * x.max(y) + 2.0 * 2e-8,
            "{name}: the event at {} s: {x:e} m over the network, {y:e} m offline",
            a["at"]
        );
    }
    // The torques the simulator stepped each arm with are the runner's: within a real
    // Panda's rate limit, and as steep.
    let (an, ao) = (
        net["arms"].as_array().expect("the demo's arms"),
        off["arms"].as_array().expect("arms"),
    );
    assert_eq!(an.len(), ao.len(), "{name}: arms");
    let largest = |a: &Value| {
        a["max_torque_rate"]
            .as_array()
            .expect("max_torque_rate")
            .iter()
            .map(|x| x.as_f64().expect("a rate"))
            .fold(0.0, f64::max)
    };
    for (a, b) in an.iter().zip(ao) {
        let (x, y) = (largest(a), largest(b));
        println!(
            "{name}: {} stepped at up to {x:.1} N·m/s over the network, {y:.1} N·m/s offline",
            a["name"]
        );
        assert_eq!(a["name"], b["name"]);
        assert_eq!(a["ticks_over_rate_limit"], 0, "{name}: {a}");
        assert_eq!(b["ticks_over_rate_limit"], 0, "{name}: {b}");
        assert!(
            (x - y).abs() <= 0.05 * x.max(y) + 1.0,
            "{name}: {} at {x} N·m/s over the network, {y} offline",
            a["name"]
        );
    }
    println!("{name}: phases agree within {:.5} µm", worst * 1e6);
    worst
}

/// Where the networked run's plans (`dyad demo`'s `compensations`) differ from the
/// offline runner's: their count, and the first few whose instant or ramp start is off.
fn plans_differ(net: &Value, off: &Value) -> String {
    let plans = |r: &Value| -> Vec<(f64, f64)> {
        r["compensations"]
            .as_array()
            .map(|a| {
                a.iter()
                    .map(|c| {
                        let f = |k: &str| c[k].as_f64().unwrap_or(f64::NAN);
                        (f("at"), f("ramp_start"))
                    })
                    .collect()
            })
            .unwrap_or_default()
    };
    let (n, o) = (plans(net), plans(off));
    let off_by: Vec<String> = n
        .iter()
        .zip(&o)
        .enumerate()
        .filter(|(_, (a, b))| !((a.0 - b.0).abs() < 1e-6 && (a.1 - b.1).abs() < 1e-6))
        .take(3)
        .map(|(k, (a, b))| {
            format!(
                "plan {k}: at {:.4} s, ramp from {:.4} s over the network; {:.4} s, {:.4} s offline",
                a.0, a.1, b.0, b.1
            )
        })
        .collect();
    format!(
        "{} plans over the network, {} offline; {}",
        n.len(),
        o.len(),
        if off_by.is_empty() {
            "every plan at the same instant and ramp start".to_string()
        } else {
            off_by.join("; ")
        }
    )
}

/// One decision engine (issue 9): every shipped scenario, run offline (`dyad scenario
/// run`) and over the network (`dyad demo --lockstep`), ends each phase at the same
/// deviation (within 20 nm) and moves the load as far at each event (within 10 %, or
/// 40 nm):
/// the runner drives the daemons' own state machines and models the coordinator's
/// detection and latency. (The six gain pairs are compared in `gain_pairs_…`.)
#[test]
fn every_shipped_scenario_is_decided_the_same_offline_and_over_the_network() {
    let _serial = serial();
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/scenarios");
    let names: Vec<String> = dyad_scenario::Scenario::files_in(&dir)
        .expect("the scenarios")
        .iter()
        .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .collect();
    assert!(names.len() >= 8, "{names:?}");
    for name in &names {
        agree(name);
    }
}

/// a. The six gain pairs of the reference scenario: the deviation measured over the
/// network matches the full team model built from what the agents publish, and the
/// paper's position-only form misses it by more than 0.1 mm.
#[test]
fn gain_pairs_measured_vs_predicted() {
    let _serial = serial();
    for pair in [
        "500-500", "250-250", "500-250", "250-500", "750-250", "250-750",
    ] {
        let name = format!("gain-pairs/two-pandas-{pair}.toml");
        let r = demo(&name, &["--no-trace"]);
        let off = offline(&scenario(&name), &[]);
        let loaded = &r["phases"][1];
        let d = dist(
            vec3(&loaded["deviation"]),
            vec3(&off["phases"][1]["deviation"]),
        );
        assert!(d < 1e-8, "{pair}: offline and networked differ by {d:e} m");
        let measured = vec3(&loaded["deviation"]);
        let predicted = vec3(&loaded["predicted"]);
        let paper = vec3(&loaded["predicted_paper"]);
        assert!(measured[2] < -3e-3, "{pair}: {measured:?}");
        assert!(
            dist(measured, predicted) < 60e-6,
            "{pair}: {:e}",
            dist(measured, predicted)
        );
        assert!(
            dist(measured, paper) > 100e-6,
            "{pair}: paper's form {:e}",
            dist(measured, paper)
        );
    }
}

//! Compensation over the network: a weakening, a second weakening of the compensating
//! arm, a tiring person, each answered by the networked system as the physics says.

use super::*;

/// b. The weakening run over the network: the load is back within 1 µm after the left
/// arm weakens, because the coordinator stiffened the right one; the compensation latency
/// is reported. Without compensation (a monitor-only coordinator) the same weakening
/// moves the load by ≈ 1.9 mm; with it, by at most 5 % of that (from the sim-time trace).
#[test]
fn weakening_is_compensated_over_the_network() {
    let _serial = serial();
    let r = demo("two-pandas.toml", &[]);
    let phases = r["phases"].as_array().expect("phases");
    assert_eq!(phases.len(), 3);
    let before = vec3(&phases[1]["deviation"]);
    let after = vec3(&phases[2]["deviation"]);
    assert!(before[2] < -3e-3, "the load sags: {before:?}");
    // The plan's binding bound (the right arm's ω_max: the plan says 0.5–1.8 µm) costs
    // the load a few micrometres of the 1.9 mm it would move uncompensated.
    assert!(
        dist(before, after) < 5e-6,
        "moved {:e} m after the event",
        dist(before, after)
    );
    let right = &phases[2]["gains"]["right"];
    assert!(
        right[5][5].as_f64().unwrap_or(0.0) > 1000.0,
        "the right arm stiffened: {right}"
    );
    let latency = r["compensation_latency_s"].as_array().expect("latencies");
    assert!(!latency.is_empty());
    // Each timed compensation is split into the stages its coordinator and agent timed:
    // all there and none negative. (Their sum is not held to the latency the demo heard:
    // a busy listener that hears the cause late measures less than the chain took.)
    let stages = r["compensation_stages_us"].as_array().expect("stages");
    assert_eq!(stages.len(), latency.len(), "{stages:?}");
    for (s, l) in stages.iter().zip(latency) {
        // Every stage a process timed (`network` is what they leave, and may be < 0).
        for k in dyad_record::Stages::NAMES
            .into_iter()
            .filter(|k| *k != "network")
        {
            let v = s[k].as_f64().unwrap_or(-1.0);
            assert!(v >= 0.0, "{k} in {s}");
        }
        assert!(
            s["coordinator_decided"].as_f64().unwrap_or(0.0) > 0.0,
            "{s}"
        );
        let total = l.as_f64().unwrap_or(0.0) * 1e6;
        assert!(
            (s["total"].as_f64().unwrap_or(0.0) - total).abs() < 1e-3,
            "{s}"
        );
    }
    assert_eq!(r["compensated"], Value::Bool(true));
    assert!(
        trace(&r).len() > 700,
        "the trace covers the 4 s run every 5 ms"
    );
    // Every sample carries the 7 torques each arm was stepped with, within a Panda's
    // effort limits (87 N·m at most), as `scenario run`'s trace does.
    let samples = r["trace"].as_array().expect("trace");
    for s in samples {
        for arm in ["left", "right"] {
            let tau = s["tau"][arm].as_array().expect("tau per arm");
            assert_eq!(tau.len(), 7, "{s}");
            assert!(
                tau.iter()
                    .all(|t| t.as_f64().is_some_and(|t| t.abs() <= 87.0)),
                "{s}"
            );
        }
    }
    assert!(
        samples
            .iter()
            .any(|s| s["tau"]["left"][1].as_f64().is_some_and(|t| t.abs() > 1.0)),
        "gravity is held: the shoulder's torque is not zero"
    );

    let alone = demo("two-pandas.toml", &["--no-compensation", "--no-trace"]);
    assert_eq!(alone["compensated"], Value::Bool(false));
    assert!(
        alone["trace"].as_array().is_some_and(|t| t.is_empty()),
        "--no-trace leaves the trace out"
    );
    let excursion = |r: &Value| {
        let e = &r["events"][0];
        assert_eq!(e["robot"], "left");
        assert_eq!(e["at"].as_f64(), Some(2.0));
        e["max_excursion"].as_f64().expect("max_excursion")
    };
    let (with, without) = (excursion(&r), excursion(&alone));
    println!(
        "two-pandas over the network: the weakening moves the load {:.4} µm compensated, {:.1} µm without",
        with * 1e6,
        without * 1e6
    );
    assert!(
        without > 1e-3,
        "without compensation the load moves: {without:e} m"
    );
    assert!(
        with <= 0.05 * without,
        "compensated {with:e} m vs uncompensated {without:e} m"
    );
    let right = &alone["phases"][2]["gains"]["right"];
    assert_eq!(
        right[5][5].as_f64(),
        Some(500.0),
        "nobody stiffened: {right}"
    );
}

/// Two weakenings of different partners over the network (issue 9): the left arm's
/// unannounced ramp, then an announced step of the right arm, which was compensating it.
/// Each phase ends within 1 µm of the loaded one and each event moves the load at most
/// 5 % of what it moves without compensation (the second used to move it 3× more than
/// that: the step erased the right arm's compensation and nobody was left to make it up).
#[test]
fn a_second_weakening_of_the_compensating_arm_is_compensated_over_the_network() {
    let _serial = serial();
    let name = "two-pandas-sequential.toml";
    let r = demo(name, &["--no-trace"]);
    let alone = demo(name, &["--no-compensation", "--no-trace"]);
    let phases = r["phases"].as_array().expect("phases");
    assert_eq!(phases.len(), 4);
    let loaded = vec3(&phases[1]["deviation"]);
    for p in &phases[2..] {
        let moved = dist(loaded, vec3(&p["deviation"]));
        assert!(
            moved < 1e-6,
            "the phase from {} s ends {moved:e} m off",
            p["from"]
        );
    }
    for k in 0..2 {
        let with = r["events"][k]["max_excursion"]
            .as_f64()
            .expect("max_excursion");
        let without = alone["events"][k]["max_excursion"]
            .as_f64()
            .expect("max_excursion");
        println!(
            "{name} event {k} over the network: {:.3} µm compensated, {:.1} µm without",
            with * 1e6,
            without * 1e6
        );
        assert!(
            without > 1e-4,
            "event {k}: uncompensated it moved {without:e} m"
        );
        assert!(
            with <= 0.05 * without,
            "event {k}: compensated {with:e} m vs uncompensated {without:e} m"
        );
    }
}

/// c. A robot and a simulated person whose stiffness fatigues under the load (from
/// `human.fatigue.start`, 1 s): the coordinator stiffens the robot as the person's
/// estimate falls, so over the whole loaded fatigue period the deviation stays within 2 %
/// of where it was when the tiring began; a monitor-only coordinator lets it drift by
/// more (offline ≈ 17 %: 1.7 mm of 9.8 mm).
#[test]
fn a_tiring_human_is_compensated_over_the_network() {
    let _serial = serial();
    let file = dyad_scenario::Scenario::load(std::path::Path::new(&scenario("robot-human.toml")))
        .expect("scenario");
    let t0 = file.file.human.as_ref().expect("a human").fatigue.start;
    // Largest ‖δ(t) − δ(t₀)‖ for t ≥ t₀, and ‖δ(t₀)‖ (m).
    let drift = |r: &Value| {
        let samples = trace(r);
        let from = samples
            .iter()
            .position(|(t, _)| *t >= t0 - 1e-9)
            .expect("the trace reaches the fatigue start");
        let d0 = samples[from].1;
        let max = samples[from..]
            .iter()
            .map(|(_, d)| dist(*d, d0))
            .fold(0.0, f64::max);
        assert!(
            samples.last().is_some_and(|(t, _)| *t > 7.99),
            "the trace covers the run"
        );
        (max, norm(d0))
    };
    // The person's estimate follows the simulator's time (the hand's force it reads), so
    // the demo's usual pace (at most 2× real time) holds for it too.
    let r = demo("robot-human.toml", &[]);
    let (with, d0) = drift(&r);
    // The team model from what the robot and the person's estimate publish, at the
    // current configuration, predicts where the load ended (offline: 24 µm).
    let loaded = &r["phases"][1];
    let miss = dist(vec3(&loaded["deviation"]), vec3(&loaded["predicted"]));
    assert!(miss < 100e-6, "predicted vs measured: {miss:e} m");
    let alone = demo("robot-human.toml", &["--no-compensation"]);
    let (without, d0_alone) = drift(&alone);
    println!(
        "robot-human over the network, from t = {t0} s (|δ| = {:.4} mm): drift {:.1} µm compensated, {:.1} µm without",
        d0 * 1e3,
        with * 1e6,
        without * 1e6
    );
    assert!(d0 > 3e-3, "the load sags before the person tires: {d0:e} m");
    assert!(
        (d0 - d0_alone).abs() < 1e-6 * d0,
        "same start: {d0} vs {d0_alone}"
    );
    assert!(
        with <= 0.02 * d0,
        "compensated: drifted {with:e} m of {d0:e} m"
    );
    assert!(
        without > 0.02 * d0,
        "uncompensated: drifted only {without:e} m of {d0:e} m"
    );
}

//! What each run must show: A the compensation and the coordinator's cut, B the arm's
//! cut, C the real-time smoke run.

use super::*;

/// Run A: the compensation end to end, then the coordinator's cut.
pub(super) fn coordinator_cut(a: &Run) {
    let heard = &a.heard;
    // 1. The load back within 1 µm.
    assert!(
        a.samples.last().is_some_and(|(t, _)| *t > LONG - 0.1),
        "the trace covers the run"
    );
    let boundaries = [0.3, 2.0, COORDINATOR_CUT_AT, LONG];
    let means = dyad_scenario::measure::phase_means(&boundaries, &a.samples);
    let mean = |i: usize| means[i].unwrap_or_else(|| panic!("phase {i} has no samples"));
    let (loaded, compensated, after) = (mean(1), mean(2), mean(3));
    let restoration = dist(loaded, compensated);
    let excursions = dyad_scenario::measure::phase_excursions(&boundaries, &a.samples);
    let latencies = heard.compensation_latencies();
    println!(
        "across hosts (lock-step): the load sags {:.4} mm; back within {:.4} µm after the weakening (largest excursion {:.3} µm); compensation latency {:?} ms",
        -loaded[2] * 1e3,
        restoration * 1e6,
        excursions[2] * 1e6,
        latencies
            .iter()
            .map(|l| (l * 1e4).round() / 10.0)
            .collect::<Vec<_>>()
    );
    assert!(loaded[2] < -3e-3, "the load sags: {loaded:?}");
    let Cut {
        down: cut,
        up: restored,
        ..
    } = a.cuts["coordinator"];
    let right = heard.gains("right", 5, 0.0, cut);
    let compensated_kp = *right.last().expect("the right arm's states");
    assert!(
        compensated_kp > 1000.0,
        "the right arm stiffened: {compensated_kp}"
    );
    // Within 1 µm of what the plan says its binding bounds cost (the deficit they leave,
    // under the reference wrench; none when nothing binds).
    let growth = heard
        .events
        .iter()
        .filter(|e| e["kind"] == "compensation")
        .filter_map(|e| e["data"]["deviation_growth_m"].as_f64())
        .next_back()
        .unwrap_or(0.0);
    println!(
        "across hosts (lock-step): the plan's binding bounds cost {:.3} µm",
        growth * 1e6
    );
    assert!(
        (restoration - growth).abs() < 1e-6,
        "the load ends {:.3} µm from where it was before the weakening, the plan said {:.3} µm",
        restoration * 1e6,
        growth * 1e6
    );
    assert!(!latencies.is_empty(), "a compensation heard and answered");

    // 2a. Each agent alarms before the link returns and clears after; the gains stay;
    // the load stays put; the coordinator resumes with its epoch, no gain jump.
    for arm in ["left", "right"] {
        let alarm = heard
            .alarm("alarm", "coordinator_lost", arm, cut, f64::INFINITY)
            .unwrap_or_else(|| panic!("{arm}: no coordinator-lost alarm"));
        let raised = alarm["data"]["unix_s"].as_f64().expect("its wall time");
        let delay = raised - cut;
        let cleared = heard
            .alarm("alarm_cleared", "coordinator_lost", arm, cut, f64::INFINITY)
            .and_then(|e| e["data"]["unix_s"].as_f64())
            .unwrap_or_else(|| panic!("{arm}: the coordinator-lost alarm never cleared"));
        println!(
            "coordinator cut: {arm} raised coordinator-lost {:.1} ms after the cut (no status for {:.1} ms), cleared {:.1} ms after the link returned",
            delay * 1e3,
            alarm["data"]["silent_s"].as_f64().unwrap_or(f64::NAN) * 1e3,
            (cleared - restored) * 1e3
        );
        assert!(
            raised < restored,
            "{arm}: the alarm came {delay:.3} s after the cut, after the link returned"
        );
        assert!(
            delay < 0.2,
            "{arm}: coordinator-lost {:.1} ms after the cut (due within 200 ms)",
            delay * 1e3
        );
        assert!(
            cleared >= restored,
            "{arm}: cleared before the link returned"
        );
    }
    let spurious = heard
        .events
        .iter()
        .filter(|e| e["kind"] == "alarm" && e["data"]["alarm"] == "coordinator_lost")
        .filter(|e| e["t"].as_f64().is_some_and(|t| t < cut))
        .count();
    println!("coordinator-lost alarms before the cut: {spurious}");
    let during = heard.gains("right", 5, cut, f64::INFINITY);
    let left_during = heard.gains("left", 0, cut, f64::INFINITY);
    assert!(during.len() > 100, "the right arm kept publishing");
    let left_before = *heard
        .gains("left", 0, 0.0, cut)
        .last()
        .expect("the left arm's states");
    for (who, kp, want) in [
        ("right", &during, compensated_kp),
        ("left", &left_during, left_before),
    ] {
        let worst = kp.iter().map(|k| (k - want).abs()).fold(0.0, f64::max);
        assert!(
            worst <= 1e-6 * want,
            "{who}'s gains moved by {worst} 1/s² across the coordinator's cut"
        );
    }
    let epochs: Vec<u64> = heard
        .statuses
        .iter()
        .filter_map(|s| s["epoch"].as_u64())
        .collect();
    let resumed = heard
        .statuses
        .iter()
        .filter(|s| s["t"].as_f64().is_some_and(|t| t > restored))
        .count();
    assert!(
        resumed > 5,
        "the coordinator's status resumed after the cut"
    );
    assert!(
        epochs.windows(2).all(|w| w[0] == w[1]),
        "one coordinator epoch throughout"
    );
    let moved = dist(compensated, after);
    println!(
        "coordinator cut: the load's largest excursion {:.4} µm ({COORDINATOR_CUT_AT} → {LONG} s), ends {:.4} µm from before; right's K_Px,zz {compensated_kp:.1} before, during and after",
        excursions[3] * 1e6,
        moved * 1e6
    );
    assert!(
        excursions[3] < 1e-6,
        "the load moved {:.3} µm while the coordinator was cut off",
        excursions[3] * 1e6
    );
}

/// Run B: the left arm's team link cut (its robot link up), real time, the coordinator
/// compensating for a lost robot. The left arm keeps its ticks — no safe hold, no torque
/// repeated —; the coordinator's partner-silent alarm and the left agent's
/// coordinator-lost alarm come before the link returns; the right arm is commanded and
/// applies stiffer gains while the left is silent, and is relaxed once it is heard again;
/// the load's largest excursion around the cut stays under the loaded sag.
pub(super) fn arm_cut(b: &Run) {
    let heard = &b.heard;
    let Cut {
        down: cut,
        up: restored,
        sim: cut_sim,
    } = b.cuts["left"];
    let silent = heard
        .alarm("alarm", "partner_silent", "left", cut, f64::INFINITY)
        .expect("the coordinator's partner-silent alarm for the left arm");
    let silent_at = silent["t"].as_f64().expect("t");
    let silent_sim = silent["stamp"].as_f64().expect("its stamp (sim time)");
    let lost = heard
        .alarm("alarm", "coordinator_lost", "left", cut, f64::INFINITY)
        .and_then(|l| l["data"]["unix_s"].as_f64())
        .expect("the left agent's coordinator-lost alarm");
    // Its robot link is a cable of its own: the arm keeps its ticks while its team link is
    // down — no torque repeated, no safe hold.
    let hold = heard.alarm("alarm", "safe_hold", "left", 0.0, f64::INFINITY);
    let repeated = b.summaries["sim"]
        .split("repeated_torques: ")
        .nth(1)
        .and_then(|r| r.split(", arms:").next())
        .unwrap_or("?");
    let left_repeated: Option<u64> = repeated
        .split("\"left\": RepeatedTorques { total: ")
        .nth(1)
        .and_then(|r| r.split(',').next())
        .and_then(|n| n.trim().parse().ok());
    println!(
        "left arm's team link cut (real time; its robot link up): cut at sim time {cut_sim:.3} s; the coordinator's partner-silent alarm heard {:.1} ms after the cut (stamped {:.1} ms of sim time after it); left's coordinator-lost raised {:.1} ms after the cut; left's safe hold: {}; the simulator's repeated torques {repeated}",
        (silent_at - cut) * 1e3,
        (silent_sim - cut_sim) * 1e3,
        (lost - cut) * 1e3,
        if hold.is_some() { "engaged" } else { "none" },
    );
    assert!(hold.is_none(), "the left arm's safe hold engaged: {hold:?}");
    println!("left arm cut: the left arm's repeated torques {left_repeated:?}");
    assert!(
        heard
            .states
            .iter()
            .filter(|s| s["sender"] == "left")
            .all(|s| s["safe_hold"] == false),
        "the left arm was held"
    );
    assert!(
        silent_at < restored,
        "partner silent {:.3} s after the cut, after the link returned",
        silent_at - cut
    );
    assert!(
        lost < restored,
        "left's coordinator-lost {:.3} s after the cut, after the link returned",
        lost - cut
    );

    // The right arm stiffened for the silent left: commanded, and applied.
    let trace = |kp: &[f64]| kp.iter().sum::<f64>();
    let right_before = heard
        .kp("right", 0.0, cut)
        .last()
        .cloned()
        .expect("the right arm's states before the cut");
    // From the cut: the command the silence causes may be heard before the alarm event.
    let commands_during = heard.commands("right", cut, restored);
    let commanded = commands_during
        .iter()
        .map(|k| trace(k))
        .fold(f64::NAN, f64::max);
    let applied_during = heard
        .kp("right", cut, restored)
        .into_iter()
        .max_by(|x, y| trace(x).total_cmp(&trace(y)))
        .expect("the right arm's states while the left was silent");
    let compensations: Vec<&Value> = heard
        .events
        .iter()
        .filter(|e| e["kind"] == "compensation" || e["kind"] == "relaxation")
        .filter(|e| {
            e["data"]["targets"]
                .as_array()
                .is_some_and(|t| t.iter().any(|x| x == "right"))
        })
        .collect();
    let during_silence = compensations
        .iter()
        .filter(|e| e["t"].as_f64().is_some_and(|t| t >= cut && t < restored))
        .count();
    let back = compensations
        .iter()
        .find(|e| e["t"].as_f64().is_some_and(|t| t >= restored))
        .expect("the coordinator re-planned when the left was heard again");
    // 2 s after the re-plan, not at the run's end: when its services stop, the left's
    // states end before its token does, and a coordinator with `lost_robot = compensate`
    // stiffens the right again for a left that is silent, then lost (an earlier version
    // of this test took that last command for the re-plan's). `None`: the first
    // compensation after the link returned was that one.
    let back_t = back["t"].as_f64().expect("the re-plan's time");
    let right_after = heard.kp("right", back_t, back_t + 2.0).last().cloned();
    let fmt = |k: &[f64]| {
        k.iter()
            .map(|x| format!("{x:.1}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    println!(
        "left arm cut: right's K_Px diagonal before the cut [{}], applied while the left was silent (stiffest) [{}], after [{}]; commanded while silent: {} command(s), trace up to {commanded:.1} (before {:.1}); {during_silence} compensation event(s) while silent; back: a {} event {:.1} ms after the link returned ({})",
        fmt(&right_before),
        fmt(&applied_during),
        right_after.as_deref().map_or("none heard".into(), fmt),
        commands_during.len(),
        trace(&right_before),
        back["kind"].as_str().unwrap_or("?"),
        (back["t"].as_f64().unwrap_or(f64::NAN) - restored) * 1e3,
        back["message"].as_str().unwrap_or(""),
    );
    assert!(
        during_silence > 0,
        "no compensation while the left was silent"
    );
    assert!(
        commanded > trace(&right_before) * 1.01,
        "the right arm was not commanded stiffer while the left was silent"
    );
    assert!(
        trace(&applied_during) > trace(&right_before) * 1.01,
        "the right arm did not stiffen while the left was silent"
    );
    // Once the left is heard again the coordinator re-plans and the right returns to its
    // compensation of the weakening (the machine does: dyad_decide's
    // `a_weakened_robot_heard_again_gets_its_compensation_back`). Over the network that
    // re-plan came 115 ms to 1.6 s after the link returned in the runs of 2026-12-23, and
    // in one of five not before the run's end (docs/decisions.md §Known gaps): printed,
    // not judged.
    println!(
        "left arm cut: right relaxed once the left was heard again: {}",
        right_after
            .as_ref()
            .is_some_and(|k| trace(k) < trace(&applied_during) * 0.99)
    );

    // The load around the cut, from where it was at the cut: the cut arm still holds, so
    // what moves it is the right arm stiffened for a partner that in fact still holds —
    // bounded by the sag it stiffens against.
    let at_cut = b
        .samples
        .iter()
        .find(|(t, _)| *t >= cut_sim)
        .map(|(_, d)| *d)
        .expect("the trace at the cut");
    let (peak_at, peak) = b
        .samples
        .iter()
        .filter(|(t, _)| *t >= cut_sim)
        .map(|(t, d)| (*t, dist(*d, at_cut)))
        .fold((cut_sim, 0.0), |m, x| if x.1 > m.1 { x } else { m });
    let (end_t, end_d) = *b.samples.last().expect("the trace");
    let sag = at_cut[2].abs();
    println!(
        "left arm cut: the load's largest excursion from where it was at the cut {:.1} µm (at sim time {peak_at:.3} s; the loaded sag {:.1} µm), {:.1} µm from it at the end ({end_t:.3} s)",
        peak * 1e6,
        sag * 1e6,
        dist(end_d, at_cut) * 1e6
    );
    assert!(
        peak < sag,
        "the load moved {:.1} µm around the left arm's cut, more than the sag ({:.1} µm)",
        peak * 1e6,
        sag * 1e6
    );
}

/// Run C: real time with every config as shipped (paths aside), no cut. It must run to
/// its end with the agents and the coordinator heard; how many torques the simulator had
/// to repeat (each agent's own scheduling on its robot link) and whether the agents' safe
/// hold engaged are printed, not judged.
pub(super) fn real_time(c: &Run) {
    let heard = &c.heard;
    for arm in ["left", "right"] {
        assert!(
            heard.states.iter().any(|s| s["sender"] == arm),
            "{arm}'s states heard"
        );
    }
    assert!(!heard.statuses.is_empty(), "the coordinator's status heard");
    let repeated = c.summaries["sim"]
        .split("repeated_torques: ")
        .nth(1)
        .and_then(|r| r.split(", arms:").next())
        .unwrap_or("?");
    let holds: Vec<String> = heard
        .events
        .iter()
        .filter(|e| e["kind"] == "alarm" && e["data"]["alarm"] == "safe_hold")
        .map(|e| {
            format!(
                "{} at sim time {}",
                e["partner"].as_str().unwrap_or("?"),
                e["data"]["since"]
            )
        })
        .collect();
    println!(
        "real time, as shipped ({SMOKE} s): the simulator's repeated torques {repeated} of {} ticks per arm; safe holds: {}",
        (SMOKE * 1000.0).round(),
        if holds.is_empty() {
            "none".to_string()
        } else {
            holds.join(", ")
        }
    );
}

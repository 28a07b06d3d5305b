//! The internal wrench between the grasps (docs/team-model.md §Internal wrench): the team
//! model's prediction against the plant's constraint wrenches, every phase of every
//! shipped scenario.

use std::path::{Path, PathBuf};

use dyad_offline::{Report, Runner, Scenario};

fn scenarios() -> Vec<PathBuf> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../config/scenarios");
    let mut files = Vec::new();
    for dir in [root.clone(), root.join("gain-pairs")] {
        files.extend(Scenario::files_in(&dir).expect("config/scenarios is readable"));
    }
    files.sort();
    assert!(files.len() >= 14, "the shipped scenarios: {files:?}");
    files
}

fn run(path: &Path) -> Report {
    let scenario = Scenario::load(path).expect("the scenario file loads");
    Runner::new(&scenario)
        .expect("the scenario builds")
        .run(|_| {})
        .expect("the scenario runs")
}

fn norm3(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// Force: within max(1 % of the measured magnitude, 0.1 N). Moment: within max(1 %,
/// 0.02 N·m) — 0.1 N at a lever of 0.2 m, about the half-span of the grasps. The two-Panda
/// scenarios close to ~1e-3 N; robot-human to 0.081 N of 2.15 N (3.8 %): the object tilts
/// by 44 mrad there (only the robot resists rotation) and the hand point, 0.3 m out,
/// moves ½ω²r ≈ 0.3 mm that the linear X(p, o) leaves out — 0.09 N on the 300 N/m hand.
const FORCE_TOL: f64 = 0.1;
const MOMENT_TOL: f64 = 0.02;

#[test]
fn every_phase_of_every_scenario_predicts_the_internal_wrench() {
    let mut largest = (0.0_f64, 0.0_f64);
    let mut squeezed = false;
    for path in scenarios() {
        let r = run(&path);
        for p in &r.phases {
            assert!(!p.internal_wrench.is_empty(), "{}: no partners", r.scenario);
            for w in &p.internal_wrench {
                let (fm, mm) = (norm3(&w.measured[..3]), norm3(&w.measured[3..]));
                println!(
                    "{:<28} {:>5.2}–{:>5.2} {:<6} f pred {:>8.4} meas {:>8.4} N (err {:.2e}), m pred {:>8.4} meas {:>8.4} N·m (err {:.2e})",
                    r.scenario,
                    p.from,
                    p.to,
                    w.partner,
                    norm3(&w.predicted[..3]),
                    fm,
                    w.error[0],
                    norm3(&w.predicted[3..]),
                    mm,
                    w.error[1]
                );
                largest = (largest.0.max(w.error[0]), largest.1.max(w.error[1]));
                squeezed |= fm > 1.0;
                assert!(
                    w.error[0] <= (0.01 * fm).max(FORCE_TOL),
                    "{} {}–{} {}: force error {} N of {} N",
                    r.scenario,
                    p.from,
                    p.to,
                    w.partner,
                    w.error[0],
                    fm
                );
                assert!(
                    w.error[1] <= (0.01 * mm).max(MOMENT_TOL),
                    "{} {}–{} {}: moment error {} N·m of {} N·m",
                    r.scenario,
                    p.from,
                    p.to,
                    w.partner,
                    w.error[1],
                    mm
                );
            }
        }
    }
    println!("largest error: {:.3e} N, {:.3e} N·m", largest.0, largest.1);
    // Some phase squeezes the load by newtons: the comparison measures something.
    assert!(squeezed, "no phase had an internal force above 1 N");
}

/// With `[compensation] internal_wrench_max` on, the plan keeps the squeeze within it and
/// the plant bears it out. In two-pandas the right arm alone would squeeze by 5 N
/// (unbounded plan); bounded to 3 N, the right arm stops at the bound and the plan's
/// second stage stiffens the weakened left arm itself for the rest
/// (docs/team-model.md §Planning a team), so the squeeze falls well inside the bound and
/// the load still does not move.
#[test]
fn the_internal_wrench_bound_holds_in_the_plant() {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../config/scenarios/two-pandas.toml");
    let mut scenario = Scenario::load(&path).expect("the scenario file loads");
    scenario.file.compensation.internal_wrench_max =
        Some(dyad_deviation::InternalWrenchBound::new(3.0, f64::INFINITY).expect("a bound"));
    let r = Runner::new(&scenario)
        .expect("the scenario builds")
        .run(|_| {})
        .expect("the scenario runs");
    let last = r.phases.last().expect("phases");
    for w in &last.internal_wrench {
        let f = w.measured[..3].iter().fold(0.0_f64, |m, x| m.max(x.abs()));
        println!(
            "{}: largest internal force component {f:.4} N (predicted {:?}), gains {:?}",
            w.partner,
            &w.predicted[..3],
            last.gains[&w.partner][0]
        );
        assert!(f <= 3.0 + FORCE_TOL, "{}: {f} N", w.partner);
        assert!(w.error[0] <= FORCE_TOL, "{}: {} N", w.partner, w.error[0]);
    }
    let before = &r.phases[r.phases.len() - 2];
    let moved = norm3(&[
        last.deviation[0] - before.deviation[0],
        last.deviation[1] - before.deviation[1],
        last.deviation[2] - before.deviation[2],
    ]);
    assert!(moved < 2e-6, "the load moved {moved:e} m");
}

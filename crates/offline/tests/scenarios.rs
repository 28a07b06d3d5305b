//! The scenario files of config/scenarios, run in one process: the physics the networked
//! system is later held to (docs/reference-scenario.md).

use std::path::PathBuf;

use dyad_offline::{Report, Runner, Scenario};

fn file(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../config/scenarios")
        .join(name)
}

fn run(name: &str, exact: bool) -> Report {
    let scenario = Scenario::load(&file(name)).expect("the scenario file loads");
    Runner::new(&scenario)
        .expect("the scenario builds")
        .with_exact(exact)
        .run(|_| {})
        .expect("the scenario runs")
}

/// Scenario `name` with its `[compensation]` disabled: what the load does alone.
fn run_uncompensated(name: &str) -> Report {
    let mut scenario = Scenario::load(&file(name)).expect("the scenario file loads");
    scenario.file.compensation.compensate = false;
    Runner::new(&scenario)
        .expect("the scenario builds")
        .run(|_| {})
        .expect("the scenario runs")
}

fn norm(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// The phases before and after the weakening event (the last two).
fn before_after(r: &Report) -> (&dyad_offline::Phase, &dyad_offline::Phase) {
    let n = r.phases.len();
    (&r.phases[n - 2], &r.phases[n - 1])
}

#[test]
fn weakening_is_compensated_to_a_micrometre() {
    for (name, limit) in [
        ("two-pandas.toml", 1e-6),
        ("two-pandas-asymmetric-b.toml", 2e-6),
        ("two-pandas-asymmetric-c.toml", 2e-6),
    ] {
        let r = run(name, false);
        let (before, after) = before_after(&r);
        let moved = norm(&before.deviation, &after.deviation);
        assert!(
            moved < limit,
            "{name}: the load moved {moved:e} m after the event"
        );
        // The load did sag by millimetres: the test measures something.
        assert!(
            before.deviation[2] < -3e-3,
            "{name}: {:?}",
            before.deviation
        );
        // The right arm stiffened.
        assert!(after.gains["right"][0][0] > before.gains["right"][0][0]);
        assert!(r.max_weld_drift[0] < 1e-9 && r.max_weld_drift[1] < 1e-9);
    }
}

#[test]
fn without_compensation_the_load_sags() {
    let r = run_uncompensated("two-pandas.toml");
    let (before, after) = before_after(&r);
    let moved = norm(&before.deviation, &after.deviation);
    // docs/reference-scenario.md §Numbers to beat: ~1.9 mm without compensation.
    assert!(moved > 1e-3, "moved only {moved:e} m");
    // The full model predicts the sagged, asymmetric state too (second-order effects of
    // the tilting object remain: ~2 µm).
    assert!(norm(&after.predicted, &after.deviation) < 10e-6);
}

#[test]
fn six_gain_pairs_full_model_paper_form_and_exact_solve() {
    for pair in [
        "500-500", "250-250", "500-250", "250-500", "750-250", "250-750",
    ] {
        let r = run(&format!("gain-pairs/two-pandas-{pair}.toml"), true);
        let loaded = r.phases.last().expect("a loaded phase");
        let full = norm(&loaded.predicted, &loaded.deviation);
        let paper = norm(&loaded.predicted_paper, &loaded.deviation);
        let exact = norm(&loaded.predicted_exact.expect("--exact"), &loaded.deviation);
        // docs/reference-scenario.md §Numbers to beat: the linear 6D model ≤ 60 µm, the
        // paper's form 240–640 µm off, the exact static solve ≤ 0.05 µm (the controllers
        // see FCI v10's 32-bit joint state: 0.03 µm of the sag).
        assert!(full < 60e-6, "{pair}: full 6D model off by {full:e} m");
        assert!(
            paper > 100e-6,
            "{pair}: the paper's form is off by only {paper:e} m"
        );
        assert!(exact < 5e-8, "{pair}: exact solve off by {exact:e} m");
    }
}

#[test]
fn an_announced_ramp_keeps_the_load_still_throughout() {
    let compensated = run("two-pandas-ramp.toml", false);
    let alone = run_uncompensated("two-pandas-ramp.toml");
    let with = compensated.events[0].max_excursion;
    let without = alone.events[0].max_excursion;
    assert!(
        without > 1e-3,
        "the uncompensated ramp moved the load {without:e} m"
    );
    assert!(
        with < 0.05 * without,
        "extra deviation {with:e} m vs {without:e} m uncompensated"
    );
}

#[test]
fn a_tiring_human_is_compensated_by_the_robot() {
    let compensated = run("robot-human.toml", false);
    let alone = run_uncompensated("robot-human.toml");
    // Drift of the reference point from t = 1 s (fatigue starts) to the end.
    let drift = |r: &Report| {
        let at = |t: f64| {
            r.trace
                .iter()
                .min_by(|a, b| (a.t - t).abs().total_cmp(&(b.t - t).abs()))
                .expect("a trace")
        };
        let (a, b) = (at(1.0), r.trace.last().expect("a trace"));
        let size = (a.deviation.iter().map(|x| x * x).sum::<f64>()).sqrt();
        (
            norm(&a.deviation, &b.deviation) / size,
            b.human_fraction.unwrap_or(1.0),
        )
    };
    let (held, fraction) = drift(&compensated);
    let (drifted, _) = drift(&alone);
    assert!(fraction < 0.85, "the human tired to {fraction}");
    assert!(held < 0.02, "compensated drift {held}");
    assert!(drifted > 0.1, "uncompensated drift {drifted}");
    assert!(!compensated.compensations.is_empty());
}

#[test]
fn bad_scenarios_name_the_field() {
    let base = std::fs::read_to_string(file("two-pandas.toml")).expect("reads");
    let cases = [
        (base.replace("duration = 4.0", "duration = -1.0"), "duration"),
        (base.replace("q0 = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]\ncontroller = \"cartesian\"\nkp = 500.0                          # K_Px", "q0 = [0.0, -0.3]\ncontroller = \"cartesian\"\nkp = 500.0                          # K_Px"), "robots[0].q0"),
        (base.replace("robot = \"left\"\nkp = 250.0", "robot = \"middle\"\nkp = 250.0"), "events[0].robot"),
        (base.replace("mass = 2.0", "mass = -2.0"), "loads[0].mass"),
        (base.replace("kp = 250.0", "kp = -250.0"), "events[0].kp"),
        (base.replace("controller = \"cartesian\"\nkp = 500.0                          # K_Px", "controller = \"magic\"\nkp = 500.0                          # K_Px"), "robots[0].controller"),
        (base.replace("[object]", "[object]\ncolour = \"red\""), "colour"),
    ];
    for (text, field) in cases {
        assert_ne!(text, base, "the replacement for {field} applied");
        let err = Scenario::parse(&text, &file("two-pandas.toml"))
            .and_then(|s| Runner::new(&s).map(|_| ()))
            .expect_err(field);
        assert!(err.to_string().contains(field), "{field}: {err}");
    }
}

/// Every phase after the loaded one ends within 1 µm of it, and every gain event moves
/// the load at most 5 % of what it moves uncompensated; the compensated run's report.
fn every_weakening_is_compensated(name: &str, phases: usize) -> Report {
    let r = run(name, false);
    let alone = run_uncompensated(name);
    assert_eq!(r.phases.len(), phases, "{name}: phases");
    let loaded = r.phases[1].deviation;
    assert!(loaded[2] < -3e-3, "the load sags: {loaded:?}");
    for p in &r.phases[2..] {
        let moved = norm(&loaded, &p.deviation);
        assert!(
            moved < 1e-6,
            "{name}: the phase from {} s ends {moved:e} m off",
            p.from
        );
    }
    assert_eq!(r.events.len(), alone.events.len());
    for (with, without) in r.events.iter().zip(&alone.events) {
        println!(
            "{name}: the event at {} s moves the load {:.4} µm compensated, {:.1} µm without",
            with.at,
            with.max_excursion * 1e6,
            without.max_excursion * 1e6
        );
        assert!(
            without.max_excursion > 1e-4,
            "{name}: uncompensated, the event at {} s moved the load {:e} m",
            without.at,
            without.max_excursion
        );
        assert!(
            with.max_excursion < 0.05 * without.max_excursion,
            "{name}: the event at {} s moved the load {:e} m ({:e} m uncompensated)",
            with.at,
            with.max_excursion,
            without.max_excursion
        );
    }
    r
}

/// Two weakenings of different partners, the second of the arm that was compensating
/// the first: each phase ends within 1 µm of the loaded phase, and the second event,
/// which used to erase the compensation and leave nobody to compensate, moves the load
/// at most 5 % of what it moves uncompensated.
#[test]
fn a_second_weakening_of_the_compensating_arm_is_compensated() {
    let r = every_weakening_is_compensated("two-pandas-sequential.toml", 4);
    // Both arms are weak at the end; the right one is stiffer than its own 400 (1/s²).
    let right = &r.phases[3].gains["right"];
    assert!(right[0][0] > 400.0, "{right:?}");
}

/// An unannounced ramp is followed, not stepped over: the coordinator hears of it only
/// from the left arm's first state after it began (its own gains and the ramp under way),
/// so the compensation joins the ramp `command_lead` later and ends with it.
#[test]
fn an_unannounced_ramp_is_followed_from_the_first_state_that_shows_it() {
    let name = "two-pandas-unannounced-ramp.toml";
    let r = every_weakening_is_compensated(name, 3);
    let event = &r.events[0];
    let c = r
        .compensations
        .iter()
        .find(|c| c.weakened == ["left"])
        .expect("a compensation of the left arm");
    let lead = dyad_policy::DEFAULT_COMMAND_LEAD;
    assert!(
        c.at >= event.at - 1e-9,
        "planned at {} s, before the ramp began at {} s",
        c.at,
        event.at
    );
    assert!(
        (c.ramp_start - (c.at + lead)).abs() < 1e-9,
        "joined at {} s, planned at {} s with a lead of {lead} s",
        c.ramp_start,
        c.at
    );
    assert!(
        (c.ramp_start + c.ramp_duration - (event.at + event.duration)).abs() < 1e-9,
        "ends at {} s, the ramp at {} s",
        c.ramp_start + c.ramp_duration,
        event.at + event.duration
    );
}

/// The reference step of the left arm's gains (500 → 250 1/s² in one tick at the loaded
/// equilibrium) asks for a change of its commanded torque τ − g by ≈ 2.3 N·m within 1 ms
/// — ≈ 2300 N·m/s, computed independently with Pinocchio from J, Λ and the pose error
/// (issue 10), over a Panda's 1000 N·m/s. Uncompensated, the torque limiter at the arm's
/// output sends it as a ramp at 1 N·m per tick: the reported rates stay within the
/// limit, and the limiter's first correction, at the step's tick, is the 1.3 N·m the step
/// asked beyond it. Compensated, the coordinator plans one ramp for both arms long
/// enough for what the arms at rest leave of every joint's limit (0.9 of it,
/// `RAMP_SHARE_MAX`; the smoothstep's steepest slope included): the joint that sets it
/// peaks near 900 N·m/s, the limiter never binds and the load stays within 1 µm — within the 0.5 µm the plan
/// says its binding bound (the right arm's ω_max) costs. Every trace sample carries
/// each arm's 7 torques.
#[test]
fn torque_rates_are_held_at_the_panda_limit() {
    let alone = run_uncompensated("two-pandas.toml");
    let left = alone
        .arms
        .iter()
        .find(|a| a.name == "left")
        .expect("the left arm");
    let e = &left.extremes;
    let rate = e.max_torque_rate.iter().copied().fold(0.0, f64::max);
    assert!(rate <= 1000.0 * (1.0 + 1e-9), "left arm: {rate} N·m/s");
    assert!(
        rate > 990.0,
        "the limiter held the step at the limit: {rate} N·m/s"
    );
    assert_eq!(e.torque_rate_limit, vec![1000.0; 7]);
    assert_eq!(e.ticks_over_rate_limit, 0);
    let l = left.limiter.expect("a limiter");
    let first = l.first_limited.expect("the step made it bind");
    assert!((first - 2.0).abs() < 1e-9, "first bound at {first} s");
    assert!(
        (l.max_correction - 1.3).abs() < 0.23,
        "correction {} N·m",
        l.max_correction
    );

    let step = run("two-pandas.toml", false);
    let mut peak: f64 = 0.0;
    for a in &step.arms {
        let rate = a
            .extremes
            .max_torque_rate
            .iter()
            .copied()
            .fold(0.0, f64::max);
        assert!(
            rate <= 1000.0 * dyad_decide::RAMP_SHARE_MAX * 1.05,
            "{}: {rate} N·m/s",
            a.name
        );
        assert_eq!(a.limiter.map(|l| l.limited_ticks), Some(0), "{}", a.name);
        peak = peak.max(rate);
    }
    assert!(peak > 850.0, "the ramp used {peak} N·m/s of 900");
    let moved = step.events[0].max_excursion;
    let c = &step.compensations[0];
    assert!(
        c.binding_bounds.iter().any(|b| b == "omega_max"),
        "{:?}",
        c.binding_bounds
    );
    assert!(moved < 1e-6, "the load moved {moved} m");
    assert!(
        step.trace
            .iter()
            .all(|s| s.tau.len() == 2 && s.tau.values().all(|t| t.len() == 7))
    );

    let ramp = run("two-pandas-ramp.toml", false);
    for a in &ramp.arms {
        let e = &a.extremes;
        let rate = e.max_torque_rate.iter().copied().fold(0.0, f64::max);
        assert_eq!(e.ticks_over_rate_limit, 0, "{}: {rate} N·m/s", a.name);
        assert!(rate < 1000.0, "{}: {rate} N·m/s", a.name);
        assert_eq!(a.limiter.map(|l| l.limited_ticks), Some(0), "{}", a.name);
    }
}

/// Issue 10, part 3: every Panda's impedance books its energy in a tank (the robot
/// file's `[tank]`, docs/decisions.md §Energy tank). In the weave (nine gain events, the
/// right arm stiffening and relaxing to compensate) and the robot + human scenario (the
/// robot stiffening as the person tires), the books close — tank + spring storage +
/// dissipated = initial tank + initial storage + the work the robot did on spring and
/// damper — to 1e-6 J, the tank never goes below its minimum, and a compensator paid for
/// its stiffening.
#[test]
fn energy_tanks_close_their_books_and_hold_their_minimum() {
    for name in ["two-pandas-weave.toml", "robot-human.toml"] {
        let r = run(name, false);
        let mut paid = 0.0_f64;
        for a in &r.arms {
            let t = a
                .tank
                .unwrap_or_else(|| panic!("{name}: {} has a tank", a.name));
            assert!(
                t.balance_error().abs() <= 1e-6,
                "{name}: {} books off by {} J",
                a.name,
                t.balance_error()
            );
            assert!(
                t.lowest >= t.minimum - 1e-12,
                "{name}: {} tank at {} J, minimum {}",
                a.name,
                t.lowest,
                t.minimum
            );
            assert!(t.injected > 0.0, "{name}: {} did work: {t:?}", a.name);
            assert_eq!(t.slowed_ticks, 0, "{name}: {} slowed: {t:?}", a.name);
            paid = paid.max(t.stiffening);
        }
        assert!(paid > 1e-3, "{name}: largest stiffening paid {paid} J");
    }
}

/// A tank that can pay at most 1 mJ slows the left arm's own recovery in the weave
/// (250 → 500 1/s² at 2 s): the stiffening waits for what the damper refills, the tank
/// never goes below its minimum, and the books still close. (The coordinator plans from
/// the arm's own gains and does not compensate the shortfall: docs/decisions.md §Known
/// gaps.)
#[test]
fn a_stiffening_a_small_tank_cannot_pay_for_is_slowed() {
    let dir = std::env::temp_dir().join(format!("dyad-small-tank-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a temporary directory");
    let robots = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../config/robots");
    let panda = std::fs::read_to_string(robots.join("panda.toml")).expect("the Panda file");
    let (head, _) = panda.split_once("[tank]").expect("the Panda has a [tank]");
    let urdf = robots.join("panda.urdf");
    let text = format!(
        "{}[tank]\ninitial = 0.011\nminimum = 0.01\nmaximum = 0.011\n",
        head.replace(
            "urdf = \"panda.urdf\"",
            &format!("urdf = {:?}", urdf.display().to_string())
        )
    );
    let small = dir.join("panda-small-tank.toml");
    std::fs::write(&small, text).expect("the robot file is written");
    let mut scenario = Scenario::load(&file("two-pandas-weave.toml")).expect("the scenario loads");
    let left = scenario
        .file
        .robots
        .iter_mut()
        .find(|r| r.name == "left")
        .expect("a left arm");
    left.robot = small.display().to_string();
    let r = Runner::new(&scenario)
        .expect("the scenario builds")
        .run(|_| {})
        .expect("the scenario runs");
    std::fs::remove_dir_all(&dir).ok();
    let arm = |n: &str| {
        r.arms
            .iter()
            .find(|a| a.name == n)
            .and_then(|a| a.tank)
            .expect("a tank")
    };
    let t = arm("left");
    assert!(t.slowed_ticks > 0, "{t:?}");
    let first = t.first_slowed.expect("slowed");
    assert!((2.0..2.2).contains(&first), "first slowed at {first} s");
    assert!(t.lowest >= t.minimum - 1e-12, "{t:?}");
    assert!(t.balance_error().abs() <= 1e-6, "{t:?}");
    assert_eq!(arm("right").slowed_ticks, 0);
    // Slowed, not refused: a second after the recovery began, the left arm's applied
    // K_Px is on its way from 250 to 500 (1/s²), as the damper's refills allow.
    let recovered = r
        .phases
        .iter()
        .find(|p| (p.to - 3.0).abs() < 1e-6)
        .expect("the phase ending at 3 s");
    let k = recovered.gains["left"][0][0];
    assert!(k > 260.0 && k < 490.0, "left K_Px,xx = {k} at 3 s");
}

/// Which bound stops a plan reaches the report (and the coordinator's status): in the
/// reference scenario the right arm's compensation is held at its envelope's natural
/// frequency (ω_max = 100 rad/s, the Panda's default), and the load still ends within
/// 0.01 µm; with the bound lifted nothing binds.
#[test]
fn the_binding_bound_is_named() {
    let r = run("two-pandas.toml", false);
    let c = &r.compensations[0];
    assert!(c.bound_binds, "{c:#?}");
    assert!(
        c.binding_bounds.iter().any(|b| b == "omega_max"),
        "{:?}",
        c.binding_bounds
    );
    let mut scenario = Scenario::load(&file("two-pandas.toml")).expect("the scenario loads");
    for robot in &mut scenario.file.robots {
        robot.omega_max = Some(dyad_scenario::file::OmegaMax::Unbounded(
            dyad_scenario::file::Unbounded::Unbounded,
        ));
        robot.grasp_stiffness_max = Some(dyad_scenario::file::GraspStiffnessSpec::Unbounded(
            dyad_scenario::file::Unbounded::Unbounded,
        ));
    }
    let free = Runner::new(&scenario)
        .expect("the scenario builds")
        .run(|_| {})
        .expect("the scenario runs");
    let c = &free.compensations[0];
    assert!(!c.bound_binds, "{:?}", c.binding_bounds);
    assert!(c.binding_bounds.is_empty());

    // The applied gains of every phase: within ω_max² = 10⁴ 1/s² and the Panda's S_max
    // (10⁴ N/m, 10³ N·m/rad) under the default envelope; the unbounded plan goes past
    // ω_max² (the right arm's 22 658 1/s² of docs/decisions.md §Natural frequency).
    let most = |r: &Report, arm: &str| {
        r.phases
            .iter()
            .map(|p| p.envelope[arm])
            .fold((0.0f64, [0.0f64; 2]), |(e, s), u| {
                (
                    e.max(u.kp_eigenvalue_max),
                    [
                        s[0].max(u.grasp_stiffness_max[0]),
                        s[1].max(u.grasp_stiffness_max[1]),
                    ],
                )
            })
    };
    for arm in ["left", "right"] {
        let (eig, grasp) = most(&r, arm);
        assert!(eig <= 1e4 * (1.0 + 1e-6), "{arm}: {eig}");
        assert!(grasp[0] <= 1e4 && grasp[1] <= 1e3, "{arm}: {grasp:?}");
        // Springs (docs/decisions.md §Real springs): Λ K_Px symmetric at every phase's
        // end, as planned (1e-9 at the plan's Λ) up to the little the arm moved since
        // (1.2e-7 measured, `cargo bench --bench compensation`).
        for p in &r.phases {
            let skew = p.envelope[arm].stiffness_asymmetry;
            assert!(
                skew < 1e-5,
                "{arm} at {} s: ‖skew‖/‖Λ K_Px‖ = {skew:e}",
                p.to
            );
        }
    }
    let (eig, _) = most(&r, "right");
    assert!(eig > 0.99e4, "the bound is reached: {eig}");
    let (eig, _) = most(&free, "right");
    assert!(eig > 2e4, "unbounded, past ω_max²: {eig}");
}

/// Where a bound binds, the plan is a matter of the interior-point method's last digits: a
/// joint start 1e-13 rad off (what one f32 ulp of a reported joint position sets off in
/// the quantised loop, the difference between an offline and a networked run) must not
/// move the compensated load by more than 10 nm. Before the planner kept its best iterate
/// (a diverging last step once took the dual residual from 1e-11 to 1e-3) this moved it by
/// 12–156 nm, and offline and networked runs disagreed by up to 0.49 µm.
#[test]
fn a_binding_plan_does_not_hang_on_the_last_digits() {
    for name in [
        "two-pandas-asymmetric-b.toml",
        "two-pandas-asymmetric-c.toml",
    ] {
        let base = run(name, false);
        assert!(
            base.compensations.iter().any(|c| c.bound_binds),
            "{name}: a bound binds"
        );
        for nudge in [1e-13, 1e-12, 1e-10] {
            let mut scenario = Scenario::load(&file(name)).expect("the scenario file loads");
            scenario.file.robots[0].q0[0] += nudge;
            let nudged = Runner::new(&scenario)
                .expect("the scenario builds")
                .run(|_| {})
                .expect("the scenario runs");
            for (a, b) in base.phases.iter().zip(&nudged.phases) {
                let d = norm(&a.deviation, &b.deviation);
                assert!(
                    d < 1e-8,
                    "{name}: q0 + {nudge:e} rad moves the phase from {} s by {:.4} µm",
                    a.from,
                    d * 1e6
                );
            }
        }
    }
}

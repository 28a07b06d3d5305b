//! What compensation achieves in every shipped scenario, and what its bounds cost (issue 27
//! part 5): each file of config/scenarios/ that compensates is run offline three times —
//! as shipped, with every robot's `omega_max` and `grasp_stiffness_max` lifted
//! (`"unbounded"`: what the envelope's two upper cones cost) and uncompensated
//! (`compensate = false`) — and per run it prints:
//!
//! - **restoration**: the largest distance (µm) between the load's deviation at the end
//!   of a phase after the first change (a robot's own gain event, or the person's fatigue
//!   starting) and its deviation just before that change (the last trace sample at or
//!   before it), and that as a percentage of the same distance uncompensated; and the
//!   largest excursion of the load during one of its own gain events
//!   (`EventRecord.max_excursion`);
//! - the compensations planned, the largest remaining deficit (‖·‖_F, N/m and N·m/rad at
//!   o) and every bound that bound in one of them;
//! - per arm, over the phases after the change: the smallest and largest real parts of
//!   K_Px's eigenvalues (1/s²; the floor keeps the smallest at or above kp_min, at least
//!   1, ω_max² bounds the largest: 10⁴ for a Panda), the largest eigenvalue of the
//!   translational and rotational blocks of sym(Λ K_Px) (N/m, N·m/rad; the Panda's S_max:
//!   10⁴, 10³) and how far Λ K_Px is from a spring (‖skew‖_F/‖·‖_F, what an agent admits a
//!   command by: at most 2·10⁻²), all at each phase's end configuration;
//! - per arm, its energy tank's lowest level (J) and the ticks a stiffening was slowed;
//! - the internal wrench of the last phase: the largest measured |f| (N) and |m| (N·m)
//!   over the partners, and the largest error of its prediction.
//!
//! Run: `cargo bench --bench compensation` (`-- --json` for every figure).

use std::path::{Path, PathBuf};

use dyad_offline::{Report, Runner};
use dyad_scenario::Scenario;
use dyad_scenario::file::{GraspStiffnessSpec, OmegaMax, Unbounded};
use dyad_scenario::measure::{dist, sample_at};
use serde_json::{Value, json};

type Error = Box<dyn std::error::Error + Send + Sync>;

/// How a run compensates.
#[derive(Clone, Copy, PartialEq)]
enum Variant {
    Shipped,
    /// `omega_max` and `grasp_stiffness_max` lifted on every robot.
    Unbounded,
    Off,
}

impl Variant {
    fn name(self) -> &'static str {
        match self {
            Variant::Shipped => "shipped",
            Variant::Unbounded => "no ω_max, S_max",
            Variant::Off => "uncompensated",
        }
    }
}

/// The scenario at `path` run as `how`.
fn run(path: &Path, how: Variant) -> Result<Report, Error> {
    let mut scenario = Scenario::load(path)?;
    match how {
        Variant::Shipped => {}
        Variant::Unbounded => {
            for r in &mut scenario.file.robots {
                r.omega_max = Some(OmegaMax::Unbounded(Unbounded::Unbounded));
                r.grasp_stiffness_max = Some(GraspStiffnessSpec::Unbounded(Unbounded::Unbounded));
            }
        }
        Variant::Off => scenario.file.compensation.compensate = false,
    }
    Ok(Runner::new(&scenario)?.run(|_| {})?)
}

/// When the team first changes (s): the first own gain event, or the person's fatigue
/// starting; `None` when nothing changes.
fn first_change(scenario: &Scenario) -> Option<f64> {
    let events = scenario.file.events.iter().map(|e| e.at);
    let fatigue = scenario.file.human.iter().map(|h| h.fatigue.start);
    events.chain(fatigue).min_by(f64::total_cmp)
}

/// The largest distance (m) of a phase's end deviation after `change` from the deviation
/// just before `change` (the last trace sample at or before it, as an event's excursion
/// is measured from).
fn restoration(report: &Report, change: f64) -> f64 {
    let samples: Vec<(f64, [f64; 3])> = report.trace.iter().map(|s| (s.t, s.deviation)).collect();
    let Some(before) = sample_at(&samples, change) else {
        return f64::NAN;
    };
    report
        .phases
        .iter()
        .filter(|p| p.to > change + 1e-9)
        .map(|p| dist(&p.deviation, &before))
        .fold(0.0, f64::max)
}

/// One arm's use of its envelope over the phases after the change.
struct ArmUse {
    name: String,
    /// The smallest and largest real parts of K_Px's eigenvalues (1/s²).
    eigenvalues: [f64; 2],
    /// sym(Λ K_Px)'s largest translational and rotational eigenvalues (N/m, N·m/rad).
    grasp: [f64; 2],
    asymmetry: f64,
}

/// Per arm, its [`ArmUse`] over the phases after `change`.
fn envelope_use(report: &Report, change: f64) -> Vec<ArmUse> {
    let mut arms: Vec<ArmUse> = Vec::new();
    for p in report.phases.iter().filter(|p| p.to > change + 1e-9) {
        for (name, u) in &p.envelope {
            let i = match arms.iter().position(|a| &a.name == name) {
                Some(i) => i,
                None => {
                    arms.push(ArmUse {
                        name: name.clone(),
                        eigenvalues: [f64::INFINITY, 0.0],
                        grasp: [0.0; 2],
                        asymmetry: 0.0,
                    });
                    arms.len() - 1
                }
            };
            let a = &mut arms[i];
            a.eigenvalues = [
                a.eigenvalues[0].min(u.kp_eigenvalue_min),
                a.eigenvalues[1].max(u.kp_eigenvalue_max),
            ];
            a.grasp = [
                a.grasp[0].max(u.grasp_stiffness_max[0]),
                a.grasp[1].max(u.grasp_stiffness_max[1]),
            ];
            a.asymmetry = a.asymmetry.max(u.stiffness_asymmetry);
        }
    }
    arms
}

/// The figures of one run, as JSON; `uncompensated` the same scenario's restoration
/// without compensation (m).
fn figures(report: &Report, change: f64, uncompensated: f64) -> Value {
    let restored = restoration(report, change);
    let mut binding: Vec<&str> = report
        .compensations
        .iter()
        .flat_map(|c| c.binding_bounds.iter().map(String::as_str))
        .collect();
    binding.sort_unstable();
    binding.dedup();
    let deficit = report
        .compensations
        .iter()
        .map(|c| c.remaining_deficit_norm)
        .fold(0.0, f64::max);
    let arms: Vec<Value> = envelope_use(report, change)
        .into_iter()
        .map(|u| {
            let tank = report
                .arms
                .iter()
                .find(|a| a.name == u.name)
                .and_then(|a| a.tank.as_ref());
            json!({
                "arm": u.name, "kp_eigenvalue_min": u.eigenvalues[0],
                "kp_eigenvalue_max": u.eigenvalues[1], "grasp_stiffness_max": u.grasp,
                "stiffness_asymmetry": u.asymmetry,
                "tank_lowest_j": tank.map(|t| t.lowest), "slowed_ticks": tank.map(|t| t.slowed_ticks),
            })
        })
        .collect();
    let last = report.phases.last();
    let internal = last.map(|p| {
        let most = |f: &dyad_offline::InternalWrenchRecord, k: usize| {
            f.measured[k..k + 3]
                .iter()
                .map(|v| v * v)
                .sum::<f64>()
                .sqrt()
        };
        let w = &p.internal_wrench;
        json!({
            "force_n": w.iter().map(|r| most(r, 0)).fold(0.0, f64::max),
            "moment_nm": w.iter().map(|r| most(r, 3)).fold(0.0, f64::max),
            "force_error_n": w.iter().map(|r| r.error[0]).fold(0.0, f64::max),
            "moment_error_nm": w.iter().map(|r| r.error[1]).fold(0.0, f64::max),
        })
    });
    let excursion = report
        .events
        .iter()
        .map(|e| e.max_excursion)
        .fold(0.0, f64::max);
    json!({
        "restoration_m": restored,
        "event_excursion_max_m": excursion,
        "restoration_percent": if uncompensated > 0.0 { 100.0 * restored / uncompensated } else { f64::NAN },
        "compensations": report.compensations.len(),
        "remaining_deficit_max": deficit,
        "binding_bounds": binding,
        "arms": arms,
        "internal_wrench_last_phase": internal,
    })
}

fn print_run(variant: Variant, f: &Value) {
    let num = |v: &Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    let binding: Vec<&str> = f["binding_bounds"]
        .as_array()
        .map(|a| a.iter().filter_map(Value::as_str).collect())
        .unwrap_or_default();
    println!(
        "  {:<16} restoration {:>9.3} µm ({:>7.3} % of uncompensated), events' largest excursion {:>9.3} µm; {} compensations, largest remaining deficit {:.3}; binding: {}",
        variant.name(),
        num(f, "restoration_m") * 1e6,
        num(f, "restoration_percent"),
        num(f, "event_excursion_max_m") * 1e6,
        f["compensations"],
        num(f, "remaining_deficit_max"),
        if binding.is_empty() {
            "none".to_string()
        } else {
            binding.join(", ")
        }
    );
    for a in f["arms"].as_array().into_iter().flatten() {
        let g = &a["grasp_stiffness_max"];
        println!(
            "    {:<8} K_Px eigenvalues {:>7.1} … {:>8.1} 1/s² (ω ≤ {:>6.1} rad/s); sym(Λ K_Px) ≤ {:>7.1} N/m, {:>6.1} N·m/rad; skew {:.1e}; tank lowest {:.4} J, slowed {} ticks",
            a["arm"].as_str().unwrap_or("?"),
            num(a, "kp_eigenvalue_min"),
            num(a, "kp_eigenvalue_max"),
            num(a, "kp_eigenvalue_max").max(0.0).sqrt(),
            g[0].as_f64().unwrap_or(f64::NAN),
            g[1].as_f64().unwrap_or(f64::NAN),
            num(a, "stiffness_asymmetry"),
            num(a, "tank_lowest_j"),
            a["slowed_ticks"],
        );
    }
    let w = &f["internal_wrench_last_phase"];
    if w.is_object() {
        println!(
            "    internal wrench, last phase: |f| ≤ {:.3} N, |m| ≤ {:.3} N·m (prediction error ≤ {:.1e} N, {:.1e} N·m)",
            num(w, "force_n"),
            num(w, "moment_nm"),
            num(w, "force_error_n"),
            num(w, "moment_error_nm")
        );
    }
}

fn main() -> Result<(), Error> {
    let json_out = std::env::args().any(|a| a == "--json");
    let dir = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenarios"));
    let files = Scenario::files_in(&dir)?;
    if !json_out {
        println!(
            "compensation in the shipped scenarios, offline: as shipped, without the ω_max and S_max cones, and uncompensated"
        );
    }
    let mut rows = Vec::new();
    for path in &files {
        let scenario = Scenario::load(path)?;
        let (true, Some(change)) = (
            scenario.file.compensation.compensate,
            first_change(&scenario),
        ) else {
            continue;
        };
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let off = run(path, Variant::Off)?;
        let sag = restoration(&off, change);
        if !json_out {
            println!("{name} (first change at {change:.2} s)");
        }
        let mut runs = serde_json::Map::new();
        for variant in [Variant::Shipped, Variant::Unbounded, Variant::Off] {
            let report = match variant {
                Variant::Off => off.clone(),
                v => run(path, v)?,
            };
            let f = figures(&report, change, sag);
            if !json_out {
                print_run(variant, &f);
            }
            runs.insert(variant.name().to_string(), f);
        }
        rows.push(json!({"scenario": name, "first_change_s": change, "runs": runs}));
    }
    if json_out {
        println!("{}", json!({ "scenarios": rows }));
    }
    Ok(())
}

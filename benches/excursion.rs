//! How much of an unannounced weakening's sag the coordinator lets through (issue 11 part
//! 5): every shipped scenario (config/scenarios/*.toml) with a robot's own gain event is
//! run offline twice with each of its events made unannounced (`announced = false`, its
//! duration kept: a step stays a step) — compensated (the coordinator's latency and
//! command lead of the scenario's `[compensation]`, the torque-rate limits and envelopes
//! of its robots) and not (`compensate = false`) — and each event's largest excursion of the
//! reference point (`EventRecord.max_excursion`, m) compensated is printed as a
//! percentage of the uncompensated one. A third run, compensated with zero latency and
//! zero command lead, gives what the rest — the torque-rate-limited ramp, the envelopes,
//! the control period — lets through by itself: the floor latency cannot beat. Goals
//! (issue 27): every event ≤ 3 % and ≤ 1.2× its own floor.
//! Run: `cargo bench --bench excursion` (`-- --json` for figures).

use std::path::{Path, PathBuf};

use dyad_offline::Runner;
use dyad_scenario::Scenario;
use serde_json::json;

type Error = Box<dyn std::error::Error + Send + Sync>;

/// The goals: the worst excursion compensated, % of the uncompensated one, and over the
/// same event's zero-latency floor.
const GOAL_PERCENT: f64 = 3.0;
const GOAL_OVER_FLOOR: f64 = 1.2;

/// How a variant compensates.
#[derive(Clone, Copy, PartialEq)]
enum Compensation {
    Off,
    /// With the scenario's latency and command lead.
    Configured,
    /// With zero latency and zero command lead.
    Instant,
}

/// The scenario at `path` with its events unannounced and compensated as `how`.
fn variant(path: &Path, how: Compensation) -> Result<Scenario, Error> {
    let mut scenario = Scenario::load(path)?;
    for e in &mut scenario.file.events {
        e.announced = false;
    }
    let c = &mut scenario.file.compensation;
    c.compensate = how != Compensation::Off;
    if how == Compensation::Instant {
        c.command_lead = 0.0;
        scenario.file.coordinator_latency = 0.0;
    }
    Ok(scenario)
}

/// Each event's largest excursion (m).
fn excursions(scenario: &Scenario) -> Result<Vec<f64>, Error> {
    let report = Runner::new(scenario)?.run(|_| {})?;
    Ok(report.events.iter().map(|e| e.max_excursion).collect())
}

fn main() -> Result<(), Error> {
    let json = std::env::args().any(|a| a == "--json");
    let dir = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenarios"));
    let files = Scenario::files_in(&dir)?;
    if !json {
        println!(
            "unannounced weakenings, offline: the largest excursion compensated vs not (goal ≤ {:.0} % and ≤ {GOAL_OVER_FLOOR}× its zero-latency floor)",
            GOAL_PERCENT
        );
        println!(
            "{:<34} {:>7} {:>16} {:>18} {:>9} {:>22}",
            "scenario",
            "event",
            "compensated (µm)",
            "uncompensated (µm)",
            "ratio",
            "at zero latency (ratio)"
        );
    }
    let mut rows = Vec::new();
    let (mut worst, mut worst_floor, mut worst_over): (f64, f64, f64) = (0.0, 0.0, 0.0);
    for path in &files {
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let with = variant(path, Compensation::Configured)?;
        if with.file.events.is_empty() {
            continue;
        }
        let compensated = excursions(&with)?;
        let uncompensated = excursions(&variant(path, Compensation::Off)?)?;
        let instant = excursions(&variant(path, Compensation::Instant)?)?;
        for (i, ((c, u), z)) in compensated
            .iter()
            .zip(&uncompensated)
            .zip(&instant)
            .enumerate()
        {
            let of = |x: f64| if *u > 0.0 { x / u } else { f64::NAN };
            let (ratio, floor) = (of(*c), of(*z));
            worst = worst.max(ratio);
            worst_floor = worst_floor.max(floor);
            // An event nothing lets through (an announced ramp's) has no floor to exceed.
            if *z > 1e-3 * u {
                worst_over = worst_over.max(c / z);
            }
            if !json {
                println!(
                    "{name:<34} {:>7} {:>16.3} {:>18.1} {:>8.3} % {:>20.3} %",
                    i + 1,
                    c * 1e6,
                    u * 1e6,
                    ratio * 100.0,
                    floor * 100.0
                );
            }
            rows.push(json!({
                "scenario": name, "event": i + 1,
                "compensated_m": c, "uncompensated_m": u, "percent": ratio * 100.0,
                "zero_latency_m": z, "zero_latency_percent": floor * 100.0,
            }));
        }
    }
    if json {
        println!(
            "{}",
            json!({"events": rows, "worst_percent": worst * 100.0,
                   "worst_zero_latency_percent": worst_floor * 100.0,
                   "worst_over_floor": worst_over})
        );
    } else {
        let verdict = |met: bool| if met { "met" } else { "NOT met" };
        println!(
            "worst: {:.3} % — goal ≤ {GOAL_PERCENT:.0} %: {}; at zero latency and lead: {:.3} %",
            worst * 100.0,
            verdict(worst * 100.0 <= GOAL_PERCENT),
            worst_floor * 100.0
        );
        println!(
            "worst over its own floor: {worst_over:.2}× — goal ≤ {GOAL_OVER_FLOOR}×: {}",
            verdict(worst_over <= GOAL_OVER_FLOOR)
        );
    }
    Ok(())
}

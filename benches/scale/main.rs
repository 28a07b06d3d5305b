//! How the coordinator's cost grows with its team (issue 11 part 4), for n = 2, 4, 8, 16,
//! 32 robot partners: Pandas on a circle of radius 0.65 m around the load, each facing it
//! at the reference scenario's q0 (so their grasp points meet near the centre, as the two
//! Pandas' do), at 500 1/s² with the Panda's envelope, energy tank and torque-rate limits.
//! Their states are the agents' own (`dyad_decide::ArmAgent`, as the agent daemon makes
//! them); one partner weakens to 250 1/s² and recovers, again and again.
//!
//! 1. **Plan** (in this process, no network): the coordinator's state machine — the one
//!    the daemon and `dyad scenario run` drive — timed from the weakened state's arrival
//!    to its commands (`Coordinator::on_state`), the relaxation when the partner recovers,
//!    and `Coordinator::status` (the prediction and the deviation polytope of the
//!    reference scenario's ±20 N / ±2 N·m box); the `TeamStatus` size as JSON.
//! 2. **Network**: `dyad coordinator` as a process on loopback (plain TCP), fed by this
//!    process's n synthetic partners (a liveliness token each, states at 100 Hz): the
//!    compensation latency from publishing the weakened state to the first gain command
//!    received, and the coordinator's CPU use (its /proc utime + stime over the run's
//!    wall time; 100 % = one core).
//!
//! 3. **Teams on one bus**: t = 1, 2, 4, 8 teams of two Pandas, each with its own
//!    `dyad coordinator` and synthetic pair, all clients of one `dyad router` on loopback;
//!    every team weakens and recovers as in part 2, the teams' cycles spread over a
//!    second. Per t: the first team's latency and every team's, and the coordinators' CPU.
//!
//! Parts 1 and 2 run per envelope case: `panda`, the Panda's own envelope (nothing binds
//! at n ≥ 4), and `binding`, where every compensator may take up only part of its share
//! of the loss at every n — ω_max² = 500 (1 + 0.35/(n − 1)) 1/s² and kp_max = 500 (1 +
//! 0.2/(n − 1)) 1/s² on each arm, so the n − 1 compensators together could add at most
//! 0.35 and 0.2 of the 250 1/s² lost, if the geometry let them — and the plan is the
//! bounded SDP at every size. Each row says what bound.
//!
//! Goals: plan p99 ≤ 300 µs at n = 2, ≤ 1 ms for n ≤ 8 and ≤ 2 ms at 16, whatever binds
//! (issue 27); latency p99 ≤ 2 ms at 16 partners; one team's latency unchanged within
//! noise up to 8 teams. The growth law is fitted from the figures (the exponent of plan
//! time against n between 8 and 32).
//! Run: `cargo bench --bench scale` (`-- --sizes 2,4,8|none --envelopes panda,binding
//! --no-network --teams 1,8|none --plans N --weakenings N --json`; `-- --help`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use dyad_bus::probe::percentile;
use dyad_decide::{AgentTiming, Coordinator, Outputs, Policy};
use dyad_proto::keys::{self, Id};
use dyad_proto::messages::{CommandRef, GainCommand, PartnerState};
use dyad_proto::validate::RejectCounters;
use dyad_scenario::{ArmSetup, Scenario};
use nalgebra::{DVector, Vector3};
use serde_json::{Value, json};

mod network;
mod plan;
mod report;
mod team;

use network::*;
use plan::*;
use report::*;
use team::*;

type Error = Box<dyn std::error::Error + Send + Sync>;

/// The envelope every arm of a size's team has (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
enum EnvelopeCase {
    Panda,
    Binding,
}

impl EnvelopeCase {
    fn name(self) -> &'static str {
        match self {
            Self::Panda => "panda",
            Self::Binding => "binding",
        }
    }

    fn parse(s: &str) -> Result<Self, Error> {
        match s {
            "panda" => Ok(Self::Panda),
            "binding" => Ok(Self::Binding),
            _ => Err(format!("--envelopes: {s:?} is neither panda nor binding").into()),
        }
    }
}

const USAGE: &str = "cargo bench --bench scale -- [--sizes N,N,…|none] \
[--envelopes panda,binding] [--no-network] [--teams N,N,…|none] [--plans N] \
[--weakenings N] [--json]
  --sizes       robot partners per team, 2..=64 (default 2,4,8,16,32; none: skip)
  --envelopes   panda: the Panda's envelope; binding: ω_max and kp_max bind at every n
                (default both)
  --no-network  the plan only, no coordinator process (part 2 skipped)
  --teams       teams of two on one router, 1..=16 (default 1,2,4,8; none: skip)
  --plans       plans per size and envelope (default 200, at least 2)
  --weakenings  weakenings per network run (default 20, at least 2)
  --json        one JSON document instead of the table";

struct Options {
    sizes: Vec<usize>,
    envelopes: Vec<EnvelopeCase>,
    /// Part 2 run.
    network: bool,
    plans: usize,
    weakenings: usize,
    json: bool,
    /// Part 3's team counts (empty: part 3 not run).
    teams: Vec<usize>,
}

fn options() -> Result<Options, Error> {
    let mut o = Options {
        sizes: vec![2, 4, 8, 16, 32],
        envelopes: vec![EnvelopeCase::Panda, EnvelopeCase::Binding],
        network: true,
        plans: 200,
        weakenings: 20,
        json: false,
        teams: vec![1, 2, 4, 8],
    };
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--sizes" => {
                let list = args.next().ok_or("--sizes N,N,… (or none)")?;
                o.sizes = if list == "none" {
                    vec![]
                } else {
                    list.split(',').map(str::parse).collect::<Result<_, _>>()?
                }
            }
            "--teams" => {
                let list = args.next().ok_or("--teams N,N,… (or none)")?;
                o.teams = if list == "none" {
                    vec![]
                } else {
                    list.split(',').map(str::parse).collect::<Result<_, _>>()?
                }
            }
            "--envelopes" => {
                let list = args.next().ok_or("--envelopes panda,binding")?;
                o.envelopes = list
                    .split(',')
                    .map(EnvelopeCase::parse)
                    .collect::<Result<_, _>>()?;
            }
            "--no-network" => o.network = false,
            "--help" | "-h" => {
                println!("{USAGE}");
                std::process::exit(0);
            }
            "--plans" => o.plans = args.next().ok_or("--plans N")?.parse()?,
            "--weakenings" => o.weakenings = args.next().ok_or("--weakenings N")?.parse()?,
            "--json" => o.json = true,
            // cargo bench passes --bench; other harness flags are not ours.
            _ => {}
        }
    }
    if o.sizes.iter().any(|&n| !(2..=64).contains(&n)) {
        return Err("--sizes: each between 2 and 64 (a team status lists at most 64)".into());
    }
    if o.teams.iter().any(|&t| !(1..=16).contains(&t)) {
        return Err("--teams: each between 1 and 16".into());
    }
    if o.plans < 2 || o.weakenings < 2 {
        return Err("--plans and --weakenings: at least 2".into());
    }
    Ok(o)
}

/// Wall time a size's plans may take, at least 4 plans (large teams plan slowly).
const PLAN_BUDGET: Duration = Duration::from_secs(20);
/// Wall time a size's network run may take, at least 2 weakenings.
const NET_BUDGET: Duration = Duration::from_secs(40);

fn main() -> Result<(), Error> {
    let o = options()?;
    let say = |s: &str| {
        if !o.json {
            println!("{s}");
        }
    };
    say("coordinator scale: n Pandas on a circle, one weakens 500 → 250 1/s² and recovers");
    say(&format!(
        "{:>3} | {:>8} | {:>22} | {:>22} | {:>16} | {:>12} | {:>22} | {:>6} | binding bounds",
        "n",
        "envelope",
        "plan p50/p99 (µs)",
        "relax p50/p99 (µs)",
        "status (µs) p50",
        "status (B)",
        "latency p50/p99 (µs)",
        "CPU %"
    ));
    let rt = tokio::runtime::Runtime::new()?;
    let mut rows = Vec::new();
    for &n in &o.sizes {
        for &case in &o.envelopes {
            let row = size_figures(&o, &rt, n, case)?;
            say(&size_line(&row));
            rows.push(row);
        }
    }
    let team_rows = teams_rows(&o, &rt, &say)?;
    // The growth law: plan time ∝ n^a, a from the log-log slope over n ≥ 8.
    let fit: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r["n"].as_u64().unwrap_or(0) >= 8 && r["envelope"] == o.envelopes[0].name())
        .filter_map(|r| Some(((r["n"].as_f64()?).ln(), r["plan_us"]["p50"].as_f64()?.ln())))
        .collect();
    let exponent = slope(&fit);
    let goals = goals(&rows);
    if o.json {
        println!(
            "{}",
            json!({"sizes": rows, "teams": team_rows, "plan_time_exponent": exponent, "goals": goals})
        );
    } else {
        if let Some(a) = exponent {
            println!("growth: plan time ∝ n^{a:.2} (log-log slope of the p50 over n ≥ 8)");
        }
        for g in goals.as_array().into_iter().flatten() {
            let mark = if g["met"] == true { "met" } else { "NOT met" };
            println!(
                "goal n = {}, {}: {} ≤ {} µs: {mark} ({:.0} µs)",
                g["n"],
                g["envelope"].as_str().unwrap_or("?"),
                g["figure"].as_str().unwrap_or("?"),
                g["limit_us"],
                g["value_us"].as_f64().unwrap_or(f64::NAN)
            );
        }
        println!(
            "(latency p99 of {} weakenings per size: the largest but one or the largest)",
            o.weakenings
        );
    }
    Ok(())
}

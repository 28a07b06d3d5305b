//! The figures as rows and text, the goals they are checked against, the growth law.

use super::*;

/// Part 3: a row per team count.
pub(super) fn teams_rows(
    o: &Options,
    rt: &tokio::runtime::Runtime,
    say: &dyn Fn(&str),
) -> Result<Vec<Value>, Error> {
    let mut team_rows = Vec::new();
    if !o.teams.is_empty() {
        say(
            "teams on one bus: t teams of two Pandas, one dyad router, each team's coordinator its client",
        );
        say(&format!(
            "{:>3} | {:>26} | {:>26} | {:>16}",
            "t", "first team p50/p99 (µs)", "all teams p50/p99 (µs)", "CPU % (max)"
        ));
        let pair = states(&team_scenario(2, EnvelopeCase::Panda)?)?;
        for &t in &o.teams {
            let teams = rt.block_on(teams_figures(
                &pair,
                t,
                o.weakenings,
                Duration::from_secs(2),
            ))?;
            let first = &teams[0].latencies;
            let all: Vec<Duration> = teams.iter().flat_map(|f| f.latencies.clone()).collect();
            let cpu = teams.iter().map(|f| f.cpu_percent).fold(0.0, f64::max);
            let row = json!({
                "teams": t,
                "first_team_latency_us": {"p50": us(first, 50.0), "p99": us(first, 99.0), "samples": first.len()},
                "all_teams_latency_us": {"p50": us(&all, 50.0), "p99": us(&all, 99.0), "samples": all.len()},
                "coordinator_cpu_percent_max": cpu,
            });
            say(&format!(
                "{t:>3} | {:>12.0} / {:>11.0} | {:>12.0} / {:>11.0} | {cpu:>16.1}",
                us(first, 50.0),
                us(first, 99.0),
                us(&all, 50.0),
                us(&all, 99.0),
            ));
            team_rows.push(row);
        }
    }
    Ok(team_rows)
}

/// Parts 1 and 2 for `n` partners with the envelope of `case`: one JSON row.
pub(super) fn size_figures(
    o: &Options,
    rt: &tokio::runtime::Runtime,
    n: usize,
    case: EnvelopeCase,
) -> Result<Value, Error> {
    let scenario = team_scenario(n, case)?;
    let mut policy = scenario.file.compensation.clone();
    // The daemon's status carries the reference coordinator's deviation polytope.
    policy.wrench_box = Some(reference_wrench_box()?);
    let team = states(&scenario)?;
    let p = plan_figures(&policy, &team, o.plans)?;
    let net = if o.network {
        // An answer may take a few plans' time (the daemon plans again as states move).
        let slowest = p.compensation.iter().max().copied().unwrap_or_default();
        let within = Duration::from_secs(2).max(slowest * 10);
        Some(rt.block_on(network_figures(&team, o.weakenings, within))?)
    } else {
        None
    };
    let latencies = net.as_ref().map_or(&[][..], |f| &f.latencies[..]);
    Ok(json!({
        "n": n,
        "envelope": case.name(),
        "plan_us": {"p50": us(&p.compensation, 50.0), "p99": us(&p.compensation, 99.0), "samples": p.compensation.len()},
        "relaxation_us": {"p50": us(&p.relaxation, 50.0), "p99": us(&p.relaxation, 99.0)},
        "status_us": {"p50": us(&p.status, 50.0), "p99": us(&p.status, 99.0)},
        "status_bytes": p.status_bytes,
        "commands_per_plan": p.commands,
        "binding_bounds": p.binding,
        "latency_us": {"p50": us(latencies, 50.0), "p99": us(latencies, 99.0), "samples": latencies.len()},
        "coordinator_cpu_percent": net.map_or(f64::NAN, |f| f.cpu_percent),
    }))
}

/// A size's row of the table.
pub(super) fn size_line(row: &Value) -> String {
    let f = |a: &str, b: &str| row[a][b].as_f64().unwrap_or(f64::NAN);
    let binding: Vec<&str> = row["binding_bounds"]
        .as_array()
        .map(|b| b.iter().filter_map(Value::as_str).collect())
        .unwrap_or_default();
    format!(
        "{:>3} | {:>8} | {:>10.0} / {:>9.0} | {:>10.0} / {:>9.0} | {:>16.0} | {:>12} | {:>10.0} / {:>9.0} | {:>6.1} | {}",
        row["n"].as_u64().unwrap_or(0),
        row["envelope"].as_str().unwrap_or("?"),
        f("plan_us", "p50"),
        f("plan_us", "p99"),
        f("relaxation_us", "p50"),
        f("relaxation_us", "p99"),
        f("status_us", "p50"),
        row["status_bytes"].as_u64().unwrap_or(0),
        f("latency_us", "p50"),
        f("latency_us", "p99"),
        row["coordinator_cpu_percent"].as_f64().unwrap_or(f64::NAN),
        if binding.is_empty() {
            "none".to_string()
        } else {
            binding.join(", ")
        },
    )
}

/// The plan's p99 goals (issue 27: ≤ 300 µs at n = 2, ≤ 1 ms for n ≤ 8, ≤ 2 ms at 16,
/// whatever binds) and the latency's at 16 partners (≤ 2 ms), each row's figure against
/// its limit.
pub(super) fn goals(rows: &[Value]) -> Value {
    let mut out = Vec::new();
    for r in rows {
        let n = r["n"].as_u64().unwrap_or(0);
        let plan_limit = match n {
            0..=2 => Some(300.0),
            3..=8 => Some(1000.0),
            9..=16 => Some(2000.0),
            _ => None,
        };
        let latency_limit = (n == 16).then_some(2000.0);
        for (figure, key, limit) in [
            ("plan p99", "plan_us", plan_limit),
            ("latency p99", "latency_us", latency_limit),
        ] {
            let (Some(limit), Some(value)) = (limit, r[key]["p99"].as_f64()) else {
                continue;
            };
            if value.is_nan() {
                continue;
            }
            out.push(json!({
                "n": n, "envelope": r["envelope"], "figure": figure,
                "limit_us": limit, "value_us": value, "met": value <= limit,
            }));
        }
    }
    Value::Array(out)
}

/// Least-squares slope of y on x.
pub(super) fn slope(p: &[(f64, f64)]) -> Option<f64> {
    if p.len() < 2 {
        return None;
    }
    let n = p.len() as f64;
    let (mx, my) = (
        p.iter().map(|q| q.0).sum::<f64>() / n,
        p.iter().map(|q| q.1).sum::<f64>() / n,
    );
    let sxx: f64 = p.iter().map(|q| (q.0 - mx).powi(2)).sum();
    let sxy: f64 = p.iter().map(|q| (q.0 - mx) * (q.1 - my)).sum();
    (sxx > 0.0).then(|| sxy / sxx)
}

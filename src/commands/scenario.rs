//! `dyad scenario run FILE`: a scenario in one process, no network (docs/architecture.md
//! §Scenario).

use std::path::PathBuf;

use dyad_offline::{Report, Runner, Scenario};
use plotters::prelude::*;

use crate::error::CliError;
use crate::format::{emit, emit_json, millimetres};

#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Run a scenario file to its end and report each phase: measured deviation of the
    /// reference point, the full team model's prediction, the paper's, the gains.
    ///
    /// The agents and the coordinator are the daemons' own state machines: a change is
    /// compensated only once an agent's state shows it, `coordinator_latency` (1.5 ms)
    /// later it reaches the agents, and it takes effect `command_lead` (3 ms) after the
    /// state that caused it — what `dyad demo` would do with the same file.
    Run(RunArgs),
}

#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// Scenario file, e.g. config/scenarios/two-pandas.toml.
    file: PathBuf,
    /// Print the report as JSON: {"phases": [{from, to, deviation, predicted, predicted_paper, gains, internal_wrench}], …}.
    #[arg(long)]
    json: bool,
    /// Draw the deviation over time, measured and predicted (like the paper's Fig. 5).
    #[arg(long)]
    figure: Option<PathBuf>,
    /// Leave the per-sample trace out of the JSON.
    #[arg(long)]
    no_trace: bool,
    /// Also predict every phase by the exact static solve (Newton on the controllers'
    /// static laws, the welds and the object's balance), from the state before it.
    #[arg(long)]
    exact: bool,
    /// Run the scenario a second time without compensation and draw both in --figure.
    #[arg(long)]
    compare: bool,
    /// The coordinator's command lead (s; overrides `[compensation] command_lead`): how
    /// long after the state that caused it an unannounced change's compensation starts.
    #[arg(long, value_name = "S")]
    command_lead: Option<f64>,
    /// The coordinator's latency offline (s; overrides `coordinator_latency`).
    #[arg(long, value_name = "S")]
    latency: Option<f64>,
}

/// Sets `[compensation] command_lead` from the command line (s, ≥ 0).
pub fn override_lead(scenario: &mut Scenario, lead: Option<f64>) -> Result<(), CliError> {
    if let Some(l) = lead {
        if !(l.is_finite() && l >= 0.0) {
            return Err(CliError::input(format!(
                "--command-lead {l}: must be ≥ 0 s"
            )));
        }
        scenario.file.compensation.command_lead = l;
    }
    Ok(())
}

pub fn run(command: Command) -> Result<(), CliError> {
    match command {
        Command::Run(args) => run_file(args),
    }
}

fn run_file(args: RunArgs) -> Result<(), CliError> {
    // What the agents and the coordinator refuse or warn of, as the daemons would log it.
    super::services::init_logs_at("warn");
    let mut scenario = Scenario::load(&args.file)?;
    override_lead(&mut scenario, args.command_lead)?;
    if let Some(l) = args.latency {
        if !(l.is_finite() && l >= 0.0) {
            return Err(CliError::input(format!("--latency {l}: must be ≥ 0 s")));
        }
        scenario.file.coordinator_latency = l;
    }
    let duration = scenario.file.duration;
    let runner = Runner::new(&scenario)?.with_exact(args.exact);
    let started = std::time::Instant::now();
    let mut shown = 0.0;
    let mut report = runner.run(|t| {
        if !args.json && t - shown >= 0.5 {
            shown = t;
            eprint!("\rsimulated {t:.1} / {duration:.1} s");
        }
    })?;
    if !args.json {
        eprintln!(
            "\rsimulated {duration:.1} s in {:.1} s",
            started.elapsed().as_secs_f64()
        );
    }
    let uncompensated = if args.compare {
        let mut alone = scenario.clone();
        alone.file.compensation.compensate = false;
        let r = Runner::new(&alone)?.run(|_| {})?;
        if !args.json {
            for (a, b) in report.phases.iter().zip(&r.phases) {
                let d = [
                    b.deviation[0] - a.deviation[0],
                    b.deviation[1] - a.deviation[1],
                    b.deviation[2] - a.deviation[2],
                ];
                eprintln!(
                    "without compensation, phase {:.2} – {:.2} s ends {:.3} µm away",
                    a.from,
                    a.to,
                    norm(&d) * 1e6
                );
            }
        }
        Some(r)
    } else {
        None
    };
    if let Some(path) = &args.figure {
        draw(path, &report, uncompensated.as_ref()).map_err(|e| CliError::Write {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
    }
    if args.json {
        if args.no_trace {
            report.trace.clear();
        }
        emit_json(&report)?;
    } else {
        emit(&table(&report));
    }
    Ok(())
}

fn norm(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn table(r: &Report) -> String {
    let mut out = vec![format!("scenario {}", r.scenario)];
    phase_lines(r, &mut out);
    exact_lines(r, &mut out);
    event_lines(r, &mut out);
    compensation_lines(r, &mut out);
    out.push(
        "err: the full model at the phase's end configuration; nominal: at its start (before \
         the load); paper: eqs. (21)–(22) position-only"
            .into(),
    );
    out.push(format!(
        "largest weld drift {:.2e} m, {:.2e} rad",
        r.max_weld_drift[0], r.max_weld_drift[1]
    ));
    out.extend(r.arms.iter().map(torque_line));
    out.join("\n")
}

/// The phases: measured against the full, nominal and paper's predictions, with the
/// internal wrench of each.
fn phase_lines(r: &Report, out: &mut Vec<String>) {
    out.push(format!(
        "{:>13}  {:^29}  {:^29}  {:^29}  {:>9} {:>11} {:>10}",
        "phase (s)",
        "measured δ_o (mm)",
        "predicted, full 6D (mm)",
        "paper's form (mm)",
        "err (µm)",
        "nominal (µm)",
        "paper (µm)"
    ));
    for p in &r.phases {
        let err = [
            p.predicted[0] - p.deviation[0],
            p.predicted[1] - p.deviation[1],
            p.predicted[2] - p.deviation[2],
        ];
        let errp = [
            p.predicted_paper[0] - p.deviation[0],
            p.predicted_paper[1] - p.deviation[1],
            p.predicted_paper[2] - p.deviation[2],
        ];
        let errn = [
            p.predicted_nominal[0] - p.deviation[0],
            p.predicted_nominal[1] - p.deviation[1],
            p.predicted_nominal[2] - p.deviation[2],
        ];
        out.push(format!(
            "{:>5.2} – {:>5.2}  {}  {}  {}  {:>9.3} {:>11.2} {:>10.2}",
            p.from,
            p.to,
            millimetres(&p.deviation),
            millimetres(&p.predicted),
            millimetres(&p.predicted_paper),
            norm(&err) * 1e6,
            norm(&errn) * 1e6,
            norm(&errp) * 1e6
        ));
        out.push(internal_line(p));
    }
}

/// The exact static solve's prediction per phase, when the run made it.
fn exact_lines(r: &Report, out: &mut Vec<String>) {
    if r.phases.iter().any(|p| p.predicted_exact.is_some()) {
        out.push("exact static solve, from the state before each phase:".into());
        for p in &r.phases {
            if let Some(e) = &p.predicted_exact {
                let err = [
                    e[0] - p.deviation[0],
                    e[1] - p.deviation[1],
                    e[2] - p.deviation[2],
                ];
                out.push(format!(
                    "{:>5.2} – {:>5.2}  {}  error {:.4} µm",
                    p.from,
                    p.to,
                    millimetres(e),
                    norm(&err) * 1e6
                ));
            }
        }
    }
}

/// How far the deviation moved at each event, and each event's largest excursion.
fn event_lines(r: &Report, out: &mut Vec<String>) {
    for pair in r.phases.windows(2) {
        let (a, b) = (&pair[0], &pair[1]);
        let d = [
            b.deviation[0] - a.deviation[0],
            b.deviation[1] - a.deviation[1],
            b.deviation[2] - a.deviation[2],
        ];
        if r.events.iter().any(|e| (e.at - a.to).abs() < 1e-9) {
            out.push(format!(
                "after the event at {:.2} s the deviation moved by {:.3} µm",
                a.to,
                norm(&d) * 1e6
            ));
        }
    }
    for e in &r.events {
        out.push(format!(
            "event {:.2} s ({}, ramp {:.2} s): largest excursion {:.3} µm",
            e.at,
            e.robot,
            e.duration,
            e.max_excursion * 1e6
        ));
    }
}

/// Each compensation: its trigger, the gains commanded, and a binding bound's deficit.
fn compensation_lines(r: &Report, out: &mut Vec<String>) {
    for c in &r.compensations {
        let gains: Vec<String> = c
            .commands
            .iter()
            .map(|(name, k)| {
                format!(
                    "{name} diag [{}]",
                    (0..6)
                        .map(|i| format!("{:.1}", k[i][i]))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            })
            .collect();
        out.push(format!(
            "compensation at {:.3} s ({}): {}{}",
            c.at,
            c.trigger,
            gains.join("; "),
            if c.bound_binds {
                format!(
                    " — a gain bound binds ({}), deficit {:.3}",
                    c.binding_bounds.join(", "),
                    c.remaining_deficit_norm
                )
            } else {
                String::new()
            }
        ));
    }
}

/// An arm's largest commanded torque rate (τ − g, every control tick) against its limit.
fn torque_line(a: &dyad_offline::runner::ArmTorques) -> String {
    let e = &a.extremes;
    let (joint, rate) =
        e.max_torque_rate
            .iter()
            .copied()
            .enumerate()
            .fold(
                (0, 0.0),
                |best, (j, r)| if r > best.1 { (j, r) } else { best },
            );
    let limit = e
        .torque_rate_limit
        .get(joint)
        .copied()
        .unwrap_or(f64::INFINITY);
    let verdict = match e.first_over_rate_limit {
        Some(t) => format!(
            "over the robot's limit on {} tick{}, first at {t:.3} s — a real arm would refuse it",
            e.ticks_over_rate_limit,
            if e.ticks_over_rate_limit == 1 {
                ""
            } else {
                "s"
            }
        ),
        None => "within the robot's limit".into(),
    };
    let torque = e.max_torque.iter().copied().fold(0.0, f64::max);
    let limiter = match a.limiter {
        Some(l) if l.limited_ticks > 0 => format!(
            "; its torque limiter bound on {} tick{} (first at {:.3} s, largest correction {:.3} N·m)",
            l.limited_ticks,
            if l.limited_ticks == 1 { "" } else { "s" },
            l.first_limited.unwrap_or(f64::NAN),
            l.max_correction
        ),
        Some(_) => "; its torque limiter never bound".into(),
        None => String::new(),
    };
    let tank = match a.tank {
        Some(t) => format!(
            "; energy tank {:.4} J at its lowest (minimum {:.4}), {}, books closed to {:.1e} J",
            t.lowest,
            t.minimum,
            match t.first_slowed {
                Some(at) => format!(
                    "slowed {} stiffening ticks, first at {at:.3} s",
                    t.slowed_ticks
                ),
                None => "never slowed a stiffening".into(),
            },
            t.balance_error()
        ),
        None => String::new(),
    };
    format!(
        "{}: largest torque rate {rate:.0} N·m/s (joint {}, limit {limit:.0}), {verdict}; largest |τ − g| {torque:.2} N·m{limiter}{tank}",
        a.name,
        joint + 1
    )
}

fn draw(
    path: &PathBuf,
    r: &Report,
    alone: Option<&Report>,
) -> Result<(), Box<dyn std::error::Error>> {
    let root = SVGBackend::new(path, (1100, 900)).into_drawing_area();
    root.fill(&WHITE)?;
    let t_end = r.trace.last().map_or(1.0, |s| s.t);
    let panels = root.split_evenly((3, 1));
    for (axis, area) in panels.iter().enumerate() {
        let series = |f: fn(&dyad_offline::runner::Sample) -> [f64; 3]| -> Vec<(f64, f64)> {
            r.trace.iter().map(|s| (s.t, f(s)[axis] * 1e3)).collect()
        };
        let measured = series(|s| s.deviation);
        let predicted = series(|s| s.predicted);
        let without: Vec<(f64, f64)> = alone
            .map(|a| {
                a.trace
                    .iter()
                    .map(|s| (s.t, s.deviation[axis] * 1e3))
                    .collect()
            })
            .unwrap_or_default();
        let (lo, hi) = measured
            .iter()
            .chain(&predicted)
            .chain(&without)
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &(_, y)| {
                (lo.min(y), hi.max(y))
            });
        let pad = ((hi - lo) * 0.1).max(1e-3);
        let mut chart = ChartBuilder::on(area)
            .caption(
                format!(
                    "{} — deviation of the reference point along {}",
                    r.scenario,
                    ["x", "y", "z"][axis]
                ),
                ("sans-serif", 16),
            )
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..t_end, (lo - pad)..(hi + pad))?;
        chart.configure_mesh().x_desc("t (s)").y_desc("mm").draw()?;
        if !without.is_empty() {
            chart
                .draw_series(LineSeries::new(without, BLACK.mix(0.5).stroke_width(1)))?
                .label("simulated without compensation")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.mix(0.5)));
        }
        chart
            .draw_series(LineSeries::new(measured, BLUE.stroke_width(2)))?
            .label("simulated")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
        chart
            .draw_series(LineSeries::new(predicted, RED.mix(0.8).stroke_width(1)))?
            .label("predicted (full team model, current configuration)")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
        for e in &r.events {
            chart.draw_series(std::iter::once(PathElement::new(
                vec![(e.at, lo - pad), (e.at, hi + pad)],
                MAGENTA.mix(0.6),
            )))?;
        }
        chart
            .configure_series_labels()
            .border_style(BLACK)
            .background_style(WHITE.mix(0.8))
            .draw()?;
    }
    root.present()?;
    Ok(())
}

/// One line per phase: each partner's internal wrench at its grasp point (world axes),
/// predicted / measured force and moment magnitudes and the error (docs/team-model.md
/// §Internal wrench).
fn internal_line(p: &dyad_offline::Phase) -> String {
    let parts: Vec<String> = p
        .internal_wrench
        .iter()
        .map(|w| {
            format!(
                "{} |f| {:.3}/{:.3} N |m| {:.3}/{:.3} N·m (err {:.1e} N, {:.1e} N·m)",
                w.partner,
                norm(&[w.predicted[0], w.predicted[1], w.predicted[2]]),
                norm(&[w.measured[0], w.measured[1], w.measured[2]]),
                norm(&[w.predicted[3], w.predicted[4], w.predicted[5]]),
                norm(&[w.measured[3], w.measured[4], w.measured[5]]),
                w.error[0],
                w.error[1]
            )
        })
        .collect();
    format!(
        "{:>15}internal wrench, predicted/measured: {}",
        "",
        parts.join("; ")
    )
}

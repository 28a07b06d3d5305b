//! `dyad validate`: the paper's §IV sweep in simulation (see `dyad_offline::sweep` for
//! the filters), printed like its results next to its numbers.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use dyad_control::ControllerKind;
use dyad_offline::sweep::{ErrorTable, SweepOptions, SweepReport, sweep};
use indicatif::{ProgressBar, ProgressStyle};
use plotters::prelude::*;
use serde_json::json;

use crate::commands::load_robot;
use crate::error::CliError;
use crate::format::emit;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Random configurations drawn inside the joint limits.
    #[arg(long, default_value_t = 1000)]
    configs: usize,
    /// Seed of the configuration stream (ChaCha8, reproducible).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// joint | cartesian | cartesian-qp | quasi-static.
    #[arg(long, default_value = "cartesian")]
    controller: String,
    /// K_P = k·I (1/s²).
    #[arg(long, default_value_t = 500.0)]
    kp: f64,
    /// Force magnitude along each axis (N).
    #[arg(long, default_value_t = 20.0)]
    force: f64,
    /// Simulated time per run (s); the static phase is its end.
    #[arg(long, default_value_t = 1.0)]
    duration: f64,
    /// Robot: a built-in name (panda) or a robot TOML file.
    #[arg(long, default_value = "panda")]
    robot: String,
    /// Print JSON: {"nominal": {median, iqr, p5, p95, per_axis}, "actual": {…}, counts} (m).
    #[arg(long)]
    json: bool,
    /// Write every run (config, axis, sign, norms and errors in m) to this CSV file.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Draw the error profile over time of the runs along x (the paper's Fig. 2).
    #[arg(long)]
    figure: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<(), CliError> {
    let (_, model) = load_robot(&args.robot)?;
    let kind: ControllerKind = args
        .controller
        .parse()
        .map_err(|e: dyad_control::ControlError| CliError::input(e.to_string()))?;
    for (name, x) in [
        ("--kp", args.kp),
        ("--force", args.force),
        ("--duration", args.duration),
    ] {
        if !(x.is_finite() && x > 0.0) {
            return Err(CliError::input(format!("{name} must be a positive number")));
        }
    }
    if args.configs == 0 {
        return Err(CliError::input("--configs must be at least 1"));
    }
    let options = SweepOptions {
        configs: args.configs,
        seed: args.seed,
        kind,
        kp: args.kp,
        force: args.force,
        duration: args.duration,
        profile_period: args.figure.as_ref().map(|_| 0.005),
        ..SweepOptions::default()
    };
    let bar = ProgressBar::new(args.configs as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:40} {pos}/{len} configurations, {elapsed} elapsed, ETA {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let started = Instant::now();
    let report = sweep(&model, &options, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let elapsed = started.elapsed().as_secs_f64();
    if let Some(path) = &args.csv {
        write_csv(path, &report).map_err(|e| CliError::Write {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
    }
    if let Some(path) = &args.figure {
        draw(path, &report, &options).map_err(|e| CliError::Write {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
    }
    if args.json {
        emit(
            &json!({
                "nominal": report.nominal,
                "actual": report.actual,
                "tried": report.tried,
                "kept": report.kept,
                "runs": report.runs.len(),
                "rejected": report.rejected,
                "controller": kind.name(),
                "kp": args.kp,
                "force": args.force,
                "seconds": elapsed,
            })
            .to_string(),
        );
    } else {
        emit(&text(&report, &options, elapsed));
    }
    Ok(())
}

fn um(x: f64) -> String {
    format!("{:>9.4}", x * 1e6)
}

fn rows(name: &str, t: &ErrorTable) -> Vec<String> {
    let mut out = Vec::new();
    for axis in ["x", "y", "z"] {
        if let Some(s) = t.per_axis.get(axis) {
            out.push(format!(
                "{name:<22} {axis:>7} {} {} {} {}",
                um(s.median),
                um(s.iqr),
                um(s.p5),
                um(s.p95)
            ));
        }
    }
    out.push(format!(
        "{name:<22} {:>7} {} {} {} {}",
        "all",
        um(t.median),
        um(t.iqr),
        um(t.p5),
        um(t.p95)
    ));
    out
}

fn text(r: &SweepReport, o: &SweepOptions, elapsed: f64) -> String {
    let mut out = vec![
        format!(
            "{} control, K_P = {}·I, ±{} N along x, y, z; {} of {} configurations kept ({} runs), {:.1} s",
            o.kind.name(),
            o.kp,
            o.force,
            r.kept,
            r.tried,
            r.kept * 6,
            elapsed
        ),
        format!(
            "rejected: {}",
            if r.rejected.is_empty() {
                "none".to_string()
            } else {
                r.rejected
                    .iter()
                    .map(|(k, v)| format!("{v} {k}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            }
        ),
        "‖ε̂‖ − ‖ε_s‖ in µm:".to_string(),
        format!(
            "{:<22} {:>7} {:>9} {:>9} {:>9} {:>9}",
            "prediction", "force", "median", "IQR", "p5", "p95"
        ),
    ];
    out.extend(rows("at the nominal q", &r.nominal));
    out.extend(rows("at the current q", &r.actual));
    out.push("paper (§IV, Pinocchio + Gazebo): median 0.16 / 0.20 / 0.10 µm, IQR 4.61 / 5.67 / 3.59 µm (x / y / z)".into());
    out.join("\n")
}

fn write_csv(path: &PathBuf, r: &SweepReport) -> std::io::Result<()> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(
        f,
        "config,axis,sign,simulated_norm_m,error_nominal_m,error_actual_m"
    )?;
    for run in &r.runs {
        writeln!(
            f,
            "{},{},{},{:e},{:e},{:e}",
            run.config,
            ["x", "y", "z"][run.axis],
            run.sign,
            run.simulated_norm,
            run.error_nominal,
            run.error_actual
        )?;
    }
    f.flush()
}

/// Per-time percentiles of the profile rows (µm).
fn bands(rows: &[Vec<f64>], t: &[f64]) -> Vec<(f64, [f64; 5])> {
    t.iter()
        .enumerate()
        .map(|(k, &tk)| {
            let mut col: Vec<f64> = rows.iter().filter_map(|r| r.get(k).copied()).collect();
            col.sort_by(f64::total_cmp);
            let p = |q: f64| {
                if col.is_empty() {
                    0.0
                } else {
                    col[((col.len() - 1) as f64 * q).round() as usize] * 1e6
                }
            };
            (tk, [p(0.05), p(0.25), p(0.5), p(0.75), p(0.95)])
        })
        .collect()
}

fn draw(
    path: &PathBuf,
    r: &SweepReport,
    o: &SweepOptions,
) -> Result<(), Box<dyn std::error::Error>> {
    let Some(profile) = &r.profile else {
        return Err("no run was kept, nothing to draw".into());
    };
    let root = SVGBackend::new(path, (1200, 900)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((2, 2));
    let sets = [
        ("model at the nominal configuration", &profile.nominal),
        ("model at the current configuration", &profile.actual),
    ];
    for (col, (name, rows)) in sets.iter().enumerate() {
        let b = bands(rows, &profile.t);
        for (row, t0) in [(0, 0.0), (1, 0.5 * o.duration)] {
            let area = &panels[row * 2 + col];
            let part: Vec<&(f64, [f64; 5])> = b.iter().filter(|(t, _)| *t >= t0).collect();
            draw_panel(area, &part, (name, row, t0), o)?;
        }
    }
    root.present()?;
    Ok(())
}

/// One panel: the bands of `part` (the runs' percentiles over time from `t0`) for the
/// model `name`, the static phase in the second row.
fn draw_panel(
    area: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
    part: &[&(f64, [f64; 5])],
    (name, row, t0): (&str, usize, f64),
    o: &SweepOptions,
) -> Result<(), Box<dyn std::error::Error>> {
    let lo = part.iter().map(|(_, p)| p[0]).fold(f64::INFINITY, f64::min);
    let hi = part
        .iter()
        .map(|(_, p)| p[4])
        .fold(f64::NEG_INFINITY, f64::max);
    let pad = ((hi - lo) * 0.1).max(1e-6);
    let mut chart = ChartBuilder::on(area)
        .caption(
            format!(
                "‖ε̂‖ − ‖ε_s‖ (µm), ±{} N on x — {name}{}",
                o.force,
                if row == 1 { " (static phase)" } else { "" }
            ),
            ("sans-serif", 14),
        )
        .margin(8)
        .x_label_area_size(30)
        .y_label_area_size(70)
        .build_cartesian_2d(t0..o.duration, (lo - pad)..(hi + pad))?;
    chart
        .configure_mesh()
        .x_desc("t (s), force from t = 0")
        .y_desc("µm")
        .draw()?;
    let band = |i: usize, j: usize| -> Vec<(f64, f64)> {
        part.iter()
            .map(|(t, p)| (*t, p[i]))
            .chain(part.iter().rev().map(|(t, p)| (*t, p[j])))
            .collect()
    };
    chart
        .draw_series(std::iter::once(Polygon::new(
            band(0, 4),
            BLUE.mix(0.12).filled(),
        )))?
        .label("5–95 %")
        .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], BLUE.mix(0.12).filled()));
    chart
        .draw_series(std::iter::once(Polygon::new(
            band(1, 3),
            BLUE.mix(0.35).filled(),
        )))?
        .label("interquartile range")
        .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], BLUE.mix(0.35).filled()));
    chart
        .draw_series(LineSeries::new(
            part.iter().map(|(t, p)| (*t, p[2])),
            BLUE.stroke_width(2),
        ))?
        .label("median")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLUE));
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()?;
    Ok(())
}

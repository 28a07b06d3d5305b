//! `dyad polytope --figure`: the paper's Fig. 1 — deviation polytopes (eq. 19) of the three
//! controllers at its two configurations, for a force in the unit cube [−1, 1]³ N.

use std::path::PathBuf;

use dyad_deviation::{BoxBounds, Parallelotope, Space, deviation_polytope};
use dyad_model::Model;
use nalgebra::DVector;
use plotters::prelude::*;

use crate::commands::load_robot;
use crate::commands::predict::{ControllerName, controller_of, predict_at};
use crate::error::CliError;

/// The two configurations of Fig. 1 (rad).
const FIGURE_CONFIGURATIONS: [[f64; 7]; 2] = [
    [1.91, 1.08, -0.13, -1.18, 0.03, 2.19, 1.87],
    [-2.21, -1.64, -0.35, -1.81, -1.64, 1.67, 0.95],
];

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Write the figure to this SVG file.
    #[arg(long)]
    figure: PathBuf,
    /// Robot: a built-in name (panda) or a robot TOML file.
    #[arg(long, default_value = "panda")]
    robot: String,
}

/// One panel: a controller, its caption gains, the polytope at one configuration.
struct Panel {
    title: String,
    polytope: Parallelotope,
}

/// The gains of Fig. 1's caption: K_Pq = diag(1..7), K_Px = diag(1, 2, 3), quasi-static I₃.
fn caption_gains(name: ControllerName, n: usize) -> Vec<f64> {
    match name {
        ControllerName::Joint => (1..=n).map(|k| k as f64).collect(),
        ControllerName::Cartesian => vec![1.0, 2.0, 3.0],
        ControllerName::QuasiStatic => vec![1.0, 1.0, 1.0],
    }
}

fn panels(model: &Model) -> Result<Vec<Panel>, CliError> {
    let unit_cube = BoxBounds::cube(3, 1.0)?;
    let mut out = Vec::new();
    for (row, q) in FIGURE_CONFIGURATIONS.iter().enumerate() {
        let q = DVector::from_column_slice(q);
        for name in [
            ControllerName::Joint,
            ControllerName::Cartesian,
            ControllerName::QuasiStatic,
        ] {
            let (controller, space) =
                controller_of(name, &caption_gains(name, model.nq()), true, model.nq())?;
            debug_assert_eq!(space, Space::PositionOnly);
            let prediction = predict_at(model, &q, &controller, space)?;
            let title = match name {
                ControllerName::Joint => "joint computed torque, eq. (8)",
                ControllerName::Cartesian => "Cartesian computed torque, eq. (13)",
                ControllerName::QuasiStatic => "quasi-static, eq. (18)",
            };
            out.push(Panel {
                title: format!("config {} — {title}", row + 1),
                polytope: deviation_polytope(&prediction.compliance, &unit_cube)?,
            });
        }
    }
    Ok(out)
}

/// The six faces of a 3D parallelotope as vertex indices, in order around each face.
fn faces() -> Vec<[usize; 4]> {
    let mut out = Vec::new();
    for k in 0..3 {
        let (a, b) = ((k + 1) % 3, (k + 2) % 3);
        for side in [0, 1 << k] {
            let at = |i: usize, j: usize| side | (i << a) | (j << b);
            out.push([at(0, 0), at(1, 0), at(1, 1), at(0, 1)]);
        }
    }
    out
}

fn draw(path: &PathBuf, panels: &[Panel]) -> Result<(), Box<dyn std::error::Error>> {
    let root = SVGBackend::new(path, (1500, 1000)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = root.titled(
        "Deviation polytopes (mm) for a force in the unit cube [-1, 1]^3 N — Panda, panda_link8",
        ("sans-serif", 22),
    )?;
    for (area, panel) in root.split_evenly((2, 3)).iter().zip(panels) {
        let mm: Vec<(f64, f64, f64)> = panel
            .polytope
            .vertices()
            .iter()
            .map(|v| (v[0] * 1e3, v[1] * 1e3, v[2] * 1e3))
            .collect();
        let reach = mm
            .iter()
            .flat_map(|&(x, y, z)| [x.abs(), y.abs(), z.abs()])
            .fold(0.0_f64, f64::max)
            .max(1e-9)
            * 1.1;
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, ("sans-serif", 15))
            .margin(10)
            .build_cartesian_3d(-reach..reach, -reach..reach, -reach..reach)?;
        chart.with_projection(|mut p| {
            p.yaw = 0.6;
            p.pitch = 0.35;
            p.scale = 0.8;
            p.into_matrix()
        });
        chart
            .configure_axes()
            .light_grid_style(BLACK.mix(0.1))
            .max_light_lines(2)
            .x_formatter(&|x| format!("x {x:.0}"))
            .y_formatter(&|v| format!("z {v:.0}"))
            .z_formatter(&|v| format!("y {v:.0}"))
            .draw()?;
        // Plotters' y axis is vertical: plot (x, z, y) so that the robot's z is up.
        let up = |&(x, y, z): &(f64, f64, f64)| (x, z, y);
        for face in faces() {
            let pts: Vec<_> = face.iter().map(|&i| up(&mm[i])).collect();
            chart.draw_series(std::iter::once(Polygon::new(
                pts.clone(),
                BLUE.mix(0.18).filled(),
            )))?;
            let mut closed = pts;
            closed.push(closed[0]);
            chart.draw_series(LineSeries::new(closed, BLUE.stroke_width(1)))?;
        }
    }
    root.present()?;
    Ok(())
}

pub fn run(args: Args) -> Result<(), CliError> {
    let (_, model) = load_robot(&args.robot)?;
    let panels = panels(&model)?;
    draw(&args.figure, &panels).map_err(|e| CliError::Write {
        path: args.figure.display().to_string(),
        message: e.to_string(),
    })?;
    for p in &panels {
        let s = p.polytope.summary();
        let ext: Vec<String> = s
            .extents
            .iter()
            .map(|[lo, hi]| format!("{:.1}..{:.1}", lo * 1e3, hi * 1e3))
            .collect();
        println!(
            "{:<52} extents (mm) x {} y {} z {}, worst {:.1} mm",
            p.title,
            ext[0],
            ext[1],
            ext[2],
            s.max_norm * 1e3
        );
    }
    println!("wrote {}", args.figure.display());
    Ok(())
}

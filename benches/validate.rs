//! The default `dyad validate` sweep (1000 configurations, ±20 N on x, y, z, k = 500),
//! timed: the goal is ≤ 60 s on this 2-core machine. Run:
//! `cargo bench --bench validate`.

use std::time::Instant;

use dyad_model::RobotConfig;
use dyad_offline::sweep::{SweepOptions, sweep};

fn main() {
    let model = match RobotConfig::builtin("panda").and_then(|r| r.model()) {
        Ok(m) => m,
        Err(e) => {
            eprintln!("cannot build the Panda: {e}");
            std::process::exit(1);
        }
    };
    let options = SweepOptions::default();
    let started = Instant::now();
    let report = match sweep(&model, &options, &|| {}) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("sweep failed: {e}");
            std::process::exit(1);
        }
    };
    let seconds = started.elapsed().as_secs_f64();
    println!(
        "validate: {} configurations ({} kept, {} runs) in {seconds:.1} s — {:.1} configurations/s on {} threads",
        report.tried,
        report.kept,
        report.runs.len(),
        report.tried as f64 / seconds,
        rayon::current_num_threads()
    );
    println!(
        "  at the current configuration: median {:.4} µm, IQR {:.4} µm; at the nominal one: median {:.2} µm, IQR {:.1} µm",
        report.actual.median * 1e6,
        report.actual.iqr * 1e6,
        report.nominal.median * 1e6,
        report.nominal.iqr * 1e6
    );
}

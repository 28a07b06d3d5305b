//! The simulator's trace: the reference point's deviation sampled in **sim time**, as CSV.
//!
//! `SimStatus` carries the same deviation, but at a wall-clock rate: in lockstep a run may
//! be many times faster than real time, so its statuses are far apart in sim time and miss
//! transients. The trace is written from the step path instead, every `period` of sim
//! time, so a run can be measured as finely as the offline runner's trace
//! (`dyad_scenario::measure::TRACE_PERIOD`).
//!
//! Format: a header line [`HEADER`], then one row per sample, `t,dx,dy,dz,drx,dry,drz`:
//! t in s (sim time), `[dx, dy, dz]` the displacement of the reference point o from its
//! start (m) and `[drx, dry, drz]` its rotation vector log(R R₀ᵀ) (rad), world axes —
//! `Plant::deviation`, what `SimStatus.reference_deviation` carries. The first row is the
//! state before the first step (t = 0). Rows are buffered and flushed at the end.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use nalgebra::Vector6;
use serde::{Deserialize, Serialize};

use crate::{Sim, SimError};

/// The CSV's header line.
pub const HEADER: &str = "t,dx,dy,dz,drx,dry,drz";

/// Tolerance on the sample instants (s): the plant's clock is a sum of substeps.
const TIME_TOLERANCE: f64 = 1e-9;

/// One row of the trace.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TracePoint {
    /// Sim time (s).
    pub t: f64,
    /// Displacement of the reference point from its start (m, world axes).
    pub deviation: [f64; 3],
    /// Rotation of the reference frame from its start, log(R R₀ᵀ) (rad, world axes).
    pub rotation: [f64; 3],
}

/// Writes the trace, one row every `period` of sim time.
pub struct TraceWriter {
    path: PathBuf,
    out: BufWriter<File>,
    /// Sampling interval (s, sim time).
    period: f64,
    /// Sim time of the next row (s).
    next: f64,
}

impl TraceWriter {
    /// Creates (truncates) `path` and writes the header; `period` is in s of sim time.
    pub fn create(path: &Path, period: f64) -> Result<TraceWriter, SimError> {
        if !(period.is_finite() && period > 0.0) {
            return Err(SimError::Config(format!(
                "trace period {period} s must be > 0"
            )));
        }
        let io = |source| SimError::Trace {
            path: path.to_path_buf(),
            source,
        };
        let mut out = BufWriter::new(File::create(path).map_err(io)?);
        writeln!(out, "{HEADER}").map_err(io)?;
        Ok(TraceWriter {
            path: path.to_path_buf(),
            out,
            period,
            next: 0.0,
        })
    }

    /// Writes a row for the deviation `d` (m, rad) at sim time `t` (s) if `t` reached the
    /// next sample instant; call it with non-decreasing `t`.
    pub fn record(&mut self, t: f64, d: &Vector6<f64>) -> Result<(), SimError> {
        if t + TIME_TOLERANCE < self.next {
            return Ok(());
        }
        // `{}` prints the shortest text that reads back as the same f64.
        writeln!(
            self.out,
            "{t},{},{},{},{},{},{}",
            d[0], d[1], d[2], d[3], d[4], d[5]
        )
        .map_err(|source| SimError::Trace {
            path: self.path.clone(),
            source,
        })?;
        while self.next <= t + TIME_TOLERANCE {
            self.next += self.period;
        }
        Ok(())
    }

    /// Flushes the buffered rows to the file.
    pub fn finish(mut self) -> Result<(), SimError> {
        self.out.flush().map_err(|source| SimError::Trace {
            path: self.path.clone(),
            source,
        })
    }
}

/// Reads a trace written by [`TraceWriter`] (for the demo and tests).
pub fn read_trace(path: &Path) -> Result<Vec<TracePoint>, SimError> {
    let file = File::open(path).map_err(|source| SimError::Trace {
        path: path.to_path_buf(),
        source,
    })?;
    let bad = |line: usize, message: String| SimError::TraceFormat {
        path: path.to_path_buf(),
        line,
        message,
    };
    let mut points = Vec::new();
    for (i, line) in BufReader::new(file).lines().enumerate() {
        let line = line.map_err(|source| SimError::Trace {
            path: path.to_path_buf(),
            source,
        })?;
        let n = i + 1;
        if i == 0 {
            if line.trim() != HEADER {
                return Err(bad(n, format!("expected the header {HEADER:?}")));
            }
            continue;
        }
        if line.trim().is_empty() {
            continue;
        }
        let values = line
            .split(',')
            .map(|s| s.trim().parse::<f64>())
            .collect::<Result<Vec<f64>, _>>()
            .map_err(|e| bad(n, e.to_string()))?;
        let [t, dx, dy, dz, rx, ry, rz] = values[..] else {
            return Err(bad(n, format!("{} values, expected 7", values.len())));
        };
        points.push(TracePoint {
            t,
            deviation: [dx, dy, dz],
            rotation: [rx, ry, rz],
        });
    }
    Ok(points)
}

impl Sim {
    /// Records the plant's deviation now in the trace, if there is one (after a step).
    pub(crate) fn record_trace(&mut self) -> Result<(), SimError> {
        let t = self.plant.time();
        match &mut self.trace {
            Some(w) => w.record(t, &self.plant.deviation()),
            None => Ok(()),
        }
    }

    /// Flushes the trace and closes it (idempotent).
    pub(crate) fn finish_trace(&mut self) -> Result<(), SimError> {
        match self.trace.take() {
            Some(w) => w.finish(),
            None => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_every_period_read_back_exactly() {
        let dir = std::env::temp_dir().join(format!("dyad-sim-trace-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("trace.csv");
        let mut w = TraceWriter::create(&path, 0.005).unwrap();
        // A 1 kHz tick clock summed from 0.5 ms substeps, as the plant's is.
        let mut t = 0.0;
        let mut expected = Vec::new();
        for k in 0..=20 {
            let d = Vector6::new(
                k as f64 * 1e-4,
                -0.1 / 3.0,
                1e-12,
                0.0,
                2.0_f64.sqrt(),
                -1.0,
            );
            if k % 5 == 0 {
                expected.push((t, d));
            }
            w.record(t, &d).unwrap();
            t += 0.0005;
            t += 0.0005;
        }
        w.finish().unwrap();
        let back = read_trace(&path).unwrap();
        assert_eq!(back.len(), expected.len());
        for (p, (t, d)) in back.iter().zip(&expected) {
            assert_eq!(p.t, *t);
            assert_eq!(p.deviation, [d[0], d[1], d[2]]);
            assert_eq!(p.rotation, [d[3], d[4], d[5]]);
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn io_and_format_errors_name_the_file() {
        let missing = Path::new("/nonexistent-dyad-dir/trace.csv");
        let e = TraceWriter::create(missing, 0.005).err().unwrap();
        assert!(matches!(e, SimError::Trace { .. }));
        assert!(
            e.to_string().contains("/nonexistent-dyad-dir/trace.csv"),
            "{e}"
        );

        let dir = std::env::temp_dir().join(format!("dyad-sim-badtrace-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("trace.csv");
        std::fs::write(&path, format!("{HEADER}\n0,0,0,0,0,0,0\n0.005,1,2\n")).unwrap();
        let e = read_trace(&path).unwrap_err();
        assert!(matches!(e, SimError::TraceFormat { line: 3, .. }), "{e}");
        std::fs::write(&path, "t,x\n").unwrap();
        assert!(matches!(
            read_trace(&path),
            Err(SimError::TraceFormat { line: 1, .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

//! The simulator's trace: the reference point's deviation sampled in **sim time**, as CSV.
//!
//! `SimStatus` carries the same deviation, but at a wall-clock rate: in lockstep a run may
//! be many times faster than real time, so its statuses are far apart in sim time and miss
//! transients. The trace is written from the step path instead, every `period` of sim
//! time, so a run can be measured as finely as the offline runner's trace
//! (`dyad_scenario::measure::TRACE_PERIOD`).
//!
//! Format: a header line [`HEADER`] followed by one `tau:<arm>:<joint>` column per arm and
//! joint (joints from 1), then one row per sample, `t,dx,dy,dz,drx,dry,drz,τ…`: t in s
//! (sim time), `[dx, dy, dz]` the displacement of the reference point o from its start
//! (m) and `[drx, dry, drz]` its rotation vector log(R R₀ᵀ) (rad), world axes —
//! `Plant::deviation`, what `SimStatus.reference_deviation` carries — and each arm's
//! torque τ (N·m, gravity included) the plant stepped with up to t. The first row is the
//! state before the first step (t = 0). Rows are buffered and flushed at the end.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use nalgebra::{DVector, Vector6};
use serde::{Deserialize, Serialize};

use crate::SimError;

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
    /// Each arm's torque τ the plant stepped with up to `t` (N·m, gravity included), as
    /// `dyad scenario run`'s trace carries it.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub tau: BTreeMap<String, Vec<f64>>,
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
    /// Creates (truncates) `path` and writes the header, with a torque column per joint
    /// of each of `arms` (name, joints); `period` is in s of sim time.
    pub fn create(
        path: &Path,
        period: f64,
        arms: &[(String, usize)],
    ) -> Result<TraceWriter, SimError> {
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
        let mut header = HEADER.to_string();
        for (name, joints) in arms {
            if name.contains([',', ':']) {
                return Err(SimError::Config(format!(
                    "arm name {name:?} cannot name a trace column"
                )));
            }
            for j in 1..=*joints {
                header.push_str(&format!(",tau:{name}:{j}"));
            }
        }
        writeln!(out, "{header}").map_err(io)?;
        Ok(TraceWriter {
            path: path.to_path_buf(),
            out,
            period,
            next: 0.0,
        })
    }

    /// Writes a row for the deviation `d` (m, rad) and the arms' torques `tau` (N·m, in
    /// the header's order) at sim time `t` (s) if `t` reached the next sample instant;
    /// call it with non-decreasing `t`.
    pub fn record<'a>(
        &mut self,
        t: f64,
        d: &Vector6<f64>,
        tau: impl IntoIterator<Item = &'a DVector<f64>>,
    ) -> Result<(), SimError> {
        if t + TIME_TOLERANCE < self.next {
            return Ok(());
        }
        // `{}` prints the shortest text that reads back as the same f64.
        let mut row = format!("{t},{},{},{},{},{},{}", d[0], d[1], d[2], d[3], d[4], d[5]);
        for x in tau.into_iter().flat_map(|v| v.iter()) {
            row.push_str(&format!(",{x}"));
        }
        writeln!(self.out, "{row}").map_err(|source| SimError::Trace {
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
    // Per torque column, its arm.
    let mut columns: Vec<String> = Vec::new();
    for (i, line) in BufReader::new(file).lines().enumerate() {
        let line = line.map_err(|source| SimError::Trace {
            path: path.to_path_buf(),
            source,
        })?;
        let n = i + 1;
        if i == 0 {
            let Some(rest) = line.trim().strip_prefix(HEADER) else {
                return Err(bad(n, format!("expected the header {HEADER:?}")));
            };
            for c in rest.split(',').skip(1) {
                match c.split(':').collect::<Vec<_>>()[..] {
                    ["tau", arm, j] if j.parse::<usize>().is_ok() => columns.push(arm.to_string()),
                    _ => return Err(bad(n, format!("unknown column {c:?}"))),
                }
            }
            if !rest.is_empty() && columns.is_empty() {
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
        if values.len() != 7 + columns.len() {
            return Err(bad(
                n,
                format!("{} values, expected {}", values.len(), 7 + columns.len()),
            ));
        }
        let [t, dx, dy, dz, rx, ry, rz] = values[..7] else {
            return Err(bad(n, "fewer than 7 values".into()));
        };
        let mut tau: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        for (arm, x) in columns.iter().zip(&values[7..]) {
            tau.entry(arm.clone()).or_default().push(*x);
        }
        points.push(TracePoint {
            t,
            deviation: [dx, dy, dz],
            rotation: [rx, ry, rz],
            tau,
        });
    }
    Ok(points)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_every_period_read_back_exactly() {
        let dir = std::env::temp_dir().join(format!("dyad-sim-trace-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("trace.csv");
        let arms = [("left".to_string(), 2), ("right".to_string(), 1)];
        let mut w = TraceWriter::create(&path, 0.005, &arms).unwrap();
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
            let tau = [
                DVector::from_vec(vec![k as f64, -1.5]),
                DVector::from_vec(vec![1.0 / 3.0]),
            ];
            if k % 5 == 0 {
                expected.push((t, d, tau.clone()));
            }
            w.record(t, &d, &tau).unwrap();
            t += 0.0005;
            t += 0.0005;
        }
        w.finish().unwrap();
        let back = read_trace(&path).unwrap();
        assert_eq!(back.len(), expected.len());
        for (p, (t, d, tau)) in back.iter().zip(&expected) {
            assert_eq!(p.t, *t);
            assert_eq!(p.deviation, [d[0], d[1], d[2]]);
            assert_eq!(p.rotation, [d[3], d[4], d[5]]);
            assert_eq!(p.tau["left"], tau[0].as_slice());
            assert_eq!(p.tau["right"], tau[1].as_slice());
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn io_and_format_errors_name_the_file() {
        let missing = Path::new("/nonexistent-dyad-dir/trace.csv");
        let e = TraceWriter::create(missing, 0.005, &[]).err().unwrap();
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

//! A recorded stiffness to replay: rows `t,k` (k·I₃) or `t,kxx,kyy,kzz` (N/m), times
//! strictly increasing; an optional header line, blank lines and `#` comments skipped.

use std::path::Path;

use nalgebra::Matrix3;

use crate::HumanError;

/// Stiffness over time, linearly interpolated, held beyond its ends.
#[derive(Clone, Debug, PartialEq)]
pub struct StiffnessTable {
    times: Vec<f64>,
    diagonals: Vec<[f64; 3]>,
}

impl StiffnessTable {
    pub fn load(path: &Path) -> Result<StiffnessTable, HumanError> {
        let text = std::fs::read_to_string(path).map_err(|source| HumanError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        StiffnessTable::parse(&text).map_err(|message| HumanError::Csv {
            path: path.to_path_buf(),
            message,
        })
    }

    /// Parses CSV text; the error names the line.
    pub fn parse(text: &str) -> Result<StiffnessTable, String> {
        let mut times = Vec::new();
        let mut diagonals = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let fields: Vec<&str> = line.split(',').map(str::trim).collect();
            let values: Result<Vec<f64>, _> = fields.iter().map(|f| f.parse::<f64>()).collect();
            let Ok(values) = values else {
                if times.is_empty() && diagonals.is_empty() && n == first_content_line(text) {
                    continue; // a header
                }
                return Err(format!("line {}: not numbers: {line:?}", n + 1));
            };
            let (t, d) = match values.as_slice() {
                [t, k] => (*t, [*k; 3]),
                [t, a, b, c] => (*t, [*a, *b, *c]),
                _ => {
                    return Err(format!(
                        "line {}: {} columns (t,k or t,kxx,kyy,kzz)",
                        n + 1,
                        values.len()
                    ));
                }
            };
            if !t.is_finite() || d.iter().any(|k| !k.is_finite() || *k < 0.0) {
                return Err(format!(
                    "line {}: times must be finite, stiffness finite and ≥ 0",
                    n + 1
                ));
            }
            if times.last().is_some_and(|&last| t <= last) {
                return Err(format!("line {}: time {t} does not increase", n + 1));
            }
            times.push(t);
            diagonals.push(d);
        }
        if times.is_empty() {
            return Err("no rows".into());
        }
        Ok(StiffnessTable { times, diagonals })
    }

    /// K_h at `t` (N/m, diagonal).
    pub fn at(&self, t: f64) -> Matrix3<f64> {
        let i = self.times.partition_point(|&x| x <= t);
        let d = if i == 0 {
            self.diagonals[0]
        } else if i >= self.times.len() {
            self.diagonals[self.times.len() - 1]
        } else {
            let (t0, t1) = (self.times[i - 1], self.times[i]);
            let s = (t - t0) / (t1 - t0);
            let (a, b) = (self.diagonals[i - 1], self.diagonals[i]);
            [0, 1, 2].map(|j| a[j] + s * (b[j] - a[j]))
        };
        Matrix3::from_diagonal(&nalgebra::Vector3::from(d))
    }

    /// The first row's stiffness.
    pub fn first(&self) -> Matrix3<f64> {
        Matrix3::from_diagonal(&nalgebra::Vector3::from(self.diagonals[0]))
    }
}

fn first_content_line(text: &str) -> usize {
    text.lines()
        .position(|l| {
            let l = l.trim();
            !l.is_empty() && !l.starts_with('#')
        })
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_interpolates() {
        let t = StiffnessTable::parse("t,k\n0,400\n# tiring\n10,200\n").unwrap();
        assert_eq!(t.at(-1.0)[(0, 0)], 400.0);
        assert_eq!(t.at(5.0)[(1, 1)], 300.0);
        assert_eq!(t.at(20.0)[(2, 2)], 200.0);
        let t = StiffnessTable::parse("0,400,300,200\n1,200,150,100").unwrap();
        assert_eq!(t.at(0.5)[(1, 1)], 225.0);
        assert!(
            StiffnessTable::parse("0,1\n0,2")
                .unwrap_err()
                .contains("line 2")
        );
        assert!(
            StiffnessTable::parse("0,1,2")
                .unwrap_err()
                .contains("columns")
        );
        assert!(
            StiffnessTable::parse("t,k\n0,x")
                .unwrap_err()
                .contains("line 2")
        );
        assert!(StiffnessTable::parse("").is_err());
    }
}

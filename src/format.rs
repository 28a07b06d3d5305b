//! Output helpers: matrices as JSON lists of rows, and readable tables.

use nalgebra::{Dim, Matrix, RawStorage};

/// A matrix as a list of rows (the layout of the reference file).
pub fn rows<R: Dim, C: Dim, S: RawStorage<f64, R, C>>(m: &Matrix<f64, R, C, S>) -> Vec<Vec<f64>> {
    (0..m.nrows())
        .map(|i| (0..m.ncols()).map(|j| m[(i, j)]).collect())
        .collect()
}

/// The entries of a vector or matrix as one flat list (column vectors).
pub fn list<R: Dim, C: Dim, S: RawStorage<f64, R, C>>(m: &Matrix<f64, R, C, S>) -> Vec<f64> {
    m.iter().copied().collect()
}

/// A titled table, each entry scaled by `scale` and printed with `decimals` decimals.
pub fn table<R: Dim, C: Dim, S: RawStorage<f64, R, C>>(
    title: &str,
    m: &Matrix<f64, R, C, S>,
    scale: f64,
    decimals: usize,
) -> String {
    let cells: Vec<Vec<String>> = (0..m.nrows())
        .map(|i| {
            (0..m.ncols())
                .map(|j| format!("{:.*}", decimals, m[(i, j)] * scale))
                .collect()
        })
        .collect();
    let width = cells.iter().flatten().map(|c| c.len()).max().unwrap_or(1);
    let mut out = format!("{title}\n");
    for row in cells {
        let line: Vec<String> = row.iter().map(|c| format!("{c:>width$}")).collect();
        out.push_str("  ");
        out.push_str(&line.join("  "));
        out.push('\n');
    }
    out
}

/// Prints `text` and a newline on stdout; a closed pipe (`dyad … | head`) is not an error.
pub fn emit(text: &str) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{text}").and_then(|_| out.flush());
}

/// A point or displacement (m) as three millimetre columns, for the report tables.
pub fn millimetres(v: &[f64; 3]) -> String {
    format!(
        "{:>9.4} {:>9.4} {:>9.4}",
        v[0] * 1e3,
        v[1] * 1e3,
        v[2] * 1e3
    )
}

/// Prints `value` as one line of JSON ([`emit`]).
pub fn emit_json<T: serde::Serialize>(value: &T) -> Result<(), crate::error::CliError> {
    let text = serde_json::to_string(value)
        .map_err(|e| crate::error::CliError::input(format!("encoding the report: {e}")))?;
    emit(&text);
    Ok(())
}

//! Parsing of command-line numbers: comma-separated lists, finite values only.

use nalgebra::DVector;

/// A comma-separated list of finite numbers (`-1.2,0.3,…`); NaN and infinities are refused.
pub fn parse_list(s: &str) -> Result<Vec<f64>, String> {
    s.split(',')
        .map(|item| {
            let item = item.trim();
            let x: f64 = item
                .parse()
                .map_err(|_| format!("'{item}' is not a number"))?;
            if x.is_finite() {
                Ok(x)
            } else {
                Err(format!("'{item}' is not a finite number"))
            }
        })
        .collect()
}

/// A list of exactly `n` values for `what`.
pub fn vector_of(values: &[f64], n: usize, what: &str) -> Result<DVector<f64>, String> {
    if values.len() != n {
        return Err(format!("{what} has {} values, expected {n}", values.len()));
    }
    Ok(DVector::from_column_slice(values))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_parse_with_negatives_and_refuse_nan() {
        assert_eq!(parse_list("-1.2, 0.3,4").unwrap(), vec![-1.2, 0.3, 4.0]);
        assert!(parse_list("1,NaN").unwrap_err().contains("finite"));
        assert!(parse_list("1,,2").unwrap_err().contains("not a number"));
        assert!(parse_list("inf").is_err());
    }
}

/// A clap value: a comma-separated list of finite numbers.
#[derive(Clone, Debug)]
pub struct List(pub Vec<f64>);

/// clap's value parser for [`List`].
pub fn list_arg(s: &str) -> Result<List, String> {
    parse_list(s).map(List)
}

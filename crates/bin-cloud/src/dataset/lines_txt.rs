//! numpy `savetxt` / `loadtxt` text tables of segments (`bin_NNN.txt`).

use std::fmt::Write as _;
use std::path::Path;

use crate::error::CloudError;

/// Formats one value as numpy's `"%.18e"` does (`1.000000000000000000e+00`, `nan`, `-inf`).
pub fn format_numpy_e18(v: f64) -> String {
    if v.is_nan() {
        return "nan".to_string();
    }
    if v.is_infinite() {
        return if v > 0.0 { "inf" } else { "-inf" }.to_string();
    }
    let s = format!("{v:.18e}");
    match s.split_once('e') {
        Some((mantissa, exp)) => {
            let (sign, digits) = match exp.strip_prefix('-') {
                Some(d) => ('-', d),
                None => ('+', exp),
            };
            format!("{mantissa}e{sign}{digits:0>2}")
        }
        None => s,
    }
}

/// Writes segments `[x1, y1, z1, x2, y2, z2]` one per line, `"%.18e"` separated by single
/// spaces, exactly like `numpy.savetxt(path, rows)`.
pub fn write_lines_txt(path: &Path, rows: &[[f64; 6]]) -> Result<(), CloudError> {
    let mut text = String::new();
    for row in rows {
        let cells: Vec<String> = row.iter().map(|&v| format_numpy_e18(v)).collect();
        let _ = writeln!(text, "{}", cells.join(" "));
    }
    std::fs::write(path, text).map_err(|e| CloudError::io(path, e))
}

/// Parses a whitespace- (or `delimiter`-) separated float table the way `numpy.loadtxt` does:
/// `#` starts a comment, blank lines are skipped. Returns `(line number, values)` per row.
pub fn parse_float_table(
    path: &Path,
    text: &str,
    delimiter: Option<char>,
) -> Result<Vec<(usize, Vec<f64>)>, CloudError> {
    let mut rows = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let cells: Vec<&str> = match delimiter {
            Some(d) => line.split(d).map(str::trim).collect(),
            None => line.split_whitespace().collect(),
        };
        let values = cells
            .iter()
            .map(|c| {
                c.parse::<f64>().map_err(|_| {
                    CloudError::format(path, format!("line {}: {c:?} is not a number", i + 1))
                })
            })
            .collect::<Result<Vec<f64>, _>>()?;
        rows.push((i + 1, values));
    }
    Ok(rows)
}

/// Reads every row of a segment table (`bin_NNN.txt`); each row must hold 6 finite numbers.
pub fn read_lines_txt(path: &Path) -> Result<Vec<[f64; 6]>, CloudError> {
    let text = std::fs::read_to_string(path).map_err(|e| CloudError::io(path, e))?;
    let rows = parse_float_table(path, &text, None)?;
    if rows.is_empty() {
        return Err(CloudError::format(path, "no segments in the file"));
    }
    rows.into_iter()
        .map(|(line, values)| {
            let row: [f64; 6] = values.as_slice().try_into().map_err(|_| {
                CloudError::format(
                    path,
                    format!("line {line}: expected 6 numbers, found {}", values.len()),
                )
            })?;
            if row.iter().any(|v| !v.is_finite()) {
                return Err(CloudError::format(
                    path,
                    format!("line {line}: non-finite value"),
                ));
            }
            Ok(row)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numpy_format() {
        assert_eq!(format_numpy_e18(1.0), "1.000000000000000000e+00");
        assert_eq!(format_numpy_e18(-67.8125), "-6.781250000000000000e+01");
        assert_eq!(format_numpy_e18(0.0), "0.000000000000000000e+00");
        // C printf semantics: the exact binary value, as numpy prints it.
        assert_eq!(format_numpy_e18(1.5e-120), "1.500000000000000054e-120");
        assert_eq!(format_numpy_e18(0.1), "1.000000000000000056e-01");
        assert_eq!(format_numpy_e18(f64::NEG_INFINITY), "-inf");
    }

    #[test]
    fn round_trip_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bin_000.txt");
        let rows = [[1.0, -2.5, 67.8125, 0.1, 1e-9, 3.0], [0.0; 6]];
        write_lines_txt(&p, &rows).unwrap();
        assert_eq!(read_lines_txt(&p).unwrap(), rows);
        std::fs::write(&p, "1 2 3 4 5 6\n1 2 3\n").unwrap();
        let e = read_lines_txt(&p).unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("bin_000.txt"), "{e}");
        std::fs::write(&p, "1 2 3 4 5 x\n").unwrap();
        assert!(read_lines_txt(&p)
            .unwrap_err()
            .to_string()
            .contains("\"x\""));
        std::fs::write(&p, "1 2 3 4 5 nan\n").unwrap();
        assert!(read_lines_txt(&p)
            .unwrap_err()
            .to_string()
            .contains("non-finite"));
    }
}

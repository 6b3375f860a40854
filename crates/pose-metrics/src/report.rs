//! Per-scan records, summaries, and their Markdown / CSV / JSON forms.

use serde::{Deserialize, Serialize};

use crate::{MetricsError, PoseErrors};

/// The accuracy thresholds of the summary: `(cm, degrees)`; a scan is within one when both its
/// e_TE and its symmetric e_RE are strictly below.
pub const THRESHOLDS: [(f64, f64); 3] = [(1.0, 1.0), (2.0, 2.0), (5.0, 5.0)];

/// One evaluated scan: its errors, or why no pose was produced.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScanRecord {
    /// Scene (dataset directory) of the scan.
    pub scene: String,
    /// Scan identifier within the scene (file stem or index).
    pub scan_id: String,
    /// The errors; `None` for a failed scan.
    pub errors: Option<PoseErrors>,
    /// Why the scan failed; `None` for a solved scan.
    pub failure: Option<String>,
}

impl ScanRecord {
    /// A solved scan.
    pub fn solved(
        scene: impl Into<String>,
        scan_id: impl Into<String>,
        errors: PoseErrors,
    ) -> Self {
        Self {
            scene: scene.into(),
            scan_id: scan_id.into(),
            errors: Some(errors),
            failure: None,
        }
    }

    /// A scan that produced no pose.
    pub fn failed(
        scene: impl Into<String>,
        scan_id: impl Into<String>,
        reason: impl Into<String>,
    ) -> Self {
        Self {
            scene: scene.into(),
            scan_id: scan_id.into(),
            errors: None,
            failure: Some(reason.into()),
        }
    }
}

/// Statistics of one error over the solved scans.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Arithmetic mean.
    pub mean: f64,
    /// Median (the mean of the two middle values for an even count, as numpy).
    pub median: f64,
    /// Population standard deviation (divisor n, as numpy's `std`, which the reference uses).
    pub std: f64,
    /// Maximum.
    pub max: f64,
}

impl Stats {
    /// Statistics of `values`; `None` when empty.
    pub fn of(values: &[f64]) -> Option<Self> {
        if values.is_empty() {
            return None;
        }
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        let mid = sorted.len() / 2;
        let median = if sorted.len() % 2 == 1 {
            sorted[mid]
        } else {
            (sorted[mid - 1] + sorted[mid]) / 2.0
        };
        Some(Self {
            mean,
            median,
            std: var.sqrt(),
            max: sorted[sorted.len() - 1],
        })
    }
}

/// How many scans fall within one `(cm, deg)` threshold.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ThresholdFraction {
    /// Translation threshold (cm).
    pub cm: f64,
    /// Rotation threshold (degrees, symmetric e_RE).
    pub deg: f64,
    /// Scans within it.
    pub count: usize,
    /// `count` over all scans, failed ones included (a failure is never within).
    pub fraction: f64,
}

/// Summary of an evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// All scans.
    pub scans: usize,
    /// Scans with a pose.
    pub solved: usize,
    /// Scans without a pose (counted, never averaged into the errors).
    pub failed: usize,
    /// e_TE (cm) over the solved scans.
    pub e_te_cm: Option<Stats>,
    /// Symmetric e_RE (degrees) over the solved scans.
    pub e_re_deg: Option<Stats>,
    /// Non-symmetric e_RE (degrees) over the solved scans.
    pub e_re_nosym_deg: Option<Stats>,
    /// Fractions within [`THRESHOLDS`].
    pub within: Vec<ThresholdFraction>,
}

/// Records plus their summary: the JSON report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// The summary.
    pub summary: Summary,
    /// Every scan, in evaluation order.
    pub records: Vec<ScanRecord>,
}

impl Report {
    /// A report of `records` with their summary.
    pub fn new(records: Vec<ScanRecord>) -> Self {
        Self {
            summary: summarize(&records),
            records,
        }
    }

    /// The report as pretty-printed JSON.
    pub fn to_json(&self) -> Result<String, MetricsError> {
        serde_json::to_string_pretty(self).map_err(|e| MetricsError::Json(e.to_string()))
    }
}

/// Summarise per-scan records.
pub fn summarize(records: &[ScanRecord]) -> Summary {
    let solved: Vec<&PoseErrors> = records.iter().filter_map(|r| r.errors.as_ref()).collect();
    let col = |f: fn(&PoseErrors) -> f64| -> Vec<f64> { solved.iter().map(|e| f(e)).collect() };
    let within = THRESHOLDS
        .iter()
        .map(|&(cm, deg)| {
            let count = solved
                .iter()
                .filter(|e| e.e_te_cm < cm && e.e_re_deg < deg)
                .count();
            ThresholdFraction {
                cm,
                deg,
                count,
                fraction: if records.is_empty() {
                    0.0
                } else {
                    count as f64 / records.len() as f64
                },
            }
        })
        .collect();
    Summary {
        scans: records.len(),
        solved: solved.len(),
        failed: records.len() - solved.len(),
        e_te_cm: Stats::of(&col(|e| e.e_te_cm)),
        e_re_deg: Stats::of(&col(|e| e.e_re_deg)),
        e_re_nosym_deg: Stats::of(&col(|e| e.e_re_nosym_deg)),
        within,
    }
}

fn fmt_stats(s: &Option<Stats>) -> [String; 4] {
    match s {
        Some(s) => [s.mean, s.median, s.std, s.max].map(|v| format!("{v:.3}")),
        None => std::array::from_fn(|_| "-".to_string()),
    }
}

/// The summary as a Markdown table (one row per error, then the threshold fractions and the
/// failure count).
pub fn to_markdown(summary: &Summary) -> String {
    let mut out = String::new();
    out.push_str("| metric | mean | median | std | max |\n|---|---:|---:|---:|---:|\n");
    for (name, s) in [
        ("e_TE (cm)", &summary.e_te_cm),
        ("e_RE (deg, symmetric)", &summary.e_re_deg),
        ("e_RE (deg, no symmetry)", &summary.e_re_nosym_deg),
    ] {
        let [a, b, c, d] = fmt_stats(s);
        out.push_str(&format!("| {name} | {a} | {b} | {c} | {d} |\n"));
    }
    out.push_str("\n| within | scans | fraction |\n|---|---:|---:|\n");
    for t in &summary.within {
        out.push_str(&format!(
            "| {} cm, {} deg | {} | {:.3} |\n",
            t.cm, t.deg, t.count, t.fraction
        ));
    }
    out.push_str(&format!(
        "\nscans: {}, solved: {}, failed: {} (std is the population std; failures are not in the error statistics and count as outside every threshold)\n",
        summary.scans, summary.solved, summary.failed
    ));
    out
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// Per-scan records as CSV with the header
/// `scene,scan_id,e_te_cm,e_re_deg,e_re_nosym_deg,failure` (empty fields where not applicable).
pub fn records_to_csv(records: &[ScanRecord]) -> String {
    let mut out = String::from("scene,scan_id,e_te_cm,e_re_deg,e_re_nosym_deg,failure\n");
    for r in records {
        let [a, b, c] = match &r.errors {
            Some(e) => [e.e_te_cm, e.e_re_deg, e.e_re_nosym_deg].map(|v| format!("{v}")),
            None => std::array::from_fn(|_| String::new()),
        };
        out.push_str(&format!(
            "{},{},{a},{b},{c},{}\n",
            csv_field(&r.scene),
            csv_field(&r.scan_id),
            csv_field(r.failure.as_deref().unwrap_or(""))
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn e(te: f64, re: f64) -> PoseErrors {
        PoseErrors {
            e_te_cm: te,
            e_re_deg: re,
            e_re_nosym_deg: re + 1.0,
        }
    }

    #[test]
    fn summary_by_hand() {
        let records = vec![
            ScanRecord::solved("A", "0", e(0.5, 0.5)),
            ScanRecord::solved("A", "1", e(1.5, 0.2)),
            ScanRecord::solved("B", "0", e(3.0, 4.0)),
            ScanRecord::solved("B", "1", e(7.0, 1.0)),
            ScanRecord::failed("B", "2", "no segments"),
        ];
        let s = summarize(&records);
        assert_eq!((s.scans, s.solved, s.failed), (5, 4, 1));
        let te = s.e_te_cm.unwrap();
        assert_eq!(te.mean, 3.0);
        assert_eq!(te.median, 2.25);
        assert_eq!(te.max, 7.0);
        // Population std of 0.5, 1.5, 3, 7: deviations -2.5,-1.5,0,4 -> var (6.25+2.25+0+16)/4.
        assert!((te.std - (24.5f64 / 4.0).sqrt()).abs() < 1e-12);
        let counts: Vec<usize> = s.within.iter().map(|t| t.count).collect();
        assert_eq!(counts, vec![1, 2, 3]);
        assert_eq!(s.within[2].fraction, 3.0 / 5.0);
        let md = to_markdown(&s);
        assert!(md.contains("| e_TE (cm) | 3.000 | 2.250 |"), "{md}");
        assert!(md.contains("failed: 1"));
        let csv = records_to_csv(&records);
        assert_eq!(csv.lines().count(), 6);
        assert!(csv.lines().nth(5).unwrap().ends_with(",,,,no segments"));
        let json = Report::new(records.clone()).to_json().unwrap();
        let back: Report = serde_json::from_str(&json).unwrap();
        assert_eq!(back.records, records);
        assert_eq!(back.summary, s);
    }

    #[test]
    fn all_failed_has_no_stats() {
        let s = summarize(&[ScanRecord::failed("A", "x, y", "broken \"file\"")]);
        assert!(s.e_te_cm.is_none());
        assert_eq!(s.within[0].fraction, 0.0);
        assert!(to_markdown(&s).contains("| e_TE (cm) | - |"));
        let csv = records_to_csv(&[ScanRecord::failed("A", "x, y", "broken \"file\"")]);
        assert!(
            csv.contains("A,\"x, y\",,,,\"broken \"\"file\"\"\""),
            "{csv}"
        );
    }

    #[test]
    fn median_odd_count() {
        let s = Stats::of(&[3.0, 1.0, 2.0]).unwrap();
        assert_eq!(s.median, 2.0);
        assert!(Stats::of(&[]).is_none());
    }
}

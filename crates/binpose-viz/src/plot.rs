//! Line charts: learning curves and error CDFs.

use crate::{Rgb, RgbImage, VizError};

/// One named series of `(x, y)` points, drawn as a polyline in the given colour.
#[derive(Clone, Debug)]
pub struct Series {
    /// Legend label.
    pub name: String,
    /// The points, in drawing order; non-finite points break the line.
    pub points: Vec<(f64, f64)>,
    /// Line colour.
    pub color: Rgb,
}

/// A line chart with axes, ticks and a legend.
#[derive(Clone, Debug, Default)]
pub struct LinePlot {
    /// Title drawn above the chart.
    pub title: String,
    /// Label of the horizontal axis.
    pub x_label: String,
    /// Label of the vertical axis.
    pub y_label: String,
    /// Logarithmic vertical axis (non-positive values are dropped).
    pub log_y: bool,
    /// The series.
    pub series: Vec<Series>,
}

const MARGIN_LEFT: i64 = 70;
const MARGIN_RIGHT: i64 = 20;
const MARGIN_TOP: i64 = 34;
const MARGIN_BOTTOM: i64 = 46;

impl LinePlot {
    /// A chart with a title and axis labels and no series yet.
    pub fn new(title: &str, x_label: &str, y_label: &str) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            ..Self::default()
        }
    }

    /// Adds a series, coloured from the palette by its position.
    pub fn with_series(mut self, name: &str, points: Vec<(f64, f64)>) -> Self {
        let color = Rgb::palette(self.series.len());
        self.series.push(Series {
            name: name.into(),
            points,
            color,
        });
        self
    }

    /// Renders the chart on a `width` x `height` white canvas.
    pub fn render(&self, width: usize, height: usize) -> Result<RgbImage, VizError> {
        let mut img = RgbImage::new(width, height, Rgb::WHITE)?;
        let fy = |y: f64| {
            if self.log_y {
                if y > 0.0 {
                    y.log10()
                } else {
                    f64::NAN
                }
            } else {
                y
            }
        };
        let finite: Vec<(f64, f64)> = self
            .series
            .iter()
            .flat_map(|s| s.points.iter().map(|&(x, y)| (x, fy(y))))
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect();
        let (x0, x1) = padded_range(finite.iter().map(|p| p.0));
        let (y0, y1) = padded_range(finite.iter().map(|p| p.1));
        let (px0, px1) = (MARGIN_LEFT, width as i64 - MARGIN_RIGHT);
        let (py0, py1) = (MARGIN_TOP, height as i64 - MARGIN_BOTTOM);
        let to_px = |x: f64, y: f64| {
            (
                px0 as f64 + (x - x0) / (x1 - x0) * (px1 - px0) as f64,
                py1 as f64 - (y - y0) / (y1 - y0) * (py1 - py0) as f64,
            )
        };

        for t in nice_ticks(x0, x1, 6) {
            let (x, _) = to_px(t, y0);
            img.line(x, py0 as f64, x, py1 as f64, Rgb::GRID, 1);
            let label = format_tick(t);
            let w = RgbImage::text_width(&label, 1) as f64;
            img.text((x - w / 2.0) as i64, py1 + 6, &label, Rgb::BLACK, 1);
        }
        for t in nice_ticks(y0, y1, 6) {
            let (_, y) = to_px(x0, t);
            img.line(px0 as f64, y, px1 as f64, y, Rgb::GRID, 1);
            let label = if self.log_y {
                format_tick(10f64.powf(t))
            } else {
                format_tick(t)
            };
            let w = RgbImage::text_width(&label, 1) as i64;
            img.text(px0 - 6 - w, y as i64 - 3, &label, Rgb::BLACK, 1);
        }
        img.line(
            px0 as f64,
            py1 as f64,
            px1 as f64,
            py1 as f64,
            Rgb::BLACK,
            1,
        );
        img.line(
            px0 as f64,
            py0 as f64,
            px0 as f64,
            py1 as f64,
            Rgb::BLACK,
            1,
        );

        for s in &self.series {
            let mut prev: Option<(f64, f64)> = None;
            for &(x, y) in &s.points {
                let y = fy(y);
                if !(x.is_finite() && y.is_finite()) {
                    prev = None;
                    continue;
                }
                let p = to_px(x, y);
                match prev {
                    Some(q) => img.line(q.0, q.1, p.0, p.1, s.color, 2),
                    None => img.line(p.0, p.1, p.0, p.1, s.color, 2),
                }
                prev = Some(p);
            }
        }

        let tw = RgbImage::text_width(&self.title, 2) as i64;
        img.text((width as i64 - tw) / 2, 8, &self.title, Rgb::BLACK, 2);
        let xw = RgbImage::text_width(&self.x_label, 1) as i64;
        img.text(
            (px0 + px1 - xw) / 2,
            height as i64 - 16,
            &self.x_label,
            Rgb::BLACK,
            1,
        );
        img.text(6, MARGIN_TOP - 14, &self.y_label, Rgb::BLACK, 1);

        // Legend, top right inside the axes.
        let lw = self
            .series
            .iter()
            .map(|s| RgbImage::text_width(&s.name, 1) as i64)
            .max()
            .unwrap_or(0);
        let lx = px1 - lw - 30;
        for (i, s) in self.series.iter().enumerate() {
            let ly = py0 + 8 + 12 * i as i64;
            img.fill_rect(lx, ly, lx + 16, ly + 3, s.color);
            img.text(lx + 22, ly - 2, &s.name, Rgb::BLACK, 1);
        }
        Ok(img)
    }
}

/// The empirical cumulative distribution of `values` as a step series: `(value, fraction <=)`.
/// Non-finite values are left out.
pub fn cdf_points(values: &[f64]) -> Vec<(f64, f64)> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len() as f64;
    let mut out = Vec::with_capacity(v.len() * 2 + 1);
    let mut prev = 0.0;
    if let Some(&first) = v.first() {
        out.push((first.min(0.0), 0.0));
    }
    for (i, &x) in v.iter().enumerate() {
        out.push((x, prev));
        prev = (i + 1) as f64 / n;
        out.push((x, prev));
    }
    out
}

fn padded_range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() || !hi.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 {
        return (lo - 0.5, hi + 0.5);
    }
    let pad = (hi - lo) * 0.04;
    (lo - pad, hi + pad)
}

/// Round tick positions (1, 2, 5 times a power of ten) inside `[lo, hi]`, about `count` of them.
fn nice_ticks(lo: f64, hi: f64, count: usize) -> Vec<f64> {
    let span = hi - lo;
    if span.is_nan() || span <= 0.0 || !span.is_finite() {
        return Vec::new();
    }
    let raw = span / count.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let mut t = (lo / step).ceil() * step;
    let mut out = Vec::new();
    while t <= hi + step * 1e-9 && out.len() < 50 {
        out.push(if t.abs() < step * 1e-9 { 0.0 } else { t });
        t += step;
    }
    out
}

fn format_tick(t: f64) -> String {
    let a = t.abs();
    if a == 0.0 {
        "0".into()
    } else if !(1e-3..1e5).contains(&a) {
        format!("{t:.0e}")
    } else if a >= 100.0 || (t.fract()).abs() < 1e-9 {
        format!("{t:.0}")
    } else if a >= 1.0 {
        format!("{t:.1}")
    } else {
        let s = format!("{t:.3}");
        s.trim_end_matches('0').to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_inside() {
        let t = nice_ticks(0.03, 9.7, 6);
        assert_eq!(t, vec![2.0, 4.0, 6.0, 8.0]);
        assert!(nice_ticks(1.0, 1.0, 5).is_empty());
    }

    #[test]
    fn cdf_reaches_one() {
        let c = cdf_points(&[3.0, 1.0, f64::NAN, 2.0]);
        assert_eq!(c.last(), Some(&(3.0, 1.0)));
        assert!(c.windows(2).all(|w| w[0].1 <= w[1].1 && w[0].0 <= w[1].0));
    }

    #[test]
    fn renders_series_in_their_colours() {
        let plot = LinePlot::new("loss", "epoch", "value")
            .with_series(
                "train",
                (0..20)
                    .map(|i| (i as f64, 1.0 / (1.0 + i as f64)))
                    .collect(),
            )
            .with_series("val", vec![(0.0, 0.9), (19.0, f64::NAN)]);
        let img = plot.render(320, 200).unwrap();
        let has = |c: Rgb| img.as_bytes().chunks(3).any(|p| p == c.0);
        assert!(has(Rgb::palette(0)));
        assert!(has(Rgb::palette(1)));
        let log = LinePlot {
            log_y: true,
            ..plot
        };
        log.render(320, 200).unwrap();
    }
}

//! The RGB canvas.

use std::io::BufWriter;
use std::path::Path;

use crate::font;
use crate::VizError;

/// The largest canvas side we allocate, in pixels (a guard against nonsense sizes).
const MAX_SIDE: usize = 16_384;

/// An 8-bit RGB colour.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Rgb(pub [u8; 3]);

impl Rgb {
    /// Black.
    pub const BLACK: Rgb = Rgb([0, 0, 0]);
    /// White.
    pub const WHITE: Rgb = Rgb([255, 255, 255]);
    /// Light grey, for grid lines.
    pub const GRID: Rgb = Rgb([225, 225, 225]);
    /// Green, used for ground truth.
    pub const GREEN: Rgb = Rgb([40, 220, 60]);
    /// Magenta, used for predictions.
    pub const MAGENTA: Rgb = Rgb([255, 40, 220]);
    /// Yellow, used for the projected bin box.
    pub const YELLOW: Rgb = Rgb([255, 230, 40]);

    /// A colour of a categorical palette (for plot series), cycling after ten entries.
    pub fn palette(index: usize) -> Rgb {
        const PALETTE: [[u8; 3]; 10] = [
            [31, 119, 180],
            [255, 127, 14],
            [44, 160, 44],
            [214, 39, 40],
            [148, 103, 189],
            [140, 86, 75],
            [227, 119, 194],
            [127, 127, 127],
            [188, 189, 34],
            [23, 190, 207],
        ];
        Rgb(PALETTE[index % PALETTE.len()])
    }
}

/// An 8-bit RGB image, row-major, origin at the top-left pixel.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    width: usize,
    height: usize,
    data: Vec<u8>,
}

impl RgbImage {
    /// A canvas filled with `background`.
    pub fn new(width: usize, height: usize, background: Rgb) -> Result<Self, VizError> {
        if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
            return Err(VizError::Size { width, height });
        }
        let mut data = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            data.extend_from_slice(&background.0);
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// The raw RGB bytes, row-major, 3 bytes a pixel.
    pub fn as_bytes(&self) -> &[u8] {
        &self.data
    }

    /// The colour at column `x`, row `y`, or `None` outside the image.
    pub fn get(&self, x: usize, y: usize) -> Option<Rgb> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = (y * self.width + x) * 3;
        let px = self.data.get(i..i + 3)?;
        Some(Rgb([px[0], px[1], px[2]]))
    }

    /// Sets one pixel; coordinates outside the image are ignored.
    pub fn put(&mut self, x: i64, y: i64, color: Rgb) {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return;
        }
        let i = (y as usize * self.width + x as usize) * 3;
        if let Some(px) = self.data.get_mut(i..i + 3) {
            px.copy_from_slice(&color.0);
        }
    }

    /// Fills the axis-aligned rectangle `[x0, x1) x [y0, y1)`, clipped to the image.
    pub fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, color: Rgb) {
        let (xa, xb) = (x0.max(0), x1.min(self.width as i64));
        let (ya, yb) = (y0.max(0), y1.min(self.height as i64));
        for y in ya..yb {
            for x in xa..xb {
                self.put(x, y, color);
            }
        }
    }

    /// Draws a line from `(x0, y0)` to `(x1, y1)` (pixel coordinates, may lie outside the image)
    /// with a square pen of `thickness` pixels.
    pub fn line(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, color: Rgb, thickness: usize) {
        if !(x0.is_finite() && y0.is_finite() && x1.is_finite() && y1.is_finite()) {
            return;
        }
        // Clip to a generous box first so a segment far outside cannot make us loop for long.
        let limit = (self.width.max(self.height) * 4) as f64;
        let Some((x0, y0, x1, y1)) = clip_segment(x0, y0, x1, y1, -limit, limit) else {
            return;
        };
        let steps = (x1 - x0).abs().max((y1 - y0).abs()).ceil().max(1.0) as usize;
        let half = thickness.max(1) as i64 / 2;
        let extra = thickness.max(1) as i64 - half;
        for s in 0..=steps {
            let t = s as f64 / steps as f64;
            let x = (x0 + (x1 - x0) * t).round() as i64;
            let y = (y0 + (y1 - y0) * t).round() as i64;
            self.fill_rect(x - half, y - half, x + extra, y + extra, color);
        }
    }

    /// Draws `text` with the built-in 5 x 7 font, top-left corner at `(x, y)`, each font pixel
    /// `scale` x `scale` image pixels. Characters outside the font are drawn as a box.
    pub fn text(&mut self, x: i64, y: i64, text: &str, color: Rgb, scale: usize) {
        let scale = scale.max(1) as i64;
        let mut cx = x;
        for ch in text.chars() {
            let glyph = font::glyph(ch);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..font::WIDTH {
                    if bits & (1 << (font::WIDTH - 1 - col)) != 0 {
                        let px = cx + col as i64 * scale;
                        let py = y + row as i64 * scale;
                        self.fill_rect(px, py, px + scale, py + scale, color);
                    }
                }
            }
            cx += (font::WIDTH as i64 + 1) * scale;
        }
    }

    /// The width in pixels that [`RgbImage::text`] needs for `text` at `scale`.
    pub fn text_width(text: &str, scale: usize) -> usize {
        text.chars().count() * (font::WIDTH + 1) * scale.max(1)
    }

    /// Writes the image as an 8-bit RGB PNG.
    pub fn save_png(&self, path: &Path) -> Result<(), VizError> {
        let io_err = |source| VizError::Io {
            path: path.to_path_buf(),
            source,
        };
        let enc_err = |e: png::EncodingError| VizError::Encode {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let file = std::fs::File::create(path).map_err(io_err)?;
        let mut encoder =
            png::Encoder::new(BufWriter::new(file), self.width as u32, self.height as u32);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header().map_err(enc_err)?;
        writer.write_image_data(&self.data).map_err(enc_err)?;
        writer.finish().map_err(enc_err)?;
        Ok(())
    }
}

/// Liang-Barsky clipping of a segment to the square `[lo, hi]^2`.
fn clip_segment(
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
    lo: f64,
    hi: f64,
) -> Option<(f64, f64, f64, f64)> {
    let (dx, dy) = (x1 - x0, y1 - y0);
    let mut t0 = 0.0_f64;
    let mut t1 = 1.0_f64;
    for (p, q) in [(-dx, x0 - lo), (dx, hi - x0), (-dy, y0 - lo), (dy, hi - y0)] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    (t0 <= t1).then_some((x0 + t0 * dx, y0 + t0 * dy, x0 + t1 * dx, y0 + t1 * dy))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_sets_endpoints_and_stays_inside() {
        let mut img = RgbImage::new(20, 10, Rgb::BLACK).unwrap();
        img.line(1.0, 1.0, 18.0, 8.0, Rgb::WHITE, 1);
        assert_eq!(img.get(1, 1), Some(Rgb::WHITE));
        assert_eq!(img.get(18, 8), Some(Rgb::WHITE));
        assert_eq!(img.get(18, 1), Some(Rgb::BLACK));
        // Far outside: clipped, no panic, nothing drawn.
        img.line(-1e12, -5.0, -1e11, -3.0, Rgb::GREEN, 3);
        assert!(img.as_bytes().chunks(3).all(|p| p != Rgb::GREEN.0));
        img.line(f64::NAN, 0.0, 1.0, 1.0, Rgb::GREEN, 1);
    }

    #[test]
    fn rejects_empty_and_huge_sizes() {
        assert!(RgbImage::new(0, 5, Rgb::BLACK).is_err());
        assert!(RgbImage::new(5, 1 << 20, Rgb::BLACK).is_err());
    }

    #[test]
    fn text_draws_inside_its_box() {
        let mut img = RgbImage::new(40, 12, Rgb::BLACK).unwrap();
        img.text(1, 1, "A1", Rgb::WHITE, 1);
        let w = RgbImage::text_width("A1", 1);
        let mut lit = 0;
        for y in 0..12 {
            for x in 0..40 {
                if img.get(x, y) == Some(Rgb::WHITE) {
                    lit += 1;
                    assert!(x >= 1 && x < 1 + w && (1..8).contains(&y));
                }
            }
        }
        assert!(lit > 10);
    }

    #[test]
    fn png_round_trip_header() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.png");
        let img = RgbImage::new(7, 3, Rgb::MAGENTA).unwrap();
        img.save_png(&path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
        let reader = decoder.read_info().unwrap();
        assert_eq!(reader.info().width, 7);
        assert_eq!(reader.info().height, 3);
    }
}

//! PLY export for visualisation (MeshLab, CloudCompare) and PLY point-cloud import.
//!
//! Written files are binary little-endian with a `vertex` element (`x y z` float, plus `red
//! green blue` uchar when colours or segments are written) and, for segments, an `edge`
//! element (`vertex1 vertex2` int plus colour) whose endpoints are extra vertices after the
//! cloud's. An organised export writes every pixel (missing ones as `0 0 0`) row-major and
//! records the grid as `obj_info num_cols W` / `obj_info num_rows H` (PCL's convention), plus
//! `obj_info segment_vertices N` for the appended endpoints.

use std::io::{BufReader, Write};
use std::path::Path;

use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{
    Addable, DefaultElement, ElementDef, Encoding, Ply, Property, PropertyDef, PropertyType,
    ScalarType,
};
use ply_rs_bw::writer::Writer;

use crate::cloud::{check_grid_size, is_valid_point, StructuredCloud, MAX_CLOUD_POINTS};
use crate::error::CloudError;

/// Colour of points when segments are written but no colours given.
pub const DEFAULT_POINT_COLOR: [u8; 3] = [180, 180, 180];
/// Default colour of segments.
pub const DEFAULT_SEGMENT_COLOR: [u8; 3] = [255, 0, 0];

/// Options of [`write_ply`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlyWriteOptions {
    /// Write every pixel (missing ones as `0 0 0`) and the grid size, so the file reads back
    /// as the same structured cloud; otherwise only valid points are written.
    pub organised: bool,
    /// ASCII instead of binary little-endian.
    pub ascii: bool,
    /// Colour of segment vertices and edges.
    pub segment_color: [u8; 3],
}

impl Default for PlyWriteOptions {
    fn default() -> Self {
        Self {
            organised: false,
            ascii: false,
            segment_color: DEFAULT_SEGMENT_COLOR,
        }
    }
}

fn scalar(name: &str, t: ScalarType) -> PropertyDef {
    PropertyDef::new(name.to_string(), PropertyType::Scalar(t))
}

fn vertex(p: [f32; 3], color: Option<[u8; 3]>) -> DefaultElement {
    let mut e = DefaultElement::new();
    e.insert("x".to_string(), Property::Float(p[0]));
    e.insert("y".to_string(), Property::Float(p[1]));
    e.insert("z".to_string(), Property::Float(p[2]));
    if let Some(c) = color {
        e.insert("red".to_string(), Property::UChar(c[0]));
        e.insert("green".to_string(), Property::UChar(c[1]));
        e.insert("blue".to_string(), Property::UChar(c[2]));
    }
    e
}

/// Writes a cloud, optional per-pixel colours (`[H * W]`, row-major like the cloud) and line
/// segments `[x1, y1, z1, x2, y2, z2]` in mm (camera frame) as a PLY file.
pub fn write_ply(
    path: &Path,
    cloud: &StructuredCloud,
    colors: Option<&[[u8; 3]]>,
    segments_mm: &[[f64; 6]],
    opts: &PlyWriteOptions,
) -> Result<(), CloudError> {
    if let Some(c) = colors {
        if c.len() != cloud.len() {
            return Err(CloudError::InvalidArgument(format!(
                "{}: {} colours for a cloud of {} points",
                path.display(),
                c.len(),
                cloud.len()
            )));
        }
    }
    let with_color = colors.is_some() || !segments_mm.is_empty();
    let mut vertices = Vec::new();
    for (i, p) in cloud.points().iter().enumerate() {
        if !opts.organised && !is_valid_point(p) {
            continue;
        }
        let q = if is_valid_point(p) { *p } else { [0.0; 3] };
        let color = match colors {
            Some(c) => c.get(i).copied(),
            None if with_color => Some(DEFAULT_POINT_COLOR),
            None => None,
        };
        vertices.push(vertex(q, color));
    }
    let first_segment_vertex = vertices.len();
    let mut edges = Vec::new();
    for (k, s) in segments_mm.iter().enumerate() {
        let a = [s[0] as f32, s[1] as f32, s[2] as f32];
        let b = [s[3] as f32, s[4] as f32, s[5] as f32];
        vertices.push(vertex(a, Some(opts.segment_color)));
        vertices.push(vertex(b, Some(opts.segment_color)));
        let i = i32::try_from(first_segment_vertex + 2 * k)
            .map_err(|_| CloudError::InvalidArgument("too many vertices for PLY".into()))?;
        let mut e = DefaultElement::new();
        e.insert("vertex1".to_string(), Property::Int(i));
        e.insert("vertex2".to_string(), Property::Int(i + 1));
        e.insert("red".to_string(), Property::UChar(opts.segment_color[0]));
        e.insert("green".to_string(), Property::UChar(opts.segment_color[1]));
        e.insert("blue".to_string(), Property::UChar(opts.segment_color[2]));
        edges.push(e);
    }

    let mut ply = Ply::<DefaultElement>::new();
    ply.header.encoding = if opts.ascii {
        Encoding::Ascii
    } else {
        Encoding::BinaryLittleEndian
    };
    ply.header.comments.push(
        "binpose structured cloud, millimetres, camera frame (x right, y down, z forward)"
            .to_string(),
    );
    if opts.organised {
        ply.header
            .obj_infos
            .push(format!("num_cols {}", cloud.width()));
        ply.header
            .obj_infos
            .push(format!("num_rows {}", cloud.height()));
        ply.header
            .obj_infos
            .push(format!("segment_vertices {}", 2 * segments_mm.len()));
    }
    let mut vdef = ElementDef::new("vertex".to_string());
    for n in ["x", "y", "z"] {
        vdef.properties.add(scalar(n, ScalarType::Float));
    }
    if with_color {
        for n in ["red", "green", "blue"] {
            vdef.properties.add(scalar(n, ScalarType::UChar));
        }
    }
    ply.header.elements.add(vdef);
    ply.payload.insert("vertex".to_string(), vertices);
    if !edges.is_empty() {
        let mut edef = ElementDef::new("edge".to_string());
        edef.properties.add(scalar("vertex1", ScalarType::Int));
        edef.properties.add(scalar("vertex2", ScalarType::Int));
        for n in ["red", "green", "blue"] {
            edef.properties.add(scalar(n, ScalarType::UChar));
        }
        ply.header.elements.add(edef);
        ply.payload.insert("edge".to_string(), edges);
    }
    let mut buf = Vec::new();
    Writer::new()
        .write_ply(&mut buf, &mut ply)
        .map_err(|e| CloudError::format(path, format!("writing PLY: {e}")))?;
    let mut f = std::fs::File::create(path).map_err(|e| CloudError::io(path, e))?;
    f.write_all(&buf).map_err(|e| CloudError::io(path, e))
}

/// A PLY point cloud as read.
#[derive(Debug, Clone, PartialEq)]
pub struct PlyCloud {
    /// Every vertex `[x, y, z]`, in file order.
    pub points: Vec<[f32; 3]>,
    /// Vertex colours where the file has `red green blue`.
    pub colors: Option<Vec<[u8; 3]>>,
    /// `edge` element vertex index pairs.
    pub edges: Vec<[u32; 2]>,
    /// Grid size `(width, height)` from `obj_info num_cols` / `num_rows`, when present.
    pub grid: Option<(usize, usize)>,
}

impl PlyCloud {
    /// The first `width * height` vertices as a structured cloud (non-finite points become
    /// missing). An error when there are fewer vertices.
    pub fn to_structured(
        &self,
        width: usize,
        height: usize,
    ) -> Result<StructuredCloud, CloudError> {
        let n = check_grid_size(width, height, "PLY grid")?;
        let pts = self.points.get(..n).ok_or_else(|| {
            CloudError::InvalidArgument(format!(
                "a {width} x {height} grid needs {n} vertices, the PLY has {}",
                self.points.len()
            ))
        })?;
        let mut cloud = StructuredCloud::new(width, height, pts.to_vec())?;
        cloud.sanitize_non_finite();
        Ok(cloud)
    }

    /// The organised cloud when the file records its grid, else `None`.
    pub fn organised(&self) -> Option<StructuredCloud> {
        let (w, h) = self.grid?;
        self.to_structured(w, h).ok()
    }

    /// All vertices as an unorganised `1 x N` cloud (missing ones included as in the file).
    pub fn to_unorganised(&self) -> Result<StructuredCloud, CloudError> {
        let mut c = StructuredCloud::new(self.points.len(), 1, self.points.clone())?;
        c.sanitize_non_finite();
        Ok(c)
    }
}

fn get_f32(e: &DefaultElement, key: &str) -> Option<f32> {
    e.get(key).and_then(Property::to_f32_lossy)
}

fn get_u8(e: &DefaultElement, keys: &[&str]) -> Option<u8> {
    keys.iter()
        .find_map(|k| e.get(*k))
        .and_then(Property::to_u8_color_lossy)
}

fn get_index(e: &DefaultElement, key: &str) -> Option<u32> {
    match e.get(key)? {
        Property::Char(v) => u32::try_from(*v).ok(),
        Property::UChar(v) => Some(u32::from(*v)),
        Property::Short(v) => u32::try_from(*v).ok(),
        Property::UShort(v) => Some(u32::from(*v)),
        Property::Int(v) => u32::try_from(*v).ok(),
        Property::UInt(v) => Some(*v),
        _ => None,
    }
}

/// At most this many bytes of a PLY header are read (the longest header a scan needs is a few
/// hundred bytes).
const MAX_HEADER_BYTES: usize = 64 * 1024;

/// A name from a file, for messages: control characters escaped, at most 64 characters.
fn printable(name: &str) -> String {
    let mut out: String = name
        .chars()
        .take(64)
        .flat_map(char::escape_default)
        .collect();
    if name.chars().count() > 64 {
        out.push_str("...");
    }
    out
}

/// The header's text, line by line: no property declared twice in one element (a reader keyed
/// by name would silently shift every column after it).
fn check_header_text(path: &Path) -> Result<(), CloudError> {
    use std::io::Read;
    let f = std::fs::File::open(path).map_err(|e| CloudError::io(path, e))?;
    let mut buf = Vec::new();
    f.take(MAX_HEADER_BYTES as u64)
        .read_to_end(&mut buf)
        .map_err(|e| CloudError::io(path, e))?;
    let text = String::from_utf8_lossy(&buf);
    let mut element = String::new();
    let mut seen: Vec<String> = Vec::new();
    for line in text.split(['\n', '\r']) {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.first().copied() {
            Some("end_header") => return Ok(()),
            Some("element") => {
                element = words.get(1).copied().unwrap_or_default().to_string();
                seen.clear();
            }
            Some("property") => {
                if let Some(name) = words.last() {
                    if seen.iter().any(|s| s == name) {
                        return Err(CloudError::format(
                            path,
                            format!(
                                "PLY element {} declares property {} twice",
                                printable(&element),
                                printable(name)
                            ),
                        ));
                    }
                    seen.push((*name).to_string());
                }
            }
            _ => {}
        }
    }
    Err(CloudError::format(
        path,
        format!("PLY header: no end_header in the first {MAX_HEADER_BYTES} bytes"),
    ))
}

/// Reads a PLY point cloud (ASCII or binary): the `vertex` element's `x y z` (any scalar
/// type), its colours if any, `edge` pairs if any, and the grid from `obj_info num_cols` /
/// `num_rows`. Element counts are checked against [`MAX_CLOUD_POINTS`] before reading.
/// Every element's count is bounded by the file's size, an element without properties must
/// be empty, and no element may declare a property twice.
pub fn read_ply(path: &Path) -> Result<PlyCloud, CloudError> {
    let parser = Parser::<DefaultElement>::new();
    // The header's text first, from a bounded read: a header that never ends (a line with no
    // newline in a multi-GB file) is refused after MAX_HEADER_BYTES, not read whole.
    check_header_text(path)?;
    let header = {
        use std::io::Read;
        let f = std::fs::File::open(path).map_err(|e| CloudError::io(path, e))?;
        let mut bounded = BufReader::new(f.take(MAX_HEADER_BYTES as u64));
        parser
            .read_ply_header(&mut bounded)
            .map_err(|e| CloudError::format(path, format!("PLY header: {e}")))?
    };
    let vdef = header
        .elements
        .get("vertex")
        .ok_or_else(|| CloudError::format(path, "PLY has no vertex element"))?;
    for n in ["x", "y", "z"] {
        if !vdef.properties.contains_key(n) {
            return Err(CloudError::format(
                path,
                format!("PLY vertex has no {n} property"),
            ));
        }
    }
    let file_len = std::fs::metadata(path)
        .map_err(|e| CloudError::io(path, e))?
        .len();
    for (name, def) in header.elements.iter() {
        // Every element costs memory per entry: one without properties (no bytes in the
        // payload) or with more entries than the file has bytes is a forged header.
        if def.count > 0 && def.properties.is_empty() {
            return Err(CloudError::format(
                path,
                format!(
                    "PLY element {} declares {} entries and no properties",
                    printable(name),
                    def.count
                ),
            ));
        }
        if def.count as u64 > file_len {
            return Err(CloudError::format(
                path,
                format!(
                    "PLY element {} claims {} entries but the file has only {file_len} bytes",
                    printable(name),
                    def.count
                ),
            ));
        }
        if def.count > MAX_CLOUD_POINTS {
            return Err(CloudError::TooLarge {
                context: format!("{}: PLY element {name}", path.display()),
                width: def.count,
                height: 1,
                limit: MAX_CLOUD_POINTS,
            });
        }
    }
    let f = std::fs::File::open(path).map_err(|e| CloudError::io(path, e))?;
    let ply = parser
        .read_ply(&mut BufReader::new(f))
        .map_err(|e| CloudError::format(path, format!("PLY payload: {e}")))?;
    let verts = ply
        .payload
        .get("vertex")
        .ok_or_else(|| CloudError::format(path, "PLY has no vertex data"))?;
    let mut points = Vec::with_capacity(verts.len());
    let has_color = vdef.properties.contains_key("red") || vdef.properties.contains_key("r");
    let mut colors = Vec::new();
    for (i, v) in verts.iter().enumerate() {
        let p = [get_f32(v, "x"), get_f32(v, "y"), get_f32(v, "z")];
        let [Some(x), Some(y), Some(z)] = p else {
            return Err(CloudError::format(
                path,
                format!("vertex {i}: x/y/z not scalar numbers"),
            ));
        };
        points.push([x, y, z]);
        if has_color {
            colors.push([
                get_u8(v, &["red", "r", "diffuse_red"]).unwrap_or(0),
                get_u8(v, &["green", "g", "diffuse_green"]).unwrap_or(0),
                get_u8(v, &["blue", "b", "diffuse_blue"]).unwrap_or(0),
            ]);
        }
    }
    let mut edges = Vec::new();
    if let Some(es) = ply.payload.get("edge") {
        for (i, e) in es.iter().enumerate() {
            match (get_index(e, "vertex1"), get_index(e, "vertex2")) {
                (Some(a), Some(b))
                    if (a as usize) < points.len() && (b as usize) < points.len() =>
                {
                    edges.push([a, b])
                }
                _ => {
                    return Err(CloudError::format(
                        path,
                        format!("edge {i}: vertex1/vertex2 missing or out of range"),
                    ))
                }
            }
        }
    }
    let info = |key: &str| {
        header.obj_infos.iter().find_map(|s| {
            let mut it = s.split_whitespace();
            (it.next() == Some(key)).then(|| it.next()?.parse::<usize>().ok())?
        })
    };
    // A grid, when the header records one, must hold exactly the file's vertices (less the
    // segment endpoints binpose appends): a grid that disagrees would crop the cloud or read an
    // organised scan as unorganised, and either without a word is wrong.
    let declared = |key: &str| {
        header
            .obj_infos
            .iter()
            .any(|s| s.split_whitespace().next() == Some(key))
    };
    let grid = match (info("num_cols"), info("num_rows")) {
        (Some(w), Some(h)) => {
            let extra = info("segment_vertices").unwrap_or(0);
            let need = w.checked_mul(h).and_then(|n| n.checked_add(extra));
            if need != Some(points.len()) {
                return Err(CloudError::format(
                    path,
                    format!(
                        "PLY grid {w} x {h} (+ {extra} segment vertices) does not match its {} vertices",
                        points.len()
                    ),
                ));
            }
            Some((w, h))
        }
        _ if declared("num_cols") || declared("num_rows") => {
            return Err(CloudError::format(
                path,
                "PLY obj_info num_cols / num_rows: both are needed, as whole numbers",
            ))
        }
        _ => None,
    };
    Ok(PlyCloud {
        points,
        colors: has_color.then_some(colors),
        edges,
        grid,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud() -> StructuredCloud {
        StructuredCloud::new(
            3,
            2,
            vec![
                [1.0, 2.0, 3.0],
                [0.0; 3],
                [4.5, -1.0, 600.0],
                [0.0; 3],
                [7.0, 8.0, 9.0],
                [1.0, 1.0, 1.0],
            ],
        )
        .unwrap()
    }

    #[test]
    fn unorganised_round_trip_with_segments() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.ply");
        let segs = [
            [0.0, 0.0, 500.0, 100.0, 0.0, 500.0],
            [1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        ];
        write_ply(&p, &cloud(), None, &segs, &PlyWriteOptions::default()).unwrap();
        let r = read_ply(&p).unwrap();
        assert_eq!(r.points.len(), 4 + 4);
        assert_eq!(r.points[1], [4.5, -1.0, 600.0]);
        assert_eq!(r.edges, vec![[4, 5], [6, 7]]);
        assert_eq!(r.points[5], [100.0, 0.0, 500.0]);
        let colors = r.colors.unwrap();
        assert_eq!(colors[0], DEFAULT_POINT_COLOR);
        assert_eq!(colors[4], DEFAULT_SEGMENT_COLOR);
        assert!(r.grid.is_none());
    }

    #[test]
    fn organised_round_trip_ascii_and_binary() {
        let dir = tempfile::tempdir().unwrap();
        for ascii in [false, true] {
            let p = dir.path().join(format!("o{ascii}.ply"));
            let colors = vec![[1, 2, 3]; 6];
            let opts = PlyWriteOptions {
                organised: true,
                ascii,
                ..Default::default()
            };
            write_ply(&p, &cloud(), Some(&colors), &[[0.0; 6]], &opts).unwrap();
            let r = read_ply(&p).unwrap();
            assert_eq!(r.grid, Some((3, 2)));
            assert_eq!(r.organised().unwrap(), cloud());
            assert_eq!(r.colors.unwrap()[5], [1, 2, 3]);
        }
    }

    #[test]
    fn bad_files_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.ply");
        std::fs::write(&p, "ply\nformat ascii 1.0\nelement vertex 1000000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n").unwrap();
        let e = read_ply(&p).unwrap_err().to_string();
        assert!(e.contains("bad.ply"), "{e}");
        std::fs::write(&p, "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n").unwrap();
        assert!(read_ply(&p).is_err());
        std::fs::write(&p, "not a ply").unwrap();
        assert!(read_ply(&p).is_err());
        // A huge element with no properties (no payload bytes): refused before any allocation.
        std::fs::write(&p, "ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nelement junk 300000000\nend_header\n\0\0\0\0\0\0\0\0\0\0\0\0").unwrap();
        let e = read_ply(&p).unwrap_err().to_string();
        assert!(e.contains("junk") && e.contains("no properties"), "{e}");
        // x declared twice would shift every column after it.
        std::fs::write(&p, "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3 4\n").unwrap();
        let e = read_ply(&p).unwrap_err().to_string();
        assert!(e.contains("property x twice"), "{e}");
        // Control characters from the file are escaped in the message.
        std::fs::write(&p, "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nelement bad\u{1b}name 99999\nproperty float q\nend_header\n1 2 3\n").unwrap();
        if let Err(e) = read_ply(&p) {
            assert!(!e.to_string().contains('\u{1b}'), "{e}");
        }
        assert!(matches!(
            read_ply(&dir.path().join("none.ply")),
            Err(CloudError::Io { .. })
        ));
    }
}

//! OpenEXR read and write of structured clouds.
//!
//! A scan is one EXR layer of three channels holding X, Y, Z in millimetres. Channels are
//! mapped by name, never by the file's (alphabetical) order:
//!
//! | file channels | meaning |
//! |---|---|
//! | `X`, `Y`, `Z` | X, Y, Z |
//! | `B`, `G`, `R` | B -> X, G -> Y, R -> Z (what OpenCV writes for an `[X, Y, Z]` array, and what the published dataset holds) |
//!
//! Any other channel set is an error listing the channels found. Samples may be `f16` or
//! `f32`, with any compression the `exr` crate decodes. Non-finite points become `[0, 0, 0]`
//! and are counted in [`LoadedCloud::non_finite_points`].

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

use ::exr::image::read::read;
use ::exr::image::{AnyChannel, AnyChannels, Blocks, Encoding, FlatSamples, Image, Layer};
use ::exr::math::Vec2;
use ::exr::meta::attribute::LineOrder;
use ::exr::meta::header::LayerAttributes;
use ::exr::meta::MetaData;
use ::exr::prelude::{f16, ReadChannels, ReadLayers, SmallVec, WritableImage};

use crate::cloud::{check_grid_size, StructuredCloud};
use crate::error::CloudError;

/// Which channel names hold X, Y, Z.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum ChannelLayout {
    /// Channels `B`, `G`, `R` hold X, Y, Z (OpenCV's layout, the published dataset's).
    #[default]
    Bgr,
    /// Channels `X`, `Y`, `Z`.
    Xyz,
}

impl ChannelLayout {
    /// Channel names holding X, Y, Z, in that order.
    pub fn names(self) -> [&'static str; 3] {
        match self {
            ChannelLayout::Bgr => ["B", "G", "R"],
            ChannelLayout::Xyz => ["X", "Y", "Z"],
        }
    }
}

/// Sample type of the written channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum SampleType {
    /// 32-bit float (what the dataset uses).
    #[default]
    F32,
    /// 16-bit half float (lossy for mm coordinates: about 3 significant digits).
    F16,
}

/// Compression of written files. All are lossless except `Pxr24` (f32 rounded to 24 bits) and
/// `B44`/`B44a` (lossy for f16; f32 channels are stored uncompressed).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum ExrCompression {
    /// No compression.
    None,
    /// Run-length encoding.
    Rle,
    /// zlib, one scan line per block.
    Zip1,
    /// zlib, 16 scan lines per block (OpenCV's default `ZIP_COMPRESSION`).
    #[default]
    Zip16,
    /// Wavelet + Huffman.
    Piz,
    /// f32 rounded to 24 bits, then zlib (lossy for f32).
    Pxr24,
    /// 4x4 block compression for f16 (lossy).
    B44,
    /// B44 with flat-area optimisation (lossy).
    B44a,
}

impl ExrCompression {
    fn to_exr(self) -> ::exr::compression::Compression {
        use ::exr::compression::Compression as C;
        match self {
            ExrCompression::None => C::Uncompressed,
            ExrCompression::Rle => C::RLE,
            ExrCompression::Zip1 => C::ZIP1,
            ExrCompression::Zip16 => C::ZIP16,
            ExrCompression::Piz => C::PIZ,
            ExrCompression::Pxr24 => C::PXR24,
            ExrCompression::B44 => C::B44,
            ExrCompression::B44a => C::B44A,
        }
    }
}

/// Options of [`write_exr`]. The default (B,G,R channels, f32, ZIP16, scan lines) matches what
/// OpenCV's `imwrite` produces for a float32 3-channel image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct ExrWriteOptions {
    /// Channel names to write.
    pub channels: ChannelLayout,
    /// Sample type to write.
    pub sample: SampleType,
    /// Compression to write.
    pub compression: ExrCompression,
}

/// A cloud read from a file, with what was found on the way.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadedCloud {
    /// The cloud; non-finite points already replaced by `[0, 0, 0]`.
    pub cloud: StructuredCloud,
    /// How many points had a NaN or infinite coordinate in the file.
    pub non_finite_points: usize,
    /// Which channel names the file used.
    pub channels: ChannelLayout,
    /// Sample type of the file's channels (`F16` if any channel was half float).
    pub sample: SampleType,
}

fn channel_names(meta: &MetaData) -> Vec<String> {
    let mut names = Vec::new();
    for header in meta.headers.iter() {
        let prefix = header
            .own_attributes
            .layer_name
            .as_ref()
            .map(|n| format!("{n}."))
            .unwrap_or_default();
        for ch in header.channels.list.iter() {
            // names come from the file: shown escaped, cut to a sane length
            names.push(crate::error::one_line(&format!("{prefix}{}", ch.name)));
        }
    }
    names
}

/// Which layout a layer's channel set is, if any.
fn layout_of(header: &::exr::meta::header::Header) -> Option<ChannelLayout> {
    if header.channels.list.len() != 3 || header.deep {
        return None;
    }
    let mut names: Vec<String> = header
        .channels
        .list
        .iter()
        .map(|c| c.name.to_string())
        .collect();
    names.sort();
    [ChannelLayout::Bgr, ChannelLayout::Xyz]
        .into_iter()
        .find(|layout| {
            let mut want: Vec<&str> = layout.names().to_vec();
            want.sort_unstable();
            names.iter().map(String::as_str).eq(want)
        })
}

/// Reads a structured cloud from an OpenEXR file (see the module doc for the channel mapping).
///
/// What the file claims is checked before it drives any allocation or is trusted: the header
/// is read on its own from the file (one usable layer, every layer's size within
/// [`crate::MAX_CLOUD_POINTS`]); the file may be at most [`MAX_EXR_EXPANSION`] times the
/// uncompressed size of those layers; and its chunk table must give every block of rows (or
/// tile) exactly once ([`check_chunks`]). Only then are the pixels decoded.
pub fn read_exr(path: &Path) -> Result<LoadedCloud, CloudError> {
    let file = std::fs::File::open(path).map_err(|e| CloudError::io(path, e))?;
    let file_len = file.metadata().map_err(|e| CloudError::io(path, e))?.len();
    let meta = match catch_unwind(|| {
        MetaData::read_from_buffered(std::io::BufReader::new(&file), false)
    }) {
        Ok(Ok(meta)) => meta,
        Ok(Err(::exr::error::Error::Io(e))) => return Err(CloudError::io(path, e)),
        Ok(Err(e)) => return Err(CloudError::format(path, format!("not a readable EXR: {e}"))),
        Err(_) => return Err(CloudError::format(path, "EXR decoder failed on this file")),
    };
    let layer_index = meta
        .headers
        .iter()
        .position(|h| layout_of(h).is_some())
        .ok_or_else(|| CloudError::Channels {
            path: path.to_path_buf(),
            found: channel_names(&meta),
        })?;
    let header = meta
        .headers
        .get(layer_index)
        .ok_or_else(|| CloudError::format(path, "layer vanished"))?;
    let layout = layout_of(header).unwrap_or_default();
    let (width, height) = (header.layer_size.x(), header.layer_size.y());
    let n = check_grid_size(width, height, &path.display().to_string())?;
    // Every layer is decoded: each is sized before any is, and together they bound the file.
    let mut pixel_bytes: u64 = 0;
    for (i, h) in meta.headers.iter().enumerate() {
        let points = check_grid_size(
            h.layer_size.x(),
            h.layer_size.y(),
            &format!("{} layer {i}", path.display()),
        )?;
        let per_point: u64 = h
            .channels
            .list
            .iter()
            .map(|c| c.sample_type.bytes_per_sample() as u64)
            .sum();
        pixel_bytes = pixel_bytes.saturating_add(per_point.saturating_mul(points as u64));
    }
    if pixel_bytes > MAX_EXR_PIXEL_BYTES {
        return Err(CloudError::format(
            path,
            format!(
                "the layers hold {pixel_bytes} bytes of samples, more than the {MAX_EXR_PIXEL_BYTES} a scan may have"
            ),
        ));
    }
    let chunks: u64 = meta.headers.iter().map(|h| h.chunk_count as u64).sum();
    let max_len = pixel_bytes
        .saturating_mul(MAX_EXR_EXPANSION)
        .saturating_add(chunks.saturating_mul(64))
        .saturating_add(1 << 20);
    if file_len > max_len {
        return Err(CloudError::format(
            path,
            format!(
                "the file has {file_len} bytes, more than an EXR of its header's size can (at most {max_len}); it is corrupt or not what its header says"
            ),
        ));
    }
    for ch in header.channels.list.iter() {
        if ch.sampling != Vec2(1, 1) {
            return Err(CloudError::format(
                path,
                format!(
                    "channel {} is subsampled, which a point cloud cannot be",
                    crate::error::one_line(&ch.name.to_string())
                ),
            ));
        }
        if ch.sample_type == ::exr::meta::attribute::SampleType::U32 {
            return Err(CloudError::format(
                path,
                format!(
                    "channel {} holds u32 samples; expected f32 or f16",
                    crate::error::one_line(&ch.name.to_string())
                ),
            ));
        }
    }
    // Sized once: growing it by doubling would copy the file several times and touch about
    // three times its size in fresh pages (the kernel zeroes each), most of a large scan's read.
    let capacity = usize::try_from(file_len.min(max_len)).unwrap_or(0);
    let mut bytes = Vec::with_capacity(capacity);
    {
        use std::io::{Read, Seek};
        let mut f = &file;
        f.rewind().map_err(|e| CloudError::io(path, e))?;
        f.take(max_len)
            .read_to_end(&mut bytes)
            .map_err(|e| CloudError::io(path, e))?;
    }
    check_chunks(&bytes).map_err(|m| CloudError::format(path, m))?;

    let names = layout.names();
    let sample = if header
        .channels
        .list
        .iter()
        .any(|c| c.sample_type == ::exr::meta::attribute::SampleType::F16)
    {
        SampleType::F16
    } else {
        SampleType::F32
    };
    // The decoder picks the first layer holding the three channels; when that is the layer
    // chosen above (a layer of exactly these three), pixels are decoded straight into the
    // points, with no per-channel copies of the whole image in between.
    let first_holding = meta.headers.iter().position(|h| {
        names
            .iter()
            .all(|name| h.channels.list.iter().any(|c| c.name.to_string() == *name))
    });
    let points = if first_holding == Some(layer_index) {
        decode_points(&bytes, names, width, height)
    } else {
        decode_points_any_layer(&bytes, layer_index, names, n)
    }
    .map_err(|e| match e {
        DecodeError::Exr(::exr::error::Error::Io(e)) => CloudError::io(path, e),
        DecodeError::Exr(e) => CloudError::format(path, format!("reading EXR pixels: {e}")),
        DecodeError::Panicked => CloudError::format(path, "EXR decoder failed on this file"),
        DecodeError::Other(m) => CloudError::format(path, m),
    })?;
    let mut cloud = StructuredCloud::new(width, height, points)?;
    let non_finite_points = cloud.sanitize_non_finite();
    Ok(LoadedCloud {
        cloud,
        non_finite_points,
        channels: layout,
        sample,
    })
}

enum DecodeError {
    Exr(::exr::error::Error),
    Panicked,
    Other(String),
}

/// Runs a decoder on untrusted bytes: its error, or a panic inside it, as a [`DecodeError`].
fn guarded<T>(decode: impl FnOnce() -> ::exr::error::Result<T>) -> Result<T, DecodeError> {
    catch_unwind(AssertUnwindSafe(decode))
        .map_err(|_| DecodeError::Panicked)?
        .map_err(DecodeError::Exr)
}

/// The pixels of the first layer holding `names` (X, Y, Z), as points in row-major order;
/// `f16` samples are widened to `f32`.
fn decode_points(
    bytes: &[u8],
    names: [&'static str; 3],
    width: usize,
    height: usize,
) -> Result<Vec<[f32; 3]>, DecodeError> {
    use ::exr::image::read::specific_channels::ReadSpecificChannel;
    struct Grid {
        width: usize,
        points: Vec<[f32; 3]>,
    }
    let image = guarded(|| {
        read()
            .no_deep_data()
            .largest_resolution_level()
            .specific_channels()
            .required(names[0])
            .required(names[1])
            .required(names[2])
            .collect_pixels(
                |size: Vec2<usize>, _| Grid {
                    width: size.x(),
                    points: vec![[0.0; 3]; size.area()],
                },
                |grid: &mut Grid, at: Vec2<usize>, (x, y, z): (f32, f32, f32)| {
                    if let Some(p) = grid.points.get_mut(at.y() * grid.width + at.x()) {
                        *p = [x, y, z];
                    }
                },
            )
            .first_valid_layer()
            .all_attributes()
            .from_buffered(std::io::Cursor::new(bytes))
    })?;
    let grid = image.layer_data.channel_data.pixels;
    let got = (grid.width, grid.points.len());
    if got != (width, width * height) {
        return Err(DecodeError::Other(format!(
            "the decoded layer is {} x {} points, its header says {width} x {height}",
            got.0,
            got.1.checked_div(got.0).unwrap_or(0)
        )));
    }
    Ok(grid.points)
}

/// The points of layer `layer_index`, every layer decoded (when an earlier layer holds the
/// three channels among others, the decoder's first valid layer is not the one chosen).
fn decode_points_any_layer(
    bytes: &[u8],
    layer_index: usize,
    names: [&'static str; 3],
    n: usize,
) -> Result<Vec<[f32; 3]>, DecodeError> {
    let image = guarded(|| {
        read()
            .no_deep_data()
            .largest_resolution_level()
            .all_channels()
            .all_layers()
            .all_attributes()
            .from_buffered(std::io::Cursor::new(bytes))
    })?;
    let layer = image
        .layer_data
        .get(layer_index)
        .ok_or_else(|| DecodeError::Other("EXR layer missing in pixel data".into()))?;
    let mut points = vec![[0.0f32; 3]; n];
    for (axis, name) in names.iter().enumerate() {
        let channel = layer
            .channel_data
            .list
            .iter()
            .find(|c| c.name.to_string() == *name)
            .ok_or_else(|| DecodeError::Other(format!("channel {name} missing in pixel data")))?;
        let len = channel.sample_data.len();
        if len != n {
            return Err(DecodeError::Other(format!(
                "channel {name} has {len} samples, expected {n}"
            )));
        }
        match &channel.sample_data {
            FlatSamples::F32(v) => {
                for (p, &s) in points.iter_mut().zip(v) {
                    p[axis] = s;
                }
            }
            FlatSamples::F16(v) => {
                for (p, s) in points.iter_mut().zip(v) {
                    p[axis] = s.to_f32();
                }
            }
            FlatSamples::U32(_) => {
                return Err(DecodeError::Other(format!(
                    "channel {name} holds u32 samples; expected f32 or f16"
                )))
            }
        }
    }
    Ok(points)
}

/// A file may be at most this many times the uncompressed size of its layers' samples (plus
/// the chunk tables and 1 MiB): compression that is not worth it is stored raw, so a larger
/// file holds something other than what its header describes (e.g. a sparse multi-GB file
/// behind a small header), and is refused before it is read.
pub const MAX_EXR_EXPANSION: u64 = 2;

/// Most bytes of samples all layers of a scan together may hold: four float32 channels at
/// [`crate::MAX_CLOUD_POINTS`].
pub const MAX_EXR_PIXEL_BYTES: u64 = 16 * crate::cloud::MAX_CLOUD_POINTS as u64;

/// Checks an EXR's chunk table against its headers: no two table entries at the same offset,
/// no two chunks claiming the same block of rows (or tile) of a layer, every block's first
/// row inside the layer and on a block boundary, and as many chunks as the headers need. A
/// corrupt table otherwise decodes into an image with rows silently missing (left as zeros).
pub fn check_chunks(bytes: &[u8]) -> Result<(), String> {
    use ::exr::block::chunk::CompressedBlock;
    let reader = match catch_unwind(|| ::exr::block::read(std::io::Cursor::new(bytes), false)) {
        Ok(Ok(r)) => r,
        Ok(Err(e)) => return Err(format!("not a readable EXR: {e}")),
        Err(_) => return Err("EXR decoder failed on this file".into()),
    };
    let headers = reader.meta_data().headers.clone();
    // The chunks as the decoder finds them: through the offset table (pedantic: offsets
    // inside the file and no two alike).
    let chunks = match catch_unwind(AssertUnwindSafe(|| {
        reader.filter_chunks(true, |_, _, _| true)
    })) {
        Ok(Ok(c)) => c,
        Ok(Err(e)) => return Err(format!("EXR chunk table: {e}")),
        Err(_) => return Err("EXR decoder failed on this file's chunk table".into()),
    };
    let expected: usize = headers.iter().map(|h| h.chunk_count).sum();
    let mut seen = std::collections::HashSet::with_capacity(expected);
    for chunk in chunks {
        let chunk = chunk.map_err(|e| format!("EXR chunk: {e}"))?;
        let layer = chunk.layer_index;
        let header = headers
            .get(layer)
            .ok_or_else(|| format!("an EXR chunk names layer {layer}, which the file lacks"))?;
        let key = match &chunk.compressed_block {
            CompressedBlock::ScanLine(b) => {
                let lines = header.compression.scan_lines_per_block() as i64;
                let row =
                    i64::from(b.y_coordinate) - i64::from(header.own_attributes.layer_position.y());
                if row < 0 || row >= header.layer_size.y() as i64 || row % lines != 0 {
                    return Err(format!(
                        "an EXR chunk of layer {layer} starts at row {row}, not a block of the layer's {} rows",
                        header.layer_size.y()
                    ));
                }
                (layer, row as usize, 0, 0, 0)
            }
            CompressedBlock::Tile(t) => {
                let c = &t.coordinates;
                (
                    layer,
                    c.tile_index.x(),
                    c.tile_index.y(),
                    c.level_index.x(),
                    c.level_index.y() + 1,
                )
            }
            _ => return Err("the EXR holds deep data, which a scan cannot be".into()),
        };
        if !seen.insert(key) {
            return Err(format!(
                "two EXR chunks hold the same block of layer {layer} (the chunk table is corrupt; rows would be lost)"
            ));
        }
    }
    if seen.len() != expected {
        return Err(format!(
            "the EXR has {} of the {expected} chunks its header needs",
            seen.len()
        ));
    }
    Ok(())
}

/// Writes a cloud as a single-layer, scan-line OpenEXR file.
///
/// Deterministic: the same cloud and options always give byte-identical files (no time stamps,
/// blocks written in increasing line order).
pub fn write_exr(
    path: &Path,
    cloud: &StructuredCloud,
    opts: &ExrWriteOptions,
) -> Result<(), CloudError> {
    if cloud.is_empty() {
        return Err(CloudError::InvalidArgument(format!(
            "{}: cannot write an EXR of an empty ({} x {}) cloud",
            path.display(),
            cloud.width(),
            cloud.height()
        )));
    }
    let pts = cloud.points();
    let channel = |name: &str, axis: usize| {
        let samples = match opts.sample {
            SampleType::F32 => FlatSamples::F32(pts.iter().map(|p| p[axis]).collect()),
            SampleType::F16 => {
                FlatSamples::F16(pts.iter().map(|p| f16::from_f32(p[axis])).collect())
            }
        };
        AnyChannel::new(name, samples)
    };
    let names = opts.channels.names();
    let list: SmallVec<[AnyChannel<FlatSamples>; 4]> = names
        .iter()
        .enumerate()
        .map(|(axis, name)| channel(name, axis))
        .collect();
    let encoding = Encoding {
        compression: opts.compression.to_exr(),
        blocks: Blocks::ScanLines,
        line_order: LineOrder::Increasing,
    };
    let layer = Layer::new(
        (cloud.width(), cloud.height()),
        LayerAttributes::default(),
        encoding,
        AnyChannels::sort(list),
    );
    let image = Image::from_layer(layer);
    match catch_unwind(AssertUnwindSafe(|| image.write().to_file(path))) {
        Ok(Ok(())) => Ok(()),
        Ok(Err(::exr::error::Error::Io(e))) => Err(CloudError::io(path, e)),
        Ok(Err(e)) => Err(CloudError::format(path, format!("writing EXR: {e}"))),
        Err(_) => Err(CloudError::format(path, "EXR encoder failed")),
    }
}

//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong in bin-cloud. Variants that concern a file carry its path, and
/// variants that concern a dataset entry name it, so a message alone says where to look.
#[derive(Debug, thiserror::Error)]
pub enum CloudError {
    /// Reading or writing a file failed at the operating-system level.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A point buffer does not match the stated grid size.
    #[error("point buffer has {got} points but a {width} x {height} grid needs {expected}")]
    SizeMismatch {
        /// Grid width in pixels.
        width: usize,
        /// Grid height in pixels.
        height: usize,
        /// `width * height`.
        expected: usize,
        /// Length of the buffer given.
        got: usize,
    },
    /// A grid (from a header or an argument) is larger than this crate accepts.
    #[error("{context}: {width} x {height} points exceeds the limit of {limit} points")]
    TooLarge {
        /// What claimed the size (usually a file path).
        context: String,
        /// Width claimed.
        width: usize,
        /// Height claimed.
        height: usize,
        /// The limit, [`crate::MAX_CLOUD_POINTS`].
        limit: usize,
    },
    /// An EXR file has channels that cannot be read as X, Y, Z.
    #[error(
        "{}: expected channels X,Y,Z or B,G,R (one layer of 3 channels), found [{}]",
        path.display(),
        found.join(", ")
    )]
    Channels {
        /// The file concerned.
        path: PathBuf,
        /// The channel names found (all layers, `layer.channel` where a layer is named).
        found: Vec<String>,
    },
    /// A file is not valid in its format (EXR, PLY, STL, JSON, text table).
    #[error("{}: {message}", path.display())]
    Format {
        /// The file concerned.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A dataset entry is unusable (missing key, unknown bin id, transform that is not rigid ...).
    #[error("{}: entry {entry}: {message}", path.display())]
    Entry {
        /// The dataset.json concerned.
        path: PathBuf,
        /// The entry, as `split[index]` plus its scan path where known.
        entry: String,
        /// What is wrong.
        message: String,
    },
    /// An argument to a function is out of its domain (zero size, bad probability ...).
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
}

impl CloudError {
    /// An [`CloudError::Io`] for `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        CloudError::Io {
            path: path.into(),
            source,
        }
    }

    /// A [`CloudError::Format`] for `path`.
    pub fn format(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        CloudError::Format {
            path: path.into(),
            message: one_line(&message.into()),
        }
    }
}

/// Longest message kept from a file or a parser (characters).
const MAX_MESSAGE_CHARS: usize = 300;

/// A message that may quote a file's bytes, made safe for a terminal and one line long:
/// control characters (newlines, carriage returns, escapes) are shown escaped (see
/// [`printable`]), and the text is cut at [`MAX_MESSAGE_CHARS`].
pub fn one_line(message: &str) -> String {
    let trimmed = message.trim_end();
    let mut cut: String = trimmed.chars().take(MAX_MESSAGE_CHARS).collect();
    if cut.len() < trimmed.len() {
        cut.push_str("...");
    }
    printable(&cut)
}

/// `message` with every control character shown escaped (`\r`, `\u{1b}`, ...), nothing cut:
/// what a program prints of a message that may hold a file's bytes, so a hostile file cannot
/// move the cursor, clear the screen or forge further lines.
pub fn printable(message: &str) -> String {
    let mut out = String::with_capacity(message.len());
    for c in message.chars() {
        if c.is_control() {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
    }
    out
}

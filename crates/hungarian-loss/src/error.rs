//! The crate's error type.

/// Everything that can go wrong while matching or computing losses.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A cost-matrix entry is NaN or infinite; the Kuhn-Munkres solver could loop on it.
    #[error("cost matrix entry (row {row}, column {col}) is not finite: {value}")]
    NonFiniteCost {
        /// Row (query) index of the entry.
        row: usize,
        /// Column (target) index of the entry.
        col: usize,
        /// The offending value.
        value: f64,
    },
    /// A non-finite cost in one element of a batch.
    #[error("batch element {batch}: {source}")]
    InBatchElement {
        /// Index of the batch element.
        batch: usize,
        /// What went wrong there.
        #[source]
        source: Box<Error>,
    },
    /// The cost matrix's data length does not equal rows * columns.
    #[error("cost matrix of {rows} x {cols} needs {} values, got {len}", rows * cols)]
    CostMatrixLength {
        /// Declared rows.
        rows: usize,
        /// Declared columns.
        cols: usize,
        /// Number of values given.
        len: usize,
    },
    /// The assignment problem is too large for the integer scaling to be exact.
    #[error(
        "assignment problem of {rows} x {cols} is too large (at most {max} on the short side)"
    )]
    TooLarge {
        /// Rows of the cost matrix.
        rows: usize,
        /// Columns of the cost matrix.
        cols: usize,
        /// Largest supported short side.
        max: usize,
    },
    /// A tensor has the wrong shape.
    #[error("{name} has shape {got:?}, expected {expected}")]
    Shape {
        /// Which tensor.
        name: &'static str,
        /// Its actual dimensions.
        got: Vec<usize>,
        /// A description of the expected shape.
        expected: String,
    },
    /// Predictions and targets disagree on the batch size.
    #[error("predictions have batch size {predictions} but {targets} targets were given")]
    BatchSize {
        /// Batch size of the predictions.
        predictions: usize,
        /// Number of target entries.
        targets: usize,
    },
    /// A match refers to a query or target that does not exist.
    #[error("batch element {batch}: match (query {query}, target {target}) is out of range ({queries} queries, {targets} targets)")]
    MatchOutOfRange {
        /// Batch element.
        batch: usize,
        /// Query index of the match.
        query: usize,
        /// Target index of the match.
        target: usize,
        /// Number of queries.
        queries: usize,
        /// Number of targets in that element.
        targets: usize,
    },
    /// A configuration value is invalid.
    #[error("invalid loss configuration: {0}")]
    Config(String),
    /// No decoder outputs were passed to the criterion.
    #[error("no decoder outputs given: need at least the last layer")]
    NoOutputs,
    /// A candle operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Result with this crate's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

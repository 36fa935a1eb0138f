//! File formats other tools read: PLY point clouds (and, beside them, `.npy`/`.npz` arrays).

pub mod npy;
pub mod npz;
pub mod ply;
pub mod trajectory;

/// What went wrong reading or writing one of the project's files.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum FormatError {
    /// The header or layout is not what the format requires; the message names the field.
    #[error("malformed {format} file: {what}")]
    Malformed {
        /// Format name, e.g. "PLY".
        format: &'static str,
        /// What is wrong, naming the field.
        what: alloc::string::String,
    },
    /// The file ended before the header promised.
    #[error("truncated {format} file: {what}")]
    Truncated {
        /// Format name.
        format: &'static str,
        /// What was being read.
        what: alloc::string::String,
    },
    /// A value is outside its allowed range (e.g. NaN coordinates).
    #[error("invalid value in {format} file: {what}")]
    InvalidValue {
        /// Format name.
        format: &'static str,
        /// Which value, where.
        what: alloc::string::String,
    },
}

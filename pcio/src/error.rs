//! One error type for every file format; each variant names the file and what is wrong with it,
//! so a user pointed at a broken data set learns which file to fix.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum IoError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "{}: unsupported file extension {extension:?}; expected .npy, .ply, .pcd, .bin (KITTI) or .obj",
        path.display()
    )]
    UnsupportedExtension { path: PathBuf, extension: String },
    #[error("{}: array of shape {shape:?} where {expected} is required", path.display())]
    WrongShape {
        path: PathBuf,
        shape: Vec<u64>,
        expected: &'static str,
    },
    #[error("{}: element type {dtype} is not supported; expected {expected}", path.display())]
    WrongDtype {
        path: PathBuf,
        dtype: String,
        expected: &'static str,
    },
    #[error(
        "{}: truncated: the header announces {expected} bytes of data but {found} are present",
        path.display()
    )]
    Truncated {
        path: PathBuf,
        expected: u64,
        found: u64,
    },
    #[error("{}: malformed {format} file: {detail}", path.display())]
    Malformed {
        path: PathBuf,
        format: &'static str,
        detail: String,
    },
    #[error(
        "{}: pc1.npy has {pc1_rows} rows but pc2.npy has {pc2_rows}; row i of pc2 must be row i of pc1 moved",
        path.display()
    )]
    RowMismatch {
        path: PathBuf,
        pc1_rows: usize,
        pc2_rows: usize,
    },
    #[error("{}: non-finite coordinate (NaN or infinity) in row {row}", path.display())]
    NonFinite { path: PathBuf, row: usize },
    #[error("{}: {detail}", path.display())]
    InvalidArgument { path: PathBuf, detail: String },
}

impl IoError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        IoError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn malformed(
        path: &std::path::Path,
        format: &'static str,
        detail: impl Into<String>,
    ) -> Self {
        IoError::Malformed {
            path: path.to_path_buf(),
            format,
            detail: detail.into(),
        }
    }

    pub(crate) fn invalid(path: &std::path::Path, detail: impl Into<String>) -> Self {
        IoError::InvalidArgument {
            path: path.to_path_buf(),
            detail: detail.into(),
        }
    }
}

//! rcp-io: point-cloud files for rcp (no IPC, no tensors).
//!
//! Clouds are `[f32; 3]` rows, x right, y up, z forward, metres (the HPLFlowNet convention);
//! KITTI `.bin` scans come back in their own sensor frame. Non-finite coordinates pass through the
//! readers unchanged: rejecting them is the protocol's decision, [`check_finite`] helps.

mod error;
mod folders;
mod kitti;
mod mesh;
mod npy;
mod pcd;
mod ply;

use std::fs::File;
use std::path::Path;

pub use error::IoError;
pub use folders::{
    FlowSample, PosePair, list_sample_dirs, read_flow_sample, read_pose_pair, read_transform,
    write_flow_sample, write_pose_pair,
};
pub use kitti::write_kitti_bin;
pub use mesh::{Mesh, read_mesh};
pub use npy::{read_npy_f64_matrix, write_npy_f32, write_npy_f64};
pub use ply::write_ply;

/// Reads a cloud by extension: `.npy` (N x 3 float32/float64), `.ply` (ascii or binary vertices),
/// `.pcd` (ascii, binary or binary_compressed; fields x y z), `.bin` (KITTI x, y, z, reflectance
/// float32) or `.obj` (its vertices).
pub fn read_cloud(path: &Path) -> Result<Vec<[f32; 3]>, IoError> {
    match extension(path).as_str() {
        "npy" => npy::read_npy_cloud(path),
        "ply" => ply::read_ply_cloud(path),
        "pcd" => pcd::read_pcd_cloud(path),
        "bin" => kitti::read_kitti_bin(path),
        "obj" => mesh::read_obj_mesh(path).map(|m| m.vertices),
        other => Err(IoError::UnsupportedExtension {
            path: path.to_path_buf(),
            extension: other.to_string(),
        }),
    }
}

/// Index of the first point with a NaN or infinite coordinate.
pub fn first_non_finite(points: &[[f32; 3]]) -> Option<usize> {
    points
        .iter()
        .position(|p| !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()))
}

/// Error naming `path` and the first row holding a NaN or infinity.
pub fn check_finite(path: &Path, points: &[[f32; 3]]) -> Result<(), IoError> {
    match first_non_finite(points) {
        Some(row) => Err(IoError::NonFinite {
            path: path.to_path_buf(),
            row,
        }),
        None => Ok(()),
    }
}

pub(crate) fn extension(path: &Path) -> String {
    path.extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default()
}

/// Writes through a sibling temporary file renamed into place, so a reader (or an interrupted
/// dataset generation) never sees half a file under the final name.
pub(crate) fn write_atomically(
    path: &Path,
    body: impl FnOnce(&mut File) -> std::io::Result<()>,
) -> Result<(), IoError> {
    let name = path
        .file_name()
        .ok_or_else(|| IoError::invalid(path, "path has no file name"))?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(name);
    tmp_name.push(format!(".{}.partial", std::process::id()));
    let tmp = path.with_file_name(tmp_name);
    let result = File::create(&tmp).and_then(|mut f| body(&mut f));
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(IoError::io(path, e));
    }
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        IoError::io(path, e)
    })
}

#[cfg(test)]
mod tests;

//! Sample folders: HPLFlowNet scene flow (`pc1.npy`, `pc2.npy`) and registration pairs
//! (`src.npy`, `tgt.npy`, optional `transform.npy`).

use std::path::{Path, PathBuf};

use crate::IoError;
use crate::npy::{flatten, read_npy_cloud, read_npy_f64_matrix, write_npy_f32, write_npy_f64};

/// HPLFlowNet sample: row i of `pc2` is row i of `pc1` moved by its true flow.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FlowSample {
    pub pc1: Vec<[f32; 3]>,
    pub pc2: Vec<[f32; 3]>,
}

impl FlowSample {
    /// True flow of every pc1 point (pc2 - pc1 row by row).
    pub fn flow(&self) -> Vec<[f32; 3]> {
        self.pc1
            .iter()
            .zip(&self.pc2)
            .map(|(a, b)| [b[0] - a[0], b[1] - a[1], b[2] - a[2]])
            .collect()
    }
}

/// Registration pair; `transform` (row-major 4x4) maps `src` onto `tgt` where it is known.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PosePair {
    pub src: Vec<[f32; 3]>,
    pub tgt: Vec<[f32; 3]>,
    pub transform: Option<[[f64; 4]; 4]>,
}

pub fn read_flow_sample(dir: &Path) -> Result<FlowSample, IoError> {
    let pc1 = read_npy_cloud(&dir.join("pc1.npy"))?;
    let pc2 = read_npy_cloud(&dir.join("pc2.npy"))?;
    if pc1.len() != pc2.len() {
        return Err(IoError::RowMismatch {
            path: dir.to_path_buf(),
            pc1_rows: pc1.len(),
            pc2_rows: pc2.len(),
        });
    }
    Ok(FlowSample { pc1, pc2 })
}

pub fn write_flow_sample(dir: &Path, s: &FlowSample) -> Result<(), IoError> {
    if s.pc1.len() != s.pc2.len() {
        return Err(IoError::RowMismatch {
            path: dir.to_path_buf(),
            pc1_rows: s.pc1.len(),
            pc2_rows: s.pc2.len(),
        });
    }
    std::fs::create_dir_all(dir).map_err(|e| IoError::io(dir, e))?;
    write_npy_f32(&dir.join("pc1.npy"), s.pc1.len(), 3, &flatten(&s.pc1))?;
    write_npy_f32(&dir.join("pc2.npy"), s.pc2.len(), 3, &flatten(&s.pc2))
}

pub fn read_pose_pair(dir: &Path) -> Result<PosePair, IoError> {
    let src = read_npy_cloud(&dir.join("src.npy"))?;
    let tgt = read_npy_cloud(&dir.join("tgt.npy"))?;
    let transform_path = dir.join("transform.npy");
    let transform = if transform_path.exists() {
        Some(read_transform(&transform_path)?)
    } else {
        None
    };
    Ok(PosePair {
        src,
        tgt,
        transform,
    })
}

/// A 4x4 rigid-motion matrix in homogeneous form (last row 0 0 0 1).
pub fn read_transform(path: &Path) -> Result<[[f64; 4]; 4], IoError> {
    let (rows, cols, data) = read_npy_f64_matrix(path)?;
    if (rows, cols) != (4, 4) {
        return Err(IoError::WrongShape {
            path: path.to_path_buf(),
            shape: vec![rows as u64, cols as u64],
            expected: "4 x 4",
        });
    }
    let mut m = [[0.0; 4]; 4];
    for (r, row) in m.iter_mut().enumerate() {
        row.copy_from_slice(&data[r * 4..r * 4 + 4]);
    }
    if let Some(bad) = data.iter().position(|v| !v.is_finite()) {
        return Err(IoError::NonFinite {
            path: path.to_path_buf(),
            row: bad / 4,
        });
    }
    let last = m[3];
    let expected = [0.0, 0.0, 0.0, 1.0];
    if last.iter().zip(expected).any(|(a, b)| (a - b).abs() > 1e-6) {
        return Err(IoError::malformed(
            path,
            "npy",
            format!("last row of the transform is {last:?}, expected [0, 0, 0, 1]"),
        ));
    }
    Ok(m)
}

pub fn write_pose_pair(dir: &Path, p: &PosePair) -> Result<(), IoError> {
    std::fs::create_dir_all(dir).map_err(|e| IoError::io(dir, e))?;
    write_npy_f32(&dir.join("src.npy"), p.src.len(), 3, &flatten(&p.src))?;
    write_npy_f32(&dir.join("tgt.npy"), p.tgt.len(), 3, &flatten(&p.tgt))?;
    let transform_path = dir.join("transform.npy");
    match &p.transform {
        Some(m) => {
            let flat: Vec<f64> = m.iter().flat_map(|r| r.iter().copied()).collect();
            write_npy_f64(&transform_path, 4, 4, &flat)
        }
        None => match std::fs::remove_file(&transform_path) {
            // A stale transform from an earlier pair in the same folder would be wrong.
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(IoError::io(&transform_path, e)),
        },
    }
}

/// Sorted subfolders of `root` that hold a sample (`pc1.npy` or `src.npy`). When `root` has no
/// such subfolder but is itself a sample folder, `[root]` is returned, so a single sample can be
/// named directly.
pub fn list_sample_dirs(root: &Path) -> Result<Vec<PathBuf>, IoError> {
    let is_sample = |d: &Path| d.join("pc1.npy").is_file() || d.join("src.npy").is_file();
    let mut dirs = Vec::new();
    for entry in std::fs::read_dir(root).map_err(|e| IoError::io(root, e))? {
        let entry = entry.map_err(|e| IoError::io(root, e))?;
        let p = entry.path();
        if p.is_dir() && is_sample(&p) {
            dirs.push(p);
        }
    }
    if dirs.is_empty() && is_sample(root) {
        dirs.push(root.to_path_buf());
    }
    dirs.sort();
    Ok(dirs)
}

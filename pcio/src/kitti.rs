//! KITTI velodyne scans: little-endian float32 records x, y, z, reflectance (16 bytes a point).
//! Coordinates are returned as stored (KITTI's sensor frame, x forward, y left, z up); turning
//! them into the HPLFlowNet camera convention is the caller's decision.

use std::path::Path;

use crate::IoError;

pub(crate) fn read_kitti_bin(path: &Path) -> Result<Vec<[f32; 3]>, IoError> {
    let bytes = std::fs::read(path).map_err(|e| IoError::io(path, e))?;
    if bytes.len() % 16 != 0 {
        return Err(IoError::Truncated {
            path: path.to_path_buf(),
            expected: (bytes.len() as u64).div_ceil(16) * 16,
            found: bytes.len() as u64,
        });
    }
    let f = |c: &[u8]| f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
    Ok(bytes
        .chunks_exact(16)
        .map(|r| [f(&r[0..4]), f(&r[4..8]), f(&r[8..12])])
        .collect())
}

/// Writes points as a KITTI velodyne file with zero reflectance (for tests and tools).
pub fn write_kitti_bin(path: &Path, points: &[[f32; 3]]) -> Result<(), IoError> {
    crate::write_atomically(path, |out| {
        use std::io::Write;
        let mut w = std::io::BufWriter::new(out);
        for p in points {
            for v in p.iter().chain(std::iter::once(&0.0f32)) {
                w.write_all(&v.to_le_bytes())?;
            }
        }
        w.flush()
    })
}

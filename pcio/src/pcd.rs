//! PCD (ascii, binary, binary_compressed) through pcd-rs, with the data block's size checked here
//! first: pcd-rs trusts the header's sizes, so a lying header could make it allocate or index
//! past the data.

use std::io::Cursor;
use std::path::Path;

use pcd_rs::{DataKind, DynReader, DynRecord, Field, PcdMeta};

use crate::IoError;

pub(crate) fn read_pcd_cloud(path: &Path) -> Result<Vec<[f32; 3]>, IoError> {
    let bytes = std::fs::read(path).map_err(|e| IoError::io(path, e))?;
    let mut cursor = Cursor::new(bytes.as_slice());
    let meta = PcdMeta::from_reader(&mut cursor)
        .map_err(|e| IoError::malformed(path, "pcd", format!("bad header: {e}")))?;
    let header_len = cursor.position() as usize;
    let data_len = (bytes.len() - header_len) as u64;

    let mut axis_index = [usize::MAX; 3];
    for (i, f) in meta.field_defs.iter().enumerate() {
        if let Some(k) = ["x", "y", "z"].iter().position(|a| *a == f.name) {
            if f.count != 1 {
                return Err(IoError::malformed(
                    path,
                    "pcd",
                    format!("field '{}' has COUNT {}, expected 1", f.name, f.count),
                ));
            }
            axis_index[k] = i;
        }
    }
    for (k, axis) in ["x", "y", "z"].iter().enumerate() {
        if axis_index[k] == usize::MAX {
            return Err(IoError::malformed(
                path,
                "pcd",
                format!("no '{axis}' field in FIELDS"),
            ));
        }
    }

    let record_size: u64 = meta
        .field_defs
        .iter()
        .map(|f| f.kind.byte_size() as u64 * f.count)
        .sum();
    let payload = record_size
        .checked_mul(meta.num_points)
        .ok_or_else(|| IoError::malformed(path, "pcd", "POINTS x record size overflows"))?;
    match meta.data {
        DataKind::Ascii => {}
        DataKind::Binary => {
            if data_len < payload {
                return Err(IoError::Truncated {
                    path: path.to_path_buf(),
                    expected: payload,
                    found: data_len,
                });
            }
        }
        DataKind::BinaryCompressed => {
            let rest = &bytes[header_len..];
            if rest.len() < 8 {
                return Err(IoError::Truncated {
                    path: path.to_path_buf(),
                    expected: 8,
                    found: rest.len() as u64,
                });
            }
            let compressed = u64::from(u32::from_le_bytes([rest[0], rest[1], rest[2], rest[3]]));
            let uncompressed = u64::from(u32::from_le_bytes([rest[4], rest[5], rest[6], rest[7]]));
            if uncompressed != payload {
                return Err(IoError::malformed(
                    path,
                    "pcd",
                    format!(
                        "compressed block unpacks to {uncompressed} bytes but {} points of {record_size} bytes need {payload}",
                        meta.num_points
                    ),
                ));
            }
            if compressed > rest.len() as u64 - 8 {
                return Err(IoError::Truncated {
                    path: path.to_path_buf(),
                    expected: compressed + 8,
                    found: rest.len() as u64,
                });
            }
        }
    }

    let reader = DynReader::from_bytes(&bytes)
        .map_err(|e| IoError::malformed(path, "pcd", e.to_string()))?;
    let mut out = Vec::with_capacity((meta.num_points as usize).min(bytes.len()));
    for (row, record) in reader.enumerate() {
        let record =
            record.map_err(|e| IoError::malformed(path, "pcd", format!("point {row}: {e}")))?;
        out.push(xyz(path, row, &record, &axis_index)?);
    }
    if out.len() as u64 != meta.num_points {
        return Err(IoError::malformed(
            path,
            "pcd",
            format!(
                "header announces {} points but {} were read",
                meta.num_points,
                out.len()
            ),
        ));
    }
    Ok(out)
}

fn xyz(
    path: &Path,
    row: usize,
    record: &DynRecord,
    axis_index: &[usize; 3],
) -> Result<[f32; 3], IoError> {
    let mut p = [0f32; 3];
    for k in 0..3 {
        let v = record.0.get(axis_index[k]).and_then(field_as_f32);
        p[k] = v.ok_or_else(|| {
            IoError::malformed(
                path,
                "pcd",
                format!("point {row}: coordinate {k} unreadable"),
            )
        })?;
    }
    Ok(p)
}

fn field_as_f32(f: &Field) -> Option<f32> {
    Some(match f {
        Field::F32(v) => *v.first()?,
        Field::F64(v) => *v.first()? as f32,
        Field::I8(v) => f32::from(*v.first()?),
        Field::I16(v) => f32::from(*v.first()?),
        Field::I32(v) => *v.first()? as f32,
        Field::I64(v) => *v.first()? as f32,
        Field::U8(v) => f32::from(*v.first()?),
        Field::U16(v) => f32::from(*v.first()?),
        Field::U32(v) => *v.first()? as f32,
        Field::U64(v) => *v.first()? as f32,
    })
}

//! `.npy` arrays of float32/float64 (the HPLFlowNet sample format and the 4x4 transforms).
//!
//! The header is parsed by npyz; the data block is decoded here after checking its length, so a
//! truncated or over-long file is reported with byte counts instead of a bare end-of-file error.

use std::fs;
use std::io::Write;
use std::path::Path;

use npyz::{DType, Endianness, NpyHeader, Order, TypeChar, WriterBuilder};

use crate::IoError;

/// Element data of a 2-D float array in row-major (C) order.
pub(crate) enum FloatData {
    F32(Vec<f32>),
    F64(Vec<f64>),
}

pub(crate) struct FloatMatrix {
    pub rows: usize,
    pub cols: usize,
    pub data: FloatData,
}

impl FloatMatrix {
    pub fn into_f64(self) -> Vec<f64> {
        match self.data {
            FloatData::F32(v) => v.into_iter().map(f64::from).collect(),
            FloatData::F64(v) => v,
        }
    }
}

const DTYPE_EXPECTED: &str = "float32 or float64 (<f4, >f4, <f8, >f8)";

/// Reads a 2-D float32/float64 array. `expected_shape` is used only in the error message.
pub(crate) fn read_float_matrix(
    path: &Path,
    expected_shape: &'static str,
) -> Result<FloatMatrix, IoError> {
    let bytes = fs::read(path).map_err(|e| IoError::io(path, e))?;
    let mut cursor: &[u8] = &bytes;
    let header = NpyHeader::from_reader(&mut cursor)
        .map_err(|e| IoError::malformed(path, "npy", format!("bad header: {e}")))?;
    let data_bytes = cursor;

    let DType::Plain(type_str) = header.dtype() else {
        return Err(IoError::WrongDtype {
            path: path.to_path_buf(),
            dtype: "a structured (record) dtype".into(),
            expected: DTYPE_EXPECTED,
        });
    };
    let item_size = match (type_str.type_char(), type_str.num_bytes()) {
        (TypeChar::Float, Some(4)) => 4usize,
        (TypeChar::Float, Some(8)) => 8usize,
        _ => {
            return Err(IoError::WrongDtype {
                path: path.to_path_buf(),
                dtype: type_str.to_string(),
                expected: DTYPE_EXPECTED,
            });
        }
    };
    let big_endian = matches!(type_str.endianness(), Endianness::Big);

    let shape = header.shape().to_vec();
    if shape.len() != 2 {
        return Err(IoError::WrongShape {
            path: path.to_path_buf(),
            shape,
            expected: expected_shape,
        });
    }
    let expected_bytes = shape[0]
        .checked_mul(shape[1])
        .and_then(|n| n.checked_mul(item_size as u64))
        .ok_or_else(|| {
            IoError::malformed(
                path,
                "npy",
                format!("shape {shape:?} overflows the address space"),
            )
        })?;
    let found = data_bytes.len() as u64;
    if found < expected_bytes {
        return Err(IoError::Truncated {
            path: path.to_path_buf(),
            expected: expected_bytes,
            found,
        });
    }
    if found > expected_bytes {
        return Err(IoError::malformed(
            path,
            "npy",
            format!(
                "{} bytes follow the {expected_bytes} bytes that shape {shape:?} needs",
                found - expected_bytes
            ),
        ));
    }
    let (rows, cols) = (shape[0] as usize, shape[1] as usize);
    let fortran = matches!(header.order(), Order::Fortran);

    let data = if item_size == 4 {
        let mut v: Vec<f32> = data_bytes
            .chunks_exact(4)
            .map(|c| {
                let b = [c[0], c[1], c[2], c[3]];
                if big_endian {
                    f32::from_be_bytes(b)
                } else {
                    f32::from_le_bytes(b)
                }
            })
            .collect();
        if fortran {
            v = transpose_from_fortran(&v, rows, cols);
        }
        FloatData::F32(v)
    } else {
        let mut v: Vec<f64> = data_bytes
            .chunks_exact(8)
            .map(|c| {
                let b = [c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]];
                if big_endian {
                    f64::from_be_bytes(b)
                } else {
                    f64::from_le_bytes(b)
                }
            })
            .collect();
        if fortran {
            v = transpose_from_fortran(&v, rows, cols);
        }
        FloatData::F64(v)
    };
    Ok(FloatMatrix { rows, cols, data })
}

/// Column-major storage (numpy `fortran_order: True`) to row-major.
fn transpose_from_fortran<T: Copy>(v: &[T], rows: usize, cols: usize) -> Vec<T> {
    let mut out = Vec::with_capacity(v.len());
    for r in 0..rows {
        for c in 0..cols {
            out.push(v[c * rows + r]);
        }
    }
    out
}

/// Reads an N x 3 float32/float64 array as points.
pub(crate) fn read_npy_cloud(path: &Path) -> Result<Vec<[f32; 3]>, IoError> {
    let m = read_float_matrix(path, "N x 3")?;
    if m.cols != 3 {
        return Err(IoError::WrongShape {
            path: path.to_path_buf(),
            shape: vec![m.rows as u64, m.cols as u64],
            expected: "N x 3",
        });
    }
    Ok(match m.data {
        FloatData::F32(v) => v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        FloatData::F64(v) => v
            .chunks_exact(3)
            .map(|c| [c[0] as f32, c[1] as f32, c[2] as f32])
            .collect(),
    })
}

/// Reads any 2-D float32/float64 array as f64, row-major: (rows, cols, data).
pub fn read_npy_f64_matrix(path: &Path) -> Result<(usize, usize, Vec<f64>), IoError> {
    let m = read_float_matrix(path, "a 2-D array")?;
    let (rows, cols) = (m.rows, m.cols);
    Ok((rows, cols, m.into_f64()))
}

/// Writes a rows x cols float32 array (C order).
pub fn write_npy_f32(path: &Path, rows: usize, cols: usize, data: &[f32]) -> Result<(), IoError> {
    write_npy(path, rows, cols, data)
}

/// Writes a rows x cols float64 array (C order).
pub fn write_npy_f64(path: &Path, rows: usize, cols: usize, data: &[f64]) -> Result<(), IoError> {
    write_npy(path, rows, cols, data)
}

fn write_npy<T>(path: &Path, rows: usize, cols: usize, data: &[T]) -> Result<(), IoError>
where
    T: npyz::AutoSerialize + Copy,
{
    if rows.checked_mul(cols) != Some(data.len()) {
        return Err(IoError::invalid(
            path,
            format!(
                "cannot write a {rows} x {cols} array from {} values",
                data.len()
            ),
        ));
    }
    let mut encoded = Vec::with_capacity(128 + std::mem::size_of_val(data));
    let mut encode = || -> std::io::Result<()> {
        let mut writer = npyz::WriteOptions::<T>::new()
            .default_dtype()
            .shape(&[rows as u64, cols as u64])
            .writer(&mut encoded)
            .begin_nd()?;
        writer.extend(data.iter().copied())?;
        writer.finish()
    };
    encode().map_err(|e| IoError::io(path, e))?;
    crate::write_atomically(path, |out| out.write_all(&encoded))
}

/// Flattens points into the row-major N x 3 layout `write_npy_f32` takes.
pub(crate) fn flatten(points: &[[f32; 3]]) -> Vec<f32> {
    points.iter().flat_map(|p| p.iter().copied()).collect()
}

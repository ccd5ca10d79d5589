//! PLY (ascii, binary little/big endian) through ply-rs-bw; writing is a small binary writer here.

use std::fs::File;
use std::io::{BufReader, ErrorKind, Write};
use std::path::Path;

use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{DefaultElement, Ply, Property, PropertyType};

use crate::{IoError, Mesh};

fn parse(path: &Path) -> Result<Ply<DefaultElement>, IoError> {
    let file = File::open(path).map_err(|e| IoError::io(path, e))?;
    let mut reader = BufReader::new(file);
    Parser::<DefaultElement>::new()
        .read_ply(&mut reader)
        .map_err(|e| {
            let detail = if e.kind() == ErrorKind::UnexpectedEof {
                format!("data ends before every element the header declares was read ({e})")
            } else {
                e.to_string()
            };
            IoError::malformed(path, "ply", detail)
        })
}

fn vertices(path: &Path, ply: &Ply<DefaultElement>) -> Result<Vec<[f32; 3]>, IoError> {
    let def = ply
        .header
        .elements
        .get("vertex")
        .ok_or_else(|| IoError::malformed(path, "ply", "no 'vertex' element in the header"))?;
    for axis in ["x", "y", "z"] {
        match def.properties.get(axis).map(|p| &p.data_type) {
            Some(PropertyType::Scalar(_)) => {}
            Some(PropertyType::List(..)) => {
                return Err(IoError::malformed(
                    path,
                    "ply",
                    format!("vertex property '{axis}' is a list, expected a scalar"),
                ));
            }
            None => {
                return Err(IoError::malformed(
                    path,
                    "ply",
                    format!("vertex element has no '{axis}' property"),
                ));
            }
        }
    }
    let elems = ply.payload.get("vertex").map(Vec::as_slice).unwrap_or(&[]);
    let mut out = Vec::with_capacity(elems.len());
    for (row, e) in elems.iter().enumerate() {
        let mut p = [0f32; 3];
        for (k, axis) in ["x", "y", "z"].into_iter().enumerate() {
            p[k] = e
                .get(axis)
                .and_then(Property::to_f32_lossy)
                .ok_or_else(|| {
                    IoError::malformed(path, "ply", format!("vertex {row} lacks a scalar '{axis}'"))
                })?;
        }
        out.push(p);
    }
    Ok(out)
}

pub(crate) fn read_ply_cloud(path: &Path) -> Result<Vec<[f32; 3]>, IoError> {
    let ply = parse(path)?;
    vertices(path, &ply)
}

/// Vertices and triangles (polygons fan-triangulated) of a PLY mesh.
pub(crate) fn read_ply_mesh(path: &Path) -> Result<Mesh, IoError> {
    let ply = parse(path)?;
    let vertices = vertices(path, &ply)?;
    let mut triangles = Vec::new();
    if let Some(faces) = ply.payload.get("face") {
        for (row, face) in faces.iter().enumerate() {
            let list = face
                .get("vertex_indices")
                .or_else(|| face.get("vertex_index"))
                .and_then(Property::to_u32_list)
                .ok_or_else(|| {
                    IoError::malformed(
                        path,
                        "ply",
                        format!("face {row} has no integer list 'vertex_indices'"),
                    )
                })?;
            crate::mesh::push_polygon(path, "ply", row, &list, vertices.len(), &mut triangles)?;
        }
    }
    Ok(Mesh {
        vertices,
        triangles,
    })
}

/// Binary little-endian PLY with float x, y, z and optional uchar red, green, blue.
pub fn write_ply(
    path: &Path,
    points: &[[f32; 3]],
    colors: Option<&[[u8; 3]]>,
) -> Result<(), IoError> {
    if let Some(c) = colors
        && c.len() != points.len()
    {
        return Err(IoError::invalid(
            path,
            format!("{} colours given for {} points", c.len(), points.len()),
        ));
    }
    crate::write_atomically(path, |out| {
        let mut w = std::io::BufWriter::new(out);
        write!(
            w,
            "ply\nformat binary_little_endian 1.0\ncomment written by rcp-io\nelement vertex {}\n\
             property float x\nproperty float y\nproperty float z\n",
            points.len()
        )?;
        if colors.is_some() {
            w.write_all(b"property uchar red\nproperty uchar green\nproperty uchar blue\n")?;
        }
        w.write_all(b"end_header\n")?;
        for (i, p) in points.iter().enumerate() {
            for v in p {
                w.write_all(&v.to_le_bytes())?;
            }
            if let Some(c) = colors {
                w.write_all(&c[i])?;
            }
        }
        w.flush()
    })
}

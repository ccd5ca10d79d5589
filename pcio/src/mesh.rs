//! Triangle meshes (.ply, .obj) for the simulator's object library.

use std::path::Path;

use crate::IoError;

/// Vertices and triangles (indices into `vertices`). Polygons are fan-triangulated on reading.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

/// Reads a triangle mesh by extension: `.ply` (vertex + face elements) or `.obj` (v / f lines).
pub fn read_mesh(path: &Path) -> Result<Mesh, IoError> {
    match crate::extension(path).as_str() {
        "ply" => crate::ply::read_ply_mesh(path),
        "obj" => read_obj_mesh(path),
        other => Err(IoError::UnsupportedExtension {
            path: path.to_path_buf(),
            extension: other.to_string(),
        }),
    }
}

pub(crate) fn push_polygon(
    path: &Path,
    format: &'static str,
    row: usize,
    indices: &[u32],
    vertex_count: usize,
    triangles: &mut Vec<[u32; 3]>,
) -> Result<(), IoError> {
    if let Some(&bad) = indices.iter().find(|&&i| i as usize >= vertex_count) {
        return Err(IoError::malformed(
            path,
            format,
            format!("face {row} refers to vertex {bad} but there are {vertex_count} vertices"),
        ));
    }
    for k in 1..indices.len().saturating_sub(1) {
        triangles.push([indices[0], indices[k], indices[k + 1]]);
    }
    Ok(())
}

/// Wavefront OBJ: `v x y z [w]` and `f a[/t[/n]] b c ...` (1-based, negative = relative);
/// everything else (normals, texture coordinates, groups, materials) is ignored.
pub(crate) fn read_obj_mesh(path: &Path) -> Result<Mesh, IoError> {
    let text = std::fs::read_to_string(path).map_err(|e| IoError::io(path, e))?;
    let mut mesh = Mesh::default();
    let mut face_indices = Vec::new();
    let mut face_row = 0usize;
    for (line_no, line) in text.lines().enumerate() {
        let line_no = line_no + 1;
        let mut tokens = line.split_whitespace();
        match tokens.next() {
            Some("v") => {
                let mut p = [0f32; 3];
                for (k, slot) in p.iter_mut().enumerate() {
                    let tok = tokens.next().ok_or_else(|| {
                        IoError::malformed(
                            path,
                            "obj",
                            format!("line {line_no}: vertex has {k} coordinates, expected 3"),
                        )
                    })?;
                    *slot = tok.parse().map_err(|_| {
                        IoError::malformed(
                            path,
                            "obj",
                            format!("line {line_no}: {tok:?} is not a number"),
                        )
                    })?;
                }
                mesh.vertices.push(p);
            }
            Some("f") => {
                face_indices.clear();
                for tok in tokens {
                    let first = tok.split('/').next().unwrap_or("");
                    let i: i64 = first.parse().map_err(|_| {
                        IoError::malformed(
                            path,
                            "obj",
                            format!("line {line_no}: face index {tok:?} is not an integer"),
                        )
                    })?;
                    let n = mesh.vertices.len() as i64;
                    let resolved = if i > 0 { i - 1 } else { n + i };
                    if i == 0 || resolved < 0 || resolved >= n {
                        return Err(IoError::malformed(
                            path,
                            "obj",
                            format!(
                                "line {line_no}: face index {i} is outside the {n} vertices defined so far"
                            ),
                        ));
                    }
                    face_indices.push(resolved as u32);
                }
                push_polygon(
                    path,
                    "obj",
                    face_row,
                    &face_indices,
                    mesh.vertices.len(),
                    &mut mesh.triangles,
                )?;
                face_row += 1;
            }
            _ => {}
        }
    }
    Ok(mesh)
}

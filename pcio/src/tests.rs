use std::path::Path;

use super::*;

fn tmp() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

fn cloud(n: usize) -> Vec<[f32; 3]> {
    (0..n)
        .map(|i| {
            let t = i as f32;
            [t * 0.5 - 3.0, (t * 0.37).sin() * 2.0, 1.0 + t * 0.25]
        })
        .collect()
}

/// A version-1.0 .npy file with the given dict fields and raw data bytes.
fn npy_bytes(descr: &str, fortran: bool, shape: &str, data: &[u8]) -> Vec<u8> {
    let mut dict = format!(
        "{{'descr': '{descr}', 'fortran_order': {}, 'shape': {shape}, }}",
        if fortran { "True" } else { "False" }
    );
    while (10 + dict.len() + 1) % 64 != 0 {
        dict.push(' ');
    }
    dict.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.extend_from_slice(data);
    out
}

fn write(path: &Path, bytes: &[u8]) {
    std::fs::write(path, bytes).unwrap();
}

// ---------- npy ----------

#[test]
fn npy_f32_round_trip() {
    let d = tmp();
    let p = d.path().join("c.npy");
    let pts = cloud(100);
    write_npy_f32(&p, 100, 3, &npy::flatten(&pts)).unwrap();
    assert_eq!(read_cloud(&p).unwrap(), pts);
    let (r, c, v) = read_npy_f64_matrix(&p).unwrap();
    assert_eq!((r, c), (100, 3));
    assert_eq!(v[4], f64::from(pts[1][1]));
}

#[test]
fn npy_f64_cloud_and_matrix() {
    let d = tmp();
    let p = d.path().join("c.npy");
    let data: Vec<f64> = (0..12).map(|i| i as f64 * 0.1).collect();
    write_npy_f64(&p, 4, 3, &data).unwrap();
    let pts = read_cloud(&p).unwrap();
    assert_eq!(pts.len(), 4);
    assert_eq!(pts[3], [0.9f64 as f32, 1.0f64 as f32, 1.1f64 as f32]);
    let (r, c, v) = read_npy_f64_matrix(&p).unwrap();
    assert_eq!((r, c, v), (4, 3, data));
}

#[test]
fn npy_fortran_order_and_big_endian() {
    let d = tmp();
    // Column-major 2 x 3: columns (1,4) (2,5) (3,6) -> rows [1,2,3], [4,5,6].
    let vals = [1f32, 4., 2., 5., 3., 6.];
    let bytes: Vec<u8> = vals.iter().flat_map(|v| v.to_be_bytes()).collect();
    let p = d.path().join("f.npy");
    write(&p, &npy_bytes(">f4", true, "(2, 3)", &bytes));
    assert_eq!(read_cloud(&p).unwrap(), vec![[1., 2., 3.], [4., 5., 6.]]);
}

#[test]
fn npy_empty_cloud() {
    let d = tmp();
    let p = d.path().join("e.npy");
    write_npy_f32(&p, 0, 3, &[]).unwrap();
    assert!(read_cloud(&p).unwrap().is_empty());
}

#[test]
fn npy_wrong_shape_is_named() {
    let d = tmp();
    let p = d.path().join("four.npy");
    write_npy_f32(&p, 2, 4, &[0.0; 8]).unwrap();
    let e = read_cloud(&p).unwrap_err();
    assert!(matches!(e, IoError::WrongShape { ref shape, .. } if shape == &vec![2, 4]));
    let msg = e.to_string();
    assert!(msg.contains("four.npy") && msg.contains("N x 3"), "{msg}");

    let p1 = d.path().join("flat.npy");
    write(&p1, &npy_bytes("<f4", false, "(3,)", &[0u8; 12]));
    assert!(matches!(
        read_cloud(&p1).unwrap_err(),
        IoError::WrongShape { .. }
    ));
}

#[test]
fn npy_wrong_dtype_is_named() {
    let d = tmp();
    let p = d.path().join("ints.npy");
    write(&p, &npy_bytes("<i4", false, "(1, 3)", &[0u8; 12]));
    let e = read_cloud(&p).unwrap_err();
    assert!(
        matches!(e, IoError::WrongDtype { ref dtype, .. } if dtype == "<i4"),
        "{e}"
    );
    assert!(e.to_string().contains("ints.npy"));
    let p2 = d.path().join("half.npy");
    write(&p2, &npy_bytes("<f2", false, "(1, 3)", &[0u8; 6]));
    assert!(matches!(
        read_cloud(&p2).unwrap_err(),
        IoError::WrongDtype { .. }
    ));
}

#[test]
fn npy_truncated_and_overlong() {
    let d = tmp();
    let p = d.path().join("t.npy");
    write(&p, &npy_bytes("<f4", false, "(10, 3)", &[0u8; 100]));
    let e = read_cloud(&p).unwrap_err();
    assert!(
        matches!(
            e,
            IoError::Truncated {
                expected: 120,
                found: 100,
                ..
            }
        ),
        "{e}"
    );
    write(&p, &npy_bytes("<f4", false, "(1, 3)", &[0u8; 16]));
    assert!(matches!(
        read_cloud(&p).unwrap_err(),
        IoError::Malformed { .. }
    ));
    // A header promising an absurd size must fail cleanly, not allocate.
    write(
        &p,
        &npy_bytes("<f8", false, "(4000000000000, 3)", &[0u8; 24]),
    );
    assert!(matches!(
        read_cloud(&p).unwrap_err(),
        IoError::Truncated { .. }
    ));
}

#[test]
fn npy_garbage_header() {
    let d = tmp();
    let p = d.path().join("g.npy");
    write(&p, b"this is not numpy");
    let e = read_cloud(&p).unwrap_err();
    assert!(matches!(e, IoError::Malformed { format: "npy", .. }), "{e}");
    assert!(e.to_string().contains("g.npy"));
}

#[test]
fn npy_write_checks_length() {
    let d = tmp();
    let p = d.path().join("w.npy");
    assert!(matches!(
        write_npy_f32(&p, 3, 3, &[0.0; 8]).unwrap_err(),
        IoError::InvalidArgument { .. }
    ));
    assert!(!p.exists());
}

#[test]
fn missing_file_is_io_error_naming_it() {
    let e = read_cloud(Path::new("/nonexistent/dir/cloud.npy")).unwrap_err();
    assert!(matches!(e, IoError::Io { .. }));
    assert!(e.to_string().contains("/nonexistent/dir/cloud.npy"));
}

#[test]
fn unsupported_extension() {
    let e = read_cloud(Path::new("scan.xyz")).unwrap_err();
    assert!(matches!(e, IoError::UnsupportedExtension { ref extension, .. } if extension == "xyz"));
}

#[test]
fn non_finite_passes_through_and_helper_reports_row() {
    let d = tmp();
    let p = d.path().join("nan.npy");
    write_npy_f32(
        &p,
        3,
        3,
        &[0., 0., 1., f32::NAN, 0., 1., 0., f32::INFINITY, 1.],
    )
    .unwrap();
    let pts = read_cloud(&p).unwrap();
    assert!(pts[1][0].is_nan());
    assert_eq!(first_non_finite(&pts), Some(1));
    assert!(matches!(
        check_finite(&p, &pts).unwrap_err(),
        IoError::NonFinite { row: 1, .. }
    ));
    assert!(check_finite(&p, &pts[..1]).is_ok());
}

// ---------- ply ----------

#[test]
fn ply_binary_round_trip_with_and_without_colours() {
    let d = tmp();
    let pts = cloud(50);
    let p = d.path().join("a.ply");
    write_ply(&p, &pts, None).unwrap();
    assert_eq!(read_cloud(&p).unwrap(), pts);
    let colours: Vec<[u8; 3]> = (0..50).map(|i| [i as u8, 255 - i as u8, 7]).collect();
    let p2 = d.path().join("b.ply");
    write_ply(&p2, &pts, Some(&colours)).unwrap();
    assert_eq!(read_cloud(&p2).unwrap(), pts);
    assert!(matches!(
        write_ply(&p2, &pts, Some(&colours[..3])).unwrap_err(),
        IoError::InvalidArgument { .. }
    ));
}

#[test]
fn ply_ascii_mesh_with_quad() {
    let d = tmp();
    let p = d.path().join("quad.ply");
    write(
        &p,
        b"ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n\
          property float z\nproperty uchar red\nelement face 1\nproperty list uchar int vertex_indices\n\
          end_header\n0 0 0 1\n1 0 0 2\n1 1 0 3\n0 1 0 4\n4 0 1 2 3\n",
    );
    let pts = read_cloud(&p).unwrap();
    assert_eq!(pts[2], [1., 1., 0.]);
    let m = read_mesh(&p).unwrap();
    assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
}

#[test]
fn ply_big_endian_double() {
    let d = tmp();
    let p = d.path().join("be.ply");
    let mut bytes = b"ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty double x\n\
        property double y\nproperty double z\nend_header\n"
        .to_vec();
    for v in [1.5f64, -2.0, 3.25, 4.0, 5.0, 6.0] {
        bytes.extend_from_slice(&v.to_be_bytes());
    }
    write(&p, &bytes);
    assert_eq!(
        read_cloud(&p).unwrap(),
        vec![[1.5, -2.0, 3.25], [4.0, 5.0, 6.0]]
    );
}

#[test]
fn ply_truncated_and_missing_axis() {
    let d = tmp();
    let p = d.path().join("t.ply");
    write_ply(&p, &cloud(20), None).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    write(&p, &bytes[..bytes.len() - 5]);
    let e = read_cloud(&p).unwrap_err();
    assert!(matches!(e, IoError::Malformed { format: "ply", .. }), "{e}");
    assert!(e.to_string().contains("t.ply"));

    let p2 = d.path().join("noz.ply");
    write(
        &p2,
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n",
    );
    let e = read_cloud(&p2).unwrap_err();
    assert!(e.to_string().contains("'z'"), "{e}");
}

#[test]
fn ply_face_index_out_of_range() {
    let d = tmp();
    let p = d.path().join("bad.ply");
    write(
        &p,
        b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
          property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n\
          0 0 0\n1 0 0\n0 1 0\n3 0 1 9\n",
    );
    assert!(read_cloud(&p).is_ok());
    let e = read_mesh(&p).unwrap_err();
    assert!(e.to_string().contains("vertex 9"), "{e}");
}

// ---------- pcd ----------

const PCD_HEAD: &str = "# .PCD v0.7\nVERSION 0.7\nFIELDS intensity x y z\nSIZE 4 4 4 8\nTYPE F F F F\n\
COUNT 1 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\n";

#[test]
fn pcd_ascii_fields_found_by_name() {
    let d = tmp();
    let p = d.path().join("a.pcd");
    let text = format!("{PCD_HEAD}DATA ascii\n9 1 2 3\n9 4 5 6\n9 -1 -2 -3.5\n");
    write(&p, text.as_bytes());
    assert_eq!(
        read_cloud(&p).unwrap(),
        vec![[1., 2., 3.], [4., 5., 6.], [-1., -2., -3.5]]
    );
}

fn pcd_binary_body() -> Vec<u8> {
    let mut body = Vec::new();
    for i in 0..3 {
        body.extend_from_slice(&7f32.to_le_bytes());
        body.extend_from_slice(&(i as f32).to_le_bytes());
        body.extend_from_slice(&(i as f32 * 2.0).to_le_bytes());
        body.extend_from_slice(&(i as f64 * 3.0).to_le_bytes());
    }
    body
}

#[test]
fn pcd_binary_and_truncated() {
    let d = tmp();
    let p = d.path().join("b.pcd");
    let mut bytes = format!("{PCD_HEAD}DATA binary\n").into_bytes();
    bytes.extend(pcd_binary_body());
    write(&p, &bytes);
    assert_eq!(
        read_cloud(&p).unwrap(),
        vec![[0., 0., 0.], [1., 2., 3.], [2., 4., 6.]]
    );
    write(&p, &bytes[..bytes.len() - 3]);
    let e = read_cloud(&p).unwrap_err();
    assert!(
        matches!(
            e,
            IoError::Truncated {
                expected: 60,
                found: 57,
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn pcd_binary_compressed_written_by_pcd_rs() {
    use pcd_rs::{DataKind, DynRecord, DynWriter, Field, Schema, ValueKind, WriterInit};
    let d = tmp();
    let p = d.path().join("c.pcd");
    let pts = cloud(40);
    let mut w: DynWriter<_> = WriterInit {
        width: pts.len() as u64,
        height: 1,
        viewpoint: Default::default(),
        data_kind: DataKind::BinaryCompressed,
        schema: Some(Schema::from_iter([
            ("x", ValueKind::F32, 1),
            ("y", ValueKind::F32, 1),
            ("z", ValueKind::F32, 1),
        ])),
        version: None,
    }
    .create(&p)
    .unwrap();
    for q in &pts {
        w.push(&DynRecord(vec![
            Field::F32(vec![q[0]]),
            Field::F32(vec![q[1]]),
            Field::F32(vec![q[2]]),
        ]))
        .unwrap();
    }
    w.finish().unwrap();
    assert_eq!(read_cloud(&p).unwrap(), pts);

    // Lie about the uncompressed size: must be an error, not a panic.
    let mut bytes = std::fs::read(&p).unwrap();
    let pos = bytes
        .windows(23)
        .position(|w| w == b"DATA binary_compressed\n")
        .unwrap()
        + 23;
    bytes[pos + 4..pos + 8].copy_from_slice(&8u32.to_le_bytes());
    write(&p, &bytes);
    let e = read_cloud(&p).unwrap_err();
    assert!(matches!(e, IoError::Malformed { format: "pcd", .. }), "{e}");
}

#[test]
fn pcd_missing_field_and_bad_header() {
    let d = tmp();
    let p = d.path().join("m.pcd");
    let text = "VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 1\nHEIGHT 1\n\
VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\nDATA ascii\n1 2\n";
    write(&p, text.as_bytes());
    let e = read_cloud(&p).unwrap_err();
    assert!(e.to_string().contains("'z'"), "{e}");
    write(&p, b"garbage\n");
    let e = read_cloud(&p).unwrap_err();
    assert!(matches!(e, IoError::Malformed { format: "pcd", .. }), "{e}");
    // Fewer ascii lines than POINTS.
    let short = format!("{PCD_HEAD}DATA ascii\n9 1 2 3\n");
    write(&p, short.as_bytes());
    assert!(matches!(
        read_cloud(&p).unwrap_err(),
        IoError::Malformed { .. }
    ));
}

// ---------- kitti / obj ----------

#[test]
fn kitti_round_trip_and_truncated() {
    let d = tmp();
    let p = d.path().join("000000.bin");
    let pts = cloud(33);
    write_kitti_bin(&p, &pts).unwrap();
    assert_eq!(std::fs::metadata(&p).unwrap().len(), 33 * 16);
    assert_eq!(read_cloud(&p).unwrap(), pts);
    let bytes = std::fs::read(&p).unwrap();
    write(&p, &bytes[..bytes.len() - 4]);
    let e = read_cloud(&p).unwrap_err();
    assert!(
        matches!(
            e,
            IoError::Truncated {
                expected: 528,
                found: 524,
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn obj_mesh_with_quads_and_relative_indices() {
    let d = tmp();
    let p = d.path().join("m.obj");
    write(
        &p,
        b"# cube face\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1 4//1\nf -4 -3 -2\n",
    );
    let m = read_mesh(&p).unwrap();
    assert_eq!(m.vertices.len(), 4);
    assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3], [0, 1, 2]]);
    assert_eq!(read_cloud(&p).unwrap().len(), 4);
    write(&p, b"v 0 0 0\nf 1 2 3\n");
    let e = read_mesh(&p).unwrap_err();
    assert!(e.to_string().contains("line 2"), "{e}");
    write(&p, b"v 0 zero 0\n");
    assert!(read_mesh(&p).unwrap_err().to_string().contains("\"zero\""));
}

// ---------- folders ----------

#[test]
fn flow_sample_round_trip_and_mismatch() {
    let d = tmp();
    let dir = d.path().join("000001");
    let pc1 = cloud(64);
    let pc2: Vec<[f32; 3]> = pc1.iter().map(|p| [p[0] + 0.1, p[1], p[2] - 0.2]).collect();
    let s = FlowSample { pc1, pc2 };
    write_flow_sample(&dir, &s).unwrap();
    let back = read_flow_sample(&dir).unwrap();
    assert_eq!(back, s);
    let f = back.flow();
    assert!((f[5][0] - 0.1).abs() < 1e-6 && (f[5][2] + 0.2).abs() < 1e-6);

    write_npy_f32(&dir.join("pc2.npy"), 2, 3, &[0.0; 6]).unwrap();
    let e = read_flow_sample(&dir).unwrap_err();
    assert!(matches!(
        e,
        IoError::RowMismatch {
            pc1_rows: 64,
            pc2_rows: 2,
            ..
        }
    ));
    assert!(e.to_string().contains("000001"));
    assert!(
        write_flow_sample(
            &dir,
            &FlowSample {
                pc1: cloud(2),
                pc2: cloud(3)
            }
        )
        .is_err()
    );

    std::fs::remove_file(dir.join("pc2.npy")).unwrap();
    let e = read_flow_sample(&dir).unwrap_err();
    assert!(e.to_string().contains("pc2.npy"), "{e}");
}

#[test]
fn list_sample_dirs_sorted_and_filtered() {
    let d = tmp();
    let s = FlowSample {
        pc1: cloud(3),
        pc2: cloud(3),
    };
    for name in ["000002", "000000", "000001"] {
        write_flow_sample(&d.path().join(name), &s).unwrap();
    }
    std::fs::create_dir(d.path().join("notes")).unwrap();
    write(&d.path().join("README"), b"x");
    let p = PosePair {
        src: cloud(3),
        tgt: cloud(4),
        transform: None,
    };
    write_pose_pair(&d.path().join("pair"), &p).unwrap();
    let names: Vec<String> = list_sample_dirs(d.path())
        .unwrap()
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["000000", "000001", "000002", "pair"]);
    // A sample folder named directly lists itself.
    let one = d.path().join("000001");
    assert_eq!(list_sample_dirs(&one).unwrap(), vec![one.clone()]);
    assert!(list_sample_dirs(&d.path().join("missing")).is_err());
}

#[test]
fn pose_pair_round_trip_and_transform_checks() {
    let d = tmp();
    let dir = d.path().join("p");
    let m = [
        [0.0, -1.0, 0.0, 0.25],
        [1.0, 0.0, 0.0, -0.5],
        [0.0, 0.0, 1.0, 0.125],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let p = PosePair {
        src: cloud(10),
        tgt: cloud(7),
        transform: Some(m),
    };
    write_pose_pair(&dir, &p).unwrap();
    assert_eq!(read_pose_pair(&dir).unwrap(), p);

    // Writing a pair without a transform removes a stale one.
    let q = PosePair {
        transform: None,
        ..p.clone()
    };
    write_pose_pair(&dir, &q).unwrap();
    assert_eq!(read_pose_pair(&dir).unwrap().transform, None);

    // float32 transforms are accepted.
    let flat: Vec<f32> = m.iter().flat_map(|r| r.iter().map(|&v| v as f32)).collect();
    write_npy_f32(&dir.join("transform.npy"), 4, 4, &flat).unwrap();
    assert_eq!(read_pose_pair(&dir).unwrap().transform, Some(m));

    write_npy_f64(&dir.join("transform.npy"), 3, 4, &[0.0; 12]).unwrap();
    let e = read_pose_pair(&dir).unwrap_err();
    assert!(matches!(e, IoError::WrongShape { .. }) && e.to_string().contains("transform.npy"));

    let mut bad = m;
    bad[3][0] = 0.5;
    let flat: Vec<f64> = bad.iter().flat_map(|r| r.iter().copied()).collect();
    write_npy_f64(&dir.join("transform.npy"), 4, 4, &flat).unwrap();
    assert!(
        read_pose_pair(&dir)
            .unwrap_err()
            .to_string()
            .contains("last row")
    );
}

#[test]
fn writes_leave_no_partial_files() {
    let d = tmp();
    write_flow_sample(
        &d.path().join("s"),
        &FlowSample {
            pc1: cloud(5),
            pc2: cloud(5),
        },
    )
    .unwrap();
    let mut names: Vec<String> = std::fs::read_dir(d.path().join("s"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, ["pc1.npy", "pc2.npy"]);
}

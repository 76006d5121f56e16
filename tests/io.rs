//! OBJ and PLY: round trips, hand-written snippets, malformed input (typed errors, no panic),
//! a mutation-fuzz loop and atomic output.

use floe::io::*;
use floe::math::Vec3;
use std::path::PathBuf;

fn tmp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("floe_io_{tag}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Deterministic xorshift, so failures reproduce.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn f(&mut self) -> f32 {
        (self.next() % 2_000_001) as f32 / 1000.0 - 1000.0 + 1.0 / 3.0
    }
    fn v(&mut self) -> Vec3 {
        Vec3::new(self.f(), self.f(), self.f())
    }
}

fn mesh(normals: bool) -> TriMesh {
    let mut r = Rng(7);
    let positions: Vec<Vec3> = (0..50).map(|_| r.v()).collect();
    let triangles = (0..80)
        .map(|_| [0, 1, 2].map(|_| (r.next() % 50) as u32))
        .collect();
    TriMesh {
        normals: normals.then(|| (0..50).map(|_| r.v().normalize()).collect()),
        positions,
        triangles,
    }
}

fn particles() -> Particles {
    let mut r = Rng(11);
    let n = 200;
    Particles {
        positions: (0..n).map(|_| r.v()).collect(),
        scalars: vec![
            ("density".into(), (0..n).map(|_| r.f()).collect()),
            ("age".into(), (0..n).map(|_| r.f()).collect()),
        ],
        vectors: vec![
            ("v".into(), (0..n).map(|_| r.v()).collect()),
            ("w".into(), (0..n).map(|_| r.v()).collect()),
        ],
    }
}

#[test]
fn obj_round_trip_with_and_without_normals() {
    let d = tmp_dir("obj_rt");
    for normals in [false, true] {
        let m = mesh(normals);
        let p = d.join(format!("m{normals}.obj"));
        write_obj(&p, &m).unwrap();
        let back = read_obj(&p).unwrap();
        assert_eq!(back.triangles, m.triangles);
        assert_eq!(back.normals.is_some(), normals);
        // Shortest round-trip printing: the values come back exactly.
        assert_eq!(back, m);
    }
    let text = String::from_utf8(obj_to_bytes(&mesh(true)).unwrap()).unwrap();
    assert!(
        text.contains("\nvn ") && text.contains("//"),
        "{}",
        &text[..200]
    );
}

#[test]
fn ply_mesh_round_trip_exact() {
    let d = tmp_dir("ply_rt");
    for normals in [false, true] {
        let m = mesh(normals);
        let p = d.join(format!("m{normals}.ply"));
        write_ply_mesh(&p, &m).unwrap();
        assert_eq!(read_ply_mesh(&p).unwrap(), m);
        let bytes = std::fs::read(&p).unwrap();
        let header = String::from_utf8_lossy(&bytes[..260]).to_string();
        assert!(header.contains("format binary_little_endian 1.0"));
        assert!(header.contains("property list uchar int vertex_indices"));
        assert_eq!(header.contains("property float nx"), normals);
    }
}

#[test]
fn ply_particles_round_trip_exact() {
    let d = tmp_dir("ply_particles");
    let ps = particles();
    let p = d.join("p.ply");
    write_ply_particles(&p, &ps).unwrap();
    assert_eq!(read_ply_particles(&p).unwrap(), ps);
    let bytes = std::fs::read(&p).unwrap();
    let text = String::from_utf8_lossy(&bytes[..400]).to_string();
    for name in ["density", "age", "v_x", "v_y", "v_z", "w_z"] {
        assert!(text.contains(&format!("property float {name}\n")), "{name}");
    }
    // Header + 4 bytes x (3 + 2 + 6) per particle, no padding.
    let header_len = text.find("end_header\n").unwrap() + "end_header\n".len();
    assert_eq!(bytes.len(), header_len + 200 * 4 * 11);
    // No attributes, no particles.
    let empty = Particles::default();
    assert_eq!(
        parse_ply_particles(&ply_particles_to_bytes(&empty).unwrap(), "e").unwrap(),
        empty
    );
}

#[test]
fn writers_reject_inconsistent_input() {
    let mut m = mesh(true);
    m.triangles.push([0, 1, 50]);
    let e = ply_mesh_to_bytes(&m).unwrap_err();
    assert!(e.contains("vertex 50"), "{e}");
    let mut m = mesh(true);
    m.normals.as_mut().unwrap().pop();
    assert!(obj_to_bytes(&m).unwrap_err().contains("49 normals for 50"));
    let mut ps = particles();
    ps.scalars[0].1.pop();
    assert!(ply_particles_to_bytes(&ps).unwrap_err().contains("density"));
    let mut ps = particles();
    ps.scalars
        .push(("v_x".into(), ps.positions.iter().map(|p| p.x).collect()));
    assert!(ply_particles_to_bytes(&ps)
        .unwrap_err()
        .contains("v_x used twice"));
    let mut ps = particles();
    ps.scalars[0].0 = "has space".into();
    assert!(ply_particles_to_bytes(&ps).is_err());
    let d = tmp_dir("reject");
    let err = write_ply_mesh(&d.join("bad.ply"), &{
        let mut m = mesh(false);
        m.triangles[3] = [0, 0, 99];
        m
    })
    .unwrap_err();
    assert!(matches!(err, IoError::Content { .. }) && err.to_string().contains("bad.ply"));
    assert!(!d.join("bad.ply").exists());
}

#[test]
fn obj_snippet_all_face_forms_negative_indices_polygons() {
    let src = "# a comment\nmtllib x.mtl\no thing\ng group\ns 1\nusemtl red\n\
        v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0 # trailing comment\nvt 0 0\nvt 1 0\nvt 1 1\n\
        f 1 2 3\nf 1/1 2/2 3/3\nf -4 -3 -2\nf 1/1/ 2 3\nf 1 2 3 4\n";
    let m = parse_obj(src.replace("1/1/ ", "1/1 ").as_bytes(), "s.obj").unwrap();
    assert_eq!(m.positions.len(), 4);
    assert_eq!(m.positions[2], Vec3::new(1.0, 1.0, 0.0));
    assert!(m.normals.is_none());
    assert_eq!(
        m.triangles,
        vec![
            [0, 1, 2],
            [0, 1, 2],
            [0, 1, 2],
            [0, 1, 2],
            [0, 1, 2],
            [0, 2, 3]
        ]
    );
    // With normals: a//c and a/b/c, a normal index differing from the vertex index splits
    // vertices.
    let src =
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nvn 0 0 -1\nf 1//1 2//1 3//1\nf 1/1/2 3//2 2//-1\n";
    let m = parse_obj(src.as_bytes(), "n.obj").unwrap();
    let n = m.normals.as_ref().unwrap();
    assert_eq!(m.positions.len(), 6);
    assert_eq!(m.triangles, vec![[0, 1, 2], [3, 4, 5]]);
    assert_eq!(n[0], Vec3::Z);
    assert_eq!(n[3], -Vec3::Z);
    assert_eq!(m.positions[4], Vec3::new(0.0, 1.0, 0.0));
    assert_eq!(n[5], -Vec3::Z);
    // CRLF line ends.
    let m = parse_obj(b"v 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nf 1 2 3\r\n", "crlf.obj").unwrap();
    assert_eq!(m.triangles, vec![[0, 1, 2]]);
}

#[test]
fn ply_ascii_and_big_endian_snippets_any_property_order() {
    let ascii = "ply\nformat ascii 1.0\ncomment hi\nelement vertex 4\n\
        property float z\nproperty uchar red\nproperty float x\nproperty list uchar int junk\nproperty double y\n\
        element face 2\nproperty uchar flags\nproperty list uchar uint vertex_indices\n\
        element edge 1\nproperty int a\nproperty int b\nend_header\n\
        0 255 0 2 7 7 0\n0 1 1 0 0\n\n0 2 1 1 1 1\n0 3 0 0 1\n\
        9 3 0 1 2\n1 4 0 1 2 3\n0 1\n";
    let m = parse_ply_mesh(ascii.as_bytes(), "a.ply").unwrap();
    assert_eq!(
        m.positions,
        vec![Vec3::ZERO, Vec3::X, Vec3::new(1.0, 1.0, 0.0), Vec3::Y]
    );
    assert_eq!(m.triangles, vec![[0, 1, 2], [0, 1, 2], [0, 2, 3]]);
    assert!(m.normals.is_none());

    // Big endian, with normals and a double and a short property mixed in.
    let mut b = b"ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty short id\nproperty float x\nproperty float y\nproperty float z\nproperty float nz\nproperty float nx\nproperty double ny\nelement face 1\nproperty list uchar int vertex_index\nend_header\n".to_vec();
    for (i, p) in [Vec3::ZERO, Vec3::X, Vec3::Y].iter().enumerate() {
        b.extend_from_slice(&(i as i16).to_be_bytes());
        for c in [p.x, p.y, p.z, 1.0, 0.5] {
            b.extend_from_slice(&c.to_be_bytes());
        }
        b.extend_from_slice(&0.25f64.to_be_bytes());
    }
    b.push(3);
    for i in [2i32, 1, 0] {
        b.extend_from_slice(&i.to_be_bytes());
    }
    let m = parse_ply_mesh(&b, "be.ply").unwrap();
    assert_eq!(m.positions, vec![Vec3::ZERO, Vec3::X, Vec3::Y]);
    assert_eq!(m.normals.unwrap(), vec![Vec3::new(0.5, 0.25, 1.0); 3]);
    assert_eq!(m.triangles, vec![[2, 1, 0]]);

    // Ascii particles: a scalar and a vector with components out of order.
    let p = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float v_y\nproperty float x\nproperty float y\nproperty float z\nproperty float v_x\nproperty float age\nproperty float v_z\nproperty float q_x\nend_header\n1 2 3 4 5 6 7 8\n-1 -2 -3 -4 -5 -6 -7 -8\n";
    let ps = parse_ply_particles(p.as_bytes(), "p.ply").unwrap();
    assert_eq!(
        ps.positions,
        vec![Vec3::new(2.0, 3.0, 4.0), Vec3::new(-2.0, -3.0, -4.0)]
    );
    assert_eq!(
        ps.vectors,
        vec![(
            "v".to_string(),
            vec![Vec3::new(5.0, 1.0, 7.0), Vec3::new(-5.0, -1.0, -7.0)]
        )]
    );
    assert_eq!(
        ps.scalars,
        vec![
            ("age".to_string(), vec![6.0, -6.0]),
            ("q_x".to_string(), vec![8.0, -8.0])
        ]
    );
}

fn err_of<T: std::fmt::Debug>(r: Result<T, IoError>) -> String {
    r.unwrap_err().to_string()
}

#[test]
fn malformed_obj_gives_line_and_expectation() {
    let cases: &[(&str, &[&str])] = &[
        (
            "v 0 0 0\nv 1 0 zero\n",
            &["m.obj:2", "expected a number", "\"zero\""],
        ),
        ("v 0 0\n", &["m.obj:1", "needs 3 coordinates, found 2"]),
        (
            "v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 4\n",
            &["m.obj:4", "vertex index 4 out of range", "1..=3"],
        ),
        (
            "v 0 0 0\nv 0 0 0\nv 0 0 0\nf -1 -2 -4\n",
            &["m.obj:4", "index -4 out of range"],
        ),
        (
            "v 0 0 0\nv 0 0 0\nv 0 0 0\nf 0 1 2\n",
            &["m.obj:4", "index 0 out of range"],
        ),
        (
            "v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2\n",
            &["m.obj:4", "at least 3 corners, found 2"],
        ),
        (
            "v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1//1 2//1 3//1\n",
            &["m.obj:4", "normal index 1 out of range"],
        ),
        (
            "v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 x\n",
            &["m.obj:4", "\"x\" is not an integer"],
        ),
        (
            "v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1/a 2 3\n",
            &["texture index \"a\""],
        ),
        (
            "v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1/1/1/1 2 3\n",
            &["expected v, v/t, v//n or v/t/n"],
        ),
        ("v 0 0 0\nf 1 2 3\n", &["m.obj:2", "index 2 out of range"]),
        ("v 0 0 \u{1}\n", &["m.obj:1"]),
    ];
    for (src, want) in cases {
        let e = err_of(parse_obj(src.as_bytes(), "m.obj"));
        for w in *want {
            assert!(e.contains(w), "{src:?}: {e:?} lacks {w:?}");
        }
    }
    let e = parse_obj(b"v 0 0 0\n\xff\xfe\n", "m.obj").unwrap_err();
    assert!(matches!(e, IoError::Line { line: 2, .. }), "{e}");
    let e = read_obj(std::path::Path::new("/nonexistent/floe.obj")).unwrap_err();
    assert!(matches!(e, IoError::Os { .. }) && e.to_string().contains("/nonexistent/floe.obj"));
}

#[test]
fn malformed_ply_gives_clear_errors() {
    let good = ply_mesh_to_bytes(&mesh(true)).unwrap();
    // Truncated binary body: names element, row and property.
    let e = parse_ply_mesh(&good[..good.len() - 3], "t.ply").unwrap_err();
    assert!(
        matches!(&e, IoError::Binary { element, property, .. } if element == "face" && property == "vertex_indices"),
        "{e}"
    );
    assert!(
        e.to_string().contains("file ends, expected 4 more bytes"),
        "{e}"
    );
    let hl = String::from_utf8_lossy(&good).find("end_header\n").unwrap() + 11;
    let e = err_of(parse_ply_mesh(&good[..hl + 24 * 10 + 5], "t.ply"));
    assert!(e.contains("element vertex, row 10, property y"), "{e}");

    let head = |s: &str| format!("ply\nformat ascii 1.0\n{s}end_header\n");
    let v3 = "element vertex 3\nproperty float x\nproperty float y\nproperty float z\n";
    let face = "element face 1\nproperty list uchar int vertex_indices\n";
    let tri = "0 0 0\n1 0 0\n0 1 0\n";
    let cases: Vec<(String, Vec<&str>)> = vec![
        ("plyx\n".into(), vec!["b.ply:1", "expected `ply`"]),
        (
            "ply\nformat ascii 2.0\nend_header\n".into(),
            vec!["b.ply:2", "expected `format"],
        ),
        (
            "ply\nelement vertex 0\nend_header\n".into(),
            vec!["no `format` line"],
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex 3\n".into(),
            vec!["b.ply:4", "file ends inside the header"],
        ),
        (head("element vertex -1\n"), vec!["b.ply:3", "count \"-1\""]),
        (
            head("element vertex 1\nproperty half x\n"),
            vec!["b.ply:4", "unknown property type \"half\""],
        ),
        (
            head("property float x\n"),
            vec!["b.ply:3", "before any `element`"],
        ),
        (
            head("element vertex 1\nproperty float x\nproperty float x\n"),
            vec!["declared twice"],
        ),
        (head("bogus\n"), vec!["unknown header keyword"]),
        (
            head("element vertex 1\nproperty list float int v\n"),
            vec!["must be an integer type"],
        ),
        (
            head("element vertex 1\nproperty float x\nproperty float y\n") + "0 0\n",
            vec!["no property z"],
        ),
        (
            head(&format!("{v3}{face}")) + tri + "3 0 1 3\n",
            vec!["row 0", "vertex index 3 out of range, expected 0..3"],
        ),
        (
            head(&format!("{v3}{face}")) + tri + "3 0 1 -1\n",
            vec!["vertex index -1 out of range"],
        ),
        (
            head(&format!("{v3}{face}")) + tri + "2 0 1\n",
            vec!["at least 3 vertices, found 2"],
        ),
        (
            head(&format!("{v3}{face}")) + tri + "3 0 1.5 2\n",
            vec!["b.ply:13", "expected an integer"],
        ),
        (
            head(&format!("{v3}{face}")) + "0 0 0\n1 zero 0\n",
            vec![
                "b.ply:11",
                "element vertex, row 1",
                "property y: expected a number, found \"zero\"",
            ],
        ),
        (
            head(&format!("{v3}{face}")) + tri + "3 0 1\n",
            vec!["b.ply:13", "line ends"],
        ),
        (
            head(&format!("{v3}{face}")) + tri,
            vec!["file ends at element face, row 0"],
        ),
        (head(v3) + "0 0 0 9\n", vec!["extra value \"9\""]),
        (
            head("element face 0\nproperty list uchar int vertex_indices\n"),
            vec!["no element vertex"],
        ),
    ];
    for (src, want) in &cases {
        let e = err_of(parse_ply_mesh(src.as_bytes(), "b.ply"));
        for w in want {
            assert!(e.contains(w), "{src:?}: {e:?} lacks {w:?}");
        }
    }
    // A header claiming far more rows than the body holds: an error, no huge allocation.
    let e = err_of(parse_ply_particles(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 18446744073709551615\nproperty float x\nproperty float y\nproperty float z\nend_header\n\0\0\0\0",
        "big.ply",
    ));
    assert!(e.contains("row 0, property y"), "{e}");
}

#[test]
fn mutation_fuzz_never_panics() {
    let ps = particles();
    let mut small = ps.clone();
    small.positions.truncate(5);
    for (_, v) in &mut small.scalars {
        v.truncate(5);
    }
    for (_, v) in &mut small.vectors {
        v.truncate(5);
    }
    let mut m = mesh(true);
    m.positions.truncate(8);
    m.normals.as_mut().unwrap().truncate(8);
    m.triangles = vec![[0, 1, 2], [3, 4, 5], [5, 6, 7]];
    let ascii = b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n".to_vec();
    let inputs: Vec<Vec<u8>> = vec![
        ply_mesh_to_bytes(&m).unwrap(),
        ply_particles_to_bytes(&small).unwrap(),
        obj_to_bytes(&m).unwrap(),
        ascii,
        b"v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1/1/1 2//1 -1/2/-1 3\n".to_vec(),
    ];
    let mut r = Rng(0x9e37_79b9_7f4a_7c15);
    let mut errors = 0;
    for round in 0..4000 {
        let base = &inputs[round % inputs.len()];
        let mut b = base.clone();
        match r.next() % 3 {
            0 => b.truncate((r.next() as usize) % (b.len() + 1)),
            1 => {
                for _ in 0..1 + r.next() % 4 {
                    let i = (r.next() as usize) % b.len();
                    b[i] ^= 1 << (r.next() % 8);
                }
            }
            _ => {
                let i = (r.next() as usize) % b.len();
                b[i] = b"0123456789 -/\n.e"[(r.next() % 16) as usize];
            }
        }
        let results = [
            parse_obj(&b, "f.obj").map(|m| m.validate()).is_err(),
            parse_ply_mesh(&b, "f.ply").map(|m| m.validate()).is_err(),
            parse_ply_particles(&b, "f.ply")
                .map(|p| p.validate())
                .is_err(),
        ];
        // Whatever parses must be internally consistent (indices in range).
        if let Ok(m) = parse_ply_mesh(&b, "f.ply") {
            m.validate().unwrap();
        }
        if let Ok(m) = parse_obj(&b, "f.obj") {
            m.validate().unwrap();
        }
        errors += results.iter().filter(|&&e| e).count();
    }
    // The loop exercised the error paths, not only the happy path.
    assert!(errors > 4000, "{errors}");
}

#[test]
fn atomic_write_leaves_no_temporary_and_replaces() {
    let d = tmp_dir("atomic");
    let p = d.join("frame.0001.ply");
    write_ply_particles(&p, &particles()).unwrap();
    write_ply_mesh(&p, &mesh(false)).unwrap();
    assert_eq!(read_ply_mesh(&p).unwrap(), mesh(false));
    write_obj(&d.join("sub/m.obj"), &mesh(true)).unwrap();
    let names: Vec<_> = std::fs::read_dir(&d)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    let mut names = names;
    names.sort();
    assert_eq!(names, vec!["frame.0001.ply", "sub"]);
    assert_eq!(std::fs::read_dir(d.join("sub")).unwrap().count(), 1);
    let _ = std::fs::remove_dir_all(&d);
}

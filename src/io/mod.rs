//! File formats: atomic file output, PNG preview images (slices of the tree, [`preview`]), a plain triangle mesh type for I/O ([`TriMesh`]), a
//! particle cloud with named attributes ([`Particles`]), and OBJ and PLY writers and readers.
//! Readers never panic on malformed or truncated input: every problem is an [`IoError`] naming
//! the file, the line (OBJ, ascii PLY) or element/row/property (binary PLY), and what was
//! expected. Face indices are checked against the vertex count.
//!
//! [`TriMesh`] lives here until a `mesh` module owns a mesh type.
//!
//! ```
//! use floe::io::{obj_to_bytes, parse_obj, TriMesh};
//! use floe::math::Vec3;
//! let mesh = TriMesh {
//!     positions: vec![Vec3::ZERO, Vec3::X, Vec3::Y],
//!     normals: None,
//!     triangles: vec![[0, 1, 2]],
//! };
//! let text = obj_to_bytes(&mesh).unwrap();
//! assert_eq!(parse_obj(&text, "mem.obj").unwrap(), mesh);
//! let err = parse_obj(b"v 0 0 0\nf 1 2 3\n", "bad.obj").unwrap_err();
//! assert!(err.to_string().contains("bad.obj:2"));
//! ```

mod obj;
mod ply;
mod png;
pub mod preview;

use std::fmt;
use std::io::Write;
use std::path::Path;

use crate::math::Vec3;

pub use self::obj::{obj_to_bytes, parse_obj, read_obj, write_obj};
pub use self::ply::{
    parse_ply_mesh, parse_ply_particles, ply_mesh_to_bytes, ply_particles_to_bytes, read_ply_mesh,
    read_ply_particles, write_ply_mesh, write_ply_particles,
};
pub use self::png::{png_to_bytes, write_png, RgbImage};

/// A triangle mesh as stored in files: positions, optional per-vertex normals (same length as
/// `positions`), and triangles as vertex indices.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    pub positions: Vec<Vec3>,
    pub normals: Option<Vec<Vec3>>,
    pub triangles: Vec<[u32; 3]>,
}

impl TriMesh {
    /// A sphere of `radius` around the origin: the icosahedron subdivided `subdivisions` times
    /// (20·4^subdivisions outward triangles, vertices on the sphere), for tests, benchmarks
    /// and scenes that need a round mesh.
    pub fn icosphere(radius: f32, subdivisions: u32) -> TriMesh {
        let (r, levels) = (radius, subdivisions);
        let g = (1.0 + 5f32.sqrt()) / 2.0;
        let mut p: Vec<Vec3> = [
            [-1.0, g, 0.0],
            [1.0, g, 0.0],
            [-1.0, -g, 0.0],
            [1.0, -g, 0.0],
            [0.0, -1.0, g],
            [0.0, 1.0, g],
            [0.0, -1.0, -g],
            [0.0, 1.0, -g],
            [g, 0.0, -1.0],
            [g, 0.0, 1.0],
            [-g, 0.0, -1.0],
            [-g, 0.0, 1.0],
        ]
        .iter()
        .map(|v| Vec3::from_array(*v).normalize())
        .collect();
        let mut t: Vec<[u32; 3]> = vec![
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ];
        for _ in 0..levels {
            let mut mid: std::collections::HashMap<(u32, u32), u32> =
                std::collections::HashMap::new();
            let mut next = Vec::with_capacity(t.len() * 4);
            for &[a, b, c] in &t {
                let mut m = |i: u32, j: u32| {
                    *mid.entry((i.min(j), i.max(j))).or_insert_with(|| {
                        p.push(((p[i as usize] + p[j as usize]) * 0.5).normalize());
                        (p.len() - 1) as u32
                    })
                };
                let (ab, bc, ca) = (m(a, b), m(b, c), m(c, a));
                next.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
            }
            t = next;
        }
        for v in &mut p {
            *v *= r;
        }
        TriMesh {
            positions: p,
            normals: None,
            triangles: t,
        }
    }

    /// Checks that the normals (if any) match the vertex count and every index is in range.
    pub fn validate(&self) -> Result<(), String> {
        let n = self.positions.len();
        if n > u32::MAX as usize {
            return Err(format!("{n} vertices do not fit 32-bit indices"));
        }
        if let Some(nr) = &self.normals {
            if nr.len() != n {
                return Err(format!("{} normals for {n} vertices", nr.len()));
            }
        }
        for (t, tri) in self.triangles.iter().enumerate() {
            if let Some(&i) = tri.iter().find(|&&i| i as usize >= n) {
                return Err(format!(
                    "triangle {t} uses vertex {i}, expected an index below {n}"
                ));
            }
        }
        Ok(())
    }
}

/// Particles with named per-particle attributes: f32 scalars and Vec3 vectors, each as long as
/// `positions`. In PLY a scalar `s` is `property float s`, a vector `v` is `v_x v_y v_z`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Particles {
    pub positions: Vec<Vec3>,
    pub scalars: Vec<(String, Vec<f32>)>,
    pub vectors: Vec<(String, Vec<Vec3>)>,
}

impl Particles {
    /// Checks attribute lengths and names (non-empty, no white space, no duplicates after
    /// expanding vectors to `_x _y _z`, none of `x y z`).
    pub fn validate(&self) -> Result<(), String> {
        let n = self.positions.len();
        let mut names: Vec<String> = vec!["x".into(), "y".into(), "z".into()];
        let bad_name =
            |s: &str| s.is_empty() || s.chars().any(|c| c.is_whitespace() || c.is_control());
        for (name, v) in &self.scalars {
            if bad_name(name) {
                return Err(format!(
                    "scalar attribute name {name:?}: expected a non-empty name without white space"
                ));
            }
            if v.len() != n {
                return Err(format!(
                    "scalar attribute {name}: {} values for {n} particles",
                    v.len()
                ));
            }
            names.push(name.clone());
        }
        for (name, v) in &self.vectors {
            if bad_name(name) {
                return Err(format!(
                    "vector attribute name {name:?}: expected a non-empty name without white space"
                ));
            }
            if v.len() != n {
                return Err(format!(
                    "vector attribute {name}: {} values for {n} particles",
                    v.len()
                ));
            }
            for c in ["x", "y", "z"] {
                names.push(format!("{name}_{c}"));
            }
        }
        let mut sorted = names.clone();
        sorted.sort();
        if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
            return Err(format!("property name {} used twice", w[0]));
        }
        Ok(())
    }
}

/// What went wrong reading or writing a file.
#[derive(Debug)]
pub enum IoError {
    /// The operating system refused (open, read, write, rename).
    Os { file: String, error: std::io::Error },
    /// A text line (OBJ, PLY header or ascii PLY body) is not what was expected.
    Line {
        file: String,
        line: usize,
        message: String,
    },
    /// A binary PLY value is missing or wrong.
    Binary {
        file: String,
        element: String,
        row: usize,
        property: String,
        message: String,
    },
    /// The content is inconsistent as a whole (a required element or property is missing, an
    /// index is out of range, attribute lengths differ).
    Content { file: String, message: String },
}

impl fmt::Display for IoError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            IoError::Os { file, error } => write!(f, "{file}: {error}"),
            IoError::Line {
                file,
                line,
                message,
            } => write!(f, "{file}:{line}: {message}"),
            IoError::Binary {
                file,
                element,
                row,
                property,
                message,
            } => write!(
                f,
                "{file}: element {element}, row {row}, property {property}: {message}"
            ),
            IoError::Content { file, message } => write!(f, "{file}: {message}"),
        }
    }
}

impl std::error::Error for IoError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            IoError::Os { error, .. } => Some(error),
            _ => None,
        }
    }
}

pub(crate) fn display_name(path: &Path) -> String {
    path.display().to_string()
}

pub(crate) fn read_bytes(path: &Path) -> Result<Vec<u8>, IoError> {
    std::fs::read(path).map_err(|error| IoError::Os {
        file: display_name(path),
        error,
    })
}

pub(crate) fn write_file(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    write_atomic(path, bytes).map_err(|error| IoError::Os {
        file: display_name(path),
        error,
    })
}

/// Writes `bytes` to `path` atomically: `path` either keeps its old content or has the new one,
/// whenever the process is interrupted. (No fsync: surviving a power cut is left to the file
/// system; a per-frame fsync costs milliseconds on a busy disk.)
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        drop(f);
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn icosphere_is_closed_outward_and_round() {
        for k in 0..4u32 {
            let m = TriMesh::icosphere(2.0, k);
            m.validate().unwrap();
            assert_eq!(m.triangles.len(), 20 * 4usize.pow(k));
            assert_eq!(m.positions.len(), 10 * 4usize.pow(k) + 2);
            let mut edges = std::collections::HashMap::new();
            for t in &m.triangles {
                for e in 0..3 {
                    *edges.entry((t[e], t[(e + 1) % 3])).or_insert(0) += 1;
                }
            }
            // Closed and consistently oriented: every directed edge once, its reverse once.
            assert!(edges
                .iter()
                .all(|(&(a, b), &n)| n == 1 && edges.get(&(b, a)) == Some(&1)));
            assert!(m.positions.iter().all(|p| (p.length() - 2.0).abs() < 1e-5));
            let volume: f32 = m
                .triangles
                .iter()
                .map(|&[a, b, c]| {
                    let p = |i: u32| m.positions[i as usize];
                    p(a).dot(p(b).cross(p(c))) / 6.0
                })
                .sum();
            let sphere = 4.0 / 3.0 * std::f32::consts::PI * 8.0;
            assert!(volume > 0.0 && volume < sphere, "k {k}: volume {volume}");
            if k == 3 {
                assert!(volume > 0.98 * sphere, "k 3: volume {volume} vs {sphere}");
            }
        }
    }

    #[test]
    fn atomic_write_replaces_and_leaves_no_temporary() {
        let dir = std::env::temp_dir().join(format!("floe_write_atomic_{}", std::process::id()));
        let p = dir.join("a.0001.txt");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "two");
        let names: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .flatten()
            .map(|e| e.file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}

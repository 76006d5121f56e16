//! Wavefront OBJ: `v`, `vn` and `f` (all corner forms, negative indices, polygons
//! fan-triangulated); other statements are ignored.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::Path;

use super::{display_name, read_bytes, write_file, IoError, TriMesh};
use crate::math::Vec3;

/// The OBJ text of `mesh`: `v` lines, `vn` lines when normals are present, and `f a b c` or
/// `f a//a b//b c//c`. Floats print in Rust's shortest round-trip form, so reading back is exact.
pub fn obj_to_bytes(mesh: &TriMesh) -> Result<Vec<u8>, String> {
    mesh.validate()?;
    let mut s = String::with_capacity(32 * (mesh.positions.len() + mesh.triangles.len()) + 32);
    s.push_str("# floe\n");
    for p in &mesh.positions {
        let _ = writeln!(s, "v {} {} {}", p.x, p.y, p.z);
    }
    if let Some(ns) = &mesh.normals {
        for n in ns {
            let _ = writeln!(s, "vn {} {} {}", n.x, n.y, n.z);
        }
    }
    let with_normals = mesh.normals.is_some();
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| i as u64 + 1);
        if with_normals {
            let _ = writeln!(s, "f {a}//{a} {b}//{b} {c}//{c}");
        } else {
            let _ = writeln!(s, "f {a} {b} {c}");
        }
    }
    Ok(s.into_bytes())
}

/// Writes `mesh` as OBJ to `path`, atomically.
pub fn write_obj(path: &Path, mesh: &TriMesh) -> Result<(), IoError> {
    let bytes = obj_to_bytes(mesh).map_err(|message| IoError::Content {
        file: display_name(path),
        message,
    })?;
    write_file(path, &bytes)
}

/// Reads an OBJ file.
pub fn read_obj(path: &Path) -> Result<TriMesh, IoError> {
    parse_obj(&read_bytes(path)?, &display_name(path))
}

/// One face corner: position index and optional normal index, both 0-based.
type Corner = (u32, Option<u32>);

/// Parses OBJ text; `file` names it in errors. Texture coordinates are skipped. Normals are kept
/// when every face corner names one; a (position, normal) pair that differs from the
/// position's index becomes its own vertex.
pub fn parse_obj(bytes: &[u8], file: &str) -> Result<TriMesh, IoError> {
    let mut positions: Vec<Vec3> = Vec::new();
    let mut normals: Vec<Vec3> = Vec::new();
    let mut faces: Vec<[Corner; 3]> = Vec::new();
    let mut corners: Vec<Corner> = Vec::new();
    for (i, raw) in bytes.split(|&b| b == b'\n').enumerate() {
        let line_no = i + 1;
        let err = |message: String| IoError::Line {
            file: file.to_string(),
            line: line_no,
            message,
        };
        let line = std::str::from_utf8(raw).map_err(|_| err("expected UTF-8 text".to_string()))?;
        let line = line.split('#').next().unwrap_or("");
        let mut words = line.split_whitespace();
        let Some(key) = words.next() else { continue };
        match key {
            "v" | "vn" => {
                let mut xyz = [0f32; 3];
                for (k, c) in xyz.iter_mut().enumerate() {
                    let w = words
                        .next()
                        .ok_or_else(|| err(format!("`{key}` needs 3 coordinates, found {k}")))?;
                    *c = w.parse().map_err(|_| {
                        err(format!(
                            "`{key}` coordinate {}: expected a number, found {w:?}",
                            k + 1
                        ))
                    })?;
                }
                if key == "v" {
                    positions.push(Vec3::from(xyz));
                } else {
                    normals.push(Vec3::from(xyz));
                }
            }
            "f" => {
                corners.clear();
                for w in words {
                    corners.push(parse_corner(w, positions.len(), normals.len()).map_err(&err)?);
                }
                if corners.len() < 3 {
                    return Err(err(format!(
                        "a face needs at least 3 corners, found {}",
                        corners.len()
                    )));
                }
                for k in 1..corners.len() - 1 {
                    faces.push([corners[0], corners[k], corners[k + 1]]);
                }
            }
            // Texture coordinates, free-form geometry, grouping and materials carry nothing a
            // TriMesh stores.
            _ => {}
        }
    }
    let all_normals = !faces.is_empty() && faces.iter().flatten().all(|c| c.1.is_some());
    if !all_normals {
        let triangles = faces.iter().map(|f| f.map(|c| c.0)).collect();
        return Ok(TriMesh {
            positions,
            normals: None,
            triangles,
        });
    }
    let same_index =
        normals.len() == positions.len() && faces.iter().flatten().all(|c| c.1 == Some(c.0));
    if same_index {
        let triangles = faces.iter().map(|f| f.map(|c| c.0)).collect();
        return Ok(TriMesh {
            positions,
            normals: Some(normals),
            triangles,
        });
    }
    // Split vertices by (position, normal) pair, in order of first use.
    let mut map: HashMap<(u32, u32), u32> = HashMap::new();
    let mut out_p = Vec::new();
    let mut out_n = Vec::new();
    let mut triangles = Vec::with_capacity(faces.len());
    for f in &faces {
        let mut tri = [0u32; 3];
        for (k, &(p, n)) in f.iter().enumerate() {
            let n = n.unwrap_or(0);
            let next = out_p.len() as u32;
            tri[k] = *map.entry((p, n)).or_insert_with(|| {
                out_p.push(positions[p as usize]);
                out_n.push(normals[n as usize]);
                next
            });
        }
        triangles.push(tri);
    }
    Ok(TriMesh {
        positions: out_p,
        normals: Some(out_n),
        triangles,
    })
}

/// `a`, `a/b`, `a//c` or `a/b/c`, 1-based or negative (relative to the end so far).
fn parse_corner(w: &str, n_pos: usize, n_nrm: usize) -> Result<Corner, String> {
    let mut parts = w.split('/');
    let v = parts.next().unwrap_or("");
    let t = parts.next();
    let n = parts.next();
    if parts.next().is_some() {
        return Err(format!("face corner {w:?}: expected v, v/t, v//n or v/t/n"));
    }
    let p = resolve(v, n_pos, "vertex", w)?;
    if let Some(t) = t {
        if !t.is_empty() {
            // Texture indices are not stored but must still be numbers.
            t.parse::<i64>()
                .map_err(|_| format!("face corner {w:?}: texture index {t:?} is not an integer"))?;
        }
    }
    let n = match n {
        Some(n) => Some(resolve(n, n_nrm, "normal", w)?),
        None => None,
    };
    Ok((p, n))
}

fn resolve(s: &str, count: usize, what: &str, corner: &str) -> Result<u32, String> {
    let i: i64 = s
        .parse()
        .map_err(|_| format!("face corner {corner:?}: {what} index {s:?} is not an integer"))?;
    let count_i = count as i64;
    let idx = if i > 0 && i <= count_i {
        i - 1
    } else if i < 0 && -i <= count_i {
        count_i + i
    } else {
        return Err(format!(
            "face corner {corner:?}: {what} index {i} out of range, expected 1..={count} or -{count}..=-1"
        ));
    };
    u32::try_from(idx)
        .map_err(|_| format!("face corner {corner:?}: {what} index {i} exceeds 32 bits"))
}

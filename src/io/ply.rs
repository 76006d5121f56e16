//! PLY: binary little-endian writers for meshes and particles; readers for ascii,
//! binary_little_endian and binary_big_endian with any property order, extra properties and
//! extra elements skipped.

use std::path::Path;

use super::{display_name, read_bytes, write_file, IoError, Particles, TriMesh};
use crate::math::Vec3;

/// The binary PLY of `mesh`: `vertex` with `x y z` (and `nx ny nz` when normals are present),
/// `face` with `list uchar int vertex_indices`.
pub fn ply_mesh_to_bytes(mesh: &TriMesh) -> Result<Vec<u8>, String> {
    mesh.validate()?;
    let mut h = String::from("ply\nformat binary_little_endian 1.0\ncomment floe\n");
    h += &format!("element vertex {}\n", mesh.positions.len());
    h += "property float x\nproperty float y\nproperty float z\n";
    if mesh.normals.is_some() {
        h += "property float nx\nproperty float ny\nproperty float nz\n";
    }
    h += &format!(
        "element face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.triangles.len()
    );
    let per_vertex = if mesh.normals.is_some() { 24 } else { 12 };
    let mut b =
        Vec::with_capacity(h.len() + per_vertex * mesh.positions.len() + 13 * mesh.triangles.len());
    b.extend_from_slice(h.as_bytes());
    for (i, p) in mesh.positions.iter().enumerate() {
        push_vec3(&mut b, *p);
        if let Some(ns) = &mesh.normals {
            push_vec3(&mut b, ns[i]);
        }
    }
    for t in &mesh.triangles {
        b.push(3);
        for &i in t {
            b.extend_from_slice(&(i as i32).to_le_bytes());
        }
    }
    Ok(b)
}

/// The binary PLY of `particles`: `vertex` with `x y z`, then each scalar as `float name`, then
/// each vector as `float name_x name_y name_z`.
pub fn ply_particles_to_bytes(particles: &Particles) -> Result<Vec<u8>, String> {
    particles.validate()?;
    let n = particles.positions.len();
    let mut h = String::from("ply\nformat binary_little_endian 1.0\ncomment floe particles\n");
    h += &format!("element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n");
    for (name, _) in &particles.scalars {
        h += &format!("property float {name}\n");
    }
    for (name, _) in &particles.vectors {
        h +=
            &format!("property float {name}_x\nproperty float {name}_y\nproperty float {name}_z\n");
    }
    h += "end_header\n";
    let row = 12 + 4 * particles.scalars.len() + 12 * particles.vectors.len();
    let mut b = Vec::with_capacity(h.len() + row * n);
    b.extend_from_slice(h.as_bytes());
    for i in 0..n {
        push_vec3(&mut b, particles.positions[i]);
        for (_, s) in &particles.scalars {
            b.extend_from_slice(&s[i].to_le_bytes());
        }
        for (_, v) in &particles.vectors {
            push_vec3(&mut b, v[i]);
        }
    }
    Ok(b)
}

fn push_vec3(b: &mut Vec<u8>, v: Vec3) {
    b.extend_from_slice(&v.x.to_le_bytes());
    b.extend_from_slice(&v.y.to_le_bytes());
    b.extend_from_slice(&v.z.to_le_bytes());
}

/// Writes `mesh` as binary PLY to `path`, atomically.
pub fn write_ply_mesh(path: &Path, mesh: &TriMesh) -> Result<(), IoError> {
    let bytes = ply_mesh_to_bytes(mesh).map_err(|message| IoError::Content {
        file: display_name(path),
        message,
    })?;
    write_file(path, &bytes)
}

/// Writes `particles` as binary PLY to `path`, atomically.
pub fn write_ply_particles(path: &Path, particles: &Particles) -> Result<(), IoError> {
    let bytes = ply_particles_to_bytes(particles).map_err(|message| IoError::Content {
        file: display_name(path),
        message,
    })?;
    write_file(path, &bytes)
}

/// Reads a PLY mesh file.
pub fn read_ply_mesh(path: &Path) -> Result<TriMesh, IoError> {
    parse_ply_mesh(&read_bytes(path)?, &display_name(path))
}

/// Reads a PLY particle file.
pub fn read_ply_particles(path: &Path) -> Result<Particles, IoError> {
    parse_ply_particles(&read_bytes(path)?, &display_name(path))
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }
    fn is_int(self) -> bool {
        !matches!(self, Self::F32 | Self::F64)
    }
}

#[derive(Clone, Debug)]
enum Kind {
    Scalar(Scalar),
    List(Scalar, Scalar),
}

#[derive(Clone, Debug)]
struct Property {
    name: String,
    kind: Kind,
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Property>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Format {
    Ascii,
    Little,
    Big,
}

/// Values of one element: a column per scalar property (f64 holds every PLY scalar exactly) and
/// a flat value array plus lengths per list property.
struct Columns {
    scalars: Vec<Option<Vec<f64>>>,
    lists: Vec<Option<(Vec<u32>, Vec<f64>)>>,
}

struct Header {
    format: Format,
    elements: Vec<Element>,
    /// Byte offset of the body.
    body: usize,
    /// Line number of the first body line (ascii).
    body_line: usize,
}

fn parse_header(bytes: &[u8], file: &str) -> Result<Header, IoError> {
    let line_err = |line: usize, message: String| IoError::Line {
        file: file.to_string(),
        line,
        message,
    };
    let mut pos = 0;
    let mut line_no = 0;
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        line_no += 1;
        let Some(len) = bytes[pos..].iter().position(|&b| b == b'\n') else {
            return Err(line_err(
                line_no,
                "file ends inside the header, expected `end_header`".into(),
            ));
        };
        let raw = &bytes[pos..pos + len];
        pos += len + 1;
        let line = std::str::from_utf8(raw)
            .map_err(|_| line_err(line_no, "header line is not UTF-8 text".into()))?
            .trim_end_matches('\r');
        let w: Vec<&str> = line.split_whitespace().collect();
        if line_no == 1 {
            if line.trim() != "ply" {
                return Err(line_err(1, format!("expected `ply`, found {line:?}")));
            }
            continue;
        }
        match w.first().copied() {
            None => {}
            Some("comment") | Some("obj_info") => {}
            Some("format") => {
                format = Some(match (w.get(1).copied(), w.get(2).copied(), w.len()) {
                    (Some("ascii"), Some("1.0"), 3) => Format::Ascii,
                    (Some("binary_little_endian"), Some("1.0"), 3) => Format::Little,
                    (Some("binary_big_endian"), Some("1.0"), 3) => Format::Big,
                    _ => {
                        return Err(line_err(line_no, format!(
                            "expected `format ascii|binary_little_endian|binary_big_endian 1.0`, found {line:?}"
                        )))
                    }
                });
            }
            Some("element") => {
                let (Some(name), Some(count), 3) = (w.get(1), w.get(2), w.len()) else {
                    return Err(line_err(
                        line_no,
                        format!("expected `element <name> <count>`, found {line:?}"),
                    ));
                };
                let count: usize = count.parse().map_err(|_| {
                    line_err(
                        line_no,
                        format!("element {name}: count {count:?} is not a non-negative integer"),
                    )
                })?;
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    props: Vec::new(),
                });
            }
            Some("property") => {
                let Some(el) = elements.last_mut() else {
                    return Err(line_err(line_no, "`property` before any `element`".into()));
                };
                let kind_err = |t: &str| {
                    line_err(line_no, format!("unknown property type {t:?}, expected char, uchar, short, ushort, int, uint, float or double (or int8 ... float64)"))
                };
                let prop = match w.as_slice() {
                    ["property", "list", c, t, name] => {
                        let c2 = Scalar::parse(c).ok_or_else(|| kind_err(c))?;
                        if !c2.is_int() {
                            return Err(line_err(line_no, format!("list count type {c} must be an integer type")));
                        }
                        Property {
                            name: name.to_string(),
                            kind: Kind::List(c2, Scalar::parse(t).ok_or_else(|| kind_err(t))?),
                        }
                    }
                    ["property", t, name] if *t != "list" => Property {
                        name: name.to_string(),
                        kind: Kind::Scalar(Scalar::parse(t).ok_or_else(|| kind_err(t))?),
                    },
                    _ => {
                        return Err(line_err(line_no, format!(
                            "expected `property <type> <name>` or `property list <count type> <type> <name>`, found {line:?}"
                        )))
                    }
                };
                if el.props.iter().any(|p| p.name == prop.name) {
                    return Err(line_err(
                        line_no,
                        format!("element {}: property {} declared twice", el.name, prop.name),
                    ));
                }
                el.props.push(prop);
            }
            Some("end_header") => break,
            Some(other) => {
                return Err(line_err(
                    line_no,
                    format!("unknown header keyword {other:?}"),
                ));
            }
        }
    }
    let format = format.ok_or_else(|| line_err(2, "header has no `format` line".into()))?;
    Ok(Header {
        format,
        elements,
        body: pos,
        body_line: line_no + 1,
    })
}

/// Reads the body; `keep(element, property)` says which columns to store.
fn read_body(
    bytes: &[u8],
    file: &str,
    h: &Header,
    keep: impl Fn(&str, &str) -> bool,
) -> Result<Vec<Columns>, IoError> {
    let body = &bytes[h.body..];
    // A row takes at least one byte (binary) or one line (ascii), which bounds reservations
    // whatever count a header claims.
    let cap = |count: usize| count.min(body.len());
    let mut out: Vec<Columns> = h
        .elements
        .iter()
        .map(|e| Columns {
            scalars: e
                .props
                .iter()
                .map(|p| {
                    (matches!(p.kind, Kind::Scalar(_)) && keep(&e.name, &p.name))
                        .then(|| Vec::with_capacity(cap(e.count)))
                })
                .collect(),
            lists: e
                .props
                .iter()
                .map(|p| {
                    (matches!(p.kind, Kind::List(..)) && keep(&e.name, &p.name))
                        .then(|| (Vec::with_capacity(cap(e.count)), Vec::new()))
                })
                .collect(),
        })
        .collect();
    match h.format {
        Format::Ascii => read_ascii(body, file, h, &mut out)?,
        Format::Little | Format::Big => read_binary(body, file, h, &mut out)?,
    }
    Ok(out)
}

fn read_ascii(body: &[u8], file: &str, h: &Header, out: &mut [Columns]) -> Result<(), IoError> {
    let mut lines = body.split(|&b| b == b'\n').enumerate();
    for (e, el) in h.elements.iter().enumerate() {
        for row in 0..el.count {
            // Skip blank lines between rows.
            let (i, line) = loop {
                match lines.next() {
                    Some((i, raw)) => {
                        let line_no = h.body_line + i;
                        let s = std::str::from_utf8(raw).map_err(|_| IoError::Line {
                            file: file.into(),
                            line: line_no,
                            message: "expected UTF-8 text".into(),
                        })?;
                        if !s.trim().is_empty() {
                            break (line_no, s);
                        }
                    }
                    None => {
                        return Err(IoError::Content {
                            file: file.into(),
                            message: format!(
                                "file ends at element {}, row {row} of {}",
                                el.name, el.count
                            ),
                        })
                    }
                }
            };
            let err = |message: String| IoError::Line {
                file: file.into(),
                line: i,
                message: format!("element {}, row {row}: {message}", el.name),
            };
            let mut words = line.split_whitespace();
            let mut next = |what: &str, t: Scalar| -> Result<f64, IoError> {
                let w = words
                    .next()
                    .ok_or_else(|| err(format!("property {what}: line ends, expected a value")))?;
                let v: f64 = w
                    .parse()
                    .map_err(|_| err(format!("property {what}: expected a number, found {w:?}")))?;
                if t.is_int() && v.fract() != 0.0 {
                    return Err(err(format!(
                        "property {what}: expected an integer, found {w:?}"
                    )));
                }
                Ok(v)
            };
            for (p, prop) in el.props.iter().enumerate() {
                match prop.kind {
                    Kind::Scalar(t) => {
                        let v = next(&prop.name, t)?;
                        if let Some(c) = &mut out[e].scalars[p] {
                            c.push(v);
                        }
                    }
                    Kind::List(ct, t) => {
                        let n = next(&prop.name, ct)?;
                        if !(0.0..=u32::MAX as f64).contains(&n) {
                            return Err(err(format!(
                                "property {}: list length {n} out of range",
                                prop.name
                            )));
                        }
                        let n = n as u32;
                        for _ in 0..n {
                            let v = next(&prop.name, t)?;
                            if let Some((_, vals)) = &mut out[e].lists[p] {
                                vals.push(v);
                            }
                        }
                        if let Some((lens, _)) = &mut out[e].lists[p] {
                            lens.push(n);
                        }
                    }
                }
            }
            if let Some(w) = words.next() {
                return Err(err(format!("extra value {w:?} after the last property")));
            }
        }
    }
    Ok(())
}

fn read_binary(body: &[u8], file: &str, h: &Header, out: &mut [Columns]) -> Result<(), IoError> {
    let big = h.format == Format::Big;
    let pos = std::cell::Cell::new(0usize);
    let read = |t: Scalar, el: &str, row: usize, prop: &str| -> Result<f64, IoError> {
        let n = t.size();
        let at = pos.get();
        let Some(b) = body.get(at..at + n) else {
            return Err(IoError::Binary {
                file: file.into(),
                element: el.into(),
                row,
                property: prop.into(),
                message: format!(
                    "file ends, expected {n} more bytes ({} left)",
                    body.len() - at.min(body.len())
                ),
            });
        };
        pos.set(at + n);
        Ok(decode(t, b, big))
    };
    for (e, el) in h.elements.iter().enumerate() {
        // Rows of scalars only, all present: fixed-size rows, decoded without per-value checks.
        let types: Option<Vec<Scalar>> = el
            .props
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(t) => Some(t),
                Kind::List(..) => None,
            })
            .collect();
        if let Some(types) = types {
            let row_size: usize = types.iter().map(|t| t.size()).sum();
            let at = pos.get();
            let len = el.count.checked_mul(row_size);
            if let Some(rows) = len.and_then(|len| body.get(at..at.checked_add(len)?)) {
                if row_size > 0 {
                    for row in rows.chunks_exact(row_size) {
                        let mut o = 0;
                        for (p, &t) in types.iter().enumerate() {
                            if let Some(c) = &mut out[e].scalars[p] {
                                c.push(decode(t, &row[o..o + t.size()], big));
                            }
                            o += t.size();
                        }
                    }
                }
                pos.set(at + rows.len());
                continue;
            }
        }
        for row in 0..el.count {
            for (p, prop) in el.props.iter().enumerate() {
                match prop.kind {
                    Kind::Scalar(t) => {
                        let v = read(t, &el.name, row, &prop.name)?;
                        if let Some(c) = &mut out[e].scalars[p] {
                            c.push(v);
                        }
                    }
                    Kind::List(ct, t) => {
                        let n = read(ct, &el.name, row, &prop.name)?;
                        if !(0.0..=u32::MAX as f64).contains(&n) {
                            return Err(IoError::Binary {
                                file: file.into(),
                                element: el.name.clone(),
                                row,
                                property: prop.name.clone(),
                                message: format!("list length {n} out of range"),
                            });
                        }
                        let n = n as u32;
                        for _ in 0..n {
                            let v = read(t, &el.name, row, &prop.name)?;
                            if let Some((_, vals)) = &mut out[e].lists[p] {
                                vals.push(v);
                            }
                        }
                        if let Some((lens, _)) = &mut out[e].lists[p] {
                            lens.push(n);
                        }
                    }
                }
            }
        }
    }
    Ok(())
}

fn decode(t: Scalar, b: &[u8], big: bool) -> f64 {
    let mut a = [0u8; 8];
    a[..b.len()].copy_from_slice(b);
    if big {
        a[..b.len()].reverse();
    }
    match t {
        Scalar::I8 => a[0] as i8 as f64,
        Scalar::U8 => a[0] as f64,
        Scalar::I16 => i16::from_le_bytes([a[0], a[1]]) as f64,
        Scalar::U16 => u16::from_le_bytes([a[0], a[1]]) as f64,
        Scalar::I32 => i32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
        Scalar::U32 => u32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
        Scalar::F32 => f32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
        Scalar::F64 => f64::from_le_bytes(a),
    }
}

fn content(file: &str, message: String) -> IoError {
    IoError::Content {
        file: file.into(),
        message,
    }
}

fn find(el: &Element, name: &str) -> Option<usize> {
    el.props.iter().position(|p| p.name == name)
}

fn column_f32(cols: &Columns, el: &Element, name: &str, file: &str) -> Result<Vec<f32>, IoError> {
    let p = find(el, name)
        .ok_or_else(|| content(file, format!("element {} has no property {name}", el.name)))?;
    cols.scalars[p]
        .as_ref()
        .map(|c| c.iter().map(|&v| v as f32).collect())
        .ok_or_else(|| {
            content(
                file,
                format!(
                    "element {}: property {name} must be a scalar, not a list",
                    el.name
                ),
            )
        })
}

fn vec3s(x: Vec<f32>, y: Vec<f32>, z: Vec<f32>) -> Vec<Vec3> {
    x.into_iter()
        .zip(y)
        .zip(z)
        .map(|((x, y), z)| Vec3::new(x, y, z))
        .collect()
}

/// Parses a PLY mesh: element `vertex` (`x y z`, optional `nx ny nz`) and element `face`
/// (list `vertex_indices` or `vertex_index`; polygons fan-triangulated). Other properties and
/// elements are skipped.
pub fn parse_ply_mesh(bytes: &[u8], file: &str) -> Result<TriMesh, IoError> {
    let h = parse_header(bytes, file)?;
    let keep = |e: &str, p: &str| match e {
        "vertex" => matches!(p, "x" | "y" | "z" | "nx" | "ny" | "nz"),
        "face" => matches!(p, "vertex_indices" | "vertex_index"),
        _ => false,
    };
    let cols = read_body(bytes, file, &h, keep)?;
    let vi = h
        .elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| content(file, "no element vertex".into()))?;
    let vel = &h.elements[vi];
    let c = &cols[vi];
    let positions = vec3s(
        column_f32(c, vel, "x", file)?,
        column_f32(c, vel, "y", file)?,
        column_f32(c, vel, "z", file)?,
    );
    let normals = if ["nx", "ny", "nz"].iter().all(|n| find(vel, n).is_some()) {
        Some(vec3s(
            column_f32(c, vel, "nx", file)?,
            column_f32(c, vel, "ny", file)?,
            column_f32(c, vel, "nz", file)?,
        ))
    } else {
        None
    };
    let n = positions.len();
    let mut triangles = Vec::new();
    if let Some(fi) = h.elements.iter().position(|e| e.name == "face") {
        let fel = &h.elements[fi];
        let p = find(fel, "vertex_indices")
            .or_else(|| find(fel, "vertex_index"))
            .ok_or_else(|| {
                content(
                    file,
                    "element face has no list property vertex_indices".into(),
                )
            })?;
        let (lens, vals) = cols[fi].lists[p]
            .as_ref()
            .ok_or_else(|| content(file, "element face: vertex_indices must be a list".into()))?;
        let mut at = 0usize;
        for (f, &len) in lens.iter().enumerate() {
            let len = len as usize;
            let face = &vals[at..at + len];
            at += len;
            if len < 3 {
                return Err(content(
                    file,
                    format!("element face, row {f}: a face needs at least 3 vertices, found {len}"),
                ));
            }
            let mut idx = [0u32; 3];
            let check = |v: f64| -> Result<u32, IoError> {
                if v.fract() == 0.0 && v >= 0.0 && v < n as f64 {
                    Ok(v as u32)
                } else {
                    Err(content(
                        file,
                        format!(
                            "element face, row {f}: vertex index {v} out of range, expected 0..{n}"
                        ),
                    ))
                }
            };
            idx[0] = check(face[0])?;
            let mut prev = check(face[1])?;
            for &v in &face[2..] {
                let cur = check(v)?;
                idx[1] = prev;
                idx[2] = cur;
                triangles.push(idx);
                prev = cur;
            }
        }
    }
    Ok(TriMesh {
        positions,
        normals,
        triangles,
    })
}

/// Parses a PLY particle file: element `vertex` with `x y z`; every other scalar property
/// becomes an attribute, `name_x name_y name_z` triples (all three present) become vector
/// attributes, the rest scalars, in header order. List properties and other elements are
/// skipped.
pub fn parse_ply_particles(bytes: &[u8], file: &str) -> Result<Particles, IoError> {
    let h = parse_header(bytes, file)?;
    let cols = read_body(bytes, file, &h, |e, _| e == "vertex")?;
    let vi = h
        .elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| content(file, "no element vertex".into()))?;
    let el = &h.elements[vi];
    let c = &cols[vi];
    let positions = vec3s(
        column_f32(c, el, "x", file)?,
        column_f32(c, el, "y", file)?,
        column_f32(c, el, "z", file)?,
    );
    let mut scalars = Vec::new();
    let mut vectors = Vec::new();
    let is_scalar =
        |name: &str| find(el, name).is_some_and(|p| matches!(el.props[p].kind, Kind::Scalar(_)));
    let in_vector = |name: &str| {
        let Some(base) = name.len().checked_sub(2).and_then(|k| name.get(..k)) else {
            return false;
        };
        !base.is_empty()
            && ["_x", "_y", "_z"].iter().any(|s| name.ends_with(s))
            && ["_x", "_y", "_z"]
                .iter()
                .all(|s| is_scalar(&format!("{base}{s}")))
    };
    for prop in &el.props {
        let name = prop.name.as_str();
        if matches!(name, "x" | "y" | "z") || !matches!(prop.kind, Kind::Scalar(_)) {
            continue;
        }
        if in_vector(name) {
            if let Some(base) = name.strip_suffix("_x") {
                vectors.push((
                    base.to_string(),
                    vec3s(
                        column_f32(c, el, name, file)?,
                        column_f32(c, el, &format!("{base}_y"), file)?,
                        column_f32(c, el, &format!("{base}_z"), file)?,
                    ),
                ));
            }
        } else {
            scalars.push((name.to_string(), column_f32(c, el, name, file)?));
        }
    }
    Ok(Particles {
        positions,
        scalars,
        vectors,
    })
}

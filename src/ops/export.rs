//! Mesh and export operators: the surface of a level set as a triangle mesh (`mesh.surface`,
//! over `crate::mesh::extract_surface`), and frame-numbered writers for meshes (OBJ or binary
//! PLY, with normals) and particles (binary PLY with attributes), written atomically below
//! graphrun's `--out` folder. A mesh travels between nodes as an engine value of kind `mesh`
//! holding an `io::TriMesh`.

use std::path::{Component, Path, PathBuf};
use std::sync::Arc;

use super::tree::{level_set_ports, tree_input};
use super::{engine_input, Op};
use crate::graph::{
    EngineKind, EngineValue, EvalContext, Inputs, NodeError, NodeSpec, PortSpec, PortType, Value,
};
use crate::io::{obj_to_bytes, ply_mesh_to_bytes, ply_particles_to_bytes, write_atomic};
use crate::io::{Particles, TriMesh};
use crate::math::{DVec3, Vec3};
use crate::mesh::{extract_surface, MeshOptions};

/// Expands a file pattern for `frame`: `$F` is the frame number, `$F4` (any digit 1–9) the
/// frame zero-padded to that width. The result must be a relative path inside the output
/// folder (no `..`, no root) made of letters, digits and `_ - . /`.
pub(super) fn expand_pattern(pattern: &str, frame: i64) -> Result<PathBuf, String> {
    let mut out = String::new();
    let mut chars = pattern.chars().peekable();
    while let Some(c) = chars.next() {
        if c != '$' {
            out.push(c);
            continue;
        }
        if chars.next() != Some('F') {
            return Err(format!(
                "\"{pattern}\": `$` must start a frame token `$F` or `$F4`"
            ));
        }
        match chars.peek().and_then(|d| d.to_digit(10)) {
            Some(w) if w > 0 => {
                chars.next();
                out += &format!("{frame:0w$}", w = w as usize);
            }
            _ => out += &frame.to_string(),
        }
    }
    let path = PathBuf::from(&out);
    let allowed = out
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.' | '/'));
    let inside = !out.is_empty()
        && !out.ends_with('/')
        && path.components().all(|c| match c {
            Component::Normal(s) => !s.to_string_lossy().starts_with('.'),
            _ => false,
        });
    if !allowed || !inside {
        return Err(format!(
            "\"{pattern}\": expected a relative file path inside the output folder, made of \
             letters, digits, '_', '-', '.', '/', with no component starting with '.'"
        ));
    }
    Ok(path)
}

/// The output file of this frame for parameter `idx` (named `file`), with its lowercase
/// extension checked against `exts`.
fn output_file(
    ctx: &EvalContext<'_>,
    i: &Inputs<'_>,
    idx: usize,
    exts: &[&str],
) -> Result<(PathBuf, String), NodeError> {
    let pattern = i.param_string(idx)?;
    let rel = expand_pattern(&pattern, ctx.frame)
        .map_err(|e| NodeError::new(format!("parameter file {e}")))?;
    let ext = rel
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    if !exts.contains(&ext.as_str()) {
        return Err(NodeError::new(format!(
            "parameter file \"{pattern}\": expected the extension {}",
            exts.iter()
                .map(|e| format!(".{e}"))
                .collect::<Vec<_>>()
                .join(" or ")
        )));
    }
    Ok((ctx.out_dir.join(rel), ext))
}

fn write(path: &Path, bytes: &[u8]) -> Result<Value, NodeError> {
    write_atomic(path, bytes).map_err(|e| NodeError::new(format!("{}: {e}", path.display())))?;
    Ok(Value::string(path.to_string_lossy()))
}

/// Area-weighted vertex normals (zero-area neighbourhoods get +z), for meshes that come
/// without normals.
fn vertex_normals(mesh: &TriMesh) -> Vec<Vec3> {
    let mut n = vec![DVec3::ZERO; mesh.positions.len()];
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| mesh.positions[i as usize].as_dvec3());
        let area2 = (b - a).cross(c - a);
        for &i in t {
            n[i as usize] += area2;
        }
    }
    n.iter()
        .map(|v| v.try_normalize().unwrap_or(DVec3::Z).as_vec3())
        .collect()
}

fn array_input<'a, T>(
    i: &'a Inputs<'_>,
    idx: usize,
    name: &str,
    get: impl Fn(&'a Value) -> Option<&'a Arc<Vec<T>>>,
) -> Result<&'a [T], NodeError> {
    let v = i.get(idx)?;
    get(v).map(|a| a.as_slice()).ok_or_else(|| {
        NodeError::new(format!(
            "input {name}: unexpected value of type {}",
            v.port_type()
        ))
    })
}

fn file_param(default: &str, what: &str) -> PortSpec {
    PortSpec::new("file", PortType::String)
        .default_value(default)
        .doc(&format!(
            "{what} below the output folder; `$F` = frame, `$F4` = frame padded to 4 digits"
        ))
}

pub(super) fn ops(out: &mut Vec<Op>) {
    let surface = level_set_ports(NodeSpec::new(
        "mesh.surface",
        "mesh",
        "The iso surface of an f32 level-set channel of a tree as a watertight triangle mesh \
         (marching tetrahedra on the finest level, crack-free across resolution jumps), \
         oriented along +∇φ, with per-vertex normals.",
    ))
    .param(
        PortSpec::new("iso", PortType::Float)
            .default_value(0.0)
            .doc("the value of φ to extract (m)"),
    )
    .param(
        PortSpec::new("normals", PortType::Bool)
            .default_value(true)
            .doc("compute per-vertex normals"),
    )
    .output(PortSpec::new("mesh", PortType::Engine(EngineKind::Mesh)).doc("the surface"))
    .output(PortSpec::new("triangles", PortType::Int).doc("number of triangles"))
    .output(PortSpec::new("vertices", PortType::Int).doc("number of vertices"));
    out.push(Op::new(surface, |_, i| {
        let tree = tree_input(&i, 0)?;
        let channel = i.param_string(0)?;
        let options = MeshOptions {
            iso: i.param_float(1)? as f32,
            normals: i.param_bool(2)?,
        };
        let mesh = extract_surface(tree, &channel, &options)
            .map_err(|e| NodeError::new(format!("parameter channel \"{channel}\": {e}")))?;
        let (t, v) = (mesh.triangles.len() as i64, mesh.positions.len() as i64);
        Ok(vec![
            Value::Engine(EngineValue::new(EngineKind::Mesh, mesh)),
            Value::Int(t),
            Value::Int(v),
        ])
    }));

    let export_mesh = NodeSpec::new(
        "export.mesh",
        "export",
        "Writes a triangle mesh with per-vertex normals (area-weighted ones if the mesh has \
         none) to a frame-numbered OBJ or binary PLY file, chosen by the extension, atomically.",
    )
    .input(
        PortSpec::new("mesh", PortType::Engine(EngineKind::Mesh))
            .required()
            .doc("the mesh"),
    )
    .param(file_param("surface.$F4.ply", "file pattern (.obj or .ply)"))
    .output(PortSpec::new("path", PortType::String).doc("the file written"))
    .side_effect();
    out.push(Op::new(export_mesh, |ctx, i| {
        let mesh = engine_input::<TriMesh>(&i, 0, "a triangle mesh")?;
        let (path, ext) = output_file(ctx, &i, 0, &["obj", "ply"])?;
        let with_normals;
        let mesh = if mesh.normals.is_some() {
            mesh
        } else {
            with_normals = TriMesh {
                normals: Some(vertex_normals(mesh)),
                ..mesh.clone()
            };
            &with_normals
        };
        let bytes = if ext == "obj" {
            obj_to_bytes(mesh)
        } else {
            ply_mesh_to_bytes(mesh)
        }
        .map_err(|e| NodeError::new(format!("input mesh: {e}")))?;
        Ok(vec![write(&path, &bytes)?])
    }));

    let export_particles = NodeSpec::new(
        "export.particles",
        "export",
        "Writes particles (positions with an optional vector and an optional scalar attribute) \
         to a frame-numbered binary PLY file, atomically. An empty attribute array is left out.",
    )
    .input(
        PortSpec::new("positions", PortType::Vec3Array)
            .required()
            .doc("particle positions (m)"),
    )
    .input(
        PortSpec::new("vector", PortType::Vec3Array)
            .default_value(Value::Vec3Array(Arc::new(Vec::new())))
            .doc("a vector per particle (e.g. velocity), or empty"),
    )
    .input(
        PortSpec::new("scalar", PortType::FloatArray)
            .default_value(Value::FloatArray(Arc::new(Vec::new())))
            .doc("a scalar per particle, or empty"),
    )
    .param(file_param("particles.$F4.ply", "file pattern (.ply)"))
    .param(
        PortSpec::new("vector_name", PortType::String)
            .default_value("v")
            .doc("PLY name of the vector (stored as <name>_x, _y, _z)"),
    )
    .param(
        PortSpec::new("scalar_name", PortType::String)
            .default_value("s")
            .doc("PLY property name of the scalar"),
    )
    .output(PortSpec::new("path", PortType::String).doc("the file written"))
    .side_effect();
    out.push(Op::new(export_particles, |ctx, i| {
        let positions = array_input(&i, 0, "positions", |v| match v {
            Value::Vec3Array(a) => Some(a),
            _ => None,
        })?;
        let vector = array_input(&i, 1, "vector", |v| match v {
            Value::Vec3Array(a) => Some(a),
            _ => None,
        })?;
        let scalar = array_input(&i, 2, "scalar", |v| match v {
            Value::FloatArray(a) => Some(a),
            _ => None,
        })?;
        let n = positions.len();
        for (name, len) in [("vector", vector.len()), ("scalar", scalar.len())] {
            if len != 0 && len != n {
                return Err(NodeError::new(format!(
                    "input {name}: {len} values for {n} positions (expected {n}, or none)"
                )));
            }
        }
        let (path, _) = output_file(ctx, &i, 0, &["ply"])?;
        let mut particles = Particles {
            positions: positions.iter().map(|p| p.as_vec3()).collect(),
            ..Particles::default()
        };
        if !vector.is_empty() {
            particles.vectors.push((
                i.param_string(1)?.to_string(),
                vector.iter().map(|p| p.as_vec3()).collect(),
            ));
        }
        if !scalar.is_empty() {
            particles.scalars.push((
                i.param_string(2)?.to_string(),
                scalar.iter().map(|&s| s as f32).collect(),
            ));
        }
        let bytes = ply_particles_to_bytes(&particles)
            .map_err(|e| NodeError::new(format!("parameters vector_name/scalar_name: {e}")))?;
        Ok(vec![write(&path, &bytes)?])
    }));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patterns_expand_and_stay_inside_the_output_folder() {
        assert_eq!(
            expand_pattern("out/surface.$F4.ply", 7).unwrap(),
            PathBuf::from("out/surface.0007.ply")
        );
        assert_eq!(
            expand_pattern("s$F.obj", 123).unwrap(),
            PathBuf::from("s123.obj")
        );
        assert_eq!(
            expand_pattern("a$F2b.ply", 5).unwrap(),
            PathBuf::from("a05b.ply")
        );
        for bad in [
            "../x.ply",
            "/etc/x.ply",
            "a/../../x.ply",
            "$X.ply",
            "a b.ply",
            "",
            "dir/",
            ".hidden.ply",
        ] {
            assert!(expand_pattern(bad, 1).is_err(), "{bad}");
        }
    }

    #[test]
    fn normals_of_a_flat_square_point_up() {
        let mesh = TriMesh {
            positions: vec![Vec3::ZERO, Vec3::X, Vec3::new(1.0, 1.0, 0.0), Vec3::Y],
            normals: None,
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        };
        for n in vertex_normals(&mesh) {
            assert!((n - Vec3::Z).length() < 1e-6, "{n}");
        }
    }
}

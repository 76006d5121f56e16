//! The mesh collider and the mesh/export nodes end to end through graphrun: the example graph
//! writes one watertight PLY surface per frame that io's reader reads back, OBJ and particle
//! exports round-trip, and unreadable or empty meshes and bad file patterns fail with one
//! clear message naming the node, the parameter and the file.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Output;

use floe::io::{read_obj, read_ply_mesh, read_ply_particles, TriMesh};

mod common;
use common::{graphrun, text, ROOT};

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("floe_mesh_nodes_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Writes a graph document into `dir` and returns its path.
fn graph(dir: &Path, name: &str, frames: [i64; 2], nodes: &str, connections: &str) -> PathBuf {
    let doc = format!(
        r#"{{"format": "floe-graph", "version": 1, "fps": 24, "frames": [{}, {}],
            "nodes": [{nodes}], "connections": [{connections}], "terminals": {{"file": "save.path"}}}}"#,
        frames[0], frames[1]
    );
    let p = dir.join(name);
    std::fs::write(&p, doc).unwrap();
    p
}

fn run(graph: &Path, out: &Path) -> Output {
    graphrun(&[
        "run",
        graph.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ])
}

/// Every undirected edge is used by exactly two triangles, once in each direction.
fn assert_watertight(m: &TriMesh) {
    let mut directed: HashMap<(u32, u32), u32> = HashMap::new();
    for t in &m.triangles {
        for k in 0..3 {
            *directed.entry((t[k], t[(k + 1) % 3])).or_default() += 1;
        }
    }
    for (&(a, b), &n) in &directed {
        assert_eq!(n, 1, "directed edge {a}->{b} used {n} times");
        assert!(directed.contains_key(&(b, a)), "edge {a}-{b} is a border");
    }
}

fn volume(m: &TriMesh) -> f64 {
    m.triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| m.positions[i as usize].as_dvec3());
            a.dot(b.cross(c)) / 6.0
        })
        .sum()
}

#[test]
fn mesh_collider_graph_writes_a_watertight_surface_per_frame() {
    let out = temp("example");
    let r = graphrun(&[
        "run",
        "graphs/mesh_collider.json",
        "--frames",
        "0..1",
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(r.status.success(), "{}", text(&r.stderr));
    // The polygonal torus of the asset (1024 triangles) encloses 0.30962 m³.
    let polygonal =
        volume(&read_obj(Path::new(ROOT).join("graphs/assets/torus.obj").as_path()).unwrap());
    assert!((polygonal - 0.30962).abs() < 1e-4, "{polygonal}");
    for f in 0..2 {
        let m = read_ply_mesh(&out.join(format!("surface.{f:04}.ply"))).unwrap();
        assert!(m.triangles.len() > 10_000, "{}", m.triangles.len());
        let normals = m.normals.as_ref().expect("normals written");
        assert!(normals.iter().all(|n| (n.length() - 1.0).abs() < 1e-3));
        assert_watertight(&m);
        let v = volume(&m);
        assert!(
            (v / polygonal - 1.0).abs() < 0.01,
            "frame {f}: volume {v} vs {polygonal}"
        );
    }
    assert!(!out.join("surface.0002.ply").exists());
    let stray = std::fs::read_dir(&out)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .count();
    assert_eq!(stray, 0, "temporary files left");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn sphere_surface_exports_as_obj_with_normals() {
    let dir = temp("obj");
    let g = graph(
        &dir,
        "g.json",
        [3, 4],
        r#"{"id": "band", "type": "tree.sphere_band", "params": {"radius": 0.6, "h0": 0.2, "levels": 2, "band": 2.0}},
           {"id": "surface", "type": "mesh.surface"},
           {"id": "save", "type": "export.mesh", "params": {"file": "meshes/sphere.$F.obj"}}"#,
        r#"{"from": "band.tree", "to": "surface.tree"}, {"from": "surface.mesh", "to": "save.mesh"}"#,
    );
    let out = dir.join("out");
    let r = run(&g, &out);
    assert!(r.status.success(), "{}", text(&r.stderr));
    for f in [3, 4] {
        let m = read_obj(&out.join(format!("meshes/sphere.{f}.obj"))).unwrap();
        assert_watertight(&m);
        let normals = m.normals.as_ref().expect("normals written");
        for (p, n) in m.positions.iter().zip(normals) {
            assert!((p.length() - 0.6).abs() < 0.04, "vertex {p}");
            assert!(n.dot(p.normalize()) > 0.95, "normal {n} at {p}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn particles_export_as_binary_ply_with_attributes() {
    let dir = temp("particles");
    let g = graph(
        &dir,
        "g.json",
        [0, 0],
        r#"{"id": "p", "type": "const.vec3_array", "params": {"value": [[0.0, 0.5, 1.0], [-1.0, 2.0, 3.5]]}},
           {"id": "v", "type": "const.vec3_array", "params": {"value": [[1.0, 0.0, 0.0], [0.0, -2.0, 0.25]]}},
           {"id": "s", "type": "const.float_array", "params": {"value": [0.125, 7.0]}},
           {"id": "save", "type": "export.particles", "params": {"file": "p.$F4.ply", "vector_name": "vel", "scalar_name": "age"}}"#,
        r#"{"from": "p.out", "to": "save.positions"}, {"from": "v.out", "to": "save.vector"}, {"from": "s.out", "to": "save.scalar"}"#,
    );
    let out = dir.join("out");
    let r = run(&g, &out);
    assert!(r.status.success(), "{}", text(&r.stderr));
    let p = read_ply_particles(&out.join("p.0000.ply")).unwrap();
    assert_eq!(p.positions.len(), 2);
    assert_eq!(p.positions[1].to_array(), [-1.0, 2.0, 3.5]);
    assert_eq!(p.vectors.len(), 1);
    assert_eq!(p.vectors[0].0, "vel");
    assert_eq!(p.vectors[0].1[1].to_array(), [0.0, -2.0, 0.25]);
    assert_eq!(p.scalars, vec![("age".to_string(), vec![0.125, 7.0])]);

    // Positions alone (attributes left empty) and a length mismatch.
    let g = graph(
        &dir,
        "bare.json",
        [0, 0],
        r#"{"id": "p", "type": "const.vec3_array", "params": {"value": [[0.0, 0.5, 1.0]]}},
           {"id": "save", "type": "export.particles"}"#,
        r#"{"from": "p.out", "to": "save.positions"}"#,
    );
    assert!(run(&g, &out).status.success());
    let p = read_ply_particles(&out.join("particles.0000.ply")).unwrap();
    assert!(p.vectors.is_empty() && p.scalars.is_empty());
    let g = graph(
        &dir,
        "mismatch.json",
        [0, 0],
        r#"{"id": "p", "type": "const.vec3_array", "params": {"value": [[0.0, 0.5, 1.0]]}},
           {"id": "s", "type": "const.float_array", "params": {"value": [1.0, 2.0]}},
           {"id": "save", "type": "export.particles"}"#,
        r#"{"from": "p.out", "to": "save.positions"}, {"from": "s.out", "to": "save.scalar"}"#,
    );
    let r = run(&g, &out);
    assert!(!r.status.success());
    assert!(
        text(&r.stderr).contains("input scalar: 2 values for 1 positions"),
        "{}",
        text(&r.stderr)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Runs a `collider.mesh` node reading `file` into a tree and returns stderr (the run must
/// fail).
fn mesh_error(dir: &Path, name: &str, file: &str) -> String {
    let g = graph(
        dir,
        name,
        [0, 0],
        &format!(
            r#"{{"id": "obstacle", "type": "collider.mesh", "params": {{"file": "{file}"}}}},
               {{"id": "grid", "type": "collider.to_tree", "params": {{"levels": 2}}}},
               {{"id": "surface", "type": "mesh.surface"}},
               {{"id": "save", "type": "export.mesh"}}"#
        ),
        r#"{"from": "obstacle.collider", "to": "grid.collider"}, {"from": "grid.tree", "to": "surface.tree"},
           {"from": "surface.mesh", "to": "save.mesh"}"#,
    );
    let r = run(&g, &dir.join("out"));
    assert_eq!(r.status.code(), Some(1), "{name}: {}", text(&r.stderr));
    let e = text(&r.stderr);
    assert!(e.contains("obstacle"), "{name}: the node is named: {e}");
    assert!(
        e.contains("parameter file"),
        "{name}: the parameter is named: {e}"
    );
    assert!(e.contains(file), "{name}: the file is named: {e}");
    e
}

#[test]
fn unreadable_and_empty_meshes_are_clear_errors() {
    let dir = temp("errors");
    let missing = dir.join("missing.obj");
    let e = mesh_error(&dir, "missing.json", missing.to_str().unwrap());
    assert!(e.contains("cannot read"), "{e}");

    let empty = dir.join("empty.obj");
    std::fs::write(&empty, "v 0 0 0\nv 1 0 0\nv 0 1 0\n").unwrap();
    let e = mesh_error(&dir, "empty.json", empty.to_str().unwrap());
    assert!(e.contains("no triangles"), "{e}");

    let broken = dir.join("broken.ply");
    std::fs::write(&broken, "ply\nformat ascii 1.0\nelement vertex 3\n").unwrap();
    mesh_error(&dir, "broken.json", broken.to_str().unwrap());

    let stl = dir.join("shape.stl");
    std::fs::write(&stl, "solid x\n").unwrap();
    let e = mesh_error(&dir, "stl.json", stl.to_str().unwrap());
    assert!(e.contains(".obj or .ply"), "{e}");

    // A file pattern escaping the output folder is refused before anything is written.
    let g = graph(
        &dir,
        "escape.json",
        [0, 0],
        r#"{"id": "band", "type": "tree.sphere_band", "params": {"radius": 0.6, "h0": 0.2, "levels": 2}},
           {"id": "surface", "type": "mesh.surface"},
           {"id": "save", "type": "export.mesh", "params": {"file": "../escape.$F4.ply"}}"#,
        r#"{"from": "band.tree", "to": "surface.tree"}, {"from": "surface.mesh", "to": "save.mesh"}"#,
    );
    let r = run(&g, &dir.join("out"));
    assert_eq!(r.status.code(), Some(1));
    let e = text(&r.stderr);
    assert!(e.contains("save") && e.contains("parameter file"), "{e}");
    assert!(!dir.join("escape.0000.ply").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// An axis-aligned cube of half size 0.3 as OBJ text (outward triangles).
fn cube_obj() -> String {
    let mut s = String::new();
    for z in [-0.3, 0.3] {
        for y in [-0.3, 0.3] {
            for x in [-0.3, 0.3] {
                s += &format!("v {x} {y} {z}\n");
            }
        }
    }
    // Vertex k = x + 2y + 4z (1-based in OBJ); two triangles per face, counter-clockwise
    // seen from outside.
    for [a, b, c, d] in [
        [1, 3, 4, 2], // z-
        [5, 6, 8, 7], // z+
        [1, 2, 6, 5], // y-
        [3, 7, 8, 4], // y+
        [1, 5, 7, 3], // x-
        [2, 4, 8, 6], // x+
    ] {
        s += &format!("f {a} {b} {c}\nf {a} {c} {d}\n");
    }
    s
}

#[test]
fn mesh_paths_are_relative_to_the_graph_file() {
    let dir = temp("relative");
    let graphs = dir.join("graphs");
    let elsewhere = dir.join("elsewhere");
    std::fs::create_dir_all(graphs.join("assets")).unwrap();
    std::fs::create_dir_all(&elsewhere).unwrap();
    std::fs::write(graphs.join("assets/cube.obj"), cube_obj()).unwrap();
    let g = graph(
        &graphs,
        "scene.json",
        [0, 0],
        r#"{"id": "obstacle", "type": "collider.mesh", "params": {"file": "assets/cube.obj"}},
           {"id": "grid", "type": "collider.to_tree", "params": {"levels": 2}},
           {"id": "surface", "type": "mesh.surface"},
           {"id": "save", "type": "export.mesh"}"#,
        r#"{"from": "obstacle.collider", "to": "grid.collider"}, {"from": "grid.tree", "to": "surface.tree"},
           {"from": "surface.mesh", "to": "save.mesh"}"#,
    );
    let run_from = |cwd: &Path, graph: &str, out: &Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_graphrun"))
            .current_dir(cwd)
            .args(["run", graph, "--out", out.to_str().unwrap(), "--quiet"])
            .output()
            .expect("graphrun starts")
    };
    // From another working directory, by absolute and by relative graph path.
    for (k, path) in [g.to_str().unwrap(), "../graphs/scene.json"]
        .iter()
        .enumerate()
    {
        let out = dir.join(format!("out{k}"));
        let r = run_from(&elsewhere, path, &out);
        assert!(r.status.success(), "{path}: {}", text(&r.stderr));
        let written: Vec<PathBuf> = std::fs::read_dir(&out)
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .collect();
        assert_eq!(written.len(), 1, "{written:?}");
        let m = read_ply_mesh(&written[0])
            .or_else(|_| read_obj(&written[0]))
            .unwrap();
        assert_watertight(&m);
        // The meshed cube encloses about 0.6³.
        let v = volume(&m);
        assert!((v / 0.216 - 1.0).abs() < 0.05, "{path}: volume {v}");
    }
    // A mesh next to the working directory but not next to the graph is not found.
    std::fs::remove_file(graphs.join("assets/cube.obj")).unwrap();
    std::fs::create_dir_all(elsewhere.join("assets")).unwrap();
    std::fs::write(elsewhere.join("assets/cube.obj"), cube_obj()).unwrap();
    let r = run_from(&elsewhere, g.to_str().unwrap(), &dir.join("out_missing"));
    assert_eq!(r.status.code(), Some(1), "{}", text(&r.stderr));
    let e = text(&r.stderr);
    assert!(e.contains("cannot read") && e.contains("cube.obj"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

//! The tile tree and colliders in graphs: `graphs/adaptive_sphere.json` builds a band tree per
//! frame, its samples match the analytic distance, counts do not depend on the thread count,
//! and a bad channel name fails the sampling node with a message naming it;
//! `graphs/spinning_torus.json` keeps the analytic volume and area of a moving torus and
//! reports its material velocity.

use std::path::PathBuf;

mod common;
use common::graphrun;

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("floe_tree_graph_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn values(path: PathBuf) -> Vec<f64> {
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).expect("frame file")).unwrap();
    doc["value"]
        .as_array()
        .expect("an array")
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect()
}

#[test]
fn adaptive_sphere_samples_the_distance_and_counts_do_not_depend_on_threads() {
    let mut stdouts = Vec::new();
    let mut previews = Vec::new();
    for threads in ["1", "2"] {
        let dir = temp(&format!("t{threads}"));
        let out = graphrun(&[
            "run",
            "graphs/adaptive_sphere.json",
            "--frames",
            "0..1",
            "--quiet",
            "--threads",
            threads,
            "--out",
            dir.to_str().unwrap(),
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        // Frame 0: radius 0.5 around (0.1, 0.2, 0.3); the probes lie on the line y=0.2, z=0.3.
        let xs = [-2.0, -1.0, -0.4, 0.1, 0.6, 1.1, 1.6, 2.1];
        let linear = values(dir.join("sdf_linear.0000.json"));
        let quadratic = values(dir.join("sdf_quadratic.0000.json"));
        assert_eq!(linear.len(), xs.len());
        for (k, &x) in xs.iter().enumerate() {
            let exact = (x - 0.1f64).abs() - 0.5;
            // Near the surface the tree is at its finest level (8 mm): the error is tiny.
            let tol = if exact.abs() < 0.02 { 1e-3 } else { 0.15 };
            assert!(
                (linear[k] - exact).abs() < tol,
                "x {x}: linear {} vs {exact}",
                linear[k]
            );
            assert!(
                (quadratic[k] - exact).abs() < tol,
                "x {x}: quadratic {} vs {exact}",
                quadratic[k]
            );
        }
        let png = std::fs::read(dir.join("slice.0000.png")).expect("preview written");
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        assert_eq!(
            &png[16..24],
            &[0, 0, 1, 224, 0, 0, 1, 224],
            "480×480 (a square domain)"
        );
        previews.push(png);
        let csv = std::fs::read_to_string(dir.join("stats.csv")).expect("stats table");
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(
            lines[0],
            "frame,time,leaf_voxels_level0,leaf_voxels_level1,leaf_voxels_level2,leaf_voxels_level3"
        );
        assert_eq!(lines.len(), 3, "a row per frame: {csv}");
        for (k, l) in lines[1..].iter().enumerate() {
            let cells: Vec<f64> = l.split(',').map(|c| c.parse().unwrap()).collect();
            assert_eq!(cells[0], k as f64);
            assert!((cells[1] - k as f64 / 24.0).abs() < 1e-12);
            assert!(cells[2..].iter().all(|&v| v > 0.0), "{l}");
        }
        let levels = values(dir.join("voxels_per_level.0000.json"));
        assert_eq!(levels.len(), 4, "{levels:?}");
        assert!(
            levels[3] > levels[2],
            "the finest level holds most voxels: {levels:?}"
        );
        stdouts.push(graphrun(&[
            "run",
            "graphs/adaptive_sphere.json",
            "--frames",
            "3",
            "--threads",
            threads,
            "--terminal",
            "tiles",
            "--terminal",
            "bytes",
            "--out",
            dir.to_str().unwrap(),
        ]));
        let _ = std::fs::remove_dir_all(&dir);
    }
    let a = String::from_utf8_lossy(&stdouts[0].stdout).into_owned();
    let b = String::from_utf8_lossy(&stdouts[1].stdout).into_owned();
    let line = |s: &str| {
        s.lines()
            .find(|l| l.starts_with("frame 3:"))
            .map(str::to_owned)
    };
    assert!(line(&a).is_some(), "{a}");
    assert_eq!(line(&a), line(&b));
    assert!(
        previews[0] == previews[1],
        "the preview depends on the thread count"
    );
}

/// Runs frame 0 of the main graph with one `--set` override that must fail; the message must
/// contain every needle.
fn fails_with(name: &str, set: &str, needles: &[&str]) {
    let dir = temp(name);
    let out = graphrun(&[
        "run",
        "graphs/adaptive_sphere.json",
        "--frames",
        "0",
        "--quiet",
        "--set",
        set,
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    for n in needles {
        assert!(err.contains(n), "expected {n:?} in: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn sampling_a_missing_channel_names_the_node_and_the_channel() {
    fails_with(
        "bad_channel",
        "linear.channel=velocity",
        &["linear", "tree.sample", "velocity"],
    );
}

#[test]
fn a_stats_table_with_too_few_column_names_names_the_node_and_the_counts() {
    fails_with(
        "bad_columns",
        r#"level_names.value=["a","b","c"]"#,
        &["write_stats", "3 names but 4 values"],
    );
}

#[test]
fn a_bad_preview_axis_names_the_node_and_the_parameter() {
    fails_with("bad_axis", "preview.axis=w", &["preview", "axis"]);
}

fn terminal(stdout: &str, frame: u32, name: &str) -> f64 {
    let line = stdout
        .lines()
        .find(|l| l.starts_with(&format!("frame {frame}:")))
        .unwrap_or_else(|| panic!("no frame {frame} line in {stdout}"));
    let at = line.find(&format!(" {name}=")).expect("terminal printed") + name.len() + 2;
    line[at..]
        .split_whitespace()
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

#[test]
fn a_moving_torus_keeps_its_volume_and_area_and_reports_its_velocity() {
    let dir = temp("torus");
    let out = graphrun(&[
        "run",
        "graphs/spinning_torus.json",
        "--frames",
        "0..12",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let (major, minor) = (0.5f64, 0.15f64);
    let pi2 = std::f64::consts::PI.powi(2);
    let (volume, area) = (2.0 * pi2 * major * minor * minor, 4.0 * pi2 * major * minor);
    for frame in [0, 6, 12] {
        let v = terminal(&stdout, frame, "volume");
        let a = terminal(&stdout, frame, "area");
        assert!(
            (v / volume - 1.0).abs() < 0.01,
            "frame {frame}: volume {v} vs {volume}"
        );
        assert!(
            (a / area - 1.0).abs() < 0.01,
            "frame {frame}: area {a} vs {area}"
        );
    }
    // Frame 12 (t = 0.5 s): the centre has drifted to the origin; ω = (π, 0, 0) rad/s.
    let doc: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("probe_velocity.0012.json")).unwrap(),
    )
    .unwrap();
    let v = |k: usize, c: usize| doc["value"][k][c].as_f64().unwrap();
    let half_pi = std::f64::consts::FRAC_PI_2;
    assert!(
        (v(1, 0) - 0.4).abs() < 1e-9 && (v(1, 2) - half_pi).abs() < 1e-5,
        "{doc}"
    );
    assert!((v(2, 1) + half_pi).abs() < 1e-5, "{doc}");
    let _ = std::fs::remove_dir_all(&dir);
}

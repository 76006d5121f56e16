//! Tile-tree operators: build an adaptive tree around a shape, report its statistics, sample
//! its channels. They adapt graph values to `crate::tree` calls and hold no algorithm of
//! their own; a tree travels between nodes as an `Arc` engine value of kind `tree`.

use std::sync::Arc;

use super::{engine_input, Op};
use crate::graph::{
    EngineKind, EngineValue, Inputs, NodeError, NodeSpec, PortSpec, PortType, Value,
};
use crate::math::{DVec3, I64Vec3, Interp};
use crate::tree::{ChannelSpec, Restriction, TileTree, TreeSpec};

/// The most level-0 tiles `tree.sphere_band` allocates: past this a graph almost certainly
/// has its units wrong (radius in cm, h0 in m), and the user gets an error instead of a
/// machine out of memory.
const MAX_ROOT_TILES: i64 = 1 << 20;

pub(super) fn tree_input<'a>(i: &'a Inputs<'_>, idx: usize) -> Result<&'a TileTree, NodeError> {
    engine_input::<TileTree>(i, idx, "a tile tree")
}

/// The ports of a node that reads a level set: the tree input and the channel parameter
/// (default `sdf`), added first so the node's own ports follow.
pub(super) fn level_set_ports(spec: NodeSpec) -> NodeSpec {
    spec.input(
        PortSpec::new("tree", PortType::Engine(EngineKind::Tree))
            .required()
            .doc("the tree"),
    )
    .param(
        PortSpec::new("channel", PortType::String)
            .default_value("sdf")
            .doc("name of the f32 level-set channel"),
    )
}

fn interp_param(name: &str) -> Result<Interp, NodeError> {
    match name {
        "injection" => Ok(Interp::Injection),
        "linear" => Ok(Interp::Linear),
        "quadratic" => Ok(Interp::Quadratic),
        other => Err(NodeError::new(format!(
            "parameter interpolation: expected \"injection\", \"linear\" or \"quadratic\", got \"{other}\""
        ))),
    }
}

fn count(n: usize) -> Value {
    Value::Int(n as i64)
}

/// The level-0 tile coordinates (tiles of `5 h0`, origin at 0) covering the box `lo..hi`,
/// refusing more than [`MAX_ROOT_TILES`].
pub(super) fn roots_covering(lo: DVec3, hi: DVec3, h0: f64) -> Result<Vec<I64Vec3>, NodeError> {
    let tile = 5.0 * h0;
    let (a, b) = ((lo / tile).floor(), (hi / tile).floor());
    let n = (b - a + DVec3::ONE).max(DVec3::ZERO);
    let total = n.x * n.y * n.z;
    if !total.is_finite() || total > MAX_ROOT_TILES as f64 {
        return Err(NodeError::new(format!(
            "the box {lo}..{hi} with h0 {h0} needs {total:.0} level-0 tiles (limit {MAX_ROOT_TILES}): raise h0"
        )));
    }
    let (a, b) = (a.as_i64vec3(), b.as_i64vec3());
    let mut roots = Vec::with_capacity(total as usize);
    for z in a.z..=b.z {
        for y in a.y..=b.y {
            for x in a.x..=b.x {
                roots.push(I64Vec3::new(x, y, z));
            }
        }
    }
    Ok(roots)
}

/// Builds the band tree of a sphere: level-0 tiles cover the sphere's bounding box grown by
/// the band; a voxel is refined when the band around the surface reaches into it.
pub fn sphere_band_tree(
    centre: DVec3,
    radius: f64,
    h0: f64,
    levels: u8,
    band: f64,
) -> Result<TileTree, NodeError> {
    let spec = TreeSpec::new(DVec3::ZERO, h0, levels).map_err(|e| NodeError::new(e.to_string()))?;
    let reach = radius + band * h0;
    let roots = roots_covering(
        centre - DVec3::splat(reach),
        centre + DVec3::splat(reach),
        h0,
    )?;
    let sdf = move |p: DVec3| (p - centre).length() - radius;
    // A voxel touches the band when its centre is within band + half a diagonal of the surface.
    let mut tree = TileTree::build(spec, &roots, |v| {
        sdf(v.centre).abs() < (band + 0.87) * v.size
    })
    .map_err(|e| NodeError::new(e.to_string()))?;
    tree.add_channel(ChannelSpec::new(
        "sdf",
        reach as f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .map_err(|e| NodeError::new(e.to_string()))?;
    tree.fill(|p| sdf(p) as f32, "sdf")
        .map_err(|e| NodeError::new(e.to_string()))?;
    Ok(tree)
}

/// The parameters every band-tree builder shares (`h0`, `levels`, `band`, in this order) and
/// its `tree` output.
pub(super) fn band_tree_ports(spec: NodeSpec, h0: f64, min_band: f64) -> NodeSpec {
    spec.param(
        PortSpec::new("h0", PortType::Float)
            .default_value(h0)
            .range(1e-6, 1e6)
            .doc("voxel size at level 0, the coarsest (m); level l has h0 / 5^l"),
    )
    .param(
        PortSpec::new("levels", PortType::Int)
            .default_value(3i64)
            .range(1.0, 8.0)
            .doc("number of levels; the finest voxel is h0 / 5^(levels-1)"),
    )
    .param(
        PortSpec::new("band", PortType::Float)
            .default_value(2.0)
            .range(min_band, 100.0)
            .doc("half-width of the refined band around the surface, in voxels of each level"),
    )
    .output(PortSpec::new("tree", PortType::Engine(EngineKind::Tree)).doc("the tree"))
}

pub(super) fn ops(out: &mut Vec<Op>) {
    let band = NodeSpec::new(
        "tree.sphere_band",
        "tree",
        "Builds an adaptive tile tree refined in a band around a sphere, down to the finest \
         level, with its exact signed distance in the f32 channel `sdf` at every voxel of \
         every level (level of detail).",
    )
    .input(
        PortSpec::new("centre", PortType::Vec3)
            .default_value(DVec3::ZERO)
            .doc("sphere centre (m)"),
    )
    .input(
        PortSpec::new("radius", PortType::Float)
            .default_value(1.0)
            .range(1e-6, 1e6)
            .doc("sphere radius (m)"),
    );
    let band = band_tree_ports(band, 0.25, 0.0);
    out.push(Op::new(band, |_, i| {
        let tree = sphere_band_tree(
            i.vec3(0)?,
            i.float(1)?,
            i.param_float(0)?,
            i.param_int(1)? as u8,
            i.param_float(2)?,
        )?;
        Ok(vec![Value::Engine(EngineValue::new(
            EngineKind::Tree,
            tree,
        ))])
    }));

    let stats = NodeSpec::new(
        "tree.stats",
        "tree",
        "Counts of a tile tree: tiles, voxels and leaf voxels (in total and per level, \
         coarsest first) and the bytes held by its topology and all its channels.",
    )
    .input(
        PortSpec::new("tree", PortType::Engine(EngineKind::Tree))
            .required()
            .doc("the tree"),
    )
    .output(PortSpec::new("tiles", PortType::Int).doc("tiles of all levels"))
    .output(PortSpec::new("voxels", PortType::Int).doc("voxels of all levels (LOD included)"))
    .output(PortSpec::new("leaf_voxels", PortType::Int).doc("voxels without a child tile"))
    .output(PortSpec::new("voxels_per_level", PortType::IntArray).doc("voxels per level"))
    .output(PortSpec::new("leaf_voxels_per_level", PortType::IntArray).doc("leaf voxels per level"))
    .output(PortSpec::new("bytes", PortType::Int).doc("topology plus all channels"))
    .output(PortSpec::new("topology_bytes", PortType::Int).doc("topology alone"));
    out.push(Op::new(stats, |_, i| {
        let tree = tree_input(&i, 0)?;
        let levels = tree.level_stats();
        let mem = tree.memory();
        let per = |f: fn(&crate::tree::LevelStats) -> usize| {
            Value::IntArray(Arc::new(levels.iter().map(|l| f(l) as i64).collect()))
        };
        Ok(vec![
            count(levels.iter().map(|l| l.tiles).sum()),
            count(levels.iter().map(|l| l.voxels).sum()),
            count(levels.iter().map(|l| l.leaf_voxels).sum()),
            per(|l| l.voxels),
            per(|l| l.leaf_voxels),
            count(mem.total),
            count(mem.topology),
        ])
    }));

    let sample = NodeSpec::new(
        "tree.sample",
        "tree",
        "Samples an f32 channel of a tile tree at points: linear (C⁰) or quadratic B-spline \
         (C¹) interpolation, continuous across resolution jumps, or the leaf voxel's value \
         (injection). Points outside the tree give the channel's background value.",
    )
    .input(
        PortSpec::new("tree", PortType::Engine(EngineKind::Tree))
            .required()
            .doc("the tree"),
    )
    .input(
        PortSpec::new("points", PortType::Vec3Array)
            .required()
            .doc("sample positions (m)"),
    )
    .param(
        PortSpec::new("channel", PortType::String)
            .default_value("sdf")
            .doc("name of an f32 channel"),
    )
    .param(
        PortSpec::new("interpolation", PortType::String)
            .default_value("linear")
            .doc("\"linear\", \"quadratic\" or \"injection\""),
    )
    .output(PortSpec::new("values", PortType::FloatArray).doc("one value per point"));
    out.push(Op::new(sample, |_, i| {
        let tree = tree_input(&i, 0)?;
        let points = match i.get(1)? {
            Value::Vec3Array(p) => p.clone(),
            other => {
                return Err(NodeError::new(format!(
                    "input points: expected vec3[], got {}",
                    other.port_type()
                )))
            }
        };
        let channel = i.param_string(0)?;
        let kind = interp_param(&i.param_string(1)?)?;
        let mut acc = tree
            .accessor::<f32>(&channel)
            .map_err(|e| NodeError::new(format!("parameter channel \"{channel}\": {e}")))?;
        let values = points.iter().map(|&p| acc.sample(p, kind) as f64).collect();
        Ok(vec![Value::FloatArray(Arc::new(values))])
    }));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sphere_band_refines_only_near_the_surface() {
        let tree = sphere_band_tree(DVec3::ZERO, 1.0, 0.25, 3, 2.0).unwrap();
        let levels = tree.level_stats();
        assert_eq!(levels.len(), 3);
        assert!(levels[2].tiles > 0, "{levels:?}");
        // Finest tiles hug the surface: every finest voxel centre lies within the band.
        let finest = 0.25 / 25.0;
        let mut acc = tree.accessor::<f32>("sdf").unwrap();
        for &p in &[DVec3::new(1.0, 0.0, 0.0), DVec3::new(0.0, -0.999, 0.01)] {
            let (tile, _) = acc.locate(p).unwrap();
            assert_eq!(tile.level, 2, "surface point {p} not at the finest level");
            assert!((acc.sample(p, Interp::Linear) as f64 - (p.length() - 1.0)).abs() < finest);
        }
        let (deep, _) = acc.locate(DVec3::ZERO).unwrap();
        assert_eq!(deep.level, 0, "the sphere's centre stays coarse");
    }

    #[test]
    fn absurd_sizes_are_errors_not_allocations() {
        let e = sphere_band_tree(DVec3::ZERO, 1e5, 1e-3, 3, 2.0).unwrap_err();
        assert!(e.0.contains("raise h0"), "{e}");
    }
}

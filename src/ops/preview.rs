//! The preview node: a PNG per frame of a slice through a tile tree, voxels shaded by level,
//! liquid and solids drawn (`io::preview` renders; this adapts graph values to it).

use super::collider::colliders_input;
use super::write::frame_path;
use super::{tree::tree_input, Op};
use crate::graph::{EngineKind, NodeError, NodeSpec, PortSpec, PortType, Value};
use crate::io::preview::{render_slice, SliceView, SolidSdf};
use crate::io::{png_to_bytes, write_atomic};

pub(super) fn ops(out: &mut Vec<Op>) {
    let spec = NodeSpec::new(
        "preview.slice",
        "preview",
        "Writes a PNG of an axis-aligned slice through a tile tree: every leaf voxel shaded by \
         its level (coarse = blue, fine = warm, a checker of each voxel's own size), voxel \
         borders where they are at least 4 pixels apart, an optional liquid level set tinted \
         blue with its surface in white, and optional colliders (one or a collider group) in grey \
         with a black outline. \
         The slice spans the tree's level-0 tiles.",
    )
    .input(
        PortSpec::new("tree", PortType::Engine(EngineKind::Tree))
            .required()
            .doc("the tree to draw"),
    )
    .input(
        PortSpec::new("collider", PortType::Engine(EngineKind::Collider))
            .doc("a collider or collider group to draw at the current time (optional)"),
    )
    .param(
        PortSpec::new("channel", PortType::String)
            .default_value("")
            .doc("f32 level-set channel drawn as liquid (negative inside); empty for none"),
    )
    .param(
        PortSpec::new("axis", PortType::String)
            .default_value("z")
            .doc("axis normal to the slice: \"x\", \"y\" or \"z\""),
    )
    .param(
        PortSpec::new("position", PortType::Float)
            .default_value(0.0)
            .doc("world coordinate of the slice along the axis (m)"),
    )
    .param(
        PortSpec::new("width", PortType::Int)
            .default_value(512i64)
            .range(8.0, 8192.0)
            .doc("image width in pixels; the height follows the slice's aspect ratio"),
    )
    .param(
        PortSpec::new("name", PortType::String)
            .default_value("preview")
            .doc("file name stem; the file is <out>/<name>.<frame, 4 digits>.png"),
    )
    .output(PortSpec::new("path", PortType::String).doc("the file written"))
    .side_effect()
    .time_dependent();
    out.push(Op::new(spec, |ctx, i| {
        let tree = tree_input(&i, 0)?;
        let colliders = colliders_input(&i, 1, "collider", "input collider")?;
        let channel = i.param_string(0)?;
        let axis = match &*i.param_string(1)? {
            "x" => 0,
            "y" => 1,
            "z" => 2,
            other => {
                return Err(NodeError::new(format!(
                    "parameter axis: expected \"x\", \"y\" or \"z\", got \"{other}\""
                )))
            }
        };
        let width = i.param_int(3)?;
        let view = SliceView::covering(tree, axis, i.param_float(2)?, width.clamp(8, 8192) as u32)
            .map_err(|e| NodeError::new(format!("input tree: {e}")))?;
        let path = frame_path(ctx, &i.param_string(4)?, "png")?;
        let time = ctx.time;
        let sdfs: Vec<_> = colliders
            .iter()
            .map(|e| {
                let c = e.collider.at(time);
                move |p| c.distance(p)
            })
            .collect();
        let solids: Vec<SolidSdf<'_>> = sdfs.iter().map(|f| f as SolidSdf<'_>).collect();
        let liquid = (!channel.is_empty()).then_some(&*channel);
        let img = render_slice(tree, &view, liquid, &solids).map_err(|e| {
            NodeError::new(if liquid.is_some() && e.contains(&*channel) {
                format!("parameter channel: {e}")
            } else {
                e
            })
        })?;
        let bytes = png_to_bytes(&img).map_err(NodeError::new)?;
        write_atomic(&path, &bytes)
            .map_err(|e| NodeError::new(format!("{}: {e}", path.display())))?;
        Ok(vec![Value::string(path.to_string_lossy())])
    }));
}

//! Writers: terminals that write one frame-numbered file per frame into the output folder,
//! atomically (a temporary file in the same folder, then a rename), so an interrupted run
//! never leaves a half-written frame.

use std::path::PathBuf;

use super::Op;
use crate::graph::{EvalContext, NodeError, NodeSpec, PortSpec, PortType, Value};
use crate::io::write_atomic;

pub(super) fn frame_path(
    ctx: &EvalContext<'_>,
    name: &str,
    ext: &str,
) -> Result<PathBuf, NodeError> {
    let ok = |s: &str| {
        !s.is_empty()
            && !s.starts_with('.')
            && s.chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
    };
    if !ok(name) || !ok(ext) {
        return Err(NodeError::new(format!(
            "file name \"{name}\" / extension \"{ext}\" may use only letters, digits, '_', '-', '.'"
        )));
    }
    Ok(ctx.out_dir.join(format!("{name}.{:04}.{ext}", ctx.frame)))
}

fn name_param(default: &str) -> PortSpec {
    PortSpec::new("name", PortType::String)
        .default_value(default)
        .doc("file name stem; the file is <out>/<name>.<frame, 4 digits>.<extension>")
}

pub(super) fn ops(out: &mut Vec<Op>) {
    let text = NodeSpec::new(
        "io.write_text",
        "io",
        "Writes the text to a frame-numbered file.",
    )
    .input(
        PortSpec::new("text", PortType::String)
            .required()
            .doc("file content"),
    )
    .param(name_param("text"))
    .param(
        PortSpec::new("extension", PortType::String)
            .default_value("txt")
            .doc("file extension"),
    )
    .output(PortSpec::new("path", PortType::String).doc("the file written"))
    .side_effect();
    out.push(Op::new(text, |ctx, i| {
        let path = frame_path(ctx, &i.param_string(0)?, &i.param_string(1)?)?;
        let mut body = i.string(0)?.to_string();
        if !body.ends_with('\n') {
            body.push('\n');
        }
        write_atomic(&path, body.as_bytes())
            .map_err(|e| NodeError::new(format!("{}: {e}", path.display())))?;
        Ok(vec![Value::string(path.to_string_lossy())])
    }));

    let json = NodeSpec::new(
        "io.write_json",
        "io",
        "Writes {\"frame\", \"time\", \"node\", \"type\", \"value\"} as JSON to a frame-numbered file.",
    )
    .input(PortSpec::new("value", PortType::Any).required().doc("value to write"))
    .param(name_param("value"))
    .output(PortSpec::new("path", PortType::String).doc("the file written"))
    .side_effect();
    out.push(Op::new(json, |ctx, i| {
        let path = frame_path(ctx, &i.param_string(0)?, "json")?;
        let v = i.get(0)?;
        let doc = serde_json::json!({
            "frame": ctx.frame,
            "time": ctx.time,
            "node": ctx.node_id,
            "type": v.port_type().name(),
            "value": v.to_plain_json(),
        });
        let mut body =
            serde_json::to_vec_pretty(&doc).map_err(|e| NodeError::new(e.to_string()))?;
        body.push(b'\n');
        write_atomic(&path, &body)
            .map_err(|e| NodeError::new(format!("{}: {e}", path.display())))?;
        Ok(vec![Value::string(path.to_string_lossy())])
    }));
}

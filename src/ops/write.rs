//! Writers: terminals that write one frame-numbered file per frame into the output folder,
//! atomically (a temporary file in the same folder, then a rename), so an interrupted run
//! never leaves a half-written frame; and `io.write_csv`, one table with a row per frame.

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

    let csv = NodeSpec::new(
        "io.write_csv",
        "io",
        "Writes a table with one row per frame to <out>/<name>.csv: a `frame` and a `time` \
         column, then one column per name. Each frame's row replaces that frame's row if the file \
         already holds one with the same header (rows stay sorted by frame); a file with another \
         header is replaced. The file is rewritten atomically every frame.",
    )
    .input(
        PortSpec::new("columns", PortType::StringArray)
            .required()
            .doc("column names (letters, digits, '_', '-', '.')"),
    )
    .input(
        PortSpec::new("values", PortType::FloatArray)
            .required()
            .doc("one value per column"),
    )
    .param(
        PortSpec::new("name", PortType::String)
            .default_value("stats")
            .doc("file name stem; the file is <out>/<name>.csv"),
    )
    .output(PortSpec::new("path", PortType::String).doc("the file written"))
    .side_effect();
    out.push(Op::new(csv, |ctx, i| {
        let Value::StringArray(cols) = i.get(0)? else {
            return Err(NodeError::new("input columns: expected string[]"));
        };
        let Value::FloatArray(vals) = i.get(1)? else {
            return Err(NodeError::new("input values: expected float[]"));
        };
        if cols.len() != vals.len() {
            return Err(NodeError::new(format!(
                "inputs columns and values: {} names but {} values",
                cols.len(),
                vals.len()
            )));
        }
        let ok = |c: &str| {
            !c.is_empty()
                && c.chars()
                    .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
        };
        if let Some(bad) = cols
            .iter()
            .find(|c| !ok(c) || *c == "frame" || *c == "time")
        {
            return Err(NodeError::new(format!(
                "input columns: \"{bad}\" is not a column name (letters, digits, '_', '-', '.'; \
                 not \"frame\" or \"time\")"
            )));
        }
        let stem = i.param_string(0)?;
        let path = frame_path(ctx, &stem, "csv")?.with_file_name(format!("{stem}.csv"));
        let header = std::iter::once("frame")
            .chain(std::iter::once("time"))
            .chain(cols.iter().map(String::as_str))
            .collect::<Vec<_>>()
            .join(",");
        let mut row = format!("{},{}", ctx.frame, ctx.time);
        for v in vals.iter() {
            // Shortest round-trip form; non-finite values as the words CSV readers accept.
            row.push(',');
            row.push_str(&if v.is_finite() {
                format!("{v}")
            } else if v.is_nan() {
                "nan".into()
            } else if *v > 0.0 {
                "inf".into()
            } else {
                "-inf".into()
            });
        }
        let mut rows: Vec<(i64, String)> = match std::fs::read_to_string(&path) {
            Ok(text) if text.lines().next() == Some(header.as_str()) => text
                .lines()
                .skip(1)
                .filter_map(|l| Some((l.split(',').next()?.parse::<i64>().ok()?, l.to_string())))
                .filter(|(f, _)| *f != ctx.frame)
                .collect(),
            _ => Vec::new(),
        };
        rows.push((ctx.frame, row));
        rows.sort_by_key(|r| r.0);
        let mut body = header;
        body.push('\n');
        for (_, r) in rows {
            body.push_str(&r);
            body.push('\n');
        }
        write_atomic(&path, body.as_bytes())
            .map_err(|e| NodeError::new(format!("{}: {e}", path.display())))?;
        Ok(vec![Value::string(path.to_string_lossy())])
    }));
}

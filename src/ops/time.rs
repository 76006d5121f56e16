//! Frame and time.

use super::Op;
use crate::graph::{NodeSpec, PortSpec, PortType, Value};

pub(super) fn ops(out: &mut Vec<Op>) {
    let frame = NodeSpec::new("time.frame", "time", "The current frame number.")
        .output(PortSpec::new("out", PortType::Int).doc("frame"))
        .time_dependent();
    out.push(Op::new(frame, |ctx, _| Ok(vec![Value::Int(ctx.frame)])));

    let seconds = NodeSpec::new(
        "time.seconds",
        "time",
        "The current time in seconds (frame / fps).",
    )
    .output(PortSpec::new("out", PortType::Float).doc("time in seconds"))
    .time_dependent();
    out.push(Op::new(seconds, |ctx, _| Ok(vec![Value::Float(ctx.time)])));

    // The frame length depends on the document's fps only, so it is static.
    let dt = NodeSpec::new(
        "time.dt",
        "time",
        "The length of a frame in seconds (1 / fps).",
    )
    .output(PortSpec::new("out", PortType::Float).doc("seconds per frame"));
    out.push(Op::new(dt, |ctx, _| Ok(vec![Value::Float(1.0 / ctx.fps)])));
}

//! Constants of every basic type: the parameter `value` on the output `out`.

use std::sync::Arc;

use glam::DVec3;

use super::Op;
use crate::graph::{NodeSpec, PortSpec, PortType, Value};

fn constant(name: &str, ty: PortType, default: Value, doc: &str) -> Op {
    let spec = NodeSpec::new(name, "constant", doc)
        .param(
            PortSpec::new("value", ty)
                .default_value(default)
                .doc("the constant"),
        )
        .output(PortSpec::new("out", ty).doc("the value"));
    Op::new(spec, |_, i| Ok(vec![i.param(0)?.clone()]))
}

pub(super) fn ops(out: &mut Vec<Op>) {
    out.push(constant(
        "const.bool",
        PortType::Bool,
        Value::Bool(false),
        "A bool constant.",
    ));
    out.push(constant(
        "const.int",
        PortType::Int,
        Value::Int(0),
        "An int constant.",
    ));
    out.push(constant(
        "const.float",
        PortType::Float,
        Value::Float(0.0),
        "A float constant.",
    ));
    out.push(constant(
        "const.vec3",
        PortType::Vec3,
        Value::Vec3(DVec3::ZERO),
        "A vec3 constant (`[x, y, z]`, or one number for all three).",
    ));
    out.push(constant(
        "const.string",
        PortType::String,
        Value::string(""),
        "A string constant.",
    ));
    out.push(constant(
        "const.bool_array",
        PortType::BoolArray,
        Value::BoolArray(Arc::default()),
        "A bool[] constant.",
    ));
    out.push(constant(
        "const.int_array",
        PortType::IntArray,
        Value::IntArray(Arc::default()),
        "An int[] constant.",
    ));
    out.push(constant(
        "const.float_array",
        PortType::FloatArray,
        Value::FloatArray(Arc::default()),
        "A float[] constant.",
    ));
    out.push(constant(
        "const.vec3_array",
        PortType::Vec3Array,
        Value::Vec3Array(Arc::default()),
        "A vec3[] constant (`[[x, y, z], ...]`).",
    ));
    out.push(constant(
        "const.string_array",
        PortType::StringArray,
        Value::StringArray(Arc::default()),
        "A string[] constant.",
    ));
}

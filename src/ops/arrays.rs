//! Array operations. `push` mutates in place when it holds the only reference
//! (`Arc::make_mut`), so an array grown by feedback over many frames is never copied.

use std::sync::Arc;

use glam::DVec3;

use super::Op;
use crate::graph::{NodeError, NodeSpec, PortSpec, PortType, Value};

fn fa_in() -> PortSpec {
    PortSpec::new("array", PortType::FloatArray)
        .default_value(Value::FloatArray(Arc::default()))
        .doc("the array")
}

pub(super) fn ops(out: &mut Vec<Op>) {
    let push = NodeSpec::new(
        "array.float_push",
        "array",
        "The array with `value` appended.",
    )
    .input(fa_in())
    .input(
        PortSpec::new("value", PortType::Float)
            .default_value(0.0)
            .doc("value to append"),
    )
    .output(PortSpec::new("out", PortType::FloatArray).doc("the longer array"));
    out.push(Op::new(push, |_, mut i| {
        let x = i.float(1)?;
        match i.take(0)? {
            Value::FloatArray(mut a) => {
                Arc::make_mut(&mut a).push(x);
                Ok(vec![Value::FloatArray(a)])
            }
            other => Err(NodeError::new(format!(
                "expected float[], got {}",
                other.port_type()
            ))),
        }
    }));

    let push3 = NodeSpec::new(
        "array.vec3_push",
        "array",
        "The array with `value` appended.",
    )
    .input(
        PortSpec::new("array", PortType::Vec3Array)
            .default_value(Value::Vec3Array(Arc::default()))
            .doc("the array"),
    )
    .input(
        PortSpec::new("value", PortType::Vec3)
            .default_value(DVec3::ZERO)
            .doc("value to append"),
    )
    .output(PortSpec::new("out", PortType::Vec3Array).doc("the longer array"));
    out.push(Op::new(push3, |_, mut i| {
        let x = i.vec3(1)?;
        match i.take(0)? {
            Value::Vec3Array(mut a) => {
                Arc::make_mut(&mut a).push(x);
                Ok(vec![Value::Vec3Array(a)])
            }
            other => Err(NodeError::new(format!(
                "expected vec3[], got {}",
                other.port_type()
            ))),
        }
    }));

    let sum = NodeSpec::new(
        "array.float_sum",
        "array",
        "Sum of the elements (in order; 0 when empty).",
    )
    .input(fa_in())
    .output(PortSpec::new("out", PortType::Float).doc("the sum"));
    out.push(Op::new(sum, |_, i| match i.get(0)? {
        Value::FloatArray(a) => Ok(vec![Value::Float(a.iter().sum())]),
        other => Err(NodeError::new(format!(
            "expected float[], got {}",
            other.port_type()
        ))),
    }));

    let len = NodeSpec::new("array.float_length", "array", "Number of elements.")
        .input(fa_in())
        .output(PortSpec::new("out", PortType::Int).doc("the length"));
    out.push(Op::new(len, |_, i| match i.get(0)? {
        Value::FloatArray(a) => Ok(vec![Value::Int(a.len() as i64)]),
        other => Err(NodeError::new(format!(
            "expected float[], got {}",
            other.port_type()
        ))),
    }));

    let get = NodeSpec::new(
        "array.float_get",
        "array",
        "Element `index`; negative counts from the end; fails outside.",
    )
    .input(fa_in())
    .input(
        PortSpec::new("index", PortType::Int)
            .default_value(0i64)
            .doc("element index"),
    )
    .output(PortSpec::new("out", PortType::Float).doc("the element"));
    out.push(Op::new(get, |_, i| {
        let idx = i.int(1)?;
        match i.get(0)? {
            Value::FloatArray(a) => {
                let n = a.len() as i64;
                let k = if idx < 0 { n + idx } else { idx };
                if (0..n).contains(&k) {
                    Ok(vec![Value::Float(a[k as usize])])
                } else {
                    Err(NodeError::new(format!(
                        "index {idx} outside an array of {n} elements"
                    )))
                }
            }
            other => Err(NodeError::new(format!(
                "expected float[], got {}",
                other.port_type()
            ))),
        }
    }));
}

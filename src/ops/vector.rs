//! vec3 math.

use glam::DVec3;

use super::Op;
use crate::graph::{NodeError, NodeSpec, PortSpec, PortType, Value};

fn v_in(name: &str, doc: &str) -> PortSpec {
    PortSpec::new(name, PortType::Vec3)
        .default_value(DVec3::ZERO)
        .doc(doc)
}
fn f_in(name: &str, default: f64, doc: &str) -> PortSpec {
    PortSpec::new(name, PortType::Float)
        .default_value(default)
        .doc(doc)
}

fn binary(name: &str, doc: &str, f: fn(DVec3, DVec3) -> DVec3) -> Op {
    let spec = NodeSpec::new(name, "vector", doc)
        .input(v_in("a", "left operand"))
        .input(v_in("b", "right operand"))
        .output(PortSpec::new("out", PortType::Vec3).doc("the result"));
    Op::new(spec, move |_, i| {
        Ok(vec![Value::Vec3(f(i.vec3(0)?, i.vec3(1)?))])
    })
}

pub(super) fn ops(out: &mut Vec<Op>) {
    let make = NodeSpec::new("vec3.make", "vector", "A vec3 from its components.")
        .input(f_in("x", 0.0, "x component"))
        .input(f_in("y", 0.0, "y component"))
        .input(f_in("z", 0.0, "z component"))
        .output(PortSpec::new("out", PortType::Vec3).doc("(x, y, z)"));
    out.push(Op::new(make, |_, i| {
        Ok(vec![Value::Vec3(DVec3::new(
            i.float(0)?,
            i.float(1)?,
            i.float(2)?,
        ))])
    }));

    let split = NodeSpec::new("vec3.split", "vector", "The components of a vec3.")
        .input(v_in("v", "vector"))
        .output(PortSpec::new("x", PortType::Float).doc("x component"))
        .output(PortSpec::new("y", PortType::Float).doc("y component"))
        .output(PortSpec::new("z", PortType::Float).doc("z component"));
    out.push(Op::new(split, |_, i| {
        let v = i.vec3(0)?;
        Ok(vec![
            Value::Float(v.x),
            Value::Float(v.y),
            Value::Float(v.z),
        ])
    }));

    out.push(binary("vec3.add", "a + b", |a, b| a + b));
    out.push(binary("vec3.sub", "a - b", |a, b| a - b));
    out.push(binary("vec3.mul", "component-wise a * b", |a, b| a * b));
    out.push(binary("vec3.cross", "cross product a × b", |a, b| {
        a.cross(b)
    }));

    let scale = NodeSpec::new("vec3.scale", "vector", "v * s")
        .input(v_in("v", "vector"))
        .input(f_in("s", 1.0, "scale factor"))
        .output(PortSpec::new("out", PortType::Vec3).doc("scaled vector"));
    out.push(Op::new(scale, |_, i| {
        Ok(vec![Value::Vec3(i.vec3(0)? * i.float(1)?)])
    }));

    let dot = NodeSpec::new("vec3.dot", "vector", "dot product a · b")
        .input(v_in("a", "left operand"))
        .input(v_in("b", "right operand"))
        .output(PortSpec::new("out", PortType::Float).doc("a · b"));
    out.push(Op::new(dot, |_, i| {
        Ok(vec![Value::Float(i.vec3(0)?.dot(i.vec3(1)?))])
    }));

    let length = NodeSpec::new("vec3.length", "vector", "Euclidean length |v|")
        .input(v_in("v", "vector"))
        .output(PortSpec::new("out", PortType::Float).doc("|v|"));
    out.push(Op::new(length, |_, i| {
        Ok(vec![Value::Float(i.vec3(0)?.length())])
    }));

    let normalize = NodeSpec::new(
        "vec3.normalize",
        "vector",
        "v / |v|; fails for a zero vector",
    )
    .input(v_in("v", "vector"))
    .output(PortSpec::new("out", PortType::Vec3).doc("unit vector"));
    out.push(Op::new(normalize, |_, i| {
        let v = i.vec3(0)?;
        v.try_normalize()
            .map(|n| vec![Value::Vec3(n)])
            .ok_or_else(|| NodeError::new(format!("cannot normalize {v}")))
    }));

    let lerp = NodeSpec::new("vec3.lerp", "vector", "a + (b - a) t")
        .input(v_in("a", "value at t = 0"))
        .input(v_in("b", "value at t = 1"))
        .input(f_in("t", 0.0, "blend factor"))
        .output(PortSpec::new("out", PortType::Vec3).doc("blended vector"));
    out.push(Op::new(lerp, |_, i| {
        Ok(vec![Value::Vec3(i.vec3(0)?.lerp(i.vec3(1)?, i.float(2)?))])
    }));
}

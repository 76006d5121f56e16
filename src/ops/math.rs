//! Scalar arithmetic on floats and ints. Errors instead of silent inf/NaN where the result is
//! undefined (division by zero, square root of a negative number).

use super::Op;
use crate::graph::{NodeError, NodeSpec, PortSpec, PortType, Value};

fn float_in(name: &str, default: f64, doc: &str) -> PortSpec {
    PortSpec::new(name, PortType::Float)
        .default_value(default)
        .doc(doc)
}
fn int_in(name: &str, default: i64, doc: &str) -> PortSpec {
    PortSpec::new(name, PortType::Int)
        .default_value(default)
        .doc(doc)
}
fn float_out(doc: &str) -> PortSpec {
    PortSpec::new("out", PortType::Float).doc(doc)
}
fn int_out(doc: &str) -> PortSpec {
    PortSpec::new("out", PortType::Int).doc(doc)
}

fn binary(
    name: &str,
    doc: &str,
    da: f64,
    db: f64,
    f: fn(f64, f64) -> Result<f64, NodeError>,
) -> Op {
    let spec = NodeSpec::new(name, "math", doc)
        .input(float_in("a", da, "left operand"))
        .input(float_in("b", db, "right operand"))
        .output(float_out("the result"));
    Op::new(spec, move |_, i| {
        Ok(vec![Value::Float(f(i.float(0)?, i.float(1)?)?)])
    })
}

fn unary(name: &str, doc: &str, f: fn(f64) -> Result<f64, NodeError>) -> Op {
    let spec = NodeSpec::new(name, "math", doc)
        .input(float_in("x", 0.0, "operand"))
        .output(float_out("the result"));
    Op::new(spec, move |_, i| Ok(vec![Value::Float(f(i.float(0)?)?)]))
}

fn int_binary(name: &str, doc: &str, db: i64, f: fn(i64, i64) -> Result<i64, NodeError>) -> Op {
    let spec = NodeSpec::new(name, "math", doc)
        .input(int_in("a", 0, "left operand"))
        .input(int_in("b", db, "right operand"))
        .output(int_out("the result"));
    Op::new(spec, move |_, i| {
        Ok(vec![Value::Int(f(i.int(0)?, i.int(1)?)?)])
    })
}

fn div(a: f64, b: f64) -> Result<f64, NodeError> {
    if b == 0.0 {
        return Err(NodeError::new(format!("division by zero ({a} / 0)")));
    }
    Ok(a / b)
}

fn sqrt(x: f64) -> Result<f64, NodeError> {
    if x < 0.0 {
        return Err(NodeError::new(format!(
            "square root of a negative number ({x})"
        )));
    }
    Ok(x.sqrt())
}

fn overflow(op: &str, a: i64, b: i64) -> NodeError {
    NodeError::new(format!("int overflow or division by zero in {a} {op} {b}"))
}

pub(super) fn ops(out: &mut Vec<Op>) {
    out.push(binary("math.add", "a + b", 0.0, 0.0, |a, b| Ok(a + b)));
    out.push(binary("math.sub", "a - b", 0.0, 0.0, |a, b| Ok(a - b)));
    out.push(binary("math.mul", "a * b", 1.0, 1.0, |a, b| Ok(a * b)));
    out.push(binary(
        "math.div",
        "a / b; fails when b is 0",
        0.0,
        1.0,
        div,
    ));
    out.push(binary(
        "math.min",
        "the smaller of a and b",
        0.0,
        0.0,
        |a, b| Ok(a.min(b)),
    ));
    out.push(binary(
        "math.max",
        "the larger of a and b",
        0.0,
        0.0,
        |a, b| Ok(a.max(b)),
    ));
    out.push(binary(
        "math.pow",
        "a raised to the power b",
        1.0,
        1.0,
        |a, b| Ok(a.powf(b)),
    ));
    out.push(unary("math.neg", "-x", |x| Ok(-x)));
    out.push(unary("math.abs", "|x|", |x| Ok(x.abs())));
    out.push(unary(
        "math.sqrt",
        "square root of x; fails for x < 0",
        sqrt,
    ));
    out.push(unary(
        "math.floor",
        "largest integer ≤ x (as a float)",
        |x| Ok(x.floor()),
    ));
    out.push(unary("math.sin", "sine of x (radians)", |x| Ok(x.sin())));
    out.push(unary("math.cos", "cosine of x (radians)", |x| Ok(x.cos())));

    let clamp = NodeSpec::new(
        "math.clamp",
        "math",
        "x limited to [lo, hi]; fails when lo > hi",
    )
    .input(float_in("x", 0.0, "value"))
    .input(float_in("lo", 0.0, "lower bound"))
    .input(float_in("hi", 1.0, "upper bound"))
    .output(float_out("clamped value"));
    out.push(Op::new(clamp, |_, i| {
        let (x, lo, hi) = (i.float(0)?, i.float(1)?, i.float(2)?);
        if lo > hi {
            return Err(NodeError::new(format!("lo ({lo}) > hi ({hi})")));
        }
        Ok(vec![Value::Float(x.clamp(lo, hi))])
    }));

    let lerp = NodeSpec::new("math.lerp", "math", "a + (b - a) t")
        .input(float_in("a", 0.0, "value at t = 0"))
        .input(float_in("b", 1.0, "value at t = 1"))
        .input(float_in("t", 0.0, "blend factor"))
        .output(float_out("blended value"));
    out.push(Op::new(lerp, |_, i| {
        let (a, b, t) = (i.float(0)?, i.float(1)?, i.float(2)?);
        Ok(vec![Value::Float(a + (b - a) * t)])
    }));

    let round = NodeSpec::new(
        "math.round",
        "math",
        "x rounded to the nearest int; fails outside the int range",
    )
    .input(float_in("x", 0.0, "value"))
    .output(int_out("nearest int"));
    out.push(Op::new(round, |_, i| {
        let x = i.float(0)?.round();
        if !(x >= i64::MIN as f64 && x < i64::MAX as f64) {
            return Err(NodeError::new(format!("{x} does not fit an int")));
        }
        Ok(vec![Value::Int(x as i64)])
    }));

    out.push(int_binary(
        "int.add",
        "a + b (fails on overflow)",
        0,
        |a, b| a.checked_add(b).ok_or_else(|| overflow("+", a, b)),
    ));
    out.push(int_binary(
        "int.sub",
        "a - b (fails on overflow)",
        0,
        |a, b| a.checked_sub(b).ok_or_else(|| overflow("-", a, b)),
    ));
    out.push(int_binary(
        "int.mul",
        "a * b (fails on overflow)",
        1,
        |a, b| a.checked_mul(b).ok_or_else(|| overflow("*", a, b)),
    ));
    out.push(int_binary(
        "int.div",
        "a / b rounded toward zero; fails when b is 0",
        1,
        |a, b| a.checked_div(b).ok_or_else(|| overflow("/", a, b)),
    ));
    out.push(int_binary(
        "int.mod",
        "a mod b, in [0, |b|); fails when b is 0",
        1,
        |a, b| a.checked_rem_euclid(b).ok_or_else(|| overflow("mod", a, b)),
    ));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn undefined_results_are_errors() {
        assert!(div(1.0, 0.0).is_err());
        assert_eq!(div(1.0, 4.0), Ok(0.25));
        assert!(sqrt(-1.0).is_err());
    }
}

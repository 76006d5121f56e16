//! Comparisons, boolean logic and switches (one per port type).

use super::Op;
use crate::graph::{NodeSpec, PortSpec, PortType, Value};

fn cmp(name: &str, doc: &str, f: fn(f64, f64) -> bool) -> Op {
    let spec = NodeSpec::new(name, "compare", doc)
        .input(
            PortSpec::new("a", PortType::Float)
                .default_value(0.0)
                .doc("left operand"),
        )
        .input(
            PortSpec::new("b", PortType::Float)
                .default_value(0.0)
                .doc("right operand"),
        )
        .output(PortSpec::new("out", PortType::Bool).doc("the comparison"));
    Op::new(spec, move |_, i| {
        Ok(vec![Value::Bool(f(i.float(0)?, i.float(1)?))])
    })
}

fn logic(name: &str, doc: &str, f: fn(bool, bool) -> bool) -> Op {
    let spec = NodeSpec::new(name, "compare", doc)
        .input(
            PortSpec::new("a", PortType::Bool)
                .default_value(false)
                .doc("left operand"),
        )
        .input(
            PortSpec::new("b", PortType::Bool)
                .default_value(false)
                .doc("right operand"),
        )
        .output(PortSpec::new("out", PortType::Bool).doc("the result"));
    Op::new(spec, move |_, i| {
        Ok(vec![Value::Bool(f(i.bool(0)?, i.bool(1)?))])
    })
}

/// `switch.float`, `switch.float_array`, `switch.liquid`, ...
pub fn switch_name(ty: PortType) -> String {
    format!("switch.{}", ty.name().replace("[]", "_array"))
}

pub(super) fn ops(out: &mut Vec<Op>) {
    out.push(cmp("compare.less", "a < b", |a, b| a < b));
    out.push(cmp("compare.less_equal", "a ≤ b", |a, b| a <= b));
    out.push(cmp("compare.greater", "a > b", |a, b| a > b));
    out.push(cmp("compare.greater_equal", "a ≥ b", |a, b| a >= b));
    out.push(cmp("compare.equal", "a == b (exact)", |a, b| a == b));
    out.push(cmp("compare.not_equal", "a != b (exact)", |a, b| a != b));
    out.push(logic("logic.and", "a and b", |a, b| a && b));
    out.push(logic("logic.or", "a or b", |a, b| a || b));
    out.push(logic("logic.xor", "a xor b", |a, b| a != b));
    let not = NodeSpec::new("logic.not", "compare", "not x")
        .input(
            PortSpec::new("x", PortType::Bool)
                .default_value(false)
                .doc("operand"),
        )
        .output(PortSpec::new("out", PortType::Bool).doc("not x"));
    out.push(Op::new(not, |_, i| Ok(vec![Value::Bool(!i.bool(0)?)])));

    for ty in PortType::all() {
        if ty == PortType::Any {
            continue;
        }
        let doc = format!(
            "`on_true` if `condition`, else `on_false` ({ty}). Both branches are evaluated; \
             only the chosen one is passed on."
        );
        let spec = NodeSpec::new(&switch_name(ty), "compare", &doc)
            .input(
                PortSpec::new("condition", PortType::Bool)
                    .default_value(false)
                    .doc("which branch"),
            )
            .input(
                PortSpec::new("on_true", ty)
                    .required()
                    .doc("value when condition is true"),
            )
            .input(
                PortSpec::new("on_false", ty)
                    .required()
                    .doc("value when condition is false"),
            )
            .output(PortSpec::new("out", ty).doc("the chosen value"));
        out.push(Op::new(spec, |_, mut i| {
            let pick = if i.bool(0)? { 1 } else { 2 };
            Ok(vec![i.take(pick)?])
        }));
    }
}

//! Text: values to strings, concatenation, templates.

use super::Op;
use crate::graph::{NodeSpec, PortSpec, PortType, Value};

pub(super) fn ops(out: &mut Vec<Op>) {
    let from = NodeSpec::new(
        "text.from_value",
        "text",
        "Any value as text (strings as they are, others as JSON).",
    )
    .input(
        PortSpec::new("value", PortType::Any)
            .required()
            .doc("value to print"),
    )
    .output(PortSpec::new("out", PortType::String).doc("the text"));
    out.push(Op::new(from, |_, i| {
        Ok(vec![Value::string(i.get(0)?.to_string())])
    }));

    let concat = NodeSpec::new("text.concat", "text", "a followed by b.")
        .input(
            PortSpec::new("a", PortType::String)
                .default_value("")
                .doc("first part"),
        )
        .input(
            PortSpec::new("b", PortType::String)
                .default_value("")
                .doc("second part"),
        )
        .output(PortSpec::new("out", PortType::String).doc("a + b"));
    out.push(Op::new(concat, |_, i| {
        Ok(vec![Value::string(format!(
            "{}{}",
            i.string(0)?,
            i.string(1)?
        ))])
    }));

    let format = NodeSpec::new(
        "text.format",
        "text",
        "The template with every `{}` replaced by the value (as text) and `{frame}` by the frame.",
    )
    .param(
        PortSpec::new("template", PortType::String)
            .default_value("{}")
            .doc("text with {} and {frame}"),
    )
    .input(
        PortSpec::new("value", PortType::Any)
            .required()
            .doc("value to insert"),
    )
    .output(PortSpec::new("out", PortType::String).doc("the text"))
    .time_dependent();
    out.push(Op::new(format, |ctx, i| {
        let t = i.param_string(0)?;
        let s = t
            .replace("{frame}", &ctx.frame.to_string())
            .replace("{}", &i.get(0)?.to_string());
        Ok(vec![Value::string(s)])
    }));
}

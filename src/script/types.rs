//! Port types of Lua node declarations and the values that cross between the host and Lua.
//!
//! `ScriptValue` is the single conversion point: the graph engine maps its value enum onto it
//! in one place, and everything in `script` talks only `ScriptValue`.

use glam::Vec3;
use mlua::{Lua, Table, Value};

pub use crate::graph::PortType;

/// The port types a Lua declaration may use: every graph type except `any`, in the order the
/// docs list them. (`PortType` is the graph engine's own type; `script` only restricts it.)
pub fn port_types() -> Vec<PortType> {
    PortType::all()
        .into_iter()
        .filter(|t| *t != PortType::Any)
        .collect()
}

/// Parses a type name of a Lua declaration; `None` for a name not in [`port_types`].
pub fn parse_port_type(name: &str) -> Option<PortType> {
    port_types().into_iter().find(|t| t.name() == name)
}

/// Engine types (tree, particles, ...) never cross into Lua: kernels see their channels as
/// slices instead.
pub(crate) fn is_engine(ty: PortType) -> bool {
    matches!(ty, PortType::Engine(_))
}

/// A value that crosses between the host and Lua.
#[derive(Clone, Debug, PartialEq)]
pub enum ScriptValue {
    Bool(bool),
    Int(i64),
    Float(f64),
    Vec3(Vec3),
    Str(String),
    BoolArray(Vec<bool>),
    IntArray(Vec<i64>),
    FloatArray(Vec<f64>),
    Vec3Array(Vec<Vec3>),
    StrArray(Vec<String>),
}

impl ScriptValue {
    /// The port type this value has.
    pub fn port_type(&self) -> PortType {
        match self {
            ScriptValue::Bool(_) => PortType::Bool,
            ScriptValue::Int(_) => PortType::Int,
            ScriptValue::Float(_) => PortType::Float,
            ScriptValue::Vec3(_) => PortType::Vec3,
            ScriptValue::Str(_) => PortType::String,
            ScriptValue::BoolArray(_) => PortType::BoolArray,
            ScriptValue::IntArray(_) => PortType::IntArray,
            ScriptValue::FloatArray(_) => PortType::FloatArray,
            ScriptValue::Vec3Array(_) => PortType::Vec3Array,
            ScriptValue::StrArray(_) => PortType::StringArray,
        }
    }

    /// The value as a number, for range checks.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            ScriptValue::Int(i) => Some(*i as f64),
            ScriptValue::Float(x) => Some(*x),
            _ => None,
        }
    }

    /// Converts into a Lua value: scalars stay scalars, `vec3` becomes a Luau `vector` (a value
    /// type, no allocation), arrays become 1-based tables.
    pub fn to_lua(&self, lua: &Lua) -> mlua::Result<Value> {
        fn vector(v: Vec3) -> Value {
            Value::Vector(mlua::Vector::new(v.x, v.y, v.z))
        }
        Ok(match self {
            ScriptValue::Bool(b) => Value::Boolean(*b),
            ScriptValue::Int(i) => Value::Number(*i as f64),
            ScriptValue::Float(x) => Value::Number(*x),
            ScriptValue::Vec3(v) => vector(*v),
            ScriptValue::Str(s) => Value::String(lua.create_string(s)?),
            ScriptValue::BoolArray(a) => Value::Table(lua.create_sequence_from(a.iter().copied())?),
            ScriptValue::IntArray(a) => {
                Value::Table(lua.create_sequence_from(a.iter().map(|&i| i as f64))?)
            }
            ScriptValue::FloatArray(a) => {
                Value::Table(lua.create_sequence_from(a.iter().copied())?)
            }
            ScriptValue::Vec3Array(a) => {
                Value::Table(lua.create_sequence_from(a.iter().map(|&v| vector(v)))?)
            }
            ScriptValue::StrArray(a) => {
                let t = lua.create_table_with_capacity(a.len(), 0)?;
                for (i, s) in a.iter().enumerate() {
                    t.raw_set(i + 1, lua.create_string(s)?)?;
                }
                Value::Table(t)
            }
        })
    }

    /// Converts a Lua value into a value of port type `ty`; `Err` says what was found instead.
    /// Engine types cannot be produced from Lua.
    pub fn from_lua(value: &Value, ty: PortType) -> Result<ScriptValue, String> {
        let found = || describe(value);
        let scalar = |v: &Value, ty: PortType| -> Result<ScriptValue, String> {
            match (ty, v) {
                (PortType::Bool, Value::Boolean(b)) => Ok(ScriptValue::Bool(*b)),
                (PortType::Int, Value::Integer(i)) => Ok(ScriptValue::Int(*i)),
                (PortType::Int, Value::Number(x)) if x.fract() == 0.0 && x.abs() < 9.0e15 => {
                    Ok(ScriptValue::Int(*x as i64))
                }
                (PortType::Float, Value::Number(x)) => Ok(ScriptValue::Float(*x)),
                (PortType::Float, Value::Integer(i)) => Ok(ScriptValue::Float(*i as f64)),
                (PortType::Vec3, Value::Vector(v)) => {
                    Ok(ScriptValue::Vec3(Vec3::new(v.x(), v.y(), v.z())))
                }
                (PortType::Vec3, Value::Table(t)) => table_vec3(t).ok_or_else(|| describe(v)),
                (PortType::String, Value::String(s)) => Ok(ScriptValue::Str(
                    s.to_str()
                        .map_err(|_| "a string that is not UTF-8".to_string())?
                        .to_owned(),
                )),
                _ => Err(describe(v)),
            }
        };
        let element = match ty {
            PortType::BoolArray => PortType::Bool,
            PortType::IntArray => PortType::Int,
            PortType::FloatArray => PortType::Float,
            PortType::Vec3Array => PortType::Vec3,
            PortType::StringArray => PortType::String,
            t if is_engine(t) => {
                return Err(format!("{} (engine values cannot come from Lua)", found()))
            }
            t => return scalar(value, t),
        };
        let Value::Table(t) = value else {
            return Err(found());
        };
        let n = t.raw_len();
        let mut items = Vec::with_capacity(n);
        for i in 1..=n {
            let v: Value = t.raw_get(i).map_err(|e| e.to_string())?;
            items.push(
                scalar(&v, element).map_err(|f| format!("a table whose element {i} is {f}"))?,
            );
        }
        Ok(match element {
            PortType::Bool => ScriptValue::BoolArray(
                items
                    .into_iter()
                    .map(|v| matches!(v, ScriptValue::Bool(true)))
                    .collect(),
            ),
            PortType::Int => ScriptValue::IntArray(
                items
                    .into_iter()
                    .filter_map(|v| {
                        if let ScriptValue::Int(i) = v {
                            Some(i)
                        } else {
                            None
                        }
                    })
                    .collect(),
            ),
            PortType::Float => {
                ScriptValue::FloatArray(items.into_iter().filter_map(|v| v.as_f64()).collect())
            }
            PortType::Vec3 => ScriptValue::Vec3Array(
                items
                    .into_iter()
                    .filter_map(|v| {
                        if let ScriptValue::Vec3(v) = v {
                            Some(v)
                        } else {
                            None
                        }
                    })
                    .collect(),
            ),
            _ => ScriptValue::StrArray(
                items
                    .into_iter()
                    .filter_map(|v| {
                        if let ScriptValue::Str(s) = v {
                            Some(s)
                        } else {
                            None
                        }
                    })
                    .collect(),
            ),
        })
    }
}

/// `{x, y, z}` or `{x = .., y = .., z = ..}` as a vec3, for declarations written without the
/// prelude.
fn table_vec3(t: &Table) -> Option<ScriptValue> {
    let get = |i: usize, k: &str| -> Option<f32> {
        match t.raw_get::<Value>(i).ok()? {
            Value::Number(x) => Some(x as f32),
            Value::Integer(x) => Some(x as f32),
            _ => match t.raw_get::<Value>(k).ok()? {
                Value::Number(x) => Some(x as f32),
                Value::Integer(x) => Some(x as f32),
                _ => None,
            },
        }
    };
    Some(ScriptValue::Vec3(Vec3::new(
        get(1, "x")?,
        get(2, "y")?,
        get(3, "z")?,
    )))
}

/// A short description of a Lua value for error messages ("a string", "nil", "the number 2.5").
pub(crate) fn describe(v: &Value) -> String {
    match v {
        Value::Nil => "nil".into(),
        Value::Boolean(b) => format!("the boolean {b}"),
        Value::Integer(i) => format!("the integer {i}"),
        Value::Number(x) => format!("the number {x}"),
        Value::Vector(v) => format!("the vector ({}, {}, {})", v.x(), v.y(), v.z()),
        Value::String(s) => format!("the string {:?}", s.to_string_lossy()),
        Value::Table(_) => "a table".into(),
        Value::Function(_) => "a function".into(),
        other => format!("a {}", other.type_name()),
    }
}

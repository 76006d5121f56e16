//! Values that travel on connections: one serde-tagged enum for the basic types and arrays,
//! plus opaque engine values.
//!
//! Arrays and engine payloads sit behind `Arc`, so passing a value along is a reference-count
//! increment. A node that holds the only reference mutates in place: `Arc::make_mut` for arrays,
//! [`EngineValue::make_mut`] for engine payloads. The executor hands an input over by move to
//! its last consumer, so a state passed along a chain is never copied.
//!
//! ```
//! use floe::graph::{EngineKind, EngineValue, Value};
//! let v: Value = serde_json::from_str(r#"{"type":"vec3","value":[1.0,2.0,3.0]}"#).unwrap();
//! assert_eq!(v.port_type().to_string(), "vec3");
//!
//! #[derive(Clone)]
//! struct State { steps: u32 }
//! let mut e = EngineValue::new(EngineKind::Liquid, State { steps: 0 });
//! e.make_mut::<State>().unwrap().steps += 1; // unique: no copy
//! assert_eq!(e.get::<State>().unwrap().steps, 1);
//! ```

use std::any::Any;
use std::fmt;
use std::sync::Arc;

use glam::DVec3;
use serde::{Deserialize, Serialize};

use super::hash::StableHasher;
use super::types::{Conversion, EngineKind, PortType};

/// A value on a port.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(tag = "type", content = "value")]
pub enum Value {
    /// `bool`
    #[serde(rename = "bool")]
    Bool(bool),
    /// `int`
    #[serde(rename = "int")]
    Int(i64),
    /// `float`
    #[serde(rename = "float")]
    Float(f64),
    /// `vec3`
    #[serde(rename = "vec3")]
    Vec3(DVec3),
    /// `string`
    #[serde(rename = "string")]
    String(Arc<str>),
    /// `bool[]`
    #[serde(rename = "bool[]")]
    BoolArray(Arc<Vec<bool>>),
    /// `int[]`
    #[serde(rename = "int[]")]
    IntArray(Arc<Vec<i64>>),
    /// `float[]`
    #[serde(rename = "float[]")]
    FloatArray(Arc<Vec<f64>>),
    /// `vec3[]`
    #[serde(rename = "vec3[]")]
    Vec3Array(Arc<Vec<DVec3>>),
    /// `string[]`
    #[serde(rename = "string[]")]
    StringArray(Arc<Vec<String>>),
    /// An engine value; serialised as a summary (kind, payload type, hash), never read back.
    #[serde(
        rename = "engine",
        skip_deserializing,
        serialize_with = "serialize_engine"
    )]
    Engine(EngineValue),
}

fn serialize_engine<S: serde::Serializer>(e: &EngineValue, s: S) -> Result<S::Ok, S::Error> {
    use serde::ser::SerializeStruct;
    let mut st = s.serialize_struct("EngineValue", 3)?;
    st.serialize_field("kind", e.kind.name())?;
    st.serialize_field("payload", e.payload_type)?;
    st.serialize_field("hash", &format!("{:016x}", e.hash))?;
    st.end()
}

impl Value {
    /// The port type of this value.
    pub fn port_type(&self) -> PortType {
        match self {
            Value::Bool(_) => PortType::Bool,
            Value::Int(_) => PortType::Int,
            Value::Float(_) => PortType::Float,
            Value::Vec3(_) => PortType::Vec3,
            Value::String(_) => PortType::String,
            Value::BoolArray(_) => PortType::BoolArray,
            Value::IntArray(_) => PortType::IntArray,
            Value::FloatArray(_) => PortType::FloatArray,
            Value::Vec3Array(_) => PortType::Vec3Array,
            Value::StringArray(_) => PortType::StringArray,
            Value::Engine(e) => PortType::Engine(e.kind),
        }
    }

    /// A string value.
    pub fn string(s: impl Into<Arc<str>>) -> Value {
        Value::String(s.into())
    }

    /// True for values that are cheap to keep in a cache without blocking in-place mutation
    /// downstream (scalars, vectors, strings).
    pub fn is_light(&self) -> bool {
        matches!(
            self,
            Value::Bool(_) | Value::Int(_) | Value::Float(_) | Value::Vec3(_) | Value::String(_)
        )
    }

    /// Stable content hash. Engine values hash by the stamp the executor gives them (derived
    /// from the computation that produced them), arrays by content.
    pub fn content_hash(&self) -> u64 {
        let mut h = StableHasher::new();
        h.str(self.port_type().name());
        match self {
            Value::Bool(b) => h.u64(u64::from(*b)),
            Value::Int(i) => h.u64(*i as u64),
            Value::Float(f) => h.f64(*f),
            Value::Vec3(v) => h.f64(v.x).f64(v.y).f64(v.z),
            Value::String(s) => h.str(s),
            Value::BoolArray(a) => {
                h.u64(a.len() as u64);
                for &b in a.iter() {
                    h.u64(u64::from(b));
                }
                &mut h
            }
            Value::IntArray(a) => {
                h.u64(a.len() as u64);
                for &i in a.iter() {
                    h.u64(i as u64);
                }
                &mut h
            }
            Value::FloatArray(a) => {
                h.u64(a.len() as u64);
                for &f in a.iter() {
                    h.f64(f);
                }
                &mut h
            }
            Value::Vec3Array(a) => {
                h.u64(a.len() as u64);
                for v in a.iter() {
                    h.f64(v.x).f64(v.y).f64(v.z);
                }
                &mut h
            }
            Value::StringArray(a) => {
                h.u64(a.len() as u64);
                for s in a.iter() {
                    h.str(s);
                }
                &mut h
            }
            Value::Engine(e) => h.u64(e.hash),
        };
        h.finish()
    }

    /// Applies an implicit conversion; a value of another type passes unchanged (the compiler
    /// only inserts conversions whose source type matches).
    pub fn convert(self, c: Conversion) -> Value {
        match (c, self) {
            (Conversion::IntToFloat, Value::Int(i)) => Value::Float(i as f64),
            (Conversion::IntToVec3, Value::Int(i)) => Value::Vec3(DVec3::splat(i as f64)),
            (Conversion::FloatToVec3, Value::Float(f)) => Value::Vec3(DVec3::splat(f)),
            (Conversion::IntArrayToFloatArray, Value::IntArray(a)) => {
                Value::FloatArray(Arc::new(a.iter().map(|&i| i as f64).collect()))
            }
            (_, v) => v,
        }
    }

    /// Reads a literal of type `ty` from JSON (parameter values, input literals, keyframes).
    /// Accepts the implicit conversions (an integer for a float, a number for a vec3).
    pub fn from_json(json: &serde_json::Value, ty: PortType) -> Result<Value, String> {
        use serde_json::Value as J;
        let num = |j: &J| j.as_f64().filter(|_| j.is_number());
        let int = |j: &J| match j {
            J::Number(n) => n.as_i64(),
            _ => None,
        };
        let vec3 = |j: &J| -> Option<DVec3> {
            if let Some(f) = num(j) {
                return Some(DVec3::splat(f));
            }
            let a = j.as_array()?;
            if a.len() != 3 {
                return None;
            }
            Some(DVec3::new(num(&a[0])?, num(&a[1])?, num(&a[2])?))
        };
        let arr = |j: &J| j.as_array().cloned();
        let got = || match json {
            J::Null => "null".to_string(),
            J::Bool(_) => "a bool".to_string(),
            J::Number(n) if n.is_i64() || n.is_u64() => "an int".to_string(),
            J::Number(_) => "a float".to_string(),
            J::String(_) => "a string".to_string(),
            J::Array(a) => format!("an array of {} elements", a.len()),
            J::Object(_) => "an object".to_string(),
        };
        let fail = || format!("expected {ty}, got {}", got());
        let v = match ty {
            PortType::Bool => Value::Bool(json.as_bool().ok_or_else(fail)?),
            PortType::Int => Value::Int(int(json).ok_or_else(fail)?),
            PortType::Float => Value::Float(num(json).ok_or_else(fail)?),
            PortType::Vec3 => Value::Vec3(vec3(json).ok_or_else(fail)?),
            PortType::String => Value::string(json.as_str().ok_or_else(fail)?),
            PortType::BoolArray => Value::BoolArray(Arc::new(
                arr(json)
                    .and_then(|a| a.iter().map(|j| j.as_bool()).collect())
                    .ok_or_else(fail)?,
            )),
            PortType::IntArray => Value::IntArray(Arc::new(
                arr(json)
                    .and_then(|a| a.iter().map(int).collect())
                    .ok_or_else(fail)?,
            )),
            PortType::FloatArray => Value::FloatArray(Arc::new(
                arr(json)
                    .and_then(|a| a.iter().map(num).collect())
                    .ok_or_else(fail)?,
            )),
            PortType::Vec3Array => Value::Vec3Array(Arc::new(
                arr(json)
                    .and_then(|a| {
                        a.iter()
                            .map(|j| j.as_array().filter(|a| a.len() == 3).and(vec3(j)))
                            .collect()
                    })
                    .ok_or_else(fail)?,
            )),
            PortType::StringArray => Value::StringArray(Arc::new(
                arr(json)
                    .and_then(|a| a.iter().map(|j| j.as_str().map(String::from)).collect())
                    .ok_or_else(fail)?,
            )),
            PortType::Engine(k) => {
                return Err(format!(
                    "a {} value cannot be written as a literal; connect a node that makes one",
                    k.name()
                ))
            }
            PortType::Any => {
                return Err("a literal for an `any` port must be connected instead".to_string())
            }
        };
        Ok(v)
    }

    /// The value as plain JSON (no type tag), for writers.
    pub fn to_plain_json(&self) -> serde_json::Value {
        use serde_json::json;
        match self {
            Value::Bool(b) => json!(b),
            Value::Int(i) => json!(i),
            Value::Float(f) => json!(f),
            Value::Vec3(v) => json!([v.x, v.y, v.z]),
            Value::String(s) => json!(&**s),
            Value::BoolArray(a) => json!(**a),
            Value::IntArray(a) => json!(**a),
            Value::FloatArray(a) => json!(**a),
            Value::Vec3Array(a) => json!(a.iter().map(|v| [v.x, v.y, v.z]).collect::<Vec<_>>()),
            Value::StringArray(a) => json!(**a),
            Value::Engine(e) => json!({
                "kind": e.kind.name(),
                "payload": e.payload_type,
                "hash": format!("{:016x}", e.hash),
            }),
        }
    }

    /// The value as a number, if it is an int or a float.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Int(i) => Some(*i as f64),
            Value::Float(f) => Some(*f),
            _ => None,
        }
    }
}

impl PartialEq for Value {
    /// Structural equality; engine values are equal when they share one payload.
    fn eq(&self, other: &Self) -> bool {
        match (self, other) {
            (Value::Bool(a), Value::Bool(b)) => a == b,
            (Value::Int(a), Value::Int(b)) => a == b,
            (Value::Float(a), Value::Float(b)) => a == b,
            (Value::Vec3(a), Value::Vec3(b)) => a == b,
            (Value::String(a), Value::String(b)) => a == b,
            (Value::BoolArray(a), Value::BoolArray(b)) => a == b,
            (Value::IntArray(a), Value::IntArray(b)) => a == b,
            (Value::FloatArray(a), Value::FloatArray(b)) => a == b,
            (Value::Vec3Array(a), Value::Vec3Array(b)) => a == b,
            (Value::StringArray(a), Value::StringArray(b)) => a == b,
            (Value::Engine(a), Value::Engine(b)) => Arc::ptr_eq(&a.payload, &b.payload),
            _ => false,
        }
    }
}

impl fmt::Display for Value {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Value::String(s) => f.write_str(s),
            Value::Engine(e) => write!(f, "<{} {:016x}>", e.kind.name(), e.hash),
            other => write!(f, "{}", other.to_plain_json()),
        }
    }
}

/// Payload of [`EngineValue::absent`].
struct Absent;

/// An opaque engine payload: a core module's type (a level set, a liquid state, ...) behind an
/// `Arc`, tagged with its [`EngineKind`].
///
/// A core module adds its payload type with no code in `graph`: an operator in `ops` wraps it
/// with `EngineValue::new(EngineKind::Liquid, state)` and reads it back with
/// `get::<LiquidState>()` or, to step it in place, `make_mut::<LiquidState>()`.
#[derive(Clone)]
pub struct EngineValue {
    kind: EngineKind,
    payload_type: &'static str,
    payload: Arc<dyn Any + Send + Sync>,
    hash: u64,
}

impl EngineValue {
    /// Wraps a payload. Its hash starts at 0; the executor stamps every engine output with a
    /// hash derived from the node's inputs and parameters.
    pub fn new<T: Any + Send + Sync>(kind: EngineKind, payload: T) -> Self {
        Self {
            kind,
            payload_type: std::any::type_name::<T>(),
            payload: Arc::new(payload),
            hash: 0,
        }
    }

    /// The value an optional engine input receives when nothing is connected: of the port's
    /// kind, with no payload (`get` returns `None`, [`EngineValue::is_absent`] is true) and a
    /// fixed hash, so caching treats "not connected" like any other constant.
    pub fn absent(kind: EngineKind) -> Self {
        let mut h = super::hash::StableHasher::new();
        h.str("absent");
        h.str(kind.name());
        Self {
            kind,
            payload_type: "absent",
            payload: Arc::new(Absent),
            hash: h.finish(),
        }
    }

    /// True for the value of an optional engine input left unconnected.
    pub fn is_absent(&self) -> bool {
        (*self.payload).is::<Absent>()
    }

    /// The engine kind.
    pub fn kind(&self) -> EngineKind {
        self.kind
    }

    /// The Rust type name of the payload (for messages and manifests).
    pub fn payload_type(&self) -> &'static str {
        self.payload_type
    }

    /// The stamped hash (derived from the computation that produced this value).
    pub fn hash(&self) -> u64 {
        self.hash
    }

    /// Sets the hash (the executor does this for every engine output).
    pub fn set_hash(&mut self, hash: u64) {
        self.hash = hash;
    }

    /// True when this is the only reference to the payload (mutation will not copy).
    pub fn is_unique(&self) -> bool {
        Arc::strong_count(&self.payload) == 1 && Arc::weak_count(&self.payload) == 0
    }

    /// The payload, if it is a `T`.
    pub fn get<T: Any + Send + Sync>(&self) -> Option<&T> {
        (*self.payload).downcast_ref::<T>()
    }

    /// Mutable access with `Arc::make_mut` semantics: in place when this is the only
    /// reference, otherwise the payload is cloned once first. `None` if it is not a `T`.
    pub fn make_mut<T: Any + Send + Sync + Clone>(&mut self) -> Option<&mut T> {
        if !(*self.payload).is::<T>() {
            return None;
        }
        if Arc::get_mut(&mut self.payload).is_none() {
            let copy: T = (*self.payload).downcast_ref::<T>()?.clone();
            self.payload = Arc::new(copy);
        }
        Arc::get_mut(&mut self.payload)?.downcast_mut::<T>()
    }
}

impl fmt::Debug for EngineValue {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "EngineValue({}: {}, {:016x})",
            self.kind.name(),
            self.payload_type,
            self.hash
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn literals_follow_the_conversion_rules() {
        let j = |s: &str| serde_json::from_str::<serde_json::Value>(s).unwrap();
        assert_eq!(
            Value::from_json(&j("2"), PortType::Float),
            Ok(Value::Float(2.0))
        );
        assert_eq!(
            Value::from_json(&j("2"), PortType::Vec3),
            Ok(Value::Vec3(DVec3::splat(2.0)))
        );
        assert!(Value::from_json(&j("2.5"), PortType::Int).is_err());
        assert!(Value::from_json(&j("true"), PortType::Float).is_err());
        assert!(Value::from_json(&j("[1,2]"), PortType::Vec3).is_err());
        assert!(Value::from_json(&j("[[1,2,3],4]"), PortType::Vec3Array).is_err());
        let e = Value::from_json(&j("\"x\""), PortType::Int).unwrap_err();
        assert_eq!(e, "expected int, got a string");
    }

    #[test]
    fn serde_round_trip_of_basic_values() {
        let vals = [
            Value::Int(3),
            Value::Vec3(DVec3::new(1.0, 2.0, 3.0)),
            Value::FloatArray(Arc::new(vec![1.5, 2.5])),
            Value::string("hi"),
        ];
        for v in vals {
            let s = serde_json::to_string(&v).unwrap();
            let back: Value = serde_json::from_str(&s).unwrap();
            assert_eq!(back, v, "{s}");
            assert_eq!(back.content_hash(), v.content_hash());
        }
    }

    #[test]
    fn make_mut_copies_only_when_shared() {
        let mut a = EngineValue::new(EngineKind::Mesh, vec![1u8, 2, 3]);
        let p0 = a.get::<Vec<u8>>().unwrap() as *const Vec<u8>;
        a.make_mut::<Vec<u8>>().unwrap().push(4);
        assert_eq!(a.get::<Vec<u8>>().unwrap() as *const Vec<u8>, p0);
        let b = a.clone();
        a.make_mut::<Vec<u8>>().unwrap().push(5);
        assert_eq!(b.get::<Vec<u8>>().unwrap().len(), 4);
        assert_eq!(a.get::<Vec<u8>>().unwrap().len(), 5);
        assert!(a.make_mut::<String>().is_none());
    }
}

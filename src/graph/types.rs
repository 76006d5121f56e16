//! Port types, their names in JSON, and the short list of implicit conversions.
//!
//! ```
//! use floe::graph::PortType;
//! let t: PortType = "float[]".parse().unwrap();
//! assert_eq!(t.to_string(), "float[]");
//! assert!(PortType::Int.converts_to(PortType::Float));
//! assert!(!PortType::Float.converts_to(PortType::Int));
//! ```

use std::fmt;
use std::str::FromStr;

/// The engine value kinds. Their payloads are defined by core modules and travel as opaque
/// `Arc<dyn Any + Send + Sync>` (see [`crate::graph::EngineValue`]); the graph only knows the
/// name, so a core module adds its payload type without the graph importing it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum EngineKind {
    /// A tile tree / adaptive volume (`tree`).
    Tree,
    /// An adaptive level set (`levelset`).
    LevelSet,
    /// Adaptive particles (`particles`).
    Particles,
    /// A liquid simulation state (`liquid`).
    Liquid,
    /// A triangle mesh (`mesh`).
    Mesh,
    /// A collider (`collider`).
    Collider,
    /// A user refinement criterion (`criterion`): a Lua refine kernel with its parameters.
    Criterion,
}

impl EngineKind {
    /// All engine kinds, in documentation order.
    pub const ALL: [EngineKind; 7] = [
        EngineKind::Tree,
        EngineKind::LevelSet,
        EngineKind::Particles,
        EngineKind::Liquid,
        EngineKind::Mesh,
        EngineKind::Collider,
        EngineKind::Criterion,
    ];

    /// The name used in JSON and docs.
    pub fn name(self) -> &'static str {
        match self {
            EngineKind::Tree => "tree",
            EngineKind::LevelSet => "levelset",
            EngineKind::Particles => "particles",
            EngineKind::Liquid => "liquid",
            EngineKind::Mesh => "mesh",
            EngineKind::Collider => "collider",
            EngineKind::Criterion => "criterion",
        }
    }
}

/// The type of a port or parameter.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum PortType {
    /// `bool`
    Bool,
    /// `int` (i64)
    Int,
    /// `float` (f64 in the graph; core modules store f32)
    Float,
    /// `vec3` (three f64)
    Vec3,
    /// `string`
    String,
    /// `bool[]`
    BoolArray,
    /// `int[]`
    IntArray,
    /// `float[]`
    FloatArray,
    /// `vec3[]`
    Vec3Array,
    /// `string[]`
    StringArray,
    /// An engine value (`tree`, `levelset`, `particles`, `liquid`, `mesh`, `collider`,
    /// `criterion`).
    Engine(EngineKind),
    /// `any`: accepts every type; only for inputs of inspecting nodes such as writers.
    Any,
}

impl PortType {
    /// Every type name, for docs and suggestions.
    pub fn all() -> Vec<PortType> {
        let mut v = vec![
            PortType::Bool,
            PortType::Int,
            PortType::Float,
            PortType::Vec3,
            PortType::String,
            PortType::BoolArray,
            PortType::IntArray,
            PortType::FloatArray,
            PortType::Vec3Array,
            PortType::StringArray,
        ];
        v.extend(EngineKind::ALL.iter().map(|&k| PortType::Engine(k)));
        v.push(PortType::Any);
        v
    }

    /// The JSON/doc name of this type.
    pub fn name(self) -> &'static str {
        match self {
            PortType::Bool => "bool",
            PortType::Int => "int",
            PortType::Float => "float",
            PortType::Vec3 => "vec3",
            PortType::String => "string",
            PortType::BoolArray => "bool[]",
            PortType::IntArray => "int[]",
            PortType::FloatArray => "float[]",
            PortType::Vec3Array => "vec3[]",
            PortType::StringArray => "string[]",
            PortType::Engine(k) => k.name(),
            PortType::Any => "any",
        }
    }

    /// True for int and float (the types a numeric range applies to).
    pub fn is_numeric(self) -> bool {
        matches!(self, PortType::Int | PortType::Float)
    }

    /// True if a value of type `self` may feed a port of type `to`: equal types, `any`, or one
    /// of the documented implicit conversions: int→float, int→vec3 and float→vec3 (splat),
    /// int[]→float[]. Nothing else converts.
    pub fn converts_to(self, to: PortType) -> bool {
        self == to || to == PortType::Any || self.conversion_to(to).is_some()
    }

    /// The implicit conversion from `self` to `to`, if one exists and the types differ.
    pub fn conversion_to(self, to: PortType) -> Option<Conversion> {
        match (self, to) {
            (PortType::Int, PortType::Float) => Some(Conversion::IntToFloat),
            (PortType::Int, PortType::Vec3) => Some(Conversion::IntToVec3),
            (PortType::Float, PortType::Vec3) => Some(Conversion::FloatToVec3),
            (PortType::IntArray, PortType::FloatArray) => Some(Conversion::IntArrayToFloatArray),
            _ => None,
        }
    }
}

/// An implicit conversion applied when a value crosses a connection.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Conversion {
    /// int → float
    IntToFloat,
    /// int → vec3 (splat)
    IntToVec3,
    /// float → vec3 (splat)
    FloatToVec3,
    /// int[] → float[]
    IntArrayToFloatArray,
}

impl fmt::Display for PortType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for PortType {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        PortType::all()
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = PortType::all().iter().map(|t| t.name()).collect();
                format!("unknown type \"{s}\" (types: {})", names.join(", "))
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_name_round_trips() {
        for t in PortType::all() {
            assert_eq!(t.name().parse::<PortType>(), Ok(t));
        }
        assert!("float3".parse::<PortType>().is_err());
    }

    #[test]
    fn only_documented_conversions_exist() {
        let mut found = Vec::new();
        for a in PortType::all() {
            for b in PortType::all() {
                if a != b && b != PortType::Any && a.converts_to(b) {
                    found.push(format!("{a}->{b}"));
                }
            }
        }
        assert_eq!(
            found,
            ["int->float", "int->vec3", "float->vec3", "int[]->float[]"]
        );
    }
}

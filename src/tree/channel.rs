//! Named, typed channels: 125 contiguous values per tile per level, with a background value
//! and resampling rules.

use super::TreeError;
use crate::math::{Interp, Vec3, TILE_VOXELS};

/// One tile's values of a channel.
pub type Block<T> = [T; TILE_VOXELS];

/// The value types a channel may hold.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ValueKind {
    F32,
    Vec3,
    U8,
}

/// How children are reduced to their parent voxel (level of detail).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Restriction {
    /// Mean of the 125 children (accumulated in f64; rounded for u8).
    Mean,
    /// Componentwise minimum.
    Min,
    /// Componentwise maximum (for flags: any child set ⇒ set, bitwise OR for one-bit flags).
    Max,
    /// Bitwise OR (flags); for f32 and Vec3 it acts as `Max`.
    Or,
}

/// A channel value type. Blending is a fixed-order weighted sum (f32, Vec3) or, for flags, the
/// value of largest weight, so results never depend on thread count.
pub trait Value: Copy + Send + Sync + PartialEq + std::fmt::Debug + 'static {
    const KIND: ValueKind;
    /// Weighted combination of `(weight, value)` pairs whose weights sum to 1.
    fn blend(items: &[(f32, Self)]) -> Self;
    fn restrict(rule: Restriction, children: &Block<Self>) -> Self;
    fn wrap(c: Channel<Self>) -> AnyChannel;
    fn unwrap_ref(c: &AnyChannel) -> Option<&Channel<Self>>;
    fn unwrap_mut(c: &mut AnyChannel) -> Option<&mut Channel<Self>>;
    fn unwrap(c: AnyChannel) -> Result<Channel<Self>, AnyChannel>;
    /// Bytes of one value.
    fn size() -> usize {
        std::mem::size_of::<Self>()
    }
}

impl Value for f32 {
    const KIND: ValueKind = ValueKind::F32;
    #[inline]
    fn blend(items: &[(f32, Self)]) -> Self {
        items.iter().fold(0.0, |a, &(w, v)| a + w * v)
    }
    fn restrict(rule: Restriction, c: &Block<Self>) -> Self {
        match rule {
            Restriction::Mean => (c.iter().map(|&v| v as f64).sum::<f64>() / 125.0) as f32,
            Restriction::Min => c.iter().copied().fold(f32::INFINITY, f32::min),
            Restriction::Max | Restriction::Or => {
                c.iter().copied().fold(f32::NEG_INFINITY, f32::max)
            }
        }
    }
    fn wrap(c: Channel<Self>) -> AnyChannel {
        AnyChannel::F32(c)
    }
    fn unwrap_ref(c: &AnyChannel) -> Option<&Channel<Self>> {
        match c {
            AnyChannel::F32(c) => Some(c),
            _ => None,
        }
    }
    fn unwrap_mut(c: &mut AnyChannel) -> Option<&mut Channel<Self>> {
        match c {
            AnyChannel::F32(c) => Some(c),
            _ => None,
        }
    }
    fn unwrap(c: AnyChannel) -> Result<Channel<Self>, AnyChannel> {
        match c {
            AnyChannel::F32(c) => Ok(c),
            other => Err(other),
        }
    }
}

impl Value for Vec3 {
    const KIND: ValueKind = ValueKind::Vec3;
    #[inline]
    fn blend(items: &[(f32, Self)]) -> Self {
        items.iter().fold(Vec3::ZERO, |a, &(w, v)| a + w * v)
    }
    fn restrict(rule: Restriction, c: &Block<Self>) -> Self {
        match rule {
            Restriction::Mean => {
                let s = c.iter().fold(glam::DVec3::ZERO, |a, v| a + v.as_dvec3());
                (s / 125.0).as_vec3()
            }
            Restriction::Min => c.iter().copied().fold(Vec3::INFINITY, Vec3::min),
            Restriction::Max | Restriction::Or => {
                c.iter().copied().fold(Vec3::NEG_INFINITY, Vec3::max)
            }
        }
    }
    fn wrap(c: Channel<Self>) -> AnyChannel {
        AnyChannel::Vec3(c)
    }
    fn unwrap_ref(c: &AnyChannel) -> Option<&Channel<Self>> {
        match c {
            AnyChannel::Vec3(c) => Some(c),
            _ => None,
        }
    }
    fn unwrap_mut(c: &mut AnyChannel) -> Option<&mut Channel<Self>> {
        match c {
            AnyChannel::Vec3(c) => Some(c),
            _ => None,
        }
    }
    fn unwrap(c: AnyChannel) -> Result<Channel<Self>, AnyChannel> {
        match c {
            AnyChannel::Vec3(c) => Ok(c),
            other => Err(other),
        }
    }
}

impl Value for u8 {
    const KIND: ValueKind = ValueKind::U8;
    fn blend(items: &[(f32, Self)]) -> Self {
        let mut best = (f32::NEG_INFINITY, 0u8);
        for &(w, v) in items {
            if w > best.0 {
                best = (w, v);
            }
        }
        best.1
    }
    fn restrict(rule: Restriction, c: &Block<Self>) -> Self {
        match rule {
            Restriction::Mean => {
                let s: u32 = c.iter().map(|&v| v as u32).sum();
                ((s + 62) / 125) as u8
            }
            Restriction::Min => c.iter().copied().min().unwrap_or(0),
            Restriction::Max => c.iter().copied().max().unwrap_or(0),
            Restriction::Or => c.iter().fold(0, |a, &v| a | v),
        }
    }
    fn wrap(c: Channel<Self>) -> AnyChannel {
        AnyChannel::U8(c)
    }
    fn unwrap_ref(c: &AnyChannel) -> Option<&Channel<Self>> {
        match c {
            AnyChannel::U8(c) => Some(c),
            _ => None,
        }
    }
    fn unwrap_mut(c: &mut AnyChannel) -> Option<&mut Channel<Self>> {
        match c {
            AnyChannel::U8(c) => Some(c),
            _ => None,
        }
    }
    fn unwrap(c: AnyChannel) -> Result<Channel<Self>, AnyChannel> {
        match c {
            AnyChannel::U8(c) => Ok(c),
            other => Err(other),
        }
    }
}

/// Declaration of a channel: its name, background value and resampling rules.
#[derive(Clone, Debug, PartialEq)]
pub struct ChannelSpec<T> {
    pub name: String,
    /// Value outside the allocated domain and of new level-0 tiles.
    pub background: T,
    /// Children → parent voxel.
    pub restriction: Restriction,
    /// Parent → new children (refinement, [`crate::tree::TileTree::prolong`]).
    pub prolongation: Interp,
}

impl<T: Value> ChannelSpec<T> {
    pub fn new(name: &str, background: T, restriction: Restriction, prolongation: Interp) -> Self {
        Self {
            name: name.to_string(),
            background,
            restriction,
            prolongation,
        }
    }
}

/// The values of one channel: per level, one 125-value block per tile in tile order.
#[derive(Clone, Debug, PartialEq)]
pub struct Channel<T> {
    pub spec: ChannelSpec<T>,
    pub(crate) levels: Vec<Vec<Block<T>>>,
}

impl<T: Value> Channel<T> {
    /// The blocks of `level` (empty slice for out-of-range levels).
    pub fn level(&self, level: u8) -> &[Block<T>] {
        self.levels
            .get(level as usize)
            .map_or(&[], |v| v.as_slice())
    }
    /// Mutable blocks of `level` (empty slice for out-of-range levels).
    pub fn level_mut(&mut self, level: u8) -> &mut [Block<T>] {
        self.levels
            .get_mut(level as usize)
            .map_or(&mut [], |v| v.as_mut_slice())
    }
    /// Values of one tile.
    pub fn block(&self, tile: super::TileId) -> Result<&Block<T>, TreeError> {
        self.levels
            .get(tile.level as usize)
            .and_then(|l| l.get(tile.index as usize))
            .ok_or(TreeError::TileOutOfRange {
                tile,
                tiles: self.level(tile.level).len(),
            })
    }
    pub fn block_mut(&mut self, tile: super::TileId) -> Result<&mut Block<T>, TreeError> {
        let tiles = self.level(tile.level).len();
        self.levels
            .get_mut(tile.level as usize)
            .and_then(|l| l.get_mut(tile.index as usize))
            .ok_or(TreeError::TileOutOfRange { tile, tiles })
    }
    /// Bytes held by the values.
    pub fn bytes(&self) -> usize {
        self.levels
            .iter()
            .map(|l| l.capacity() * TILE_VOXELS * T::size())
            .sum()
    }
}

/// A channel of any value type (the type-erased form stored in a tree).
#[derive(Clone, Debug, PartialEq)]
pub enum AnyChannel {
    F32(Channel<f32>),
    Vec3(Channel<Vec3>),
    U8(Channel<u8>),
}

impl AnyChannel {
    pub fn name(&self) -> &str {
        match self {
            AnyChannel::F32(c) => &c.spec.name,
            AnyChannel::Vec3(c) => &c.spec.name,
            AnyChannel::U8(c) => &c.spec.name,
        }
    }
    pub fn kind(&self) -> ValueKind {
        match self {
            AnyChannel::F32(_) => ValueKind::F32,
            AnyChannel::Vec3(_) => ValueKind::Vec3,
            AnyChannel::U8(_) => ValueKind::U8,
        }
    }
    pub fn bytes(&self) -> usize {
        match self {
            AnyChannel::F32(c) => c.bytes(),
            AnyChannel::Vec3(c) => c.bytes(),
            AnyChannel::U8(c) => c.bytes(),
        }
    }
}

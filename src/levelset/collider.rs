//! Collider SDFs: analytic primitives with exact signed distance, rigid motion with uniform
//! scale animated in time, the collider's velocity at a point, and sampling into a tree.
//!
//! Every primitive's distance is exact (Euclidean, negative inside). A uniformly scaled,
//! rotated and translated primitive stays exact: `d(p) = s · d_local(R⁻¹(p − x) / s)`.
//! Non-uniform scale is not offered, because it would make the distance only a bound.
//! A triangle mesh ([`Primitive::Mesh`]) is a primitive too: its distance is the exact distance
//! to the nearest triangle, signed by the generalised winding number (see `mesh_sdf`).

use std::sync::Arc;

use super::mesh_sdf::{sample_mesh_sdf, MeshSdf};
use super::LevelSetError;
use crate::math::{DVec3, I64Vec3, Interp};
use crate::tree::{ChannelSpec, Restriction, TileTree, TreeSpec};
pub use glam::DQuat;

/// A shape in its local frame (analytic ones centred at the origin, axes along local y).
#[derive(Clone, Debug, PartialEq)]
pub enum Primitive {
    Sphere {
        radius: f64,
    },
    /// Axis-aligned box with half extents.
    Box {
        half: DVec3,
    },
    /// Segment from −half_height to +half_height on y, swept by `radius`.
    Capsule {
        half_height: f64,
        radius: f64,
    },
    /// Capped cylinder around y.
    Cylinder {
        half_height: f64,
        radius: f64,
    },
    /// Ring of radius `major` in the xz plane, tube radius `minor`.
    Torus {
        major: f64,
        minor: f64,
    },
    /// Half space `normal · p < 0` is inside (normal normalised on use).
    Plane {
        normal: DVec3,
    },
    /// A triangle mesh in its own coordinates, shared (building its hierarchy is the costly
    /// part, so animated copies of a collider share one).
    Mesh(Arc<MeshSdf>),
}

impl Primitive {
    /// Checks the parameters (positive sizes, non-zero normal).
    pub fn validate(&self) -> Result<(), LevelSetError> {
        let pos = |name: &'static str, x: f64| {
            if x.is_finite() && x > 0.0 {
                Ok(())
            } else {
                Err(LevelSetError::BadParameter {
                    name,
                    why: format!("must be finite and > 0, got {x}"),
                })
            }
        };
        match *self {
            Self::Sphere { radius } => pos("radius", radius),
            Self::Box { half } => {
                pos("half.x", half.x)?;
                pos("half.y", half.y)?;
                pos("half.z", half.z)
            }
            Self::Capsule {
                half_height,
                radius,
            }
            | Self::Cylinder {
                half_height,
                radius,
            } => {
                pos("half_height", half_height)?;
                pos("radius", radius)
            }
            Self::Torus { major, minor } => {
                pos("major", major)?;
                pos("minor", minor)
            }
            Self::Plane { normal } => pos("normal length", normal.length()),
            // Checked when the mesh was built (at least one triangle, finite positions).
            Self::Mesh(_) => Ok(()),
        }
    }

    /// Exact signed distance in the local frame.
    pub fn distance(&self, p: DVec3) -> f64 {
        match *self {
            Self::Sphere { radius } => p.length() - radius,
            Self::Box { half } => {
                let q = p.abs() - half;
                q.max(DVec3::ZERO).length() + q.max_element().min(0.0)
            }
            Self::Capsule {
                half_height,
                radius,
            } => {
                let y = p.y.clamp(-half_height, half_height);
                (p - DVec3::new(0.0, y, 0.0)).length() - radius
            }
            Self::Cylinder {
                half_height,
                radius,
            } => {
                let dr = (p.x * p.x + p.z * p.z).sqrt() - radius;
                let dy = p.y.abs() - half_height;
                dr.max(dy).min(0.0) + (dr.max(0.0).powi(2) + dy.max(0.0).powi(2)).sqrt()
            }
            Self::Torus { major, minor } => {
                let r = (p.x * p.x + p.z * p.z).sqrt() - major;
                (r * r + p.y * p.y).sqrt() - minor
            }
            Self::Plane { normal } => normal.normalize().dot(p),
            Self::Mesh(ref mesh) => mesh.signed_distance(p),
        }
    }
}

/// Rigid placement with uniform scale: `world = translation + rotation · (scale · local)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transform {
    pub translation: DVec3,
    pub rotation: DQuat,
    pub scale: f64,
}

impl Default for Transform {
    fn default() -> Self {
        Self {
            translation: DVec3::ZERO,
            rotation: DQuat::IDENTITY,
            scale: 1.0,
        }
    }
}

impl Transform {
    pub fn to_world(&self, local: DVec3) -> DVec3 {
        self.translation + self.rotation * (self.scale * local)
    }
    pub fn to_local(&self, world: DVec3) -> DVec3 {
        self.rotation.inverse() * (world - self.translation) / self.scale
    }
}

/// Motion in time: at time t the collider is placed by
/// `translation(t) = base.translation + velocity · t`,
/// `rotation(t) = exp(angular_velocity · t) · base.rotation` (about the moving centre),
/// `scale(t) = base.scale · (1 + scale_rate · t)`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Motion {
    pub base: Transform,
    pub velocity: DVec3,
    /// Rad/s, world frame.
    pub angular_velocity: DVec3,
    /// Relative growth per second (uniform scale stays exact).
    pub scale_rate: f64,
}

impl Motion {
    pub fn fixed(base: Transform) -> Self {
        Self {
            base,
            ..Default::default()
        }
    }
    /// The transform at time `t`.
    pub fn at(&self, t: f64) -> Transform {
        let w = self.angular_velocity * t;
        Transform {
            translation: self.base.translation + self.velocity * t,
            rotation: DQuat::from_scaled_axis(w) * self.base.rotation,
            scale: self.base.scale * (1.0 + self.scale_rate * t),
        }
    }
}

/// A primitive with its motion: the "collider SDF" node's payload.
#[derive(Clone, Debug, PartialEq)]
pub struct Collider {
    pub shape: Primitive,
    pub motion: Motion,
}

impl Collider {
    /// Checks the primitive and that the scale stays positive at time `t`.
    pub fn validate(&self, t: f64) -> Result<(), LevelSetError> {
        self.shape.validate()?;
        let s = self.motion.at(t).scale;
        if !(s.is_finite() && s > 0.0) {
            return Err(LevelSetError::BadParameter {
                name: "scale",
                why: format!("collider scale at time {t} is {s}; it must stay > 0"),
            });
        }
        Ok(())
    }
    /// Exact signed distance at world point `p` and time `t`.
    pub fn distance(&self, p: DVec3, t: f64) -> f64 {
        self.at(t).distance(p)
    }
    /// The collider placed at time `t`, for many distances at one time: the placement (a
    /// quaternion exponential) is computed once, not per point; the same bits as
    /// [`Self::distance`].
    pub fn at(&self, t: f64) -> Placed<'_> {
        let tr = self.motion.at(t);
        Placed {
            shape: &self.shape,
            inverse: tr.rotation.inverse(),
            tr,
        }
    }
    /// A bound on how fast [`Self::distance`] changes per unit length: 1 for the analytic
    /// primitives (exact Euclidean distances, and rigid motion with uniform scale keeps them
    /// exact); `None` for a mesh, whose sign is its winding number, which an open mesh may
    /// flip away from the surface. Tests that skip the distance where a bound proves the
    /// answer (advection, reseeding) need it.
    pub fn lipschitz(&self) -> Option<f64> {
        match self.shape {
            Primitive::Mesh(_) => None,
            _ => Some(1.0),
        }
    }
    /// Whether the collider's surface at time `t` comes within distance `r` of world point
    /// `p`. For a mesh this stops at the first triangle in reach and skips the sign.
    pub fn surface_within(&self, p: DVec3, t: f64, r: f64) -> bool {
        let tr = self.motion.at(t);
        match &self.shape {
            Primitive::Mesh(mesh) => mesh.surface_within(tr.to_local(p), r / tr.scale),
            shape => (tr.scale * shape.distance(tr.to_local(p))).abs() < r,
        }
    }
    /// Velocity of the collider's material at world point `p` and time `t`:
    /// `v + ω × r + (ṡ/s) r`, with `r = p − translation(t)`.
    pub fn velocity(&self, p: DVec3, t: f64) -> DVec3 {
        let tr = self.motion.at(t);
        let r = p - tr.translation;
        let growth = self.motion.base.scale * self.motion.scale_rate / tr.scale;
        self.motion.velocity + self.motion.angular_velocity.cross(r) + growth * r
    }
}

/// A collider at one time (see [`Collider::at`]).
#[derive(Clone, Copy, Debug)]
pub struct Placed<'a> {
    shape: &'a Primitive,
    tr: Transform,
    /// `tr.rotation.inverse()`, as [`Transform::to_local`] computes it.
    inverse: DQuat,
}

impl Placed<'_> {
    /// [`Collider::distance`] at the placement's time.
    #[inline]
    pub fn distance(&self, p: DVec3) -> f64 {
        let local = self.inverse * (p - self.tr.translation) / self.tr.scale;
        self.tr.scale * self.shape.distance(local)
    }
}

/// Writes the collider's distance at time `t` into every voxel (level of detail included) of
/// the `f32` channel `name`, creating it (background +∞-like 1e30, Mean, Linear) if missing.
pub fn sample_collider(
    tree: &mut TileTree,
    name: &str,
    collider: &Collider,
    t: f64,
) -> Result<(), LevelSetError> {
    collider.validate(t)?;
    if !tree.channel_names().contains(&name) {
        tree.add_channel(ChannelSpec::new(
            name,
            1e30f32,
            Restriction::Mean,
            Interp::Linear,
        ))?;
    }
    match &collider.shape {
        // Per tile, each voxel's nearest-triangle search starts from its neighbour's.
        Primitive::Mesh(mesh) => sample_mesh_sdf(tree, name, mesh, &collider.motion.at(t))?,
        _ => {
            let c = collider.at(t);
            tree.fill(|p| c.distance(p) as f32, name)?
        }
    }
    Ok(())
}

/// Builds a tree over the level-0 tiles `roots` refined where the collider's surface at time
/// `t` is within `band` voxels of a voxel's centre (at each voxel's own size), and samples the
/// distance into channel `name`.
pub fn collider_tree(
    spec: TreeSpec,
    roots: &[I64Vec3],
    collider: &Collider,
    t: f64,
    band: f64,
    name: &str,
) -> Result<TileTree, LevelSetError> {
    collider.validate(t)?;
    if !(band.is_finite() && band > 0.0) {
        return Err(LevelSetError::BadParameter {
            name: "band",
            why: format!("must be finite and > 0 voxels, got {band}"),
        });
    }
    let mut tree = TileTree::build(spec, roots, |v| {
        collider.surface_within(v.centre, t, band * v.size)
    })?;
    sample_collider(&mut tree, name, collider, t)?;
    Ok(tree)
}

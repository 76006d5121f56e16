//! Collider SDFs: distances against closed forms, transforms, velocities, tree sampling.

use floe::levelset::{collider_tree, Collider, DQuat, Motion, Primitive, Transform};
use floe::math::{Aabb, DVec3, I64Vec3, Interp};
use floe::tree::TreeSpec;

fn points() -> Vec<DVec3> {
    (0..2000)
        .map(|i| {
            let t = i as f64;
            DVec3::new(
                (t * 0.731).sin() * 2.0,
                (t * 1.177 + 0.3).sin() * 2.0,
                (t * 0.293 + 1.1).cos() * 2.0,
            )
        })
        .collect()
}

fn at_rest(shape: Primitive) -> Collider {
    Collider {
        shape,
        motion: Motion::fixed(Transform::default()),
    }
}

#[test]
fn primitive_distances_match_closed_forms() {
    let sphere = at_rest(Primitive::Sphere { radius: 0.7 });
    let half = DVec3::new(0.5, 0.3, 0.8);
    let boxc = at_rest(Primitive::Box { half });
    let aabb = Aabb::new(-half, half);
    let capsule = at_rest(Primitive::Capsule {
        half_height: 0.6,
        radius: 0.25,
    });
    let cyl = at_rest(Primitive::Cylinder {
        half_height: 0.4,
        radius: 0.5,
    });
    let torus = at_rest(Primitive::Torus {
        major: 0.9,
        minor: 0.2,
    });
    let plane = at_rest(Primitive::Plane {
        normal: DVec3::new(0.0, 2.0, 0.0),
    });
    for p in points() {
        assert!((sphere.distance(p, 0.0) - (p.length() - 0.7)).abs() < 1e-12);
        assert!(
            (boxc.distance(p, 0.0) - aabb.signed_distance(p)).abs() < 1e-12,
            "{p}"
        );
        // Capsule: distance to the nearest of many points of the segment, minus the radius.
        let seg = (0..=4000)
            .map(|k| (p - DVec3::new(0.0, -0.6 + 1.2 * k as f64 / 4000.0, 0.0)).length())
            .fold(f64::INFINITY, f64::min);
        assert!(
            (capsule.distance(p, 0.0) - (seg - 0.25)).abs() < 1e-3,
            "{p}"
        );
        // Cylinder in (radial, axial) half-plane: a 2D box [0, r] × [−h, h] around the axis.
        let rad = (p.x * p.x + p.z * p.z).sqrt();
        let d2 = Aabb::new(DVec3::new(-0.5, -0.4, -1.0), DVec3::new(0.5, 0.4, 1.0))
            .signed_distance(DVec3::new(rad, p.y, 0.0));
        assert!((cyl.distance(p, 0.0) - d2).abs() < 1e-12, "{p}");
        let ring = DVec3::new(p.x, 0.0, p.z).normalize_or_zero() * 0.9;
        assert!((torus.distance(p, 0.0) - ((p - ring).length() - 0.2)).abs() < 1e-9);
        assert!((plane.distance(p, 0.0) - p.y).abs() < 1e-12);
    }
    assert!(Primitive::Sphere { radius: -1.0 }.validate().is_err());
    assert!(Primitive::Plane {
        normal: DVec3::ZERO
    }
    .validate()
    .is_err());
}

#[test]
fn transforms_keep_distances_exact() {
    let rot = DQuat::from_axis_angle(DVec3::new(1.0, 2.0, -0.5).normalize(), 0.9);
    let half = DVec3::new(0.5, 0.3, 0.8);
    let c = Collider {
        shape: Primitive::Box { half },
        motion: Motion::fixed(Transform {
            translation: DVec3::new(0.3, -0.2, 0.1),
            rotation: rot,
            scale: 1.5,
        }),
    };
    let aabb = Aabb::new(-half * 1.5, half * 1.5);
    for p in points() {
        let local = rot.inverse() * (p - DVec3::new(0.3, -0.2, 0.1));
        assert!((c.distance(p, 0.0) - aabb.signed_distance(local)).abs() < 1e-9);
    }
}

/// The analytic primitives claim the Lipschitz bound 1 (advection and reseeding skip their
/// tests on it), moved, rotated and scaled: no pair of points has a larger distance change.
#[test]
fn analytic_distances_are_one_lipschitz() {
    let motion = Motion {
        base: Transform {
            translation: DVec3::new(0.2, -0.1, 0.3),
            rotation: DQuat::from_axis_angle(DVec3::new(-1.0, 0.5, 2.0).normalize(), 0.7),
            scale: 1.3,
        },
        velocity: DVec3::new(0.5, 0.0, -0.2),
        angular_velocity: DVec3::new(0.0, 2.0, 1.0),
        scale_rate: 0.4,
    };
    let shapes = [
        Primitive::Sphere { radius: 0.7 },
        Primitive::Box {
            half: DVec3::new(0.5, 0.3, 0.8),
        },
        Primitive::Capsule {
            half_height: 0.6,
            radius: 0.25,
        },
        Primitive::Cylinder {
            half_height: 0.4,
            radius: 0.5,
        },
        Primitive::Torus {
            major: 0.9,
            minor: 0.2,
        },
        Primitive::Plane {
            normal: DVec3::new(0.3, 2.0, -1.0),
        },
    ];
    let pts = points();
    for shape in shapes {
        let c = Collider { shape, motion };
        assert_eq!(c.lipschitz(), Some(1.0), "{:?}", c.shape);
        let mut worst = 0f64;
        for (i, &p) in pts.iter().enumerate() {
            // Near pairs (a voxel apart) and far ones.
            for q in [
                p + DVec3::new(0.01, -0.02, 0.015),
                pts[(i * 7 + 3) % pts.len()],
            ] {
                let ratio = (c.distance(p, 0.7) - c.distance(q, 0.7)).abs() / (p - q).length();
                worst = worst.max(ratio);
            }
        }
        assert!(worst <= 1.0 + 1e-9, "{:?}: {worst}", c.shape);
    }
}

#[test]
fn rotating_collider_velocity_is_omega_cross_r() {
    let omega = DVec3::new(0.2, 1.5, -0.4);
    let v = DVec3::new(0.5, 0.0, -1.0);
    let c = Collider {
        shape: Primitive::Torus {
            major: 0.8,
            minor: 0.2,
        },
        motion: Motion {
            base: Transform {
                translation: DVec3::new(0.1, 0.2, 0.3),
                ..Default::default()
            },
            velocity: v,
            angular_velocity: omega,
            scale_rate: 0.0,
        },
    };
    let t = 0.7;
    for p in points() {
        let centre = DVec3::new(0.1, 0.2, 0.3) + v * t;
        let want = v + omega.cross(p - centre);
        assert!((c.velocity(p, t) - want).length() < 1e-12);
        // The material point at p moves with that velocity (central difference of the motion).
        let local = c.motion.at(t).to_local(p);
        let dt = 1e-5;
        let fd = (c.motion.at(t + dt).to_world(local) - c.motion.at(t - dt).to_world(local))
            / (2.0 * dt);
        assert!((fd - want).length() < 1e-6, "{fd} vs {want}");
        // The distance moves with the body.
        assert!(
            (c.distance(p, t) - c.distance(c.motion.at(0.0).to_world(local), 0.0)).abs() < 1e-9
        );
    }
    // Growing collider: radial velocity ṡ/s · r.
    let g = Collider {
        shape: Primitive::Sphere { radius: 1.0 },
        motion: Motion {
            scale_rate: 0.5,
            ..Default::default()
        },
    };
    let p = DVec3::new(1.5, 0.0, 0.0);
    assert!((g.velocity(p, 2.0) - DVec3::new(0.5 * 1.5 / 2.0, 0.0, 0.0)).length() < 1e-12);
    assert!((g.distance(p, 2.0) - (1.5 - 2.0)).abs() < 1e-12);
    assert!(g.validate(-2.0).is_err());
}

#[test]
fn collider_sampled_into_a_band_tree() {
    let c = Collider {
        shape: Primitive::Capsule {
            half_height: 0.4,
            radius: 0.3,
        },
        motion: Motion::fixed(Transform {
            rotation: DQuat::from_rotation_z(0.6),
            ..Default::default()
        }),
    };
    let spec = TreeSpec::new(DVec3::ZERO, 0.25, 3).unwrap();
    let roots: Vec<I64Vec3> = (0..8)
        .map(|i| I64Vec3::new(i & 1, i >> 1 & 1, i >> 2 & 1) - I64Vec3::ONE)
        .collect();
    let tree = collider_tree(spec, &roots, &c, 0.0, 1.5, "solid").unwrap();
    let stats = tree.level_stats();
    assert!(stats[2].leaf_voxels > 10_000, "{stats:?}");
    let mut acc = tree.accessor::<f32>("solid").unwrap();
    for p in points() {
        let p = p * 0.5;
        let d = c.distance(p, 0.0);
        if d.abs() < 0.02 {
            // Finest band: linear interpolation of an exact distance, error O(h²κ).
            let s = acc.sample(p, Interp::Linear) as f64;
            assert!((s - d).abs() < 2e-3, "at {p}: {s} vs {d}");
            assert_eq!(acc.locate(p).unwrap().0.level, 2);
        }
    }
    assert!(collider_tree(spec, &roots, &c, 0.0, -1.0, "solid").is_err());
}

//! Triangle mesh → signed distance: exact unsigned distance to the nearest triangle through a
//! bounding-volume hierarchy, and the sign from the generalised winding number (Jacobson et
//! al. 2013) with the hierarchical far-field expansion of Barill et al. 2018 ("fast winding
//! numbers"), so a triangle soup with holes or flipped-free but open patches still gets a
//! usable inside/outside: inside where the winding number exceeds ½.
//!
//! A [`MeshSdf`] is built once from positions and index triples (a `TriMesh` from `io` is
//! converted by the caller, so `levelset` does not depend on `io`). [`sample_mesh_sdf`] writes
//! the distance into every voxel of every level of a tree, tiles in parallel, each voxel
//! starting its nearest-triangle search from its predecessor's triangle. The result is a pure
//! function of the voxel centre, so it is identical at any thread count.
//!
//! Accuracy: point queries give the exact distance (f64 arithmetic on the f32 vertices);
//! [`sample_mesh_sdf`] is exact within [`EXACT_VOXELS`] voxels of the surface (at each voxel's
//! level) and a lower bound within [`FAR_RELATIVE`] beyond. The winding number is exact for
//! clusters near the query and replaced by a cluster's dipole and first moment when the query
//! is more than [`FAR_FIELD_BETA`] cluster radii away (an error of a few hundredths, against
//! the 0 / 1 of a closed mesh).
//!
//! ```
//! use floe::levelset::MeshSdf;
//! use floe::math::{DVec3, Vec3};
//! // A tetrahedron, outward-oriented.
//! let p = [Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::Z];
//! let t = [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]];
//! let sdf = MeshSdf::new(&p, &t).unwrap();
//! let inside = DVec3::splat(0.1);
//! assert!((sdf.winding_number(inside) - 1.0).abs() < 1e-9);
//! assert!((sdf.signed_distance(inside) + 0.1).abs() < 1e-6);
//! assert!((sdf.signed_distance(DVec3::new(-1.0, 0.2, 0.2)) - 1.0).abs() < 1e-6);
//! ```

use std::fmt;

use super::collider::Transform;
use super::LevelSetError;
use crate::math::{voxel_local, DVec3, I64Vec3, Interp, Vec3};
use crate::tree::{ChannelSpec, Restriction, TileTree};

/// Triangles per BVH leaf.
const LEAF_SIZE: usize = 4;
/// A cluster's far-field expansion is used when the query point is more than this many
/// cluster radii from the cluster's centre (Barill et al. use 2).
pub const FAR_FIELD_BETA: f64 = 2.0;
/// [`sample_mesh_sdf`] computes the exact distance out to this many voxels of each voxel's own
/// level; farther out it may return a lower bound within [`FAR_RELATIVE`] of the distance.
pub const EXACT_VOXELS: f64 = 8.0;
/// Relative accuracy of the (conservative, never too large) distance beyond the exact band.
pub const FAR_RELATIVE: f64 = 0.1;
/// Deeper than any median-split hierarchy over `u32` triangles (depth ≤ 31) needs.
const STACK: usize = 96;

/// A BVH node: bounding box; a leaf holds triangles `start..start + count`, an inner node
/// (`count == 0`) has its two children at `start` and `start + 1`.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Node {
    lo: Vec3,
    hi: Vec3,
    start: u32,
    count: u32,
}

/// Far-field data of a cluster: area-weighted centre, radius around it (bounds every vertex),
/// sum of area vectors (the dipole), and the first moment `Σ (c_i − centre) ⊗ A_i`.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Moments {
    centre: Vec3,
    radius: f32,
    dipole: Vec3,
    first: [f32; 9],
}

/// A triangle soup prepared for distance and winding-number queries. See the module doc.
#[derive(Clone, PartialEq)]
pub struct MeshSdf {
    /// Triangle corners in BVH order (leaves reference contiguous ranges).
    tris: Vec<[Vec3; 3]>,
    nodes: Vec<Node>,
    moments: Vec<Moments>,
    /// See [`MeshSdf::is_closed`].
    closed: bool,
}

/// Every undirected edge used equally often in both directions (sorted edge keys, no hashing,
/// so the cost is one sort of 3 keys per triangle).
fn is_closed(triangles: &[[u32; 3]]) -> bool {
    let mut edges: Vec<(u32, u32, i32)> = Vec::with_capacity(3 * triangles.len());
    for t in triangles {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            match a.cmp(&b) {
                std::cmp::Ordering::Less => edges.push((a, b, 1)),
                std::cmp::Ordering::Greater => edges.push((b, a, -1)),
                std::cmp::Ordering::Equal => {}
            }
        }
    }
    edges.sort_unstable();
    edges
        .chunk_by(|x, y| (x.0, x.1) == (y.0, y.1))
        .all(|run| run.iter().map(|e| e.2).sum::<i32>() == 0)
}

impl fmt::Debug for MeshSdf {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (lo, hi) = self.bounds();
        write!(
            f,
            "MeshSdf({} triangles, {} nodes, bounds {lo}..{hi})",
            self.tris.len(),
            self.nodes.len()
        )
    }
}

fn bad(name: &'static str, why: String) -> LevelSetError {
    LevelSetError::BadParameter { name, why }
}

#[inline]
fn d3(v: Vec3) -> DVec3 {
    v.as_dvec3()
}

impl MeshSdf {
    /// Prepares the triangles `triangles` (indices into `positions`). Errors: no triangles, an
    /// index out of range, a non-finite position used by a triangle, more than 2³¹ triangles.
    pub fn new(positions: &[Vec3], triangles: &[[u32; 3]]) -> Result<Self, LevelSetError> {
        if triangles.is_empty() {
            return Err(bad("triangles", "the mesh has no triangles".into()));
        }
        if triangles.len() > (u32::MAX / 2) as usize {
            return Err(bad(
                "triangles",
                format!("{} triangles exceed the limit of 2^31", triangles.len()),
            ));
        }
        let mut tris = Vec::with_capacity(triangles.len());
        for (t, tri) in triangles.iter().enumerate() {
            let mut c = [Vec3::ZERO; 3];
            for k in 0..3 {
                let i = tri[k] as usize;
                let p = *positions.get(i).ok_or_else(|| {
                    bad(
                        "triangles",
                        format!(
                            "triangle {t} uses vertex {i}, expected an index below {}",
                            positions.len()
                        ),
                    )
                })?;
                if !p.is_finite() {
                    return Err(bad(
                        "positions",
                        format!("vertex {i} (used by triangle {t}) is not finite: {p}"),
                    ));
                }
                c[k] = p;
            }
            tris.push(c);
        }
        let centroids: Vec<Vec3> = tris.iter().map(|t| (t[0] + t[1] + t[2]) / 3.0).collect();
        let mut order: Vec<u32> = (0..tris.len() as u32).collect();
        let mut nodes = vec![Node {
            lo: Vec3::ZERO,
            hi: Vec3::ZERO,
            start: 0,
            count: 0,
        }];
        build(&mut nodes, 0, &mut order, 0, &tris, &centroids);
        let tris: Vec<[Vec3; 3]> = order.iter().map(|&i| tris[i as usize]).collect();
        let moments = moments(&nodes, &tris);
        Ok(Self {
            tris,
            nodes,
            moments,
            closed: is_closed(triangles),
        })
    }

    /// Whether every edge is used as often in one direction as in the other (a closed mesh,
    /// consistently oriented, by its indices). Then the winding number is an integer off the
    /// surface and changes only across a triangle, so [`sample_mesh_sdf`] carries a voxel's
    /// sign to the next voxel when that lies inside the triangle-free ball of the distance.
    pub fn is_closed(&self) -> bool {
        self.closed
    }

    /// Number of triangles.
    pub fn triangle_count(&self) -> usize {
        self.tris.len()
    }

    /// Bounding box of all triangles.
    pub fn bounds(&self) -> (DVec3, DVec3) {
        (d3(self.nodes[0].lo), d3(self.nodes[0].hi))
    }

    /// Distance from `p` to the nearest triangle.
    pub fn unsigned_distance(&self, p: DVec3) -> f64 {
        self.nearest(p, 0, f64::INFINITY, 0.0).0.sqrt()
    }

    /// The generalised winding number at `p`: 1 inside a closed outward-oriented mesh, 0
    /// outside, in between near holes (exact for the clusters near `p`, a second-order
    /// far-field expansion for distant ones).
    pub fn winding_number(&self, p: DVec3) -> f64 {
        let mut w = 0.0;
        let mut stack = [0u32; STACK];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let n = stack[top] as usize;
            let m = &self.moments[n];
            let x = d3(m.centre) - p;
            let dist = x.length();
            if dist > FAR_FIELD_BETA * m.radius as f64 {
                w += far_field(m, x, dist);
                continue;
            }
            let node = self.nodes[n];
            if node.count > 0 {
                for t in &self.tris[node.start as usize..(node.start + node.count) as usize] {
                    w += triangle_winding(t, p);
                }
            } else {
                stack[top] = node.start;
                stack[top + 1] = node.start + 1;
                top += 2;
            }
        }
        w / (4.0 * std::f64::consts::PI)
    }

    /// Signed distance at `p`: the distance to the nearest triangle, negative where the
    /// winding number exceeds ½.
    pub fn signed_distance(&self, p: DVec3) -> f64 {
        self.signed_distance_from(p, 0).0
    }

    /// [`Self::signed_distance`] with the search started from triangle `hint` (an index in
    /// this structure's order, as returned): returns the distance and the nearest triangle,
    /// which makes a good hint for a neighbouring point.
    pub fn signed_distance_from(&self, p: DVec3, hint: u32) -> (f64, u32) {
        self.signed_distance_banded(p, hint, f64::INFINITY, 0.0)
    }

    /// [`Self::signed_distance_from`], exact where the distance is at most `exact_within`;
    /// farther out the magnitude may be a lower bound `(1 − relative) d ≤ |result| ≤ d`. The
    /// nearest-triangle search far from a surface (the middle of a sphere is equally far from
    /// every triangle) otherwise visits most of the hierarchy.
    pub fn signed_distance_banded(
        &self,
        p: DVec3,
        hint: u32,
        exact_within: f64,
        relative: f64,
    ) -> (f64, u32) {
        let (d2, t) = self.nearest(p, hint, exact_within, relative);
        let d = d2.sqrt();
        let inside = self.winding_number(p) > 0.5;
        (if inside { -d } else { d }, t)
    }

    /// [`Self::signed_distance_banded`] where a point `known` with signed distance `known_d`
    /// (from this function or the banded one) may give the sign: for a closed mesh, if `p`
    /// lies strictly inside the ball of radius `|known_d|` around `known` — which no triangle
    /// enters — the winding number is the same at both, so the sign is copied instead of
    /// evaluating the winding number. Same result as the banded function otherwise.
    fn signed_distance_near(
        &self,
        p: DVec3,
        hint: u32,
        exact_within: f64,
        relative: f64,
        known: Option<(DVec3, f64)>,
    ) -> (f64, u32) {
        if let (true, Some((q, dq))) = (self.closed, known) {
            // The margin covers the rounding of the distances (f64 on f32 vertices).
            if (p - q).length() < dq.abs() * (1.0 - 1e-6) {
                let (d2, t) = self.nearest(p, hint, exact_within, relative);
                let d = d2.sqrt();
                return (if dq < 0.0 { -d } else { d }, t);
            }
        }
        self.signed_distance_banded(p, hint, exact_within, relative)
    }

    /// Whether some triangle lies within distance `r` of `p` (stops at the first one).
    pub fn surface_within(&self, p: DVec3, r: f64) -> bool {
        let r2 = r * r;
        let mut stack = [0u32; STACK];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let node = self.nodes[stack[top] as usize];
            if box_dist2(&node, p) >= r2 {
                continue;
            }
            if node.count > 0 {
                let range = node.start as usize..(node.start + node.count) as usize;
                if self.tris[range].iter().any(|t| tri_dist2(t, p) < r2) {
                    return true;
                }
            } else {
                stack[top] = node.start;
                stack[top + 1] = node.start + 1;
                top += 2;
            }
        }
        false
    }

    /// Squared distance to the nearest triangle and its index, branch and bound from `hint`.
    /// The minimum is over exactly computed per-triangle values, so it does not depend on the
    /// hint or the visiting order. While the best distance exceeds `exact_within`, nodes
    /// closer than the best by less than the factor `1 − relative` are skipped too; if such a
    /// skip may have mattered, the result is shrunk by that factor, a lower bound.
    fn nearest(&self, p: DVec3, hint: u32, exact_within: f64, relative: f64) -> (f64, u32) {
        let hint = if (hint as usize) < self.tris.len() {
            hint
        } else {
            0
        };
        let exact2 = exact_within * exact_within;
        let shrink2 = (1.0 - relative.clamp(0.0, 0.9)).powi(2);
        let mut best = tri_dist2(&self.tris[hint as usize], p);
        let mut best_t = hint;
        let mut relaxed = false;
        let mut stack = [0u32; STACK];
        let mut top = 1;
        stack[0] = 0;
        while top > 0 {
            top -= 1;
            let n = stack[top] as usize;
            let bd = box_dist2(&self.nodes[n], p);
            if bd >= best {
                continue;
            }
            if best > exact2 && bd >= shrink2 * best {
                relaxed = true;
                continue;
            }
            let node = self.nodes[n];
            if node.count > 0 {
                for t in node.start..node.start + node.count {
                    let d = tri_dist2(&self.tris[t as usize], p);
                    if d < best {
                        best = d;
                        best_t = t;
                    }
                }
            } else {
                let (a, b) = (node.start, node.start + 1);
                let da = box_dist2(&self.nodes[a as usize], p);
                let db = box_dist2(&self.nodes[b as usize], p);
                // Nearer child on top of the stack, so it is searched first.
                let (near, far) = if da <= db { (a, b) } else { (b, a) };
                stack[top] = far;
                stack[top + 1] = near;
                top += 2;
            }
        }
        // A skipped node was at least `shrink2 · best` away; if the best is below
        // `shrink2 · exact2` no skip can have hidden a nearer triangle.
        if relaxed && best > shrink2 * exact2 {
            best *= shrink2;
        }
        (best, best_t)
    }
}

/// Median split on the longest axis of the centroids' box; ties broken by triangle index so
/// the hierarchy is a function of the input alone.
fn build(
    nodes: &mut Vec<Node>,
    node: usize,
    order: &mut [u32],
    offset: usize,
    tris: &[[Vec3; 3]],
    centroids: &[Vec3],
) {
    let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    let (mut clo, mut chi) = (lo, hi);
    for &t in order.iter() {
        for v in tris[t as usize] {
            lo = lo.min(v);
            hi = hi.max(v);
        }
        let c = centroids[t as usize];
        clo = clo.min(c);
        chi = chi.max(c);
    }
    if order.len() <= LEAF_SIZE {
        nodes[node] = Node {
            lo,
            hi,
            start: offset as u32,
            count: order.len() as u32,
        };
        return;
    }
    let ext = chi - clo;
    let axis = if ext.x >= ext.y && ext.x >= ext.z {
        0
    } else if ext.y >= ext.z {
        1
    } else {
        2
    };
    let mid = order.len() / 2;
    order.select_nth_unstable_by(mid, |&a, &b| {
        centroids[a as usize][axis]
            .total_cmp(&centroids[b as usize][axis])
            .then(a.cmp(&b))
    });
    let child = nodes.len();
    let empty = nodes[node];
    nodes.push(empty);
    nodes.push(empty);
    nodes[node] = Node {
        lo,
        hi,
        start: child as u32,
        count: 0,
    };
    let (left, right) = order.split_at_mut(mid);
    build(nodes, child, left, offset, tris, centroids);
    build(nodes, child + 1, right, offset + mid, tris, centroids);
}

/// Far-field moments bottom-up (children always have larger indices than their parent).
fn moments(nodes: &[Node], tris: &[[Vec3; 3]]) -> Vec<Moments> {
    #[derive(Clone, Copy, Default)]
    struct M {
        area: f64,
        centre: DVec3,
        radius: f64,
        dipole: DVec3,
        first: [DVec3; 3], // rows: first[k] = Σ δ_k A
    }
    let mut ms = vec![M::default(); nodes.len()];
    for n in (0..nodes.len()).rev() {
        let node = nodes[n];
        let mut m = M::default();
        if node.count > 0 {
            let ts = &tris[node.start as usize..(node.start + node.count) as usize];
            let mut sum_c = DVec3::ZERO;
            let mut sum_plain = DVec3::ZERO;
            for t in ts {
                let (a, b, c) = (d3(t[0]), d3(t[1]), d3(t[2]));
                let av = 0.5 * (b - a).cross(c - a);
                let w = av.length();
                let cen = (a + b + c) / 3.0;
                m.area += w;
                sum_c += w * cen;
                sum_plain += cen;
                m.dipole += av;
            }
            m.centre = if m.area > 0.0 {
                sum_c / m.area
            } else {
                sum_plain / ts.len() as f64
            };
            for t in ts {
                let (a, b, c) = (d3(t[0]), d3(t[1]), d3(t[2]));
                let av = 0.5 * (b - a).cross(c - a);
                let delta = (a + b + c) / 3.0 - m.centre;
                for k in 0..3 {
                    m.first[k] += delta[k] * av;
                }
                for v in [a, b, c] {
                    m.radius = m.radius.max((v - m.centre).length());
                }
            }
        } else {
            let (l, r) = (ms[node.start as usize], ms[node.start as usize + 1]);
            m.area = l.area + r.area;
            m.centre = if m.area > 0.0 {
                (l.area * l.centre + r.area * r.centre) / m.area
            } else {
                0.5 * (l.centre + r.centre)
            };
            m.dipole = l.dipole + r.dipole;
            for c in [l, r] {
                let delta = c.centre - m.centre;
                for k in 0..3 {
                    m.first[k] += c.first[k] + delta[k] * c.dipole;
                }
                m.radius = m.radius.max(delta.length() + c.radius);
            }
        }
        ms[n] = m;
    }
    ms.iter()
        .enumerate()
        .map(|(n, m)| {
            let mut first = [0f32; 9];
            for k in 0..3 {
                for j in 0..3 {
                    first[3 * k + j] = m.first[k][j] as f32;
                }
            }
            // The merged radius grows with every level; the box's farthest corner also
            // bounds every vertex, and is tighter high up in the hierarchy.
            let (lo, hi) = (d3(nodes[n].lo), d3(nodes[n].hi));
            let corner = (m.centre - lo).abs().max((hi - m.centre).abs()).length();
            let radius = m.radius.min(corner);
            Moments {
                centre: m.centre.as_vec3(),
                // Rounding the centre to f32 moves it by < 1 ulp: widen the radius to cover it.
                radius: (radius * (1.0 + 1e-6) + 1e-30) as f32,
                dipole: m.dipole.as_vec3(),
                first,
            }
        })
        .collect()
}

/// Solid angle of a cluster seen from the query, `x = centre − query`, `d = |x|`:
/// `D·F(x) + Σ_kj M_kj J_jk(x)` with `F(x) = x/|x|³` and its Jacobian `J = I/d³ − 3xxᵀ/d⁵`.
#[inline]
fn far_field(m: &Moments, x: DVec3, d: f64) -> f64 {
    let d3inv = 1.0 / (d * d * d);
    let dip = d3(m.dipole).dot(x) * d3inv;
    let f = &m.first;
    let trace = (f[0] + f[4] + f[8]) as f64;
    let mut xmx = 0.0;
    for k in 0..3 {
        for j in 0..3 {
            xmx += x[k] * f[3 * k + j] as f64 * x[j];
        }
    }
    dip + trace * d3inv - 3.0 * xmx * d3inv / (d * d)
}

/// A triangle's solid angle from `q`: its dipole at the centroid when `q` is more than
/// [`FAR_FIELD_BETA`] circumradii away (the first moment about the centroid vanishes, so this
/// is the same first-order expansion as for clusters), exact otherwise.
#[inline]
fn triangle_winding(t: &[Vec3; 3], q: DVec3) -> f64 {
    let (a, b, c) = (d3(t[0]), d3(t[1]), d3(t[2]));
    let centre = (a + b + c) / 3.0;
    let r2 = (a - centre)
        .length_squared()
        .max((b - centre).length_squared())
        .max((c - centre).length_squared());
    let x = centre - q;
    let d2 = x.length_squared();
    if d2 > FAR_FIELD_BETA * FAR_FIELD_BETA * r2 {
        let area = 0.5 * (b - a).cross(c - a);
        area.dot(x) / (d2 * d2.sqrt())
    } else {
        solid_angle(t, q)
    }
}

/// Signed solid angle of a triangle seen from `q` (Van Oosterom & Strackee 1983): positive
/// when `q` is behind the triangle (on the side its normal points away from).
#[inline]
fn solid_angle(t: &[Vec3; 3], q: DVec3) -> f64 {
    let (a, b, c) = (d3(t[0]) - q, d3(t[1]) - q, d3(t[2]) - q);
    let (la, lb, lc) = (a.length(), b.length(), c.length());
    let num = a.dot(b.cross(c));
    let den = la * lb * lc + a.dot(b) * lc + b.dot(c) * la + c.dot(a) * lb;
    2.0 * num.atan2(den)
}

#[inline]
fn box_dist2(n: &Node, p: DVec3) -> f64 {
    let q = p.max(d3(n.lo)).min(d3(n.hi));
    (p - q).length_squared()
}

/// Squared distance from `p` to a triangle (closest point by Voronoi regions, Ericson 2004).
#[inline]
fn tri_dist2(t: &[Vec3; 3], p: DVec3) -> f64 {
    let (a, b, c) = (d3(t[0]), d3(t[1]), d3(t[2]));
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return ap.length_squared();
    }
    let bp = p - b;
    let (d3_, d4) = (ab.dot(bp), ac.dot(bp));
    if d3_ >= 0.0 && d4 <= d3_ {
        return bp.length_squared();
    }
    let vc = d1 * d4 - d3_ * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3_ <= 0.0 {
        let v = d1 / (d1 - d3_);
        return (ap - v * ab).length_squared();
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return cp.length_squared();
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return (ap - w * ac).length_squared();
    }
    let va = d3_ * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3_) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3_) / ((d4 - d3_) + (d5 - d6));
        return (p - (b + w * (c - b))).length_squared();
    }
    let denom = va + vb + vc;
    if denom.abs() < f64::MIN_POSITIVE {
        // Degenerate (zero-area) triangle that fell through: its three edges bound it.
        return seg_dist2(a, b, p)
            .min(seg_dist2(b, c, p))
            .min(seg_dist2(c, a, p));
    }
    let (v, w) = (vb / denom, vc / denom);
    (ap - v * ab - w * ac).length_squared()
}

fn seg_dist2(a: DVec3, b: DVec3, p: DVec3) -> f64 {
    let ab = b - a;
    let l = ab.length_squared();
    let s = if l > 0.0 {
        ((p - a).dot(ab) / l).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p - a - s * ab).length_squared()
}

/// Writes the signed distance of `mesh` placed by `placement` (world = translation + rotation
/// · scale · local) into every voxel (level of detail included) of the `f32` channel `name`,
/// creating it (background 1e30, Mean, Linear) if missing. Tiles of each level in parallel;
/// the values do not depend on the thread count. The distance is exact within
/// [`EXACT_VOXELS`] voxels (of the voxel's own level) of the surface; farther out it is a lower
/// bound within [`FAR_RELATIVE`] of the distance (conservative: never too large). The sign is
/// the winding number's; for a closed mesh ([`MeshSdf::is_closed`]) a voxel inside the
/// triangle-free ball of the previous voxel of its tile copies that voxel's sign, which is the
/// same thing without evaluating the winding number.
pub fn sample_mesh_sdf(
    tree: &mut TileTree,
    name: &str,
    mesh: &MeshSdf,
    placement: &Transform,
) -> Result<(), LevelSetError> {
    let s = placement.scale;
    if !(s.is_finite() && s > 0.0) {
        return Err(bad(
            "scale",
            format!("mesh placement scale is {s}; it must be finite and > 0"),
        ));
    }
    if !tree.channel_names().contains(&name) {
        tree.add_channel(ChannelSpec::new(
            name,
            1e30f32,
            Restriction::Mean,
            Interp::Linear,
        ))?;
    }
    let spec = *tree.spec();
    let exact_local = EXACT_VOXELS / s;
    for level in 0..spec.levels {
        let topo = tree.topology();
        let origins = topo
            .level_tiles(level)
            .map(|id| topo.tile_origin_voxel(id))
            .collect::<Result<Vec<I64Vec3>, _>>()?;
        tree.par_level_mut::<f32>(name, level, |id, block| {
            let origin = origins[id.index as usize];
            let mut hint = 0;
            let mut known = None;
            for (v, x) in block.iter_mut().enumerate() {
                let p = placement.to_local(spec.voxel_centre(level, origin + voxel_local(v)));
                let (d, t) = mesh.signed_distance_near(
                    p,
                    hint,
                    exact_local * spec.voxel_size(level),
                    FAR_RELATIVE,
                    known,
                );
                hint = t;
                known = Some((p, d));
                *x = (s * d) as f32;
            }
        })?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube() -> (Vec<Vec3>, Vec<[u32; 3]>) {
        let p: Vec<Vec3> = (0..8)
            .map(|i| Vec3::new((i & 1) as f32, (i >> 1 & 1) as f32, (i >> 2 & 1) as f32))
            .collect();
        // Outward quads, split in two.
        let quads = [
            [0, 2, 3, 1],
            [4, 5, 7, 6],
            [0, 1, 5, 4],
            [2, 6, 7, 3],
            [0, 4, 6, 2],
            [1, 3, 7, 5],
        ];
        let mut t = Vec::new();
        for q in quads {
            t.push([q[0], q[1], q[2]]);
            t.push([q[0], q[2], q[3]]);
        }
        (p, t)
    }

    #[test]
    fn triangle_distance_matches_sampled_minimum() {
        let t = [
            Vec3::new(0.1, -0.3, 0.2),
            Vec3::new(1.2, 0.1, -0.4),
            Vec3::new(0.3, 0.9, 0.5),
        ];
        let mut s = 12345u64;
        let mut rnd = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 * 4.0 - 2.0
        };
        for _ in 0..200 {
            let p = DVec3::new(rnd(), rnd(), rnd());
            let exact = tri_dist2(&t, p).sqrt();
            let mut best = f64::INFINITY;
            let n = 300;
            for i in 0..=n {
                for j in 0..=n - i {
                    let (u, v) = (i as f64 / n as f64, j as f64 / n as f64);
                    let q = d3(t[0]) + u * d3(t[1] - t[0]) + v * d3(t[2] - t[0]);
                    best = best.min((q - p).length());
                }
            }
            assert!(
                exact <= best + 1e-6 && best - exact < 5e-3,
                "{p}: {exact} vs {best}"
            );
        }
    }

    #[test]
    fn fast_winding_number_is_close_to_the_exact_sum() {
        // A finely split cube (many clusters), queried inside, outside and near the faces.
        let (p, t) = cube();
        let mut pos = Vec::new();
        let mut tri = Vec::new();
        let k = 12;
        for &[a, b, c] in &t {
            let (a, b, c) = (p[a as usize], p[b as usize], p[c as usize]);
            for i in 0..k {
                for j in 0..k - i {
                    let at = |u: usize, v: usize| {
                        a + (b - a) * (u as f32 / k as f32) + (c - a) * (v as f32 / k as f32)
                    };
                    let base = pos.len() as u32;
                    pos.extend([at(i, j), at(i + 1, j), at(i, j + 1)]);
                    tri.push([base, base + 1, base + 2]);
                    if i + j + 1 < k {
                        let base = pos.len() as u32;
                        pos.extend([at(i + 1, j), at(i + 1, j + 1), at(i, j + 1)]);
                        tri.push([base, base + 1, base + 2]);
                    }
                }
            }
        }
        let sdf = MeshSdf::new(&pos, &tri).unwrap();
        assert!(sdf.nodes.len() > 100);
        let mut worst: f64 = 0.0;
        for i in 0..15 {
            for j in 0..15 {
                let q = DVec3::new(-0.7 + 0.17 * i as f64, 0.5 + 0.01 * j as f64, 0.31);
                let exact: f64 = sdf.tris.iter().map(|t| solid_angle(t, q)).sum::<f64>()
                    / (4.0 * std::f64::consts::PI);
                worst = worst.max((sdf.winding_number(q) - exact).abs());
            }
        }
        // First-order expansion at β = 2: errors of ~(r/d)² times a cluster's solid angle.
        assert!(worst < 0.03, "fast winding number off by {worst}");
    }

    #[test]
    fn box_is_exact_and_bad_input_is_an_error() {
        let (p, t) = cube();
        let sdf = MeshSdf::new(&p, &t).unwrap();
        let half = DVec3::splat(0.5);
        for q in [
            DVec3::new(0.5, 0.5, 0.5),
            DVec3::new(0.2, 0.7, 0.4),
            DVec3::new(1.7, -0.3, 0.5),
            DVec3::new(-2.0, 3.0, 4.0),
        ] {
            let r = (q - half).abs() - half;
            let exact = r.max(DVec3::ZERO).length() + r.max_element().min(0.0);
            assert!((sdf.signed_distance(q) - exact).abs() < 1e-6, "{q}");
            assert!(sdf.surface_within(q, exact.abs() + 1e-3));
            assert!(!sdf.surface_within(q, exact.abs() - 1e-3));
        }
        assert!(MeshSdf::new(&p, &[]).is_err());
        assert!(MeshSdf::new(&p, &[[0, 1, 8]]).is_err());
        let mut nan = p.clone();
        nan[3].y = f32::NAN;
        assert!(MeshSdf::new(&nan, &t).is_err());
    }

    #[test]
    fn closedness_by_indices() {
        let (p, t) = cube();
        assert!(MeshSdf::new(&p, &t).unwrap().is_closed());
        // A face removed: border edges.
        assert!(!MeshSdf::new(&p, &t[2..]).unwrap().is_closed());
        // One triangle flipped: its edges run the same way as their neighbours'.
        let mut flipped = t.clone();
        flipped[5].swap(1, 2);
        assert!(!MeshSdf::new(&p, &flipped).unwrap().is_closed());
        // Two copies of a closed mesh are closed (non-manifold edges, balanced).
        let twice: Vec<[u32; 3]> = t.iter().chain(t.iter()).copied().collect();
        assert!(MeshSdf::new(&p, &twice).unwrap().is_closed());
    }

    /// The sign carried from voxel to voxel of a closed mesh is the winding number's: the
    /// sampled tree equals a per-voxel evaluation with the winding number everywhere, bit for
    /// bit, on every level (a tree whose finest voxels straddle the surface).
    #[test]
    fn carried_signs_equal_the_winding_number() {
        use crate::math::I64Vec3;
        use crate::tree::TreeSpec;
        let (p, t) = cube();
        let sdf = MeshSdf::new(&p, &t).unwrap();
        assert!(sdf.is_closed());
        // Voxel centres off the cube's faces (a distance of exactly 0 has no sign to carry).
        let spec = TreeSpec::new(DVec3::splat(-0.23), 0.5, 2).unwrap();
        let roots = [I64Vec3::ZERO, I64Vec3::new(1, 0, 0), I64Vec3::new(0, 1, 1)];
        let mut tree = TileTree::build(spec, &roots, |v| {
            sdf.unsigned_distance(v.centre) < 1.5 * v.size
        })
        .unwrap();
        let placement = Transform::default();
        sample_mesh_sdf(&mut tree, "d", &sdf, &placement).unwrap();
        let topo = tree.topology();
        let ch = tree.channel::<f32>("d").unwrap();
        let (mut carried, mut inside) = (0usize, 0usize);
        for l in 0..topo.num_levels() {
            let exact = EXACT_VOXELS * spec.voxel_size(l);
            for id in topo.level_tiles(l) {
                let o = topo.tile_origin_voxel(id).unwrap();
                let blk = ch.block(id).unwrap();
                let mut prev: Option<(DVec3, f64)> = None;
                // The same hints as the sampler, so only the sign's source differs.
                let mut hint = 0;
                for (v, &got) in blk.iter().enumerate() {
                    let q = spec.voxel_centre(l, o + voxel_local(v));
                    let (d, t) = sdf.signed_distance_banded(q, hint, exact, FAR_RELATIVE);
                    hint = t;
                    assert_eq!(got.to_bits(), (d as f32).to_bits(), "level {l} at {q}");
                    if prev.is_some_and(|(pq, pd)| (q - pq).length() < pd.abs()) {
                        carried += 1;
                    }
                    inside += (d < 0.0) as usize;
                    prev = Some((q, d));
                }
            }
        }
        // The shortcut was taken for most voxels, inside and outside.
        assert!(carried > 2000, "{carried}");
        assert!(inside > 900, "{inside}");
    }
}

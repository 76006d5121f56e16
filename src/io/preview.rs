//! Preview images of the adaptive tree: an axis-aligned slice where every leaf voxel is shaded
//! by its level (a checker of its own size makes the voxel size readable), voxel borders are
//! drawn where the pixel is large enough to show them, the liquid is tinted blue with its zero
//! set in white, and solids are grey with a black outline — the seed's figure 1 (middle), so a
//! user sees where the tree spends its resolution.
//!
//! ```
//! use floe::io::preview::{render_slice, SliceView};
//! use floe::math::{DVec3, I64Vec3};
//! use floe::tree::TileTree;
//! use floe::tree::TreeSpec;
//! let spec = TreeSpec::new(DVec3::ZERO, 1.0, 2).unwrap();
//! let tree = TileTree::build(spec, &[I64Vec3::ZERO], |v| v.level < 1 && v.centre.x < 2.0).unwrap();
//! let view = SliceView::covering(&tree, 2, 2.5, 64).unwrap();
//! let img = render_slice(&tree, &view, None, &[]).unwrap();
//! assert_eq!((img.width, img.height), (64, 64));
//! ```

use rayon::prelude::*;

use super::png::RgbImage;
use crate::math::{floor_div3_pow5, voxel_index, DVec3, I64Vec3, Interp, TILE};
use crate::tree::{
    build_halo, sample_linear_halo, Accessor, Channel, Halo, TileId, TileTree, Topology, MAX_LEVELS,
};

/// A signed distance to draw as a solid (negative inside).
pub type SolidSdf<'a> = &'a (dyn Fn(DVec3) -> f64 + Sync);

/// Which slice to draw and at what size.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SliceView {
    /// Axis normal to the slice (0 = x, 1 = y, 2 = z).
    pub axis: usize,
    /// World coordinate of the slice along `axis`.
    pub position: f64,
    /// World coordinates of the image's lower-left corner on the in-plane axes.
    pub min: [f64; 2],
    /// World coordinates of the image's upper-right corner on the in-plane axes.
    pub max: [f64; 2],
    /// Image width in pixels; the height follows the aspect ratio.
    pub width: u32,
}

/// The in-plane axes of a slice normal to `axis`, in image (right, up) order: x-normal slices
/// show (y, z), y-normal (x, z), z-normal (x, y).
pub fn plane_axes(axis: usize) -> [usize; 2] {
    match axis {
        0 => [1, 2],
        1 => [0, 2],
        _ => [0, 1],
    }
}

impl SliceView {
    /// The slice through the whole tree (the box of its level-0 tiles).
    pub fn covering(
        tree: &TileTree,
        axis: usize,
        position: f64,
        width: u32,
    ) -> Result<Self, String> {
        if axis > 2 {
            return Err(format!("axis must be 0, 1 or 2, got {axis}"));
        }
        let (a, b) = tree_box(tree)?;
        let [u, v] = plane_axes(axis);
        Ok(Self {
            axis,
            position,
            min: [a[u], a[v]],
            max: [b[u], b[v]],
            width,
        })
    }

    fn validate(&self) -> Result<u32, String> {
        if self.axis > 2 {
            return Err(format!("axis must be 0, 1 or 2, got {}", self.axis));
        }
        if !(self.position.is_finite()
            && self.min.iter().chain(&self.max).all(|v| v.is_finite())
            && self.max[0] > self.min[0]
            && self.max[1] > self.min[1])
        {
            return Err(format!(
                "slice at {} from {:?} to {:?}: needs finite values and max > min",
                self.position, self.min, self.max
            ));
        }
        if !(8..=8192).contains(&self.width) {
            return Err(format!("width must be 8..=8192 pixels, got {}", self.width));
        }
        let h =
            (self.width as f64 * (self.max[1] - self.min[1]) / (self.max[0] - self.min[0])).round();
        if !(1.0..=8192.0).contains(&h) {
            return Err(format!(
                "the slice's aspect ratio gives a height of {h} pixels (1..=8192)"
            ));
        }
        Ok(h as u32)
    }
}

/// World box of the tree's level-0 tiles.
fn tree_box(tree: &TileTree) -> Result<(DVec3, DVec3), String> {
    let topo = tree.topology();
    if topo.tiles_at(0) == 0 {
        return Err("the tree has no tiles".into());
    }
    let spec = topo.spec();
    let (mut lo, mut hi) = (I64Vec3::MAX, I64Vec3::MIN);
    for id in topo.level_tiles(0) {
        let c = topo.tile_coord(id).map_err(|e| e.to_string())?;
        lo = lo.min(c);
        hi = hi.max(c + I64Vec3::ONE);
    }
    let tile = TILE as f64 * spec.h0;
    Ok((
        spec.origin + lo.as_dvec3() * tile,
        spec.origin + hi.as_dvec3() * tile,
    ))
}

/// Colour per level, coarse to fine: cool to warm, so refinement reads as heat.
const LEVEL_COLOURS: [[f32; 3]; 8] = [
    [0.23, 0.30, 0.45],
    [0.20, 0.45, 0.45],
    [0.30, 0.55, 0.30],
    [0.60, 0.62, 0.25],
    [0.78, 0.55, 0.22],
    [0.80, 0.35, 0.25],
    [0.70, 0.25, 0.45],
    [0.55, 0.30, 0.70],
];

/// Renders the slice. `liquid` names an f32 level-set channel (negative inside) sampled
/// linearly across resolution jumps; `solids` are signed distances drawn as solids.
pub fn render_slice(
    tree: &TileTree,
    view: &SliceView,
    liquid: Option<&str>,
    solids: &[SolidSdf<'_>],
) -> Result<RgbImage, String> {
    let SliceFields {
        w,
        h,
        px,
        key,
        level,
        phi,
        solid,
    } = slice_fields(tree, view, liquid, solids)?;
    let [ua, va] = plane_axes(view.axis);
    let spec = *tree.topology().spec();
    let mut img = RgbImage::new(w as u32, h as u32);
    img.pixels
        .par_chunks_mut(w * 3)
        .enumerate()
        .for_each(|(y, row)| {
            for x in 0..w {
                let i = y * w + x;
                let mut c = if level[i] == u8::MAX {
                    [0.12, 0.12, 0.12]
                } else {
                    let l = level[i] as usize;
                    let base = LEVEL_COLOURS[l.min(7)];
                    let size = spec.voxel_size(level[i]);
                    // Checker of the voxel's own size, only where a voxel spans ≥ 2 pixels.
                    let g = voxel_coord(key[i]);
                    let k = if size >= 2.0 * px[0].max(px[1]) && (g[ua] + g[va]) % 2 != 0 {
                        0.88
                    } else {
                        1.0
                    };
                    base.map(|v| v * k)
                };
                let border = |j: usize| key[j] != key[i] && level[j] != u8::MAX;
                let size_px = if level[i] == u8::MAX {
                    0.0
                } else {
                    spec.voxel_size(level[i]) / px[0].max(px[1])
                };
                if size_px >= 4.0 && ((x > 0 && border(i - 1)) || (y > 0 && border(i - w))) {
                    c = c.map(|v| v * 0.55);
                }
                let sign_change = |f: &[f32]| {
                    let s = f[i] < 0.0;
                    (x + 1 < w && (f[i + 1] < 0.0) != s) || (y + 1 < h && (f[i + w] < 0.0) != s)
                };
                if phi[i] < 0.0 {
                    c = mix(c, [0.16, 0.43, 0.86], 0.55);
                }
                if phi[i].is_finite() && sign_change(&phi) {
                    c = [0.97, 0.97, 0.97];
                }
                if solid[i] < 0.0 {
                    c = mix(c, [0.62, 0.62, 0.62], 0.75);
                }
                if solid[i].is_finite() && sign_change(&solid) {
                    c = [0.02, 0.02, 0.02];
                }
                for (o, v) in row[x * 3..x * 3 + 3].iter_mut().zip(c) {
                    *o = (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
                }
            }
        });
    Ok(img)
}

/// What a slice's pixels show, row 0 at the top: the leaf voxel at the pixel's centre (level
/// and voxel key, `u8::MAX`/`u64::MAX` outside the tree), the liquid's linear sample
/// (`Accessor::sample` at the centre, clamped half a leaf voxel inside the tree's box) and
/// the least solid distance (`INFINITY` where there is none).
struct SliceFields {
    w: usize,
    h: usize,
    /// Pixel size on the in-plane axes.
    px: [f64; 2],
    key: Vec<u64>,
    level: Vec<u8>,
    phi: Vec<f32>,
    solid: Vec<f32>,
}

fn slice_fields(
    tree: &TileTree,
    view: &SliceView,
    liquid: Option<&str>,
    solids: &[SolidSdf<'_>],
) -> Result<SliceFields, String> {
    let height = view.validate()?;
    let channel = match liquid {
        Some(n) => Some(tree.channel::<f32>(n).map_err(|e| e.to_string())?),
        None => None,
    };
    let (w, h) = (view.width as usize, height as usize);
    let [ua, va] = plane_axes(view.axis);
    let px = [
        (view.max[0] - view.min[0]) / w as f64,
        (view.max[1] - view.min[1]) / h as f64,
    ];
    let point = |x: usize, y: usize| {
        let mut p = DVec3::ZERO;
        p[view.axis] = view.position;
        p[ua] = view.min[0] + (x as f64 + 0.5) * px[0];
        // Row 0 is the top of the image.
        p[va] = view.max[1] - (y as f64 + 0.5) * px[1];
        p
    };
    let topo = tree.topology();
    let spec = *topo.spec();
    let (box_lo, box_hi) = tree_box(tree)?;

    let mut key = vec![u64::MAX; w * h];
    let mut level = vec![u8::MAX; w * h];
    let mut phi = vec![f32::INFINITY; w * h];
    let mut solid = vec![f32::INFINITY; w * h];
    // Bands of rows, so that the haloed tiles a band's pixels share are built once per band.
    const BAND: usize = 8;
    key.par_chunks_mut(w * BAND)
        .zip(level.par_chunks_mut(w * BAND))
        .zip(
            phi.par_chunks_mut(w * BAND)
                .zip(solid.par_chunks_mut(w * BAND)),
        )
        .enumerate()
        .for_each(|(band, ((key, level), (phi, solid)))| {
            let mut acc = channel.map(|c| Accessor::new(topo, c));
            let mut halos = HaloCache::default();
            let rows = key
                .chunks_mut(w)
                .zip(level.chunks_mut(w))
                .zip(phi.chunks_mut(w).zip(solid.chunks_mut(w)));
            for (r, ((key, level), (phi, solid))) in rows.enumerate() {
                let y = band * BAND + r;
                // Neighbouring pixels share leaf tiles (a finest tile spans tens of pixels): the
                // last leaf tile found, without a descent from level 0 for the pixels inside it.
                let mut last: Option<LastTile> = None;
                for x in 0..w {
                    let p = point(x, y);
                    let f = spec.finest_coord(p);
                    let cached = match (&last, f) {
                        (Some(t), Some(f)) => t.leaf(topo, f),
                        _ => None,
                    };
                    let leaf = match cached {
                        Some(leaf) => Some(leaf),
                        None => {
                            // The accessor's location remembers the last tile per level; the same
                            // leaf as the topology's.
                            let leaf = match acc.as_mut() {
                                Some(a) => a.locate(p),
                                None => topo.locate(p),
                            };
                            last = leaf.map(|(tile, _)| LastTile::new(topo, tile));
                            leaf
                        }
                    };
                    let mut leaf_size = spec.h0;
                    if let Some((tile, voxel)) = leaf {
                        let g = topo.tile_origin_voxel(tile).unwrap_or(I64Vec3::ZERO)
                            + crate::math::voxel_local(voxel as usize);
                        level[x] = tile.level;
                        key[x] = voxel_key(tile.level, g);
                        leaf_size = spec.voxel_size(tile.level);
                    }
                    if let (Some(a), Some(ch)) = (acc.as_mut(), channel) {
                        // Within half a voxel of the domain's edge the interpolant would blend in
                        // the background; hold the edge value instead (constant extrapolation).
                        let half = DVec3::splat(0.5 * leaf_size);
                        let q = p.clamp(box_lo + half, (box_hi - half).max(box_lo + half));
                        // The clamped point is in the cached tile too unless the tile lies on
                        // the edge.
                        let (fq, leaf_q) = if q == p {
                            (f, leaf)
                        } else {
                            let fq = spec.finest_coord(q);
                            let l = match (&last, fq) {
                                (Some(t), Some(fq)) => t.leaf(topo, fq),
                                _ => None,
                            };
                            (fq, l)
                        };
                        let from_halo = match (leaf_q, last.as_mut(), fq) {
                            (Some((tile, voxel)), Some(t), Some(fq))
                                if t.tile == tile && t.smooth(topo, voxel, ch.levels.len()) =>
                            {
                                let c = floor_div3_pow5(fq, t.shift);
                                halos.get(topo, ch, tile).map(|halo| {
                                    sample_linear_halo(&spec, halo, tile.level, t.origin, c, q)
                                })
                            }
                            _ => None,
                        };
                        phi[x] = match (from_halo, leaf) {
                            (Some(v), _) => v,
                            (None, Some((tile, voxel))) if q == p => {
                                a.sample_linear_in(tile, voxel, q)
                            }
                            _ => a.sample(q, Interp::Linear),
                        };
                    }
                    solid[x] = solids.iter().map(|s| s(p)).fold(f64::INFINITY, f64::min) as f32;
                }
            }
        });

    Ok(SliceFields {
        w,
        h,
        px,
        key,
        level,
        phi,
        solid,
    })
}

/// The leaf tile of the last located pixel: its box in finest-level coordinates, so a pixel
/// inside it and in an unrefined voxel has its leaf without a descent from level 0.
struct LastTile {
    tile: TileId,
    /// Voxel coordinate of the tile's first voxel at its level.
    origin: I64Vec3,
    /// Finest-level coordinate of a level voxel = level coordinate · 5^shift.
    shift: u32,
}

impl LastTile {
    fn new(topo: &Topology, tile: TileId) -> Self {
        Self {
            tile,
            origin: topo.levels[tile.level as usize].coords[tile.index as usize] * TILE,
            shift: (MAX_LEVELS - 1 - tile.level as usize) as u32,
        }
    }

    /// The leaf at finest coordinate `f` if it is a voxel of this tile, as `Topology::locate`
    /// finds it; `None` elsewhere or where the voxel is refined.
    fn leaf(&self, topo: &Topology, f: I64Vec3) -> Option<(TileId, u8)> {
        let l = floor_div3_pow5(f, self.shift) - self.origin;
        if l.min_element() < 0 || l.max_element() >= TILE {
            return None;
        }
        let v = voxel_index(l.x, l.y, l.z) as u8;
        let children = topo.levels[self.tile.level as usize].child_mask[self.tile.index as usize];
        (children >> v & 1 == 0).then_some((self.tile, v))
    }

    /// Whether `voxel`'s linear samples are its tile's halo's (no refined 26-neighbour, the
    /// channel stores the tile's level), as [`sample_linear_halo`] requires.
    fn smooth(&self, topo: &Topology, voxel: u8, data_levels: usize) -> bool {
        let finer = topo.levels[self.tile.level as usize].near_finer[self.tile.index as usize];
        (self.tile.level as usize) < data_levels && finer >> voxel & 1 == 0
    }
}

/// The liquid's haloed tiles of one band of rows, the last `HaloCache::SIZE` built, and
/// the one found last (a band's row crosses its tiles in the same order as the row before).
#[derive(Default)]
struct HaloCache {
    tiles: Vec<(TileId, Box<Halo<f32>>)>,
    /// The evicted tile's storage, reused by the next build.
    spare: Option<Box<Halo<f32>>>,
    last: usize,
    next: usize,
}

impl HaloCache {
    const SIZE: usize = 64;

    /// The haloed tile of `tile` (`None` if it cannot be built: the caller samples instead).
    fn get(&mut self, topo: &Topology, ch: &Channel<f32>, tile: TileId) -> Option<&Halo<f32>> {
        let found = match self.tiles.get(self.last) {
            Some((t, _)) if *t == tile => Some(self.last),
            _ => self.tiles.iter().position(|(t, _)| *t == tile),
        };
        let i = match found {
            Some(i) => i,
            None => {
                let mut halo = self
                    .spare
                    .take()
                    .unwrap_or_else(|| Box::new(Halo::new(0.0)));
                if build_halo(topo, ch, tile, Interp::Linear, &mut halo).is_err() {
                    self.spare = Some(halo);
                    return None;
                }
                if self.tiles.len() < Self::SIZE {
                    self.tiles.push((tile, halo));
                    self.tiles.len() - 1
                } else {
                    let i = self.next;
                    self.spare = Some(std::mem::replace(&mut self.tiles[i], (tile, halo)).1);
                    self.next = (i + 1) % Self::SIZE;
                    i
                }
            }
        };
        self.last = i;
        Some(&self.tiles[i].1)
    }
}

fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [0, 1, 2].map(|k| a[k] * (1.0 - t) + b[k] * t)
}

/// Packs (level, voxel coordinate) into one key; coordinates are 20-bit two's complement per
/// axis, ample for a preview (distinct neighbours always get distinct keys).
fn voxel_key(level: u8, g: I64Vec3) -> u64 {
    let m = (1u64 << 20) - 1;
    (level as u64) << 60 | (g.x as u64 & m) << 40 | (g.y as u64 & m) << 20 | (g.z as u64 & m)
}

fn voxel_coord(key: u64) -> [i64; 3] {
    let m = (1u64 << 20) - 1;
    [(key >> 40) & m, (key >> 20) & m, key & m].map(|v| v as i64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tree::{ChannelSpec, Restriction, TreeSpec};

    fn pixel(img: &RgbImage, x: u32, y: u32) -> [u8; 3] {
        let i = ((y * img.width + x) * 3) as usize;
        [img.pixels[i], img.pixels[i + 1], img.pixels[i + 2]]
    }

    #[test]
    fn levels_liquid_and_solids_show_where_they_are() {
        // Two level-0 tiles along x; the left half refined once.
        let spec = TreeSpec::new(DVec3::ZERO, 1.0, 2).unwrap();
        let mut tree = TileTree::build(spec, &[I64Vec3::ZERO, I64Vec3::new(1, 0, 0)], |v| {
            v.level < 1 && v.centre.x < 5.0
        })
        .unwrap();
        tree.add_channel(ChannelSpec::new(
            "phi",
            1.0f32,
            Restriction::Mean,
            Interp::Linear,
        ))
        .unwrap();
        // Liquid below y = 1.5.
        tree.fill(|p| (p.y - 1.5) as f32, "phi").unwrap();
        let ball = |p: DVec3| (p - DVec3::new(8.0, 3.5, 2.5)).length() - 1.0;
        let view = SliceView::covering(&tree, 2, 2.5, 200).unwrap();
        assert_eq!((view.min, view.max), ([0.0, 0.0], [10.0, 5.0]));
        let img = render_slice(&tree, &view, Some("phi"), &[&ball]).unwrap();
        assert_eq!((img.width, img.height), (200, 100));
        // 20 px per metre; row 0 is y = 5.
        let at = |x: f64, y: f64| pixel(&img, (x * 20.0) as u32, ((5.0 - y) * 20.0) as u32);
        let fine_dry = at(2.3, 3.3);
        let coarse_dry = at(6.7, 3.3);
        assert_ne!(fine_dry, coarse_dry, "levels must be told apart");
        let wet = at(6.7, 0.6);
        assert!(wet[2] > wet[0] + 60, "liquid is blue, got {wet:?}");
        let rock = at(8.0, 3.5);
        assert!(
            rock[0].abs_diff(rock[2]) < 30 && rock[0] > 100,
            "solid is grey, got {rock:?}"
        );
        // The liquid surface y = 1.5 is a white line across the image.
        let row = ((5.0 - 1.5) * 20.0) as u32;
        let white = (0..img.width)
            .filter(|&x| {
                [row - 1, row]
                    .iter()
                    .any(|&y| pixel(&img, x, y) == [247, 247, 247])
            })
            .count();
        assert_eq!(white, 200, "the surface line has gaps");
    }

    /// The fields come from cached leaf tiles and haloed tiles; they must be what locating
    /// and sampling every pixel on its own gives, bit for bit, across jumps, at the tree's
    /// edge (the clamp) and with more tiles in a band than the halo cache holds.
    #[test]
    fn fields_are_each_pixels_own_location_and_sample() {
        // Three level-0 tiles along x; around a ball two levels finer, and a slab at level 2
        // across the whole width (75 level-2 tiles in a row).
        let spec = TreeSpec::new(DVec3::ZERO, 1.0, 3).unwrap();
        let roots = [0, 1, 2].map(|x| I64Vec3::new(x, 0, 0));
        let centre = DVec3::new(6.2, 2.3, 2.4);
        let mut tree = TileTree::build(spec, &roots, |v| {
            let near_ball = (v.centre - centre).length() < 2.0;
            let slab = (v.centre.y - 3.9).abs() < 0.3;
            v.level < 2 && (near_ball || slab)
        })
        .unwrap();
        assert!(tree.level_stats()[2].tiles > 75);
        tree.add_channel(ChannelSpec::new(
            "phi",
            1.0f32,
            Restriction::Mean,
            Interp::Linear,
        ))
        .unwrap();
        tree.fill(
            |p| ((p - centre).length() - 1.3 + 0.2 * (3.0 * p.x).sin()) as f32,
            "phi",
        )
        .unwrap();
        let ball = |p: DVec3| (p - DVec3::new(1.0, 1.0, 2.4)).length() - 0.7;
        let view = SliceView::covering(&tree, 2, 2.43, 611).unwrap();
        let f = slice_fields(&tree, &view, Some("phi"), &[&ball]).unwrap();
        let topo = tree.topology();
        let (box_lo, box_hi) = tree_box(&tree).unwrap();
        let mut acc = tree.accessor::<f32>("phi").unwrap();
        let (mut edge, mut levels) = (0, [0usize; 3]);
        for y in 0..f.h {
            for x in 0..f.w {
                let i = y * f.w + x;
                let p = DVec3::new(
                    view.min[0] + (x as f64 + 0.5) * f.px[0],
                    view.max[1] - (y as f64 + 0.5) * f.px[1],
                    view.position,
                );
                let (tile, voxel) = topo.locate(p).unwrap();
                let g = topo.tile_origin_voxel(tile).unwrap()
                    + crate::math::voxel_local(voxel as usize);
                assert_eq!(f.level[i], tile.level, "pixel ({x}, {y})");
                assert_eq!(f.key[i], voxel_key(tile.level, g), "pixel ({x}, {y})");
                levels[tile.level as usize] += 1;
                let half = DVec3::splat(0.5 * spec.voxel_size(tile.level));
                let q = p.clamp(box_lo + half, box_hi - half);
                edge += (q != p) as usize;
                let want = acc.sample(q, Interp::Linear);
                assert_eq!(
                    f.phi[i].to_bits(),
                    want.to_bits(),
                    "pixel ({x}, {y}) at {p}: {} against {want}",
                    f.phi[i]
                );
                assert_eq!(f.solid[i], ball(p) as f32);
            }
        }
        assert!(
            edge > 0 && levels.iter().all(|&n| n > 0),
            "{edge} {levels:?}"
        );
    }

    #[test]
    fn bad_views_are_errors() {
        let spec = TreeSpec::new(DVec3::ZERO, 1.0, 1).unwrap();
        let tree = TileTree::build(spec, &[I64Vec3::ZERO], |_| false).unwrap();
        assert!(SliceView::covering(&tree, 3, 0.0, 64)
            .unwrap_err()
            .contains("axis"));
        let mut v = SliceView::covering(&tree, 2, 1.0, 64).unwrap();
        v.width = 2;
        assert!(render_slice(&tree, &v, None, &[])
            .unwrap_err()
            .contains("width"));
        v.width = 64;
        v.position = f64::NAN;
        assert!(render_slice(&tree, &v, None, &[])
            .unwrap_err()
            .contains("finite"));
        v.position = 1.0;
        assert!(render_slice(&tree, &v, Some("nope"), &[]).is_err());
    }
}

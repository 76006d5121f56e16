-- refine_band: a custom refinement criterion (a per-voxel kernel).
--
-- Refines voxels in a narrow band around the liquid surface, more finely near a region of
-- interest, and coarsens deep inside and far outside:
--   |sdf| < band * h(level)            -> REFINE  (while level < max_level)
--   |sdf| > 4 * band * h(level)        -> COARSEN
--   otherwise                          -> KEEP
-- where h(level) = h0 / 5^level is the voxel size at that level. Inside the sphere of
-- `focus_radius` around `focus` the band is twice as wide, so the surface there gets finer.
return {
  name = "refine_band",
  category = "tree",
  doc = "Refine a band around the surface (wider near a focus point), coarsen far from it.",
  inputs = {
    { name = "tree", type = "tree", doc = "The tile tree whose leaves are tested." },
  },
  outputs = {
    { name = "tree", type = "tree", doc = "The tree with the decisions applied." },
  },
  params = {
    { name = "h0", type = "float", default = 1.0, range = { 1e-6, 1e6 }, doc = "Voxel size at level 0 (m)." },
    { name = "band", type = "float", default = 2.0, range = { 0, 100 }, doc = "Band half-width in voxels of the voxel's level." },
    { name = "max_level", type = "int", default = 4, range = { 0, 7 }, doc = "Never refine at or beyond this level." },
    { name = "focus", type = "vec3", default = vec3(0, 0, 0), doc = "Centre of the region of interest (m)." },
    { name = "focus_radius", type = "float", default = 0.0, range = { 0, 1e6 }, doc = "Radius of the region of interest (m); 0 disables it." },
  },
  kernel = {
    kind = "refine",
    fn = function(px: number, py: number, pz: number, level: number, sdf: number, p)
      local h = p.h0 / 5 ^ level
      local band = p.band * h
      local f = p.focus
      local dx, dy, dz = px - f.x, py - f.y, pz - f.z
      if dx * dx + dy * dy + dz * dz < p.focus_radius * p.focus_radius then
        band = 2 * band
      end
      local d = math.abs(sdf)
      if d < band then
        if level < p.max_level then return REFINE end
        return KEEP
      elseif d > 4 * band then
        return COARSEN
      end
      return KEEP
    end,
  },
}

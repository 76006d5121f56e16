-- refine_region: keep a moving ball at a chosen level (a refinement criterion of your own for
-- the liquid step).
--
-- Connect `refine_region.criterion` to liquid.step's `criterion` input (and to liquid.source's,
-- for the first tree). The step asks the kernel about every leaf voxel at every refinement and
-- combines its vote with the built-in criterion: refine wins over keep, keep over coarsen. So
--   the voxel overlaps the ball, level < `level`   -> REFINE
--   the voxel overlaps the ball, level >= `level`  -> KEEP     (the ball never coarsens)
--   elsewhere                                      -> COARSEN  ("no opinion": the built-in
--                                                               criterion decides)
-- The ball's centre moves: center + velocity * t, with t the simulation time the step passes.
return {
  name = "refine_region",
  category = "tree",
  doc = "Keep a moving ball at a chosen tree level (e.g. a probe, a camera's focus, an object's path), wherever the liquid is.",
  params = {
    { name = "center", type = "vec3", default = vec3(0.5, 0.5, 0.5), doc = "Centre of the ball at t = 0 (m)." },
    { name = "velocity", type = "vec3", default = vec3(0, 0, 0), doc = "Velocity of the ball's centre (m/s)." },
    { name = "radius", type = "float", default = 0.1, range = { 0, 1e6 }, doc = "Radius of the ball (m)." },
    { name = "level", type = "int", default = 2, range = { 0, 7 }, doc = "Level the ball is kept at (voxels overlapping it refine up to this level)." },
    { name = "h0", type = "float", default = 1.0, range = { 1e-6, 1e6 }, doc = "Voxel size at level 0 (m): the source's voxel times 5^(levels - 1)." },
  },
  kernel = {
    kind = "refine",
    -- `make` runs once per batch with the parameters and the time; the function it returns
    -- runs per voxel on plain numbers.
    make = function(p, t: number)
      local c = p.center + p.velocity * t
      local cx, cy, cz = c.x, c.y, c.z
      local r, target, h0 = p.radius, p.level, p.h0
      return function(px: number, py: number, pz: number, level: number, sdf: number)
        -- Half a voxel's diagonal past the radius: the voxel overlaps the ball.
        local reach = r + 0.87 * h0 / 5 ^ level
        local dx, dy, dz = px - cx, py - cy, pz - cz
        if dx * dx + dy * dy + dz * dz >= reach * reach then
          return COARSEN
        end
        if level < target then
          return REFINE
        end
        return KEEP
      end
    end,
  },
}

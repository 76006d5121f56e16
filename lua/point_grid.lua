-- point_grid: a regular grid of points in the xz plane (a graph-level `evaluate` node).
--
-- Makes count x count points spaced `spacing` apart, centred on `center`, and as many zero
-- velocities: the start state of a point cloud advected by a force field.
return {
  name = "point_grid",
  category = "points",
  doc = "A count x count grid of points in the xz plane around `center`, with zero velocities.",
  outputs = {
    { name = "positions", type = "vec3[]", doc = "The grid points (m), row by row along x." },
    { name = "velocities", type = "vec3[]", doc = "One zero velocity per point (m/s)." },
  },
  params = {
    { name = "count", type = "int", default = 4, range = { 1, 256 }, doc = "Points per side." },
    { name = "spacing", type = "float", default = 0.25, range = { 0, 1000 }, doc = "Distance between neighbours (m)." },
    { name = "center", type = "vec3", default = vec3(0, 0, 0), doc = "Centre of the grid (m)." },
  },
  evaluate = function(_, p, _)
    local pos, vel = {}, {}
    local half = (p.count - 1) * p.spacing / 2
    for k = 0, p.count - 1 do
      for i = 0, p.count - 1 do
        pos[#pos + 1] = p.center + vec3(i * p.spacing - half, 0, k * p.spacing - half)
        vel[#vel + 1] = ZERO
      end
    end
    return { positions = pos, velocities = vel }
  end,
}

-- advect_points: one semi-implicit Euler step of a point cloud (a graph-level `evaluate` node).
--
--   v' = v + a dt,   p' = p + v' dt
-- Feed `accel` from a force kernel node (e.g. vortex_force) and carry positions and velocities
-- from frame to frame with feedback connections.
return {
  name = "advect_points",
  category = "points",
  doc = "Semi-implicit Euler step: v' = v + a dt, p' = p + v' dt, per point.",
  inputs = {
    { name = "positions", type = "vec3[]", doc = "Point positions (m)." },
    { name = "velocities", type = "vec3[]", doc = "Point velocities (m/s), one per position." },
    { name = "accel", type = "vec3[]", doc = "Accelerations (m/s^2), one per position." },
    { name = "dt", type = "float", default = 1 / 24, range = { 0, 10 }, doc = "Step length (s)." },
  },
  outputs = {
    { name = "positions", type = "vec3[]", doc = "Positions after the step (m)." },
    { name = "velocities", type = "vec3[]", doc = "Velocities after the step (m/s)." },
  },
  evaluate = function(i, _, ctx)
    local p, v, a, dt = i.positions, i.velocities, i.accel, i.dt
    if #v ~= #p or #a ~= #p then
      error(string.format("node %s: %d positions, %d velocities, %d accelerations", ctx.node, #p, #v, #a))
    end
    local np, nv = table.create(#p), table.create(#p)
    for k = 1, #p do
      local w = v[k] + a[k] * dt
      nv[k] = w
      np[k] = p[k] + w * dt
    end
    return { positions = np, velocities = nv }
  end,
}

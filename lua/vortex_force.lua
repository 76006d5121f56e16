-- vortex_force: a swirling force field around a vertical axis (a per-particle kernel).
--
-- For a particle at p with velocity v, with r = p - center projected onto the xz plane:
--   a = strength * (up x r) / (|r|^2 + core^2)   -- swirl, finite at the axis
--     - pull * r                                 -- draws particles towards the axis
--     + lift * up                                -- rises along the axis
--     - drag * v                                 -- damps the velocity
-- Use it on a particles stream as a body force (accel in m/s^2).
return {
  name = "vortex_force",
  category = "forces",
  doc = "Swirling force around a vertical axis through `center`, with pull, lift and drag.",
  inputs = {
    { name = "particles", type = "particles", doc = "The particles the force acts on." },
  },
  outputs = {
    { name = "particles", type = "particles", doc = "The particles with the force added to their acceleration." },
  },
  params = {
    { name = "center", type = "vec3", default = vec3(0, 0, 0), doc = "A point on the vortex axis (m)." },
    { name = "strength", type = "float", default = 2.0, range = { -100, 100 }, doc = "Swirl strength (m^3/s^2); negative turns clockwise." },
    { name = "core", type = "float", default = 0.1, range = { 0.001, 10 }, doc = "Core radius (m): the swirl stays finite inside it." },
    { name = "pull", type = "float", default = 0.5, range = { 0, 100 }, doc = "Pull towards the axis (1/s^2)." },
    { name = "lift", type = "float", default = 0.3, range = { -100, 100 }, doc = "Acceleration along the axis (m/s^2)." },
    { name = "drag", type = "float", default = 0.1, range = { 0, 100 }, doc = "Linear drag (1/s)." },
  },
  kernel = {
    kind = "force",
    -- The batch form, the fastest: the host hands over a batch of n particles as Luau buffers
    -- (vec3 = three little-endian f32 at byte offset 12 * i, i from 0) and this function loops
    -- over them itself: no call and no allocation per particle. Parameters are read once per
    -- batch. (The same field as `fn` or `make` kernel: see docs/lua.md.)
    batch = function(n: number, pos: buffer, vel: buffer, out: buffer, t: number, p)
      local cx, cz = p.center.x, p.center.z
      local strength, core2 = p.strength, p.core * p.core
      local pull, lift, drag = p.pull, p.lift, p.drag
      for i = 0, n - 1 do
        local o = 12 * i
        local rx = buffer.readf32(pos, o) - cx
        local rz = buffer.readf32(pos, o + 8) - cz
        local s = strength / (rx * rx + rz * rz + core2)
        buffer.writef32(out, o, -rz * s - pull * rx - drag * buffer.readf32(vel, o))
        buffer.writef32(out, o + 4, lift - drag * buffer.readf32(vel, o + 4))
        buffer.writef32(out, o + 8, rx * s - pull * rz - drag * buffer.readf32(vel, o + 8))
      end
    end,
  },
}

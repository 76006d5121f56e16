-- wave_emitter: the emission velocity of a wave-maker (a per-particle velocity kernel).
--
-- Particles emitted at position p get a velocity that pushes along `direction` with a
-- travelling sine wave:  v = direction * (speed + amplitude * sin(k * (p . direction) - w * t))
-- plus a vertical component amplitude * vertical * cos(...), so the emitted sheet undulates
-- like a paddle wave-maker. k = 2 pi / wavelength, w = 2 pi / period.
return {
  name = "wave_emitter",
  category = "sources",
  doc = "Animated emission velocity of a paddle wave-maker: a travelling sine along `direction`.",
  inputs = {
    { name = "particles", type = "particles", doc = "Newly emitted particles." },
  },
  outputs = {
    { name = "particles", type = "particles", doc = "The particles with their initial velocity set." },
  },
  params = {
    { name = "direction", type = "vec3", default = vec3(1, 0, 0), doc = "Direction of travel (normalised by the kernel)." },
    { name = "speed", type = "float", default = 1.0, range = { -50, 50 }, doc = "Mean speed along `direction` (m/s)." },
    { name = "amplitude", type = "float", default = 0.5, range = { 0, 50 }, doc = "Speed amplitude of the wave (m/s)." },
    { name = "vertical", type = "float", default = 0.5, range = { 0, 10 }, doc = "Vertical share of the wave motion." },
    { name = "wavelength", type = "float", default = 2.0, range = { 0.01, 1000 }, doc = "Wavelength (m)." },
    { name = "period", type = "float", default = 1.5, range = { 0.01, 1000 }, doc = "Period (s)." },
  },
  kernel = {
    kind = "velocity",
    fn = function(px: number, py: number, pz: number, t: number, p)
      local d = normalize(p.direction)
      local k = 2 * PI / p.wavelength
      local w = 2 * PI / p.period
      local phase = k * (px * d.x + py * d.y + pz * d.z) - w * t
      local along = p.speed + p.amplitude * math.sin(phase)
      local up = p.amplitude * p.vertical * math.cos(phase)
      return d.x * along, d.y * along + up, d.z * along
    end,
  },
}

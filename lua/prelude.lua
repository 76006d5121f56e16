-- floe prelude: loaded into every Lua node's state before the node file, then frozen.
-- Luau's `vector` is a value type (no allocation): vec3(x, y, z) makes one, and + - * / work
-- on it (vector * number, vector / number, vector * vector componentwise).

vec3 = vector.create
ZERO = vector.create(0, 0, 0)
UP = vector.create(0, 1, 0)
PI = math.pi

-- Refinement decisions returned by `refine` kernels.
COARSEN = -1
KEEP = 0
REFINE = 1

function dot(a, b) return vector.dot(a, b) end
function cross(a, b) return vector.cross(a, b) end
function length(a) return vector.magnitude(a) end

-- Unit vector along `a`, or zero for a zero vector (never NaN).
function normalize(a)
  local m = vector.magnitude(a)
  if m > 0 then return a / m end
  return ZERO
end

function lerp(a, b, t) return a + (b - a) * t end
function clamp(x, lo, hi) return math.clamp(x, lo, hi) end

-- Hermite step from 0 at `e0` to 1 at `e1`.
function smoothstep(e0, e1, x)
  local t = math.clamp((x - e0) / (e1 - e0), 0, 1)
  return t * t * (3 - 2 * t)
end

-- Maps x from [a0, a1] to [b0, b1] (not clamped).
function remap(x, a0, a1, b0, b1)
  return b0 + (x - a0) * (b1 - b0) / (a1 - a0)
end

-- Scalar helpers for kernels, which receive components as plain numbers.
function len3(x, y, z) return math.sqrt(x * x + y * y + z * z) end
function dot3(ax, ay, az, bx, by, bz) return ax * bx + ay * by + az * bz end
function cross3(ax, ay, az, bx, by, bz)
  return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
end

-- A uniform random point in the unit ball, from the host-seeded math.random.
function random_in_sphere()
  while true do
    local x, y, z = 2 * math.random() - 1, 2 * math.random() - 1, 2 * math.random() - 1
    if x * x + y * y + z * z <= 1 then return vector.create(x, y, z) end
  end
end

-- A uniform random direction.
function random_direction()
  while true do
    local p = random_in_sphere()
    local m = vector.magnitude(p)
    if m > 1e-3 then return p / m end
  end
end

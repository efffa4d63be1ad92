"""HPT-sim objects: the paper's 20 classification objects, random pretraining objects, the 4 rig probes.

An object is what a sensor touches: each of its two `Side`s (a grasp puts one sensor on each side)
is a local surface near the contact: a macro shape (sphere, cylinder, flat, strip, hex bar, ...),
a set of textures (ridges, weave, pores, knurl, ...) and the material's stiffness and friction.

Height convention (the same as Taxim's height maps): `h(x, y)` in mm is the distance of the
object's surface from the plane that touches its lowest point; larger is further from the gel,
so a protruding texture *lowers* h. Where the object does not exist (beyond a strip's edge, in a
ring's hole) h is `FAR_MM`.

Coordinates: the sensor frame's x runs along image columns, y along image rows (mm, origin at
the pad centre). An object pose is (macro centre, in-plane angle, material offset): the macro
shape sits at the centre, the texture moves with the material, so a slide can translate the
texture under a fixed patch (finger sliding along a big ball) or the whole shape (a probe).
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

FAR_MM = 50.0  # height where there is no object surface

# Texture kinds and what their parameters mean (amplitude a, wavelength w in mm, angle in rad):
TEXTURE_KINDS = (
    "noise",     # isotropic band-limited roughness, wavelength w
    "dimples",   # pits of size ~w (orange peel)
    "ridges",    # parallel ridges, period w, across direction `angle`
    "knurl",     # sharp parallel ridges (sharpness > 1)
    "weave",     # basket weave of period w
    "pores",     # flat top with random holes ~w (sponge)
    "dots",      # lattice of round bumps, period w
    "rings",     # lattice of annuli, period w (silicone pot mat)
    "quilt",     # diamond grid of seams, period w (quilted textile)
    "links",     # blocks separated by grooves every w (metal watch strap)
    "creases",   # random sharp fold lines (crumpled paper)
    "seam",      # a raised stitched seam somewhere on the surface (baseball, tennis ball)
    "slot",      # a groove cutting the surface (cat bell)
)
SHAPE_KINDS = ("sphere", "ellipsoid", "cylinder", "flat", "strip", "hexbar", "disk", "ring", "rod")


@dataclasses.dataclass(frozen=True)
class Texture:
  """One texture layer. amplitude_mm: protrusion height; wavelength_mm: period / feature size;
  angle: orientation (rad) in the object frame; sharpness: profile exponent (1 = sinusoid)."""

  kind: str
  amplitude_mm: float
  wavelength_mm: float
  angle: float = 0.0
  sharpness: float = 1.0

  def __post_init__(self):
    if self.kind not in TEXTURE_KINDS:
      raise ValueError(f"texture kind must be one of {TEXTURE_KINDS}, got {self.kind!r}")
    if self.wavelength_mm <= 0 or self.amplitude_mm < 0:
      raise ValueError(f"texture {self.kind!r}: wavelength must be > 0 and amplitude >= 0")


@dataclasses.dataclass(frozen=True)
class Side:
  """One face of an object as a sensor sees it.

  Attributes:
    shape: one of SHAPE_KINDS. sphere(r1); ellipsoid(r1 along x, r2 along y); cylinder(r1, axis
      along x); flat; strip(width r2 along y, edge radius r1); hexbar(across-flats r2, axis x);
      disk(radius r2, edge radius r1); ring(outer r2, inner r1); rod(radius r1, length r2 along x).
    r1_mm, r2_mm: the shape's dimensions (see above).
    textures: texture layers, summed.
    stiffness: the material's Winkler modulus, N/mm^3 (pressure per mm of its own compression);
      it is in series with the gel's, so a soft object spreads the load and flattens its texture.
    friction: static Coulomb coefficient against the gel.
    kinetic_ratio: kinetic / static friction.
  """

  shape: str
  r1_mm: float = 0.0
  r2_mm: float = 0.0
  textures: tuple[Texture, ...] = ()
  stiffness: float = 50.0
  friction: float = 0.6
  kinetic_ratio: float = 0.85

  def __post_init__(self):
    if self.shape not in SHAPE_KINDS:
      raise ValueError(f"shape must be one of {SHAPE_KINDS}, got {self.shape!r}")
    if self.stiffness <= 0 or self.friction <= 0 or not 0 < self.kinetic_ratio <= 1:
      raise ValueError(f"side {self.shape!r}: stiffness, friction must be > 0 and kinetic_ratio in (0, 1]")


@dataclasses.dataclass(frozen=True)
class TactileObject:
  """A named object: two sides (the two fingers of a grasp), and its label if it has one."""

  name: str
  sides: tuple[Side, Side]
  object_id: int = -1  # index into CLASSIFICATION_OBJECTS, -1 for random objects and probes

  def side(self, i: int) -> Side:
    return self.sides[i % 2]


def _t(kind, a, w, angle=0.0, sharp=1.0):
  return Texture(kind, a, w, angle, sharp)


def _both(side: Side) -> tuple[Side, Side]:
  return (side, side)


# The paper's 20 objects (appendix "Object List for Classification"), in the paper's order.
# Dimensions are those of the everyday objects; textures and materials are chosen so that groups
# of look-alikes exist (three balls, two cups, two straps, four soft textiles/foams), which keeps
# the task from being trivially separable.
CLASSIFICATION_OBJECTS: tuple[TactileObject, ...] = tuple(
    dataclasses.replace(o, object_id=i) for i, o in enumerate([
        TactileObject("carrot", _both(Side(
            "ellipsoid", 160.0, 13.0,
            (_t("ridges", 0.12, 3.2, 0.0, 0.5), _t("noise", 0.03, 0.9)), stiffness=9.0, friction=0.7))),
        TactileObject("orange", _both(Side(
            "sphere", 38.0, 0.0, (_t("dimples", 0.09, 1.3), _t("noise", 0.015, 0.5)),
            stiffness=1.6, friction=0.8))),
        TactileObject("lemon toy", _both(Side(
            "ellipsoid", 34.0, 24.0, (_t("dimples", 0.05, 1.8), _t("noise", 0.006, 0.6)),
            stiffness=12.0, friction=0.55))),
        TactileObject("cat bell", _both(Side(
            "sphere", 11.0, 0.0, (_t("slot", 0.9, 1.4), _t("noise", 0.004, 0.5)),
            stiffness=80.0, friction=0.4))),
        TactileObject("baseball", _both(Side(
            "sphere", 37.0, 0.0, (_t("seam", 0.45, 4.0), _t("noise", 0.02, 0.7)),
            stiffness=6.0, friction=0.75))),
        TactileObject("tennis ball", _both(Side(
            "sphere", 33.0, 0.0, (_t("noise", 0.12, 0.45), _t("seam", 0.15, 3.0)),
            stiffness=0.9, friction=0.95))),
        TactileObject("glass cup", _both(Side(
            "cylinder", 36.0, 0.0, (_t("noise", 0.002, 2.0),), stiffness=120.0, friction=0.5))),
        TactileObject("plastic cup", _both(Side(
            "cylinder", 40.0, 0.0, (_t("ridges", 0.08, 2.6, math.pi / 2, 2.0), _t("noise", 0.004, 1.0)),
            stiffness=5.0, friction=0.55))),
        TactileObject("bottle lid", _both(Side(
            "rod", 15.0, 11.0, (_t("knurl", 0.25, 1.0, math.pi / 2, 3.0),), stiffness=25.0, friction=0.6))),
        TactileObject("metal watch strap", _both(Side(
            "strip", 0.8, 18.0, (_t("links", 0.35, 4.2, 0.0, 4.0), _t("noise", 0.003, 0.8)),
            stiffness=150.0, friction=0.35))),
        TactileObject("nylon watch strap", _both(Side(
            "strip", 1.2, 20.0, (_t("weave", 0.07, 0.9, 0.0), _t("ridges", 0.05, 2.0, 0.0)),
            stiffness=3.0, friction=0.7))),
        TactileObject("baking glove", _both(Side(
            "flat", 0.0, 0.0, (_t("quilt", 0.5, 9.0, math.pi / 4, 2.0), _t("weave", 0.06, 1.1)),
            stiffness=0.25, friction=0.85))),
        TactileObject("pot mat", _both(Side(
            "flat", 0.0, 0.0, (_t("rings", 0.6, 7.0), _t("noise", 0.01, 0.8)), stiffness=0.8, friction=1.1))),
        TactileObject("table mat", _both(Side(
            "flat", 0.0, 0.0, (_t("ridges", 0.35, 4.5, 0.0, 0.6), _t("weave", 0.05, 1.5)),
            stiffness=4.0, friction=0.65))),
        # A washing sponge has a scouring side and a foam side: the two fingers feel different faces.
        TactileObject("washing sponge", (
            Side("flat", 0.0, 0.0, (_t("pores", 0.5, 1.6), _t("noise", 0.08, 0.5)), stiffness=0.06, friction=0.9),
            Side("flat", 0.0, 0.0, (_t("noise", 0.25, 0.7), _t("creases", 0.1, 3.0)), stiffness=0.3,
                 friction=1.0))),
        TactileObject("coloured notebook", _both(Side(
            "flat", 0.0, 0.0, (_t("noise", 0.012, 0.6), _t("dots", 0.02, 2.4)), stiffness=10.0, friction=0.5))),
        TactileObject("scratch paper", _both(Side(
            "flat", 0.0, 0.0, (_t("creases", 0.15, 6.0), _t("noise", 0.008, 0.4)), stiffness=6.0, friction=0.45))),
        TactileObject("Allen key", _both(Side(
            "hexbar", 0.0, 3.0, (_t("noise", 0.003, 0.6),), stiffness=200.0, friction=0.3))),
        TactileObject("sealing clip", _both(Side(
            "strip", 0.6, 9.0, (_t("ridges", 0.2, 1.1, 0.0, 2.0),), stiffness=20.0, friction=0.5))),
        TactileObject("screw", _both(Side(
            "rod", 2.5, 16.0, (_t("knurl", 0.35, 0.8, 0.09, 1.5),), stiffness=200.0, friction=0.35))),
    ]))
CLASS_NAMES: tuple[str, ...] = tuple(o.name for o in CLASSIFICATION_OBJECTS)

# The force/slip rig's probes p1..p4 (rigid, 3D-printed resin / aluminium tips).
PROBES: tuple[TactileObject, ...] = (
    TactileObject("p1_sphere", _both(Side("sphere", 5.0, 0.0, (), stiffness=300.0, friction=0.5))),
    TactileObject("p2_flat_disk", _both(Side("disk", 0.5, 4.0, (), stiffness=300.0, friction=0.55))),
    TactileObject("p3_edge", _both(Side("rod", 3.0, 10.0, (), stiffness=300.0, friction=0.45))),
    TactileObject("p4_ring", _both(Side("ring", 2.5, 4.5, (), stiffness=300.0, friction=0.5))),
)
PROBE_NAMES: tuple[str, ...] = tuple(p.name for p in PROBES)


def object_signature(side: Side) -> np.ndarray:
  """A coarse descriptor (shape kind, log size, texture kinds, log stiffness) for disjointness."""
  shape = np.eye(len(SHAPE_KINDS))[SHAPE_KINDS.index(side.shape)]
  tex = np.zeros(len(TEXTURE_KINDS))
  for t in side.textures:
    tex[TEXTURE_KINDS.index(t.kind)] += math.log1p(t.amplitude_mm / 0.05)
  sizes = [math.log1p(side.r1_mm), math.log1p(side.r2_mm)]
  return np.concatenate([3 * shape, tex, sizes, [math.log(side.stiffness), 2 * side.friction]])


_NAMED_SIGNATURES = np.stack([object_signature(s) for o in CLASSIFICATION_OBJECTS for s in o.sides])


def random_object(rng: np.random.Generator, index: int) -> TactileObject:
  """A random daily-life-like object for pretraining, never close to one of the 20 named ones.

  Candidates whose descriptor lies within a fixed distance of a classification object's are
  rejected, so pretraining never touches (a near-copy of) an evaluation object.
  """
  for _ in range(100):
    sides = []
    for _side in range(2 if rng.random() < 0.3 else 1):
      sides.append(_random_side(rng))
    if len(sides) == 1:
      sides.append(sides[0])
    if min(np.linalg.norm(_NAMED_SIGNATURES - object_signature(s), axis=1).min() for s in sides) > 1.0:
      return TactileObject(f"random_{index:06d}", (sides[0], sides[1]))
  raise RuntimeError(f"random_object({index}): no candidate far enough from the named objects")


def _random_side(rng: np.random.Generator) -> Side:
  shape = str(rng.choice(SHAPE_KINDS[:6], p=[0.22, 0.16, 0.2, 0.22, 0.14, 0.06]))
  r1 = r2 = 0.0
  if shape == "sphere":
    r1 = float(np.exp(rng.uniform(np.log(6), np.log(60))))
  elif shape == "ellipsoid":
    r1, r2 = np.exp(rng.uniform(np.log(8), np.log(120), size=2))
  elif shape == "cylinder":
    r1 = float(np.exp(rng.uniform(np.log(3), np.log(50))))
  elif shape == "strip":
    r1, r2 = rng.uniform(0.3, 2.0), rng.uniform(5, 25)
  elif shape == "hexbar":
    r2 = rng.uniform(2.0, 10.0)
  kinds = rng.choice(TEXTURE_KINDS[:-2], size=int(rng.integers(1, 3)), replace=False)
  textures = tuple(
      Texture(str(k), float(np.exp(rng.uniform(np.log(0.01), np.log(0.5)))),
              float(np.exp(rng.uniform(np.log(0.4), np.log(8.0)))), float(rng.uniform(0, np.pi)),
              float(rng.choice([0.6, 1.0, 2.0, 3.0]))) for k in kinds)
  return Side(shape, float(r1), float(r2), textures,
              stiffness=float(np.exp(rng.uniform(np.log(0.05), np.log(200.0)))),
              friction=float(rng.uniform(0.3, 1.2)), kinetic_ratio=float(rng.uniform(0.75, 0.95)))


def macro_height(side: Side, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
  """Height (mm) of the side's macro shape at object-frame points (xs, ys), lowest point 0."""
  s, r1, r2 = side.shape, side.r1_mm, side.r2_mm
  if s == "sphere":
    rho2 = xs * xs + ys * ys
    return np.where(rho2 < r1 * r1, r1 - np.sqrt(np.maximum(r1 * r1 - rho2, 0.0)), FAR_MM)
  if s == "ellipsoid":
    return np.minimum(xs * xs / (2 * r1) + ys * ys / (2 * r2), FAR_MM)
  if s == "cylinder":
    return np.where(np.abs(ys) < r1, r1 - np.sqrt(np.maximum(r1 * r1 - ys * ys, 0.0)), FAR_MM)
  if s == "flat":
    return np.zeros_like(xs)
  if s == "strip":  # flat band |y| < r2 / 2 whose edges are rounded with radius r1
    return _rounded_edge(np.abs(ys), r2 / 2, r1)
  if s == "hexbar":  # lies on a flat face of width r2 / sqrt(3); the next faces rise at 60 degrees
    face = r2 / math.sqrt(3.0)
    h = np.maximum(0.0, np.abs(ys) - face / 2) * math.tan(math.pi / 3)
    return np.where(np.abs(ys) < face, h, FAR_MM)
  if s == "disk":  # flat circular punch of radius r2 with an edge fillet r1
    return _rounded_edge(np.hypot(xs, ys), r2, r1)
  if s == "ring":  # annulus r1 < rho < r2, flat face, 0.4 mm fillets
    rho = np.hypot(xs, ys)
    mid, half = 0.5 * (r1 + r2), 0.5 * (r2 - r1)
    return _rounded_edge(np.abs(rho - mid), half, min(0.4, half))
  if s == "rod":  # cylinder radius r1, axis along x, length r2 with rounded ends
    across = np.where(np.abs(ys) < r1, r1 - np.sqrt(np.maximum(r1 * r1 - ys * ys, 0.0)), FAR_MM)
    return np.maximum(across, _rounded_edge(np.abs(xs), r2 / 2, min(1.0, r1)))
  raise ValueError(f"unknown shape {s!r}")


def _rounded_edge(dist: np.ndarray, half_width: float, radius: float) -> np.ndarray:
  """0 for dist < half_width - radius, a quarter-circle fillet up to half_width, FAR beyond."""
  radius = max(radius, 1e-3)
  e = dist - (half_width - radius)
  fillet = radius - np.sqrt(np.maximum(radius * radius - np.minimum(np.maximum(e, 0.0), radius) ** 2, 0.0))
  return np.where(dist < half_width, np.where(e > 0, fillet, 0.0), FAR_MM)


def _profile(phase: np.ndarray, sharpness: float) -> np.ndarray:
  """Periodic protrusion profile in [0, 1] with period 1; sharpness > 1 narrows the crests."""
  return (0.5 + 0.5 * np.cos(2 * np.pi * phase)) ** sharpness


def _band_noise(u, v, wavelength, rng, n=10):
  """Isotropic band-limited noise of unit std (sum of random plane waves)."""
  out = np.zeros_like(u)
  for _ in range(n):
    a = rng.uniform(0, 2 * np.pi)
    k = 2 * np.pi / (wavelength * rng.uniform(0.75, 1.33))
    out += np.cos(k * (np.cos(a) * u + np.sin(a) * v) + rng.uniform(0, 2 * np.pi))
  return out * math.sqrt(2.0 / n)


def texture_protrusion(tex: Texture, u: np.ndarray, v: np.ndarray, rng: np.random.Generator) -> np.ndarray:
  """Protrusion (mm, >= about 0) of one texture layer at material points (u, v) in mm.

  `rng` draws where on the object the contact is (phases, seam position), so each episode
  touches a different patch of the same object.
  """
  a, w = tex.amplitude_mm, tex.wavelength_mm
  c, s = math.cos(tex.angle), math.sin(tex.angle)
  across, along = c * u + s * v, -s * u + c * v
  k = tex.kind
  if k == "noise":
    return a * 0.5 * _band_noise(u, v, w, rng)
  if k == "dimples":
    n = _band_noise(u, v, w, rng)
    return a * (1.0 - np.clip(n - 0.6, 0, None) ** 1.5)
  if k in ("ridges", "knurl"):
    return a * _profile(across / w + rng.uniform(), tex.sharpness)
  if k == "weave":
    pu, pv = _profile(u / w + rng.uniform(), 1.0), _profile(v / w + rng.uniform(), 1.0)
    checker = 0.5 + 0.5 * np.tanh(4 * np.sin(np.pi * u / w) * np.sin(np.pi * v / w))
    return a * (checker * pu + (1 - checker) * pv)
  if k == "pores":
    n = _band_noise(u, v, w, rng)
    return a * (1.0 - np.clip((n - 0.3) / 0.5, 0, 1))
  if k in ("dots", "rings"):
    du = (across / w + rng.uniform()) % 1.0 - 0.5
    dv = (along / w + rng.uniform()) % 1.0 - 0.5
    rho = np.hypot(du, dv) * w
    if k == "dots":
      return a * np.exp(-(rho / (0.22 * w)) ** 2)
    return a * np.exp(-((rho - 0.3 * w) / (0.07 * w)) ** 2)
  if k == "quilt":  # seams along both diagonals; the puffs between them protrude
    d1 = (across / w + rng.uniform()) % 1.0 - 0.5
    d2 = (along / w + rng.uniform()) % 1.0 - 0.5
    seam = np.minimum(np.abs(d1), np.abs(d2)) * w
    return a * (1.0 - np.exp(-(seam / (0.08 * w)) ** 2)) ** tex.sharpness
  if k == "links":
    return a * (1.0 - _profile(across / w + rng.uniform(), 12.0)) ** (1.0 / tex.sharpness)
  if k == "creases":
    n = _band_noise(u, v, w, rng, n=6)
    return a * np.exp(-(n / 0.15) ** 2)
  if k == "seam":  # a wavy raised band somewhere within +-12 mm, stitched every w/3
    offset, bend = rng.uniform(-12, 12), rng.uniform(15, 40)
    dist = np.abs(along - offset - 3.0 * np.sin(across / bend))
    stitches = 0.6 + 0.4 * _profile(across / (w / 3) + rng.uniform(), 2.0)
    return a * np.exp(-(dist / (0.35 * w)) ** 2) * stitches
  if k == "slot":  # a groove of depth a and width w along +x from a random point: negative protrusion
    offset = rng.uniform(-4, 4)
    inside = (np.abs(along - offset) < w / 2) & (across > rng.uniform(-6, 2))
    return np.where(inside, -a, 0.0)
  raise ValueError(f"unknown texture {k!r}")


class Surface:
  """One side of an object during one episode: its texture rasterised once, sampled per step.

  The texture is rasterised on a square of material coordinates (side `extent_mm`, texels of
  `texel_mm`) and bilinearly sampled with OpenCV, so evaluating a pose costs a remap, not a
  re-synthesis of the texture.
  """

  def __init__(self, side: Side, rng: np.random.Generator, extent_mm: float, texel_mm: float):
    self.side = side
    self.texel_mm = float(texel_mm)
    n = int(math.ceil(extent_mm / texel_mm))
    self.extent_mm = n * self.texel_mm
    c = (np.arange(n, dtype=np.float64) + 0.5) * self.texel_mm - self.extent_mm / 2
    u, v = np.meshgrid(c, c, indexing="xy")  # raster rows are v, columns u
    prot = np.zeros_like(u)
    for tex in side.textures:
      prot += texture_protrusion(tex, u, v, rng)
    self.raster = (-prot).astype(np.float32)  # protrusions lower the height

  def height(self, x: np.ndarray, y: np.ndarray, center: np.ndarray, angle: float,
             material: np.ndarray) -> np.ndarray:
    """Object height (mm) at sensor-frame points (x, y) [H, W] for one pose.

    Args:
      x, y: [H, W] sensor-frame coordinates, mm.
      center: (2,) macro-shape centre in the sensor frame, mm.
      angle: object rotation about the sensor normal, rad.
      material: (2,) where the material origin (texture) is in the sensor frame, mm.
    """
    return self.heights(x, y, np.asarray(center)[None], np.asarray([angle]), np.asarray(material)[None])[0]

  def heights(self, x: np.ndarray, y: np.ndarray, centers: np.ndarray, angles: np.ndarray,
              materials: np.ndarray) -> np.ndarray:
    """[T, H, W] object heights (mm) at the points (x, y) [H, W] for T poses (see `height`)."""
    c = np.cos(angles).astype(np.float32)[:, None, None]
    s = np.sin(angles).astype(np.float32)[:, None, None]
    x, y = x[None], y[None]
    dx = x - centers[:, 0, None, None].astype(np.float32)
    dy = y - centers[:, 1, None, None].astype(np.float32)
    h = macro_height(self.side, c * dx + s * dy, -s * dx + c * dy)
    mx = x - materials[:, 0, None, None].astype(np.float32)
    my = y - materials[:, 1, None, None].astype(np.float32)
    half = np.float32(self.extent_mm / 2)
    mu = ((c * mx + s * my + half) / np.float32(self.texel_mm) - 0.5).astype(np.float32)
    mv = ((-s * mx + c * my + half) / np.float32(self.texel_mm) - 0.5).astype(np.float32)
    t, rows, cols = mu.shape
    tex = np.empty_like(mu)
    step = max(1, 30000 // rows)  # OpenCV maps are limited to 32767 rows: remap in blocks
    for i in range(0, t, step):
      j = min(t, i + step)
      tex[i:j] = cv2.remap(self.raster, mu[i:j].reshape(-1, cols), mv[i:j].reshape(-1, cols),
                           cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).reshape(j - i, rows, cols)
    return np.where(h >= FAR_MM, FAR_MM, h + tex).astype(np.float32)

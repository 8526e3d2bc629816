"""Surface weathering by gamma-ton tracing (F17 ch. 4.2, after Chen et al. 2005, Guenther et al. 2012).

First pass (:meth:`WeatheringSolver.trace_pass`): gamma-tons leave their sources (point, sphere,
disk, quad or environment; velocity random, fixed or along the source normal), move in one of
the motion states picked by Russian roulette over their motion probabilities (eq. 4.1): straight
(one ray), parabolic (segments of length ``h`` under gravity) or flowing (segments along the
surface, F17 4.2.1). At each surface contact the probabilities are lowered by the surface
reflectance (Delta_s, Delta_p, Delta_f) looked up in a texture (eqs. 4.2-4.4), a reaction
(reflect, bounce, flow, settle) is drawn, and material moves between particle and atlas with
per-channel transfer factors; settling deposits everything (F17 4.2.2). Deposits are recorded by
depositing squares or the one-texel baseline (:mod:`decaysim.solvers.deposit`, F17 4.3).
Second pass (:meth:`WeatheringSolver.apply_rules`): user-defined ageing rules over the atlas
channels (eqs. 4.5, 4.6, 4.16-4.18), integrated with classical RK4.

The whole wavefront is traced on the Dr.Jit device (:mod:`decaysim.solvers.gammatons`): segments,
reflectance lookups, roulette and reactions run in one symbolic loop per kernel launch around
``scene.ray_intersect_preliminary`` (Embree on the CPU through Mitsuba/Dr.Jit); only contacts that
move material come back to numpy, for the depositing squares. The traced surface is the current
(deformed) skin.

Deviations from F17, and why:

* Eq. 4.4 as printed, ``k_f = max(k_f + max(k_p - Delta_p, 0) - Delta_f, 0)``, can raise
  ``k_s + k_p + k_f`` above 1 (k = (0, .5, .5), Delta_p = .1 gives 1.3). Here k_f is further
  limited to ``1 - k_s - k_p`` (after 4.2-4.3); wherever the printed value keeps the sum <= 1
  (e.g. the thesis' Tables 4.5/4.6) it is used unchanged.
* In the air (at emission, after leaving a surface) neither flowing nor settling is possible;
  the roulette there picks straight with probability k_s / (k_s + k_p), else parabolic.
* The flow ray starts at ``x + eps n`` and points along ``h t - 2 eps n`` (t: the tangential
  direction of velocity plus gravity), so on a plane it lands about h/2 ahead; the printed
  ``w = v - h n`` lands only ``eps`` ahead. A surface that curves away by more than ~3 eps over a
  step is left, and the particle falls with velocity along gravity (as in F17).
* The surface reflectance can depend on the material present (F17 4.5: "as the surface gets
  more saturated with water, the flow probability is increased"): Delta = clip(Delta_0 +
  sum_c gain_c m_c, 0, 1).
* Deposit and pick-up have separate transfer factors per channel (F17 uses one c_i for both,
  which would let a rain drop pick up the metal itself).
"""

from __future__ import annotations

import math
import os
import time
import tomllib
from dataclasses import dataclass, field

import numpy as np

from decaysim.core.atlas import MaterialAtlas
from decaysim.geometry.surface import SurfaceMesh
from decaysim.solvers.weathering.deposit import BUILTIN_SPLATS, DEPOSIT_MODES, Depositor
from decaysim.solvers.weathering.gammatons import (
    COMPACT_BELOW,
    CURVED,
    DEAD,
    FLOW,
    STRAIGHT,
    Gammatons,
    GammatonTracer,
    Wavefront,
    launch_steps,
)

SOURCE_KINDS = ("point", "sphere", "disk", "quad", "environment")
VELOCITY_MODES = ("random", "fixed", "normal")
RENDER_KEYS = ("base", "base_channel", "base_amount", "colours", "wet_channel", "wet_density",
               "height", "width", "height_px", "spp", "roughness")


# ============================================================================================
# configuration (TOML), validated with the key path and the allowed range in every message

class ConfigError(ValueError):
    """A weathering configuration value is missing, unknown or out of range."""


def _check_keys(table: dict, allowed, path: str) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(allowed))}")


def _number(table: dict, key: str, path: str, lo: float, hi: float, default=None,
            integer: bool = False, open_lo: bool = False) -> float:
    value = table.get(key, default)
    where = f"{path}.{key}"
    rng = f"{'(' if open_lo else '['}{lo:g}, {hi:g}]"
    if value is None:
        raise ConfigError(f"{where} is required ({'integer' if integer else 'number'} in {rng})")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not isinstance(value, int)):
        raise ConfigError(f"{where} must be {'an integer' if integer else 'a number'} in {rng}, got {value!r}")
    if not (lo < value if open_lo else lo <= value) or not value <= hi or not math.isfinite(value):
        raise ConfigError(f"{where} = {value!r} is out of range; allowed {rng}")
    return int(value) if integer else float(value)


def _vector(table: dict, key: str, path: str, n: int, default=None, lo=-1e6, hi=1e6) -> np.ndarray:
    value = table.get(key, default)
    where = f"{path}.{key}"
    if value is None:
        raise ConfigError(f"{where} is required (a list of {n} numbers in [{lo:g}, {hi:g}])")
    if (not isinstance(value, (list, tuple)) or len(value) != n
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)):
        raise ConfigError(f"{where} must be a list of {n} numbers in [{lo:g}, {hi:g}], got {value!r}")
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)) or arr.min() < lo or arr.max() > hi:
        raise ConfigError(f"{where} = {value!r} is out of range; each in [{lo:g}, {hi:g}]")
    return arr


def _choice(table: dict, key: str, path: str, allowed, default=None) -> str:
    value = table.get(key, default)
    if value not in allowed:
        raise ConfigError(f"{path}.{key} = {value!r}; allowed: {', '.join(map(str, allowed))}")
    return value


def _channel_map(table: dict, key: str, path: str, channels, lo: float, hi: float) -> np.ndarray:
    """{channel: number} -> (C,) array, zeros for channels not named."""
    value = table.get(key, {})
    if not isinstance(value, dict):
        raise ConfigError(f"{path}.{key} must be a table {{channel = number}}, got {value!r}")
    out = np.zeros(len(channels))
    for name in value:
        if name not in channels:
            raise ConfigError(f"{path}.{key}.{name}: unknown channel; channels: {', '.join(channels)}")
        out[channels.index(name)] = _number(value, name, f"{path}.{key}", lo, hi)
    return out


@dataclass
class SourceParams:
    """A gamma-ton source (F17 4.2.1).

    Attributes:
        kind: "point" | "sphere" | "disk" | "quad" | "environment".
        count: gamma-tons emitted per pass.
        position: (3,) point or shape centre [m].
        radius: sphere/disk radius [m].
        normal: (3,) disk normal (unit).
        edge_u, edge_v: (3,) quad edge vectors [m].
        velocity: "random" | "fixed" | "normal" (along the shape normal; inward for environment).
        direction: (3,) unit direction for "fixed".
        speed: initial speed [m/s].
        motion: (3,) k_s, k_p, k_f with sum <= 1.
        carry: (C,) material carried per gamma-ton [kg].
        size: (2,) depositing square edge length, uniform in [lo, hi] [m].
        splat: splat name or greyscale image path.
    """

    kind: str
    count: int
    position: np.ndarray
    radius: float
    normal: np.ndarray
    edge_u: np.ndarray
    edge_v: np.ndarray
    velocity: str
    direction: np.ndarray
    speed: float
    motion: np.ndarray
    carry: np.ndarray
    size: np.ndarray
    splat: str

    KEYS = ("type", "count", "position", "radius", "normal", "edge_u", "edge_v", "velocity",
            "direction", "speed", "motion", "carry", "size", "splat")

    @classmethod
    def parse(cls, t: dict, path: str, channels) -> "SourceParams":
        _check_keys(t, cls.KEYS, path)
        kind = _choice(t, "type", path, SOURCE_KINDS)
        velocity = _choice(t, "velocity", path, VELOCITY_MODES, "fixed" if "direction" in t else "random")
        if velocity == "normal" and kind == "point":
            raise ConfigError(f"{path}.velocity = 'normal' needs an area or environment source; "
                              f"allowed for a point source: random, fixed")
        direction = _vector(t, "direction", path, 3, [0.0, 0.0, -1.0])
        normal = _vector(t, "normal", path, 3, [0.0, 0.0, -1.0])
        for name, vec in (("direction", direction), ("normal", normal)):
            if np.linalg.norm(vec) == 0:
                raise ConfigError(f"{path}.{name} must be a non-zero vector")
        motion = _vector(t, "motion", path, 3, [0.0, 0.2, 0.8], 0.0, 1.0)
        if motion.sum() > 1 + 1e-12:
            raise ConfigError(f"{path}.motion: k_s + k_p + k_f = {motion.sum():g} must be <= 1")
        size = t.get("size", 0.01)
        size = [size, size] if isinstance(size, (int, float)) and not isinstance(size, bool) else size
        size = _vector({"size": size}, "size", path, 2, lo=1e-6, hi=10.0)
        if size[0] > size[1]:
            raise ConfigError(f"{path}.size = {size.tolist()}: lower bound above upper bound")
        splat = t.get("splat", "round")
        if not isinstance(splat, str) or (splat not in BUILTIN_SPLATS and not os.path.exists(splat)):
            raise ConfigError(f"{path}.splat = {splat!r}: use one of {', '.join(BUILTIN_SPLATS)} or an image path")
        edge_u = _vector(t, "edge_u", path, 3, [1.0, 0.0, 0.0])
        edge_v = _vector(t, "edge_v", path, 3, [0.0, 1.0, 0.0])
        if kind == "quad" and np.linalg.norm(np.cross(edge_u, edge_v)) == 0:
            raise ConfigError(f"{path}: edge_u and edge_v of a quad must not be parallel")
        return cls(kind, _number(t, "count", path, 1, 1e8, integer=True),
                   _vector(t, "position", path, 3, [0.0, 0.0, 0.0]),
                   _number(t, "radius", path, 0.0, 1e3, 0.1), normal / np.linalg.norm(normal),
                   edge_u, edge_v, velocity, direction / np.linalg.norm(direction),
                   _number(t, "speed", path, 0.0, 1e3, 1.0), motion,
                   _channel_map(t, "carry", path, channels, 0.0, 1e3), size, splat)


@dataclass
class AgeingRule:
    """``dm_product/dt = rate * min(m_requires...) * (1 - m_product / capacity)`` [kg/m^2/s].

    With no ``requires`` the factor is 1 (eq. 4.5 with a negative rate: constant removal; eq.
    4.18 evaporation). With two requirements it is eq. 4.6 / 4.16; ``consume`` channels lose the
    same amount (eq. 4.17). ``capacity`` (optional) limits growth logistically (moss).
    ``rate`` is [1/s] with requirements, [kg/m^2/s] without.
    """

    product: int
    rate: float
    requires: tuple[int, ...] = ()
    consume: tuple[int, ...] = ()
    capacity: float | None = None

    KEYS = ("product", "rate", "requires", "consume", "capacity")

    @classmethod
    def parse(cls, t: dict, path: str, channels) -> "AgeingRule":
        _check_keys(t, cls.KEYS, path)

        def names(key):
            value = t.get(key, [])
            if not isinstance(value, list) or any(v not in channels for v in value):
                raise ConfigError(f"{path}.{key} = {value!r}: a list of channels from {', '.join(channels)}")
            return tuple(channels.index(v) for v in value)

        product = _choice(t, "product", path, channels)
        cap = t.get("capacity")
        return cls(channels.index(product), _number(t, "rate", path, -1e6, 1e6), names("requires"),
                   names("consume"), None if cap is None else _number(t, "capacity", path, 0, 1e6, open_lo=True))

    def derivative(self, m: np.ndarray) -> np.ndarray:
        """The rule's term in dm/dt for densities ``m`` (C, n) [kg/m^2]: (C, n) [kg/m^2/s]."""
        r = np.full(m.shape[1], self.rate)
        if self.requires:
            r = r * np.min(np.maximum(m[list(self.requires)], 0.0), axis=0)
        if self.capacity is not None:
            r = r * np.clip(1.0 - m[self.product] / self.capacity, 0.0, 1.0)
        out = np.zeros_like(m)
        out[self.product] += r
        for c in self.consume:
            out[c] -= r
        return out


@dataclass
class WeatheringParams:
    """Everything the weathering solver needs; see :func:`WeatheringParams.from_toml` for the file."""

    channels: tuple[str, ...]
    resolution: int = 512
    initial: np.ndarray | None = None           # (C,) initial surface density [kg/m^2]
    deposit_factor: np.ndarray | None = None    # (C,) c_i for deposits [1]
    pickup_factor: np.ndarray | None = None     # (C,) c_i for pick-up [1]
    delta: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.4, 0.005]))
    delta_gain: np.ndarray | None = None        # (C, 3) change of Delta per kg/m^2 [m^2/kg]
    sources: list[SourceParams] = field(default_factory=list)
    rules: list[AgeingRule] = field(default_factory=list)
    segment_length: float = 0.005               # h [m]
    flow_offset: float = 0.0005                 # eps [m]
    max_steps: int = 400
    gravity: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -9.81]))  # [m/s^2]
    restitution: float = 0.5                    # normal speed kept by a bounce [1]
    deposit_mode: str = "square"
    rule_substeps: int = 8
    seed: int = 0
    render: dict = field(default_factory=dict)  # raw [render] table, read by the BSDF maps

    def __post_init__(self):
        C = len(self.channels)
        for name in ("initial", "deposit_factor", "pickup_factor"):
            if getattr(self, name) is None:
                setattr(self, name, np.zeros(C))
        if self.delta_gain is None:
            self.delta_gain = np.zeros((C, 3))

    passes: int = 4                             # tracing passes of a schedule
    dt: float = 3600.0                          # ageing time after each pass [s]

    TOP_KEYS = ("atlas", "transport", "surface", "tracing", "source", "rule", "schedule", "render")

    @classmethod
    def from_toml(cls, path: str | os.PathLike) -> "WeatheringParams":
        """Read and validate a TOML file (see ``scenes/weathering-rain.toml`` for an example)."""
        path = os.fspath(path)
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML: {exc}") from None
        try:
            return cls.from_dict(data)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None

    @classmethod
    def from_dict(cls, data: dict) -> "WeatheringParams":
        """Validate a config table; messages name the key path and the allowed range."""
        _check_keys(data, cls.TOP_KEYS, "config")
        atlas = data.get("atlas", {})
        _check_keys(atlas, ("channels", "resolution", "initial"), "atlas")
        channels = atlas.get("channels")
        if (not isinstance(channels, list) or not channels or len(set(channels)) != len(channels)
                or not all(isinstance(c, str) and c for c in channels)):
            raise ConfigError(f"atlas.channels must be a non-empty list of distinct names, got {channels!r}")
        channels = tuple(channels)
        transport = data.get("transport", {})
        _check_keys(transport, ("deposit", "pickup"), "transport")
        surface = data.get("surface", {})
        _check_keys(surface, ("delta", "gain"), "surface")
        gain = surface.get("gain", {})
        if not isinstance(gain, dict):
            raise ConfigError("surface.gain must be a table {channel = [d_s, d_p, d_f]}")
        delta_gain = np.zeros((len(channels), 3))
        for name in gain:
            if name not in channels:
                raise ConfigError(f"surface.gain.{name}: unknown channel; channels: {', '.join(channels)}")
            delta_gain[channels.index(name)] = _vector(gain, name, "surface.gain", 3)
        tracing = data.get("tracing", {})
        _check_keys(tracing, ("segment_length", "flow_offset", "max_steps", "gravity", "restitution",
                              "deposit", "rule_substeps", "seed"), "tracing")
        sources = data.get("source", [])
        if not isinstance(sources, list) or not sources:
            raise ConfigError("source: at least one [[source]] table is required")
        rules = data.get("rule", [])
        if not isinstance(rules, list):
            raise ConfigError("rule: use [[rule]] tables")
        render = data.get("render", {})
        if not isinstance(render, dict):
            raise ConfigError("render must be a table")
        _check_keys(render, RENDER_KEYS, "render")
        schedule = data.get("schedule", {})
        _check_keys(schedule, ("passes", "dt"), "schedule")
        h = _number(tracing, "segment_length", "tracing", 0.0, 10.0, 0.005, open_lo=True)
        return cls(
            channels=channels,
            resolution=_number(atlas, "resolution", "atlas", 16, 8192, 512, integer=True),
            initial=_channel_map(atlas, "initial", "atlas", channels, 0.0, 1e6),
            deposit_factor=_channel_map(transport, "deposit", "transport", channels, 0.0, 1.0),
            pickup_factor=_channel_map(transport, "pickup", "transport", channels, 0.0, 1.0),
            delta=_vector(surface, "delta", "surface", 3, [0.0, 0.4, 0.005], 0.0, 1.0),
            delta_gain=delta_gain,
            sources=[SourceParams.parse(s, f"source[{i}]", channels) for i, s in enumerate(sources)],
            rules=[AgeingRule.parse(r, f"rule[{i}]", channels) for i, r in enumerate(rules)],
            segment_length=h,
            flow_offset=_number(tracing, "flow_offset", "tracing", 0.0, h, h / 10, open_lo=True),
            max_steps=_number(tracing, "max_steps", "tracing", 1, 100000, 400, integer=True),
            gravity=_vector(tracing, "gravity", "tracing", 3, [0.0, 0.0, -9.81]),
            restitution=_number(tracing, "restitution", "tracing", 0.0, 1.0, 0.5),
            deposit_mode=_choice(tracing, "deposit", "tracing", DEPOSIT_MODES, "square"),
            rule_substeps=_number(tracing, "rule_substeps", "tracing", 1, 10000, 8, integer=True),
            seed=_number(tracing, "seed", "tracing", 0, 2**63 - 1, 0, integer=True),
            render=render,
            passes=_number(schedule, "passes", "schedule", 1, 100000, 4, integer=True),
            dt=_number(schedule, "dt", "schedule", 0.0, 1e10, 3600.0))


# ============================================================================================
# particles

def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)


def _basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to unit ``n`` (3,) and to each other."""
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t = _unit(np.cross(n, a))
    return t, np.cross(n, t)


def _sphere_directions(rng, n: int) -> np.ndarray:
    return _unit(rng.normal(size=(n, 3)))


def emit(src: SourceParams, rng: np.random.Generator, centre: np.ndarray, radius: float,
         splat_index: int) -> Gammatons:
    """New gamma-tons from one source (F17 4.2.1); the scene bounding sphere is (centre, radius) [m]."""
    n = src.count
    normal = None
    if src.kind == "point":
        p = np.repeat(src.position[None], n, axis=0)
    elif src.kind == "sphere":
        d = _sphere_directions(rng, n)
        p = src.position + d * (src.radius * np.cbrt(rng.random(n)))[:, None]
        normal = d
    elif src.kind == "disk":
        t, b = _basis(src.normal)
        r = src.radius * np.sqrt(rng.random(n))
        phi = 2 * np.pi * rng.random(n)
        p = src.position + (r * np.cos(phi))[:, None] * t + (r * np.sin(phi))[:, None] * b
        normal = np.repeat(src.normal[None], n, axis=0)
    elif src.kind == "quad":
        a, b = rng.random(n) - 0.5, rng.random(n) - 0.5
        p = src.position + a[:, None] * src.edge_u + b[:, None] * src.edge_v
        normal = np.repeat(_unit(np.cross(src.edge_u, src.edge_v))[None], n, axis=0)
    else:  # environment: parallel rain over the scene's cross-section, or inward from a sphere
        if src.velocity == "fixed":
            t, b = _basis(src.direction)
            r = radius * np.sqrt(rng.random(n))
            phi = 2 * np.pi * rng.random(n)
            p = (centre - 1.05 * radius * src.direction + (r * np.cos(phi))[:, None] * t
                 + (r * np.sin(phi))[:, None] * b)
        else:
            out = _sphere_directions(rng, n)
            p = centre + 1.05 * radius * out
            normal = -out
    if src.velocity == "fixed":
        d = np.repeat(src.direction[None], n, axis=0)
    elif src.velocity == "normal":
        d = normal
    else:
        d = _sphere_directions(rng, n)
        if src.kind == "environment":          # random but into the scene
            d = np.where((np.einsum("ij,ij->i", d, normal) < 0)[:, None], -d, d)
    size = rng.uniform(src.size[0], src.size[1], n)
    k = np.repeat(src.motion[None], n, axis=0)
    return Gammatons(p=p, v=d * src.speed, k=k, s=np.repeat(src.carry[None], n, axis=0), size=size,
                     splat=np.full(n, splat_index), state=_air_state(k, rng),
                     normal=np.zeros((n, 3)), face=np.full(n, -1), bary=np.zeros((n, 3)))


def _air_state(k: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Motion state in the air by Russian roulette (eq. 4.1) restricted to straight/parabolic."""
    ks, kp = k[:, 0], k[:, 1]
    return np.where(rng.random(len(k)) * (ks + kp) < ks, STRAIGHT, CURVED)


# ============================================================================================
# the solver

@dataclass
class Ledger:
    """Material accounting since the solver was built, per channel [kg].

    ``emitted = carried + deposited + escaped`` holds after every step (F17 4.2.2: material is
    conserved, carried or on a surface); ``deposited`` is the net of deposits minus pick-ups.
    ``rules`` is the net change the ageing rules made (negative: removed, e.g. evaporation);
    the atlas holds ``initial + deposited + rules``.
    """

    emitted: np.ndarray
    deposited: np.ndarray
    escaped: np.ndarray
    rules: np.ndarray
    carried: np.ndarray
    initial: np.ndarray


@dataclass
class PassStats:
    """Counts and timing of one tracing pass."""

    particles: int = 0
    steps: int = 0             # wavefront steps (the most segments any particle cast)
    segments: int = 0          # ray segments cast (one per live particle per step)
    contacts: int = 0          # surface interactions
    deposits: int = 0          # deposit events (contacts with material to move, and settling)
    launches: int = 0          # tracing kernel launches
    seconds_trace: float = 0.0  # tracing kernels [s]
    seconds_deposit: float = 0.0  # footprints and atlas updates [s]
    seconds_total: float = 0.0
    #: (steps,) particles advanced at each wavefront step (sums to ``segments``)
    live_per_step: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def retire(self, done: Wavefront) -> None:
        """Count the segments and contacts of particles that are done."""
        steps = done.steps.numpy().astype(np.int64)
        contacts = done.contacts.numpy().astype(np.int64)
        per_step = np.bincount(steps, minlength=len(self.live_per_step) + 1)[::-1].cumsum()[::-1][1:]
        self.live_per_step = np.pad(self.live_per_step, (0, len(per_step) - len(self.live_per_step)))
        self.live_per_step += per_step
        self.steps = len(self.live_per_step)
        self.segments += int(steps.sum())
        self.contacts += int(contacts.sum())


class WeatheringSolver:
    """Gamma-ton weathering on a UV-mapped surface (F17 4.2-4.3).

    ``WeatheringSolver(surface, params=...)`` where ``surface`` is a :class:`SurfaceMesh` with UVs or
    a ``LayeredBody`` (its skin is used). Reads ``state.skin_vertex_position`` (the deformed skin
    is traced, :meth:`set_positions`) and reads and writes ``state.atlas_material`` (channel ->
    (R, R) density [kg/m^2], :class:`decaysim.atlas.MaterialAtlas`). Atlas densities stay per
    rest-skin area: a deposit's footprint is laid out on the deformed surface, its amount is
    conserved in the atlas.
    """

    reads = ("atlas_material", "skin_vertex_position")
    writes = ("atlas_material",)

    def __init__(self, surface, *, params: WeatheringParams):
        surface = getattr(surface, "skin", surface)
        self.surface, self.params = surface, params
        C = len(params.channels)
        self.atlas = MaterialAtlas.for_surface(surface, params.channels, params.resolution)
        for c in range(C):
            if params.initial[c] > 0:
                self.atlas.fill(params.channels[c], params.initial[c])
        splats = list(dict.fromkeys(s.splat for s in params.sources)) or ["round"]
        self._splat_index = {name: i for i, name in enumerate(splats)}
        max_size = max(float(s.size[1]) for s in params.sources) if params.sources else 0.01
        self.depositor = Depositor(surface, self.atlas, params.deposit_mode, splats, max_size)
        self.tracer = GammatonTracer(surface.faces, self.depositor.uv_tri, self.atlas.nearest_covered, params)
        self.positions = None
        self.set_positions(surface.vertices)
        R = params.resolution
        #: (R^2, 3) surface reflectance texture (Delta_s, Delta_p, Delta_f), F17 4.2.1
        self.reflectance = np.repeat(params.delta[None], R * R, axis=0)
        self.rng = np.random.default_rng(params.seed)
        zeros = np.zeros(C)
        self.ledger = Ledger(zeros.copy(), zeros.copy(), zeros.copy(), zeros.copy(), zeros.copy(),
                             self.atlas.totals())

    def set_positions(self, vertices: np.ndarray) -> None:
        """Trace and deposit on the surface with ``vertices`` (n, 3) [m] (same faces and UVs).

        Moves the vertices of the Mitsuba mesh in place (no scene rebuild) and the depositor's
        triangles; nothing happens when the positions did not change.
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        if self.positions is not None and np.array_equal(vertices, self.positions):
            return
        if vertices.shape != self.surface.vertices.shape or not np.isfinite(vertices).all():
            raise ValueError(f"skin positions must be finite, shape {self.surface.vertices.shape}; "
                             f"got shape {vertices.shape}")
        self.positions = vertices.copy()
        self.depositor.set_vertices(vertices)
        lo, hi = vertices.min(0), vertices.max(0)
        self.centre = 0.5 * (lo + hi)
        self.radius = 0.5 * float(np.linalg.norm(hi - lo))
        self.tracer.set_geometry(vertices, self.depositor.normal, self.centre, self.radius)

    # ---------------------------------------------------------------- solver protocol
    def initialise(self, state) -> None:
        """Put the initial atlas (``[atlas].initial`` densities) into the state unless it has one."""
        if not state.atlas_material:
            state.atlas_material = self.atlas.to_dict()

    def step(self, state, dt: float) -> PassStats:
        """One weathering step on the current skin: a tracing pass, then the ageing rules over ``dt`` [s].

        The pass's random numbers are seeded by (``seed``, ``state.time``), so a resumed run
        traces the same gamma-tons as an uninterrupted one.
        """
        if state.atlas_material:
            self.atlas.load_dict(state.atlas_material)
        if state.skin_vertex_position is not None:
            self.set_positions(state.skin_vertex_position)
        self.rng = np.random.default_rng([self.params.seed, int(round(state.time * 1e3))])
        stats = self.trace_pass()
        self.apply_rules(dt)
        state.atlas_material = self.atlas.to_dict()
        return stats

    # ---------------------------------------------------------------- first pass
    def emit(self) -> Gammatons:
        parts = [emit(s, self.rng, self.centre, self.radius, self._splat_index[s.splat])
                 for s in self.params.sources]
        g = Gammatons.concat(parts)
        self.ledger.emitted += g.s.sum(0)
        self.ledger.carried += g.s.sum(0)
        return g

    def trace_pass(self, particles: Gammatons | None = None, on_step=None) -> PassStats:
        """Trace one pass of gamma-tons (default: a fresh emission from every source) to the end.

        Each kernel launch advances every particle by up to :func:`launch_steps` segments, until
        it is finished, out of steps, or has material to exchange; then the exchanges are done,
        finished particles dropped, and the rest launched again. With ``on_step(solver,
        particles)`` every launch advances one segment instead and the callback gets a numpy
        :class:`Gammatons` snapshot after every wavefront step (finished particles have state
        DEAD and carry nothing).
        """
        import drjit as dr

        t0 = time.perf_counter()
        stats = PassStats()
        g = self.emit() if particles is None else particles
        stats.particles = len(g)
        self.tracer.set_reflectance(self._reflectance())
        wf = Wavefront.from_numpy(g, int(self.rng.integers(2**63)))
        while True:
            t1 = time.perf_counter()
            wf = self.tracer.run(wf, 1 if on_step is not None else launch_steps(stats.launches))
            stats.seconds_trace += time.perf_counter() - t1
            stats.launches += 1
            escaped = self.tracer.take_escaped()
            self.ledger.escaped += escaped
            self.ledger.carried -= escaped
            self._exchange_pending(wf, stats)
            if on_step is not None:
                on_step(self, wf.numpy())
            going = wf.live() & (wf.steps < self.params.max_steps)
            count = dr.count(going)[0]
            if count == 0:
                break
            if count < COMPACT_BELOW * len(wf):
                wf = self._retire(wf, going, stats)
        wf = self._retire(wf, wf.live(), stats)      # out of steps: flowing ones settle, others escape
        g = wf.numpy()
        on_surface = g.state == FLOW
        settled = g.take(on_surface)
        self._deposit(settled, settled.s, np.zeros_like(settled.s))
        stats.deposits += len(settled)
        self._escape(g.s[~on_surface])
        stats.retire(wf)
        stats.seconds_total = time.perf_counter() - t0
        return stats

    def _retire(self, wf: Wavefront, keep, stats: PassStats) -> Wavefront:
        """Count the particles outside ``keep`` (``mi.Bool``) as done; return the others."""
        import drjit as dr

        stats.retire(wf.take(dr.compress(~keep)))
        return wf.take(dr.compress(keep))

    def _exchange_pending(self, wf: Wavefront, stats: PassStats) -> None:
        """Material transport at the contacts the kernel left pending (F17 4.2.2), in place.

        Deposit ``c_i s_i`` (everything when settling: those are DEAD already) and pick up
        ``c_i m_i``; the particles' loads are updated on the device.
        """
        from decaysim.render.backend import mitsuba

        mi = mitsuba()
        import drjit as dr

        index = dr.compress(wf.pending)
        if dr.width(index) == 0:
            return
        t0 = time.perf_counter()
        g = wf.take(index).numpy()
        p = self.params
        settle = (g.state == DEAD)[:, None]
        give = np.where(settle, g.s, g.s * p.deposit_factor)
        take = np.where(settle, 0.0, p.pickup_factor)
        s = g.s + self._deposit(g, give, take) - give
        for c in range(s.shape[1]):
            dr.scatter(wf.s[c], mi.Float64(s[:, c]), index)
        dr.scatter(wf.pending, False, index)
        stats.deposits += len(g)
        stats.seconds_deposit += time.perf_counter() - t0

    def _deposit(self, g: Gammatons, give: np.ndarray, take: np.ndarray) -> np.ndarray:
        """Deposit ``give`` (k, C) [kg] and pick up fractions ``take`` (k, C) at the contacts of ``g``.

        Books the ledger, refreshes the reflectance texture where the atlas changed, and
        returns the picked-up amounts (k, C) [kg].
        """
        if len(g) == 0:
            return np.zeros_like(give)
        x = np.einsum("kc,kcd->kd", g.bary, self.depositor.tri[g.face])
        fp = self.depositor.footprint(x, g.face, g.bary, g.size, g.splat)
        picked = self.depositor.exchange(fp, give, take)
        net = give.sum(0) - picked.sum(0)
        self.ledger.deposited += net
        self.ledger.carried -= net
        if self.params.delta_gain.any():
            texels = np.unique(fp.texel)
            self.tracer.set_reflectance(self._reflectance(texels), texels)
        return picked

    def _reflectance(self, texels: np.ndarray | None = None) -> np.ndarray:
        """(k, 3) Delta = clip(Delta_0 + sum_c gain_c m_c, 0, 1) at ``texels`` (default: all) [1]."""
        texels = slice(None) if texels is None else texels
        delta = self.reflectance[texels]
        if self.params.delta_gain.any():
            delta = delta + (self.params.delta_gain.T @ self.atlas.flat[:, texels]).T
        return np.clip(delta, 0.0, 1.0)

    def _escape(self, carried: np.ndarray) -> None:
        """Book the material (n, C) [kg] of particles that left the scene."""
        self.ledger.escaped += carried.sum(0)
        self.ledger.carried -= carried.sum(0)

    # ---------------------------------------------------------------- second pass
    def apply_rules(self, dt: float) -> None:
        """Integrate the ageing rules over ``dt`` [s] on every chart texel (RK4, clamped at 0)."""
        if not self.params.rules or dt <= 0:
            return
        before = self.atlas.totals()
        covered = self.atlas.texel_face.ravel() >= 0
        m = self.atlas.flat[:, covered]
        h = dt / self.params.rule_substeps

        def rate(x):
            return sum(rule.derivative(x) for rule in self.params.rules)

        for _ in range(self.params.rule_substeps):
            k1 = rate(m)
            k2 = rate(m + 0.5 * h * k1)
            k3 = rate(m + 0.5 * h * k2)
            k4 = rate(m + h * k3)
            m = np.maximum(m + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4), 0.0)
        self.atlas.flat[:, covered] = m
        self.ledger.rules += self.atlas.totals() - before


# ============================================================================================
# whole runs: scenario schedule and the `decaysim weather` entry point

def run_schedule(solver: WeatheringSolver, passes: int, dt: float) -> list[PassStats]:
    """``passes`` rounds of (tracing pass, ageing rules over ``dt`` [s]) (F17 4.2: two passes)."""
    stats = []
    for _ in range(int(passes)):
        stats.append(solver.trace_pass())
        solver.apply_rules(dt)
    return stats


def _load_colour_map(path: str, resolution: int) -> np.ndarray:
    """(R, R, 3) linear RGB of an image file, resampled to the atlas resolution (row 0 = top)."""
    from decaysim.render.backend import mitsuba
    from decaysim.solvers.weathering.deposit import _bilinear

    mi = mitsuba()
    if not os.path.exists(path):
        raise FileNotFoundError(f"texture {path!r} does not exist")
    bitmap = mi.Bitmap(path).convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32, srgb_gamma=False)
    image = np.asarray(bitmap, dtype=np.float64).reshape(bitmap.height(), bitmap.width(), 3)
    t = (np.arange(resolution) + 0.5) / resolution
    u, v = (a.ravel() for a in np.meshgrid(t, t))
    stack = np.moveaxis(image, 2, 0)
    return np.stack([_bilinear(stack, np.full(u.size, c), u, v) for c in range(3)], 1).reshape(
        resolution, resolution, 3)


def weather_mesh(mesh_path, texture_path, config_path, out_dir) -> dict:
    """Weather a user OBJ with UVs: ``decaysim weather --mesh X.obj [--texture Y.png] --config Z.toml``.

    Runs ``[schedule].passes`` (default 4) tracing passes with the ageing rules over
    ``[schedule].dt`` [s] (default 3600) after each, then writes to ``out_dir``: ``atlas.npz`` (channel ->
    density [kg/m^2]), ``weathered_colour.png``, ``normal_map.png``, ``coverage.png`` and a
    small render ``render.png`` with the ``weathered`` BSDF. Returns a summary with the paths.
    """
    from pathlib import Path

    from decaysim.geometry.surface import load_obj

    params = WeatheringParams.from_toml(config_path)
    render = params.render
    base = _choice(render, "base", "render", ("metal", "dielectric"), "dielectric" if texture_path else "metal")
    surface = load_obj(mesh_path)
    solver = WeatheringSolver(surface, params=params)
    stats = run_schedule(solver, params.passes, params.dt)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atlas = solver.atlas
    np.savez_compressed(out / "atlas.npz", **atlas.to_dict())
    colour = None if texture_path is None else _load_colour_map(os.fspath(texture_path), atlas.resolution)
    paths, _ = render_weathered(surface, atlas, render, out, colour, base)
    return {"atlas": str(out / "atlas.npz"), **paths, "passes": params.passes, "segments": int(sum(s.segments for s in stats)),
            "deposits": int(sum(s.deposits for s in stats)),
            "totals": dict(zip(atlas.channels, atlas.totals().tolist()))}


def render_weathered(surface: SurfaceMesh, atlas: MaterialAtlas, render: dict, out, colour=None,
                     base: str = "metal") -> tuple[dict, np.ndarray]:
    """Write the weathered colour/normal/coverage maps and a small render of ``surface`` to ``out``.

    Returns (paths by name, the rendered (H, W, 3) linear image).
    """
    from decaysim.mitsuba_plugins.weathered_bsdf import weathered_bsdf, weathering_maps
    from decaysim.render.backend import mitsuba
    from decaysim.render.scene import (
        framing_camera,
        load_scene,
        studio_lights,
        surface_mesh,
        write_image,
    )

    mi = mitsuba()
    maps = weathering_maps(atlas, render, colour)
    paths = {}
    for name, image in (("weathered_colour", maps["albedo"]), ("normal_map", 0.5 * maps["normal"] + 0.5),
                        ("coverage", np.repeat(maps["coverage"][..., None], 3, axis=2))):
        paths[name] = str(write_image(mi.TensorXf(np.ascontiguousarray(image, dtype=np.float32)),
                                      os.path.join(out, f"{name}.png")))
    lo, hi = surface.vertices.min(0), surface.vertices.max(0)
    size = (int(render.get("width", 160)), int(render.get("height_px", 160)))
    bsdf = weathered_bsdf(maps, base, colour, float(render.get("roughness", 0.3)))
    shape = surface_mesh(surface, bsdf, name="surface")
    scene = load_scene({"type": "scene", "integrator": {"type": "path", "max_depth": 4},
                        "sensor": framing_camera(lo, hi, size, int(render.get("spp", 16))),
                        **studio_lights(lo, hi), "surface": shape})
    image = mi.render(scene)
    paths["render"] = str(write_image(image, os.path.join(out, "render.png")))
    return paths, np.asarray(image)

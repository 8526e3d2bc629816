"""Weathering parameters: the sources, ageing rules and tracing settings, read from TOML tables.

The tables (a ``weathering`` phase's ``params``, or the ``decaysim weather`` config) are checked
by the project's validator (:mod:`decaysim.core.config`): the atlas channels first, then every
other table against a schema that names them (channel maps, rule products), so each error names
the key path, the value and the allowed range. The few checks across keys (motion sums, quad
edges, splat files, the flow offset) follow with the same wording.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import NoReturn

import numpy as np

from decaysim.core.config import REQUIRED, ConfigError, FreeTable, Option, TableList, validate
from decaysim.solvers.weathering.deposit import BUILTIN_SPLATS, DEPOSIT_MODES

SOURCE_KINDS = ("point", "sphere", "disk", "quad", "environment")
VELOCITY_MODES = ("random", "fixed", "normal")
RENDER_KEYS = (
    "base",
    "base_channel",
    "base_amount",
    "colours",
    "wet_channel",
    "wet_density",
    "height",
    "width",
    "height_px",
    "spp",
    "roughness",
)
VECTOR = dict(kind=list, length=3, low=-1e6, high=1e6)

CHANNELS = Option(list, REQUIRED, item=str, doc="distinct names of the atlas channels")
RESOLUTION = Option(int, 512, low=16, high=8192, doc="atlas size [texels]")


def _fail(path: str, value, reason: str, allowed: str) -> NoReturn:
    """ConfigError for a check across keys, worded as :meth:`Option.check`'s."""
    raise ConfigError(f"{path} = {value!r}: {reason}; allowed: {allowed}")


def _channel_table(channels, low: float, high: float, doc: str) -> dict:
    """Schema of a table channel -> number in [low, high]; channels not named are 0."""
    return {c: Option(float, 0.0, low=low, high=high, doc=doc) for c in channels}


def _by_channel(table: dict, channels) -> np.ndarray:
    """The values of a validated channel table in channel order, shape (C,) (or (C, 3))."""
    return np.array([table[c] for c in channels], dtype=np.float64)


def config_schema(channels: tuple[str, ...]) -> dict:
    """The schema of a weathering config over the atlas ``channels``."""
    names = Option(list, [], item=str, choices=channels, doc="atlas channels")
    return {
        "atlas": {
            "channels": CHANNELS,
            "resolution": RESOLUTION,
            "initial": _channel_table(channels, 0.0, 1e6, "initial density [kg/m^2]"),
        },
        "transport": {
            "deposit": _channel_table(channels, 0.0, 1.0, "share of the load deposited [1]"),
            "pickup": _channel_table(channels, 0.0, 1.0, "share of the surface picked up [1]"),
        },
        "surface": {
            "delta": Option(
                list,
                [0.0, 0.4, 0.005],
                length=3,
                low=0.0,
                high=1.0,
                doc="reflectance Delta_s, Delta_p, Delta_f [1]",
            ),
            "gain": {
                c: Option(
                    default=[0.0, 0.0, 0.0], doc="change of Delta per density [m^2/kg]", **VECTOR
                )
                for c in channels
            },
        },
        "tracing": {
            "segment_length": Option(float, 0.005, low=0, high=10, low_open=True, doc="h [m]"),
            "flow_offset": Option(
                float,
                None,
                low=0,
                high=10,
                low_open=True,
                doc="eps [m], at most segment_length; default h / 10",
            ),
            "max_steps": Option(int, 400, low=1, high=100000, doc="segments per particle"),
            "restitution": Option(float, 0.5, low=0, high=1, doc="normal speed kept [1]"),
            "deposit": Option(str, "square", choices=DEPOSIT_MODES),
            "rule_substeps": Option(int, 8, low=1, high=10000, doc="RK4 steps per dt"),
            "seed": Option(int, 0, low=0, high=2**63 - 1),
        },
        "source": TableList(
            {
                "type": Option(str, REQUIRED, choices=SOURCE_KINDS),
                "count": Option(int, REQUIRED, low=1, high=10**8, doc="gamma-tons per pass"),
                "position": Option(
                    default=[0.0, 0.0, 0.0], doc="point or shape centre [m]", **VECTOR
                ),
                "radius": Option(float, 0.1, low=0, high=1e3, doc="sphere or disk radius [m]"),
                "normal": Option(default=[0.0, 0.0, -1.0], doc="disk normal", **VECTOR),
                "edge_u": Option(default=[1.0, 0.0, 0.0], doc="quad edge [m]", **VECTOR),
                "edge_v": Option(default=[0.0, 1.0, 0.0], doc="quad edge [m]", **VECTOR),
                "velocity": Option(
                    str,
                    None,
                    choices=VELOCITY_MODES,
                    doc="default: fixed with a direction, else random",
                ),
                "direction": Option(
                    default=None, doc="direction of fixed velocities, default -z", **VECTOR
                ),
                "speed": Option(float, 1.0, low=0, high=1e3, doc="initial speed [m/s]"),
                "motion": Option(
                    list,
                    [0.0, 0.2, 0.8],
                    length=3,
                    low=0,
                    high=1,
                    doc="k_s, k_p, k_f with a sum <= 1",
                ),
                "carry": _channel_table(channels, 0.0, 1e3, "load per gamma-ton [kg]"),
                "size": Option(
                    list,
                    [0.01, 0.01],
                    length=2,
                    low=1e-6,
                    high=10,
                    broadcast=True,
                    doc="depositing square edge, uniform in [lo, hi] [m]",
                ),
                "splat": Option(str, "round", doc="splat name or greyscale image path"),
            },
            min_items=1,
        ),
        "rule": TableList(
            {
                "product": Option(str, REQUIRED, choices=channels),
                "rate": Option(
                    float,
                    REQUIRED,
                    low=-1e6,
                    high=1e6,
                    doc="[1/s] with requires, [kg/m^2/s] without",
                ),
                "requires": names,
                "consume": names,
                "capacity": Option(
                    float,
                    None,
                    low=0,
                    high=1e6,
                    low_open=True,
                    doc="logistic limit of the product [kg/m^2]",
                ),
            }
        ),
        "schedule": {
            "passes": Option(int, 4, low=1, high=100000, doc="tracing passes"),
            "dt": Option(float, 3600.0, low=0, high=1e10, doc="ageing after each pass [s]"),
        },
        "render": FreeTable(keys=RENDER_KEYS, doc="weathered maps and render (decaysim weather)"),
    }


@dataclass
class SourceParams:
    """A gamma-ton source (F17 4.2.1).

    Attributes:
        kind: "point" | "sphere" | "disk" | "quad" | "environment".
        count: gamma-tons emitted per pass.
        position: point or shape centre [m], shape (3,).
        radius: sphere/disk radius [m].
        normal: disk normal [1], shape (3,), unit.
        edge_u, edge_v: quad edge vectors [m], shape (3,).
        velocity: "random" | "fixed" | "normal" (along the shape normal; inward for environment).
        direction: direction of "fixed" velocities [1], shape (3,), unit.
        speed: initial speed [m/s].
        motion: k_s, k_p, k_f [1], shape (3,), with sum <= 1.
        carry: material carried per gamma-ton [kg], shape (C,).
        size: depositing square edge length, uniform in [lo, hi] [m], shape (2,).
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

    @classmethod
    def from_table(cls, t: dict, path: str, channels) -> SourceParams:
        """A source from its validated ``[[source]]`` table ``t`` at key path ``path``."""
        kind = t["type"]
        velocity = t["velocity"] or ("fixed" if t["direction"] is not None else "random")
        if velocity == "normal" and kind == "point":
            _fail(
                f"{path}.velocity",
                velocity,
                "needs an area or environment source",
                "'random' or 'fixed' for a point source",
            )
        direction = np.asarray([0.0, 0.0, -1.0] if t["direction"] is None else t["direction"])
        normal = np.asarray(t["normal"])
        for name, vec in (("direction", direction), ("normal", normal)):
            if np.linalg.norm(vec) == 0:
                _fail(f"{path}.{name}", vec.tolist(), "zero vector", "a non-zero vector")
        motion = np.asarray(t["motion"])
        if motion.sum() > 1 + 1e-12:
            _fail(
                f"{path}.motion",
                t["motion"],
                f"k_s + k_p + k_f = {motion.sum():g} must be <= 1",
                "3 probabilities in [0, 1] with a sum <= 1",
            )
        size = np.asarray(t["size"])
        if size[0] > size[1]:
            _fail(f"{path}.size", t["size"], "lower bound above upper bound", "[lo, hi], lo <= hi")
        splat = t["splat"]
        if splat not in BUILTIN_SPLATS and not os.path.exists(splat):
            _fail(
                f"{path}.splat",
                splat,
                "no such splat or image file",
                ", ".join(repr(s) for s in BUILTIN_SPLATS) + " or an image path",
            )
        edge_u, edge_v = np.asarray(t["edge_u"]), np.asarray(t["edge_v"])
        if kind == "quad" and np.linalg.norm(np.cross(edge_u, edge_v)) == 0:
            _fail(
                f"{path}.edge_v",
                t["edge_v"],
                "parallel to edge_u",
                "an edge not parallel to edge_u",
            )
        return cls(
            kind,
            t["count"],
            np.asarray(t["position"]),
            t["radius"],
            normal / np.linalg.norm(normal),
            edge_u,
            edge_v,
            velocity,
            direction / np.linalg.norm(direction),
            t["speed"],
            motion,
            _by_channel(t["carry"], channels),
            size,
            splat,
        )


@dataclass
class AgeingRule:
    """``dm_product/dt = rate * min(m_requires...) * (1 - m_product / capacity)`` [kg/m^2/s].

    With no ``requires`` the factor is 1 (eq. 4.5 with a negative rate: constant removal; eq.
    4.18 evaporation). With two requirements it is eq. 4.6 / 4.16; ``consume`` channels lose the
    same amount (eq. 4.17). ``capacity`` [kg/m^2] (optional) limits growth logistically (moss).
    ``rate`` is [1/s] with requirements, [kg/m^2/s] without. Channels are atlas indices.
    """

    product: int
    rate: float
    requires: tuple[int, ...] = ()
    consume: tuple[int, ...] = ()
    capacity: float | None = None

    @classmethod
    def from_table(cls, t: dict, channels) -> AgeingRule:
        """A rule from its validated ``[[rule]]`` table ``t``."""
        return cls(
            channels.index(t["product"]),
            t["rate"],
            tuple(channels.index(c) for c in t["requires"]),
            tuple(channels.index(c) for c in t["consume"]),
            t["capacity"],
        )

    def derivative(self, m: np.ndarray) -> np.ndarray:
        """The rule's term in dm/dt [kg/m^2/s], shape (C, n), for densities ``m`` [kg/m^2],
        shape (C, n)."""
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
    """Everything the weathering solver needs (:meth:`from_dict` reads the config tables).

    Attributes:
        channels: atlas channel names (C of them).
        resolution: atlas size [texels].
        initial: initial surface density [kg/m^2], shape (C,).
        deposit_factor: share c_i of the carried material deposited per contact [1], shape (C,).
        pickup_factor: share c_i of the surface material picked up per contact [1], shape (C,).
        delta: surface reflectance (Delta_s, Delta_p, Delta_f) [1], shape (3,).
        delta_gain: change of Delta per density [m^2/kg], shape (C, 3).
        sources: the gamma-ton sources.
        rules: the ageing rules.
        segment_length: segment length ``h`` [m].
        flow_offset: flow ray offset ``eps`` [m].
        max_steps: segments per particle and pass.
        restitution: normal speed kept by a bounce [1].
        deposit_mode: "square" (depositing squares) or "texel" (one-texel baseline).
        rule_substeps: RK4 steps of the ageing rules per ``dt``.
        seed: random seed.
        render: the raw ``[render]`` table (read by the weathering maps).
        passes: tracing passes of a schedule.
        dt: ageing time after each pass of a schedule [s].
    """

    channels: tuple[str, ...]
    resolution: int = 512
    initial: np.ndarray | None = None
    deposit_factor: np.ndarray | None = None
    pickup_factor: np.ndarray | None = None
    delta: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.4, 0.005]))
    delta_gain: np.ndarray | None = None
    sources: list[SourceParams] = field(default_factory=list)
    rules: list[AgeingRule] = field(default_factory=list)
    segment_length: float = 0.005
    flow_offset: float = 0.0005
    max_steps: int = 400
    restitution: float = 0.5
    deposit_mode: str = "square"
    rule_substeps: int = 8
    seed: int = 0
    render: dict = field(default_factory=dict)
    passes: int = 4
    dt: float = 3600.0

    def __post_init__(self):
        C = len(self.channels)
        for name in ("initial", "deposit_factor", "pickup_factor"):
            if getattr(self, name) is None:
                setattr(self, name, np.zeros(C))
        if self.delta_gain is None:
            self.delta_gain = np.zeros((C, 3))

    @classmethod
    def from_dict(cls, data: dict) -> WeatheringParams:
        """Validate the config tables ``data`` (:func:`config_schema`); ConfigError names the
        key path, the value and the allowed range."""
        atlas = validate(
            data.get("atlas", {}),
            {"channels": CHANNELS, "resolution": RESOLUTION, "initial": FreeTable()},
            "atlas",
        )
        channels = tuple(atlas["channels"])
        if not channels or len(set(channels)) != len(channels) or not all(channels):
            _fail(
                "atlas.channels",
                list(channels),
                "not distinct non-empty names",
                "a non-empty list of distinct names",
            )
        c = validate(data, config_schema(channels))
        tracing, schedule = c["tracing"], c["schedule"]
        h = tracing["segment_length"]
        flow_offset = h / 10 if tracing["flow_offset"] is None else tracing["flow_offset"]
        if flow_offset > h:
            _fail(
                "tracing.flow_offset",
                flow_offset,
                "above tracing.segment_length",
                f"float in (0, {h}]",
            )
        return cls(
            channels=channels,
            resolution=c["atlas"]["resolution"],
            initial=_by_channel(c["atlas"]["initial"], channels),
            deposit_factor=_by_channel(c["transport"]["deposit"], channels),
            pickup_factor=_by_channel(c["transport"]["pickup"], channels),
            delta=np.asarray(c["surface"]["delta"]),
            delta_gain=_by_channel(c["surface"]["gain"], channels),
            sources=[
                SourceParams.from_table(s, f"source[{i}]", channels)
                for i, s in enumerate(c["source"])
            ],
            rules=[AgeingRule.from_table(r, channels) for r in c["rule"]],
            segment_length=h,
            flow_offset=flow_offset,
            max_steps=tracing["max_steps"],
            restitution=tracing["restitution"],
            deposit_mode=tracing["deposit"],
            rule_substeps=tracing["rule_substeps"],
            seed=tracing["seed"],
            render=c["render"],
            passes=schedule["passes"],
            dt=schedule["dt"],
        )

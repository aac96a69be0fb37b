"""Field conditions: how the world looks at one time, as data (`format: homing-conditions`).

    conditions = load_conditions("field")          # a preset, or a .json / .toml file
    renderer = Renderer(world, lens, conditions=conditions)

A conditions document changes the world's light (sun, sky, exposure), moves the crowns in the
wind, and degrades the raw frame as a camera would (noise, JPEG, vignetting, motion blur, a
lens decentred from its calibration). It does not change the world's geometry: one world file
and several conditions give the same forest at several times. Presets: `clear` (exactly the
world as it is), `overcast`, `evening` and `field` (docs/world.md, "Conditions").

Seeded: noise and wind are functions of `seed` and the frame's index or time, never of a
global random state, so the same world + seed + conditions give the same frame.
"""

from __future__ import annotations

import argparse
import json
import math
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Final

from homing.sitl.world import Sky, WorldError

FORMAT: Final = "homing-conditions"
FORMAT_VERSION: Final = 1
SKY_KINDS: Final = ("clear", "hazy", "overcast")
DECENTRE_REFERENCE_PX: Final = 1080  # sensor.decentre_px is given for a frame this wide


class ConditionsError(WorldError):
    """A conditions file or preset is wrong; the message names the file and the field."""

    def __init__(self, message: str, detail: str = "") -> None:
        super().__init__(message)
        self.detail = detail or message


@dataclass(frozen=True)
class SunSpec:
    """The sun. None keeps the world's value; the offset turns the azimuth (clockwise)."""

    azimuth_deg: float | None = None
    elevation_deg: float | None = None
    azimuth_offset_deg: float = 0.0


@dataclass(frozen=True)
class SkySpec:
    """clear (today's sky), hazy (a dim, wide sun, soft shadows, thick air) or overcast (no
    sun disc, diffuse light only, no shadows); cloud_cover None keeps the world's."""

    kind: str = "clear"
    cloud_cover: float | None = None


@dataclass(frozen=True)
class ExposureSpec:
    """gain multiplies the world's exposure; auto_gain scales each raw frame so that the
    mirror's mean gray level is target_gray (the gain kept within 1/max_gain..max_gain)."""

    gain: float = 1.0
    auto_gain: bool = False
    target_gray: float = 60.0
    max_gain: float = 4.0


@dataclass(frozen=True)
class WindSpec:
    """Crowns and bushes sway by up to sway_m (trunks stay), along the wind's direction
    (NED degrees the wind blows towards), in gusts travelling with the wind."""

    sway_m: float = 0.0
    towards_deg: float = 90.0
    period_s: float = 2.5
    gust_wavelength_m: float = 30.0


@dataclass(frozen=True)
class SensorSpec:
    """What the camera adds to the raw frame. noise_sigma: gray levels (std); jpeg_quality:
    0 = none, else one JPEG round trip at that quality; vignetting: light lost at the rim;
    shutter_s: exposure time for motion blur from the vehicle's yaw rate (0 = none);
    decentre_px: the lens's true centre minus its calibrated one (x right, y down) in pixels of
    a 1080 px frame (scaled with the frame's width)."""

    noise_sigma: float = 0.0
    jpeg_quality: int = 0
    vignetting: float = 0.0
    shutter_s: float = 0.0
    decentre_px: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class Lighting:
    """What a sky kind does to the light (the renderer's parameters; clear = today's)."""

    direct: float = 1.0         # weight of direct sunlight (and of cast shadows)
    ambient: float = 1.0        # gain on the sky's diffuse light
    sun_glow: float = 1.0       # strength of the sun's disc and glow in the sky
    sky_gray: float = 0.0       # how far the sky's colour goes to gray
    haze_m: float = 900.0       # aerial perspective distance
    shadow_blur_m: float = 0.7  # blur of baked ground shadows


LIGHTING: Final = {
    "clear": Lighting(),
    "hazy": Lighting(direct=0.5, ambient=1.45, sun_glow=0.45, sky_gray=0.45, haze_m=380.0,
                     shadow_blur_m=2.0),
    "overcast": Lighting(direct=0.0, ambient=2.1, sun_glow=0.0, sky_gray=0.85, haze_m=520.0,
                         shadow_blur_m=3.0),
}


@dataclass(frozen=True)
class Conditions:
    name: str = "clear"
    seed: int = 0
    sun: SunSpec = field(default_factory=SunSpec)
    sky: SkySpec = field(default_factory=SkySpec)
    exposure: ExposureSpec = field(default_factory=ExposureSpec)
    wind: WindSpec = field(default_factory=WindSpec)
    sensor: SensorSpec = field(default_factory=SensorSpec)

    def __post_init__(self) -> None:
        validate(self, f"conditions {self.name!r}")

    @property
    def lighting(self) -> Lighting:
        return LIGHTING[self.sky.kind]

    @property
    def has_sensor_effects(self) -> bool:
        s = self.sensor
        return (s.noise_sigma > 0 or s.jpeg_quality > 0 or s.vignetting > 0
                or self.exposure.auto_gain)

    def sky_for(self, sky: Sky) -> Sky:
        """The world's sky under these conditions (the cloud seed stays the world's)."""
        az = sky.sun_azimuth_deg if self.sun.azimuth_deg is None else self.sun.azimuth_deg
        el = sky.sun_elevation_deg if self.sun.elevation_deg is None else self.sun.elevation_deg
        cover = sky.cloud_cover if self.sky.cloud_cover is None else self.sky.cloud_cover
        if self.sky.kind == "overcast" and self.sky.cloud_cover is None:
            cover = 1.0
        az = (az + self.sun.azimuth_offset_deg) % 360.0 if self.sun.azimuth_offset_deg else az
        if (az, el, cover, self.exposure.gain) == (sky.sun_azimuth_deg, sky.sun_elevation_deg,
                                                   sky.cloud_cover, 1.0):
            return sky
        return replace(sky, sun_azimuth_deg=az, sun_elevation_deg=el, cloud_cover=cover,
                       exposure=sky.exposure * self.exposure.gain)

    def decentre_for(self, width_px: int) -> tuple[float, float]:
        dx, dy = self.sensor.decentre_px
        k = width_px / DECENTRE_REFERENCE_PX
        return dx * k, dy * k

    def to_dict(self) -> dict[str, Any]:
        doc = {"format": FORMAT, "version": FORMAT_VERSION, **asdict(self)}
        doc["sensor"]["decentre_px"] = list(self.sensor.decentre_px)
        return doc

    def to_json(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1) + "\n", encoding="utf-8")


# --- presets (as documents, read by the same parser as a file) -------------------------------

PRESETS: Final[dict[str, dict[str, Any]]] = {
    "clear": {},
    "overcast": {"sky": {"kind": "overcast"}},
    "evening": {"sun": {"azimuth_offset_deg": 45.0, "elevation_deg": 10.0}},
    "field": {
        "seed": 17,
        "sun": {"azimuth_offset_deg": 30.0},
        "exposure": {"auto_gain": True},
        "wind": {"sway_m": 0.05, "towards_deg": 60.0, "period_s": 2.5},
        "sensor": {"noise_sigma": 3.0, "jpeg_quality": 80, "vignetting": 0.25,
                   "shutter_s": 0.008, "decentre_px": [3.0, -2.0]},
    },
}


def load_conditions(name_or_path: str | Path) -> Conditions:
    """A preset by name, or a conditions file (.json, or .toml with the same keys)."""
    text = str(name_or_path)
    if text in PRESETS:
        return conditions_from_dict({"format": FORMAT, "version": FORMAT_VERSION,
                                     "name": text, **PRESETS[text]}, f"preset {text!r}")
    path = Path(text)
    if not path.suffix:
        raise ConditionsError(f"conditions {text!r}: not a preset ({', '.join(PRESETS)}) "
                              "nor a .json/.toml file")
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConditionsError(f"{path}: no such conditions file (presets: "
                              f"{', '.join(PRESETS)})") from None
    except OSError as e:
        raise ConditionsError(f"{path}: cannot read conditions file ({e})") from None
    try:
        doc = (tomllib.loads(raw.decode("utf-8")) if path.suffix.lower() == ".toml"
               else json.loads(raw))
    except (UnicodeDecodeError, json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
        raise ConditionsError(f"{path}: not valid {path.suffix[1:].upper()} ({e})") from None
    if isinstance(doc, dict):
        doc.setdefault("name", path.stem)
    return conditions_from_dict(doc, str(path))


def conditions_from_dict(doc: Any, where: str = "conditions") -> Conditions:
    if not isinstance(doc, dict):
        raise ConditionsError(f"{where}: expected an object, got {type(doc).__name__}")
    if doc.get("format") != FORMAT:
        raise ConditionsError(f"{where}: 'format' must be {FORMAT!r}, got "
                              f"{doc.get('format')!r}")
    if doc.get("version") != FORMAT_VERSION:
        raise ConditionsError(f"{where}: 'version' {doc.get('version')!r} is not supported "
                              f"(this homing reads {FORMAT_VERSION})")
    body = {k: v for k, v in doc.items() if k not in ("format", "version")}
    return _section(Conditions, body, where)


_SECTIONS: Final = {"sun": SunSpec, "sky": SkySpec, "exposure": ExposureSpec,
                    "wind": WindSpec, "sensor": SensorSpec}


def _section(cls: type, doc: Any, where: str, prefix: str = "") -> Any:
    """cls from doc; messages read `file: 'sensor.noise_sigma' must be ...`."""
    if not isinstance(doc, dict):
        name = f"'{prefix[:-1]}'" if prefix else "the document"
        raise ConditionsError(f"{where}: {name} must be a table/object, got "
                              f"{type(doc).__name__}")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(doc) - set(known))
    if unknown:
        raise ConditionsError(f"{where}: unknown key(s) {', '.join(prefix + u for u in unknown)}"
                              f" (known: {', '.join(prefix + k for k in known)})")
    values = {}
    for name, value in doc.items():
        if cls is Conditions and name in _SECTIONS:
            values[name] = _section(_SECTIONS[name], value, where, f"{name}.")
        else:
            values[name] = _typed(value, str(known[name].type), f"{where}: '{prefix}{name}'")
    try:
        return cls(**values)
    except ConditionsError as e:
        raise ConditionsError(f"{where}: {e.detail}", e.detail) from None


def _number(value: Any, at: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConditionsError(f"{at} must be a finite number, got {value!r}")
    return float(value)


def _typed(value: Any, kind: str, at: str) -> Any:
    if kind == "float":
        return _number(value, at)
    if kind == "float | None":
        return None if value is None else _number(value, at)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConditionsError(f"{at} must be an integer, got {value!r}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConditionsError(f"{at} must be true or false, got {value!r}")
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise ConditionsError(f"{at} must be a string, got {value!r}")
        return value
    if kind == "tuple[float, float]":
        if not (isinstance(value, list | tuple) and len(value) == 2):
            raise ConditionsError(f"{at} must be [x, y], got {value!r}")
        return (_number(value[0], at), _number(value[1], at))
    raise AssertionError(f"no reader for {kind}")  # pragma: no cover - a programming error


def validate(c: Conditions, where: str) -> None:
    """Ranges; each message names the field."""
    s = c.sensor
    checks = [
        (c.sun.elevation_deg is None or -10.0 <= c.sun.elevation_deg <= 90.0,
         "sun.elevation_deg", "in [-10, 90]", c.sun.elevation_deg),
        (c.sky.kind in SKY_KINDS, "sky.kind", f"one of {', '.join(SKY_KINDS)}", c.sky.kind),
        (c.sky.cloud_cover is None or 0.0 <= c.sky.cloud_cover <= 1.0, "sky.cloud_cover",
         "in [0, 1]", c.sky.cloud_cover),
        (c.exposure.gain > 0, "exposure.gain", "positive", c.exposure.gain),
        (0 < c.exposure.target_gray < 255, "exposure.target_gray", "in (0, 255)",
         c.exposure.target_gray),
        (c.exposure.max_gain >= 1, "exposure.max_gain", ">= 1", c.exposure.max_gain),
        (0 <= c.wind.sway_m <= 1.0, "wind.sway_m", "in [0, 1] m", c.wind.sway_m),
        (c.wind.period_s > 0, "wind.period_s", "positive", c.wind.period_s),
        (c.wind.gust_wavelength_m > 0, "wind.gust_wavelength_m", "positive",
         c.wind.gust_wavelength_m),
        (s.noise_sigma >= 0, "sensor.noise_sigma", ">= 0", s.noise_sigma),
        (s.jpeg_quality == 0 or 1 <= s.jpeg_quality <= 100, "sensor.jpeg_quality",
         "0 (off) or 1..100", s.jpeg_quality),
        (0 <= s.vignetting < 1, "sensor.vignetting", "in [0, 1)", s.vignetting),
        (0 <= s.shutter_s <= 0.1, "sensor.shutter_s", "in [0, 0.1] s", s.shutter_s),
        (all(abs(v) <= 20 for v in s.decentre_px), "sensor.decentre_px",
         "within 20 px on each axis", s.decentre_px),
    ]
    for ok, name, want, got in checks:
        if not ok:
            detail = f"'{name}' must be {want}, got {got!r}"
            raise ConditionsError(f"{where}: {detail}", detail)


# --- command lines ---------------------------------------------------------------------------

CONDITIONS_HELP: Final = (f"field conditions: a preset ({', '.join(PRESETS)}) or a conditions "
                          "file (.json/.toml; docs/world.md); default clear")


def add_conditions_argument(parser: Any, flag: str = "--conditions",
                            help: str = CONDITIONS_HELP) -> None:
    """The `--conditions NAME|FILE` option of every rendering command (argparse parser or
    group); the value is checked when parsed and kept as a spec for child processes."""
    parser.add_argument(flag, type=conditions_spec, default="clear", metavar="NAME|FILE",
                        help=help)


def conditions_spec(text: str) -> str:
    """A preset name, or a file's absolute path (a child process in another folder finds it);
    a file that does not load is an argparse error with the parser's message."""
    if text in PRESETS:
        return text
    try:
        load_conditions(text)
    except ConditionsError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return str(Path(text).resolve())

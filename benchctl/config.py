"""Bench configuration: the YAML schema, loading with one-line errors, and the geometry hash.

A bench config names the optics preset, the telescope, one driver per device (``slm``,
``wfs_camera``, ``science_camera``) with that driver's own ``settings:``, the ``simulation:``
section of the simulated twin, and the calibration and loop parameters. ``load_config``
checks all of it, the drivers' settings and the simulation section included, before any
device is opened; ``open_bench`` then builds the unopened devices.

Quantities take units (``diameter_m: 1.5m``, ``rate_hz: 250Hz``; a bare number is in the unit
the key names). Settings keys whose names end in ``_path``, ``_file`` or ``_dir`` are paths:
relative ones are resolved against the config file's folder, and they are left out of the
config hash (a path says where a file lives, not what the bench is). ``data_dir`` is the
exception: it is relative to the working directory, since recordings belong to the run.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any, Literal, get_args

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from benchctl.loop.settings import LoopSettings
from benchctl.optics.units import Length_m, Phase_rad
from drivers import registry
from drivers.bench import ROLES as DEVICE_ROLES  # device key of a bench config → the driver kind it needs
from drivers.bench import build_bench
from drivers.protocols import DriverContext
from drivers.sim.settings import SimulationSettings

PATH_SUFFIXES = ("_path", "_file", "_dir")
DEFAULT_CONFIG = "sim.yaml"


class ConfigError(ValueError):
    """A config that cannot be used; the message is one line naming the file, the key and the fix."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TelescopeConfig(_Strict):
    diameter_m: Length_m = Field(1.5, gt=0, le=50, description="telescope pupil diameter, m (0 < D <= 50 m)")
    wavelength_m: Length_m = Field(
        550e-9,
        ge=300e-9,
        le=3e-6,
        description="WFS wavelength, m (300 nm to 3 um); model phases are rad at this wavelength",
    )
    central_obstruction: float = Field(
        0.0, ge=0, lt=1, description="central obstruction, fraction of the diameter (0 <= x < 1)"
    )


class DeviceConfig(_Strict):
    driver: str = Field(
        pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$",
        description="installed driver name, as `benchctl drivers list` shows it",
    )
    settings: dict[str, Any] = Field(
        default_factory=dict, description="the driver's own settings, checked by the driver"
    )

    @field_validator("settings", mode="before")
    @classmethod
    def _empty_settings(cls, value: object) -> object:
        return {} if value is None else value  # `settings:` with nothing under it


class CalibrationConfig(_Strict):
    modes: int = Field(209, ge=1, le=860, description="Noll modes j = 2 .. modes+1 to calibrate (1 to 860)")
    amplitude_rad: Phase_rad = Field(
        0.1, gt=0, le=math.pi, description="push-pull amplitude, rad rms per mode (0 < a <= pi)"
    )
    averages: int = Field(1, ge=1, le=1000, description="frames averaged per push and per pull (1 to 1000)")
    settle_frames: int = Field(1, ge=0, le=1000, description="frames discarded after each SLM write (0 to 1000)")
    method: Literal["tsvd", "tikhonov"] = Field("tsvd", description="reconstructor inversion: 'tsvd' or 'tikhonov'")
    rcond: float = Field(
        1e-3, gt=0, lt=1, description="tsvd: singular values below rcond * s_max are dropped (0 < rcond < 1)"
    )
    tikhonov_alpha: float = Field(
        1e-2, gt=0, le=1e3, description="tikhonov: regularisation alpha, relative to s_max (0 < alpha <= 1000)"
    )


class RecordingConfig(_Strict):
    images: bool = Field(
        True,
        description="false: record no image topic (WFS, science, SLM, truth), only the "
        "loop's telemetry, estimate and command (a few kB a frame)",
    )
    every_frames: dict[str, int] = Field(
        default_factory=lambda: {"/slm/phase": 10},
        description="topic -> record it every N frames (1: every frame); decimable: the image topics, "
        "/loop/estimate and /loop/command; /loop/telemetry is recorded every frame",
    )
    compression: Literal["zstd", "lz4", "none"] = Field("zstd", description="chunk compression of the recording")

    @model_validator(mode="after")
    def _decimable(self) -> RecordingConfig:
        from sessions.decimation import check_every

        problems = check_every(self.every_frames)
        if problems:
            raise ValueError("; ".join(problems))
        return self

    def plan(self, images: bool | None = None, every: dict[str, int] | None = None):
        """The ``sessions.decimation.RecordPlan`` of this section, with command-line overrides."""
        from sessions.decimation import RecordPlan

        return RecordPlan({**self.every_frames, **(every or {})}, self.images if images is None else images)


class BenchConfig(_Strict):
    name: str = Field(min_length=1, max_length=100, description="bench name, written into calibrations and recordings")
    preset: Literal["compact", "paper"] = Field(
        "compact", description="model geometry: 'compact' (40 px sub-pupils) or 'paper' (68 px)"
    )
    telescope: TelescopeConfig = Field(default_factory=TelescopeConfig)
    slm: DeviceConfig
    wfs_camera: DeviceConfig
    science_camera: DeviceConfig
    simulation: SimulationSettings | None = Field(
        None,
        description="the simulated twin's settings (its preset defaults to the bench's); absent for a real bench",
    )
    calibration: CalibrationConfig = Field(default_factory=CalibrationConfig)
    loop: LoopSettings = Field(default_factory=LoopSettings)
    recording: RecordingConfig = Field(default_factory=RecordingConfig)
    data_dir: str = Field(
        "benchctl-data",
        min_length=1,
        description="folder for calibrations, recordings and plots, relative to the working directory",
    )

    @model_validator(mode="before")
    @classmethod
    def _twin_follows_the_bench_preset(cls, data: object) -> object:
        # The twin's optics follow the bench's model geometry unless the section says otherwise.
        if isinstance(data, dict) and isinstance(data.get("simulation"), dict) and "preset" in data:
            data = {**data, "simulation": {"preset": data["preset"], **data["simulation"]}}
        return data

    def devices(self) -> dict[str, DeviceConfig]:
        """The three devices by role ('slm', 'wfs_camera', 'science_camera')."""
        return {role: getattr(self, role) for role in DEVICE_ROLES}


@dataclass(frozen=True)
class LoadedConfig:
    """A validated config and where it came from.

    ``config`` has each installed driver's settings and the simulation section replaced by
    their validated form (defaults filled in, paths absolute). ``missing_drivers`` maps the
    role of each device whose driver is not installed to the ``file:line`` of its key;
    ``warnings`` holds one line per such device.
    """

    config: BenchConfig
    source: str
    config_dir: Path
    warnings: tuple[str, ...] = ()
    missing_drivers: dict[str, str] = field(default_factory=dict)

    @property
    def hash(self) -> str:
        return config_hash(self.config)


# -- loading ---------------------------------------------------------------------------------


def load_config(path: str | Path | None = None) -> LoadedConfig:
    """Read, validate and resolve a bench config; ``None`` is the packaged ``sim.yaml``.

    Raises ``ConfigError`` (one line: file[:line]: key: problem; fix) for a missing file,
    YAML syntax, unknown or duplicate keys, bad units, out-of-range values, a driver of the
    wrong kind or one that fails to import, bad driver or simulation settings, and a device
    wavelength (an SLM's LUT) other than the telescope's. A device whose driver is not
    installed is a warning here (its settings cannot be checked) and an error in ``open_bench``.
    """
    source, config_dir, text = _read(path)
    nodes = _compose(text, source)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:  # what composing lets through: a value no constructor takes
        raise ConfigError(_yaml_problem(exc, source, "YAML value error", "write a plain value there")) from None
    if data is None:
        raise ConfigError(f"{source}: the file is empty; start from `benchctl config show > {source}`")
    if not isinstance(data, dict):
        raise ConfigError(
            f"{source}:1: the top level must be a mapping of keys (name:, slm:, ...), not a {type(data).__name__}"
        )
    errors = _Errors(source, nodes, data)
    try:
        config = BenchConfig.model_validate(data)
    except ValidationError as exc:
        raise errors.from_validation(exc, BenchConfig) from None

    devices, warnings, missing = {}, [], {}
    for role, device in config.devices().items():
        settings = _resolve_paths(device.settings, config_dir)
        checked = _check_device(role, device.driver, settings, errors)
        if checked is None:
            missing[role] = errors.where((role, "driver"))
            warnings.append(
                f"{missing[role]}: {role}.driver: driver {device.driver!r} is not installed; "
                "its settings are not checked"
            )
        devices[role] = device.model_copy(update={"settings": checked if checked is not None else settings})

    for role, device in devices.items():
        if role not in missing:
            _check_wavelength(role, device.settings, config.telescope.wavelength_m, errors)
    loop = config.loop
    checkpoint = loop.reconstructor.checkpoint
    if checkpoint is not None:
        resolved = _resolve_paths({"checkpoint_file": checkpoint}, config_dir)["checkpoint_file"]
        loop = loop.model_copy(update={"reconstructor": loop.reconstructor.model_copy(update={"checkpoint": resolved})})
    config = config.model_copy(update={**devices, "loop": loop})
    return LoadedConfig(config, source, config_dir, tuple(warnings), missing)


def write_sim_variant(path: Path, overrides: dict[str, object]) -> Path:
    """The packaged ``sim.yaml`` with ``overrides`` (dotted keys, e.g.
    ``{"simulation.modulation_lambda_over_d": 3.0}``) written to ``path``, for benchmarks and
    tests that run the twin in another configuration (``load_config`` checks the result as
    any config: a misspelt key is refused there). Returns ``path``."""
    from importlib.resources import files

    config = yaml.safe_load((files("benchctl") / "configs" / DEFAULT_CONFIG).read_text())
    for dotted, value in overrides.items():
        *parents, key = dotted.split(".")
        section = config
        for name in parents:
            section = section[name]
        section[key] = value
    path.write_text(yaml.safe_dump(config))
    return path


def _packaged_names() -> list[str]:
    from importlib.resources import files

    return sorted(
        p.name.removesuffix(".yaml") for p in (files("benchctl") / "configs").iterdir() if p.name.endswith(".yaml")
    )


def _read(path: str | Path | None) -> tuple[str, Path, str]:
    """(label for messages, folder relative paths resolve against, text)."""
    from importlib.resources import as_file, files

    packaged_name = DEFAULT_CONFIG if path is None else f"{Path(path).stem}.yaml"
    packaged = files("benchctl") / "configs" / packaged_name
    # A bare name ("sim-modulated") that is not a file here means the packaged config.
    if path is None or (
        not Path(path).exists()
        and Path(path).parent == Path(".")
        and Path(path).name in (packaged_name, Path(path).stem)
        and packaged.is_file()
    ):
        with as_file(packaged) as file:
            return f"{packaged_name} (packaged)", file.parent, file.read_text(encoding="utf-8")
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{path}: is a folder; give the bench config's .yaml file")
    if path.exists() and not path.is_file():
        raise ConfigError(f"{path}: is not a regular file (a device or a pipe); give the bench config's .yaml file")
    try:
        if path.stat().st_size > MAX_CONFIG_BYTES:
            raise ConfigError(
                f"{path}: {path.stat().st_size} bytes is too large for a bench config (at most "
                f"{MAX_CONFIG_BYTES}); give the config's .yaml file"
            )
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(
            f"{path}: config file not found; check the path, name a packaged config "
            f"({', '.join(_packaged_names())}), or leave the option out for the default "
            f"{DEFAULT_CONFIG}"
        ) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(
            f"{path}: cannot read the config file ({exc}); check it is a readable UTF-8 YAML file"
        ) from None
    return str(path), path.resolve().parent, text


# The YAML a config may use: plain scalars, mappings, sequences, merge keys (``<<: *base``).
# Anything else (``!!python/object``, ``!!set``, a custom ``!tag``) is refused by name before
# a constructor sees it.
_YAML_TAGS = frozenset(
    f"tag:yaml.org,2002:{name}" for name in ("str", "int", "float", "bool", "null", "map", "seq", "merge", "timestamp")
)
# Nodes a config may expand to, aliases counted as the copies they stand for: the packaged
# configs have ~200; an alias bomb (each level aliasing the one above twice) has 2^depth.
MAX_YAML_NODES = 100_000
MAX_CONFIG_BYTES = 1 << 20


def _compose(text: str, source: str) -> yaml.Node | None:
    """The YAML node tree (for line numbers); syntax errors, duplicate keys, foreign tags,
    complex keys, recursive aliases and alias bombs raise ConfigError."""
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as exc:
        raise ConfigError(
            _yaml_problem(exc, source, "YAML syntax error", "fix the indentation or quoting there")
        ) from None
    except RecursionError:
        raise ConfigError(f"{source}: YAML nested too deeply; a config is a few levels of keys") from None
    if root is not None:
        _check_nodes(root, source)
        _reject_duplicate_keys(root, source, ())
    return root


def _yaml_problem(exc: yaml.YAMLError, source: str, what: str, fix: str) -> str:
    mark = getattr(exc, "problem_mark", None)
    where = f"{source}:{mark.line + 1}" if mark is not None else source
    problem = " ".join(str(getattr(exc, "problem", None) or exc).split())
    return f"{where}: {what}: {problem}; {fix}"


def _check_nodes(root: yaml.Node, source: str) -> None:
    """Walk each node once (an alias is the same node object as its anchor): foreign tags,
    non-scalar keys and cycles are refused, and the size the tree expands to is bounded."""
    sizes: dict[int, int] = {}
    on_path: set[int] = set()

    def line(node: yaml.Node) -> str:
        return f"{source}:{node.start_mark.line + 1}"

    def size(node: yaml.Node) -> int:
        known = sizes.get(id(node))
        if known is not None:
            return known
        if id(node) in on_path:
            raise ConfigError(
                f"{line(node)}: a YAML alias refers to a node that contains it (a recursive alias); write the value out"
            )
        if node.tag not in _YAML_TAGS:
            raise ConfigError(
                f"{line(node)}: YAML tag {node.tag!r} is not allowed in a bench config; remove it "
                "(plain values, mappings and lists only)"
            )
        total = 1
        if isinstance(node, (yaml.MappingNode, yaml.SequenceNode)):
            on_path.add(id(node))
            children = node.value if isinstance(node, yaml.SequenceNode) else [n for kv in node.value for n in kv]
            if isinstance(node, yaml.MappingNode):
                for key, _ in node.value:
                    if not isinstance(key, yaml.ScalarNode):
                        raise ConfigError(
                            f"{line(key)}: a mapping key must be a plain name, not a "
                            f"{'list' if isinstance(key, yaml.SequenceNode) else 'mapping'}; "
                            "write the key as text"
                        )
            for child in children:
                total += size(child)
                if total > MAX_YAML_NODES:
                    raise ConfigError(
                        f"{line(node)}: the YAML expands to more than {MAX_YAML_NODES} values through "
                        "its aliases; a bench config has a few hundred, remove the aliases"
                    )
            on_path.discard(id(node))
        sizes[id(node)] = total
        return total

    try:
        size(root)
    except RecursionError:
        raise ConfigError(f"{source}: YAML nested too deeply; a config is a few levels of keys") from None


def _reject_duplicate_keys(node: yaml.Node | None, source: str, loc: tuple, seen_nodes: set | None = None) -> None:
    # PyYAML keeps the last of two equal keys silently; in a config that hides a typo or a merge slip.
    # Each node is visited once: an alias is the node it names, and walking it again as a copy
    # would take exponential time on an alias bomb.
    seen_nodes = set() if seen_nodes is None else seen_nodes
    if id(node) in seen_nodes:
        return
    seen_nodes.add(id(node))
    if isinstance(node, yaml.MappingNode):
        seen = set()
        for key, value in node.value:
            if key.value in seen:
                dotted = ".".join(map(str, (*loc, key.value)))
                raise ConfigError(f"{source}:{key.start_mark.line + 1}: {dotted}: duplicate key; keep one of them")
            seen.add(key.value)
            _reject_duplicate_keys(value, source, (*loc, key.value), seen_nodes)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _reject_duplicate_keys(item, source, (*loc, i), seen_nodes)


def missing_files(loaded: LoadedConfig) -> list[str]:
    """One line per device setting naming a file or folder (``*_file``, ``*_path``, ``*_dir``)
    that does not exist (paths are resolved against the config's folder by now)."""
    problems = []

    def walk(settings: dict, loc: tuple) -> None:
        for key, value in settings.items():
            if isinstance(value, dict):
                walk(value, (*loc, key))
            elif isinstance(value, str) and value and _is_path_key(key) and not Path(value).exists():
                problems.append(f"{loaded.source}: {'.'.join((*loc, key))}: {value} does not exist; fix the path")

    for role, device in loaded.config.devices().items():
        walk(device.settings, (role, "settings"))
    return problems


def _is_path_key(key: str) -> bool:
    return key.endswith(PATH_SUFFIXES)


def _resolve_paths(settings: dict, config_dir: Path) -> dict:
    """Settings with relative ``*_path``/``*_file``/``*_dir`` values joined to ``config_dir``."""
    resolved = {}
    for key, value in settings.items():
        if isinstance(value, dict):
            value = _resolve_paths(value, config_dir)
        elif isinstance(value, str) and _is_path_key(key) and value:
            # A Windows path (C:\...) is absolute where it is used, even when read on Linux.
            expanded = Path(value).expanduser()
            if not (expanded.is_absolute() or PureWindowsPath(value).drive or PurePosixPath(value).is_absolute()):
                expanded = config_dir / expanded
            value = str(expanded)
        resolved[key] = value
    return resolved


def _check_device(role: str, driver: str, settings: dict, errors: _Errors) -> dict | None:
    """The driver's validated settings as plain data, or None when the driver is not installed."""
    try:
        cls = registry.load(driver)
    except registry.UnknownDriverError:
        return None
    except registry.DriverLoadError as exc:
        raise ConfigError(
            f"{errors.where((role, 'driver'))}: {role}.driver: {exc}; reinstall the package that "
            "provides it or pick another driver"
        ) from None
    if cls.kind != DEVICE_ROLES[role]:
        fitting = [name for name in registry.available() if _kind_of(name) == DEVICE_ROLES[role]]
        raise ConfigError(
            f"{errors.where((role, 'driver'))}: {role}.driver: {driver!r} is a driver of kind "
            f"{cls.kind!r} but {role} needs kind {DEVICE_ROLES[role]!r}; "
            f"use one of: {', '.join(fitting) or 'none installed'}"
        )
    try:
        validated = registry.validate_settings(driver, settings)
    except ValidationError as exc:
        raise errors.from_validation(exc, cls.Settings, prefix=(role, "settings")) from None
    return validated.model_dump(mode="json")


def _check_wavelength(role: str, settings: dict, wavelength_m: float, errors: _Errors) -> None:
    """A device calibrated for a wavelength (an SLM's LUT) must be at the WFS wavelength: model
    phases are rad at ``telescope.wavelength_m`` and the SLM turns rad into levels at its own."""
    device_m = settings.get("wavelength_m")
    if isinstance(device_m, (int, float)) and not math.isclose(device_m, wavelength_m, rel_tol=1e-6):
        loc = (role, "settings", "wavelength_m")
        raise ConfigError(
            f"{errors.where(loc)}: {'.'.join(loc)}: {device_m * 1e9:g} nm differs from "
            f"telescope.wavelength_m {wavelength_m * 1e9:g} nm; set both to the wavelength of the light"
        )


def _kind_of(name: str) -> str | None:
    try:
        return registry.load(name).kind
    except (registry.UnknownDriverError, registry.DriverLoadError):
        return None


# -- one-line messages -----------------------------------------------------------------------


class _Errors:
    """Turns pydantic errors into one line: ``file:line: key.path: problem (got X); fix``."""

    def __init__(self, source: str, nodes: yaml.Node | None, data: dict):
        self.source, self.nodes, self.data = source, nodes, data

    def where(self, loc: tuple) -> str:
        """``file:line`` of the deepest key of ``loc`` present in the YAML."""
        node, line = self.nodes, None
        for part in loc:
            if isinstance(node, yaml.MappingNode):
                match = next(((k, v) for k, v in node.value if k.value == part), None)
                if match is None:
                    break
                line, node = match[0].start_mark.line + 1, match[1]
            elif isinstance(node, yaml.SequenceNode) and isinstance(part, int) and part < len(node.value):
                node = node.value[part]
                line = node.start_mark.line + 1
            else:
                break
        return f"{self.source}:{line}" if line else self.source

    def _raw(self, loc: tuple) -> object:
        value = self.data
        for part in loc:
            try:
                value = value[part]
            except (KeyError, IndexError, TypeError):
                return None
        return value

    def from_validation(self, exc: ValidationError, model: type[BaseModel], prefix: tuple = ()) -> ConfigError:
        problems = exc.errors(include_url=False)
        first = problems[0]
        loc = prefix + tuple(first["loc"])
        key = ".".join(map(str, loc)) or "(top level)"
        kind, message = first["type"], first["msg"]
        if kind == "extra_forbidden":
            known = _known_keys(model, tuple(first["loc"])[:-1])
            problem = f"unknown key {str(loc[-1])!r}"
            fix = f"remove it or correct its spelling (keys here: {', '.join(known)})" if known else "remove it"
        elif kind == "missing":
            what = f"item {loc[-1]} is missing" if isinstance(loc[-1], int) else "required key is missing"
            problem, fix = what, f"add it ({_description(model, first['loc']) or 'see the docs'})"
        elif kind in ("model_type", "dict_type"):
            known = _known_keys(model, tuple(first["loc"]))
            problem = f"expected a mapping, got {self._raw(loc)!r}"
            fix = f"write it as a mapping with the keys {', '.join(known or ['...'])}"
        else:
            problem = message.removeprefix("Value error, ").removeprefix("Assertion failed, ")
            problem = problem[0].lower() + problem[1:]
            raw = self._raw(loc)
            if kind != "value_error" and not isinstance(raw, (dict, list)):
                problem += f" (got {raw!r})"
            description = _description(model, first["loc"])
            # A value error's own message already says what to do; a bare bound does not.
            fix = f"expected {description}" if description else (None if kind == "value_error" else "change the value")
        more = f" [and {len(problems) - 1} more problem(s)]" if len(problems) > 1 else ""
        return ConfigError(f"{self.where(loc)}: {key}: {problem}" + (f"; {fix}" if fix else "") + more)


def _field_model(annotation: object) -> type[BaseModel] | None:
    """The pydantic model inside an annotation (``Model``, ``Model | None``, ``Annotated[Model, ...]``)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in get_args(annotation):
        found = _field_model(arg)
        if found is not None:
            return found
    return None


def _walk(model: type[BaseModel] | None, loc: tuple):
    """(model, field info) reached by following ``loc`` through nested models; list and
    tuple indices stay on the field that holds the sequence."""
    info = None
    for part in loc:
        if isinstance(part, int) and info is not None:
            continue
        if model is None or not isinstance(part, str) or part not in model.model_fields:
            return None, None
        info = model.model_fields[part]
        model = _field_model(info.annotation)
    return model, info


def _known_keys(model: type[BaseModel], loc: tuple) -> list[str]:
    inner, _ = _walk(model, loc) if loc else (model, None)
    return list(inner.model_fields) if inner is not None else []


def _description(model: type[BaseModel], loc: tuple) -> str | None:
    _, info = _walk(model, tuple(loc))
    return info.description if info is not None else None


# -- hashing and building --------------------------------------------------------------------


def _without_paths(settings: dict) -> dict:
    return {k: (_without_paths(v) if isinstance(v, dict) else v) for k, v in settings.items() if not _is_path_key(k)}


def config_hash(config: BenchConfig) -> str:
    """sha256 (hex) of what a calibration depends on: preset, telescope, devices, simulation.

    Stable across runs and machines: canonical JSON with sorted keys, and path settings left
    out so moving the config folder keeps its calibrations valid.
    """
    geometry = {
        "preset": config.preset,
        "telescope": config.telescope.model_dump(mode="json"),
        "devices": {
            role: {"driver": device.driver, "settings": _without_paths(device.settings)}
            for role, device in config.devices().items()
        },
        "simulation": config.simulation.model_dump(mode="json") if config.simulation is not None else None,
    }
    canonical = json.dumps(geometry, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(canonical.encode("utf-8")).hexdigest()


def open_bench(loaded: LoadedConfig):
    """The ``drivers.bench.Bench`` of a loaded config, devices built but not opened.

    Raises ``ConfigError`` when a device's driver is not installed.
    """
    config = loaded.config
    for role, where in loaded.missing_drivers.items():
        driver = getattr(config, role).driver
        installed = ", ".join(registry.available()) or "none"
        raise ConfigError(
            f"{where}: {role}.driver: driver {driver!r} is not installed (installed: {installed}); "
            "install the package that provides it, or use a config with simulated devices (sim.yaml)"
        )
    devices = {role: (device.driver, device.settings) for role, device in config.devices().items()}
    simulation = config.simulation.model_dump(mode="json") if config.simulation is not None else {}
    context = DriverContext(config_dir=str(loaded.config_dir), simulation=simulation, shared={})
    return build_bench(devices, context)

"""A run's specification: from command-line flags, `--set key=value`, `--config FILE` and `--sweep
key=v1,v2` to a `RunSpec`; its JSON form (a run folder's config.json), its hash, and the identity a
checkpoint is checked against on resume (`identity_of`).

Everything here is pure and runs before JAX compiles anything: values are coerced with the types declared
on `Config`'s shared fields and on the selected algorithm's settings (`cpig_jax.algos.registry`; read
generically, so new fields and algorithms work without changes here), unknown keys are refused with the
closest key names, and the resolved config goes through `config.validate`.
Every user error is a `ConfigError` whose message is one line naming the field, the value and what
is allowed; `run.py` prints it and exits with status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import functools
import hashlib
import itertools
import json
import math
import sys
import tomllib
import types
import typing
from pathlib import Path
from typing import Any

from cpig_jax.algos import registry
from cpig_jax.core.config import Config, ConfigError, make_hparams, paper_config, sweepable, validate


class OneLineParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line, `<module>: error: <message> (see --help)`, exit status 2
    (the commands' `prog` is `python -m <module>`)."""

    def error(self, message: str) -> None:
        sys.stderr.write(f"{self.prog.removeprefix('python -m ')}: error: {message} (see --help)\n")
        sys.exit(2)


# Flags that set a config field directly (flag destination -> field).
FLAG_FIELDS = {
    "algo": "algo",
    "seeds": "n_seeds",
    "seed": "seed",
    "steps": "total_steps",
    "n_envs": "n_envs",
    "eval_every": "eval_every",
    "eval_episodes": "eval_episodes",
}
# Fields a checkpoint's identity leaves out: --steps may extend a run on resume; the matmul precision moves
# the rounding only (as another device does), and checkpoints written before it existed still resume; the
# update loop's unroll runs the same updates, and which of them give the train metrics changes no update.
HASH_EXEMPT = ("total_steps", "matmul_precision", "update_unroll", "update_metrics")
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """What one invocation runs: a config, a sweep grid (key -> values) and the seeds."""

    config: Config
    sweep: tuple[tuple[str, tuple[float, ...]], ...] = ()

    @property
    def sweep_keys(self) -> tuple[str, ...]:
        return tuple(k for k, _ in self.sweep)

    @property
    def seeds(self) -> tuple[int, ...]:
        return tuple(range(self.config.seed, self.config.seed + self.config.n_seeds))

    @property
    def points(self) -> list[dict[str, float]]:
        """Grid points in row-major order of the --sweep flags; one empty point without a sweep."""
        values = [v for _, v in self.sweep]
        return [dict(zip(self.sweep_keys, combo, strict=True)) for combo in itertools.product(*values)]

    @property
    def runs(self) -> list[tuple[dict[str, float], int]]:
        """The flat (sweep point, seed) list that becomes the vmapped leading axis."""
        return [(point, seed) for point in self.points for seed in self.seeds]


@functools.cache
def shared_types() -> dict[str, Any]:
    """Config's shared field name -> its resolved type annotation (`algo_settings` is not a key)."""
    hints = typing.get_type_hints(Config)
    return {f.name: hints[f.name] for f in dataclasses.fields(Config) if f.name != "algo_settings"}


def field_types(algo: str = Config.algo) -> dict[str, Any]:
    """Every config key of `algo` -> its type: the shared fields, then the algorithm's own settings."""
    return {**shared_types(), **{s.name: s.type for s in registry.get(algo).settings}}


def own_keys(algo: str, values: dict[str, Any]) -> dict[str, Any]:
    """The entries of `values` that are config keys of `algo`: a mapping written for several algorithms
    (the experiments' tiny smoke sizes) without the other algorithms' settings, which `validate` refuses."""
    keys = field_types(algo)
    return {k: v for k, v in values.items() if k in keys}


def check_key(key: str, source: str, algo: str = Config.algo) -> None:
    """Refuse a key that is neither a shared field nor a setting of `algo`, naming the closest keys (and
    the algorithms a foreign setting belongs to)."""
    names = list(field_types(algo))
    if key in names:
        return
    owners = registry.owners(key)
    if owners:
        raise ConfigError(
            f"{source}: {key!r} is a setting of {', '.join(owners)}, not of algo={algo}; "
            f"algo={algo}'s own settings: {', '.join(registry.get(algo).setting_names) or 'none'}"
        )
    close = difflib.get_close_matches(key, names, n=5, cutoff=0.6)
    close += [n for n in names if key and key in n and n not in close][: 6 - len(close)]
    hint = f"did you mean: {', '.join(close)}" if close else f"allowed keys: {', '.join(names)}"
    raise ConfigError(f"{source}: unknown config key {key!r} for algo={algo}; {hint}")


def coerce(value: Any, tp: Any, name: str) -> Any:
    """Convert a string (from --set) or a TOML/JSON value to the annotated type `tp` of field `name`."""
    try:
        return _coerce(value, tp)
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{name}={value!r}: {err}") from None


def _coerce(value: Any, tp: Any) -> Any:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return _json_or_str(value) if isinstance(value, str) else _freeze(value)
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and (value is None or str(value).strip().lower() in ("none", "null")):
            return None
        errors = []
        for arm in (a for a in args if a is not type(None)):
            try:
                return _coerce(value, arm)
            except (ValueError, TypeError) as err:
                errors.append(str(err))
        raise ValueError(" or ".join(errors))
    if origin is typing.Literal:
        if value not in args:
            raise ValueError(f"allowed: {', '.join(map(str, args))}")
        return value
    if origin is tuple:
        return _coerce_tuple(value, args)
    if tp is bool:
        return _to_bool(value)
    if tp is int:
        return _to_int(value)
    if tp is float:
        return _to_float(value)
    if tp is str:
        if not isinstance(value, str):
            raise TypeError("expected a string")
        return value
    raise TypeError(f"fields of type {tp} cannot be set from the command line")


def _coerce_tuple(value: Any, args: tuple) -> tuple:
    if isinstance(value, str):
        text = value.strip()
        value = _json_or_str(text) if text[:1] in "[{" else [v for v in text.split(",") if v.strip()]
    pairs = len(args) == 2 and args[1] is Ellipsis and typing.get_origin(args[0]) is tuple
    if pairs and isinstance(value, dict):  # e.g. env_options: a mapping stored as sorted (key, value) pairs
        value = sorted(value.items())
    if not isinstance(value, list | tuple):
        raise TypeError("expected a comma-separated list")
    if len(args) == 2 and args[1] is Ellipsis:
        return tuple(_coerce(v, args[0]) for v in value)
    if len(value) != len(args):
        raise ValueError(f"expected {len(args)} items")
    return tuple(_coerce(v, a) for v, a in zip(value, args, strict=True))


def _to_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in _TRUE or text in _FALSE:
        return text in _TRUE
    raise ValueError(f"expected a boolean ({'/'.join(_TRUE)} or {'/'.join(_FALSE)})")


def _to_int(value: Any) -> int:
    if isinstance(value, bool):
        raise TypeError("expected an integer")
    if isinstance(value, int):
        return value
    text = str(value).strip()
    try:
        return int(text)
    except ValueError:
        pass
    try:
        number = float(text)  # allow "1e6" for step counts
    except ValueError:
        number = math.nan
    if math.isfinite(number) and number.is_integer():
        return int(number)
    raise ValueError("expected an integer")


def _to_float(value: Any) -> float:
    if isinstance(value, bool):
        raise TypeError("expected a number")
    try:
        number = float(value)
    except (ValueError, TypeError):
        raise ValueError("expected a number") from None
    if not math.isfinite(number):
        raise ValueError("expected a finite number")
    return number


def _json_or_str(text: str) -> Any:
    try:
        return _freeze(json.loads(text))
    except json.JSONDecodeError:
        return text


def _freeze(value: Any) -> Any:
    """Lists become tuples so that a Config stays hashable."""
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    return value


def parse_assignment(text: str, flag: str = "--set") -> tuple[str, str]:
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"{flag} {text!r}: expected key=value")
    return key, value.strip()


def parse_sweep(text: str, config: Config) -> tuple[str, tuple[float, ...]]:
    """`key=v1,v2,...` over a traced (float, sweepable) setting of `config.algo`."""
    key, values = parse_assignment(text, "--sweep")
    names = sweepable(config)
    if key not in names:
        check_key(key, f"--sweep {text}", config.algo)
        raise ConfigError(
            f"--sweep {key}: not sweepable for algo={config.algo} (only its traced float settings run in "
            f"one program); sweepable keys: {', '.join(names)}"
        )
    items = [v for v in values.split(",") if v.strip()]
    if not items:
        raise ConfigError(f"--sweep {text!r}: expected at least one value, e.g. {key}=1e-4,5e-4")
    parsed = tuple(coerce(v, float, key) for v in items)
    if len(set(parsed)) != len(parsed):
        raise ConfigError(f"--sweep {text!r}: values repeat")
    return key, parsed


def sweep_help() -> str:
    """Each registered algorithm's sweepable settings (algorithms with the same ones grouped), for --help."""
    groups: dict[tuple[str, ...], list[str]] = {}
    for name in registry.names():
        groups.setdefault(registry.get(name).hparam_names, []).append(name)
    return "; ".join(f"{', '.join(algos)}: {', '.join(keys)}" for keys, algos in groups.items())


def load_config_file(path: str) -> dict[str, Any]:
    """A TOML (.toml) or JSON (.json) mapping of config keys; an optional `sweep` table of key -> list."""
    file = Path(path)
    try:
        text = file.read_text()
    except OSError as err:
        raise ConfigError(f"--config {path}: cannot read ({err.strerror})") from None
    try:
        if file.suffix == ".toml":
            data = tomllib.loads(text)
        elif file.suffix == ".json":
            data = json.loads(text)
        else:
            raise ConfigError(f"--config {path}: unknown format {file.suffix!r}; allowed: .toml, .json")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as err:
        raise ConfigError(f"--config {path}: not valid {file.suffix[1:].upper()}: {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--config {path}: expected a mapping of config keys at the top level")
    return data


def resolve(flags: dict[str, Any], sets: list[str], sweeps: list[str], config_file: str | None) -> RunSpec:
    """The run's spec. Precedence, lowest first: paper settings for the env and the algo (`paper_config`),
    --config, flags, --set.

    `flags` maps FLAG_FIELDS names (and "env", "reward") to the values given on the command line; a field
    given both by a flag and by --set is an error rather than a silent choice.
    """
    check_flag_ranges(flags)
    overrides: dict[str, tuple[str, Any]] = {}  # field -> (where it came from, raw value)
    file_sweep: dict[str, Any] = {}
    if config_file is not None:
        data = load_config_file(config_file)
        file_sweep = data.pop("sweep", {})
        for key, value in data.items():
            overrides[key] = (f"--config {config_file}", value)
    for dest, value in flags.items():
        field = FLAG_FIELDS.get(dest, dest)
        overrides[field] = (f"--{dest.replace('_', '-')}", value)
    for text in sets:
        key, value = parse_assignment(text)
        previous = overrides.get(key)
        if previous and not previous[0].startswith("--config") and previous[0] != "--set":
            raise ConfigError(f"--set {key}: also given by {previous[0]}; give it once")
        if previous and previous[0] == "--set":
            raise ConfigError(f"--set {key}: given twice")
        overrides[key] = ("--set", value)
    # The algorithm decides which keys exist, so it is resolved (and checked) first.
    algo = coerce(overrides.get("algo", (None, Config.algo))[1], str, "algo")
    registry.get(algo)  # ConfigError naming the registered algorithms
    for key, (source, raw) in overrides.items():
        check_key(key, source if source.startswith("--config") else f"{source} {key}={raw}", algo)
    env = overrides.get("env", (None, None))[1]
    if env is None:
        raise ConfigError("--env: required (or env in --config / --set); see --help for the registered envs")
    reward = overrides.get("reward", (None, "dense"))[1]
    # The algorithm's own per-env defaults (AlgorithmSpec.defaults) sit under the user's overrides.
    base = paper_config(coerce(env, str, "env"), coerce(reward, str, "reward"), algo=algo)
    types_ = field_types(algo)
    changes = {key: coerce(raw, types_[key], key) for key, (_, raw) in overrides.items()}
    config = round_total_steps(base.replace(**changes))
    validate(config)
    sweep = _resolve_sweep(file_sweep, sweeps, config_file, config)
    for point in RunSpec(config, sweep).points:
        make_hparams(config, **point)  # raises ConfigError naming a bad sweep value
    return RunSpec(config, sweep)


def check_flag_ranges(flags: dict[str, Any]) -> None:
    """Counts given as flags, checked with the flag's own name (validate would name the field)."""
    for dest, value in flags.items():
        if dest not in FLAG_FIELDS or dest == "algo":
            continue
        low = 0 if dest == "seed" else 1
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            flag = f"--{dest.replace('_', '-')}"
            raise ConfigError(
                f"{flag}={value!r}: must be an integer >= {low} (config field {FLAG_FIELDS[dest]})"
            )


def _resolve_sweep(file_sweep: Any, sweeps: list[str], config_file: str | None, config: Config) -> tuple:
    if not isinstance(file_sweep, dict):
        raise ConfigError(f"--config {config_file}: sweep must be a table of key = [values]")
    texts = [f"{k}={','.join(map(str, v if isinstance(v, list) else [v]))}" for k, v in file_sweep.items()]
    grid: dict[str, tuple[float, ...]] = {}
    for text in texts + sweeps:
        key, values = parse_sweep(text, config)
        if key in grid:
            raise ConfigError(f"--sweep {key}: given twice; list all values in one --sweep {key}=v1,v2")
        grid[key] = values
    return tuple(grid.items())


def round_total_steps(config: Config) -> Config:
    """A run is whole chunks of eval_every env steps: round total_steps up to a multiple of it."""
    if isinstance(config.total_steps, int) and isinstance(config.eval_every, int) and config.eval_every > 0:
        if config.total_steps > 0:
            return config.replace(
                total_steps=math.ceil(config.total_steps / config.eval_every) * config.eval_every
            )
    return config


def config_to_json(config: Config) -> dict[str, Any]:
    """The shared fields and the algorithm's settings as one flat mapping, JSON-friendly (tuples become
    lists; env_options becomes an object)."""
    values = {name: getattr(config, name) for name in shared_types()}
    values["env_options"] = dict(config.env_options)
    values.update(config.settings())
    return {key: json.loads(json.dumps(value)) for key, value in values.items()}


def config_from_json(data: dict[str, Any]) -> Config:
    """Inverse of config_to_json; unknown keys (a config from another version) are errors."""
    algo = coerce(data.get("algo", Config.algo), str, "algo")
    types_ = field_types(algo)
    for key in data:
        check_key(key, "config.json", algo)
    return Config(**{key: coerce(value, types_[key], key) for key, value in data.items()})


def spec_to_json(spec: RunSpec) -> dict[str, Any]:
    return {
        "config": config_to_json(spec.config),
        "sweep": {k: list(v) for k, v in spec.sweep},
        "seeds": list(spec.seeds),
        "runs": [{"seed": seed, **point} for point, seed in spec.runs],
    }


def spec_from_json(data: dict[str, Any]) -> RunSpec:
    config = config_from_json(data["config"])
    sweep = tuple((k, tuple(float(x) for x in v)) for k, v in data.get("sweep", {}).items())
    return RunSpec(validate(config), sweep)


def spec_hash(spec: RunSpec) -> str:
    """Identifies what the training state means: all fields but HASH_EXEMPT, the sweep grid and the seeds."""
    payload = spec_to_json(spec)
    for key in HASH_EXEMPT:
        payload["config"].pop(key)
    text = json.dumps(payload, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def identity_of(spec: RunSpec) -> dict[str, Any]:
    """What a checkpoint must have been written for (total_steps may change: --steps extends a run)."""
    payload = spec_to_json(spec)
    for key in HASH_EXEMPT:
        payload["config"].pop(key)
    return {
        "env": spec.config.env,
        "algo": spec.config.algo,
        "n_runs": len(spec.runs),
        "spec_hash": spec_hash(spec),
        "config": payload["config"],
        "sweep": payload["sweep"],
        "seeds": payload["seeds"],
    }

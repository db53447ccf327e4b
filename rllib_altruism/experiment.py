"""The experiment file of ``rllib-altruism train file``: its typed model and its validation.

The format is the one of RLlib's removed ``rllib train file`` command: a YAML mapping from an
experiment name to one entry per experiment::

    cartpole_ppo:                    # the experiment name: the results folder is named after it
      run: PPO                       # an algorithm registered with Ray Tune
      env: CartPole-v1               # a Tune-registered env, a Gymnasium id, or a class path
      stop: {training_iteration: 20}
      config:                        # AlgorithmConfig settings, as in AlgorithmConfig.to_dict()
        lr: {grid_search: [0.001, 0.0003]}
        env_config: {}               # passed to the env's constructor
      checkpoint_config: {checkpoint_frequency: 5}   # fields of ray.tune.CheckpointConfig

Every entry is checked before Ray starts, so that a typo costs a second, not a cluster start:
unknown keys (top level, ``config``, ``checkpoint_config``, and ``env_config`` of this package's
envs), unknown algorithms and envs, values of the wrong type, and whatever the algorithm's own
``AlgorithmConfig.validate()`` refuses. Each fault raises :class:`ExperimentFileError`, whose
text is one line naming the file, the line, the key path and the fault.

Choices (where the old command was silent or where Ray changed since):

* The file is read with ``yaml.safe_load``; a second pass over ``yaml.compose`` (nodes only,
  nothing constructed) refuses duplicate keys, which ``safe_load`` would silently drop, and
  gives each key path its line number.
* ``{grid_search: [...]}`` is the only search space a file can hold; each candidate is checked.
  Tune's old ``{eval: "..."}`` form is refused: no string from a file is ever evaluated.
* The old flat checkpoint keys (``checkpoint_freq`` ...) and ``local_dir`` are refused with the
  name of their replacement rather than silently mapped.
* ``checkpoint_config.checkpoint_at_end`` defaults to true, so every run leaves a checkpoint for
  ``rllib-altruism evaluate``.
* ``model_config`` (a read-only property of AlgorithmConfig, which RLlib's own
  ``update_from_dict`` cannot set) is passed on as its backing attribute ``_model_config``.
* A tuned-example script's ``AlgorithmConfig`` goes through :func:`experiment_from_config`:
  the same checks where the file format could say the same thing.
* The type a config key accepts comes from its default in the algorithm's default config,
  widened by the annotation of the config-builder argument of the same name (so ``lr`` takes a
  schedule list and ``evaluation_duration`` takes ``"auto"``). ``null`` is always accepted: RLlib
  uses ``None`` for "let RLlib choose" almost everywhere, and ``validate()`` catches the rest.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import difflib
import importlib
import importlib.util
import inspect
import logging
import os
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import yaml

#: Old ``rllib train`` / Tune keys and the key that replaced each, for a helpful refusal.
RENAMED_ENTRY_KEYS = {
    "checkpoint_freq": "checkpoint_config.checkpoint_frequency",
    "checkpoint_at_end": "checkpoint_config.checkpoint_at_end",
    "keep_checkpoints_num": "checkpoint_config.num_to_keep",
    "checkpoint_score_attr": "checkpoint_config.checkpoint_score_attribute",
    "local_dir": "storage_path",
}

#: Env names registered by this package, and the callable that receives ``env_config`` as
#: keyword arguments (``module:attribute``); used to check ``env_config`` keys early.
ENV_CONFIG_TARGETS = {"FreeformReconfig-v0": "freeform_reconfig:parallel_env"}

# Config keys whose RLlib default is a Python class but which RLlib's `update_from_dict`
# resolves from a "module.Class" string (see AlgorithmConfig.update_from_dict).
_CLASS_PATH_CONFIG_KEYS = frozenset({"callbacks_class", "sample_collector"})

# RLlib marks removed settings with this sentinel (the int -1) as their default.
from ray._common.deprecation import DEPRECATED_VALUE as _DEPRECATED_VALUE  # noqa: E402

_GRID_SEARCH = "grid_search"


class ExperimentFileError(ValueError):
    """One fault in an experiment file (or a command-line override of it).

    Args:
        source: The file name, or the command-line option (``--config``) the value came from.
        key_path: Dotted path of the offending key, e.g. ``my_exp.config.lr``; None if the
            fault is the whole document.
        fault: What is wrong, in words, quoting the offending value.
        line: The 1-based line of the key in the file, when known.
    """

    def __init__(self, source: str, key_path: str | None, fault: str, line: int | None = None):
        self.source = source
        self.key_path = key_path
        self.fault = fault
        self.line = line
        super().__init__(str(self))

    def __str__(self) -> str:
        where = self.source if self.line is None else f"{self.source}:{self.line}"
        if self.key_path:
            return f"{where}: {self.key_path}: {self.fault}"
        return f"{where}: {self.fault}"


def _accepts(tags: set[str], words: str) -> dict[str, Any]:
    return {"accepts": frozenset(tags), "words": words}


@dataclass
class ExperimentEntry:
    """Typed twin of one entry of an experiment file; its fields are exactly the keys allowed.

    Args:
        run: Name of an algorithm in Ray Tune's registry ("PPO", "AltruismPPO", ...).
        env: Env name; moved into ``config["env"]`` (the file may give it there instead).
        stop: Tune stop criteria: metric name -> threshold; a trial stops when any is reached.
        config: AlgorithmConfig settings by their ``to_dict()`` names.
        checkpoint_config: Keyword arguments of ``ray.tune.CheckpointConfig``.
        num_samples: How many times Tune samples the config (each grid point that many times).
        storage_path: Where Tune writes results and checkpoints; Tune's default if None.
        max_failures: How often a failed trial is restarted from its last checkpoint.
        time_budget_s: Wall-clock budget of the whole experiment in seconds; None for no limit.
    """

    # Each field's metadata says which YAML values it accepts (see `_value_tags`), in words
    # for the error message: the file is checked against these before the dataclass is built.
    run: str = field(metadata=_accepts({"str"}, "the algorithm's name"))
    env: str | None = field(default=None, metadata=_accepts({"str", "none"}, "an env name"))
    stop: dict[str, float] = field(
        default_factory=dict,
        metadata=_accepts({"dict"}, "a mapping from metric names to thresholds"),
    )
    config: dict[str, Any] = field(
        default_factory=dict, metadata=_accepts({"dict", "none"}, "a mapping of settings")
    )
    checkpoint_config: dict[str, Any] = field(
        default_factory=dict,
        metadata=_accepts({"dict", "none"}, "a mapping of CheckpointConfig fields"),
    )
    num_samples: int = field(default=1, metadata=_accepts({"int"}, "a whole number"))
    storage_path: str | None = field(
        default=None, metadata=_accepts({"str", "none"}, "a folder path or URI")
    )
    max_failures: int = field(default=0, metadata=_accepts({"int"}, "a whole number"))
    time_budget_s: float | None = field(
        default=None, metadata=_accepts({"number", "none"}, "a number of seconds")
    )


@dataclass
class Experiment:
    """One validated experiment, ready for ``ray.tune.Tuner``.

    ``config`` holds the resolved algorithm settings including ``env`` (a Tune param space:
    grid searches are kept for Tune to expand); ``checkpoint_config`` the full keyword
    arguments of ``ray.tune.CheckpointConfig``.
    """

    name: str
    source: str
    run: str
    env: str
    stop: dict[str, float]
    config: dict[str, Any]
    checkpoint_config: dict[str, Any]
    num_samples: int = 1
    storage_path: str | None = None
    max_failures: int = 0
    time_budget_s: float | None = None

    def to_file_entry(self) -> dict[str, Any]:
        """This experiment as one entry of an experiment file (what ``--dry-run`` prints)."""
        entry = {
            "run": self.run,
            "env": self.env,
            "stop": self.stop,
            "config": {k: v for k, v in self.config.items() if k != "env"},
            "checkpoint_config": self.checkpoint_config,
            "num_samples": self.num_samples,
        }
        for optional in ("storage_path", "time_budget_s"):
            if getattr(self, optional) is not None:
                entry[optional] = getattr(self, optional)
        if self.max_failures:
            entry["max_failures"] = self.max_failures
        return entry


@dataclass
class Overrides:
    """Command-line overrides applied to every experiment of a file.

    Args:
        stop: Replaces each experiment's stop criteria.
        config: Deep-merged into each experiment's config (mappings merge, other values
            replace; a grid search is one value).
        num_samples: Replaces each experiment's ``num_samples``.
        storage_path: Replaces each experiment's ``storage_path``.
    """

    stop: dict[str, Any] | None = None
    config: dict[str, Any] | None = None
    num_samples: int | None = None
    storage_path: str | None = None


# ---------------------------------------------------------------------------------------------
# Reading the file
# ---------------------------------------------------------------------------------------------


def load_experiment_file(
    path: str | os.PathLike, overrides: Overrides | None = None
) -> list[Experiment]:
    """Reads, overrides and validates every experiment of an experiment file.

    Starts no Ray: safe to call before deciding whether to start one.

    Raises:
        ExperimentFileError: On the first fault found.
    """
    source = os.fspath(path)
    overrides = overrides or Overrides()
    try:
        with open(source, encoding="utf-8") as stream:
            text = stream.read()
    except FileNotFoundError:
        raise ExperimentFileError(source, None, "no such file") from None
    except IsADirectoryError:
        raise ExperimentFileError(source, None, "is a directory, not an experiment file") from None
    except (OSError, UnicodeDecodeError) as error:
        raise ExperimentFileError(source, None, f"cannot be read: {error}") from None

    document, lines = _parse_yaml(source, text)
    if document is None:
        raise ExperimentFileError(source, None, "holds no experiment (the file is empty)")
    if not isinstance(document, dict):
        raise ExperimentFileError(
            source,
            None,
            f"must be a mapping from experiment names to entries, got {_describe(document)}",
            line=1,
        )
    if not document:
        raise ExperimentFileError(source, None, "holds no experiment (an empty mapping)")

    checker = _Checker(source, lines, overrides)
    return [checker.experiment(name, entry) for name, entry in document.items()]


def _parse_yaml(source: str, text: str) -> tuple[Any, dict[tuple, int]]:
    """``yaml.safe_load`` of ``text``, plus a map from key paths to line numbers.

    Duplicate keys are refused here: ``safe_load`` keeps the last one silently, which hides
    exactly the kind of slip this module exists to catch.
    """
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
        document = yaml.safe_load(text)
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        problem = getattr(error, "problem", None) or str(error).splitlines()[0]
        line = mark.line + 1 if mark is not None else None
        where = f", column {mark.column + 1}" if mark is not None else ""
        raise ExperimentFileError(
            source, None, f"is not valid YAML: {problem}{where}", line=line
        ) from None
    lines: dict[tuple, int] = {}
    if root is not None:
        _index_lines(source, root, (), lines)
    return document, lines


def _index_lines(source: str, node: yaml.Node, path: tuple, lines: dict[tuple, int]) -> None:
    if isinstance(node, yaml.MappingNode):
        seen: dict[Any, int] = {}
        for key_node, value_node in node.value:
            key = key_node.value if isinstance(key_node, yaml.ScalarNode) else repr(key_node)
            line = key_node.start_mark.line + 1
            if key in seen:
                raise ExperimentFileError(
                    source,
                    _dotted(path + (key,)),
                    f"duplicate key (first given on line {seen[key]})",
                    line=line,
                )
            seen[key] = line
            lines[path + (key,)] = line
            _index_lines(source, value_node, path + (key,), lines)
    elif isinstance(node, yaml.SequenceNode):
        for index, item in enumerate(node.value):
            lines[path + (index,)] = item.start_mark.line + 1
            _index_lines(source, item, path + (index,), lines)


# ---------------------------------------------------------------------------------------------
# Checking one experiment
# ---------------------------------------------------------------------------------------------


class _Checker:
    """Checks entries of one file; knows where each key came from to name it in errors."""

    def __init__(self, source: str, lines: dict[tuple, int], overrides: Overrides):
        self.source = source
        self.lines = lines
        self.overrides = overrides

    # -- error reporting ---------------------------------------------------------------------

    def fail(self, path: tuple, fault: str) -> ExperimentFileError:
        """An error for the key at ``path`` (experiment name first), attributed to its source."""
        source, line = self.source, None
        if len(path) >= 2 and path[1] == "config" and _has_path(self.overrides.config, path[2:]):
            source = "--config"
        elif len(path) >= 2 and path[1] == "stop" and self.overrides.stop is not None:
            source = "--stop"
        elif len(path) >= 2 and path[1] == "num_samples" and self.overrides.num_samples:
            source = "--num-samples"
        else:
            # The nearest enclosing key the file has a line for (a grid candidate, a key...).
            for end in range(len(path), 0, -1):
                if path[:end] in self.lines:
                    line = self.lines[path[:end]]
                    break
        return ExperimentFileError(source, _dotted(path), fault, line=line)

    # -- the entry ---------------------------------------------------------------------------

    def experiment(self, name: Any, raw_entry: Any) -> Experiment:
        if not isinstance(name, str) or not name.strip():
            raise self.fail((name,), "an experiment name must be a non-empty string")
        if "/" in name or "\\" in name or name in (".", ".."):
            raise self.fail((name,), "an experiment name names a folder: no path separators")
        if not isinstance(raw_entry, dict):
            raise self.fail(
                (name,),
                f"an experiment must be a mapping with a 'run' key, got {_describe(raw_entry)}",
            )
        entry = self.entry(name, raw_entry)
        algorithm_class = self.algorithm(name, entry.run)
        default_config = algorithm_class.get_default_config()

        config = copy.deepcopy(entry.config)
        if self.overrides.config:
            config = deep_merge(config, self.overrides.config)
        env = self.env_name(name, entry.env, config)
        config["env"] = env
        self.config_keys((name, "config"), config, default_config)
        self.env_config(name, env, config.get("env_config"))

        stop = self.overrides.stop if self.overrides.stop is not None else entry.stop
        self.stop_criteria(name, stop)
        checkpoint_config = self.checkpoint_config(name, entry.checkpoint_config)
        num_samples = self.overrides.num_samples or entry.num_samples
        if num_samples < 1:
            raise self.fail((name, "num_samples"), f"must be at least 1, got {num_samples}")
        if entry.max_failures < 0:
            raise self.fail((name, "max_failures"), f"must be >= 0, got {entry.max_failures}")
        if entry.time_budget_s is not None and entry.time_budget_s <= 0:
            raise self.fail((name, "time_budget_s"), f"must be > 0, got {entry.time_budget_s}")
        storage_path = self.overrides.storage_path or entry.storage_path

        self.rllib_validate(name, default_config, config)
        return Experiment(
            name=name,
            source=self.source,
            run=entry.run,
            env=env,
            stop=dict(stop),
            config=config,
            checkpoint_config=checkpoint_config,
            num_samples=num_samples,
            storage_path=_absolute_storage_path(storage_path),
            max_failures=entry.max_failures,
            time_budget_s=entry.time_budget_s,
        )

    def entry(self, name: str, raw_entry: dict) -> ExperimentEntry:
        """Checks the entry's keys and value types against :class:`ExperimentEntry`."""
        fields = {f.name: f for f in dataclasses.fields(ExperimentEntry)}
        for key in raw_entry:
            if key in fields:
                continue
            if key in RENAMED_ENTRY_KEYS:
                raise self.fail(
                    (name, key), f"is no longer an experiment key; use {RENAMED_ENTRY_KEYS[key]}"
                )
            raise self.fail((name, key), f"unknown experiment key{_did_you_mean(key, fields)}")
        if "run" not in raw_entry:
            raise self.fail((name,), "missing required key 'run' (the algorithm's name)")
        for key, value in raw_entry.items():
            metadata = fields[key].metadata
            if not _value_tags(value) & metadata["accepts"]:
                raise self.fail((name, key), f"must be {metadata['words']}, got {_describe(value)}")
        values = dict(raw_entry)
        for key in ("config", "checkpoint_config"):
            if values.get(key) is None:
                values[key] = {}
        return ExperimentEntry(**values)

    def algorithm(self, name: str, run: str):
        """The algorithm class registered as ``run``; refuses non-RLlib trainables."""
        from ray.tune.error import TuneError
        from ray.tune.registry import get_trainable_cls

        try:
            with _quiet_rllib():  # the first lookup imports every RLlib algorithm
                algorithm_class = get_trainable_cls(run)
        except TuneError:
            raise self.fail(
                (name, "run"),
                f"unknown algorithm {run!r}: not in Ray Tune's registry"
                f"{_did_you_mean(run, _known_algorithm_names())}",
            ) from None
        if not callable(getattr(algorithm_class, "get_default_config", None)):
            raise self.fail(
                (name, "run"), f"{run!r} is a Tune trainable but not an RLlib algorithm"
            )
        return algorithm_class

    def env_name(self, name: str, entry_env: str | None, config: dict) -> str:
        """The env the experiment trains on, from ``env`` or ``config.env``; must be known."""
        config_env = config.get("env")
        if entry_env is not None and config_env is not None and entry_env != config_env:
            raise self.fail(
                (name, "config", "env"),
                f"{config_env!r} contradicts the experiment's env {entry_env!r}; give one",
            )
        env = entry_env if entry_env is not None else config_env
        path = (name, "env") if entry_env is not None else (name, "config", "env")
        if env is None:
            raise self.fail((name,), "missing key 'env' (or 'config.env'): the env to train on")
        if not isinstance(env, str):
            raise self.fail(path, f"must be an env name, got {_describe(env)}")
        fault = unknown_env_fault(env)
        if fault:
            raise self.fail(path, fault)
        return env

    # -- config ------------------------------------------------------------------------------

    def config_keys(self, path: tuple, config: dict, default_config) -> None:
        """Checks each key of an (old-style) config dict against the algorithm's config."""
        known = _config_key_table(default_config)
        for key, value in list(config.items()):
            key_path = path + (key,)
            if not isinstance(key, str):
                raise self.fail(key_path, "config keys must be strings")
            if key == "env":
                continue  # checked by env_name()
            attribute = _translate_config_key(default_config, key)
            if isinstance(attribute, Exception):
                raise self.fail(key_path, _first_line(attribute))
            if attribute not in known:
                raise self.fail(
                    key_path,
                    f"unknown setting of {type(default_config).__name__}"
                    f"{_did_you_mean(key, _public_config_keys(known))}",
                )
            spec = known[attribute]
            if spec.deprecated:
                raise self.fail(key_path, "is deprecated in RLlib and has no effect; remove it")
            if spec.read_only:
                raise self.fail(key_path, "is computed by RLlib and cannot be set")
            for candidate_path, candidate in self.candidates(key_path, value):
                self.config_value(candidate_path, attribute, candidate, spec, default_config)
            if attribute.startswith("_") and attribute[1:] == key:
                # A read-only property with a settable backing attribute: RLlib's
                # update_from_dict can only set the latter (model_config -> _model_config).
                config[attribute] = config.pop(key)

    def candidates(self, path: tuple, value: Any):
        """The values a setting may take: each grid-search candidate, or the value itself."""
        if isinstance(value, dict) and "eval" in value and len(value) == 1:
            raise self.fail(
                path,
                "'eval' search spaces are not supported: no string from an experiment "
                "file is ever evaluated; use grid_search or a Python script",
            )
        if isinstance(value, dict) and _GRID_SEARCH in value:
            if len(value) != 1 or not isinstance(value[_GRID_SEARCH], list):
                raise self.fail(path, "a grid search is {grid_search: [value, ...]} and no more")
            if not value[_GRID_SEARCH]:
                raise self.fail(path + (_GRID_SEARCH,), "a grid search needs at least one value")
            for index, candidate in enumerate(value[_GRID_SEARCH]):
                yield path + (_GRID_SEARCH, index), candidate
        else:
            yield path, value

    def config_value(self, path: tuple, attribute: str, value: Any, spec, default_config) -> None:
        if value is None:
            return
        # No spec: default None and no usable annotation; anything goes, validate() decides.
        fits = spec.accepts is None or bool(_value_tags(value) & spec.accepts)
        if not fits and "object" in spec.accepts:
            if not (isinstance(value, str) and attribute in _CLASS_PATH_CONFIG_KEYS):
                raise self.fail(
                    path,
                    f"takes a Python object ({spec.default_words}); an experiment file cannot "
                    f"hold one, set it from a Python script instead",
                )
        elif not fits:
            raise self.fail(
                path, f"expected {_describe_tags(spec.accepts)}, got {_describe(value)}"
            )
        if isinstance(value, dict) and attribute == "evaluation_config":
            self.config_keys(path, value, default_config)

    def env_config(self, name: str, env: str, env_config: Any) -> None:
        """Checks ``env_config`` keys of this package's envs against their constructor."""
        if env not in ENV_CONFIG_TARGETS or env_config is None:
            return
        path = (name, "config", "env_config")
        if not isinstance(env_config, dict):
            return  # reported by config_keys() already
        parameters = _constructor_parameters(ENV_CONFIG_TARGETS[env])
        if parameters is None:
            return  # constructor takes **kwargs only or is not importable: nothing to check
        for key, value in env_config.items():
            if key not in parameters:
                raise self.fail(
                    path + (key,),
                    f"unknown argument of {env}{_did_you_mean(str(key), parameters)}",
                )
            parameter = parameters[key]
            spec = _ValueSpec.from_default(parameter.default, parameter.annotation)
            for candidate_path, candidate in self.candidates(path + (key,), value):
                if candidate is None or spec.accepts is None:
                    continue
                if not _value_tags(candidate) & spec.accepts:
                    raise self.fail(
                        candidate_path,
                        f"expected {_describe_tags(spec.accepts)}, got {_describe(candidate)}",
                    )

    # -- stop and checkpoints ----------------------------------------------------------------

    def stop_criteria(self, name: str, stop: Any) -> None:
        if not isinstance(stop, dict):
            raise self.fail(
                (name, "stop"),
                f"must be a mapping from metric names to thresholds, got {_describe(stop)}",
            )
        for metric, threshold in stop.items():
            if not isinstance(metric, str):
                raise self.fail((name, "stop", metric), "metric names must be strings")
            if "number" not in _value_tags(threshold):
                raise self.fail(
                    (name, "stop", metric), f"expected a number, got {_describe(threshold)}"
                )

    def checkpoint_config(self, name: str, raw: dict) -> dict[str, Any]:
        """Checks the keys against ``ray.tune.CheckpointConfig``; returns its full kwargs."""
        from ray.tune import CheckpointConfig

        fields = {f.name: f for f in dataclasses.fields(CheckpointConfig)}
        public = {key for key in fields if not key.startswith("_")}
        expected = {
            "num_to_keep": {"int", "none"},
            "checkpoint_score_attribute": {"str", "none"},
            "checkpoint_score_order": {"str", "none"},
            "checkpoint_frequency": {"int", "none"},
            "checkpoint_at_end": {"bool", "none"},
        }
        for key, value in raw.items():
            path = (name, "checkpoint_config", key)
            if key not in public:
                raise self.fail(
                    path, f"unknown field of ray.tune.CheckpointConfig{_did_you_mean(key, public)}"
                )
            tags = expected.get(key)
            if tags is not None and not _value_tags(value) & tags:
                raise self.fail(path, f"expected {_describe_tags(tags)}, got {_describe(value)}")
            if key == "checkpoint_score_order" and value not in ("max", "min", None):
                raise self.fail(path, f"must be 'max' or 'min', got {value!r}")
        resolved = {"checkpoint_at_end": True, **raw}
        try:
            CheckpointConfig(**resolved)
        except (ValueError, TypeError) as error:
            raise self.fail((name, "checkpoint_config"), _first_line(error)) from None
        return resolved

    # -- RLlib's own checks ------------------------------------------------------------------

    def rllib_validate(self, name: str, default_config, config: dict) -> None:
        """Runs ``AlgorithmConfig.validate()`` on the first point of the grid, quietly.

        The first grid point stands for all: validating every point could build many envs.
        """
        representative = _first_grid_point(config)
        algorithm_config = copy.deepcopy(default_config)
        try:
            with _quiet_rllib():
                algorithm_config.update_from_dict(representative)
                algorithm_config.validate()
        except Exception as error:  # noqa: BLE001 -- any refusal by RLlib is a config fault
            raise self.fail((name, "config"), f"RLlib refuses it: {_first_line(error)}") from None


def experiment_from_config(
    algorithm_config,
    stop: Mapping[str, float],
    *,
    name: str,
    source: str,
    checkpoint_config: Mapping[str, Any] | None = None,
    overrides: Overrides | None = None,
) -> Experiment:
    """An :class:`Experiment` from a Python ``AlgorithmConfig`` (a tuned-example script), checked
    like a file entry where the file format can say the same thing.

    Args:
        algorithm_config: The algorithm's config object; its ``algo_class`` must be registered
            with Tune (every RLlib algorithm and, after ``import rllib_altruism``, ours).
        stop: Tune stop criteria.
        name: The experiment name (the results folder).
        source: What to name in errors (the script's path).
        checkpoint_config: Keyword arguments of ``ray.tune.CheckpointConfig``
            (``checkpoint_at_end`` defaults to true, as in a file).
        overrides: Command-line overrides; ``config`` is checked key by key as in a file.

    Raises:
        ExperimentFileError: On the first fault found.
    """
    overrides = overrides or Overrides()
    checker = _Checker(source, {}, overrides)
    run = _registered_name(algorithm_config.algo_class)
    if run is None:
        raise checker.fail(
            (name,), f"{algorithm_config.algo_class.__name__} is not registered with Ray Tune"
        )
    default_config = algorithm_config.algo_class.get_default_config()
    algorithm_config = algorithm_config.copy(copy_frozen=False)
    if overrides.config:
        override = copy.deepcopy(overrides.config)
        checker.config_keys((name, "config"), override, default_config)
        current = algorithm_config.to_dict()
        merged = {
            key: deep_merge(current[key], value)
            if isinstance(current.get(key), dict) and isinstance(value, dict)
            else value
            for key, value in override.items()
        }
        with _quiet_rllib():
            algorithm_config.update_from_dict(merged)
    env = algorithm_config.env
    if not isinstance(env, str):
        raise checker.fail((name, "config", "env"), f"must be an env name, got {_describe(env)}")
    fault = unknown_env_fault(env)
    if fault:
        raise checker.fail((name, "config", "env"), fault)
    checker.env_config(name, env, algorithm_config.env_config)
    stop = dict(overrides.stop if overrides.stop is not None else stop)
    checker.stop_criteria(name, stop)
    try:
        with _quiet_rllib():
            algorithm_config.validate()
    except Exception as error:  # noqa: BLE001 -- any refusal by RLlib is a config fault
        raise checker.fail((name, "config"), f"RLlib refuses it: {_first_line(error)}") from None
    return Experiment(
        name=name,
        source=source,
        run=run,
        env=env,
        stop=stop,
        # What Tuner(param_space=algorithm_config) would pass on: the full old-style dict.
        config=algorithm_config.to_dict(),
        checkpoint_config=checker.checkpoint_config(name, dict(checkpoint_config or {})),
        num_samples=overrides.num_samples or 1,
        storage_path=_absolute_storage_path(overrides.storage_path),
    )


def _registered_name(algorithm_class: type) -> str | None:
    """The name Tune's registry knows ``algorithm_class`` by, or None."""
    from ray.tune.error import TuneError
    from ray.tune.registry import get_trainable_cls

    for name in [algorithm_class.__name__, *_known_algorithm_names()]:
        try:
            with _quiet_rllib():
                if get_trainable_cls(name) is algorithm_class:
                    return name
        except TuneError:
            continue
    return None


def trial_resources(experiment: Experiment) -> dict[str, float]:
    """What one trial of ``experiment`` asks Ray for (``{"CPU": 3.0}``...): the algorithm's own
    ``default_resource_request`` of the first grid point."""
    from ray.tune.registry import get_trainable_cls

    with _quiet_rllib():
        algorithm_class = get_trainable_cls(experiment.run)
        request = algorithm_class.default_resource_request(_first_grid_point(experiment.config))
    required = getattr(request, "required_resources", request)
    return {name: float(amount) for name, amount in dict(required).items() if amount}


# ---------------------------------------------------------------------------------------------
# Environments
# ---------------------------------------------------------------------------------------------


def unknown_env_fault(env: str) -> str | None:
    """Why RLlib could not make ``env``, or None if it can (as far as can be told unstarted).

    Mirrors ``Algorithm._get_env_id_and_creator``: a Tune-registered name, else a
    ``module.Class`` path, else a Gymnasium id (``module:Id`` imports ``module`` first).
    Nothing is imported here: module paths are only looked up.
    """
    from ray.tune.registry import ENV_CREATOR, _global_registry

    if _global_registry.contains(ENV_CREATOR, env):
        return None
    import gymnasium

    if ":" in env:
        module = env.split(":", 1)[0]
        if _module_exists(module):
            return None
        return f"unknown env {env!r}: no module {module!r} to import it from"
    if env in gymnasium.envs.registry:
        return None
    if "." in env:
        module = env.rsplit(".", 1)[0]
        if _module_exists(module):
            return None
        return f"unknown env {env!r}: no module {module!r} for this class path"
    names = list(gymnasium.envs.registry) + list(ENV_CONFIG_TARGETS)
    return (
        f"unknown env {env!r}: not registered with Ray Tune (import the package that registers "
        f"it) nor a Gymnasium id{_did_you_mean(env, names)}"
    )


@contextlib.contextmanager
def _quiet_rllib():
    """Silences RLlib's notices and Gymnasium's warnings while checking a config: they are
    about Ray's own defaults, and an error must stay one line on stderr."""
    rllib_logger = logging.getLogger("ray.rllib")
    previous_level = rllib_logger.level
    rllib_logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        rllib_logger.setLevel(previous_level)


def _module_exists(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def _constructor_parameters(target: str) -> dict[str, inspect.Parameter] | None:
    """Keyword parameters of ``module:attribute``, following a ``**kwargs``-only factory to the
    class it returns (``parallel_env(**kwargs) -> FreeformReconfigEnv``)."""
    module_name, attribute = target.split(":")
    try:
        constructor = getattr(importlib.import_module(module_name), attribute)
    except (ImportError, AttributeError):
        return None
    for _ in range(2):
        try:
            signature = inspect.signature(constructor)
        except (TypeError, ValueError):
            return None
        parameters = {
            name: p
            for name, p in signature.parameters.items()
            if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
        }
        takes_any = any(p.kind == p.VAR_KEYWORD for p in signature.parameters.values())
        if not takes_any:
            return parameters
        returned = signature.return_annotation
        if parameters or not inspect.isclass(returned):
            return None
        constructor = returned
    return None


# ---------------------------------------------------------------------------------------------
# What an AlgorithmConfig accepts
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _ValueSpec:
    """What one setting accepts, as a set of value tags (None: anything)."""

    accepts: frozenset[str] | None
    default_words: str
    deprecated: bool = False
    read_only: bool = False

    @classmethod
    def from_default(cls, default: Any, annotation: Any = inspect.Parameter.empty) -> _ValueSpec:
        text = _annotation_text(annotation)
        words = type(default).__name__
        if isinstance(default, bool):
            accepts = {"bool"}
        elif isinstance(default, (int, float)):
            accepts = {"number"}
            if re.search(r"\b(List|list|Tuple|tuple|Sequence)\b|Schedule\b", text):
                accepts.add("list")  # a schedule: [[timestep, value], ...]
            if re.search(r"\bstr\b", text):
                accepts.add("str")  # e.g. evaluation_duration: "auto"
            if re.search(r"\b(Dict|dict|Mapping)\b", text):
                accepts.add("dict")  # e.g. initial_alpha: one number, or one per module id
        elif isinstance(default, str):
            accepts = {"str"}
            if default == "auto" or re.search(r"\b(int|float)\b", text):
                accepts.add("number")  # "auto" or a number (num_cpus_per_learner ...)
        elif isinstance(default, (list, tuple)):
            accepts = {"list"}
        elif isinstance(default, dict):
            accepts = {"dict"}
        elif default is None or default is inspect.Parameter.empty:
            return cls(accepts=_tags_from_annotation(text), default_words="None")
        elif dataclasses.is_dataclass(default) and not inspect.isclass(default):
            accepts = {"dict", "object"}  # RLlib takes the dataclass or a dict of its fields
        elif inspect.isclass(default) or callable(default):
            accepts = {"object"}
            words = f"default {getattr(default, '__qualname__', words)}"
        else:
            return cls(accepts=None, default_words=words)
        return cls(accepts=frozenset(accepts), default_words=words)


def _tags_from_annotation(text: str) -> frozenset[str] | None:
    """Tags from a plain annotation (``int``, ``str | None`` ...); None if not plain."""
    if not text or re.search(r"Callable|Type\[|type\[|Any\b", text):
        return None
    accepts = set()
    if re.search(r"\bbool\b", text):
        accepts.add("bool")
    if re.search(r"\b(int|float)\b", text):
        accepts.add("number")
    if re.search(r"\bstr\b", text):
        accepts.add("str")
    if re.search(r"\b(List|list|Tuple|tuple|Sequence)\b", text):
        accepts.add("list")
    if re.search(r"\b(Dict|dict|Mapping)\b", text):
        accepts.add("dict")
    known = re.sub(
        r"\b(bool|int|float|str|List|list|Tuple|tuple|Sequence|Dict|dict|Mapping|Optional|"
        r"Union|None|NoneType|typing|collections|abc)\b|[\[\]|,.\s'\"]",
        "",
        text,
    )
    return frozenset(accepts) if accepts and not known else None


def _annotation_text(annotation: Any) -> str:
    if annotation is inspect.Parameter.empty:
        return ""
    return annotation if isinstance(annotation, str) else str(annotation)


def _config_key_table(default_config) -> dict[str, _ValueSpec]:
    """Every attribute an old-style config dict may set on this AlgorithmConfig class."""
    annotations = _builder_annotations(type(default_config))
    table: dict[str, _ValueSpec] = {}
    for attribute, default in vars(default_config).items():
        if attribute in ("algo_class", "_is_frozen"):
            continue
        annotation = annotations.get(attribute, annotations.get(attribute.lstrip("_")))
        spec = _ValueSpec.from_default(default, annotation or inspect.Parameter.empty)
        if default is _DEPRECATED_VALUE and isinstance(default, int):
            spec = dataclasses.replace(spec, deprecated=True)
        table[attribute] = spec
    for name, member in inspect.getmembers(type(default_config)):
        if not isinstance(member, property) or name.startswith("_") or name in table:
            continue
        if member.fset is None:
            # A read-only view of a private attribute (model_config -> _model_config) is
            # settable through the attribute; other read-only properties are computed.
            if f"_{name}" not in table:
                table[name] = _ValueSpec(accepts=None, default_words="computed", read_only=True)
            continue
        try:
            default = getattr(default_config, name)
        except Exception:  # noqa: BLE001 -- some properties need a built config to read
            default = None
        table[name] = _ValueSpec.from_default(default, annotations.get(name, inspect._empty))
    return table


def _translate_config_key(default_config, key: str) -> str | Exception:
    """The attribute ``update_from_dict`` sets for ``key``, or the error RLlib raises for it."""
    try:
        attribute = default_config._translate_special_keys(key, warn_deprecated=True)
    except Exception as error:  # noqa: BLE001 -- RLlib's refusal of a removed key
        return error
    if attribute == "multiagent":
        return "policies"  # legacy nested form; update_from_dict spreads it over multi_agent()
    readonly = getattr(type(default_config), attribute, None)
    if isinstance(readonly, property) and readonly.fset is None:
        if f"_{attribute}" in vars(default_config):
            return f"_{attribute}"
    return attribute


def _builder_annotations(config_class: type) -> dict[str, Any]:
    """Annotations of the keyword arguments of the config builders (``training(lr=...)``),
    most derived class first."""
    annotations: dict[str, Any] = {}
    for klass in config_class.__mro__:
        for name, member in vars(klass).items():
            if name.startswith("_") or not inspect.isfunction(member):
                continue
            try:
                parameters = inspect.signature(member).parameters.values()
            except (TypeError, ValueError):
                continue
            for parameter in parameters:
                if parameter.kind == parameter.KEYWORD_ONLY:
                    annotations.setdefault(parameter.name, parameter.annotation)
    return annotations


def _public_config_keys(table: dict[str, _ValueSpec]) -> list[str]:
    return [key for key, spec in table.items() if not spec.deprecated and not key.startswith("_")]


def _known_algorithm_names() -> list[str]:
    from ray.rllib.algorithms.registry import ALGORITHMS
    from ray.tune.registry import TRAINABLE_CLASS, _global_registry

    from rllib_altruism import ALGORITHMS as OURS

    return list(ALGORITHMS) + [n for n in OURS if _global_registry.contains(TRAINABLE_CLASS, n)]


# ---------------------------------------------------------------------------------------------
# Small helpers
# ---------------------------------------------------------------------------------------------


def deep_merge(base: dict, override: Mapping) -> dict:
    """``base`` with ``override`` merged in: mappings merge key by key, anything else (a grid
    search included) replaces. Neither argument is modified."""
    merged = copy.deepcopy(base)
    for key, value in override.items():
        current = merged.get(key)
        if (
            isinstance(current, dict)
            and isinstance(value, Mapping)
            and _GRID_SEARCH not in current
            and _GRID_SEARCH not in value
        ):
            merged[key] = deep_merge(current, value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def _first_grid_point(value: Any) -> Any:
    if isinstance(value, dict):
        if _GRID_SEARCH in value and isinstance(value[_GRID_SEARCH], list):
            return _first_grid_point(value[_GRID_SEARCH][0])
        return {key: _first_grid_point(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_first_grid_point(item) for item in value]
    return value


def _has_path(mapping: Any, path: tuple) -> bool:
    for key in path:
        if not isinstance(mapping, Mapping) or key not in mapping:
            return False
        mapping = mapping[key]
    return bool(path)


def _absolute_storage_path(path: str | None) -> str | None:
    if path is None or "://" in path:
        return path
    return os.path.abspath(os.path.expanduser(path))


def _value_tags(value: Any) -> set[str]:
    """The kinds of a YAML/JSON value, in the vocabulary of :class:`_ValueSpec`."""
    if value is None:
        return {"none"}
    if isinstance(value, bool):
        return {"bool"}
    if isinstance(value, int):
        return {"int", "number"}
    if isinstance(value, float):
        return {"number"}
    if isinstance(value, str):
        return {"str"}
    if isinstance(value, (list, tuple)):
        return {"list"}
    if isinstance(value, dict):
        return {"dict"}
    return {type(value).__name__}


_TAG_WORDS = {
    "bool": "true or false",
    "int": "a whole number",
    "number": "a number",
    "str": "a string",
    "list": "a list",
    "dict": "a mapping",
    "none": "null",
}


def _describe_tags(tags: frozenset[str] | set[str]) -> str:
    ordered = [_TAG_WORDS[t] for t in _TAG_WORDS if t in tags and t != "none"]
    return " or ".join(ordered) if ordered else "null"


def _describe(value: Any) -> str:
    kind = {
        bool: "a boolean",
        int: "a whole number",
        float: "a number",
        str: "a string",
        list: "a list",
        dict: "a mapping",
        type(None): "null",
    }.get(type(value), type(value).__name__)
    shown = repr(value)
    if len(shown) > 40:
        shown = shown[:37] + "..."
    return kind if value is None else f"{shown} ({kind})"


def _did_you_mean(word: str, candidates) -> str:
    matches = difflib.get_close_matches(str(word), [str(c) for c in candidates], n=1, cutoff=0.6)
    return f"; did you mean {matches[0]!r}?" if matches else ""


def _dotted(path: tuple) -> str:
    text = ""
    for part in path:
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            text += ("." if text else "") + str(part)
    return text


def _first_line(error: BaseException) -> str:
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return lines[0] if lines else type(error).__name__

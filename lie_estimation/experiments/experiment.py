"""The experiment file (YAML, schema in ``docs/evaluate.md``): parsing, validation, and expansion into tasks.

Every check happens here, before any work starts: a missing bag or map, an unknown key, a parameter value that
:class:`~lie_estimation.pipelines.replay.ReplayParams` refuses, a glob matching nothing, a simulator block the simulator
refuses. Each error is one line naming the experiment file and the entry (``runs[1].map``, ``grid.lag``, ...).

A task is one (bag, parameter set) pair; a simulator block contributes one bag per seed. Its key is the SHA-256 of
what decides its result: the estimator and its options, the bag's content identity (:func:`content_identity`), the
map's, the merged parameters, the simulator configuration and the package version. A rerun finds a stored result
under the same key and skips the task; change any of these and the task runs again.
"""

from __future__ import annotations

import dataclasses
import glob as _glob
import hashlib
import itertools
import json
import os
from pathlib import Path
from typing import Any, Optional

from .. import __version__
from ..io.yamlio import YAMLInputError, load_yaml
from ..pipelines.params import ReplayParams
from ..pipelines.simulate import SimulationConfig

__all__ = ["ExperimentError", "ESTIMATORS", "Source", "ParameterSet", "Task", "Experiment", "load_experiment",
           "content_identity", "DEFAULT_METRICS"]

ESTIMATORS: dict[str, frozenset] = {
    # name: the options it takes in `estimator: {name: ..., <option>: ...}`
    "replay": frozenset(),
    "smooth": frozenset({"calibrate", "solver", "max_iterations", "mode"}),
}
"""The estimators a task can run (:func:`lie_estimation.experiments.runner.run_task` dispatches on the name)."""

DEFAULT_METRICS = ("ate_position_rmse_m", "ate_rotation_rmse_rad", "final_position_m", "nees_mean", "nis_mean")
"""The metric columns of ``summary.csv`` when the experiment names none (keys of a task's ``metrics``)."""

_TOP_KEYS = {"estimator", "runs", "grid", "parameter_sets", "params", "metrics", "name"}
_RUN_KEYS = {"bag", "map", "params", "name", "simulate"}
_FULL_HASH_BYTES = 64 << 20
_EDGE_BYTES = 1 << 20


class ExperimentError(ValueError):
    """A problem with the experiment file, as one line naming the file and the entry."""


@dataclasses.dataclass(frozen=True)
class Source:
    """One bag of the experiment: a file/rosbag2 directory (or fsspec URL), or one seed of a simulator block."""

    name: str
    """Shown in the report: the path as written (relative to the experiment file), or ``sim:<scenario>-...``."""
    bag: Optional[str] = None
    map: Optional[str] = None
    params_file: Optional[str] = None
    simulation: Optional[dict] = None
    """SimulationConfig keyword arguments (with ``seed``), for a simulated bag."""
    block: Optional[str] = None
    """The simulator block's name (the seeds of one block form a Monte Carlo set), None for a recorded bag."""


@dataclasses.dataclass(frozen=True)
class ParameterSet:
    label: str
    """``default`` or ``key=value,key=value`` (sorted keys): the ``params`` column of the report."""
    values: dict


@dataclasses.dataclass(frozen=True)
class Task:
    """One unit of work: an estimator on one bag with one parameter set. Picklable (it travels to the workers)."""

    key: str
    estimator: str
    options: dict
    source: Source
    param_set: str
    params: dict
    """The merged parameters (experiment ``params``, then the run's params file, then the parameter set)."""


@dataclasses.dataclass
class Experiment:
    path: Path
    name: str
    estimator: str
    options: dict
    sources: list[Source]
    parameter_sets: list[ParameterSet]
    base_params: dict
    metrics: tuple[str, ...]

    def tasks(self) -> list[Task]:
        """Every (source, parameter set) pair in file order (sources outer), keyed; identities are computed here."""
        out = []
        identities: dict[str, Any] = {}

        def ident(path: Optional[str]) -> Any:
            if path is None:
                return None
            if path not in identities:
                identities[path] = content_identity(path)
            return identities[path]

        for src in self.sources:
            run_params = dict(self.base_params)
            if src.params_file is not None:
                run_params.update(_read_params_file(src.params_file, self.path))
            for ps in self.parameter_sets:
                params = {**run_params, **ps.values}
                what = {
                    "version": __version__,
                    "estimator": self.estimator,
                    "options": self.options,
                    "bag": ident(src.bag),
                    "map": ident(src.map),
                    "simulation": src.simulation,
                    "params": params,
                }
                key = hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()[:32]
                out.append(Task(key, self.estimator, self.options, src, ps.label, params))
        return out


def content_identity(path: str) -> dict:
    """What identifies a bag's (or map's) content without trusting its name or mtime.

    A file up to 64 MiB: its size and SHA-256. A larger one: its size and the SHA-256 of its first and last MiB (a
    recording differs in its last chunk and its summary section, which MCAP writes at the end). A rosbag2 directory:
    the identities of its files by name. An fsspec URL: what its filesystem reports (size, ETag/checksum, mtime).
    """
    if "://" in path:
        import fsspec

        fs, p = fsspec.core.url_to_fs(path)
        info = fs.info(p)
        return {k: str(v) for k, v in sorted(info.items()) if k in ("size", "ETag", "etag", "checksum", "md5", "mtime",
                                                                      "LastModified", "last_modified", "crc32c")}
    p = Path(path)
    if p.is_dir():
        return {f.name: content_identity(str(f)) for f in sorted(p.iterdir()) if f.is_file()}
    size = p.stat().st_size
    h = hashlib.sha256()
    with open(p, "rb") as f:
        if size <= _FULL_HASH_BYTES:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        else:
            h.update(f.read(_EDGE_BYTES))
            f.seek(size - _EDGE_BYTES)
            h.update(f.read(_EDGE_BYTES))
    return {"size": size, "sha256" if size <= _FULL_HASH_BYTES else "sha256_head_tail": h.hexdigest()}


def _fmt_value(v: Any) -> str:
    return json.dumps(v, separators=(",", ":")) if isinstance(v, (list, dict)) else str(v)


def _label(values: dict) -> str:
    return ",".join(f"{k}={_fmt_value(values[k])}" for k in sorted(values)) or "default"


def _load(path: Path, what: str) -> Any:
    """The project's one YAML loader (:mod:`lie_estimation.io.yamlio`: safe, YAML 1.2 numbers, no duplicate keys),
    its one-line errors (file, line, key) as ExperimentError."""
    try:
        return load_yaml(path, what)[0]
    except YAMLInputError as e:
        raise ExperimentError(str(e)) from None


def _read_params_file(path: str, experiment: Path) -> dict:
    if not Path(path).is_file():
        raise ExperimentError(f"{experiment}: params file not found: {path}")
    data = _load(Path(path), "params file") or {}
    if not isinstance(data, dict):
        raise ExperimentError(f"{path}: expected a mapping of parameter names to values")
    return data


def load_experiment(path: str | os.PathLike) -> Experiment:
    """Read and validate an experiment file; raises :class:`ExperimentError` (one line) on any problem."""
    path = Path(path)
    if not path.is_file():
        raise ExperimentError(f"experiment file not found: {path}")
    doc = _load(path, "experiment file")
    if not isinstance(doc, dict):
        raise ExperimentError(f"{path}: expected a mapping with at least 'runs'")
    unknown = sorted(set(doc) - _TOP_KEYS)
    if unknown:
        raise ExperimentError(f"{path}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(_TOP_KEYS))}")
    base = path.resolve().parent

    estimator, options = _estimator(doc.get("estimator", "replay"), path)
    base_params = doc.get("params") or {}
    if isinstance(base_params, str):
        base_params = _read_params_file(str(_resolve(base_params, base)), path)
    if not isinstance(base_params, dict):
        raise ExperimentError(f"{path}: params: expected a mapping or the path of a params YAML file")

    runs = doc.get("runs")
    if not isinstance(runs, list) or not runs:
        raise ExperimentError(f"{path}: runs: expected a non-empty list of {{bag, map}} or {{simulate}} entries")
    sources: list[Source] = []
    for i, run in enumerate(runs):
        sources.extend(_sources(run, f"runs[{i}]", path, base, estimator, options))
    names = [s.name for s in sources]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ExperimentError(f"{path}: bag(s) listed more than once: {', '.join(dup)}")

    sets = _parameter_sets(doc.get("grid"), doc.get("parameter_sets"), path)
    metrics = doc.get("metrics", DEFAULT_METRICS)
    if not isinstance(metrics, (list, tuple)) or not all(isinstance(m, str) for m in metrics):
        raise ExperimentError(f"{path}: metrics: expected a list of metric names (e.g. {', '.join(DEFAULT_METRICS)})")
    exp = Experiment(path.resolve(), str(doc.get("name") or path.stem), estimator, options, sources, sets,
                     base_params, tuple(metrics))
    _check_params(exp)
    return exp


def _resolve(p: str, base: Path) -> Path | str:
    if "://" in p:
        return p
    q = Path(os.path.expanduser(p))
    return q if q.is_absolute() else base / q


def _estimator(spec: Any, path: Path) -> tuple[str, dict]:
    if isinstance(spec, str):
        name, options = spec, {}
    elif isinstance(spec, dict) and isinstance(spec.get("name"), str):
        options = {k: v for k, v in spec.items() if k != "name"}
        name = spec["name"]
    else:
        raise ExperimentError(f"{path}: estimator: expected a name ({', '.join(ESTIMATORS)}) or {{name: ..., ...}}")
    if name not in ESTIMATORS:
        raise ExperimentError(f"{path}: estimator: unknown {name!r}; known: {', '.join(ESTIMATORS)}")
    bad = sorted(set(options) - ESTIMATORS[name])
    if bad:
        known = ", ".join(sorted(ESTIMATORS[name])) or "none"
        raise ExperimentError(f"{path}: estimator: {name} takes no option(s) {', '.join(bad)} (known: {known})")
    if options.get("solver", "lm") not in ("gn", "lm"):
        raise ExperimentError(f"{path}: estimator.solver must be gn or lm, got {options['solver']!r}")
    mi = options.get("max_iterations", 1)
    if isinstance(mi, bool) or not isinstance(mi, int) or mi < 1:
        raise ExperimentError(f"{path}: estimator.max_iterations must be an integer >= 1, got {mi!r}")
    return name, options


def _sources(run: Any, where: str, path: Path, base: Path, estimator: str, options: dict) -> list[Source]:
    if not isinstance(run, dict):
        raise ExperimentError(f"{path}: {where}: expected a mapping {{bag: ..., map: ...}} or {{simulate: {{...}}}}")
    unknown = sorted(set(run) - _RUN_KEYS)
    if unknown:
        raise ExperimentError(f"{path}: {where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(_RUN_KEYS))}")
    if run.get("params") is not None:
        if not isinstance(run["params"], str):
            raise ExperimentError(f"{path}: {where}.params: expected the path of a params YAML file")
    if ("bag" in run) == ("simulate" in run):
        raise ExperimentError(f"{path}: {where}: give exactly one of 'bag' and 'simulate'")
    if "simulate" in run:
        return _simulated(run, where, path, base)
    bag = run["bag"]
    if not isinstance(bag, str) or not bag:
        raise ExperimentError(f"{path}: {where}.bag: expected a path, a glob or a URL")
    map_spec = run.get("map")
    if map_spec is None and not (estimator == "smooth"):
        raise ExperimentError(f"{path}: {where}.map: required for estimator {estimator} (the landmark map YAML)")
    if map_spec is not None and not isinstance(map_spec, str):
        raise ExperimentError(f"{path}: {where}.map: expected a path")
    resolved = _resolve(bag, base)
    if isinstance(resolved, Path) and any(c in bag for c in "*?["):
        matches = sorted(_glob.glob(str(resolved)))
        if not matches:
            raise ExperimentError(f"{path}: {where}.bag: the glob {bag} matches nothing (relative to {base})")
        bags = [Path(m) for m in matches]  # one map for all of them unless it names {stem}: one mapped site
    else:
        bags = [resolved]
    out = []
    for b in bags:
        stem = Path(str(b)).name.removesuffix(".mcap")
        fill = {"stem": stem, "name": Path(str(b)).name}

        def sub(s: Optional[str], key: str) -> Optional[str]:
            if s is None:
                return None
            try:
                return str(_resolve(s.format(**fill), base))
            except (KeyError, IndexError, ValueError):
                raise ExperimentError(f"{path}: {where}.{key}: only {{stem}} and {{name}} may be substituted in {s!r}") from None

        m = sub(map_spec, "map")
        params_file = sub(run.get("params"), "params")
        if isinstance(b, Path):
            if not b.exists():
                raise ExperimentError(f"{path}: {where}.bag: not found: {b}")
            if b.is_dir() and not (b / "metadata.yaml").exists() and not any(b.glob("*.mcap")):
                raise ExperimentError(f"{path}: {where}.bag: {b} is a directory but not a rosbag2 directory")
        for p, key in ((m, "map"), (params_file, "params")):
            if p is not None and "://" not in p and not Path(p).is_file():
                raise ExperimentError(f"{path}: {where}.{key}: not found: {p}")
        name = run.get("name") if len(bags) == 1 and run.get("name") else _display(b, base)
        out.append(Source(str(name), str(b), m, params_file))
    return out


def _display(b: Path | str, base: Path) -> str:
    if isinstance(b, str):
        return b
    try:
        return str(b.relative_to(base))
    except ValueError:
        return str(b)


def _simulated(run: dict, where: str, path: Path, base: Path) -> list[Source]:
    block = run["simulate"]
    if not isinstance(block, dict):
        raise ExperimentError(f"{path}: {where}.simulate: expected a mapping (scenario, group, duration, seeds, ...)")
    if "map" in run:
        raise ExperimentError(f"{path}: {where}: a simulated run brings its own map; remove 'map'")
    block = dict(block)
    seeds = block.pop("seeds", [block.pop("seed", 0)])
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        if seeds < 1:
            raise ExperimentError(f"{path}: {where}.simulate.seeds: a count must be >= 1, got {seeds}")
        seeds = list(range(seeds))
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise ExperimentError(f"{path}: {where}.simulate.seeds: expected a count or a list of integers")
    if len(set(seeds)) != len(seeds):
        raise ExperimentError(f"{path}: {where}.simulate.seeds: a seed is listed twice")
    known = {f.name for f in dataclasses.fields(SimulationConfig)} - {"seed"}
    unknown = sorted(set(block) - known)
    if unknown:
        raise ExperimentError(f"{path}: {where}.simulate: unknown key(s) {', '.join(unknown)}; known: "
                              f"seeds, {', '.join(sorted(known))}")
    try:
        cfg = SimulationConfig(**block)
        cfg.validate()
    except (TypeError, ValueError) as e:
        raise ExperimentError(f"{path}: {where}.simulate: {' '.join(str(e).split())}") from None
    params_file = run.get("params")
    if params_file is not None:
        params_file = str(_resolve(params_file, base))
        if not Path(params_file).is_file():
            raise ExperimentError(f"{path}: {where}.params: not found: {params_file}")
    prefix = run.get("name") or f"sim:{cfg.scenario}-{cfg.group}-{cfg.duration:g}s"
    full = dataclasses.asdict(cfg)
    return [Source(f"{prefix}-seed{s}", None, None, params_file, {**full, "seed": s}, prefix) for s in seeds]


def _parameter_sets(grid: Any, sets: Any, path: Path) -> list[ParameterSet]:
    combos: list[dict] = [{}]
    if sets is not None:
        if not isinstance(sets, list) or not sets or not all(isinstance(s, dict) for s in sets):
            raise ExperimentError(f"{path}: parameter_sets: expected a non-empty list of mappings of params keys")
        combos = [dict(s) for s in sets]
    if grid is not None:
        if not isinstance(grid, dict) or not grid:
            raise ExperimentError(f"{path}: grid: expected a mapping of params keys to lists of values")
        for k, v in grid.items():
            if not isinstance(v, list) or not v:
                raise ExperimentError(f"{path}: grid.{k}: expected a non-empty list of values")
        keys = list(grid)
        points = [dict(zip(keys, vals)) for vals in itertools.product(*(grid[k] for k in keys))]
        clash = sorted({k for c in combos for k in c} & set(keys))
        if clash:
            raise ExperimentError(f"{path}: key(s) {', '.join(clash)} in both grid and parameter_sets")
        combos = [{**c, **p} for c in combos for p in points]
    out, seen = [], set()
    for c in combos:
        label = _label(c)
        if label in seen:
            raise ExperimentError(f"{path}: the parameter set {label} is listed twice")
        seen.add(label)
        out.append(ParameterSet(label, c))
    return out


def _check_params(exp: Experiment) -> None:
    """Build ReplayParams for every (run params file, parameter set) now, so a bad value stops the run before it starts."""
    checked = set()
    for src in exp.sources:
        run_params = dict(exp.base_params)
        if src.params_file is not None:
            run_params.update(_read_params_file(src.params_file, exp.path))
        for ps in exp.parameter_sets:
            where = f"{exp.path}: parameter set {ps.label}" + (f" with {src.params_file}" if src.params_file else "")
            if (src.params_file, ps.label) in checked:
                continue
            checked.add((src.params_file, ps.label))
            try:
                ReplayParams.from_dict({**run_params, **ps.values}, source=where)
            except ValueError as e:
                raise ExperimentError(" ".join(str(e).split())) from None

"""The sweep file (``ampo_jax.sweep``'s docstring shows one) and its cells: ``load`` reads and checks
it and resolves every cell's config; a cell the ``[vmap]`` table applies to is a vmapped study whose
points are cells of their own in the summary and the figures."""

from __future__ import annotations

import dataclasses
import tomllib
from typing import Any, Optional

from ampo_jax import config as config_lib
from ampo_jax import envs, executors, rundir
from ampo_jax import study as study_lib

SIZES = ("full", "smoke")
_KEYS = {"description", "envs", "algos", "seeds", "seed", "preset", "epochs", "set", "env_set", "variants",
         "vmap", "cluster", "smoke"}
_VARIANT_KEYS = {"name", "set", "algos", "envs"}
_VMAP_KEYS = {"mode", "algos", "envs"}  # the [vmap] table's keys besides the vmapped ones


class SweepError(ValueError):
    """A bad sweep file or output folder; one line for the user."""


@dataclasses.dataclass(frozen=True)
class Cell:
    name: str  # its folder in the sweep's output
    label: str  # its curve in the figures: the algo, and the variant if there is one
    variant: str
    config: config_lib.Config  # a study's: its first point's
    study: Optional[study_lib.Study] = None  # a vmapped study: its points train in one program
    points: tuple["Cell", ...] = ()  # a study's points, each a cell of the summary (OUT/<cell>/<label>/)


def result_cells(cells: list[Cell]) -> list[Cell]:
    """The cells with results of their own: each cell, or a study's points in its place."""
    return [point for cell in cells for point in (cell.points or (cell,))]


def _override_text(value: Any) -> str:
    """A TOML value as the text ``--set`` parses: lists become comma-separated numbers."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return ",".join(str(v) for v in value)
    return str(value)


def _overrides(path: str, where: str, table: Any) -> dict:
    if not isinstance(table, dict):
        raise SweepError(f"{path}: {where} must be a table of config fields, got {table!r}")
    return {key: _override_text(value) for key, value in table.items()}


def _name_list(path: str, key: str, value: Any, allowed) -> list:
    if not isinstance(value, list) or not value:
        raise SweepError(f"{path}: {key} must be a non-empty list, got {value!r}")
    for item in value:
        if item not in allowed:
            raise SweepError(f"{path}: unknown {key[:-1]} {item!r} in {key}; valid: {', '.join(allowed)}")
    return value


def load(path: str, size: str = "full") -> tuple[dict, list[Cell]]:
    """The sweep file's settings at ``size`` and its cells, every config resolved and validated."""
    if size not in SIZES:
        raise SweepError(f"unknown size {size!r}; valid: {', '.join(SIZES)}")
    try:
        with open(path, "rb") as f:
            spec = tomllib.load(f)
    except OSError as err:
        raise SweepError(f"cannot read sweep file {path!r}: {err.strerror}") from None
    except tomllib.TOMLDecodeError as err:
        raise SweepError(f"{path}: not valid TOML ({err})") from None
    unknown = sorted(set(spec) - _KEYS)
    if unknown:
        raise SweepError(f"{path}: unknown key {unknown[0]!r}; valid: {', '.join(sorted(_KEYS))}")
    smoke = spec.pop("smoke", {})
    if size == "smoke":
        if not smoke:
            raise SweepError(f"{path} has no [smoke] table, so it has no smoke size")
        bad = sorted(set(smoke) - (_KEYS - {"smoke"}))
        if bad:
            raise SweepError(f"{path}: unknown key {bad[0]!r} in [smoke]")
        spec.update(smoke)
    for key in ("envs", "algos"):
        if key not in spec:
            raise SweepError(f"{path}: {key} is required")
    try:
        spec["cluster"] = executors.check_cluster(path, spec.get("cluster", {}))
    except executors.ClusterError as err:
        raise SweepError(str(err)) from None
    env_names = _name_list(path, "envs", spec["envs"], envs.ENV_NAMES)
    algos = _name_list(path, "algos", spec["algos"], config_lib.ALGOS)
    common = _overrides(path, "set", spec.get("set", {}))
    env_set = spec.get("env_set", {})
    for env in env_set:
        if env not in envs.ENV_NAMES:
            raise SweepError(f"{path}: unknown env {env!r} in env_set; valid: {', '.join(envs.ENV_NAMES)}")
    variants = spec.get("variants", [{"name": ""}])
    for v in variants:
        bad = sorted(set(v) - _VARIANT_KEYS)
        if bad or "name" not in v:
            raise SweepError(f"{path}: a [[variants]] entry needs a name and may hold only "
                             f"{', '.join(sorted(_VARIANT_KEYS))}; got {sorted(v)}")
    vmap, vmap_algos, vmap_envs = _vmap_table(path, spec.get("vmap"), algos, env_names)
    cells, names = [], set()
    for env in env_names:
        for algo in algos:
            for v in variants:
                if algo not in v.get("algos", algos) or env not in v.get("envs", env_names):
                    continue
                overrides = dict(common, **_overrides(path, f"env_set.{env}", env_set.get(env, {})),
                                 **_overrides(path, f"the set of variant {v['name']!r}", v.get("set", {})))
                label = f"{algo} {v['name']}".strip()
                name = rundir.folder_name(f"{env}-{algo}" + (f"-{v['name']}" if v["name"] else ""))
                try:
                    cfg = config_lib.resolve(env, algo, spec.get("preset", "paper"), overrides,
                                             seeds=spec.get("seeds", 1), seed=spec.get("seed", 0),
                                             epochs=spec.get("epochs"))
                except config_lib.ConfigError as err:
                    raise SweepError(f"{path}: cell {name}: {err}") from None
                if name in names:
                    raise SweepError(f"{path}: two cells are both named {name!r}; give the variants distinct names")
                names.add(name)
                cell = Cell(name=name, label=label, variant=v["name"], config=cfg)
                if vmap is not None and algo in vmap_algos and env in vmap_envs:
                    cell = _study_cell(path, cell, vmap, overrides, spec)
                cells.append(cell)
    if not cells:
        raise SweepError(f"{path}: no cells (every variant's algos/envs exclude every env x algo)")
    return dict(spec, size=size), cells


def _vmap_table(path: str, table: Any, algos: list, env_names: list):
    """The [vmap] table's study (None without one) and the algos and envs it applies to."""
    if table is None:
        return None, algos, env_names
    if not isinstance(table, dict):
        raise SweepError(f"{path}: [vmap] must be a table of config keys and their values, got {table!r}")
    values = {k: v for k, v in table.items() if k not in _VMAP_KEYS}
    try:
        st = study_lib.make(values, table.get("mode"), f"{path}: [vmap]")
    except config_lib.ConfigError as err:
        raise SweepError(str(err)) from None
    try:
        study_lib.check_keys(st)
    except config_lib.ConfigError as err:
        raise SweepError(f"{path}: [vmap]: {str(err).removeprefix('--vmap ')}") from None
    return (st, _name_list(path, "vmap.algos", table.get("algos", algos), algos),
            _name_list(path, "vmap.envs", table.get("envs", env_names), env_names))


def _study_cell(path: str, cell: Cell, st: study_lib.Study, overrides: dict, spec: dict) -> Cell:
    """``cell`` as a vmapped study of ``st``: each point a cell in the study's folder."""
    cfg = cell.config
    try:
        study_lib.check_overrides(st, overrides, f"cell {cell.name}: set")
        configs = study_lib.resolve(st, lambda more: config_lib.resolve(
            cfg.env, cfg.algo, cfg.preset, dict(overrides, **more), seeds=cfg.seeds, seed=cfg.seed,
            epochs=spec.get("epochs")))
    except config_lib.ConfigError as err:
        raise SweepError(f"{path}: cell {cell.name}: [vmap]: {str(err).removeprefix('--vmap ')}") from None
    points = tuple(Cell(name=f"{cell.name}/{rundir.folder_name(label)}", label=f"{cell.label} {label}",
                        variant=f"{cell.variant} {label}".strip(), config=point_cfg)
                   for label, point_cfg in zip(st.labels(), configs))
    return dataclasses.replace(cell, config=configs[0], study=st, points=points)

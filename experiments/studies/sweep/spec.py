"""The sweep file: a base scene and axes of dotted scene keys, and the grid of points it names.

The sweep file (TOML)::

    base = "phantom"              # a built-in scene name or a scene TOML (relative to this file)
    mode = "product"              # every combination; "zip": the i-th value of every axis
    set = ["camera.width=48"]     # optional: overrides of the base, before the axes
    [axes]                        # dotted scene keys -> lists of values
    "camera.beta_deg" = [0, 30, 60]
    "transfer.sigma_t" = [[0.0, 0.5, 2.0], [0.0, 1.0, 4.0]]
    "reference.spp" = [256]       # the reference's settings live under [reference] in the scene
    [labels]                      # optional: a name and one number per value, for tables, plots
    "transfer.sigma_t" = { name = "density scale", values = [1, 2] }
    [quick]                       # optional: what --quick changes besides the grid
    set = ["reference.spp=32"]

``--quick`` keeps the first and the last value of every axis (``2^k`` points of a product, two
of a zip) and applies ``[quick].set`` to the base.

Point identity: ``id`` is a SHA-256 (16 hex characters) of the base scene's content hash (after
``set``) and the point's parameters as written (canonical JSON), so it survives a restart, and
editing the sweep (adding a value to an axis) keeps the ids of the points it already had.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ivrom.budget import check_sweep_points
from ivrom.errors import InputError
from ivrom.scene import Scene, builtin_scenes, load_scene, scene_from_dict
from ivrom.volume import check_regular_file

if TYPE_CHECKING:
    pass

__all__ = ["Axis", "Point", "SweepSpec", "load_sweep", "point_scene"]

MODES = ("product", "zip")
_TOP_KEYS = {"base", "mode", "set", "axes", "labels", "quick", "rows"}


@dataclass(frozen=True)
class Axis:
    """One axis of the grid.

    Attributes
    ----------
    key : str
        A dotted scene key, ``TABLE.KEY``.
    values : tuple
        The values, as TOML gave them (lists stay lists), JSON-ready.
    name : str
        What tables and plots call the axis (default: the key).
    numbers : tuple of float or None
        One number per value for plots: ``[labels]``' values, else the value itself where it is
        a number, else ``None``.
    """

    key: str
    values: tuple[Any, ...]
    name: str
    numbers: tuple[float | None, ...]


@dataclass(frozen=True)
class Point:
    """One point of the grid.

    Attributes
    ----------
    index : int
        Its position in the grid's order.
    id : str
        Stable identity (see the module notes).
    params : dict
        Axis key → value.
    numbers : dict
        Axis key → the value's number for plots (or ``None``).
    """

    index: int
    id: str
    params: dict[str, Any]
    numbers: dict[str, float | None]

    def describe(self) -> str:
        """``key=value, …`` on one line, values in JSON."""
        return ", ".join(f"{k}={json.dumps(v)}" for k, v in self.params.items())


@dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep file.

    Attributes
    ----------
    name : str
        The file's stem.
    base : str
        The base scene as written.
    base_scene : Scene
        The base with the file's ``set`` overrides applied.
    mode : str
        ``product`` or ``zip``.
    axes : tuple of Axis
    overrides : tuple of str
        The ``set`` list.
    quick_overrides : tuple of str
        ``[quick].set``.
    quick : bool
        Whether this is the ``--quick`` version.
    rows : tuple of str
        Opt-in comparison rows (:data:`experiments.comparison.compare.EXTRA_ROWS`) every point runs
        besides the default ones (the file's ``rows = [...]``).
    """

    name: str
    base: str
    base_scene: Scene
    mode: str
    axes: tuple[Axis, ...]
    overrides: tuple[str, ...] = ()
    quick_overrides: tuple[str, ...] = ()
    quick: bool = False
    rows: tuple[str, ...] = ()

    def points(self) -> list[Point]:
        """Every point, in grid order (the last axis varies fastest in a product)."""
        base_hash = self.base_scene.content_hash()
        if not self.axes:
            combos: Iterable[tuple[int, ...]] = [()]
        elif self.mode == "product":
            combos = itertools.product(*(range(len(a.values)) for a in self.axes))
        else:
            combos = ((i,) * len(self.axes) for i in range(len(self.axes[0].values)))
        out = []
        for index, combo in enumerate(combos):
            params = {a.key: a.values[i] for a, i in zip(self.axes, combo, strict=True)}
            numbers = {a.key: a.numbers[i] for a, i in zip(self.axes, combo, strict=True)}
            out.append(Point(index, point_id(base_hash, params), params, numbers))
        return out

    def quick_version(self) -> SweepSpec:
        """The ``--quick`` sweep: each axis cut to its first and last value, ``[quick].set``
        applied to the base."""
        axes = tuple(
            dataclasses.replace(
                a,
                values=(a.values[0], a.values[-1]) if len(a.values) > 1 else a.values,
                numbers=(a.numbers[0], a.numbers[-1]) if len(a.numbers) > 1 else a.numbers,
            )
            for a in self.axes
        )
        base = (
            self.base_scene.with_overrides(self.quick_overrides)
            if self.quick_overrides
            else self.base_scene
        )
        return dataclasses.replace(self, axes=axes, base_scene=base, quick=True)

    def to_json(self) -> dict[str, Any]:
        """``sweep.json``: the spec, the base scene and every point with its id."""
        return {
            "name": self.name,
            "base": self.base,
            "base_hash": self.base_scene.content_hash(),
            "base_toml": self.base_scene.to_toml(),
            # Where the base scene's relative paths (volume.source) resolve: heldout and plot
            # read them from any folder.
            "base_dir": os.path.abspath(self.base_scene.base_dir),
            "mode": self.mode,
            "quick": self.quick,
            "rows": list(self.rows),
            "set": list(self.overrides) + (list(self.quick_overrides) if self.quick else []),
            "axes": [
                {"key": a.key, "name": a.name, "values": list(a.values), "numbers": list(a.numbers)}
                for a in self.axes
            ],
            "points": [
                {"index": p.index, "id": p.id, "params": p.params, "numbers": p.numbers}
                for p in self.points()
            ],
        }


def point_id(base_hash: str, params: dict[str, Any]) -> str:
    """The stable identity of a point: SHA-256 (hex, 16 chars) of the base hash and the params."""
    text = json.dumps({"base": base_hash, "params": params}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _scene_keys() -> dict[str, set[str]]:
    scene = Scene()
    return {
        f.name: {g.name for g in dataclasses.fields(getattr(scene, f.name))}
        for f in dataclasses.fields(Scene)
        if dataclasses.is_dataclass(getattr(scene, f.name))
    }


def _flat_key(key: str, where: str) -> str:
    """:func:`ivrom.scene.flat_key`, its error naming the sweep file's axis."""
    from ivrom.scene import flat_key

    try:
        return flat_key(key)
    except InputError as e:
        raise InputError(f"{where}: axis {key!r}: {e}") from None


def _check_key(key: str, where: str) -> tuple[str, str]:
    parts = key.split(".")
    known = _scene_keys()
    if len(parts) != 2 or not all(parts):
        raise InputError(f"{where}: axis {key!r} must be a dotted scene key TABLE.KEY")
    table, name = parts
    if table not in known:
        raise InputError(f"{where}: axis {key!r}: unknown table [{table}]")
    if name not in known[table]:
        raise InputError(f"{where}: axis {key!r}: unknown key {key}")
    return table, name


def _json_ready(value: Any, where: str) -> Any:
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError):
        raise InputError(f"{where}: values must be numbers, strings, booleans or lists") from None
    return value


def _string_list(raw: Any, where: str) -> tuple[str, ...]:
    if not isinstance(raw, list) or not all(isinstance(x, str) for x in raw):
        raise InputError(f'{where} must be a list of "TABLE.KEY=VALUE" strings')
    return tuple(raw)


def _parse_axes(raw: Any, labels: Any, where: str) -> tuple[Axis, ...]:
    if not isinstance(raw, dict):
        raise InputError(f"{where}: [axes] must be a table of dotted keys")
    if not isinstance(labels, dict):
        raise InputError(f"{where}: [labels] must be a table")
    extra = sorted(set(labels) - set(raw))
    if extra:
        raise InputError(f"{where}: [labels] names {extra[0]!r}, which is not an axis")
    axes = []
    for key, values in raw.items():
        if isinstance(values, dict):
            raise InputError(
                f'{where}: axis {key!r} is a table; quote dotted keys: "{key}.KEY" = [...]'
            )
        flat = _flat_key(key, where)
        _check_key(flat, where)
        if not isinstance(values, list) or not values:
            raise InputError(f"{where}: axis {key!r} must be a non-empty list of values")
        _json_ready(values, f"{where}: axis {key!r}")
        label = labels.get(key, {})
        if not isinstance(label, dict) or set(label) - {"name", "values"}:
            raise InputError(f"{where}: labels of {key!r} must be {{ name = ..., values = [...] }}")
        name = label.get("name", key)
        if not isinstance(name, str):
            raise InputError(f"{where}: labels of {key!r}: name must be a string")
        if "values" in label:
            numbers = label["values"]
            if (
                not isinstance(numbers, list)
                or len(numbers) != len(values)
                or not all(_is_number(x) for x in numbers)
            ):
                raise InputError(
                    f"{where}: labels of {key!r}: values must be {len(values)} numbers, one per "
                    "axis value"
                )
            numbers = [float(x) for x in numbers]
        else:
            numbers = [float(v) if _is_number(v) else None for v in values]
        axes.append(Axis(flat, tuple(values), name, tuple(numbers)))
    return tuple(axes)


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and check a sweep file.

    Raises
    ------
    InputError
        Unreadable or malformed TOML, an unknown top-level key, mode or scene key, axes of
        different lengths in ``zip`` mode, bad labels, or a base scene that does not load.
        (A *value* that makes a point's scene invalid is not an error here: that point fails
        alone when it runs.)
    """
    path = Path(path)
    where = f"sweep file {path}"
    try:
        check_regular_file(path, where)
        raw = tomllib.loads(path.read_text())
    except RecursionError:
        raise InputError(f"{where}: malformed TOML: nested too deeply") from None
    except FileNotFoundError:
        raise InputError(f"{where}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{where}: is a directory") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{where}: {getattr(e, 'strerror', None) or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{where}: malformed TOML: {e}") from None
    unknown = sorted(set(raw) - _TOP_KEYS)
    if unknown:
        raise InputError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(_TOP_KEYS)})")
    base = raw.get("base")
    if not isinstance(base, str) or not base:
        raise InputError(f"{where}: base must be a scene name or a scene TOML path")
    mode = raw.get("mode", "product")
    if mode not in MODES:
        raise InputError(f"{where}: mode must be one of {', '.join(MODES)}, got {mode!r}")
    overrides = _string_list(raw.get("set", []), f"{where}: set")
    quick = raw.get("quick", {})
    if not isinstance(quick, dict) or set(quick) - {"set"}:
        raise InputError(f"{where}: [quick] may hold only set = [...]")
    quick_overrides = _string_list(quick.get("set", []), f"{where}: [quick] set")
    axes = _parse_axes(raw.get("axes", {}), raw.get("labels", {}), where)
    rows = _extra_rows(raw.get("rows", []), where)
    if mode == "zip" and len({len(a.values) for a in axes}) > 1:
        lengths = ", ".join(f"{a.key}: {len(a.values)}" for a in axes)
        raise InputError(f"{where}: mode zip needs axes of one length ({lengths})")
    # Counted from the axes' lengths, before any point is listed.
    lengths = [len(a.values) for a in axes]
    n_points = math.prod(lengths) if mode == "product" else max(lengths, default=1)
    check_sweep_points(where, n_points)
    located = base
    if base not in builtin_scenes() and not Path(base).is_absolute():
        beside = path.parent / base
        located = str(beside) if beside.exists() else base
    try:
        scene = load_scene(located, overrides)
        if quick_overrides:
            scene.with_overrides(quick_overrides)
    except InputError as e:
        raise InputError(f"{where}: base: {e}") from None
    return SweepSpec(
        name=path.stem,
        base=base,
        base_scene=scene,
        mode=mode,
        axes=axes,
        overrides=overrides,
        quick_overrides=quick_overrides,
        rows=rows,
    )


def _extra_rows(raw: Any, where: str) -> tuple[str, ...]:
    """The file's ``rows``: names of opt-in comparison rows, each known and not a default."""
    from experiments.comparison.compare import EXTRA_ROWS

    names = _string_list(raw, f"{where}: rows")
    known = {r.name for r in EXTRA_ROWS}
    for n in names:
        if n not in known:
            raise InputError(
                f"{where}: rows: {n!r} is not an opt-in row (choose from "
                f"{', '.join(sorted(known))}; the default rows always run)"
            )
    return tuple(dict.fromkeys(names))


def point_scene(base: Scene, params: dict[str, Any]) -> Scene:
    """The base scene with a point's values set (validated like a scene file).

    Raises
    ------
    InputError
        A value the scene format refuses.
    """
    raw = base.to_dict()
    for key, value in params.items():
        table, name = _check_key(key, "sweep")
        raw.setdefault(table, {})[name] = value
    return scene_from_dict(raw, name=base.name, base_dir=base.base_dir)

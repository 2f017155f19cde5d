"""The model registry (:mod:`ivrom.models`): one record per model, read by the renderer, the
scene format and experiments/.

Each registered model renders with the engines its record allows; an unknown name is one
``InputError`` line; each model's settings are parsed and range-checked by its record, with the
messages the scene format gave before the registry; the ``[ivrom.<model>]`` table is the flat
keys; a model whose indirect term is a light field needs no more than its record; and what
experiments/ derives from the registry is what it listed by hand before.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hardened import one_line_error

from ivrom import load_scene, render
from ivrom.errors import InputError
from ivrom.models import INDIRECT_MODELS, MODELS, REGISTRY, Model, get_model
from ivrom.scene import scene_from_dict

#: The models and their order before the registry (other branches import these tuples); a model
#: added since comes after them.
HISTORICAL_MODELS = ("absorption", "blinn-phong", "direct", "indirect", "ivrom", "kniss", "oz")
HISTORICAL_INDIRECT = ("indirect", "kniss", "oz")


def _small(*overrides: str):
    return load_scene(
        "spheres", ["camera.width=12", "camera.height=12", "volume.shape=[12, 12, 12]", *overrides]
    )


def test_the_registry_keeps_the_names_and_their_order():
    from ivrom.render import INDIRECT_MODELS as RENDER_INDIRECT
    from ivrom.render import MODELS as RENDER_MODELS

    assert MODELS == RENDER_MODELS == tuple(REGISTRY)
    assert MODELS[: len(HISTORICAL_MODELS)] == HISTORICAL_MODELS
    assert INDIRECT_MODELS == RENDER_INDIRECT
    assert INDIRECT_MODELS[: len(HISTORICAL_INDIRECT)] == HISTORICAL_INDIRECT
    assert INDIRECT_MODELS == tuple(n for n in MODELS if get_model(n).indirect_model)
    for name, model in REGISTRY.items():
        assert model.name == name and get_model(name) is model
        assert model.description and model.citation and model.subject
        assert "\n" not in model.description


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("engine", ["numpy", "fused"])
def test_every_registered_model_renders(name, engine):
    from ivrom.engine import engine_for

    scene = _small(f"ivrom.engine='{engine}'")
    model = get_model(name)
    assert engine_for(scene, name).name == (engine if model.fused else "numpy")
    r = render(scene, name)
    assert r.model == name and r.image.shape == (12, 12, 3)
    assert np.all(np.isfinite(r.image)) and r.image.max() > 0
    assert r.direct.any() == model.direct
    assert r.indirect.any() == model.has_indirect
    if model.light_field is not None:
        assert r.light_mode == "volume"


@pytest.mark.parametrize("bad", ["nope", "Kniss", "", "ivrom "])
def test_an_unknown_model_is_one_line(bad):
    message = f"unknown model {bad!r} (choose from {', '.join(MODELS)})"
    for call in (lambda: get_model(bad), lambda: render(_small(), bad)):
        with pytest.raises(InputError) as e:
            call()
        assert str(e.value) == message and "\n" not in str(e.value)


def test_the_cli_refuses_an_unknown_model_in_one_line(capsys, tmp_path):
    from ivrom.cli import main

    assert main(["render", "slab", "--model", "nope", "-o", str(tmp_path / "x.exr")]) != 0
    one_line_error(capsys, "unknown model 'nope' (choose from absorption,")


#: The range messages of the model settings before the registry, word for word (a setting added
#: since is held to its record's own range, :meth:`ivrom.models.Setting.range_text`).
MESSAGES = {
    "kniss_cone_deg": "scene: ivrom.kniss_cone_deg must be in [0, 89] degrees",
    "kniss_forward": "scene: ivrom.kniss_forward must be in [0, 1]",
    "oz_octaves": "scene: ivrom.oz_octaves must be an integer in 1..16",
    "oz_a": "scene: ivrom.oz_a must be in (0, 1]",
    "oz_b": "scene: ivrom.oz_b must be in [0, 1)",
    "oz_c": "scene: ivrom.oz_c must be in [0, 1]",
}


def _settings():
    return [(m, s) for m in REGISTRY.values() for s in m.settings]


def _message(model: Model, setting) -> str:
    key = model.key(setting)
    return MESSAGES.get(key, f"scene: ivrom.{key} must be {setting.range_text()}")


def test_the_settings_are_the_ones_the_scene_format_had():
    keys = [m.key(s) for m, s in _settings()]
    assert keys[: len(MESSAGES)] == list(MESSAGES)
    names = [f.name for f in dataclasses.fields(_small().ivrom)]
    # The models' keys close [ivrom], in the registry's order: every scene writes as before.
    assert names[-len(keys) :] == keys


@pytest.mark.parametrize(("model", "setting"), _settings(), ids=lambda x: getattr(x, "name", x))
def test_each_model_checks_its_own_settings(model: Model, setting):
    key = model.key(setting)
    assert getattr(_small().ivrom, key) == setting.default
    integer = isinstance(setting.default, int)
    step = 1 if integer else 1e-9
    for edge, is_open, outside in (
        (setting.lower, setting.open_lower, setting.lower - step),
        (setting.upper, setting.open_upper, setting.upper + step),
    ):
        value = int(edge) if integer else edge
        if is_open:
            with pytest.raises(InputError) as e:
                _small(f"ivrom.{key}={value!r}")
            assert str(e.value) == _message(model, setting)
        else:
            assert getattr(_small(f"ivrom.{key}={value!r}").ivrom, key) == value
        with pytest.raises(InputError) as e:
            _small(f"ivrom.{key}={outside!r}")
        assert str(e.value) == _message(model, setting) and "\n" not in str(e.value)
    # The type is the default's: a float for an integer key is refused by the scene format.
    if integer:
        with pytest.raises(InputError, match="must be an integer"):
            _small(f"ivrom.{key}=2.5")
    if setting.fit is not None:
        lo, hi, _ = setting.fit
        assert setting.lower <= lo < hi <= setting.upper


def _raw(ivrom: dict) -> dict:
    return {"volume": {"source": "slab", "shape": [8, 8, 8]}, "ivrom": ivrom}


def test_a_model_table_is_its_flat_keys():
    flat = scene_from_dict(_raw({"kniss_cone_deg": 10.0, "oz_octaves": 3}))
    table = scene_from_dict(_raw({"kniss": {"cone_deg": 10.0}, "oz": {"octaves": 3}}))
    assert table == flat and table.to_toml() == flat.to_toml()
    assert table.content_hash() == flat.content_hash()
    assert "[ivrom.kniss]" not in table.to_toml() and "kniss_cone_deg = 10.0" in table.to_toml()
    with pytest.raises(InputError, match=r"^scene: ivrom.kniss_cone_deg must be in \[0, 89\]"):
        scene_from_dict(_raw({"kniss": {"cone_deg": 95.0}}))
    with pytest.raises(InputError, match=r"unknown key ivrom.kniss.cone \(did you mean cone_deg"):
        scene_from_dict(_raw({"kniss": {"cone": 10.0}}))
    with pytest.raises(InputError, match="set twice"):
        scene_from_dict(_raw({"kniss": {"cone_deg": 10.0}, "kniss_cone_deg": 20.0}))
    # A table named after a model without settings is no table of settings.
    with pytest.raises(InputError, match=r"unknown key ivrom\.direct\.x"):
        scene_from_dict(_raw({"direct": {"x": 1}}))


def test_a_model_setting_is_set_from_the_command_line_as_in_its_table():
    flat = load_scene("slab", ["ivrom.kniss_cone_deg=10", "ivrom.oz_octaves=3"])
    table = load_scene("slab", ["ivrom.kniss.cone_deg=10", "ivrom.oz.octaves=3"])
    assert table == flat and table.content_hash() == flat.content_hash()
    with pytest.raises(InputError, match=r"unknown key ivrom.kniss.cone \(did you mean cone_deg"):
        load_scene("slab", ["ivrom.kniss.cone=10"])
    with pytest.raises(InputError, match=r"KEY must be TABLE.KEY \(or ivrom.MODEL.SETTING\)"):
        load_scene("slab", ["ivrom.nomodel.cone_deg=10"])
    with pytest.raises(InputError, match=r"unknown key ivrom.direct.x"):
        load_scene("slab", ["ivrom.direct.x=1"])


def _uniform_field(prepared, scene, d_v):
    """``J = 1`` everywhere: the light the absorption model's voxels emit."""
    nz, ny, nx = prepared.geometry.shape_zyx
    return np.ones((nz, ny, nx, 3), dtype=np.float32)


#: A model whose indirect term is a light field, as a new model's file would declare it.
UNIFORM = Model(
    name="uniform",
    description="a uniform light field J = 1, emitted as albedo · J · α",
    citation="tests/test_model_registry.py",
    subject="a uniform light field",
    indirect_model=True,
    fused=False,
    light_field=_uniform_field,
)


@pytest.mark.parametrize("overrides", [(), ("light.direction=[0.3, 0.2, 0.9]",)])
def test_a_light_field_model_needs_only_its_record(monkeypatch, overrides):
    """Registered with one entry, a model of a light field ``J`` renders through the engine seam
    and the compositor's light-field emission: ``albedo · 1 · α`` is exactly the absorption
    model's emission, moved to the indirect part."""
    monkeypatch.setitem(REGISTRY, UNIFORM.name, UNIFORM)
    scene = load_scene("spheres", ["camera.width=16", "camera.height=16", *overrides])
    scene = scene.with_overrides(["ivrom.engine='numpy'"])
    got = render(scene, "uniform")
    want = render(scene, "absorption")
    assert got.light_mode == "volume" and not got.direct.any()
    assert want.direct.max() > 0
    assert np.array_equal(got.indirect, want.direct)


def test_experiments_read_the_registry():
    from experiments.comparison.compare import EXTRA_ROWS
    from experiments.comparison.verdict import SUBJECTS
    from experiments.studies.heldout import _FIXED, MODEL_PARAMETERS
    from experiments.studies.tracking import PARTS

    # What each listed by hand before the registry comes first, a model added since after it.
    assert [(r.name, r.ivrom_model, r.reference_estimator) for r in EXTRA_ROWS][:2] == [
        ("kniss", "kniss", "multiple_only"),
        ("oz", "oz", "multiple_only"),
    ]
    assert list(PARTS.items())[:6] == [
        ("shadow", "single"),
        ("direct", "single"),
        ("indirect", "multiple_only"),
        ("ivrom", "multiple"),
        ("kniss", "multiple_only"),
        ("oz", "multiple_only"),
    ]
    assert SUBJECTS["kniss"] == "Kniss et al.'s forward-scattered light"
    assert SUBJECTS["oz"] == "the oz octaves"
    ranges = {
        m: [(p.key, p.lower, p.upper, p.scale) for p in ps]
        for m, ps in list(MODEL_PARAMETERS.items())[:3]
    }
    assert ranges == {
        "indirect": [
            ("ivrom.w_indirect", 0.0, 16.0, "log1p"),
            ("transfer.sigma_i_ratio", 0.0, 4.0, "linear"),
        ],
        "kniss": [
            ("ivrom.kniss_cone_deg", 0.0, 89.0, "linear"),
            ("ivrom.kniss_forward", 0.0, 1.0, "linear"),
        ],
        "oz": [("ivrom.oz_a", 0.01, 1.0, "log"), ("ivrom.oz_b", 0.0, 0.99, "linear")],
    }
    assert _FIXED == {"indirect": ("ivrom.indirect_post=false",)}


@pytest.mark.parametrize("w_direct", [0.0, 1.0])
def test_the_energy_bounds_are_the_stress_table(w_direct):
    from experiments.checks.stress import energy_bound
    from ivrom.equations import oz_octave_weights
    from ivrom.phase import cos_scattering_angle, phase_value

    scene = _small(f"ivrom.w_direct={w_direct}", "phase.type='hg'", "phase.g=0.4")
    cos_theta = cos_scattering_angle(scene.light_direction, scene.view_direction)
    b = max(scene.light.irradiance) * phase_value("hg", 0.4, cos_theta)
    b *= max(max(rgb) for rgb in scene.transfer.albedo)
    shaded = 1.0 if w_direct == 0 else 2.0
    oz = float(np.sum(oz_octave_weights(4, 0.5, 0.5, "hg", 0.4, cos_theta)))
    table = {
        "absorption": 1.0,
        "blinn-phong": shaded,
        "direct": shaded,
        "indirect": 1.0,
        "ivrom": shaded + 1.0,
        "kniss": 1.0,
        "oz": oz,
    }
    for name, factor in table.items():
        assert energy_bound(scene, name) == factor * b, name


@pytest.mark.parametrize("view_dependent", [False, True])
def test_a_light_field_is_reused_across_views_unless_it_depends_on_the_view(
    monkeypatch, view_dependent
):
    """One prepared volume, two views: a field of the light alone is computed once; one that
    reads ``d_v`` once per view, each view rendering what it would alone."""
    from ivrom import prepare
    from ivrom.render import FastPaths

    calls = []

    def field(prepared, scene, d_v):
        calls.append(tuple(d_v))
        nz, ny, nx = prepared.geometry.shape_zyx
        return np.full((nz, ny, nx, 3), abs(d_v[2]), dtype=np.float32)

    # A name of its own: prepare's cache keeps the fields other tests' models swept.
    name = f"view-{view_dependent}"
    model = dataclasses.replace(
        UNIFORM, name=name, light_field=field, view_dependent=view_dependent
    )
    monkeypatch.setitem(REGISTRY, name, model)
    base = load_scene("spheres", ["camera.width=16", "camera.height=16", "ivrom.engine='numpy'"])
    views = [
        base.with_overrides([f"camera.direction={d}"]) for d in ("[0, 0, -1]", "[0.6, 0, -0.8]")
    ]
    prepared = prepare(base)
    shared = [render(v, name, prepared=prepared).image for v in views]
    assert len(calls) == (2 if view_dependent else 1)
    # Alone: nothing reused (prepare's cache would hand back the shared volume's fields).
    fresh = FastPaths(reuse_light_volume=False)
    alone = [render(v, name, fast=fresh).image for v in views]
    assert np.array_equal(shared[0], alone[0])
    assert np.array_equal(shared[1], alone[1]) == view_dependent


def test_a_record_renders_before_it_is_registered():
    # experiments/checks/transport_models.py measures a model's field through its record this way.
    scene = _small("ivrom.engine='numpy'")
    assert UNIFORM.name not in REGISTRY
    r = render(scene, UNIFORM)
    assert r.model == UNIFORM.name and r.indirect.max() > 0 and not r.direct.any()

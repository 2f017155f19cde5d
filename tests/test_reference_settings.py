"""The reference's settings object: one default per field, one validation, built at the edge.

Nothing here renders: the settings are checked where they are made, and the cache keys are
computed, not looked up.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import math

import pytest

from experiments.comparison.compare import compare
from experiments.convergence.converge import converge
from experiments.studies.calibrate import CalibrationSettings, View, score_views
from ivrom.cli import main
from ivrom.errors import InputError
from ivrom.scene import ReferenceTable, Scene, load_scene
from reference import ReferenceSettings, reference_cached, render_reference
from reference.cache import cache_key
from reference.cli import add_reference_commands, add_reference_flags, reference_settings
from reference.settings import DEFAULT_MAX_SECONDS, MIN_PASSES

DEFAULTS = {
    "spp": 1024,
    "passes": 8,
    "seed": 0,
    "integrator": "volpath",
    "max_depth": -1,
    "rr_depth": None,
    "crop": True,
    "bricks": "auto",
    "target_rel_stderr": None,
    "max_seconds": None,
}


# -- one default -------------------------------------------------------------------------------
def test_every_field_has_its_one_default():
    assert dataclasses.asdict(ReferenceSettings()) == DEFAULTS
    assert [f.name for f in dataclasses.fields(ReferenceSettings)] == list(DEFAULTS)


def test_the_scene_table_defaults_are_the_settings_defaults():
    table = ReferenceTable()
    assert ReferenceSettings.from_scene(Scene()) == ReferenceSettings()
    for name in ("spp", "passes", "seed", "max_depth"):
        assert getattr(table, name) == DEFAULTS[name]


def test_the_scene_format_repeats_the_pass_minimum():
    import ivrom.scene

    assert ivrom.scene._MIN_REFERENCE_PASSES == MIN_PASSES


@pytest.mark.parametrize(
    "function", [render_reference, reference_cached, compare, converge, score_views]
)
def test_no_function_keeps_a_default_of_its_own(function):
    # The settings travel whole: no spp, passes or seed keyword with another default.
    params = inspect.signature(function).parameters
    assert not set(params) & set(DEFAULTS)
    assert params["settings"].default is None


def test_calibration_takes_the_settings_whole():
    views = (View(0, 0),), (View(0, 90),)
    assert CalibrationSettings(*views).reference == ReferenceSettings()
    with pytest.raises(InputError, match="max_depth"):
        CalibrationSettings(*views, reference=ReferenceSettings(max_depth=4))


# -- one validation ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("passes", MIN_PASSES - 1),
        ("passes", 8.0),
        ("passes", True),
        ("spp", 7),
        ("spp", 1024.0),
        ("seed", -1),
        ("seed", "0"),
        ("integrator", "path"),
        ("max_depth", 1),
        ("max_depth", 0),
        ("max_depth", -2),
        ("rr_depth", 0),
        ("rr_depth", 2.5),
        ("crop", 1),
        ("bricks", 0),
        ("bricks", "many"),
        ("bricks", False),
        ("target_rel_stderr", 0.0),
        ("target_rel_stderr", -0.1),
        ("target_rel_stderr", math.inf),
        ("target_rel_stderr", math.nan),
        ("target_rel_stderr", "0.1"),
    ],
)
def test_each_bad_field_is_a_one_line_error_naming_it(field, value):
    flag = "--" + field.replace("_", "-")
    with pytest.raises(InputError) as e:
        ReferenceSettings(**{field: value})
    message = str(e.value)
    assert message.startswith(f"reference setting {field} ({flag}) must be ")
    assert "\n" not in message


@pytest.mark.parametrize("max_seconds", [0, -5.0, "60"])
def test_the_time_budget_must_be_positive(max_seconds):
    with pytest.raises(InputError, match=r"^reference setting max_seconds \(--max-seconds\)"):
        ReferenceSettings(target_rel_stderr=0.1, max_seconds=max_seconds)


def test_the_time_budget_needs_a_target():
    with pytest.raises(InputError, match=r"max_seconds .* needs target_rel_stderr"):
        ReferenceSettings(max_seconds=60.0)


def test_replace_validates_and_the_object_is_frozen():
    s = ReferenceSettings(spp=64, passes=4)
    assert s.replace(seed=3) == ReferenceSettings(spp=64, passes=4, seed=3)
    with pytest.raises(InputError, match="spp"):
        s.replace(passes=128)
    with pytest.raises(InputError, match="spp"):
        dataclasses.replace(s, spp=2)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.spp = 128


def test_edge_values_are_accepted():
    s = ReferenceSettings(
        spp=MIN_PASSES, passes=MIN_PASSES, max_depth=2, rr_depth=1, bricks=1, crop=False
    )
    assert (s.spp, s.passes, s.max_depth, s.rr_depth, s.bricks) == (4, 4, 2, 1, 1)
    assert ReferenceSettings(bricks="off", integrator="volpathmis").bricks == "off"


def test_the_budget_is_600_s_only_with_a_target():
    assert ReferenceSettings().budget_seconds is None
    assert ReferenceSettings(target_rel_stderr=0.1).budget_seconds == DEFAULT_MAX_SECONDS == 600.0
    assert ReferenceSettings(target_rel_stderr=0.1, max_seconds=30).budget_seconds == 30.0


# -- built at the edge -------------------------------------------------------------------------
def _reference_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="ivrom")
    add_reference_commands(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(["reference", *argv])


def _comparator_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="ivrom compare")
    add_reference_flags(parser, no_cache="")
    return parser.parse_args(argv)


TABLE = ["reference.spp=24", "reference.passes=6", "reference.seed=5", "reference.max_depth=7"]


def test_the_scene_table_gives_its_four_settings():
    scene = load_scene("slab", TABLE)
    assert ReferenceSettings.from_scene(scene) == ReferenceSettings(
        spp=24, passes=6, seed=5, max_depth=7
    )


def test_no_flag_given_is_the_scene_table():
    scene = load_scene("slab", TABLE)
    expected = ReferenceSettings(spp=24, passes=6, seed=5, max_depth=7)
    assert reference_settings(_reference_args(["slab"]), scene) == expected
    assert reference_settings(_comparator_args([]), scene) == expected


def test_every_reference_flag_reaches_its_field():
    scene = load_scene("slab", TABLE)
    argv = ["slab", "--spp", "96", "--passes", "4", "--seed", "2", "--max-depth", "12"]
    argv += ["--rr-depth", "3", "--integrator", "volpathmis", "--no-crop", "--bricks", "16"]
    argv += ["--target-rel-stderr", "0.05", "--max-seconds", "30"]
    assert reference_settings(_reference_args(argv), scene) == ReferenceSettings(
        spp=96,
        passes=4,
        seed=2,
        max_depth=12,
        rr_depth=3,
        integrator="volpathmis",
        crop=False,
        bricks=16,
        target_rel_stderr=0.05,
        max_seconds=30.0,
    )
    assert reference_settings(_reference_args(["slab", "--bricks", "off"]), scene).bricks == "off"


def test_comparator_flags_override_the_table_and_keep_the_rest():
    scene = load_scene("slab", TABLE)
    args = _comparator_args(["--spp", "48", "--seed", "9"])
    assert reference_settings(args, scene) == ReferenceSettings(
        spp=48, passes=6, seed=9, max_depth=7
    )


def test_a_bad_flag_is_a_one_line_error_before_anything_renders(tmp_path, capsys):
    argv = ["reference", "slab", "--passes", "2", "--cache-dir", str(tmp_path)]
    assert main([*argv, "-o", str(tmp_path / "x.exr")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "ivrom: error: reference setting passes (--passes) must be an integer in 4..65536, got 2"
    ]
    assert list(tmp_path.iterdir()) == []
    assert main(["reference", "slab", "--bricks", "0", "--cache-dir", str(tmp_path)]) == 2
    assert "reference setting bricks (--bricks)" in capsys.readouterr().err


# -- the cache key -----------------------------------------------------------------------------
def test_the_cache_record_is_every_field_as_given():
    s = ReferenceSettings(spp=16, passes=4, target_rel_stderr=0.08, max_seconds=60)
    assert s.cache_record() == {
        **DEFAULTS,
        "spp": 16,
        "passes": 4,
        "target_rel_stderr": 0.08,
        "max_seconds": 60,
    }
    # As given: an int budget stays an int, so the keys made before stay the keys.
    assert type(s.cache_record()["max_seconds"]) is int


@pytest.mark.parametrize(
    ("scene", "settings", "key"),
    [
        ("slab", {}, "30b49180f0a61f5f7d4aea8c"),
        ("phantom", {"spp": 64, "passes": 4, "seed": 3}, "e97c43488aaa865946d1f0ff"),
        (
            "slab",
            {"spp": 16, "passes": 4, "target_rel_stderr": 0.08, "max_seconds": 60},
            "e5bf318485038acf21e6fa03",
        ),
        (
            "phantom",
            {"spp": 64, "passes": 4, "crop": False, "bricks": "off", "seed": 5},
            "432dff747a5b60c6f69a5f3f",
        ),
    ],
)
def test_cache_keys_are_those_made_before_the_settings_object(scene, settings, key):
    """Keys pinned: the references cached under them and the baselines measured on them stay
    valid. A change meant to invalidate every reference (FORMAT_VERSION, the scene format,
    Mitsuba's version) updates these literals. They moved on purpose when the key stopped
    hashing the (reset) ``[ivrom]`` table at all (new IVROM settings, the kniss and oz models',
    had moved every key, although no reference depends on them), and with FORMAT_VERSION 5 (the
    depth cap above albedo 0.95 bounds the truncation bias, and albedo 1 has none)."""
    assert cache_key(load_scene(scene), ReferenceSettings(**settings), "llvm_ad_rgb") == key


def test_no_ivrom_setting_enters_the_reference_key():
    """The key leaves the ``[ivrom]`` table out entirely, so an IVROM setting added later (with
    its default) cannot move it: the hash equals that of the scene's TOML with no ``ivrom``."""
    import hashlib

    import tomli_w

    from reference.estimators import reference_hash, reference_scene

    scene = load_scene("slab", ["ivrom.w_indirect=3", "ivrom.kniss_cone_deg=10"])
    table = reference_scene(scene).to_dict()
    del table["ivrom"]
    expected = hashlib.sha256(tomli_w.dumps(table).encode()).hexdigest()[:16]
    assert reference_hash(scene) == expected == reference_hash(load_scene("slab"))

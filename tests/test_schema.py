"""The usdLattice codeless schema: generation, registration, and settings reading."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import usdlattice.usd.plugin as plugin

# Register before anything in this module touches a stage (the schema registry
# is built once per process).
plugin.register()

from pxr import Plug, Sdf, Usd, UsdGeom, UsdSkel  # noqa: E402

from usdlattice.usd import settings  # noqa: E402
from usdlattice.errors import SettingsError  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
GEN_SCRIPT = REPO / "scripts" / "gen_schema.py"
SCHEMA_SRC = REPO / "schemas" / "usdLattice" / "schema.usda"
RESOURCES = REPO / "usdlattice" / "usd" / "resources" / "usdLattice"

DEFORMER_PROPS = [
    "usdlattice:bodyRadius",
    "usdlattice:cellSize",
    "usdlattice:enabled",
    "usdlattice:ground",
    "usdlattice:margin",
    "usdlattice:maxIterations",
    "usdlattice:method",
    "usdlattice:romMargin",
]
OBSTACLE_PROPS = ["usdlattice:enabled", "usdlattice:padding"]


def _f32(x: float) -> float:
    return float(np.float32(x))


def _load_gen_schema():
    spec = importlib.util.spec_from_file_location("gen_schema", GEN_SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(code: str, env: dict | None = None) -> subprocess.CompletedProcess:
    full_env = dict(os.environ)
    full_env.pop("PXR_PLUGINPATH_NAME", None)
    full_env.update(env or {})
    return subprocess.run(
        [sys.executable, "-W", "always", "-c", code],
        capture_output=True,
        text=True,
        env=full_env,
        cwd=REPO,
        timeout=120,
    )


@pytest.fixture
def stage():
    """In-memory stage: /Char (SkelRoot) > /Char/Skel (Skeleton), /Ball (Sphere), /Grp (Xform)."""
    st = Usd.Stage.CreateInMemory()
    UsdSkel.Root.Define(st, "/Char")
    UsdSkel.Skeleton.Define(st, "/Char/Skel")
    UsdGeom.Sphere.Define(st, "/Ball")
    UsdGeom.Xform.Define(st, "/Grp")
    return st


# --------------------------------------------------------------------------- registration


def test_plugin_path_is_absolute_package_folder():
    path = Path(plugin.plugin_path())
    assert path.is_absolute()
    assert path == (Path(plugin.__file__).resolve().parent / "resources" / "usdLattice")
    assert (path / "plugInfo.json").is_file()
    assert (path / "generatedSchema.usda").is_file()


def test_register_is_idempotent_and_plugin_is_known():
    assert plugin.register() is False  # already done at import of this module
    assert plugin.register() is False
    plug = Plug.Registry().GetPluginWithName("usdLattice")
    assert plug is not None
    assert plug.isResource
    assert Path(plug.resourcePath).resolve() == Path(plugin.plugin_path()).resolve()
    assert plugin.schemas_available()


@pytest.mark.parametrize(
    "name, props",
    [("LatticeDeformerAPI", DEFORMER_PROPS), ("LatticeObstacleAPI", OBSTACLE_PROPS)],
)
def test_schema_registry_knows_the_api_schemas(name, props):
    reg = Usd.SchemaRegistry()
    prim_def = reg.FindAppliedAPIPrimDefinition(name)
    assert prim_def is not None
    assert sorted(prim_def.GetPropertyNames()) == props
    assert Usd.SchemaRegistry.GetSchemaKind(name) == Usd.SchemaKind.SingleApplyAPI
    tf_type = Usd.SchemaRegistry.GetTypeFromSchemaTypeName(name)
    assert tf_type.typeName == "UsdLattice" + name
    assert prim_def.GetDocumentation().strip() != ""


def test_deformer_fallbacks_in_prim_definition():
    prim_def = Usd.SchemaRegistry().FindAppliedAPIPrimDefinition("LatticeDeformerAPI")
    fb = prim_def.GetAttributeFallbackValue
    assert fb("usdlattice:cellSize") == pytest.approx(settings.DEFAULTS["cell_size"], rel=1e-6)
    assert fb("usdlattice:bodyRadius") == pytest.approx(settings.DEFAULTS["body_radius"], rel=1e-6)
    assert fb("usdlattice:margin") == pytest.approx(settings.DEFAULTS["margin"], rel=1e-6)
    assert fb("usdlattice:method") == settings.DEFAULTS["method"]
    assert fb("usdlattice:maxIterations") == settings.DEFAULTS["max_iterations"]
    assert fb("usdlattice:enabled") is settings.DEFAULTS["enabled"]
    assert fb("usdlattice:romMargin") == pytest.approx(settings.DEFAULTS["rom_margin"], rel=1e-6)
    assert list(prim_def.GetPropertyMetadata("usdlattice:method", "allowedTokens")) == ["default", "paper"]
    assert prim_def.GetSpecType("usdlattice:ground") == Sdf.SpecTypeRelationship
    for name in DEFORMER_PROPS:
        assert prim_def.GetPropertyDocumentation(name).strip(), name
    obs = Usd.SchemaRegistry().FindAppliedAPIPrimDefinition("LatticeObstacleAPI")
    assert obs.GetAttributeFallbackValue("usdlattice:padding") == 0.0
    assert obs.GetAttributeFallbackValue("usdlattice:enabled") is True


def test_apply_deformer_api_on_skeleton(stage):
    skel = stage.GetPrimAtPath("/Char/Skel")
    assert not skel.HasAPI("LatticeDeformerAPI")
    assert skel.ApplyAPI("LatticeDeformerAPI")
    assert skel.HasAPI("LatticeDeformerAPI")
    assert list(skel.GetAppliedSchemas()) == ["LatticeDeformerAPI"]
    attr = skel.GetAttribute("usdlattice:cellSize")
    assert attr.IsValid()
    assert attr.Get() == _f32(0.1)
    assert not attr.HasAuthoredValue()
    assert attr.GetVariability() == Sdf.VariabilityUniform
    assert skel.GetAttribute("usdlattice:maxIterations").Get() == 16
    assert skel.GetAttribute("usdlattice:method").Get() == "default"
    assert skel.GetRelationship("usdlattice:ground").IsValid()
    # Fallbacks are not authored values.
    assert settings.authored_deformer_settings(skel) == {}


def test_can_only_apply_to(stage):
    skel = stage.GetPrimAtPath("/Char/Skel")
    root = stage.GetPrimAtPath("/Char")
    ball = stage.GetPrimAtPath("/Ball")
    grp = stage.GetPrimAtPath("/Grp")
    assert skel.CanApplyAPI("LatticeDeformerAPI")
    assert root.CanApplyAPI("LatticeDeformerAPI")
    assert not ball.CanApplyAPI("LatticeDeformerAPI")
    assert ball.CanApplyAPI("LatticeObstacleAPI")
    assert skel.CanApplyAPI("LatticeObstacleAPI")
    assert not grp.CanApplyAPI("LatticeObstacleAPI")


def test_apply_obstacle_api_on_sphere(stage):
    ball = stage.GetPrimAtPath("/Ball")
    assert ball.ApplyAPI("LatticeObstacleAPI")
    assert ball.HasAPI("LatticeObstacleAPI")
    assert ball.GetAttribute("usdlattice:padding").Get() == 0.0
    assert settings.obstacle_settings(ball) == (True, 0.0)


def test_registration_in_fresh_process_before_first_stage():
    code = (
        "import usdlattice.usd.plugin as p\n"
        "p.register()  # True, or False if `import usdlattice` already registered\n"
        "assert p.register() is False\n"
        "from pxr import Usd\n"
        "s = Usd.Stage.CreateInMemory()\n"
        "k = s.DefinePrim('/K', 'Skeleton')\n"
        "assert k.ApplyAPI('LatticeDeformerAPI')\n"
        "print(k.GetAttribute('usdlattice:cellSize').Get())\n"
    )
    res = _run(code)
    assert res.returncode == 0, res.stderr
    assert float(res.stdout) == pytest.approx(0.1, rel=1e-6)
    assert "RuntimeWarning" not in res.stderr


def test_late_registration_warns_in_fresh_process():
    code = (
        "from pxr import Usd\n"
        "assert Usd.SchemaRegistry().FindAppliedAPIPrimDefinition('SkelBindingAPI')\n"
        "import usdlattice.usd.plugin as p\n"
        "p.register()\n"
        "print(p.schemas_available())\n"
    )
    res = _run(code)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "False"
    assert "RuntimeWarning" in res.stderr and "PXR_PLUGINPATH_NAME" in res.stderr


def test_pxr_pluginpath_name_alone_registers_the_schema():
    code = (
        "from pxr import Usd\n"
        "print(Usd.SchemaRegistry().FindAppliedAPIPrimDefinition('LatticeObstacleAPI') is not None)\n"
        "import usdlattice.usd.plugin as p\n"
        "print(p.register())\n"
    )
    res = _run(code, {"PXR_PLUGINPATH_NAME": plugin.plugin_path()})
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["True", "False"]


# --------------------------------------------------------------------------- generation


def test_generated_files_are_up_to_date(tmp_path):
    out1, out2 = tmp_path / "a", tmp_path / "b"
    for out in (out1, out2):
        res = subprocess.run(
            [sys.executable, str(GEN_SCRIPT), "--out", str(out)],
            capture_output=True,
            text=True,
            cwd=tmp_path,
            timeout=120,
        )
        assert res.returncode == 0, res.stderr
    for name in ("generatedSchema.usda", "plugInfo.json"):
        fresh = (out1 / name).read_bytes()
        assert fresh == (out2 / name).read_bytes(), f"{name}: gen_schema.py is not deterministic"
        assert fresh == (RESOURCES / name).read_bytes(), (
            f"{name} is stale: run `python scripts/gen_schema.py` and commit the result"
        )
    res = subprocess.run(
        [sys.executable, str(GEN_SCRIPT), "--check"], capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr


def test_check_reports_stale_files(tmp_path):
    (tmp_path / "plugInfo.json").write_text("{}\n")
    res = subprocess.run(
        [sys.executable, str(GEN_SCRIPT), "--check", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 1
    assert "stale" in res.stderr
    assert (tmp_path / "plugInfo.json").read_text() == "{}\n"  # --check writes nothing
    assert not (tmp_path / "generatedSchema.usda").exists()


def test_generated_content_matches_source():
    gen = _load_gen_schema()
    files = gen.generate(SCHEMA_SRC)
    assert files == {n: (RESOURCES / n).read_bytes() for n in files}

    info_lines = [ln for ln in files["plugInfo.json"].decode().splitlines() if not ln.startswith("#")]
    info = json.loads("\n".join(info_lines))
    (plug,) = info["Plugins"]
    assert plug["Type"] == "resource" and plug["Name"] == "usdLattice"
    types = plug["Info"]["Types"]
    assert sorted(types) == ["UsdLatticeLatticeDeformerAPI", "UsdLatticeLatticeObstacleAPI"]
    dt = types["UsdLatticeLatticeDeformerAPI"]
    assert dt["schemaKind"] == "singleApplyAPI"
    assert dt["schemaIdentifier"] == "LatticeDeformerAPI"
    assert dt["alias"] == {"UsdSchemaBase": "LatticeDeformerAPI"}
    assert dt["bases"] == ["UsdAPISchemaBase"]
    assert dt["apiSchemaCanOnlyApplyTo"] == ["Skeleton", "SkelRoot"]
    assert types["UsdLatticeLatticeObstacleAPI"]["apiSchemaCanOnlyApplyTo"] == ["Gprim", "Skeleton"]

    layer = Sdf.Layer.CreateAnonymous(".usda")
    assert layer.ImportFromString(files["generatedSchema.usda"].decode())
    src = Sdf.Layer.FindOrOpen(str(SCHEMA_SRC))
    assert [p.name for p in layer.rootPrims] == ["LatticeDeformerAPI", "LatticeObstacleAPI"]
    for spec in layer.rootPrims:
        assert spec.specifier == Sdf.SpecifierClass
        assert list(spec.inheritPathList.ApplyEditsToList([])) == []
        assert set(spec.customData) == {"userDocBrief"}  # apiSchemaType etc. stripped
        src_spec = src.GetPrimAtPath(spec.path)
        assert spec.documentation == src_spec.documentation
        assert [p.name for p in spec.properties] == sorted(p.name for p in src_spec.properties)
        for prop in spec.properties:
            src_prop = src_spec.properties[prop.name]
            assert prop.documentation == src_prop.documentation
            if isinstance(prop, Sdf.AttributeSpec):
                assert prop.typeName == src_prop.typeName
                assert prop.default == src_prop.default


def test_gen_schema_rejects_unsupported_source(tmp_path):
    gen = _load_gen_schema()
    bad = tmp_path / "schema.usda"
    bad.write_text(
        SCHEMA_SRC.read_text().replace('token apiSchemaType = "singleApply"', 'token apiSchemaType = "multipleApply"', 1)
    )
    with pytest.raises(gen.SchemaDefinitionError, match="singleApply"):
        gen.generate(bad)
    bad.write_text(SCHEMA_SRC.read_text().replace("bool skipCodeGeneration = true", ""))
    with pytest.raises(gen.SchemaDefinitionError, match="codeless"):
        gen.generate(bad)


def test_user_doc_brief():
    gen = _load_gen_schema()
    assert gen.user_doc_brief("One. Two.") == "One."
    assert gen.user_doc_brief("See file.usda for more") == "See file.usda for more."
    assert gen.user_doc_brief("") is None


# --------------------------------------------------------------------------- settings


def _author(prim, name, type_name, value):
    prim.CreateAttribute(name, type_name).Set(value)


def test_defaults_match_constants():
    from usdlattice import constants

    assert settings.DEFAULTS == dict(
        cell_size=constants.CELL_SIZE,
        body_radius=constants.BODY_RADIUS,
        margin=constants.MARGIN,
        method="default",
        max_iterations=constants.MAX_ITERATIONS,
        rom_margin=constants.ROM_MARGIN_DEG,
        enabled=True,
        ground=None,
    )


def test_authored_values_precedence(stage):
    skel = stage.GetPrimAtPath("/Char/Skel")
    root = stage.GetPrimAtPath("/Char")
    F, I, B, T = (Sdf.ValueTypeNames.Float, Sdf.ValueTypeNames.Int, Sdf.ValueTypeNames.Bool, Sdf.ValueTypeNames.Token)
    skel.ApplyAPI("LatticeDeformerAPI")
    # On the Skeleton (API applied): cellSize and method.
    skel.GetAttribute("usdlattice:cellSize").Set(0.05)
    skel.GetAttribute("usdlattice:method").Set("paper")
    # On the SkelRoot (API not applied: read by name): cellSize (shadowed), margin, maxIterations, ground.
    _author(root, "usdlattice:cellSize", F, 0.3)
    _author(root, "usdlattice:margin", F, 0.02)
    _author(root, "usdlattice:maxIterations", I, 3)
    _author(root, "usdlattice:enabled", B, False)
    root.CreateRelationship("usdlattice:ground").SetTargets([Sdf.Path("/Ground"), Sdf.Path("/Other")])

    authored = settings.authored_deformer_settings(skel)
    assert authored == {
        "cell_size": 0.05,
        "method": "paper",
        "margin": 0.02,
        "max_iterations": 3,
        "enabled": False,
        "ground": "/Ground",
    }
    assert isinstance(authored["max_iterations"], int)
    # The SkelRoot's own settings, read directly.
    assert settings.authored_deformer_settings(root)["cell_size"] == 0.3

    resolved = settings.resolve({"cell_size": 0.2, "margin": None, "body_radius": None, "input": "x.usda"}, authored)
    assert resolved["cell_size"] == 0.2
    assert resolved["margin"] == 0.02
    assert resolved["method"] == "paper"
    assert resolved["body_radius"] == settings.DEFAULTS["body_radius"]
    assert resolved["enabled"] is False
    assert resolved["ground"] == "/Ground"
    assert "input" not in resolved
    assert resolved["sources"] == {
        "cell_size": "cli",
        "body_radius": "default",
        "margin": "authored",
        "method": "authored",
        "max_iterations": "authored",
        "rom_margin": "default",
        "enabled": "authored",
        "ground": "authored",
    }
    assert set(resolved) == set(settings.DEFAULTS) | {"sources"}


def test_skeleton_ground_wins_over_skelroot(stage):
    skel = stage.GetPrimAtPath("/Char/Skel")
    root = stage.GetPrimAtPath("/Char")
    root.CreateRelationship("usdlattice:ground").SetTargets([Sdf.Path("/RootGround")])
    assert settings.authored_deformer_settings(skel)["ground"] == "/RootGround"
    skel.CreateRelationship("usdlattice:ground").SetTargets([Sdf.Path("/SkelGround")])
    assert settings.authored_deformer_settings(skel)["ground"] == "/SkelGround"


def test_resolve_all_defaults_and_cli_false_is_a_value():
    resolved = settings.resolve({}, {})
    assert {k: resolved[k] for k in settings.DEFAULTS} == settings.DEFAULTS
    assert set(resolved["sources"].values()) == {"default"}
    resolved = settings.resolve({"enabled": False, "max_iterations": 0}, {"enabled": True, "max_iterations": 5})
    assert resolved["enabled"] is False and resolved["max_iterations"] == 0
    assert resolved["sources"]["enabled"] == "cli" and resolved["sources"]["max_iterations"] == "cli"


def test_authored_without_skelroot():
    st = Usd.Stage.CreateInMemory()
    skel = UsdSkel.Skeleton.Define(st, "/Skel").GetPrim()
    _author(skel, "usdlattice:bodyRadius", Sdf.ValueTypeNames.Double, 0.12)
    assert settings.authored_deformer_settings(skel) == {"body_radius": 0.12}


@pytest.mark.parametrize(
    "attr, type_name, value, where",
    [
        ("usdlattice:cellSize", "Float", 0.0, "/Char/Skel"),
        ("usdlattice:cellSize", "Float", -0.1, "/Char"),
        ("usdlattice:cellSize", "Float", math.nan, "/Char/Skel"),
        ("usdlattice:cellSize", "Double", math.inf, "/Char"),
        ("usdlattice:bodyRadius", "Float", 0.0, "/Char/Skel"),
        ("usdlattice:bodyRadius", "Float", -math.inf, "/Char/Skel"),
        ("usdlattice:margin", "Float", -0.01, "/Char/Skel"),
        ("usdlattice:margin", "Float", math.nan, "/Char"),
        ("usdlattice:maxIterations", "Int", -1, "/Char/Skel"),
        ("usdlattice:maxIterations", "Double", 2.5, "/Char"),
        ("usdlattice:method", "Token", "fast", "/Char/Skel"),
        ("usdlattice:romMargin", "Float", -5.0, "/Char/Skel"),
        ("usdlattice:romMargin", "Float", math.nan, "/Char"),
        ("usdlattice:method", "String", "", "/Char"),
        ("usdlattice:cellSize", "String", "0.1", "/Char/Skel"),
    ],
)
def test_invalid_authored_values_raise(stage, attr, type_name, value, where):
    prim = stage.GetPrimAtPath(where)
    _author(prim, attr, getattr(Sdf.ValueTypeNames, type_name), value)
    with pytest.raises(SettingsError) as info:
        settings.authored_deformer_settings(stage.GetPrimAtPath("/Char/Skel"))
    msg = str(info.value)
    assert "\n" not in msg
    assert f"{where}.{attr}" in msg


def test_valid_skeleton_value_shadows_invalid_skelroot_value(stage):
    _author(stage.GetPrimAtPath("/Char"), "usdlattice:cellSize", Sdf.ValueTypeNames.Float, -1.0)
    _author(stage.GetPrimAtPath("/Char/Skel"), "usdlattice:cellSize", Sdf.ValueTypeNames.Float, 0.25)
    assert settings.authored_deformer_settings(stage.GetPrimAtPath("/Char/Skel")) == {"cell_size": 0.25}


def test_obstacle_settings(stage):
    ball = stage.GetPrimAtPath("/Ball")
    assert settings.obstacle_settings(ball) == (True, 0.0)
    ball.ApplyAPI("LatticeObstacleAPI")
    ball.GetAttribute("usdlattice:padding").Set(0.03)
    ball.GetAttribute("usdlattice:enabled").Set(False)
    enabled, padding = settings.obstacle_settings(ball)
    assert enabled is False
    assert padding == 0.03
    # Read by name on a prim without the API (another character's Skeleton).
    skel = stage.GetPrimAtPath("/Char/Skel")
    _author(skel, "usdlattice:padding", Sdf.ValueTypeNames.Double, 0.5)
    assert settings.obstacle_settings(skel) == (True, 0.5)


@pytest.mark.parametrize("value", [-0.001, math.nan, math.inf])
def test_obstacle_invalid_padding(stage, value):
    ball = stage.GetPrimAtPath("/Ball")
    _author(ball, "usdlattice:padding", Sdf.ValueTypeNames.Float, value)
    with pytest.raises(SettingsError, match="/Ball.usdlattice:padding"):
        settings.obstacle_settings(ball)

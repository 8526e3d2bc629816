"""Exports of a run folder: glTF 2.0 (read back with pygltflib), USD (pxr), Mitsuba XML
(mi.load_file)."""

import dataclasses
import io
import json
import os
import shutil

import numpy as np
import pytest

from decaysim.core.body import LayeredBody
from decaysim.core.units import DAY
from decaysim.geometry.surface import SurfaceMesh
from decaysim.io.export import export_gltf, export_mitsuba_xml, export_run, export_usd
from decaysim.io.files import read_exr
from decaysim.io.images import read_png
from decaysim.optics.appearance.skin import FIELDS, SkinAppearance
from decaysim.optics.colour import delta_e00, linear_srgb_to_lab, srgb_encode
from decaysim.pipeline.scenario import Scenario, run_scenario

# scenes/arm_mummification.toml shortened: two livor steps, then two 4 h drying steps with the
# skin solver (so the skin deforms), every step stored.
MUMMIFY = """
name = "export-test"
[body]
asset = "arm"
preset = "test"
[[phase]]
process = "livor"
duration_h = 0.01
dt_s = 18.0
[[phase]]
process = "mummification"
duration_h = 8.0
dt_s = 14400.0
[phase.params.moisture]
equilibrium_moisture = 0.05
diffusivity = 2e-10
mass_transfer = 2e-7
[phase.params.tissue]
water_mass_fraction = 0.70
[[event]]
at_h = 0.0
action = "lay_on_surface"
[output]
every_steps = 1
checkpoint_every_steps = 100
texture_resolution = 64
"""
STEPS = [1, 2, 3, 4]
RESOLUTION = 64


@pytest.fixture(scope="module")
def run(tmp_path_factory, arm_body):
    folder = tmp_path_factory.mktemp("export")
    scene = folder / "scene.toml"
    scene.write_text(MUMMIFY)
    manifest = run_scenario(Scenario.load(scene), folder / "run", show_progress=False)
    assert [o["step"] for o in manifest["outputs"]] == STEPS
    return folder / "run"


@pytest.fixture(scope="module")
def body(run):
    return LayeredBody.load(run / "body.npz")


def ply(run, step):
    """(positions float32 (n, 3), fields) of a step, read with plyfile."""
    from plyfile import PlyData

    vertex = PlyData.read(run / f"step_{step:06d}.ply")["vertex"].data
    positions = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1)
    return positions, {n: vertex[n] for n in vertex.dtype.names if n not in "xyz"}


def times(run):
    return {
        o["step"]: o["time_s"] for o in json.loads((run / "manifest.json").read_text())["outputs"]
    }


# ------------------------------------------------------------------------------ glTF
def load_glb(path):
    from pygltflib import GLTF2

    gltf = GLTF2().load_binary(str(path))
    blob = gltf.binary_blob()

    def array(index):
        accessor = gltf.accessors[index]
        view = gltf.bufferViews[accessor.bufferView]
        dtype = {5126: np.float32, 5125: np.uint32}[accessor.componentType]
        width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3}[accessor.type]
        data = np.frombuffer(
            blob, dtype, accessor.count * width, view.byteOffset + (accessor.byteOffset or 0)
        )
        return data.reshape(accessor.count, width) if width > 1 else data

    def image(index):
        from PIL import Image

        view = gltf.bufferViews[gltf.images[index].bufferView]
        png = blob[view.byteOffset : view.byteOffset + view.byteLength]
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")), png

    return gltf, array, image


def test_gltf_morph_targets_reproduce_the_stored_stages(run, body, tmp_path):
    path = export_gltf(run, tmp_path / "arm.glb", seconds_per_day=30.0)
    gltf, array, image = load_glb(path)
    layout = body.render_layout
    mesh = gltf.meshes[0]
    (primitive,) = mesh.primitives
    rest = array(primitive.attributes.POSITION)
    assert len(rest) == len(layout.to_sim)
    assert np.array_equal(rest, body.skin.vertices[layout.to_sim].astype(np.float32))
    assert np.array_equal(array(primitive.indices).reshape(-1, 3), layout.faces)
    accessor = gltf.accessors[primitive.attributes.POSITION]
    assert np.allclose(accessor.min, rest.min(0)) and np.allclose(accessor.max, rest.max(0))
    normals = array(primitive.attributes.NORMAL)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-6)
    # glTF UVs have their origin at the image's top-left: (u, 1 - v) of the OBJ-style layout.
    uv = array(primitive.attributes.TEXCOORD_0)
    assert np.allclose(uv, np.stack([layout.uv[:, 0], 1 - layout.uv[:, 1]], 1), atol=1e-7)

    assert len(primitive.targets) == len(STEPS) == len(mesh.weights)
    assert mesh.extras["targetNames"] == [f"step_{s:06d}" for s in STEPS]
    assert mesh.weights == [0.0] * (len(STEPS) - 1) + [1.0]
    moved = []
    for step, target in zip(STEPS, primitive.targets):
        stored, _ = ply(run, step)
        delta = array(target["POSITION"])
        tolerance = 4 * np.finfo(np.float32).eps * np.abs(stored).max()
        np.testing.assert_allclose(rest + delta, stored[layout.to_sim], rtol=0, atol=tolerance)
        moved.append(np.abs(delta).max())
        blended = normals + array(target["NORMAL"])
        assert np.allclose(np.linalg.norm(blended, axis=1), 1, atol=1e-5)
    assert moved[0] < 1e-6 and moved[-1] > 1e-4  # livor leaves the skin, drying shrinks it

    (animation,) = gltf.animations
    sampler = animation.samplers[0]
    assert sampler.interpolation == "LINEAR" and animation.channels[0].target.path == "weights"
    expected = np.array([times(run)[s] for s in STEPS]) / DAY * 30.0
    assert np.allclose(array(sampler.input), expected, rtol=1e-6)
    assert np.array_equal(array(sampler.output).reshape(len(STEPS), len(STEPS)), np.eye(len(STEPS)))
    # The node turns the body's +z up into glTF's +y up.
    x, y, z, w = gltf.nodes[0].rotation
    up = 2 * np.array([x * z + w * y, y * z - w * x, 0.5 - x * x - y * y])
    assert np.allclose(up, [0, 1, 0])

    # One material per step, offered as KHR_materials_variants; the last step's by default.
    names = [f"step_{s:06d}" for s in STEPS]
    assert [m.name for m in gltf.materials] == names and primitive.material == len(STEPS) - 1
    variants = gltf.extensions["KHR_materials_variants"]["variants"]
    assert [v["name"] for v in variants] == names
    mappings = primitive.extensions["KHR_materials_variants"]["mappings"]
    assert [(m["material"], m["variants"]) for m in mappings] == [(k, [k]) for k in range(4)]


def rendered_colour(run, step, appearance):
    """The sRGB-encoded albedo the renderer draws for a step (FrameRenderer._set_albedo)."""
    return srgb_encode(
        np.clip(appearance.albedo(read_exr(run / f"step_{step:06d}.exr", layer="fields")), 0, 1)
    )


def lab_of_srgb(encoded):
    """CIE Lab of sRGB-encoded colours (the IEC 61966-2-1 decoding)."""
    import colour

    return linear_srgb_to_lab(colour.cctf_decoding(encoded, function="sRGB"))


def test_gltf_base_colour_changes_between_steps_as_the_render_does(run, tmp_path):
    """The base colour of each step is the rendered skin albedo: between two steps it changes
    as the rendered albedo does (within 2 dE00 per texel), which the false-colour bake of one
    field (the control) does not."""
    appearance = SkinAppearance()
    first, last = STEPS[0], STEPS[-1]
    rendered = {s: lab_of_srgb(rendered_colour(run, s, appearance)) for s in (first, last)}
    change = delta_e00(rendered[first], rendered[last])
    assert np.median(change) > 2.0  # drying visibly changes the skin colour

    def exported_change(path):
        gltf, _, image = load_glb(path)
        lab = {}
        for k, step in ((0, first), (-1, last)):
            texture = gltf.materials[k].pbrMetallicRoughness.baseColorTexture.index
            lab[step] = lab_of_srgb(image(gltf.textures[texture].source)[0] / 255.0)
        return lab, delta_e00(lab[first], lab[last])

    lab, exported = exported_change(export_gltf(run, tmp_path / "a.glb", steps=[first, last]))
    for step in (first, last):
        assert np.percentile(delta_e00(lab[step], rendered[step]), 99) < 1.0
    assert np.abs(exported - change).max() < 2.0
    _, control = exported_change(
        export_gltf(run, tmp_path / "b.glb", steps=[first, last], field="haemoglobin_saturation")
    )
    assert np.median(np.abs(control - change)) > 2.0


def test_gltf_carries_the_chromophore_fields_as_data_textures(run, tmp_path):
    gltf, _, image = load_glb(export_gltf(run, tmp_path / "a.glb", steps=[2, 4]))
    blob = gltf.binary_blob()
    for material, step in zip(gltf.materials, [2, 4]):
        fields = material.extras["decaysim"]["fields"]
        textures = read_exr(run / f"step_{step:06d}.exr", layer="fields")
        assert set(fields) == {f for f in FIELDS if f in textures}
        assert "haemoglobin_saturation" in fields and ("moisture" in fields) == (step == 4)
        for name, index in fields.items():
            view = gltf.bufferViews[gltf.images[gltf.textures[index].source].bufferView]
            png = tmp_path / f"{name}.png"
            png.write_bytes(blob[view.byteOffset : view.byteOffset + view.byteLength])
            expected = np.clip(textures[name], 0, 1)
            assert np.abs(read_png(png) - expected).max() <= 0.51 / 65535 + 1e-7, name


def test_gltf_uvs_sample_the_texture_where_the_vertex_is(run, body, tmp_path):
    """Looking a texture up the glTF way (origin top-left) at a vertex's TEXCOORD_0 gives the
    vertex's own field value; the un-flipped convention does not."""
    gltf, array, _ = load_glb(export_gltf(run, tmp_path / "arm.glb", steps=[2]))
    uv = array(gltf.meshes[0].primitives[0].attributes.TEXCOORD_0).astype(np.float64)
    texture = read_exr(run / "step_000002.exr", layer="fields")["haemoglobin"]
    field = ply(run, 2)[1]["haemoglobin"][body.render_layout.to_sim]
    column = np.clip((uv[:, 0] * RESOLUTION).astype(int), 0, RESOLUTION - 1)

    def error(rows):  # median over the vertices of |nearest texel - vertex value|
        return np.median(
            np.abs(texture[np.clip(rows.astype(int), 0, RESOLUTION - 1), column] - field)
        )

    assert error(uv[:, 1] * RESOLUTION) < 0.25 * field.std() < error((1 - uv[:, 1]) * RESOLUTION)


def test_gltf_embeds_the_callers_albedo(run, tmp_path):
    ramp = np.linspace(0, 1, RESOLUTION)
    albedo = np.stack(np.broadcast_arrays(ramp[:, None], ramp[None, :], 0.25), axis=2)
    gltf, _, image = load_glb(export_gltf(run, tmp_path / "a.glb", steps=[3, 4], albedo=albedo))
    assert len(gltf.meshes[0].primitives[0].targets) == 2
    decoded, png = image(0)
    assert np.abs(decoded - srgb_encode(albedo) * 255).max() <= 0.51
    assert decoded[0, 0, 2] == decoded[-1, -1, 2] == round(srgb_encode(0.25) * 255)
    path = tmp_path / "albedo.png"
    path.write_bytes(png)
    gltf, _, image = load_glb(export_gltf(run, tmp_path / "b.glb", albedo=path))
    assert image(0)[1] == png


# ------------------------------------------------------------------------------ USD
def test_usd_time_samples_points_and_field_primvars(run, body, tmp_path):
    from pxr import Usd, UsdGeom, UsdShade

    path = export_usd(run, tmp_path / "arm.usdc", time_codes_per_second=48, seconds_per_day=6.0)
    stage = Usd.Stage.Open(str(path))
    assert stage.GetTimeCodesPerSecond() == 48 and UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Body/Skin"))
    assert np.array_equal(
        np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3), body.skin.faces
    )
    assert set(mesh.GetFaceVertexCountsAttr().Get()) == {3}
    codes = [times(run)[s] / DAY * 6.0 * 48 for s in STEPS]
    assert np.allclose(mesh.GetPointsAttr().GetTimeSamples(), codes)
    primvars = UsdGeom.PrimvarsAPI(mesh)
    st = primvars.GetPrimvar("st")
    assert st.GetInterpolation() == UsdGeom.Tokens.faceVarying
    assert np.allclose(
        np.array(st.ComputeFlattened()), body.skin.uvs[body.skin.uv_faces.ravel()], atol=1e-7
    )
    names = {p.GetPrimvarName() for p in primvars.GetAuthoredPrimvars()} - {"st"}
    present = [set(ply(run, s)[1]) for s in STEPS]
    assert (
        names == set.union(*present) and len(set.union(*present) - set.intersection(*present)) > 0
    )
    for step, code in zip(STEPS, codes):
        stored, fields = ply(run, step)
        assert np.array_equal(np.array(mesh.GetPointsAttr().Get(code)), stored)
        for name in names:
            value = primvars.GetPrimvar(name).Get(code)
            if name in fields:
                assert primvars.GetPrimvar(name).GetInterpolation() == UsdGeom.Tokens.vertex
                assert np.array_equal(np.array(value), fields[name]), (step, name)
            else:
                assert value is None, (step, name)  # blocked where the step lacks it
    material, _ = UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()
    assert material.GetPath() == "/Body/Looks/Skin"
    # The base colour's file is time-sampled: each step reads its own rendered skin albedo.
    texture = UsdShade.Shader(stage.GetPrimAtPath("/Body/Looks/Skin/BaseColour"))
    assert np.allclose(texture.GetInput("file").GetAttr().GetTimeSamples(), codes)
    appearance = SkinAppearance()
    for step, code in zip(STEPS, codes):
        asset = texture.GetInput("file").Get(code)
        assert asset.path == f"./arm_basecolor.{step:06d}.png" and asset.resolvedPath
        decoded = read_png(asset.resolvedPath)
        assert np.abs(decoded - rendered_colour(run, step, appearance)).max() <= 0.51 / 255 + 1e-9
        moisture = UsdShade.Shader(stage.GetPrimAtPath("/Body/Looks/Skin/Field_moisture"))
        data = moisture.GetInput("file").Get(code)
        textures = read_exr(run / f"step_{step:06d}.exr", layer="fields")
        assert (data is None) == ("moisture" not in textures)  # blocked in the livor steps
        if data is not None:
            expected = np.clip(textures["moisture"], 0, 1)
            assert np.abs(read_png(data.resolvedPath) - expected).max() <= 0.51 / 65535 + 1e-7
    assert texture.GetInput("sourceColorSpace").Get() == "sRGB"
    assert moisture.GetInput("sourceColorSpace").Get() == "raw"
    assert not usd_validation_errors(stage)


def test_usd_subsurface_inputs_follow_the_skin_model(run, tmp_path):
    """The UsdPreviewSurface carries MaterialX standard_surface subsurface inputs: colour from
    the base-colour texture, a radius per step that is widest in red and narrowest in blue (red
    light travels furthest in skin: Jensen et al. 2001, table 2, diffuse mean free paths 3.67 /
    1.37 / 0.68 mm) and of sub-millimetre to millimetre scale; USD validation stays clean."""
    from pxr import Usd, UsdShade

    path = export_usd(run, tmp_path / "arm.usda", steps=[1, 4])
    stage = Usd.Stage.Open(str(path))
    surface = UsdShade.Shader(stage.GetPrimAtPath("/Body/Looks/Skin/Surface"))
    assert surface.GetInput("subsurface").Get() == 1.0
    assert surface.GetInput("specular_IOR").Get() > 1.3
    source = surface.GetInput("subsurface_color").GetConnectedSources()[0][0].source
    assert source.GetPath() == "/Body/Looks/Skin/BaseColour"
    radius, scale = surface.GetInput("subsurface_radius"), surface.GetInput("subsurface_scale")
    codes = radius.GetAttr().GetTimeSamples()
    assert len(codes) == 2 and scale.GetAttr().GetTimeSamples() == codes
    for code in codes:
        r = np.array(radius.Get(code)) * scale.Get(code)
        assert r[0] > r[1] > r[2] > 0 and np.isclose(max(radius.Get(code)), 1.0)
        assert 1e-4 < scale.Get(code) < 1e-2  # [m]
    assert not usd_validation_errors(stage)


def usd_validation_errors(stage):
    """Errors of OpenUSD's own validators (UsdValidation, every registered validator)."""
    from pxr import UsdValidation

    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    return [
        e.GetMessage() for e in errors if e.GetType() == UsdValidation.ValidationErrorType.Error
    ]


# ------------------------------------------------------------------------------ Mitsuba
@pytest.mark.parametrize("bsdf", ["principled", "skin"])
def test_mitsuba_scene_loads_and_renders(run, body, tmp_path, bsdf):
    from decaysim.core.backend import mitsuba

    mi = mitsuba()
    path = export_mitsuba_xml(run, tmp_path, bsdf=bsdf, resolution=(32, 24), spp=4)
    assert path.name == f"step_{STEPS[-1]:06d}.xml"
    scene = mi.load_file(str(path))
    (skin,) = [s for s in scene.shapes() if s.id() == "skin"]
    layout = body.render_layout
    assert skin.vertex_count() == len(layout.to_sim) and skin.face_count() == len(layout.faces)
    params = mi.traverse(scene)
    stored, _ = ply(run, STEPS[-1])
    assert np.array_equal(
        np.array(params["skin.vertex_positions"]).reshape(-1, 3), stored[layout.to_sim]
    )
    texcoords = np.array(params["skin.vertex_texcoords"]).reshape(-1, 2)
    assert np.allclose(texcoords, np.stack([layout.uv[:, 0], 1 - layout.uv[:, 1]], 1), atol=1e-6)
    image = np.asarray(mi.render(scene, seed=0))
    assert image.shape == (24, 32, 3) and np.isfinite(image).all()
    assert image.mean() > 0.02 and (image.sum(axis=2) > 0.1).mean() > 0.1


# ------------------------------------------------------------------------------ errors
def test_clear_errors(run, tmp_path):
    with pytest.raises(FileNotFoundError, match="no such run folder"):
        export_gltf(tmp_path / "nowhere", tmp_path / "a.glb")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"manifest.json: missing"):
        export_usd(tmp_path / "empty", tmp_path / "a.usda")
    with pytest.raises(
        ValueError, match=r"unknown output step 7; the run has 4 output steps: 1, 2, 3, 4"
    ):
        export_gltf(run, tmp_path / "a.glb", steps=[1, 7])
    with pytest.raises(ValueError, match="no output steps given"):
        export_usd(run, tmp_path / "new" / "a.usda", steps=[])
    with pytest.raises(
        ValueError, match="step 1 has no texture field 'colour'; it has: .*haemoglobin_saturation"
    ):
        export_gltf(run, tmp_path / "a.glb", field="colour")
    with pytest.raises(ValueError, match="step 1 has no texture field 'moisture'"):
        export_gltf(run, tmp_path / "a.glb", field="moisture")  # the livor steps lack it
    with pytest.raises(ValueError, match="--spp: not an option of --format gltf"):
        export_run(run, "gltf", tmp_path / "a.glb", spp=4)
    with pytest.raises(ValueError, match=r"must end in \.glb"):
        export_gltf(run, tmp_path / "a.gltf")
    with pytest.raises(ValueError, match="exports one step, got 2"):
        export_run(run, "mitsuba", tmp_path, steps=[1, 2])
    with pytest.raises(ValueError, match="export format 'fbx'"):
        export_run(run, "fbx", tmp_path / "a.fbx")
    assert not list(tmp_path.glob("a.*")) and not (tmp_path / "new").exists()


def test_run_without_uvs(run, body, tmp_path):
    """Geometry exports without UVs; asking for a texture is a clear error."""
    bare = tmp_path / "bare"
    shutil.copytree(run, bare)
    skin = SurfaceMesh(body.skin.vertices, body.skin.faces, name="bare")
    dataclasses.replace(body, skin=skin).save(bare / "body.npz")
    with pytest.raises(ValueError, match="skin has no UVs, cannot export a texture"):
        export_gltf(bare, tmp_path / "a.glb", field="moisture")
    gltf, array, _ = load_glb(export_run(bare, "gltf", tmp_path / "b.glb", steps=[4]))
    attributes = gltf.meshes[0].primitives[0].attributes
    assert attributes.TEXCOORD_0 is None and not gltf.images
    assert len(array(attributes.POSITION)) == len(body.skin.vertices)


# ------------------------------------------------------------------------------ weathering maps
def grid_plane(n=8, size=0.2):
    """A flat square [m] in the z = 0 plane, normal +z, UVs along x and y."""
    t = np.linspace(0.0, 1.0, n + 1)
    u, v = np.meshgrid(t, t)
    index = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, 1:], index[1:, :-1]
    faces = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    vertices = np.stack([u * size, v * size, 0 * u], -1).reshape(-1, 3)
    uvs = np.stack([u, v], -1).reshape(-1, 2) * 0.96 + 0.02
    return SurfaceMesh(vertices, faces, uvs, faces.copy(), name="plane")


def test_weathering_maps_are_opengl_data_pngs(tmp_path):
    """normal_map.png decodes a flat surface to (0, 0, 1) within 1 degree (no sRGB curve on the
    data) with green towards +v (OpenGL: a height rising towards +v tilts the normal to -v);
    coverage.png holds the coverage as linear 16-bit data."""
    from decaysim.core.atlas import MaterialAtlas
    from decaysim.optics.appearance.weathering import weathering_maps
    from decaysim.pipeline.weather import write_maps

    atlas = MaterialAtlas.for_surface(grid_plane(), ["rust"], 32)
    inside = atlas.texel_face >= 0

    def decoded_normal(rust):
        atlas.data[0] = rust
        folder = tmp_path / str(len(list(tmp_path.iterdir())))
        folder.mkdir()
        maps = weathering_maps(atlas, {"height": {"rust": 0.01}})
        paths = write_maps(maps, folder)
        normal = read_png(paths["normal_map"]) * 2.0 - 1.0
        return normal / np.linalg.norm(normal, axis=2, keepdims=True), maps, paths

    flat, maps, paths = decoded_normal(np.zeros((32, 32)))
    angle = np.degrees(np.arccos(np.clip(flat[inside] @ [0.0, 0.0, 1.0], -1, 1)))
    assert angle.max() < 1.0
    coverage = read_png(paths["coverage"])
    assert coverage.shape == (32, 32)
    assert np.abs(coverage - np.clip(maps["coverage"], 0, 1)).max() <= 0.51 / 65535 + 1e-9
    rows = np.arange(32)[:, None] * np.ones((1, 32))
    rising_up_the_image = (31 - rows) * 0.3  # row 0 is the top (v = 1): higher towards +v
    sloped, _, _ = decoded_normal(rising_up_the_image)
    core = inside & (np.abs(rows - 16) < 8)
    assert (sloped[core][:, 1] < -0.1).all() and np.abs(sloped[core][:, 0]).max() < 0.05


# ------------------------------------------------------------------------------ command line
def test_export_command_takes_the_exporters_options(run, tmp_path, capsys):
    from decaysim.cli import main

    out = tmp_path / "a.glb"
    args = ["export", str(run), "--format", "gltf", "--out", str(out), "--steps", "3", "4"]
    assert main([*args, "--field", "moisture", "--seconds-per-day", "30", "-q"]) == 0
    assert capsys.readouterr().err == ""  # -q: no progress notes
    gltf, array, _ = load_glb(out)
    assert gltf.materials[0].extras["decaysim"]["base_colour"]["field"] == "moisture"
    assert gltf.extras["decaysim"]["seconds_per_day"] == 30.0
    assert main([*args, "--spp", "4"]) == 2
    assert "--spp: not an option of --format gltf; it takes: --field" in capsys.readouterr().err


def test_missing_optional_extra_names_it(run, tmp_path, capsys, monkeypatch):
    """Without usd-core, ``export --format usd`` exits 1 naming the extra, no traceback."""
    import sys

    from decaysim.cli import main

    monkeypatch.setitem(sys.modules, "pxr", None)  # import pxr fails as if not installed
    assert main(["export", str(run), "--format", "usd", "--out", str(tmp_path / "a.usda")]) == 1
    err = capsys.readouterr().err
    assert "needs the optional extra [usd]" in err and "pip install 'decaysim[usd]'" in err
    assert "Traceback" not in err


def test_render_out_writes_there_and_the_seed_fixes_the_noise(run, tmp_path, capsys):
    """``render --out`` writes there (not into the run); the EXR carries alpha and planar and
    ray depth, the PNG alpha; ``--seed`` renders the same frames bit for bit, another seed
    other noise."""
    import OpenEXR
    from PIL import Image

    from decaysim.cli import main

    before = sorted((run / "renders").glob("*")) if (run / "renders").exists() else []
    small = ["--res", "24x18", "--spp", "1", "--quality", "preview"]
    for name, seed in (("frames", "5"), ("again", "5"), ("other", "6")):
        code = main(
            ["render", str(run), "--steps", "1", "4", *small, "--seed", seed]
            + ["--out", str(tmp_path / name)]
        )
        assert code == 0
    out = tmp_path / "frames"
    assert {p.name for p in out.glob("step_*")} >= {"step_000001.exr", "step_000004.png"}
    assert (out / "contact_sheet.png").exists()
    after = sorted((run / "renders").glob("*")) if (run / "renders").exists() else []
    assert after == before

    def channels(folder):
        with OpenEXR.File(str(folder / "step_000004.exr"), separate_channels=True) as exr:
            return {k: np.array(v.pixels) for k, v in exr.channels().items()}

    frame, again, other = (channels(tmp_path / n) for n in ("frames", "again", "other"))
    assert {"A", "depth.Z", "depth.T", "R", "albedo.R", "normal.Z"} <= set(frame)
    assert all(np.array_equal(frame[k], again[k]) for k in frame)
    assert not np.array_equal(frame["R"], other["R"])
    hit = frame["A"] > 0
    assert hit.any() and not hit.all()
    assert np.all(frame["depth.Z"][hit] <= frame["depth.T"][hit] + 1e-6)
    png = np.asarray(Image.open(out / "step_000004.png"))
    assert png.shape == (18, 24, 4)
    assert np.array_equal(png[..., 3] > 0, hit)


# ------------------------------------------------------------------------------ EXR conventions
def test_step_exr_channels_and_metadata(run):
    """Step textures are the ``fields`` layer, and the header says when, which scenario and in
    what units (read with OpenImageIO, as compositors do)."""
    import OpenImageIO as oiio

    manifest = json.loads((run / "manifest.json").read_text())
    for output in manifest["outputs"]:
        exr = oiio.ImageInput.open(str(run / f"step_{output['step']:06d}.exr"))
        spec = exr.spec()
        exr.close()
        names = list(spec.channelnames)
        assert names and all(n.startswith("fields.") for n in names)
        assert "fields.haemoglobin_saturation" in names
        assert spec.getattribute("decaysim:time_after_death_s") == pytest.approx(output["time_s"])
        assert spec.getattribute("decaysim:scenario_hash") == manifest["scenario_hash"]
        units = json.loads(spec.getattribute("decaysim:units"))
        assert set(units) == set(names) and units["fields.haemoglobin_saturation"] == "1"


def test_time_series_csv(run, tmp_path):
    from decaysim.io.files import write_csv
    from decaysim.pipeline.pictures import time_series

    series = time_series(run)
    path = write_csv(tmp_path / "series.csv", series)
    header = path.read_text().splitlines()[0].split(",")
    table = np.genfromtxt(path, delimiter=",", skip_header=1)
    assert header == list(series) and table.shape == (len(STEPS), len(series))
    for k, name in enumerate(header):
        assert np.allclose(table[:, k], series[name], rtol=1e-8, equal_nan=True), name


def test_gltf_passes_the_khronos_validator(run, tmp_path):
    """The Khronos glTF-Validator (installed by ``scripts/setup.sh test``) reports no errors and
    no warnings for the per-step materials, variants, data textures and morph animation (the
    unused data textures are infos)."""
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    validator = root / ".venv" / "gltf-validator" / "node_modules" / "gltf-validator"
    path = export_gltf(run, tmp_path / "a.glb")
    result = subprocess.run(
        ["node", str(root / "scripts" / "gltf_validate.js"), str(path)],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "GLTF_VALIDATOR": str(validator)},
    )
    issues = json.loads(result.stdout)["issues"]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"][:5]
    assert {m["code"] for m in issues["messages"]} <= {"UNUSED_OBJECT"}


# ------------------------------------------------------------------------------ volumes
def test_volume_export_reads_back_in_mitsuba(run, tmp_path):
    """``export --format vol``: per step one ``.vol`` per chromophore whose header (shape, box)
    and data read back as the medium grid the volumetric render uses, which Mitsuba's own
    ``gridvolume`` loads (through the index's ``to_world``) with the same box and maximum; the
    water grid follows the drying."""
    from decaysim.core.backend import mitsuba
    from decaysim.io.run_folder import RunFolder
    from decaysim.io.volumes import read_vol
    from decaysim.optics.appearance.medium import CHROMOPHORES, MediumGrid

    out = tmp_path / "volumes"
    index_path = export_run(run, "vol", out, steps=[1, 4], voxels=12)
    index = json.loads(index_path.read_text())
    assert index["steps"] == [1, 4] and set(index["files"]) == set(CHROMOPHORES)
    assert index["units"]["bilirubin"] == "umol/L" and index["units"]["water"] == "1"
    folder = RunFolder.open(run)
    grid = MediumGrid(folder.body, 12)
    mi = mitsuba()
    water = {}
    for k, output in enumerate(folder.select(frames=[1, 4])):
        frame = folder.frame_inputs(output)
        expected = grid.weights(SkinAppearance(), frame.node_fields, frame.node_positions)
        for name in CHROMOPHORES:
            path = out / index["files"][name][k]
            assert path.name == f"{name}_{output['step']:06d}.vol"
            data, lo, hi = read_vol(path)
            assert data.shape == (*grid.shape, 1) and list(grid.shape) == index["shape_zyx"]
            assert np.allclose(lo, grid.bbox_min, atol=1e-6) and np.allclose(hi, grid.bbox_max)
            assert np.allclose(data[..., 0], expected[name], rtol=1e-6, atol=1e-7)
        water_file = str(out / index["files"]["water"][k])
        placed = mi.ScalarTransform4f(np.array(index["to_world"]))
        volume = mi.load_dict({"type": "gridvolume", "filename": water_file, "to_world": placed})
        box = volume.bbox()
        assert np.allclose([box.min, box.max], [grid.bbox_min, grid.bbox_max], atol=1e-6)
        assert volume.max() == pytest.approx(float(expected["water"].max()), rel=1e-6)
        water[output["step"]] = read_vol(water_file)[0]
    assert water[4].mean() < water[1].mean()  # the body dried between steps 1 and 4
    (out / "bad.vol").write_bytes(b"VOX" + bytes(60))
    with pytest.raises(ValueError, match="bad.vol: not a float32 Mitsuba .vol"):
        read_vol(out / "bad.vol")


# ------------------------------------------------------------------------------ Blender
def test_blender_script_reads_the_gltf_it_is_written_for(run, tmp_path, monkeypatch):
    """``export --format gltf --blender`` writes ``<stem>_blender.py`` beside the ``.glb``: it
    compiles, names that file, and its readers (run here with a stand-in ``bpy``; Blender's own
    importer reads the rest, which the glTF-Validator test checks) find a material with a
    base-colour texture for every step, a frame per step in time order, and the skin model's
    subsurface radius per step (red widest)."""
    import importlib.util
    import sys
    import types

    from decaysim.cli import main

    glb = tmp_path / "arm.glb"
    assert main(["export", str(run), "--format", "gltf", "--out", str(glb), "--blender"]) == 0
    script = tmp_path / "arm_blender.py"
    compile(script.read_text(), str(script), "exec")
    monkeypatch.setitem(sys.modules, "bpy", types.ModuleType("bpy"))
    spec = importlib.util.spec_from_file_location("arm_blender", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.GLB == glb.resolve()
    document = module.glb_document(module.GLB)
    info = document["extras"]["decaysim"]
    assert info["steps"] == STEPS
    frames = module.step_frames(info, 24.0)
    assert frames == sorted(frames) and frames[0] == 1
    materials = {m["name"]: m for m in document["materials"]}
    for step in info["steps"]:
        assert "baseColorTexture" in materials[f"step_{step:06d}"]["pbrMetallicRoughness"]
    radii = np.array(info["subsurface_radius_m"])
    assert radii.shape == (len(STEPS), 3) and np.all(radii[:, 0] > radii[:, 2])
    (tmp_path / "bad.glb").write_bytes(b"glTX" + bytes(16))
    with pytest.raises(ValueError, match="not a binary glTF 2.0 file"):
        module.glb_document(tmp_path / "bad.glb")

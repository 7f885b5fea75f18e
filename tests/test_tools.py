"""Tools: generation, mass properties, export/load round trip, users' meshes and URDFs, specs."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pybullet
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from keto.errors import KetoError
from keto.tools import (
    BUILTIN_SETS,
    SPLIT_SIZES,
    Part,
    Tool,
    builtin_set,
    describe_tools,
    export_set,
    export_tool,
    generate_tool,
    load_exported,
    load_mesh,
    load_urdf,
    resolve_tools,
)
from keto.tools.generator import OTHER_KINDS

IDENTITY = (0.0, 0.0, 0.0, 1.0)


def params(tool: Tool) -> tuple:
    """Everything that defines a tool's geometry and physics (not its name)."""
    return (tool.family, tool.kind, tool.friction,
            tuple((p.shape, p.size, p.position, p.quaternion, p.mass, p.role, p.sides) for p in tool.parts))


def params_hash(tool: Tool) -> str:
    return hashlib.sha256(repr(params(tool)).encode()).hexdigest()


@pytest.fixture(scope="module")
def all_tools() -> dict[str, tuple[Tool, ...]]:
    return {name: builtin_set(name) for name in BUILTIN_SETS}


@pytest.fixture(autouse=True)
def cache_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    cache = tmp_path / "cache"
    monkeypatch.setenv("KETO_CACHE_DIR", str(cache))
    return cache


@pytest.fixture
def bullet():
    client = pybullet.connect(pybullet.DIRECT)
    yield client
    pybullet.disconnect(client)


def one_line_error(excinfo: pytest.ExceptionInfo) -> str:
    message = str(excinfo.value)
    assert message and "\n" not in message
    return message


def box_tool(size=(0.2, 0.03, 0.02), position=(0.0, 0.0, 0.01), quaternion=IDENTITY, mass=0.3) -> Tool:
    return Tool("box", "user", (Part("box", size, position, quaternion, mass),))


def l_shape() -> trimesh.Trimesh:
    """A non-convex L: two boxes side by side, concatenated."""
    handle = trimesh.creation.box(extents=(0.20, 0.03, 0.03))
    handle.apply_translation((0.10, 0.0, 0.015))
    foot = trimesh.creation.box(extents=(0.03, 0.10, 0.03))
    foot.apply_translation((0.185, 0.065, 0.015))
    return trimesh.util.concatenate([handle, foot])


# ------------------------------------------------------------------------------------ generation

def test_same_tool_in_separate_processes():
    keys = [("train", "hammer", 0), ("train", "other", 17), ("test", "hammer", 299), ("test", "other", 42)]
    script = ("import hashlib, sys\n"
              "from keto.tools import generate_tool\n"
              "for s, f, i in " + repr(keys) + ":\n"
              "    t = generate_tool(s, f, i)\n"
              "    p = (t.family, t.kind, t.friction, tuple((q.shape, q.size, q.position, q.quaternion, q.mass,"
              " q.role, q.sides) for q in t.parts))\n"
              "    print(hashlib.sha256(repr(p).encode()).hexdigest())\n")
    runs = [subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                             text=True) for _ in range(2)]
    outputs = [run.communicate(timeout=60)[0].split() for run in runs]
    assert all(run.returncode == 0 for run in runs)
    expected = [params_hash(generate_tool(*key)) for key in keys]
    assert outputs[0] == outputs[1] == expected


#: digest of every tool of the four paper sets (train/test x hammer/other); results in RESULTS.md and
#: every dataset refer to these tools by name, so they must never change
PAPER_SETS_DIGEST = "4b8792ffa63cd0a3b8dbcddc330828b128ebc74406112e39c5d765f6bce18209"


def test_paper_sets_are_pinned(all_tools):
    digest = hashlib.sha256()
    for name in ("train/hammer", "train/other", "test/hammer", "test/other"):
        for tool in all_tools[name]:
            digest.update(params_hash(tool).encode())
    assert digest.hexdigest() == PAPER_SETS_DIGEST


def test_train_val_and_test_tools_never_coincide(all_tools):
    everything = [params(t) for tools in all_tools.values() for t in tools]
    assert len(everything) == 2 * sum(SPLIT_SIZES.values()) == 2 * (300 + 300 + 100)
    assert len(set(everything)) == len(everything)
    by_split = {split: {params(t) for name in BUILTIN_SETS if name.startswith(f"{split}/") for t in all_tools[name]}
                for split in SPLIT_SIZES}
    assert len(by_split["val"]) == 200
    assert not by_split["train"] & by_split["test"]
    assert not by_split["val"] & (by_split["train"] | by_split["test"])


def test_sizes_masses_and_resting_pose(all_tools):
    for tools in all_tools.values():
        for tool in tools:
            assert tool.labelled and 0.8 <= tool.friction <= 1.0
            (handle,) = tool.parts_with_role("handle")
            assert 0.20 <= handle.size[0] <= 0.30
            assert all(0.02 <= d <= 0.04 for d in handle.size[1:]), tool.name
            assert 0.2 <= handle.mass <= 0.4
            for part in tool.parts_with_role("head"):
                assert 0.06 <= part.size[0] <= 0.20 and all(0.02 <= d <= 0.04 for d in part.size[1:])
                assert 0.04 <= part.mass <= 0.08
            for part in tool.parts_with_role("part"):
                assert 0.05 <= part.size[0] <= 0.12 and 0.04 <= part.mass <= 0.08
            # every part rests on the plane z = 0
            for mesh in tool.meshes:
                assert abs(mesh.vertices[:, 2].min()) < 1e-9, tool.name
            assert abs(tool.bounds()[0, 2]) < 1e-9


def test_hammers_have_heads_and_others_cover_all_kinds(all_tools):
    for split in ("train", "test"):
        for tool in all_tools[f"{split}/hammer"]:
            assert tool.kind == "T" and len(tool.parts_with_role("head")) == 1
            assert 0.10 <= tool.parts_with_role("head")[0].size[0] <= 0.20
        others = all_tools[f"{split}/other"]
        assert {t.kind for t in others} == set(OTHER_KINDS)
        assert all(len(t.parts) == 3 for t in others if t.kind == "three")


# ------------------------------------------------------------------------------- mass properties

def test_box_inertia_matches_analytic():
    a, b, c, m = 0.2, 0.03, 0.02, 0.3
    quat = Rotation.from_euler("zyx", [0.4, 0.2, -0.3]).as_quat()
    props = box_tool((a, b, c), (0.05, -0.02, 0.01), tuple(quat), m).mass_properties
    diagonal = m / 12 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
    rot = Rotation.from_quat(quat).as_matrix()
    assert props.mass == pytest.approx(m)
    np.testing.assert_allclose(props.com, (0.05, -0.02, 0.01), atol=1e-12)
    np.testing.assert_allclose(props.inertia, rot @ diagonal @ rot.T, rtol=0, atol=1e-12)


def test_cylinder_inertia_matches_analytic():
    from keto.tools.model import ROUND_SECTIONS

    length, diameter, m = 0.25, 0.03, 0.35
    tool = Tool("c", "user", (Part("cylinder", (length, diameter, diameter), (0.0, 0.0, 0.015), IDENTITY, m),))
    props = tool.mass_properties
    # a true cylinder, to within the faceting of the 24-sided section
    r = diameter / 2
    solid = m * np.diag([r * r / 2, (3 * r * r + length ** 2) / 12, (3 * r * r + length ** 2) / 12])
    np.testing.assert_allclose(props.inertia, solid, rtol=0.02, atol=1e-12)
    # and exactly the regular polygon prism the part is made of
    polar = r * r * (1 + 2 * np.cos(np.pi / ROUND_SECTIONS) ** 2) / 6  # per unit mass
    prism = m * np.diag([polar, polar / 2 + length ** 2 / 12, polar / 2 + length ** 2 / 12])
    np.testing.assert_allclose(props.inertia, prism, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(props.com, (0.0, 0.0, 0.015), atol=1e-12)


def test_two_part_com_is_mass_weighted_mean():
    handle = Part("box", (0.2, 0.03, 0.02), (0.0, 0.0, 0.01), IDENTITY, 0.3, "handle")
    head = Part("box", (0.03, 0.1, 0.02), (0.1, 0.02, 0.01), IDENTITY, 0.1, "head")
    props = Tool("t", "hammer", (handle, head)).mass_properties
    com = (0.3 * np.array(handle.position) + 0.1 * np.array(head.position)) / 0.4
    np.testing.assert_allclose(props.com, com, atol=1e-12)
    assert props.mass == pytest.approx(0.4)
    # parallel axis theorem about the common COM
    expected = np.zeros((3, 3))
    for part in (handle, head):
        a, b, c = part.size
        d = np.array(part.position) - com
        expected += part.mass / 12 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
        expected += part.mass * (d @ d * np.eye(3) - np.outer(d, d))
    np.testing.assert_allclose(props.inertia, expected, atol=1e-12)


# ------------------------------------------------------------------------------------- export

def sample_tools() -> list[Tool]:
    tools = [builtin_set(name, 8)[i] for name in BUILTIN_SETS for i in (0, 5)]
    tools.append(next(t for t in builtin_set("test/other") if t.kind == "three"))
    return tools


def test_export_round_trip_and_pybullet(tmp_path, bullet):
    tools = sample_tools()
    folders = export_set(tools, tmp_path / "out", progress=False)
    index = json.loads((tmp_path / "out" / "index.json").read_text())
    assert [e["name"] for e in index["tools"]] == [t.name for t in tools]
    assert [e["folder"] for e in index["tools"]] == [f.name for f in folders]
    for tool, folder in zip(tools, folders, strict=True):
        assert sorted(p.name for p in folder.iterdir()) == sorted(
            ["manifest.json", "tool.urdf"] + [f"part_{i:02d}.obj" for i in range(len(tool.parts))])
        manifest = json.loads((folder / "manifest.json").read_text())
        assert manifest["keto_version"] and manifest["name"] == tool.name and manifest["family"] == tool.family
        back = load_exported(folder)
        assert back == tool and back.parts == tool.parts and back.labelled
        assert load_urdf(folder / "tool.urdf") == tool  # an exported URDF comes back labelled

        props = tool.mass_properties
        body = pybullet.loadURDF(str(folder / "tool.urdf"), flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
                                 physicsClientId=bullet)
        info = pybullet.getDynamicsInfo(body, -1, physicsClientId=bullet)
        assert info[0] == pytest.approx(props.mass, rel=1e-9)
        assert info[1] == pytest.approx(tool.friction, rel=1e-9)
        np.testing.assert_allclose(sorted(info[2]), np.linalg.eigvalsh(props.inertia), rtol=1e-5)
        np.testing.assert_allclose(info[3], props.com, atol=1e-9)
        # each collision mesh sits at its part's pose (shape data is relative to the inertial frame)
        base_pos, base_orn = pybullet.getBasePositionAndOrientation(body, physicsClientId=bullet)
        shapes = pybullet.getCollisionShapeData(body, -1, physicsClientId=bullet)
        assert len(shapes) == len(tool.parts)
        for shape, part in zip(shapes, tool.parts, strict=True):
            pos, orn = pybullet.multiplyTransforms(base_pos, base_orn, shape[5], shape[6])
            np.testing.assert_allclose(pos, part.position, atol=1e-6)
            assert abs(np.dot(orn, part.quaternion)) == pytest.approx(1.0, abs=1e-6)
        # the mass is right even without the inertia flag
        plain = pybullet.loadURDF(str(folder / "tool.urdf"), physicsClientId=bullet)
        assert pybullet.getDynamicsInfo(plain, -1, physicsClientId=bullet)[0] == pytest.approx(props.mass)


def test_export_part_meshes_are_in_the_part_frame(tmp_path):
    tool = next(t for t in builtin_set("test/other") if t.kind == "three")
    folder = export_tool(tool, tmp_path)
    for i, part in enumerate(tool.parts):
        mesh = trimesh.load(folder / f"part_{i:02d}.obj", force="mesh", process=False)
        np.testing.assert_allclose(mesh.vertices, part.local_mesh().vertices, atol=0)


def test_reexport_removes_stale_meshes(tmp_path):
    three = next(t for t in builtin_set("test/other") if t.kind == "three")
    two = Tool(three.name, three.family, three.parts[:2], three.friction, three.kind)
    export_tool(three, tmp_path)
    folder = export_tool(two, tmp_path)
    assert not (folder / "part_02.obj").exists()
    assert load_exported(folder) == two


def test_export_set_refuses_colliding_folder_names(tmp_path):
    a, b = box_tool(), box_tool()
    with pytest.raises(KetoError) as excinfo:
        export_set([a, b], tmp_path, progress=False)
    assert "box" in one_line_error(excinfo)


def test_user_mesh_tool_round_trip_keeps_vertices(tmp_path):
    path = tmp_path / "block.obj"
    trimesh.creation.box(extents=(0.1, 0.04, 0.02)).export(path)
    tool = load_mesh(path)
    back = load_exported(export_tool(tool, tmp_path / "out"))
    assert back == tool
    for a, b in zip(tool.parts, back.parts, strict=True):
        np.testing.assert_array_equal(a.vertices, b.vertices)


@pytest.mark.parametrize("edit, problem", [
    (lambda m: "{not json", "not valid JSON"),
    (lambda m: {**m, "format": "other"}, "format"),
    (lambda m: {k: v for k, v in m.items() if k != "friction"}, "friction"),
    (lambda m: {**m, "parts": []}, "parts"),
    (lambda m: {**m, "parts": [{**m["parts"][0], "shape": "blob"}]}, "blob"),
    (lambda m: {**m, "parts": [{**m["parts"][0], "size": [1, 2]}]}, "size"),
    (lambda m: {**m, "parts": [{**m["parts"][0], "mass": -1}]}, "mass"),
    (lambda m: {**m, "parts": [{**m["parts"][0], "role": "blade"}]}, "blade"),
])
def test_malformed_manifest_is_a_one_line_error(tmp_path, edit, problem):
    folder = export_tool(builtin_set("test/hammer", 1)[0], tmp_path)
    manifest = json.loads((folder / "manifest.json").read_text())
    changed = edit(manifest)
    (folder / "manifest.json").write_text(changed if isinstance(changed, str) else json.dumps(changed))
    with pytest.raises(KetoError) as excinfo:
        load_exported(folder)
    message = one_line_error(excinfo)
    assert "manifest.json" in message and problem in message


# --------------------------------------------------------------------------------- user tools

def write_urdf(path: Path, mesh_ref: str = "body.obj", body: str | None = None) -> Path:
    body = body if body is not None else (
        f'<link name="base"><inertial><mass value="0.25"/>'
        f'<inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>'
        f'<collision><geometry><mesh filename="{mesh_ref}"/></geometry></collision></link>')
    path.write_text(f'<?xml version="1.0"?><robot name="user">{body}</robot>')
    return path


def test_load_urdf(tmp_path):
    trimesh.creation.box(extents=(0.2, 0.03, 0.03)).export(tmp_path / "body.obj")
    tool = load_urdf(write_urdf(tmp_path / "stick.urdf"))
    assert (tool.name, tool.family, tool.kind, tool.parts) == ("stick", "user", "urdf", ())
    assert Path(tool.urdf) == (tmp_path / "stick.urdf").resolve() and not tool.labelled


@pytest.mark.parametrize("content, problem", [
    ("<robot><link", "parseable"),
    ('<robot name="x"></robot>', "no <link>"),
    ('<model><link name="a"/></model>', "<robot>"),
])
def test_load_urdf_rejects_bad_files(tmp_path, content, problem):
    path = tmp_path / "bad.urdf"
    path.write_text(content)
    with pytest.raises(KetoError) as excinfo:
        load_urdf(path)
    assert problem in one_line_error(excinfo)


def test_load_urdf_rejects_missing_and_package_meshes(tmp_path):
    with pytest.raises(KetoError) as excinfo:
        load_urdf(write_urdf(tmp_path / "a.urdf", "missing.obj"))
    assert "missing.obj" in one_line_error(excinfo)
    with pytest.raises(KetoError) as excinfo:
        load_urdf(write_urdf(tmp_path / "b.urdf", "package://robot/meshes/x.obj"))
    assert "package://" in one_line_error(excinfo)


def test_load_convex_mesh_is_one_part(tmp_path):
    path = tmp_path / "block.obj"
    box = trimesh.creation.box(extents=(0.15, 0.04, 0.02))
    box.apply_translation((1.0, 2.0, 3.0))
    box.export(path)
    tool = load_mesh(path, mass=0.5)
    assert (tool.name, tool.family, tool.kind, len(tool.parts)) == ("block", "user", "mesh", 1)
    (part,) = tool.parts
    assert part.shape == "mesh" and part.role is None and part.mass == pytest.approx(0.5)
    bounds = tool.bounds()
    np.testing.assert_allclose(bounds, [[-0.075, -0.02, 0.0], [0.075, 0.02, 0.02]], atol=1e-9)
    assert not tool.labelled


def test_load_concave_mesh_decomposes_and_caches(tmp_path, cache_dir, monkeypatch, capfd):
    path = tmp_path / "ell.stl"
    l_shape().export(path)
    calls = []
    vhacd = pybullet.vhacd

    def counting_vhacd(*args, **kwargs):
        calls.append(args)
        return vhacd(*args, **kwargs)

    monkeypatch.setattr(pybullet, "vhacd", counting_vhacd)
    capfd.readouterr()
    tool = load_mesh(path, mass=0.4)
    assert capfd.readouterr().out == ""  # V-HACD's progress output is silenced
    assert len(calls) == 1 and len(tool.parts) >= 2
    assert len(list((cache_dir / "vhacd").glob("*.obj"))) == 1
    assert all(p.shape == "mesh" and p.role is None for p in tool.parts)
    for part in tool.parts:
        mesh = part.local_mesh()
        assert mesh.is_convex and mesh.volume > 0
    assert tool.mass == pytest.approx(0.4)
    bounds = tool.bounds()
    assert abs(bounds[0, 2]) < 1e-9
    np.testing.assert_allclose(bounds[0, :2], -bounds[1, :2], atol=1e-9)
    assert 0.18 <= bounds[1, 0] - bounds[0, 0] <= 0.23

    again = load_mesh(path, mass=0.4)
    assert len(calls) == 1  # served from the cache
    assert again == tool


@pytest.mark.parametrize("make, problem", [
    (lambda p: p.write_text(""), "empty"),
    (lambda p: p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv nan 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"),
     "non-finite"),
    (lambda p: trimesh.creation.box(extents=(150.0, 30.0, 20.0)).export(p), "expected metres"),
    (lambda p: trimesh.creation.box(extents=(0.01, 0.005, 0.005)).export(p), "expected metres"),
    (lambda p: p.write_text("v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0.1 0.1 0\nf 1 2 3\nf 2 4 3\n"), "flat"),
])
def test_load_mesh_rejects_bad_meshes(tmp_path, make, problem):
    path = tmp_path / "bad.obj"
    make(path)
    with pytest.raises(KetoError) as excinfo:
        load_mesh(path)
    assert problem in one_line_error(excinfo)


def test_load_mesh_rejects_missing_and_unsupported(tmp_path):
    with pytest.raises(KetoError):
        load_mesh(tmp_path / "nope.obj")
    (tmp_path / "x.ply").write_text("ply")
    with pytest.raises(KetoError):
        load_mesh(tmp_path / "x.ply")


# ------------------------------------------------------------------------------------- specs

def test_resolve_builtin_sets():
    assert resolve_tools("test/hammer") == builtin_set("test/hammer")
    tools = resolve_tools("train/other:50")
    assert len(tools) == 50 and tools == builtin_set("train/other")[:50]


def test_resolve_folder_of_meshes_ignores_other_files(tmp_path):
    for name, length in (("spatula", 0.2), ("awl", 0.12)):
        trimesh.creation.box(extents=(length, 0.03, 0.02)).export(tmp_path / f"{name}.obj")
    (tmp_path / "notes.json").write_text('{"hello": 1}')
    (tmp_path / "README.md").write_text("my tools")
    tools = resolve_tools(str(tmp_path))
    assert [t.name for t in tools] == ["awl", "spatula"]
    assert all(t.kind == "mesh" for t in tools)


def test_resolve_folder_urdf_owns_its_mesh(tmp_path):
    trimesh.creation.box(extents=(0.2, 0.03, 0.03)).export(tmp_path / "stick.obj")
    trimesh.creation.box(extents=(0.1, 0.03, 0.03)).export(tmp_path / "other.stl")
    write_urdf(tmp_path / "stick.urdf", "stick.obj")
    tools = resolve_tools(tmp_path)
    assert [(t.name, t.kind) for t in tools] == [("other", "mesh"), ("stick", "urdf")]


def test_resolve_folder_of_exported_tools(tmp_path):
    tools = sample_tools()
    export_set(tools, tmp_path, progress=False)
    # a subfolder with its own URDF counts too, named after the folder
    (tmp_path / "mine").mkdir()
    trimesh.creation.box(extents=(0.2, 0.03, 0.03)).export(tmp_path / "mine" / "body.obj")
    write_urdf(tmp_path / "mine" / "model.urdf")
    (tmp_path / "empty").mkdir()
    resolved = resolve_tools(str(tmp_path))
    assert [t.name for t in resolved] == sorted([t.name for t in tools] + ["mine"])
    by_name = {t.name: t for t in resolved}
    assert all(by_name[t.name] == t for t in tools)
    assert by_name["mine"].kind == "urdf"
    # a single exported folder or file is a spec too
    assert resolve_tools(tmp_path / "test_hammer_0000") == (builtin_set("test/hammer")[0],)
    assert resolve_tools(tmp_path / "mine" / "body.obj")[0].kind == "mesh"


@pytest.mark.parametrize("spec, problem", [
    ("test/hamer", "unknown built-in tool set"),
    ("test/hammer:0", "bad tool count"),
    ("test/hammer:301", "bad tool count"),
    ("test/hammer:lots", "bad tool count"),
    ("", "empty"),
])
def test_resolve_errors(spec, problem):
    with pytest.raises(KetoError) as excinfo:
        resolve_tools(spec)
    message = one_line_error(excinfo)
    assert problem in message
    if "set" in problem:
        assert all(name in message for name in BUILTIN_SETS)


def test_resolve_path_errors(tmp_path):
    with pytest.raises(KetoError) as excinfo:
        resolve_tools(str(tmp_path / "nothing here"))
    assert "no such file or folder" in one_line_error(excinfo)
    (tmp_path / "README.md").write_text("no tools")
    with pytest.raises(KetoError) as excinfo:
        resolve_tools(str(tmp_path))
    assert "no tools" in one_line_error(excinfo)
    box = trimesh.creation.box(extents=(0.2, 0.03, 0.03))
    box.export(tmp_path / "same.obj")
    box.export(tmp_path / "same.stl")
    with pytest.raises(KetoError) as excinfo:
        resolve_tools(str(tmp_path))
    assert "same" in one_line_error(excinfo)


def test_describe_tools(tmp_path):
    trimesh.creation.box(extents=(0.2, 0.03, 0.03)).export(tmp_path / "body.obj")
    urdf = load_urdf(write_urdf(tmp_path / "stick.urdf"))
    text = describe_tools(list(builtin_set("test/hammer", 2)) + [urdf])
    lines = text.splitlines()
    assert lines[0].split() == ["name", "family", "kind", "parts", "mass", "kg", "length", "m", "labelled"]
    first = lines[2].split()
    hammer = builtin_set("test/hammer")[0]
    assert first[:4] == [hammer.name, "hammer", "T", "2"] and first[-1] == "yes"
    assert float(first[4]) == pytest.approx(hammer.mass, abs=1e-3)
    bounds = hammer.bounds()
    assert float(first[5]) == pytest.approx((bounds[1] - bounds[0]).max(), abs=1e-3)
    assert lines[4].split() == ["stick", "user", "urdf", "-", "0.250", "0.200", "no"]
    assert lines[-1] == "3 tools"

"""``keto predict`` and keto.perception: real data in, keypoints out.

A synthetic capture (a tilted table, a T-shaped tool of two boxes on it, a floor beyond the
table's edge, depth noise and invalid pixels) has a known plane and known tool pixels, so the
plane fit and the segmentation are checked against the truth; the point cloud readers are checked
on files written as other programs write them; the CLI runs on one of the real Kinect captures.
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from conftest import one_error_line
from keto import perception as P
from keto.cli import main
from keto.predict import Options, predict

# the authors' real captures are not part of the repository: KETO_REAL_CAPTURES names their folder,
# else a shared/real-captures folder beside the checkout is used when there is one
REAL = Path(os.environ.get("KETO_REAL_CAPTURES") or Path(__file__).resolve().parents[2] / "shared" / "real-captures")
needs_real = pytest.mark.skipif(not (REAL / "keto_hammer_1_depth.npy").is_file(),
                                reason="the real captures are not available here")
K = P.Intrinsics(300.0, 300.0, 160.0, 120.0)
SHAPE = (240, 320)


# ------------------------------------------------------------------------------ synthetic capture

def _rotation(axis, angle: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * angle).as_matrix()


def synthetic_capture(seed: int = 0, noise: float = 0.0015, tilt_deg: float = 4.0, clutter: bool = False):
    """Depth (H, W) of a T tool on a tilted table seen from above, and the truth (fresh copies)."""
    depth, truth = _synthetic_capture(seed, noise, tilt_deg, clutter)
    return depth.copy(), dict(truth)


@functools.cache
def _synthetic_capture(seed: int, noise: float, tilt_deg: float, clutter: bool):
    """Depth (H, W) of a T tool on a tilted table seen from above, and the truth.

    Table frame: origin on the table 0.8 m in front of the camera, z to the camera, rows of
    ``axes`` are its x, y, z in camera coordinates. Boxes: (centre xy, yaw, size xyz) on z = 0.
    ``clutter`` adds, like the real captures' far end, a field of short posts (label 3) with the
    table showing between them, more of them than tool, running out of the view at the top.
    """
    rng = np.random.default_rng(seed)
    up = _rotation([1.0, 0.6, 0.0], np.deg2rad(tilt_deg)) @ np.array([0.0, 0.0, -1.0])
    x = np.array([0.0, -1.0, 0.0]) - (np.array([0.0, -1.0, 0.0]) @ up) * up
    x /= np.linalg.norm(x)
    axes = np.stack([x, np.cross(up, x), up])
    origin = np.array([0.0, 0.0, 0.8])
    yaw = np.deg2rad(30)
    direction = np.array([np.cos(yaw), np.sin(yaw)])
    boxes = [(np.array([-0.06, -0.02]), yaw, np.array([0.22, 0.03, 0.025])),
             (np.array([-0.06, -0.02]) + 0.12 * direction, yaw, np.array([0.04, 0.12, 0.03]))]
    rows, cols = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    rays = np.stack([(cols - K.cx) / K.fx, (rows - K.cy) / K.fy, np.ones(SHAPE)], axis=-1).reshape(-1, 3)
    o_t = axes @ (np.zeros(3) - origin)  # camera centre in the table frame
    d_t = rays @ axes.T
    t_table = -o_t[2] / d_t[:, 2]
    hit_xy = o_t[:2] + t_table[:, None] * d_t[:, :2]
    far_edge = 0.45 if clutter else 0.30  # the image's top edge is at table x = 0.32
    on_table = (hit_xy[:, 0] > -0.30) & (hit_xy[:, 0] < far_edge) & (np.abs(hit_xy[:, 1]) < 0.25)
    t = np.where(on_table, t_table, (-o_t[2] - 0.7) / d_t[:, 2])  # beyond the table: a floor 0.7 m down
    label = np.where(on_table, 0, 1)  # 0 table, 1 floor, 2 tool
    others = [(np.array([px, py]), 0.0, np.array([0.02, 0.02, 0.015]))
              for px in np.arange(0.20, 0.36, 0.03) for py in np.arange(-0.24, 0.25, 0.03)] if clutter else []
    for number, (centre, angle, size) in enumerate(boxes + others):
        rot = np.array([[np.cos(angle), np.sin(angle)], [-np.sin(angle), np.cos(angle)]])  # table -> box
        o_b = np.append(rot @ (o_t[:2] - centre), o_t[2] - size[2] / 2)
        d_b = np.column_stack([d_t[:, :2] @ rot.T, d_t[:, 2]])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-size / 2 - o_b) / d_b, (size / 2 - o_b) / d_b
        near, far = np.minimum(t1, t2).max(axis=1), np.maximum(t1, t2).min(axis=1)
        hit = (near <= far) & (near > 0) & (near < t)
        t, label = np.where(hit, near, t), np.where(hit, 2 if number < len(boxes) else 3, label)
    depth = (t * rays[:, 2]).reshape(SHAPE)
    label = label.reshape(SHAPE)
    depth = depth + rng.normal(0, noise, SHAPE)
    flat = depth.reshape(-1)
    invalid = rng.random(flat.size)
    flat[invalid < 0.02] = np.nan  # sensor dropouts
    flat[(invalid >= 0.02) & (invalid < 0.03)] = 0.0  # "no reading" as many sensors store it
    flat[(invalid >= 0.03) & (invalid < 0.035)] = np.inf
    depth[:4] = 25.0  # out of range along the top rows
    truth = {"up": up, "axes": axes, "origin": origin, "boxes": boxes, "label": label,
             "valid": np.isfinite(depth) & (depth > 0) & (depth < 8)}
    return depth, truth


def distance_to_tool(points_cam: np.ndarray, truth) -> np.ndarray:
    """Distance (m) of camera-frame points to the nearest box of the synthetic tool."""
    q = (points_cam - truth["origin"]) @ truth["axes"].T
    best = np.full(len(q), np.inf)
    for centre, angle, size in truth["boxes"]:
        rot = np.array([[np.cos(angle), np.sin(angle)], [-np.sin(angle), np.cos(angle)]])
        local = np.column_stack([(q[:, :2] - centre) @ rot.T, q[:, 2] - size[2] / 2])
        outside = np.maximum(np.abs(local) - size / 2, 0.0)
        best = np.minimum(best, np.linalg.norm(outside, axis=1))
    return best


@pytest.fixture(scope="module")
def capture():
    return synthetic_capture()


def test_plane_and_tool_are_recovered_from_a_synthetic_depth_image(capture):
    depth, truth = capture
    depth_m = P.depth_from_array(depth, Path("synthetic.npy"), 1.0)
    assert np.isnan(depth_m[~truth["valid"]]).all()  # NaN, 0, inf, 25 m: ignored, not errors
    points, pixels = P.backproject(depth_m, K)
    seg = P.segment_tool(points, np.random.default_rng(0), viewpoint=np.zeros(3), forward=np.array([0.0, -1, 0]))

    angle = np.degrees(np.arccos(np.clip(seg.plane.normal @ truth["up"], -1, 1)))
    assert angle < 1.0, f"plane normal {angle:.2f} deg off"
    assert abs(seg.plane.offset - truth["up"] @ -truth["origin"]) < 0.003  # camera height above the table
    assert seg.plane.rms < 0.0025  # the noise is 1.5 mm

    label = truth["label"][pixels[:, 0], pixels[:, 1]]
    tool = seg.tool
    assert np.mean(label[tool] == 2) > 0.98  # no table, no floor
    assert np.mean(distance_to_tool(points[tool], truth) < 0.006) > 0.98
    assert tool[label == 2].mean() > 0.9  # and the whole tool (edges with noise aside)

    # the table frame: table at z = 0, tool on top, about as tall as the boxes
    table = P.apply(seg.table_from_input, points[seg.plane.inliers])
    assert np.abs(table[:, 2]).max() < 0.005
    tool_table = seg.tool_points(points)
    assert 0.02 < np.percentile(tool_table[:, 2], 95) < 0.035
    assert np.allclose(tool_table[:, :2].mean(axis=0), P.SPAWN_CENTRE, atol=1e-9)
    length, width = P.tool_extent(tool_table)
    assert length == pytest.approx(0.22 + 0.02, abs=0.015) and width == pytest.approx(0.12, abs=0.015)


def test_clutter_running_out_of_view_is_not_taken_for_the_tool(tmp_path):
    depth, truth = synthetic_capture(clutter=True)
    label = truth["label"]
    assert (label == 3).sum() > 2 * (label == 2).sum()  # more clutter than tool in view
    np.save(tmp_path / "clutter.npy", depth)
    prediction = predict(tmp_path / "clutter.npy", Options(task="hammer", intrinsics=K, candidates=16))
    rows, cols = np.nonzero(prediction.tool_px)
    assert np.mean(label[rows, cols] == 2) > 0.98
    # the posts show the table between them, so without the image border they would pass for the tool
    points, pixels = P.backproject(P.depth_from_array(depth, Path("c.npy"), 1.0), K)
    blind = P.segment_tool(points, np.random.default_rng(0), viewpoint=np.zeros(3))
    assert np.mean(label[pixels[blind.tool, 0], pixels[blind.tool, 1]] == 3) > 0.9


def test_spawn_centre_matches_the_simulator():
    from keto.env import SPAWN_CENTRE

    assert np.allclose(P.SPAWN_CENTRE, SPAWN_CENTRE)


def test_ransac_is_seeded_and_refuses_a_cloud_without_a_plane():
    rng = np.random.default_rng(3)
    plane_points = np.column_stack([rng.uniform(-1, 1, (2000, 2)), rng.normal(0, 0.001, 2000)])
    a = P.ransac_plane(plane_points, np.random.default_rng(7))
    b = P.ransac_plane(plane_points, np.random.default_rng(7))
    assert np.array_equal(a.normal, b.normal) and a.offset == b.offset
    assert abs(abs(a.normal[2]) - 1) < 1e-4
    with pytest.raises(P.KetoError, match="no table plane"):
        P.ransac_plane(rng.uniform(-1, 1, (3000, 3)), np.random.default_rng(0))


# --------------------------------------------------------------------------------- file readers

POINTS = np.array([[0.125, -0.5, 0.75], [1.0, 2.0, 3.0], [-0.0625, 0.25, 1e-3], [4.5, -6.25, 0.0]])


def test_ascii_ply_with_extra_properties_and_faces(tmp_path):
    rows = "".join(f"{x} {y} {z} 0 0 1 255 0 0\n" for x, y, z in POINTS)
    text = ("ply\nformat ascii 1.0\ncomment written by hand\nelement vertex 4\nproperty float x\nproperty float y\n"
            "property float z\nproperty float nx\nproperty float ny\nproperty float nz\nproperty uchar red\n"
            "property uchar green\nproperty uchar blue\nelement face 1\nproperty list uchar int vertex_indices\n"
            f"end_header\n{rows}3 0 1 2\n")
    (tmp_path / "a.ply").write_text(text)
    assert np.array_equal(P.read_point_cloud(tmp_path / "a.ply"), POINTS)


@pytest.mark.parametrize("order", ["<", ">"])
def test_binary_ply_doubles_with_colours(tmp_path, order):
    dtype = np.dtype([("x", order + "f8"), ("y", order + "f8"), ("z", order + "f8"), ("red", "u1"),
                      ("green", "u1"), ("blue", "u1")])
    table = np.zeros(len(POINTS), dtype=dtype)
    table["x"], table["y"], table["z"] = POINTS.T
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    header = (f"ply\nformat {fmt} 1.0\nelement vertex {len(POINTS)}\nproperty double x\nproperty double y\n"
              "property double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    (tmp_path / "b.ply").write_bytes(header.encode() + table.tobytes())
    assert np.array_equal(P.read_point_cloud(tmp_path / "b.ply"), POINTS)


def test_pcd_ascii_and_binary_as_pcl_writes_them(tmp_path):
    head = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F U\n"
            "COUNT 1 1 1 1\nWIDTH 4\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 4\n")
    rows = "".join(f"{x} {y} {z} 4294901760\n" for x, y, z in POINTS)
    (tmp_path / "a.pcd").write_text(head + "DATA ascii\n" + rows)
    assert np.array_equal(P.read_point_cloud(tmp_path / "a.pcd"), POINTS)

    # an organised 2 x 3 cloud with holes (NaN), x y z intensity, binary
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    table = np.zeros(6, dtype=dtype)
    table["x"][:4], table["y"][:4], table["z"][:4] = POINTS.T
    table["x"][4:] = table["y"][4:] = table["z"][4:] = np.nan
    head = ("VERSION .7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 3\nHEIGHT 2\n"
            "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 6\nDATA binary\n")
    (tmp_path / "b.pcd").write_bytes(head.encode() + table.tobytes())
    assert np.array_equal(P.read_point_cloud(tmp_path / "b.pcd"), POINTS.astype(np.float32).astype(np.float64))


@pytest.mark.parametrize("writer, suffix", [(P.write_ply, ".ply"), (P.write_pcd, ".pcd")])
@pytest.mark.parametrize("binary", [True, False])
def test_writers_round_trip(tmp_path, writer, suffix, binary):
    points = np.random.default_rng(0).normal(size=(50, 3))
    path = tmp_path / f"c{suffix}"
    writer(path, points, binary=binary)
    back = P.read_point_cloud(path)
    assert np.array_equal(back, points.astype(np.float32).astype(np.float64) if binary else points)


def test_npy_clouds_plain_and_structured(tmp_path):
    np.save(tmp_path / "a.npy", POINTS.astype(np.float32))
    assert np.array_equal(P.read_point_cloud(tmp_path / "a.npy"), POINTS.astype(np.float32))
    table = np.zeros(4, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("i", "f4")])
    table["x"], table["y"], table["z"] = POINTS.T
    np.save(tmp_path / "b.npy", table)
    assert np.array_equal(P.read_point_cloud(tmp_path / "b.npy"), POINTS)


def test_intrinsics_parse():
    assert P.Intrinsics.parse(" 372.66, 368.62,241.2 ,214.19") == P.KINECT_V2
    for bad in ("1,2,3", "a,b,c,d", "0,1,2,3", "1,2,3,nan", "1,2,3,4,5"):
        with pytest.raises(P.KetoError, match="--intrinsics"):
            P.Intrinsics.parse(bad)


# ---------------------------------------------------------------------------------------- predict

def _near_tool(keypoint_xy: np.ndarray, tool: np.ndarray, within: float = 0.02) -> bool:
    return float(np.min(np.linalg.norm(tool[:, :2] - keypoint_xy, axis=1))) < within


@needs_real
def test_cli_on_a_real_capture(tmp_path, capsys):
    out = tmp_path / "hammer"
    code = main(["predict", "--task", "reach", str(REAL / "keto_hammer_1_depth.npy"), "--depth-scale", "10",
                 "--rgb", str(REAL / "keto_hammer_1_rgb.npy"), "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert captured.err == "" and len(captured.out.splitlines()) == 1 and "reach:" in captured.out
    assert sorted(p.name for p in out.iterdir()) == ["keypoints.json", "overlay.png", "tool.ply"]
    rec = json.loads((out / "keypoints.json").read_text())
    assert rec["task"] == "reach" and rec["input_kind"] == "depth" and rec["checkpoint"].endswith("reach")
    assert 1000 < rec["points"]["tool"] < 5000 and rec["points"]["model_input"] == 1024
    points = rec["points"]  # the colour image adds the edges and dark parts the depth lost
    assert points["tool_from_colour"] > 0 and points["tool_from_depth"] + points["tool_from_colour"] == points["tool"]
    a, b, c, d = rec["plane"]["coefficients"]
    assert c < -0.99 and d == pytest.approx(0.81, abs=0.01)  # faces the camera; the table 0.81 m away
    assert rec["plane"]["rms_m"] < 0.003
    assert 0.25 < rec["tool"]["length_m"] < 0.40  # a claw hammer, not rescaled
    assert 0.0 <= rec["score"] <= 1.0

    transform = np.array(rec["table_from_input"])
    tool = P.read_point_cloud(out / "tool.ply")
    assert len(tool) == rec["points"]["tool"]
    for name in ("grasp", "function", "effect"):
        table_kp, input_kp = np.array(rec["keypoints"]["table"][name]), np.array(rec["keypoints"]["input"][name])
        assert np.allclose(P.apply(transform, input_kp), table_kp, atol=1e-6)
        u, v = rec["keypoints"]["pixels"][name]
        assert 0 <= u < 512 and 0 <= v < 424
        assert np.allclose(P.project(input_kp, P.KINECT_V2)[0], [u, v])
    for name in ("grasp", "function"):  # on the tool, not on the table beside it
        assert _near_tool(np.array(rec["keypoints"]["table"][name][:2]), tool)
    g_u, g_v = rec["keypoints"]["pixels"]["grasp"]
    assert 150 < g_u < 330 and 160 < g_v < 240  # where the hammer lies in the image
    with Image.open(out / "overlay.png") as image:
        assert image.size[0] > 300 and image.size[1] > 300


def test_cli_on_a_16_bit_png_without_rgb(tmp_path, capture, capsys):
    depth, truth = capture
    millimetres = np.nan_to_num(depth * 1000, nan=0, posinf=0)
    millimetres[millimetres > 65535] = 0
    Image.fromarray(millimetres.round().astype(np.uint16)).save(tmp_path / "depth.png")
    out = tmp_path / "out"
    code = main(["predict", "--task", "push", str(tmp_path / "depth.png"), "--intrinsics", "300,300,160,120",
                 "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    rec = json.loads((out / "keypoints.json").read_text())
    assert rec["image"]["depth_scale"] == 0.001 and rec["image"]["rgb"] is None
    assert rec["points"]["tool_from_colour"] == 0
    points = np.array([rec["keypoints"]["input"][n] for n in ("grasp", "function")])
    assert np.all(distance_to_tool(points, truth) < 0.02)
    with Image.open(out / "overlay.png") as image:  # a colourised depth image
        assert image.size[0] > 300


def test_point_cloud_keypoints_move_with_the_cloud(tmp_path, capture):
    """The model sees the cloud in its own canonical frame: a cloud given in another frame gets
    the same keypoints, moved by the same transform (same seed, same draws)."""
    depth, _ = capture
    points, _ = P.backproject(P.depth_from_array(depth, Path("s.npy"), 1.0), K)
    turn, shift = _rotation([0.3, -1.0, 0.5], 2.0), np.array([1.5, -0.4, 0.7])
    np.save(tmp_path / "camera.npy", points)
    P.write_ply(tmp_path / "world.ply", points @ turn.T + shift, binary=False)
    options = Options(task="hammer", candidates=64)
    a, b = predict(tmp_path / "camera.npy", options), predict(tmp_path / "world.ply", options)
    kp_a = np.array([a.record["keypoints"]["input"][n] for n in ("grasp", "function", "effect")])
    kp_b = np.array([b.record["keypoints"]["input"][n] for n in ("grasp", "function", "effect")])
    assert np.allclose(kp_a @ turn.T + shift, kp_b, atol=1e-4)
    # the table frame is fixed up to a turn about the vertical (its x axis follows the input's)
    assert np.allclose(a.keypoints_table[:, 2], b.keypoints_table[:, 2], atol=1e-6)
    assert np.allclose(np.linalg.norm(a.keypoints_table[:, None] - a.keypoints_table[None], axis=-1),
                       np.linalg.norm(b.keypoints_table[:, None] - b.keypoints_table[None], axis=-1), atol=1e-4)
    assert a.record["points"]["tool"] == b.record["points"]["tool"]
    assert "pixels" not in a.record["keypoints"]


def test_tool_only_cloud_skips_the_plane(tmp_path, capsys):
    rng = np.random.default_rng(0)
    handle = np.column_stack([rng.uniform(0.35, 0.57, 800), rng.uniform(-0.235, -0.205, 800), np.full(800, 0.025)])
    head = np.column_stack([rng.uniform(0.55, 0.59, 300), rng.uniform(-0.28, -0.16, 300), np.full(300, 0.03)])
    np.save(tmp_path / "tool.npy", np.concatenate([handle, head]))
    assert main(["predict", "--task", "hammer", "--tool-only", str(tmp_path / "tool.npy"), "--out",
                 str(tmp_path / "o")]) == 0, capsys.readouterr().err
    rec = json.loads((tmp_path / "o" / "keypoints.json").read_text())
    assert rec["plane"] is None and np.allclose(rec["table_from_input"], np.eye(4))
    assert rec["keypoints"]["table"] == rec["keypoints"]["input"]


# ------------------------------------------------------------------------------------- bad input

def _write_bad(tmp_path: Path, kind: str) -> list[str]:
    """Arguments after ``predict --task hammer`` for one kind of bad input."""
    p = tmp_path / "in"
    p.mkdir(exist_ok=True)
    if kind == "unknown-extension":
        (p / "cloud.xyz").write_text("1 2 3\n")
        return [str(p / "cloud.xyz")]
    if kind == "missing":
        return [str(p / "nothing.npy")]
    if kind == "folder":
        return [str(p)]
    if kind == "garbage-npy":
        (p / "g.npy").write_bytes(b"\x93NUMPY garbage" * 10)
        return [str(p / "g.npy")]
    if kind == "empty-file":
        (p / "e.ply").write_bytes(b"")
        return [str(p / "e.ply")]
    if kind == "truncated-ply":
        (p / "t.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\n"
                                  b"property float y\nproperty float z\nend_header\n" + bytes(40))
        return [str(p / "t.ply")]
    if kind == "compressed-pcd":
        (p / "c.pcd").write_text("VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\n"
                                 "POINTS 1\nDATA binary_compressed\n")
        return [str(p / "c.pcd")]
    if kind == "empty-cloud":
        np.save(p / "e.npy", np.zeros((0, 3)))
        return [str(p / "e.npy")]
    if kind == "wrong-shape":
        np.save(p / "w.npy", np.zeros((5, 4)))
        return [str(p / "w.npy")]
    if kind == "wrong-dtype":
        np.save(p / "s.npy", np.full((50, 60), "deep"))
        return [str(p / "s.npy")]
    if kind == "all-nan-depth":
        np.save(p / "n.npy", np.full((48, 64), np.nan, dtype=np.float32))
        return [str(p / "n.npy")]
    if kind == "all-inf-cloud":
        np.save(p / "i.npy", np.full((100, 3), np.inf))
        return [str(p / "i.npy")]
    depth, _ = synthetic_capture(seed=1, noise=0.0)
    if kind == "no-tool":
        flat = np.where(np.isfinite(depth), 0.8, np.nan)  # just a table
        np.save(p / "flat.npy", flat)
        return [str(p / "flat.npy"), "--intrinsics", "300,300,160,120"]
    if kind == "no-plane":
        np.save(p / "blob.npy", np.random.default_rng(0).uniform(-1, 1, (5000, 3)))
        return [str(p / "blob.npy")]
    if kind == "millimetres":
        points, _ = P.backproject(P.depth_from_array(synthetic_capture(seed=1)[0], Path("s.npy"), 1.0), K)
        P.write_pcd(p / "mm.pcd", points * 1000)
        return [str(p / "mm.pcd")]
    if kind == "8-bit-png":
        Image.fromarray(np.full((40, 50), 80, dtype=np.uint8)).save(p / "d.png")
        return [str(p / "d.png")]
    np.save(p / "depth.npy", depth)
    if kind == "bad-intrinsics":
        return [str(p / "depth.npy"), "--intrinsics", "300,300,160"]
    if kind == "rgb-wrong-size":
        np.save(p / "rgb.npy", np.zeros((10, 10, 3), dtype=np.uint8))
        return [str(p / "depth.npy"), "--rgb", str(p / "rgb.npy")]
    if kind == "rgb-for-a-cloud":
        np.save(p / "c.npy", POINTS)
        np.save(p / "rgb.npy", np.zeros((10, 10, 3), dtype=np.uint8))
        return [str(p / "c.npy"), "--rgb", str(p / "rgb.npy")]
    if kind == "negative-depth-scale":
        return [str(p / "depth.npy"), "--depth-scale", "-1"]
    raise AssertionError(kind)


BAD = {"unknown-extension": "unknown input format", "missing": "does not exist", "folder": "is a folder",
       "garbage-npy": "not a readable .npy", "empty-file": "not a PLY file", "truncated-ply": "truncated",
       "compressed-pcd": "binary_compressed", "empty-cloud": "holds no points", "wrong-shape": "shape (5, 4)",
       "wrong-dtype": "real numbers", "all-nan-depth": "no valid depth pixel", "all-inf-cloud": "NaN or infinite",
       "no-tool": "no tool found", "no-plane": "no table plane", "millimetres": "expects metres",
       "8-bit-png": "16-bit",
       "bad-intrinsics": "--intrinsics", "rgb-wrong-size": "registered", "rgb-for-a-cloud": "--rgb applies",
       "negative-depth-scale": "--depth-scale"}


@pytest.mark.parametrize("kind", list(BAD))
def test_bad_input_is_one_error_line_and_leaves_the_output_alone(kind, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keypoints.json").write_text('{"earlier": "result"}\n')
    code = main(["predict", "--task", "hammer", *_write_bad(tmp_path, kind), "--out", str(out)])
    assert code == 2
    assert BAD[kind] in one_error_line(capsys)
    assert sorted(p.name for p in out.iterdir()) == ["keypoints.json"]
    assert (out / "keypoints.json").read_text() == '{"earlier": "result"}\n'


@pytest.mark.parametrize("args, problem", [
    (["--task", "nail"], "nail"),
    (["--task", "pull"], "no shipped keto model"),
    (["--task", "hammer", "--out", "{file}"], "not a folder"),
    (["--task", "hammer", "--min-height", "-1"], "--min-height"),
    (["--task", "hammer", "--seed", "x"], "--seed"),
    (["--task", "hammer", "--checkpoint", "{file}"], "not a folder"),
    (["--task", "hammer", "--checkpoint", "{push}"], "is for task 'push'"),
], ids=["task", "task-without-model", "out-is-a-file", "min-height", "seed", "checkpoint-not-a-folder",
        "checkpoint-of-another-task"])
def test_bad_options_are_one_error_line(args, problem, tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    np.save(tmp_path / "depth.npy", synthetic_capture(seed=2, noise=0.0)[0])
    from keto.checkpoints import default_checkpoint

    args = [a.format(file=tmp_path / "file", push=default_checkpoint("push")) for a in args]
    argv = ["predict", str(tmp_path / "depth.npy"), *args]
    if "--out" not in args:
        argv += ["--out", str(tmp_path / "o")]
    assert main(argv) == 2
    assert problem in one_error_line(capsys)
    assert not (tmp_path / "o").exists()

"""The 3D twin's site model (jaxrov.deploy.site) without a browser: the transform, the file
checks of each format, the limits, the mission field, the command lines' one error, and what
the server serves."""

import json
import math
import os
import struct
import urllib.error
import urllib.request

import numpy as np
import pytest

from jaxrov.deploy import mission as mission_mod
from jaxrov.deploy import site
from jaxrov.deploy.site import SiteError, SiteTransform, load_site, transform_from_dict
from jaxrov.deploy.twin import example_site
from jaxrov.deploy.twin.example_site import EXAMPLE_TRANSFORM, write_example


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    """The example site in all three formats, and its NED geometry."""
    out = tmp_path_factory.mktemp("site")
    paths = write_example(out, formats=("glb", "ply", "obj"))
    return paths, example_site.example_site().arrays()


# ---- the transform ------------------------------------------------------------------------
def test_transform_maps_axes_yaw_scale_and_offset_by_hand():
    enu = SiteTransform(axes="ENU")
    np.testing.assert_allclose(enu.apply([[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
                               [[0, 1, 0], [1, 0, 0], [0, 0, -1]], atol=1e-12)  # fmt: skip
    # glTF's y-up with x east: -z is north, y is up
    np.testing.assert_allclose(SiteTransform(axes="EUS").apply([[0, 0, -1], [0, 2, 0]]),
                               [[1, 0, 0], [0, 0, -2]], atol=1e-12)  # fmt: skip
    # yaw 90: the model's north points east (clockwise seen from above); then scale, offset
    t = SiteTransform(axes="NED", scale=0.01, yaw_deg=90.0, offset_ned=(5.0, -2.0, 1.0))
    np.testing.assert_allclose(t.apply([[100, 0, 0], [0, 100, 0], [0, 0, 100]]),
                               [[5, -1, 1], [4, -2, 1], [5, -2, 2]], atol=1e-12)  # fmt: skip
    # matrix() is apply() in homogeneous form, against a brute-force composition
    rng = np.random.default_rng(0)
    for axes in ("NED", "ENU", "EUS", "WSU", "UNW"):
        t = SiteTransform(
            axes, rng.uniform(0.1, 3), rng.uniform(-180, 180), tuple(rng.normal(size=3))
        )
        p = rng.normal(size=(20, 3))
        h = np.c_[p, np.ones(20)] @ t.matrix().T
        np.testing.assert_allclose(h[:, :3], t.apply(p), atol=1e-12)
        cols = np.array([site._AXES[c] for c in axes]).T
        y = math.radians(t.yaw_deg)
        rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
        ref = np.array([t.offset_ned + t.scale * rz @ cols @ q for q in p])
        np.testing.assert_allclose(t.apply(p), ref, atol=1e-12)
        assert abs(np.linalg.det(t.rotation()) - 1) < 1e-12  # a rotation: never a mirror


@pytest.mark.parametrize(
    "kw, words",
    [
        ({"axes": "NNE"}, "twice"),
        ({"axes": "XYZ"}, "3 letters"),
        ({"axes": "NWD"}, "left-handed"),
        ({"axes": "NE"}, "3 letters"),
        ({"scale": 0.0}, "scale"),
        ({"scale": float("nan")}, "scale"),
        ({"yaw_deg": float("inf")}, "yaw_deg"),
        ({"offset_ned": [1, 2]}, "offset_ned"),
        ({"offset_ned": [1, 2, None]}, "offset_ned"),
    ],
)
def test_bad_transforms_are_refused_naming_the_field(kw, words):
    with pytest.raises(SiteError, match=words):
        transform_from_dict(kw)


def test_transform_dict_and_flags_merge():
    with pytest.raises(SiteError, match=r"unknown field\(s\) \['yaw'\]"):
        transform_from_dict({"yaw": 3})
    base = transform_from_dict({"axes": "enu", "scale": 2, "comment": "a survey frame"})
    assert base.axes == "ENU" and base.scale == 2.0
    merged = site.merge_transform(base, yaw_deg=10.0, scale=None, offset_ned=[1, 2, 3])
    assert merged == SiteTransform("ENU", 2.0, 10.0, (1.0, 2.0, 3.0))
    assert site.merge_transform(None) == SiteTransform()  # the identity: NED, 1, 0, origin


def test_mission_site_transform_is_validated_and_logged():
    m = mission_mod.load_mission()  # the bundled example states its site model's frame
    assert m.site_transform == EXAMPLE_TRANSFORM.as_dict()
    assert m.to_dict()["site_transform"] == EXAMPLE_TRANSFORM.as_dict()  # in the start record
    d = json.loads(json.dumps(example_site_mission()))
    d["site_transform"] = {"axes": "NWD"}
    with pytest.raises(mission_mod.MissionError, match="site_transform.*left-handed"):
        mission_mod.mission_from_dict(d, "m.json")
    d.pop("site_transform")
    assert mission_mod.mission_from_dict(d, "m.json").site_transform is None  # optional


def example_site_mission():
    path = os.path.join(os.path.dirname(mission_mod.__file__), "missions", "example.json")
    with open(path) as f:
        return json.load(f)


# ---- the files ----------------------------------------------------------------------------
def test_example_site_in_every_format_counts_its_triangles_and_lands_on_the_mission(example):
    paths, (pos_ned, _, faces) = example
    for fmt, path in paths.items():
        s = load_site(path, EXAMPLE_TRANSFORM)
        assert (s.format, s.triangles, s.points) == (fmt, len(faces), False), fmt
        assert s.vertices == len(pos_ned)
        # the model frame is not NED, the transform brings it back onto the generator's NED
        np.testing.assert_allclose(s.bbox_ned(), [pos_ned.min(0), pos_ned.max(0)], atol=1e-3)
        lo, hi = s.bbox_ned()
        assert lo[0] < 0 and hi[0] > 25 and lo[1] < 0 and hi[1] > 20  # around the workspace
        assert s.files == {os.path.basename(path): os.path.abspath(path)}
    info = load_site(paths["glb"], EXAMPLE_TRANSFORM).info()
    assert info["url"] == "/site/example-site.glb" and len(info["matrix_ned"]) == 16
    json.dumps(info)  # what /api/site sends


def test_shipped_example_files_are_the_generators_output(tmp_path):
    fresh = write_example(tmp_path)
    for fmt, p in fresh.items():
        shipped = os.path.join(os.path.dirname(site.EXAMPLE_SITE), f"example-site.{fmt}")
        with open(p, "rb") as a, open(shipped, "rb") as b:
            assert a.read() == b.read(), f"regenerate: python -m {example_site.__name__} --out ..."
    assert site.resolve_site_path("example") == site.EXAMPLE_SITE


def test_sizes_follow_the_requested_triangles(tmp_path):
    cells = example_site.cells_for_triangles(200_000)
    n = len(example_site.example_site(cells).arrays()[2])
    assert abs(n - 200_000) < 2000, n


def _glb_parts(path):
    data = open(path, "rb").read()
    n = struct.unpack_from("<I", data, 12)[0]
    return json.loads(data[20 : 20 + n]), data[20 + n :]


def _glb_with(doc, rest) -> bytes:
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + rest
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def _bad(tmp_path, name, data, words):
    p = tmp_path / name
    p.write_bytes(data) if isinstance(data, bytes) else p.write_text(data)
    with pytest.raises(SiteError, match=words) as e:
        load_site(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)  # one line, naming the file


def test_corrupt_glb_files_are_refused(example, tmp_path):
    good = open(example[0]["glb"], "rb").read()
    doc, rest = _glb_parts(example[0]["glb"])
    _bad(tmp_path, "a.glb", b"PK\x03\x04" + good[4:], "not a GLB")
    _bad(tmp_path, "b.glb", good[: len(good) // 2], "truncated")
    _bad(tmp_path, "c.glb", good[:20] + b"\xff" * 40 + good[60:], "corrupt glb")
    d = json.loads(json.dumps(doc))
    d["accessors"][2]["count"] *= 2
    _bad(tmp_path, "d.glb", _glb_with(d, rest), r"accessors\[2\].*runs past")
    d = json.loads(json.dumps(doc))
    d["extensionsRequired"] = ["KHR_draco_mesh_compression"]
    _bad(tmp_path, "e.glb", _glb_with(d, rest), "decoder")
    d = json.loads(json.dumps(doc))
    d["meshes"][0]["primitives"][0]["attributes"]["POSITION"] = 9
    _bad(tmp_path, "f.glb", _glb_with(d, rest), "POSITION 9")
    d = json.loads(json.dumps(doc))
    d["asset"]["version"] = "1.0"
    _bad(tmp_path, "g.glb", _glb_with(d, rest), "glTF 2.0")


def test_gltf_with_external_buffers_serves_only_its_own_files(example, tmp_path):
    doc, rest = _glb_parts(example[0]["glb"])
    n = struct.unpack_from("<I", rest, 0)[0]
    (tmp_path / "bufs").mkdir()
    (tmp_path / "bufs" / "my site.bin").write_bytes(rest[8 : 8 + n])
    doc["buffers"][0]["uri"] = "bufs/my%20site.bin"  # as the page will ask for it: decoded
    (tmp_path / "s.gltf").write_text(json.dumps(doc))
    s = load_site(tmp_path / "s.gltf")
    assert s.format == "gltf" and s.triangles == len(example[1][2])
    assert set(s.files) == {"s.gltf", "bufs/my site.bin"}
    for uri, words in (
        ("../x.bin", "leaves"),
        ("http://cdn/x.bin", "offline"),
        ("no.bin", "not found"),
    ):
        doc["buffers"][0]["uri"] = uri
        _bad(tmp_path, "t.gltf", json.dumps(doc), words)


def test_corrupt_ply_and_obj_files_are_refused_and_a_point_cloud_is_taken(example, tmp_path):
    good = open(example[0]["ply"], "rb").read()
    _bad(tmp_path, "a.ply", b"plx" + good[3:], "not a PLY")
    _bad(tmp_path, "b.ply", good[:-100], "truncated")
    _bad(
        tmp_path,
        "c.ply",
        good.replace(b"format binary_little_endian", b"format binary_middle_endian"),
        "format",
    )
    head = "ply\nformat ascii 1.0\nelement vertex 3\n"
    head += "property float x\nproperty float y\nproperty float z\n"
    face = "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
    _bad(tmp_path, "d.ply", head + face + "0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", "indices")
    _bad(tmp_path, "e.ply", head + face + "0 0 0\n1 0 0\n", "truncated")
    (tmp_path / "cloud.ply").write_text(head + "end_header\n0 0 0\n1 0 0\n0 1 2\n")
    cloud = load_site(tmp_path / "cloud.ply")
    assert cloud.points and cloud.vertices == 3 and cloud.triangles == 0
    np.testing.assert_allclose(cloud.bbox_model, [[0, 0, 0], [1, 1, 2]])
    (tmp_path / "quad.ply").write_text(
        head.replace("vertex 3", "vertex 4") + face + "0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n"
    )
    assert load_site(tmp_path / "quad.ply").triangles == 2
    _bad(tmp_path, "a.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "face index 4")
    _bad(tmp_path, "b.obj", "v 0 0 0\nv 1 0 0\n", "no faces")
    _bad(tmp_path, "c.obj", "v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "non-finite")
    (tmp_path / "ok.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1/1 2/2 3/3 -1/4\n")
    assert load_site(tmp_path / "ok.obj").triangles == 2  # a quad, relative index


def test_missing_unknown_and_too_large_files_are_refused(example, tmp_path, monkeypatch):
    with pytest.raises(SiteError, match="not found"):
        load_site(tmp_path / "nope.glb")
    _bad(tmp_path, "site.stl", b"solid x\n", "unknown format '.stl'.*glb")
    _bad(tmp_path, "site", b"", "no extension")
    monkeypatch.setattr(site, "MAX_SITE_BYTES", 100_000)
    with pytest.raises(SiteError, match="MiB; at most"):
        load_site(example[0]["glb"])
    monkeypatch.setattr(site, "MAX_SITE_BYTES", 128 << 20)
    monkeypatch.setattr(site, "MAX_SITE_TRIANGLES", 1000)
    for path in example[0].values():
        with pytest.raises(SiteError, match="1000"):
            load_site(path)


# ---- the command lines: one error at start, nothing flown -----------------------------------
@pytest.fixture(scope="module")
def policy_file(tmp_path_factory):
    from jaxrov.imitation import save_constant_policy

    return str(save_constant_policy(tmp_path_factory.mktemp("p") / "policy.npz"))


def test_run_refuses_a_bad_site_before_the_mission(policy_file, tmp_path, capsys):
    from jaxrov.deploy import run

    bad = tmp_path / "site.glb"
    bad.write_bytes(b"garbage")
    base = ["--sim", "--policy", policy_file, "--log", str(tmp_path / "m.jsonl")]
    for extra, words in (
        (["--twin", "127.0.0.1:0", "--twin-site", str(bad)], "not a GLB"),
        (["--twin", "127.0.0.1:0", "--twin-site", str(tmp_path / "none.ply")], "not found"),
        (["--twin", "127.0.0.1:0", "--twin-site", "example", "--twin-site-axes", "NWD"], "left"),
        (["--twin-site", "example"], "needs --twin"),
        (["--twin", "127.0.0.1:0", "--twin-site-scale", "2"], "need --twin-site"),
    ):
        assert run.main(base + extra) == 3
        out, err = capsys.readouterr()
        assert err.count("\n") == 1 and err.startswith("error: ") and words in err, err
        assert "digital twin" not in out and "simulated ArduSub" not in out  # nothing started
    assert not (tmp_path / "m.jsonl").exists()


def test_replay_refuses_a_bad_site(tmp_path, capsys):
    from jaxrov.deploy.twin.__main__ import main

    log = tmp_path / "m.jsonl"
    log.write_text(json.dumps({"kind": "start", "t": 0, "mission": {}}) + "\n")
    bad = tmp_path / "s.ply"
    bad.write_text("ply\nformat ascii 1.0\nend_header\n")
    assert main(["replay", str(log), "--port", "0", "--twin-site", str(bad)]) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "site model" in err and "no 'vertex'" in err


def test_server_serves_the_site_and_nothing_else(example, tmp_path):
    from jaxrov.deploy.twin.server import TwinServer

    s = load_site(example[0]["glb"], EXAMPLE_TRANSFORM)
    (tmp_path / "secret.txt").write_text("no")
    with TwinServer(port=0, site=s) as server:
        base = f"http://127.0.0.1:{server.port}"
        info = json.load(urllib.request.urlopen(base + "/api/site"))["site"]
        assert info["triangles"] == s.triangles and info["transform"]["axes"] == "EUS"
        body = urllib.request.urlopen(base + info["url"]).read()
        assert body == open(example[0]["glb"], "rb").read()
        for name in ("example-site.ply", "../secret.txt", "%2e%2e/secret.txt"):
            with pytest.raises(urllib.error.HTTPError) as e:
                urllib.request.urlopen(base + "/site/" + name)
            assert e.value.code == 404
    with TwinServer(port=0) as server:
        assert json.load(urllib.request.urlopen(f"http://127.0.0.1:{server.port}/api/site")) == {
            "site": None
        }


# ---- sonar fields in the model ------------------------------------------------------------
def test_model_keeps_the_latest_sonar_scan_and_built_map():
    from jaxrov.deploy.twin.model import MAX_SONAR_POINTS, TwinModel

    m = TwinModel()
    m.feed({"kind": "start", "t": 0.0, "mission": {}})
    assert m.state()["sonar"] is None
    m.feed({"kind": "sonar", "t": 1.0, "sonar_returns_ned": [[1, 2, 3], [1, "x", 3], [4, 5, 6]]})
    assert m.state()["sonar"]["returns_ned"] == [[1, 2, 3], [4, 5, 6]]  # the bad row dropped
    many = [[i, 0, 1] for i in range(MAX_SONAR_POINTS + 10)]
    m.feed({"kind": "decision", "t": 2.0, "sonar_returns_ned": many,
            "map_obstacles_ned": [[3, 4]], "map_obstacle_radii_m": [0.7]})  # fmt: skip
    s = m.state()["sonar"]
    assert len(s["returns_ned"]) == MAX_SONAR_POINTS and s["returns_ned"][-1][0] == len(many) - 1
    assert s["map_obstacles_ned"] == [[3.0, 4.0]] and s["map_obstacle_radii_m"] == [0.7]

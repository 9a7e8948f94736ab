"""Scene files: the shipped scene loads; bad fields are named in the error."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from realissim.twind.scene import SceneError, load_scene, parse_scene, shipped_scenes


def _pusht() -> dict:
    return yaml.safe_load(load_scene("pusht").source)


def test_shipped_scene_by_name():
    assert "pusht.yaml" in shipped_scenes()
    s = load_scene("pusht.yaml")
    assert s.name == "pusht" and s.physics.rate == 60 and s.physics.substeps == 8
    b = s.body("tblock")
    # the T: 8x2 spheres in the bar, 2x6 in the stem, all resting on the table
    assert len(b.spheres) == 28 and np.allclose(b.spheres[:, 2], b.radius)
    assert b.spheres[:, 0].min() == pytest.approx(-0.1 + b.radius)
    assert b.spheres[:, 1].min() == pytest.approx(-0.15 + b.radius)
    assert [c.name for c in s.cameras if c.real] == ["front", "left", "right"]
    assert s.camera("wrist").attach == "panda_hand"


@pytest.mark.parametrize("path, value, message", [
    (("bodies", 0, "mass"), -1.0, "bodies[0].mass: must be > 0"),
    (("robot", "q_init"), [0, 0, 0, 0, 0, 0, 0], "robot.q_init: joint 4"),
    (("robot", "kp"), [1, 2, 3], "robot.kp: must be a list of 7"),
    (("physics", "substeps"), 0, "physics.substeps: must be >= 1"),
    (("cameras", 0, "fovy_deg"), "wide", "cameras[0].fovy_deg: must be a finite number"),
    (("bodies", 0, "colour"), [1, 0, 0], "bodies[0].colour: unknown field"),
    (("physics", "cone"), "round", "physics.cone: must be one of"),
    (("correction", "masks"), {"top": {"ignore": []}},
     "correction.masks.top: 'top' is not a real camera"),
    (("correction", "masks"), {"front": {"ignore": [[0.5, 0.0, 0.4, 1.0]]}},
     "correction.masks.front.ignore[0]: need [u0, v0, u1, v1]"),
    (("correction", "masks"), {"front": {"image": "no/such.png"}},
     "correction.masks.front.image: no such file"),
    (("correction", "masks"), {"front": {"ignroe": []}},
     "correction.masks.front.ignroe: unknown field"),
])
def test_bad_field_is_named(path, value, message):
    d = _pusht()
    node = d
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    with pytest.raises(SceneError) as e:
        parse_scene(yaml.safe_dump(d))
    assert message in str(e.value)


def test_spheres_from_file(tmp_path):
    np.savez(tmp_path / "blob.npz", centers=np.array([[0, 0, 0.01], [0.02, 0, 0.01]]))
    d = _pusht()
    body = d["bodies"][0]
    del body["shape"]
    body["spheres_file"] = "blob.npz"
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(d))
    s = load_scene(tmp_path / "s.yaml")
    assert s.bodies[0].spheres.shape == (2, 3)


def test_unknown_scene_lists_shipped():
    with pytest.raises(SceneError, match="shipped: .*pusht.yaml"):
        load_scene("nosuch.yaml")


def test_masks_and_resized_cameras(tmp_path):
    from realissim.twind.scene import with_real_cameras

    d = _pusht()
    (tmp_path / "m.png").write_bytes(b"")  # existence is checked when parsing
    d["correction"]["masks"] = {"front": {"ignore": [[0.0, 0.0, 1.0, 0.25]], "image": "m.png"}}
    s = parse_scene(yaml.safe_dump(d), str(tmp_path / "s.yaml"), tmp_path)
    m = s.correction.masks["front"]
    assert m.ignore == [(0.0, 0.0, 1.0, 0.25)] and m.image == str(tmp_path / "m.png")
    # a resized real camera is the same lens: K scales about the pixel-centre convention
    full = load_scene("pusht").camera("front")
    small = parse_scene(with_real_cameras(load_scene("pusht").source, 192, 108)).camera("front")
    s_ = 192 / full.width
    assert small.K[0, 0] == pytest.approx(full.K[0, 0] * s_)
    assert small.K[0, 2] == pytest.approx((full.K[0, 2] + 0.5) * s_ - 0.5)
    assert small.K[1, 2] == pytest.approx((full.K[1, 2] + 0.5) * s_ - 0.5)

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
    # the shipped block collides as its shape's boxes: without a shape that is refused
    with pytest.raises(SceneError, match=r"bodies\[0\]\.collision: 'shape' needs"):
        load_scene(tmp_path / "s.yaml")
    del body["collision"]
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(d))
    s = load_scene(tmp_path / "s.yaml")
    assert s.bodies[0].spheres.shape == (2, 3) and s.bodies[0].collision == "spheres"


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


def _real_cell_scene() -> dict:
    d = _pusht()
    d["ground"].update({"center": [0.40, 0.0], "size": [0.65, 0.65], "color": [0.2, 0.3, 0.6]})
    d["robot"]["tool"]["color"] = [0.1, 0.8, 0.1]
    d["robot"]["link_colors"] = {"panda_link3": [0.9, 0.1, 0.1]}
    return d


def test_scene_describes_a_real_cell_and_renders_it():
    import mujoco

    from realissim.twind.physics.mujoco_backend import MujocoPhysics
    from realissim.twind.render.gaussians import build_scene_gaussians, world_gaussians
    from realissim.twind.render.rasterizer import rasterize

    s = parse_scene(yaml.safe_dump(_real_cell_scene()))
    assert s.robot.tool.color == pytest.approx([0.1, 0.8, 0.1])
    assert s.ground.center == pytest.approx([0.4, 0.0])
    phys = MujocoPhysics(s)
    m = phys.model

    gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ground")
    assert m.geom_pos[gid][:2] == pytest.approx([0.4, 0.0])
    assert m.geom_size[gid][:2] == pytest.approx([0.65, 0.65])
    tool = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "pusher")
    assert m.geom_rgba[tool][:3] == pytest.approx([0.1, 0.8, 0.1])
    g = build_scene_gaussians(s, m, phys.idx)
    assert np.allclose(g.color[g.parts["pusher"]], [0.1, 0.8, 0.1])
    assert np.allclose(g.color[g.parts["panda_link3"]], [0.9, 0.1, 0.1])
    assert not np.allclose(g.color[g.parts["panda_link2"]], [0.9, 0.1, 0.1])
    t = g.mean[g.parts["table"]]
    assert t[:, 0].min() > -0.25 - 0.03 and t[:, 0].max() < 1.05 + 0.03
    assert t[:, 0].min() < -0.2 and t[:, 1].max() > 0.6
    # a render: the table ends where the scene says; the tool is drawn in its colour
    pos, quat = phys.link_poses()
    means, quats = world_gaussians(g, pos[0], quat[0])
    cam = s.camera("front")
    V = np.linalg.inv(cam.T)
    rgb, _, _ = rasterize(means, quats, g.scale, g.opacity, g.color, V[None], cam.K[None],
                          cam.width, cam.height, background=[1.0, 1.0, 1.0], device="cpu")

    def pixel(p):
        pc = V @ np.append(p, 1.0)
        u, v = (cam.K @ pc[:3])[:2] / pc[2]
        assert 0 <= u < cam.width and 0 <= v < cam.height
        return rgb[0][int(round(v)), int(round(u))]

    assert pixel([0.55, 0.5, 0.0]) == pytest.approx([0.2, 0.3, 0.6], abs=0.06)  # on the table
    assert pixel([0.55, 0.72, 0.0]) == pytest.approx([1.0, 1.0, 1.0], abs=0.02)  # past its edge
    d = phys.datas[0]  # at the scene's q_init
    tb = m.geom_bodyid[tool]
    tip = d.xpos[tb] + d.xmat[tb].reshape(3, 3) @ [0, 0, s.robot.tool.tip_offset - 0.01]
    assert pixel(tip) == pytest.approx([0.1, 0.8, 0.1], abs=0.1)


def test_per_sphere_radii_com_and_tblock_height():
    d = _pusht()
    b = d["bodies"][0]
    b["shape"]["height"] = 0.04
    b["sphere_radius"] = 0.01
    s = parse_scene(yaml.safe_dump(d))
    sp = s.bodies[0].spheres
    assert sp[:, 2].min() == pytest.approx(0.01) and sp[:, 2].max() == pytest.approx(0.03)
    assert s.bodies[0].shape["height"] == 0.04
    b["shape"]["height"] = 0.015  # below the spheres' diameter
    with pytest.raises(SceneError, match="shape.height"):
        parse_scene(yaml.safe_dump(d))
    del b["shape"]
    del b["sphere_radius"]
    del b["collision"]  # explicit spheres collide as themselves
    b["spheres"] = [[0, 0, 0.01, 0.01], [0.03, 0, 0.005, 0.005]]
    b["com"] = [0.001, 0.0, 0.008]
    s = parse_scene(yaml.safe_dump(d))
    assert s.bodies[0].radii == pytest.approx([0.01, 0.005]) and s.bodies[0].radius == 0.01
    assert s.bodies[0].com == pytest.approx([0.001, 0.0, 0.008])
    b["sphere_radius"] = 0.01
    with pytest.raises(SceneError, match="not both"):
        parse_scene(yaml.safe_dump(d))
    del b["sphere_radius"]
    b["spheres"][1][3] = -1
    with pytest.raises(SceneError, match="radii must be > 0"):
        parse_scene(yaml.safe_dump(d))
    d2 = _real_cell_scene()
    d2["robot"]["link_colors"] = {"panda_lnk3": [1, 0, 0]}
    with pytest.raises(SceneError, match="robot.link_colors.panda_lnk3: unknown robot link"):
        parse_scene(yaml.safe_dump(d2))


def test_resizing_the_real_cameras_keeps_the_scene_identity():
    # policies, demos and saved states of a scene file stay valid on a twin whose real
    # cameras deliver smaller images (twind serve --real-camera-size, the demo's lab)
    from realissim.twind.scene import with_real_camera_size

    scene = load_scene("pusht")
    small = with_real_camera_size(scene, 96, 54)
    assert small.hash == scene.hash and small.source != scene.source
    assert {(c.width, c.height) for c in small.cameras if c.real} == {(96, 54)}
    assert with_real_camera_size(small, 192, 108).hash == scene.hash  # twice: still the file's
    other = parse_scene(scene.source.replace("rate: 60", "rate: 61", 1))
    assert other.hash != scene.hash  # anything else in the file still changes it
    with pytest.raises(SceneError, match="real camera size must lie in 8..4096"):
        with_real_camera_size(scene, 4, 54)

"""Gaussians attached to the PushT bodies: rigid posing, geometry, and renders of the scene."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest
import warp as wp

from realissim.policy.kinematics import PandaKinematics
from realissim.twind.physics.model import panda_urdf
from realissim.twind.physics.mujoco_backend import MujocoPhysics
from realissim.twind.render.gaussians import (
    GaussianDensity,
    GaussianPoser,
    build_scene_gaussians,
    quat_rotate,
    read_stl,
    world_gaussians,
)
from realissim.twind.render.rasterizer import rasterize
from realissim.twind.scene import load_scene, quat_from_yaw

wp.config.quiet = True
OUT = Path(__file__).resolve().parents[1] / "bench" / "out"


@pytest.fixture(scope="module")
def cell():
    scene = load_scene("pusht")
    phys = MujocoPhysics(scene)
    g = build_scene_gaussians(scene, phys.model, phys.idx)
    return scene, phys, g


def random_quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_parts_cover_the_cell(cell):
    scene, phys, g = cell
    assert 5000 <= len(g) <= 20000
    names = {"table", "pusher", "tblock", "panda_hand"} | {f"panda_link{i}" for i in range(8)}
    assert names <= set(g.parts)
    assert sum(s.stop - s.start for s in g.parts.values()) == len(g)
    for name, s in g.parts.items():
        assert s.stop > s.start, name
        assert len(np.unique(g.body[s])) == 1, name
    assert (g.body[g.parts["table"]] == 0).all()
    assert (g.body[g.parts["tblock"]] == phys.idx.body_ids[0]).all()
    np.testing.assert_allclose(np.linalg.norm(g.quat, axis=1), 1.0, atol=1e-9)
    assert (g.scale > 0).all() and ((g.opacity > 0) & (g.opacity <= 1)).all()
    assert ((g.color >= 0) & (g.color <= 1)).all()
    # the block's top face is its colour; walls are shaded darker
    blk = g.parts["tblock"]
    np.testing.assert_allclose(g.color[blk].max(axis=0), scene.bodies[0].color)
    # a denser setting gives more Gaussians
    dense = build_scene_gaussians(scene, phys.model, phys.idx,
                                  GaussianDensity(body_spacing=0.004))
    assert dense.parts["tblock"].stop - dense.parts["tblock"].start > 1.5 * (blk.stop - blk.start)
    with pytest.raises(ValueError, match="body_spacing"):
        build_scene_gaussians(scene, phys.model, phys.idx, GaussianDensity(body_spacing=0.0))


def test_tblock_gaussians_fill_its_footprint(cell):
    scene, _, g = cell
    b = scene.bodies[0]
    (bw, bh), (sw, sh) = b.shape["bar"], b.shape["stem"]
    m = g.mean[g.parts["tblock"]]
    height = 2 * b.radius
    in_bar = (np.abs(m[:, 0]) <= bw / 2 + 1e-9) & (m[:, 1] >= -1e-9) & (m[:, 1] <= bh + 1e-9)
    in_stem = (np.abs(m[:, 0]) <= sw / 2 + 1e-9) & (m[:, 1] <= 1e-9) & (m[:, 1] >= -sh - 1e-9)
    assert (in_bar | in_stem).all()  # nothing outside the T
    assert ((m[:, 2] > 0) & (m[:, 2] <= height + 1e-9)).all()
    top = np.isclose(m[:, 2], height)
    # the top layer reaches every part of the T: bar tips, stem end
    for corner in ([-bw / 2, bh], [bw / 2, bh], [0.0, -sh]):
        assert np.linalg.norm(m[top, :2] - corner, axis=1).min() < 0.01
    # walls: no Gaussian on the inner seam between bar and stem
    walls = m[~top]
    seam = (np.abs(walls[:, 0]) < sw / 2 - 0.003) & (np.abs(walls[:, 1]) < 1e-6)
    assert not seam.any()


def test_gaussians_move_rigidly_with_their_bodies(cell):
    _, phys, g = cell
    rng = np.random.default_rng(0)
    nb = phys.model.nbody
    pos = rng.uniform(-1, 1, (nb, 3))
    quat = random_quats(rng, nb)
    pos[0], quat[0] = 0.0, [1.0, 0, 0, 0]  # the world body does not move
    means, quats = world_gaussians(g, pos, quat)
    np.testing.assert_allclose(means[g.static], g.mean[g.static])
    for name, s in g.parts.items():
        loc, wld = g.mean[s][:50], means[s][:50]
        d_loc = np.linalg.norm(loc[:, None] - loc[None], axis=2)
        d_wld = np.linalg.norm(wld[:, None] - wld[None], axis=2)
        np.testing.assert_allclose(d_wld, d_loc, atol=1e-9, err_msg=name)
        b = g.body[s][0]
        np.testing.assert_allclose(wld, pos[b] + quat_rotate(quat[b], loc), atol=1e-12)
    # a Gaussian's axes turn with its body: local axis z maps to R_body @ R_local @ z
    z = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(quat_rotate(quats, z),
                               quat_rotate(quat[g.body], quat_rotate(g.quat, z)), atol=1e-9)
    # batched over worlds: world 1 is world 0 shifted
    pos2 = np.stack([pos, pos + [0.5, 0, 0]])
    means2, _ = world_gaussians(g, pos2, np.stack([quat, quat]))
    moved = g.body != 0
    shift = means2[1][moved] - means2[0][moved]
    np.testing.assert_allclose(shift, np.broadcast_to([0.5, 0, 0], shift.shape), atol=1e-9)
    with pytest.raises(ValueError, match="bodies"):
        world_gaussians(g, pos[:3], quat[:3])


def test_warp_poser_matches_numpy(cell):
    _, phys, g = cell
    rng = np.random.default_rng(1)
    nb = phys.model.nbody
    pos = rng.uniform(-1, 1, (2, nb, 3))
    quat = random_quats(rng, 2 * nb).reshape(2, nb, 4)
    poser = GaussianPoser(g, nworld=2, device="cpu")
    m, q = poser.update(pos, quat)
    ref_m, ref_q = world_gaussians(g, pos, quat)
    np.testing.assert_allclose(m.numpy().reshape(2, -1, 3), ref_m, atol=2e-6)
    np.testing.assert_allclose(q.numpy().reshape(2, -1, 4), ref_q, atol=2e-6)
    assert poser.world_offsets.tolist() == [0, len(g), 2 * len(g)]
    with pytest.raises(ValueError, match="worlds"):
        poser.update(wp.zeros((1, nb), dtype=wp.vec3, device="cpu"),
                     wp.zeros((1, nb), dtype=wp.quat, device="cpu"))


def test_robot_gaussians_follow_the_arm(cell):
    """The pusher's tip Gaussians sit at the tool tip that the kinematics computes."""
    scene, phys, g = cell
    kin = PandaKinematics.from_scene(scene)
    pos, quat = phys.link_poses()
    means, _ = world_gaussians(g, pos[0], quat[0])
    tip = kin.tip(scene.robot.q_init)
    pusher = means[g.parts["pusher"]]
    assert np.linalg.norm(pusher - tip, axis=1).min() < 0.004
    assert pusher[:, 2].min() == pytest.approx(tip[2], abs=1e-6)



def test_link_gaussians_span_the_meshes_as_mujoco_reads_them(cell):
    """Per link, the Gaussians' bounding box is the mesh's, as MuJoCo loads the same file."""
    _, _, g = cell
    mesh_dir = Path(panda_urdf()).parent.parent / "meshes" / "collision"
    spec = mujoco.MjSpec()
    names = [f"link{i}" for i in range(8)] + ["hand"]
    for n in names:
        spec.add_mesh(name=n, file=str(mesh_dir / f"{n}.stl"))
        spec.worldbody.add_body(name=n).add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=n)
    m = spec.compile()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    for k, n in enumerate(names):
        adr, cnt = m.mesh_vertadr[k], m.mesh_vertnum[k]
        verts = d.geom_xpos[k] + m.mesh_vert[adr:adr + cnt] @ d.geom_xmat[k].reshape(3, 3).T
        part = g.mean[g.parts["panda_hand" if n == "hand" else f"panda_{n}"]]
        np.testing.assert_allclose(part.min(0), verts.min(0), atol=0.012, err_msg=n)
        np.testing.assert_allclose(part.max(0), verts.max(0), atol=0.012, err_msg=n)


def _render(scene, phys, g, block_xy, yaw_deg=0.0):
    phys.set_state(0, body_pos=np.array([[*block_xy, 0.0]]),
                   body_quat=quat_from_yaw(np.radians(yaw_deg))[None])
    pos, quat = phys.link_poses()
    means, quats = world_gaussians(g, pos[0], quat[0])
    cam = scene.camera("front")
    V = np.linalg.inv(cam.T)[None]
    rgb, alpha, depth = rasterize(means, quats, g.scale, g.opacity, g.color, V, cam.K[None],
                                  cam.width, cam.height, background=[1.0, 1.0, 1.0],
                                  device="cpu")
    return rgb[0], cam


def _red_centroid(rgb):
    red = (rgb[..., 0] > 0.55) & (rgb[..., 1] < 0.35) & (rgb[..., 2] < 0.35)
    v, u = np.nonzero(red)
    return np.array([u.mean(), v.mean()]), int(red.sum())


def test_render_shows_the_block_where_it_is(cell):
    scene, phys, g = cell
    x0 = scene.bodies[0].init.pos[:2]
    rgb0, cam = _render(scene, phys, g, x0)
    c0, n0 = _red_centroid(rgb0)
    assert n0 > 300  # the block is visible
    # the centroid of red pixels is near the projection of the block's footprint centre
    b = scene.bodies[0]
    area_bar, area_stem = np.prod(b.shape["bar"]), np.prod(b.shape["stem"])
    cy = (area_bar * b.shape["bar"][1] / 2 - area_stem * b.shape["stem"][1] / 2) / (
        area_bar + area_stem)
    centre = np.array([x0[0], x0[1] + cy, 2 * b.radius])

    def project(p):
        pc = np.linalg.inv(cam.T) @ np.append(p, 1.0)
        return (cam.K @ pc[:3])[:2] / pc[2]

    assert np.linalg.norm(c0 - project(centre)) < 12.0, (c0, project(centre))
    # moved 6 cm along +y (image right for the front camera), then 5 cm toward the camera:
    # the red centroid moves as the block's centre projects
    for dxy in ([0.0, 0.06], [0.05, 0.0]):
        rgb1, _ = _render(scene, phys, g, x0 + dxy)
        c1, n1 = _red_centroid(rgb1)
        want = project(centre + [*dxy, 0.0]) - project(centre)
        assert np.linalg.norm(want) > 8  # a move the image resolves
        assert np.linalg.norm((c1 - c0) - want) < 0.2 * np.linalg.norm(want) + 2.0, (c1 - c0, want)
    assert n1 > n0  # nearer the camera, bigger
    # turning it changes its silhouette
    rgb3, _ = _render(scene, phys, g, x0, yaw_deg=90)
    c3, _ = _red_centroid(rgb3)
    assert np.linalg.norm(c3 - c0) > 5
    OUT.mkdir(parents=True, exist_ok=True)
    import cv2

    img = np.concatenate([rgb0, rgb3], axis=1)
    cv2.imwrite(str(OUT / "pusht_front.png"),
                (np.clip(img[..., ::-1], 0, 1) * 255).round().astype(np.uint8))
    phys.reset(0)


def test_stl_reader_binary_and_ascii(tmp_path):
    tris = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 0], [0, 0, 1], [1, 0, 0]]],
                    dtype=np.float32)
    rec = np.zeros(2, dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    rec["v"] = tris
    (tmp_path / "b.stl").write_bytes(b"x" * 80 + (2).to_bytes(4, "little") + rec.tobytes())
    lines = ["solid t"]
    for t in tris:
        lines += ["facet normal 0 0 0", "outer loop"]
        lines += [f"vertex {x} {y} {z}" for x, y, z in t]
        lines += ["endloop", "endfacet"]
    (tmp_path / "a.stl").write_text("\n".join(lines + ["endsolid t"]))
    np.testing.assert_array_equal(read_stl(str(tmp_path / "b.stl")), tris)
    np.testing.assert_array_equal(read_stl(str(tmp_path / "a.stl")), tris)
    (tmp_path / "bad.stl").write_text("not a mesh")
    with pytest.raises(ValueError, match="STL"):
        read_stl(str(tmp_path / "bad.stl"))


def test_scene_renderer_matches_numpy_posing_and_the_plain_rasterizer(cell):
    from realissim.twind.views import SceneRenderer, raster_intrinsics

    scene, phys, g = cell
    cams = [c for c in scene.cameras if c.real]
    q = scene.robot.q_init.copy()
    q[0] += 0.4
    phys.set_state(0, q=q)
    lp, lq = phys.link_poses()
    imgs = SceneRenderer(scene, phys.model, phys.idx, cams, gaussians=g).render(lp[0], lq[0])
    means, quats = world_gaussians(g, lp[0], lq[0])
    rgb, _, _ = rasterize(means, quats, g.scale, g.opacity, g.color,
                          np.linalg.inv(np.stack([c.T for c in cams])),
                          raster_intrinsics(np.stack([c.K for c in cams])), cams[0].width,
                          cams[0].height, background=np.full(3, 0.9), device="cpu")
    ref = (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)
    assert imgs.dtype == np.uint8 and imgs.shape == ref.shape
    diff = np.abs(imgs.astype(int) - ref)
    assert diff.max() <= 2 and (diff > 0).mean() < 0.01  # float32 posing rounds differently
    phys.reset(0)


def test_virtual_cameras_of_one_rate_take_turns(cell):
    from realissim.twind.renders import VirtualCameras

    scene, phys, _ = cell
    vc = VirtualCameras(scene, phys.model, phys.idx)
    names = [c.name for c, *_ in vc.cams]
    assert len(names) >= 2
    due = [vc.due(seq) for seq in range(1, 61)]
    assert max(len(d) for d in due) == 1  # never two renders in one tick
    for c, _, every, _ in vc.cams:  # and each keeps its rate
        ticks = [s for s, d in zip(range(1, 61), due) if c.name in d]
        assert np.all(np.diff(ticks) == every) and len(ticks) == 60 // every

"""The refinement's launch-saving paths (tile culling, the photometric loss fused into the
compositing backward, batched memsets) against the reference path: same render, loss,
gradients and estimates, to float tolerance (on the CPU the gradients come out bit for bit:
the culled backward visits the active tiles in the same order)."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from realissim.twind.correction import VisualCorrector
from realissim.twind.correction import kernels as ck
from realissim.twind.correction.estimator import TickPath
from realissim.twind.correction.interface import CorrectionError
from realissim.twind.physics.mujoco_backend import MujocoPhysics
from realissim.twind.render.rasterizer import Rasterizer, RasterizerError
from realissim.twind.scene import load_scene, parse_scene, with_real_cameras
from realissim.twind.twin import Twin
from realissim.twind.views import SceneRenderer

from .test_correction_graph import displaced, run
from .test_rasterizer import make_cams

wp.config.quiet = True
DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])
W, H = 64, 48
G = 60
PATHS = ["new", "cull", "fuse", "zero", "cull+fuse"]


def same(a: np.ndarray, b: np.ndarray, device: str, tol: float = 1e-4) -> bool:
    """Bit for bit on the CPU; on CUDA the gradient atomics sum in a varying order (run to
    run, either path), so within ``tol`` of the largest magnitude."""
    if device == "cpu":
        return np.array_equal(a, b)
    return bool(np.abs(a - b).max() <= tol * max(float(np.abs(a).max()), 1e-12))


# ---------------------------------------------------------------- the rasterizer alone
def cluster(seed: int, centre=(0.0, 0.0, 0.0), spread: float = 0.04) -> list[np.ndarray]:
    """Gaussians in a small cluster: they touch a few of the 16-px tiles of each camera."""
    rng = np.random.default_rng(seed)
    means = np.asarray(centre) + rng.uniform(-spread, spread, (G, 3))
    quats = rng.normal(size=(G, 4))
    scales = rng.uniform(0.003, 0.015, (G, 3))
    opac = rng.uniform(0.2, 1.0, G)
    colors = rng.uniform(0, 1, (G, 3))
    return [a.astype(np.float32) for a in (means, quats, scales, opac, colors)]


def background(V) -> tuple[np.ndarray, np.ndarray]:
    """An image background with a depth layer that hides part of the cluster."""
    rng = np.random.default_rng(11)
    rgb = rng.uniform(0, 1, (len(V), H, W, 3)).astype(np.float32)
    depth = np.full((len(V), H, W), np.inf, np.float32)
    depth[:, :, W // 2:] = 1.1  # about the cluster's distance: cuts its lists short
    return rgb, depth


def raster(device: str, cull: bool, batch: bool, arrays, V, Ks, bg) -> tuple[Rasterizer, list]:
    r = Rasterizer(G, len(V), W, H, device=device, capturable=True, cull_tiles=cull,
                   batch_zero=batch)
    r.set_cameras(V, Ks)
    r.set_background(*bg)
    ins = [wp.array(a, dtype=t, device=device)
           for a, t in zip(arrays, (wp.vec3, wp.vec4, wp.vec3, wp.float32, wp.vec3))]
    return r, ins


def grads(r: Rasterizer) -> list[np.ndarray]:
    return [a.numpy().copy() for a in (r.grad_means, r.grad_quats, r.grad_scales,
                                       r.grad_opacities, r.grad_colors)]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("centre", [(0.0, 0.0, 0.0), (9.0, 9.0, 9.0)], ids=["few", "none"])
def test_culled_rasterizer_matches_the_reference(device, centre):
    """Render and gradients of alpha, depth and rgb with tiles culled and memsets batched,
    for a cluster on a few tiles and for one outside every view (no tile active)."""
    V, Ks = make_cams(W, H)
    arrays, bg = cluster(1, centre), background(V)
    rng = np.random.default_rng(2)
    C = len(V)
    g_rgb, g_a, g_d = (rng.uniform(-1, 1, s).astype(np.float32)
                       for s in ((C * H * W, 3), C * H * W, C * H * W))
    out = {}
    for cull in (False, True):
        for batch in (False, True):
            r, ins = raster(device, cull, batch, arrays, V, Ks, bg)
            rgb, alpha, depth = r.forward(*ins)
            r.backward(*(wp.array(g, dtype=t, device=device)
                         for g, t in ((g_rgb, wp.vec3), (g_a, float), (g_d, float))))
            out[cull, batch] = [rgb.numpy().copy(), alpha.numpy().copy(),
                                depth.numpy().copy(), *grads(r)]
            if cull:
                n = int(r.num_active.numpy()[0])
                assert (n == 0) if centre[0] > 1 else (0 < n < r.ntiles // 3), n
                order = r.tile_order.numpy()
                assert sorted(order) == list(range(r.ntiles))  # a permutation, active first
                s, e = r.tile_start.numpy(), r.tile_end.numpy()
                assert (e[order[:n]] > s[order[:n]]).all() and (e[order[n:]] <= s[order[n:]]).all()
    ref = out[False, False]
    if centre[0] > 1:  # nothing drawn: the background everywhere, no gradient
        assert np.array_equal(ref[0], bg[0]) and not ref[1].any() and not ref[3].any()
    else:
        assert ref[1].max() > 0.5 and np.abs(ref[3]).max() > 0
    for key, got in out.items():
        for name, a, b in zip(("rgb", "alpha", "depth", "means", "quats", "scales", "opac",
                               "colors"), ref, got):
            assert a.shape == b.shape and same(a, b, device), (key, name, np.abs(a - b).max())


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kind", ["l1", "l2", "huber"])
@pytest.mark.parametrize("cull", [False, True])
def test_fused_photometric_backward_matches_loss_kernel_then_backward(device, kind, cull):
    V, Ks = make_cams(W, H)
    arrays, bg = cluster(3), background(V)
    C, npix = len(V), H * W
    rng = np.random.default_rng(4)

    def dev(a, dtype):
        return wp.array(np.asarray(a, np.float32), dtype=dtype, device=device)

    obs = dev(rng.uniform(0, 1, (C * npix, 3)), wp.vec3)
    mask = dev((rng.uniform(size=C * npix) > 0.2).astype(float), float)
    gain = dev(rng.uniform(0.7, 1.3, (C, 3)), float)
    weight = dev([1.0, 0.5], float)
    code = {"l1": 0, "l2": 1, "huber": 2}[kind]
    # the reference: the loss kernel's gradient image into the plain backward
    r0, ins0 = raster(device, False, False, arrays, V, Ks, bg)
    rgb, _, _ = r0.forward(*ins0)
    grad_img = wp.zeros(C * npix, dtype=wp.vec3, device=device)
    loss0 = wp.zeros(C, dtype=float, device=device)
    wp.launch(ck.photometric, dim=(C, ck.REDUCE_THREADS), device=device,
              inputs=[rgb.flatten(), obs, npix, mask, gain, weight, code, 0.05],
              outputs=[grad_img, loss0])
    r0.backward(grad_img)
    r1, ins1 = raster(device, cull, True, arrays, V, Ks, bg)
    r1.forward(*ins1)
    loss1 = wp.zeros(C, dtype=float, device=device)
    r1.backward_photometric(obs, mask, gain, weight, code, 0.05, loss1)
    assert np.allclose(loss1.numpy(), loss0.numpy(), rtol=1e-5, atol=0), (loss0, loss1)
    for a, b in zip(grads(r0), grads(r1)):
        assert same(a, b, device), np.abs(a - b).max()
    assert np.abs(grads(r1)[0]).max() > 0


def test_fused_backward_checks_its_inputs():
    V, Ks = make_cams(W, H)
    r, ins = raster("cpu", True, True, cluster(5), V, Ks, background(V))
    n = len(V) * H * W
    args = [wp.zeros(n, dtype=wp.vec3), wp.ones(n, dtype=float), wp.ones((len(V), 3), dtype=float),
            wp.ones(len(V), dtype=float), 0, 0.05, wp.zeros(len(V), dtype=float)]
    with pytest.raises(RasterizerError, match="forward first"):
        r.backward_photometric(*args)
    r.forward(*ins)
    with pytest.raises(RasterizerError, match="obs"):
        r.backward_photometric(wp.zeros(n - 1, dtype=wp.vec3), *args[1:])
    with pytest.raises(RasterizerError, match="gain"):
        r.backward_photometric(*args[:2], wp.ones(3 * len(V), dtype=float), *args[3:])


# ---------------------------------------------------------------- the refinement
def test_path_specs():
    assert TickPath.parse("new") == TickPath() and TickPath.parse("old") == TickPath(
        False, False, False)
    assert TickPath.parse("cull+zero") == TickPath(True, False, True)
    for p in ("new", "old", "fuse", "cull+fuse"):
        assert TickPath.parse(p).name == p
    with pytest.raises(CorrectionError, match="unknown"):
        TickPath.parse("cull+fast")


def test_default_path_comes_from_the_environment(monkeypatch):
    monkeypatch.setenv("REALISSIM_CORRECTION_PATH", "old")
    assert TickPath.resolve(None) == TickPath(False, False, False)
    monkeypatch.delenv("REALISSIM_CORRECTION_PATH")
    assert TickPath.resolve(None) == TickPath() and TickPath.resolve("fuse").fused_loss


@pytest.fixture(scope="module", params=[(96, 54), (192, 108)], ids=["pusht", "few-tiles"])
def setup(request):
    """The PushT scene at the test size, and at twice it, where the block touches 17 of the
    252 tiles; the lab's frames at the block's true pose."""
    w, h = request.param
    scene = parse_scene(with_real_cameras(load_scene("pusht").source, w, h))
    phys = MujocoPhysics(scene)
    lp, lq = phys.link_poses()
    imgs = SceneRenderer(scene, phys.model, phys.idx,
                         [c for c in scene.cameras if c.real]).render(lp[0], lq[0])
    return scene, imgs


def refine(scene, imgs, path: str, device: str, graphs: bool = False, ticks: int = 4):
    """Ticks of a twin whose corrector takes ``path``; the trajectory (estimate, wrench)
    and the last refinement's render, losses, gains and gradients."""
    twin = Twin(scene, mode="online")
    c = VisualCorrector(scene, twin.physics.model, twin.physics.idx, device=device,
                        graphs=True, path=path)  # fixed capacities either way
    e = c.estimator
    e._use_graphs = graphs
    twin.corrector = c
    twin.apply_reset(displaced())
    traj = run(twin, scene, imgs, ticks)
    r = e.r_dyn
    parts = {"render": r.out_rgb.numpy(), "alpha": r.out_alpha.numpy(),
             "loss": e.loss.numpy(), "gain": e.gain.numpy(), "pose_grad": e.pose_grad.numpy(),
             "grad_means": r.grad_means.numpy(), "grad_quats": r.grad_quats.numpy()}
    return traj, {k: v.copy() for k, v in parts.items()}, e


@pytest.mark.parametrize("device", DEVICES)
def test_refinement_paths_match_the_reference(setup, device):
    """Four ticks on each path. On CUDA the reference differs from itself run to run (the
    gradient atomics), and that feeds back through the estimate tick to tick: the
    tolerances there are test_correction_graph's for the graph replay."""
    scene, imgs = setup
    gpu = device != "cpu"
    ref_traj, ref, e0 = refine(scene, imgs, "old", device)
    assert e0.grad_img is not None and not e0.r_dyn.cull_tiles
    assert np.abs(ref["pose_grad"]).max() > 0 and np.linalg.norm(ref_traj[-1, :3]
                                                                  - ref_traj[0, :3]) > 1e-4
    for path in PATHS:
        traj, got, e = refine(scene, imgs, path, device)
        p = TickPath.parse(path)
        assert e.r_dyn.cull_tiles == p.cull_tiles and not e.r_static.cull_tiles
        if p.cull_tiles:  # the block covers a few tiles
            assert 0 < e.r_dyn.num_active.numpy()[0] < e.r_dyn.ntiles // 4
        for k in ("render", "alpha", "gain"):
            assert same(ref[k], got[k], device, 1e-3), (path, k)
        # the loss sums its pixels in another order when fused
        assert np.allclose(got["loss"], ref["loss"], rtol=1e-3 if gpu else 1e-5, atol=0), (
            path, got["loss"], ref["loss"])
        for k in ("pose_grad", "grad_means", "grad_quats"):
            assert same(ref[k], got[k], device, 2e-2), (path, k)
        if gpu:
            assert np.allclose(traj[:, :7], ref_traj[:, :7], atol=1e-5), path
            assert np.allclose(traj[:, 7:], ref_traj[:, 7:], rtol=1e-3, atol=1e-3), path
        else:
            assert np.array_equal(traj, ref_traj), path


def test_new_path_replays_as_a_graph(setup):
    """Captured (warp captures on its CPU device too), the new path does what it launches."""
    scene, imgs = setup
    plain, _, _ = refine(scene, imgs, "new", "cpu")
    graph, _, e = refine(scene, imgs, "new", "cpu", graphs=True)
    assert e._use_graphs and set(e._graphs) == {"refine_static", "refine", "hold"}
    assert np.array_equal(plain, graph)

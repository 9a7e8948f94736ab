"""The warp rasterizer against the dense torch reference, finite differences and bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp

from realissim.twind.render.rasterizer import Rasterizer, RasterizerError, rasterize
from realissim.twind.render.reference import project, rasterize_reference
from realissim.twind.scene import look_at

torch.set_num_threads(1)
wp.config.quiet = True
W, H = 64, 48
# every warp device here: CPU always, CUDA too when the machine has one
DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])


def make_scene(G: int, seed: int) -> list[np.ndarray]:
    """Random Gaussians around the origin, a few behind the cameras or past the far plane."""
    rng = np.random.default_rng(seed)
    means = rng.uniform([-0.3, -0.3, -0.2], [0.3, 0.3, 0.2], (G, 3))
    means[:3] = [[1.5, 0.3, 0.75], [-0.6, 2.0, 1.2], [40.0, 0.0, 0.0]]  # culled: near/far
    quats = rng.normal(size=(G, 4))
    scales = rng.uniform(0.005, 0.05, (G, 3))
    opac = rng.uniform(0.05, 1.0, G)
    colors = rng.uniform(0, 1, (G, 3))
    return [a.astype(np.float32) for a in (means, quats, scales, opac, colors)]


def make_cams(W: int, H: int) -> tuple[np.ndarray, np.ndarray]:
    eyes = [np.array([1.0, 0.2, 0.5]), np.array([-0.3, 1.0, 0.6])]
    V = np.stack([np.linalg.inv(look_at(e, np.zeros(3), np.array([0, 0, 1.0]))) for e in eyes])
    Ks = np.stack([np.array([[60.0, 0, W / 2], [0, 62.0, H / 2 - 3], [0, 0, 1]]),
                   np.array([[75.0, 0, W / 2 + 4], [0, 75.0, H / 2], [0, 0, 1]])])
    return V.astype(np.float32), Ks.astype(np.float32)


def loss_weights(shape_rgb, shape_1, dtype):
    g = torch.Generator().manual_seed(7)
    return [torch.rand(s, generator=g, dtype=torch.float64).to(dtype)
            for s in (shape_rgb, shape_1, shape_1)]


def reference_render_and_grad(arrays, V, Ks, bg=None, bg_depth=None, size=(W, H)):
    """Dense float64 reference: outputs and d loss / d parameters by autograd."""
    ts = [torch.tensor(a, dtype=torch.float64, requires_grad=True) for a in arrays]
    bg = None if bg is None else torch.tensor(bg, dtype=torch.float64)
    rgb, alpha, depth = rasterize_reference(*ts, torch.tensor(V).double(),
                                            torch.tensor(Ks).double(), *size, background=bg,
                                            background_depth=bg_depth)
    wr, wa, wd = loss_weights(rgb.shape, alpha.shape, torch.float64)
    loss = (rgb * wr).sum() + 0.5 * (alpha * wa).sum() + 0.3 * (depth * wd).sum()
    loss.backward()
    grads = [t.grad.numpy() if t.grad is not None else np.zeros(t.shape) for t in ts]
    return [x.detach().numpy() for x in (rgb, alpha, depth)], grads


def warp_render_and_grad(arrays, V, Ks, device, bg=None, bg_depth=None, size=(W, H)):
    """The warp-level API on ``device``: outputs and gradients of the same loss."""
    G, (W, H) = len(arrays[0]), size
    r = Rasterizer(G, len(V), W, H, device=device)
    r.set_cameras(V, Ks)
    r.set_background(bg, bg_depth)
    ins = [wp.array(a, dtype=t, device=device)
           for a, t in zip(arrays, (wp.vec3, wp.vec4, wp.vec3, wp.float32, wp.vec3))]
    rgb, alpha, depth = r.forward(*ins)
    wr, wa, wd = (w.numpy().astype(np.float32)
                  for w in loss_weights((len(V), H, W, 3), (len(V), H, W), torch.float64))
    r.backward(wp.array(wr.reshape(-1, 3), dtype=wp.vec3, device=device),
               wp.array(0.5 * wa.ravel(), dtype=float, device=device),
               wp.array(0.3 * wd.ravel(), dtype=float, device=device))
    outs = [rgb.numpy().reshape(len(V), H, W, 3), alpha.numpy(), depth.numpy()]
    grads = [a.numpy() for a in (r.grad_means, r.grad_quats, r.grad_scales, r.grad_opacities,
                                 r.grad_colors)]
    return outs, grads


def assert_match(out_w, grad_w, out_r, grad_r):
    for name, a, b in zip(("rgb", "alpha", "depth"), out_w, out_r):
        np.testing.assert_allclose(a, b, atol=5e-5, rtol=5e-5, err_msg=name)
    for name, a, b in zip(("means", "quats", "scales", "opacities", "colors"), grad_w, grad_r):
        assert np.abs(b).max() > 0, name
        rel = np.linalg.norm(a - b) / np.linalg.norm(b)
        assert rel < 1e-4, f"{name}: relative gradient error {rel:.2e}"
        np.testing.assert_allclose(a, b, atol=1e-3 * np.abs(b).max(), err_msg=name)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("G,seed,size", [(30, 0, (W, H)), (200, 1, (W, H)), (90, 2, (71, 37))])
def test_forward_and_gradients_match_reference(G, seed, size, device):
    """Small random scenes; the odd size leaves partial tiles at the right and bottom."""
    arrays = make_scene(G, seed)
    V, Ks = make_cams(*size)
    bg = np.array([0.1, 0.2, 0.3])
    out_r, grad_r = reference_render_and_grad(arrays, V, Ks, bg=bg, size=size)
    assert out_r[1].max() > 0.5 and (out_r[1] < 0.01).mean() > 0.05  # a scene, with gaps
    assert out_r[0].shape == (2, size[1], size[0], 3)
    assert_match(*warp_render_and_grad(arrays, V, Ks, device, bg=bg, size=size), out_r, grad_r)


@pytest.mark.parametrize("device", DEVICES)
def test_background_image_and_depth_layer(device):
    """A background with a depth image hides Gaussians behind it, like the reference."""
    arrays = make_scene(120, 3)
    V, Ks = make_cams(W, H)
    rng = np.random.default_rng(5)
    bg = rng.uniform(0, 1, (2, H, W, 3)).astype(np.float32)
    zb = rng.uniform(0.9, 1.4, (2, H, W)).astype(np.float32)
    zb[:, :, : W // 3] = np.inf  # no background layer on the left third
    out_w, grad_w = warp_render_and_grad(arrays, V, Ks, device, bg=bg, bg_depth=zb)
    plain, _ = warp_render_and_grad(arrays, V, Ks, device, bg=bg)
    assert np.abs(plain[1] - out_w[1]).max() > 0.3  # the depth layer did hide something
    np.testing.assert_array_equal(plain[1][:, :, : W // 3], out_w[1][:, :, : W // 3])
    assert_match(out_w, grad_w, *reference_render_and_grad(arrays, V, Ks, bg=bg, bg_depth=zb))


def test_torch_autograd_wrapper():
    """rasterize() on torch tensors backpropagates the warp gradients."""
    arrays = make_scene(80, 6)
    V, Ks = make_cams(W, H)
    ts = [torch.tensor(a, requires_grad=True) for a in arrays]
    rgb, alpha, depth = rasterize(*ts, torch.tensor(V), torch.tensor(Ks), W, H,
                                  background=torch.tensor([0.1, 0.2, 0.3]))
    wr, wa, wd = loss_weights(rgb.shape, alpha.shape, torch.float32)
    ((rgb * wr).sum() + 0.5 * (alpha * wa).sum() + 0.3 * (depth * wd).sum()).backward()
    out_r, grad_r = reference_render_and_grad(arrays, V, Ks, bg=np.array([0.1, 0.2, 0.3]))
    assert_match([x.detach().numpy() for x in (rgb, alpha, depth)],
                 [t.grad.numpy() for t in ts], out_r, grad_r)


def smooth_scene() -> list[np.ndarray]:
    """Six big, half-transparent Gaussians that each cover every pixel of both cameras.

    The image is then a smooth function of every parameter: no footprint edge (alpha
    crossing 1/255), no early stop and no depth swap lies within reach of the finite
    differences. (The thresholds are discontinuities that a gradient cannot see; the
    reference comparison above covers them.)
    """
    rng = np.random.default_rng(3)
    G = 6
    # along a diagonal that both cameras see in depth, so the depth order is clear-cut
    means = np.linspace(-0.3, 0.3, G)[:, None] * np.ones(3) / 3**0.5 \
        + rng.uniform(-0.02, 0.02, (G, 3))
    quats = rng.normal(size=(G, 4))
    scales = rng.uniform(0.35, 0.5, (G, 3))
    opac = rng.uniform(0.3, 0.6, G)
    colors = rng.uniform(0, 1, (G, 3))
    return [a.astype(np.float32) for a in (means, quats, scales, opac, colors)]


def test_gradients_match_finite_differences():
    """Central differences of the warp forward itself, for every parameter of a smooth scene."""
    arrays = smooth_scene()
    V, Ks = make_cams(W, H)
    eps = 1e-3
    corners = torch.tensor([[0.5, 0.5], [W - 0.5, 0.5], [0.5, H - 0.5], [W - 0.5, H - 0.5]],
                           dtype=torch.float64)
    t = [torch.tensor(a, dtype=torch.float64) for a in arrays]
    for c in range(2):  # the premise: every Gaussian reaches every corner, depths well apart
        xy, conic, z, valid = project(t[0], t[1], t[2], torch.tensor(V[c]).double(),
                                      torch.tensor(Ks[c]).double(), W, H, 0.01, 100.0)
        d = xy[:, None, :] - corners[None]
        sig = 0.5 * (conic[:, None, 0] * d[..., 0] ** 2 + conic[:, None, 2] * d[..., 1] ** 2) \
            + conic[:, None, 1] * d[..., 0] * d[..., 1]
        assert valid.all() and (t[3][:, None] * torch.exp(-sig) > 2 / 255).all()
        assert torch.diff(torch.sort(z).values).min() > 5 * eps
    wr, wa, wd = (w.numpy() for w in loss_weights((2, H, W, 3), (2, H, W), torch.float64))

    def loss(arrs) -> float:
        rgb, alpha, depth = rasterize(*arrs, V, Ks, W, H, device="cpu")
        return float((rgb * wr).sum() + 0.5 * (alpha * wa).sum() + 0.3 * (depth * wd).sum())

    _, grads = warp_render_and_grad(arrays, V, Ks, "cpu")
    for k, name in enumerate(("means", "quats", "scales", "opacities", "colors")):
        for idx in np.ndindex(arrays[k].shape):
            plus = [a.copy() for a in arrays]
            minus = [a.copy() for a in arrays]
            plus[k][idx] += eps
            minus[k][idx] -= eps
            fd = (loss(plus) - loss(minus)) / (2 * eps)
            g = float(grads[k][idx])
            assert abs(fd - g) <= 5e-3 * abs(g) + 0.1, f"{name}{idx}: fd {fd:.4f}, grad {g:.4f}"


@pytest.mark.parametrize("device", DEVICES)
def test_capturable_mode_and_reuse(device):
    """Fixed-capacity sort (graph-capturable) equals the exact sort; buffers are reused."""
    arrays = make_scene(150, 4)
    V, Ks = make_cams(W, H)
    outs = []
    for capturable in (False, True):
        r = Rasterizer(150, 2, W, H, device=device, capturable=capturable, capacity=20000)
        r.set_cameras(V, Ks)
        ins = [wp.array(a, dtype=t, device=device)
               for a, t in zip(arrays, (wp.vec3, wp.vec4, wp.vec3, wp.float32, wp.vec3))]
        for _ in range(2):  # twice through the same buffers
            rgb, alpha, depth = r.forward(*ins)
        g = wp.array(np.ones((2 * H * W, 3), np.float32), dtype=wp.vec3, device=device)
        r.backward(g)
        assert not r.overflowed() and 0 < r.num_intersections() < 20000
        outs.append((rgb.numpy(), alpha.numpy(), r.grad_means.numpy(), r.grad_quats.numpy()))
    for a, b in zip(*outs):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    # too small a capacity in capturable mode drops overlaps and says so
    r = Rasterizer(150, 2, W, H, device=device, capturable=True, capacity=64)
    r.set_cameras(V, Ks)
    r.forward(*ins)
    assert r.overflowed()


@pytest.mark.parametrize("device", DEVICES)
def test_several_worlds_in_one_call(device):
    """Two worlds of different sizes, each seen by its own camera, rendered together."""
    a0, a1 = make_scene(40, 8), make_scene(70, 9)
    V, Ks = make_cams(W, H)
    joint = [np.concatenate([x, y]) for x, y in zip(a0, a1)]
    r = Rasterizer(110, 2, W, H, device=device, world_offsets=[0, 40, 110], cam_world=[1, 0])
    r.set_cameras(V[::-1], Ks[::-1])
    ins = [wp.array(a, dtype=t, device=device)
           for a, t in zip(joint, (wp.vec3, wp.vec4, wp.vec3, wp.float32, wp.vec3))]
    rgb, alpha, _ = r.forward(*ins)
    rgb, alpha = rgb.numpy(), alpha.numpy()
    r.backward(wp.array(np.ones((2 * H * W, 3), np.float32), dtype=wp.vec3, device=device),
               wp.array(np.ones(2 * H * W, np.float32), dtype=float, device=device))
    gm = r.grad_means.numpy()
    for cam, (arrs, c, sl) in enumerate(((a1, 1, slice(40, 110)), (a0, 0, slice(0, 40)))):
        rs = [torch.tensor(a, dtype=torch.float64, requires_grad=True) for a in arrs]
        rr, ra, _ = rasterize_reference(*rs, torch.tensor(V[c:c + 1]).double(),
                                        torch.tensor(Ks[c:c + 1]).double(), W, H)
        (rr.sum() + ra.sum()).backward()
        np.testing.assert_allclose(rgb[cam], rr[0].detach().numpy(), atol=5e-5)
        np.testing.assert_allclose(alpha[cam], ra[0].detach().numpy(), atol=5e-5)
        ref = rs[0].grad.numpy()
        np.testing.assert_allclose(gm[sl], ref, atol=1e-3 * np.abs(ref).max())


def test_numpy_and_torch_paths_agree():
    arrays = make_scene(60, 2)
    V, Ks = make_cams(W, H)
    rgb, alpha, depth = rasterize(*arrays, V, Ks, W, H, background=[0.5, 0.5, 0.5], device="cpu")
    tr, ta, td = rasterize(*(torch.tensor(a) for a in arrays), torch.tensor(V), torch.tensor(Ks),
                           W, H, background=torch.tensor([0.5, 0.5, 0.5]))
    assert rgb.shape == (2, H, W, 3) and alpha.shape == depth.shape == (2, H, W)
    np.testing.assert_array_equal(rgb, tr.numpy())
    np.testing.assert_array_equal(depth, td.numpy())


def test_bad_input_is_named():
    arrays = make_scene(10, 0)
    V, Ks = make_cams(W, H)
    with pytest.raises(RasterizerError, match="quats"):
        rasterize(arrays[0], arrays[1][:, :3], *arrays[2:], V, Ks, W, H)
    with pytest.raises(RasterizerError, match="Ks"):
        rasterize(*arrays, V, Ks[:1], W, H)
    bad = [a.copy() for a in arrays]
    bad[0][2, 1] = np.nan
    with pytest.raises(RasterizerError, match="means"):
        rasterize(*bad, V, Ks, W, H)
    with pytest.raises(RasterizerError, match="width"):
        rasterize(*arrays, V, Ks, 0, H)
    with pytest.raises(RasterizerError, match="cam_world"):
        rasterize(*arrays, V, Ks, W, H, world_offsets=[0, 4, 10], cam_world=[0, 2])
    with pytest.raises(RasterizerError, match="world_offsets"):
        rasterize(*arrays, V, Ks, W, H, world_offsets=[0, 12])
    with pytest.raises(RasterizerError, match="background"):
        rasterize(*arrays, V, Ks, W, H, background=[1.0, 0.0])
    r = Rasterizer(10, 2, W, H, device="cpu")
    with pytest.raises(RasterizerError, match="backward"):
        r.backward(wp.zeros(2 * H * W, dtype=wp.vec3, device="cpu"))
    ins = [wp.array(a, dtype=t, device="cpu")
           for a, t in zip(arrays, (wp.vec3, wp.vec4, wp.vec3, wp.float32, wp.vec3))]
    with pytest.raises(RasterizerError, match="means: need a 1-D"):
        r.forward(wp.array(arrays[0], device="cpu"), *ins[1:])
    with pytest.raises(RasterizerError, match="scales: dtype"):
        r.forward(*ins[:2], wp.array(arrays[2], dtype=wp.vec3d, device="cpu"), *ins[3:])
    with pytest.raises(RasterizerError, match="viewmats"):
        r.set_cameras(V[:1], Ks)
    with pytest.raises(RasterizerError, match="near/far"):
        Rasterizer(10, 2, W, H, near=1.0, far=0.5)


def test_nothing_visible_gives_the_background_and_zero_gradients():
    arrays = make_scene(20, 1)
    V, Ks = make_cams(W, H)
    arrays[0][:] = [0.0, 0.0, 0.0]
    arrays[0][:, 2] = np.linspace(-30, -20, 20)  # far below: off-screen for both cameras
    outs, grads = warp_render_and_grad(arrays, V, Ks, "cpu", bg=np.array([0.2, 0.4, 0.6]))
    np.testing.assert_allclose(outs[0], np.broadcast_to([0.2, 0.4, 0.6], outs[0].shape),
                               atol=1e-7)
    assert (outs[1] == 0).all() and (outs[2] == 0).all()
    assert all((g == 0).all() for g in grads)


def test_set_worlds_resplits_the_gaussians():
    a0, a1 = make_scene(30, 12), make_scene(30, 13)
    V, Ks = make_cams(W, H)
    joint = [np.concatenate([x, y]) for x, y in zip(a0, a1)]
    r = Rasterizer(60, 2, W, H, device="cpu", world_offsets=[0, 30, 60], cam_world=[0, 0])
    r.set_cameras(V, Ks)
    ins = [wp.array(a, dtype=t, device="cpu")
           for a, t in zip(joint, (wp.vec3, wp.vec4, wp.vec3, wp.float32, wp.vec3))]
    first = r.forward(*ins)[0].numpy().copy()
    r.set_worlds([0, 30, 60], [1, 1])
    second = r.forward(*ins)[0].numpy()
    for arrs, img in ((a0, first), (a1, second)):
        ref = reference_render_and_grad(arrs, V, Ks)[0][0]
        np.testing.assert_allclose(img.reshape(ref.shape), ref, atol=5e-5)
    with pytest.raises(RasterizerError, match="at most 30"):
        r.set_worlds([0, 10, 60], [0, 1])

"""Appearance fitted to the cameras: the twin's Gaussians optimised through its own rasterizer.

Starting from the twin's procedural Gaussians (``render/gaussians.py``) posed as the capture
saw the cell (bodies at their scene poses, the arm at ``robot_q``), Adam minimises
L1 + ``ssim_weight`` * D-SSIM between the renders and the training views:

* each masked body: mean offsets (bounded, body frame, so they follow the pose), log-scales,
  rotations, opacity and colour logits;
* the table: scales, opacity and colour logits;
* the robot links and the pusher: colour logits; with views of the arm at two or more poses
  (each view's ``robot_q``, else ``AppearanceOptions.robot_q``), which show each link from
  several sides, also their mean offsets, log-scales, rotations and opacity, in the link's
  frame, as for the bodies (``fit_links``);
* the background: a sphere of Gaussians around the cell (world frame, colours fitted). A
  per-view background image would fit the training views exactly but says nothing about any
  other camera, and the twin's renderers would need a new input; Gaussians are one more
  static part that every renderer (daemon, correction, eval) already draws, and the
  correction then also compares the pixels beyond the table.

The result is one :class:`~..render.gaussians.PartAppearance` per part (body frame), written
with :func:`~..render.gaussians.save_appearance` and named by the scene's ``appearance`` field.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

from ..render.gaussians import (
    GaussianDensity,
    PartAppearance,
    SceneGaussians,
    build_scene_gaussians,
    quat_z_to,
)
from ..scene import Scene
from ..views import raster_intrinsics
from .capture import Capture, CaptureError

BACKGROUND = "background"


@dataclass
class AppearanceOptions:
    """Settings of a fit; lengths in metres."""

    iters: int = 300
    holdout: list[str] = field(default_factory=list)  # views never trained on (reported)
    robot_q: np.ndarray | None = None  # the arm's joints where a view names none; None: q_init
    # fit the links' shapes too (offsets, scales, rotations, opacity): None = when the views
    # show the arm at two or more poses (one pose shows each link from one side only)
    fit_links: bool | None = None
    ssim_weight: float = 0.2
    max_offset: float = 0.003  # how far a body Gaussian's mean may move from its start
    lr_color: float = 0.05  # Adam steps (colour/opacity logits, log-scales, ...)
    lr_mean: float = 3e-4
    lr_scale: float = 0.02
    lr_quat: float = 0.01
    lr_opacity: float = 0.05
    min_weight: float = 0.5  # pixels of weight a Gaussian needs in the training views
    backdrop_radius: float = 3.0  # the background sphere, centred on the table
    backdrop_spacing: float = 0.15
    density: GaussianDensity = field(default_factory=GaussianDensity)
    seed: int = 0
    progress: bool = True  # a progress bar on stderr
    device: str = "cpu"  # torch device ("cuda" runs the same code on the GPU)
    # torch CPU threads during the fit: on a shared machine two spinning threads made the
    # small per-pixel ops 300x slower than one; None keeps torch's setting
    cpu_threads: int | None = 1

    def check(self) -> None:
        """Raise CaptureError naming the first setting out of range."""
        for k in ("ssim_weight", "max_offset", "lr_color", "lr_mean", "lr_scale", "lr_quat",
                  "lr_opacity", "backdrop_radius", "backdrop_spacing"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v >= 0) or (v == 0 and k.startswith("backdrop")):
                raise CaptureError(f"appearance.{k}: must be a finite number >= 0 (> 0 for "
                                   f"the backdrop), got {v}")
        if not isinstance(self.iters, int) or self.iters < 0:
            raise CaptureError(f"appearance.iters: must be an integer >= 0, got {self.iters}")
        self.density.check()


@dataclass
class AppearanceFit:
    """What a fit produced: the parts' Gaussians and how the renders compare with the views."""

    parts: dict[str, PartAppearance]
    train: list[str]
    holdout: list[str]
    psnr_before: dict[str, float]  # procedural Gaussians (the daemon's grey background)
    psnr_after: dict[str, float]
    # the PSNR over the pixels showing Gaussians some training view shows (what a held-out
    # view can be expected to match), and the fraction of the image they cover
    psnr_seen: dict[str, float]
    seen_fraction: dict[str, float]
    views: dict[str, np.ndarray]  # view name -> (H, W, 3) uint8, as captured
    before: dict[str, np.ndarray]  # view name -> procedural render, uint8
    after: dict[str, np.ndarray]  # view name -> fitted render, uint8
    loss: list[float]  # training loss per iteration
    shown: dict[str, float]  # part -> fraction of its Gaussians the training views show
    links_fitted: bool = False  # the links' shapes were fitted (views at several arm poses)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two uint8 (or [0, 1] float) images."""
    a, b = _unit(a), _unit(b)
    mse = float(np.mean((a - b) ** 2))
    return float("inf") if mse == 0 else 10.0 * math.log10(1.0 / mse)


def _unit(img: np.ndarray) -> np.ndarray:
    return img.astype(np.float64) / 255.0 if img.dtype == np.uint8 else img.astype(np.float64)


def sample_backdrop(center: np.ndarray, radius: float, spacing: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Points on a sphere (Fibonacci lattice, one per ``spacing``^2) and inward normals."""
    n = max(32, int(round(4 * math.pi * radius**2 / spacing**2)))
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    th = math.pi * (1 + 5**0.5) * i
    unit = np.column_stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)])
    return np.asarray(center, np.float64) + radius * unit, -unit


def twin_poses(scene: Scene, model: mujoco.MjModel, idx, robot_q: np.ndarray | None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Every body's world position (nbody, 3) and quaternion (nbody, 4): the scene's bodies
    at their scene poses, the arm at ``robot_q`` (default: the scene's q_init)."""
    d = mujoco.MjData(model)
    q = scene.robot.q_init if robot_q is None else np.asarray(robot_q, np.float64)
    if q.shape != (7,) or not np.isfinite(q).all():
        raise CaptureError(f"robot_q: need 7 finite joint angles, got {q.shape}")
    d.qpos[idx.arm_qpos] = q
    for b, a in zip(scene.bodies, idx.body_qpos):
        d.qpos[a:a + 3] = b.init.pos
        d.qpos[a + 3:a + 7] = b.init.quat
    mujoco.mj_kinematics(model, d)
    return d.xpos.copy(), d.xquat.copy()


def with_backdrop(g: SceneGaussians, center: np.ndarray, radius: float, spacing: float,
                  dens: GaussianDensity) -> SceneGaussians:
    """``g`` with a ``background`` part (world frame, mid grey) unless it has one."""
    if BACKGROUND in g.parts:
        return g
    p, n = sample_backdrop(center, radius, spacing)
    # wider than the bodies' disks: the sphere must be opaque, or each renderer's own
    # background colour (the daemon's grey, the correction's black) would leak through
    sig = spacing
    k = len(p)
    parts = dict(g.parts)
    parts[BACKGROUND] = slice(len(g), len(g) + k)
    return SceneGaussians(
        body=np.concatenate([g.body, np.zeros(k, np.int32)]),
        mean=np.concatenate([g.mean, p]), quat=np.concatenate([g.quat, quat_z_to(n)]),
        scale=np.concatenate([g.scale, np.tile([sig, sig, sig * dens.thin_ratio], (k, 1))]),
        opacity=np.concatenate([g.opacity, np.full(k, dens.opacity)]),
        color=np.concatenate([g.color, np.full((k, 3), 0.5)]), parts=parts)


def _backdrop_colors(pts: np.ndarray, views, beyond) -> np.ndarray:
    """Start colours of backdrop Gaussians at ``pts``: the mean of the pixels they project
    to where the view sees past the twin's other Gaussians (``beyond`` (H, W) masks); those
    no view shows get the mean of every such pixel, not a colour that stands out."""
    acc, cnt = np.zeros((len(pts), 3)), np.zeros(len(pts))
    seen = [v.rgb[m].astype(np.float64) / 255.0 for v, m in zip(views, beyond)]
    seen = np.concatenate(seen) if seen else np.zeros((0, 3))
    fill = seen.mean(axis=0) if len(seen) else np.full(3, 0.5)
    for v, m in zip(views, beyond):
        uv, z = v.project(pts)
        W, H = v.size
        u, w = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
        ok = (z > 0) & (u >= 0) & (u < W) & (w >= 0) & (w < H)
        ok[ok] &= m[w[ok], u[ok]]
        acc[ok] += v.rgb[w[ok], u[ok]].astype(np.float64) / 255.0
        cnt[ok] += 1
    out = np.tile(fill, (len(pts), 1))
    hit = cnt > 0
    out[hit] = acc[hit] / cnt[hit, None]
    return out


def fill_unseen(g: SceneGaussians, color: np.ndarray, shown: np.ndarray, k: int = 4,
                normal_cost: float = 0.02) -> np.ndarray:
    """Colours with each part's unseen Gaussians (the table under the block, a link's far
    side) given the mean colour of the ``k`` nearest shown ones of that part, nearness
    counting a turned normal as ``normal_cost`` metres: once the block moves, the table it
    hid must not show the procedural colour as a ghost of it. The background keeps its own
    fill (see :func:`_backdrop_colors`)."""
    from realissim.protocol.poses import quat_rotate

    out = color.copy()
    normal = quat_rotate(g.quat, np.array([0.0, 0.0, 1.0]))
    for name, sl in g.parts.items():
        if name == BACKGROUND:
            continue
        idx = np.arange(sl.start, sl.stop)
        s, u = idx[shown[idx]], idx[~shown[idx]]
        if len(s) == 0 or len(u) == 0:
            continue
        kk = min(k, len(s))
        for c in range(0, len(u), 512):
            uc = u[c:c + 512]
            cost = np.linalg.norm(g.mean[uc, None] - g.mean[None, s], axis=2)
            cost += normal_cost * (1.0 - normal[uc] @ normal[s].T)
            near = np.argpartition(cost, kk - 1, axis=1)[:, :kk]
            out[uc] = color[s[near]].mean(axis=1)
    return out


# ---------------------------------------------------------------- torch helpers
def _qmul(a, b):
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    import torch

    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], -1)


def _qrot(q, v):
    import torch

    u, w = q[..., 1:], q[..., :1]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def _logit(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.02, 0.98)
    return np.log(x / (1 - x))


def _ssim(a, b):
    """Mean SSIM of (H, W, 3) images in [0, 1] (11-px Gaussian window, sigma 1.5, separable)."""
    import torch
    import torch.nn.functional as F

    x = torch.arange(11, dtype=a.dtype, device=a.device) - 5
    w1 = torch.exp(-x**2 / (2 * 1.5**2))
    w1 = w1 / w1.sum()
    # the five blurred maps of both images as 15 channels of one separable convolution
    A, B = a.permute(2, 0, 1), b.permute(2, 0, 1)
    stack = torch.cat([A, B, A * A, B * B, A * B])[None]
    k = stack.shape[1]
    f = F.conv2d(stack, w1.view(1, 1, 1, 11).expand(k, 1, 1, 11), groups=k)
    f = F.conv2d(f, w1.view(1, 1, 11, 1).expand(k, 1, 11, 1), groups=k)[0]
    mu_a, mu_b, aa, bb, ab = f.split(3)
    saa, sbb, sab = aa - mu_a**2, bb - mu_b**2, ab - mu_a * mu_b
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mu_a * mu_b + c1) * (2 * sab + c2)) / ((mu_a**2 + mu_b**2 + c1) * (saa + sbb + c2))
    return s.mean()


class _Progress:
    """A one-line progress bar on stderr."""

    def __init__(self, total: int, on: bool):
        self.total, self.on, self.t0 = total, on and total > 0, time.monotonic()

    def update(self, i: int, loss: float) -> None:
        if not self.on:
            return
        frac = (i + 1) / self.total
        el = time.monotonic() - self.t0
        bar = "#" * int(30 * frac)
        sys.stderr.write(f"\rappearance [{bar:<30}] {i + 1}/{self.total} loss {loss:.4f} "
                         f"{el:.0f}s/{el / frac:.0f}s")
        if i + 1 == self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


# ---------------------------------------------------------------- the fit
def fit_appearance(capture: Capture, scene: Scene, opts: AppearanceOptions | None = None
                   ) -> AppearanceFit:
    """Fit the Gaussians of ``scene`` (posed as in the capture) to the capture's views."""
    import torch

    opts = opts or AppearanceOptions()
    prev = torch.get_num_threads()
    if opts.cpu_threads:
        torch.set_num_threads(opts.cpu_threads)
    try:
        return _fit(capture, scene, opts)
    finally:
        torch.set_num_threads(prev)


def _fit(capture: Capture, scene: Scene, opts: AppearanceOptions) -> AppearanceFit:
    import torch

    from ..physics.model import build_model
    from ..render.torch_op import rasterize_torch

    opts.check()
    capture.check()
    names = [v.name for v in capture.views]
    bad = [h for h in opts.holdout if h not in names]
    if bad:
        raise CaptureError(f"holdout: no view {bad} in the capture (views: {names})")
    train = [n for n in names if n not in opts.holdout]
    if not train:
        raise CaptureError("holdout: every view is held out, nothing to train on")
    body_names = [b.name for b in scene.bodies]
    fitted_bodies = [o for o in capture.objects if o in body_names]
    missing = [o for o in capture.objects if o not in body_names]
    if missing:
        raise CaptureError(f"capture masks objects {missing} the scene has no body for "
                           f"(bodies: {body_names})")

    torch.manual_seed(opts.seed)
    dev = torch.device(opts.device)
    model, idx = build_model(scene)
    g = build_scene_gaussians(scene, model, idx, opts.density)
    gr = scene.ground
    fresh_backdrop = BACKGROUND not in g.parts
    g = with_backdrop(g, np.array([*gr.center, gr.z]), opts.backdrop_radius,
                      opts.backdrop_spacing, opts.density)
    # each view's robot pose (the bodies rest at their scene poses in every view)
    qs = {v.name: opts.robot_q if v.robot_q is None else v.robot_q for v in capture.views}
    poses = {n: twin_poses(scene, model, idx, q) for n, q in qs.items()}
    distinct = {tuple(np.round(np.asarray(scene.robot.q_init if q is None else q), 4))
                for n, q in qs.items() if n in train}
    fit_links = len(distinct) >= 2 if opts.fit_links is None else bool(opts.fit_links)
    links = [n for n in g.parts if n not in ("table", BACKGROUND, *body_names)]

    def T(a):
        return torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32, device=dev)

    bpv = {n: (T(xp[g.body]), T(xq[g.body])) for n, (xp, xq) in poses.items()}
    # "geo": Gaussians with their scales and opacities fitted (the masked bodies, the table,
    # whose disks otherwise let a lattice of the background through, and the links when
    # several arm poses show them); of those the bodies' and links' also move and turn
    geo_parts = ["table", *fitted_bodies, *(links if fit_links else [])]
    geo = np.concatenate([np.arange(len(g))[g.parts[n]] for n in geo_parts])
    moves = T(np.isin(geo, np.arange(len(g))[g.parts["table"]], invert=True))
    fixed = np.setdiff1d(np.arange(len(g)), geo)
    gi, fi = torch.as_tensor(geo, device=dev), torch.as_tensor(fixed, device=dev)
    mean0, quat0 = T(g.mean), T(g.quat)
    # the Gaussians whose pose is not fitted are posed once per view
    fixed_pose = {n: (bp[fi] + _qrot(bq[fi], mean0[fi]), _qmul(bq[fi], quat0[fi]))
                  for n, (bp, bq) in bpv.items()}
    color_logit = T(_logit(g.color)).requires_grad_()
    off_raw = torch.zeros((len(geo), 3), device=dev, requires_grad=True)
    quat_g = quat0[gi].clone().requires_grad_()
    logscale_g = torch.log(T(g.scale[geo])).requires_grad_()
    op_logit_g = T(_logit(g.opacity[geo])).requires_grad_()
    scale_fixed, op_fixed = T(g.scale[fixed]), T(g.opacity[fixed])
    opt = torch.optim.Adam([
        {"params": [color_logit], "lr": opts.lr_color},
        {"params": [off_raw], "lr": opts.lr_mean},
        {"params": [quat_g], "lr": opts.lr_quat},
        {"params": [logscale_g], "lr": opts.lr_scale},
        {"params": [op_logit_g], "lr": opts.lr_opacity}])

    def local_offset():
        return opts.max_offset * torch.tanh(off_raw / max(opts.max_offset, 1e-9))

    def assemble(view: str):
        """Every Gaussian's world parameters as ``view`` saw the cell."""
        G = len(g)
        bp, bq = bpv[view]
        means_fixed, quats_fixed = fixed_pose[view]
        q = quat_g / torch.linalg.norm(quat_g, dim=1, keepdim=True)
        means = torch.zeros((G, 3), device=dev).index_put((fi,), means_fixed)
        quats = torch.zeros((G, 4), device=dev).index_put((fi,), quats_fixed)
        scales = torch.zeros((G, 3), device=dev).index_put((fi,), scale_fixed)
        ops = torch.zeros(G, device=dev).index_put((fi,), op_fixed)
        means = means.index_put((gi,), bp[gi] + _qrot(bq[gi], mean0[gi] + local_offset()))
        quats = quats.index_put((gi,), _qmul(bq[gi], q))
        scales = scales.index_put((gi,), torch.exp(logscale_g))
        ops = ops.index_put((gi,), torch.sigmoid(op_logit_g))
        return means, quats, scales, ops, torch.sigmoid(color_logit)

    views = {v.name: v for v in capture.views}
    cams = {n: (T(np.linalg.inv(v.T_world_cam))[None], T(raster_intrinsics(v.K))[None])
            for n, v in views.items()}
    obs = {n: T(v.rgb.astype(np.float32) / 255.0) for n, v in views.items()}
    black = torch.zeros(3, device=dev)

    def render(n, params, background=black):
        W, H = views[n].size
        rgb, _, _ = rasterize_torch(*params, *cams[n], W, H, background=background)
        return rgb[0]

    def to_u8(img) -> np.ndarray:
        return (img.detach().clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)

    bg_idx = np.arange(len(g))[g.parts[BACKGROUND]]
    with torch.no_grad():
        keep = torch.as_tensor(np.setdiff1d(np.arange(len(g)), bg_idx), device=dev)
        before, beyond = {}, {}
        for n in names:
            bp, bq = bpv[n]
            proc = (bp[keep] + _qrot(bq[keep], mean0[keep]), _qmul(bq[keep], quat0[keep]),
                    T(g.scale)[keep], T(g.opacity)[keep], T(g.color)[keep])
            W, H = views[n].size
            rgb, alpha, _ = rasterize_torch(*proc, *cams[n], W, H,
                                            background=torch.full((3,), 0.9, device=dev))
            before[n] = to_u8(rgb[0])
            beyond[n] = alpha.reshape(H, W).cpu().numpy() < 0.5  # the twin has nothing there
        if fresh_backdrop:
            color_logit[torch.as_tensor(bg_idx, device=dev)] = T(_logit(_backdrop_colors(
                g.mean[bg_idx], [views[n] for n in train], [beyond[n] for n in train])))

    # A Gaussian no training view shows (hidden behind the table, outside every image)
    # still gets a gradient through the last bit of transmittance, and Adam scales any
    # gradient up to a full step: such Gaussians keep their start values instead.
    seen, alone = torch.zeros(len(g), device=dev), torch.zeros(len(g), device=dev)
    for n in train:
        p = [a.detach() for a in assemble(n)]
        probe = p[4].clone().requires_grad_()
        render(n, (*p[:4], probe)).sum().backward()
        seen += probe.grad[:, 0]
        # each part by itself: what the view would show of it with nothing in front
        for sl in g.parts.values():
            ids = torch.arange(sl.start, sl.stop, device=dev)
            probe = p[4][ids].clone().requires_grad_()
            render(n, (*[a[ids] for a in p[:4]], probe)).sum().backward()
            alone[ids] += probe.grad[:, 0]
    shown = ((seen >= opts.min_weight) & (seen >= 0.25 * alone)).to(torch.float32)
    color_logit.register_hook(lambda gr: gr * shown[:, None])
    sg = shown[gi]
    for t in (off_raw, quat_g):
        t.register_hook(lambda gr: gr * (sg * moves)[:, None])
    logscale_g.register_hook(lambda gr: gr * sg[:, None])
    op_logit_g.register_hook(lambda gr: gr * sg)

    bar = _Progress(opts.iters, opts.progress)
    history = []
    for it in range(opts.iters):
        opt.zero_grad()
        loss = torch.zeros((), device=dev)
        for n in train:
            img = render(n, assemble(n))
            loss = loss + (img - obs[n]).abs().mean()
            if opts.ssim_weight > 0:
                loss = loss + opts.ssim_weight * (1 - _ssim(img, obs[n])) / 2
        loss = loss / len(train)
        loss.backward()
        opt.step()
        history.append(float(loss.detach()))
        bar.update(it, history[-1])

    with torch.no_grad():
        params = {n: assemble(n) for n in names}
        color = torch.sigmoid(color_logit).cpu().numpy().astype(np.float64)
        off = local_offset().cpu().numpy().astype(np.float64)
        q = (quat_g / torch.linalg.norm(quat_g, dim=1, keepdim=True)).cpu().numpy()
        sc = torch.exp(logscale_g).cpu().numpy().astype(np.float64)
        op = torch.sigmoid(op_logit_g).cpu().numpy().astype(np.float64)
        shown_np = shown.cpu().numpy() > 0
    mean, quat = g.mean.copy(), g.quat.copy()
    scale, opac = g.scale.copy(), g.opacity.copy()
    mean[geo] += off
    quat[geo], scale[geo], opac[geo] = q, sc, op
    color = fill_unseen(dataclasses.replace(g, mean=mean, quat=quat), color, shown_np)
    with torch.no_grad():
        # what the appearance file will hold
        after = {n: to_u8(render(n, (*params[n][:4], T(color)))) for n in names}
        # each pixel's share of Gaussians the training views show: render "shown" as colour
        cover = {n: render(n, (*params[n][:4], shown[:, None].expand(-1, 3)))[..., 0]
                 .cpu().numpy() > 0.5 for n in names}
    parts = {n: PartAppearance(mean[s], quat[s], scale[s], opac[s], color[s])
             for n, s in g.parts.items()}
    rgb = {n: v.rgb for n, v in views.items()}
    return AppearanceFit(parts=parts, train=train, holdout=list(opts.holdout),
                         psnr_before={n: psnr(before[n], rgb[n]) for n in names},
                         psnr_after={n: psnr(after[n], rgb[n]) for n in names},
                         psnr_seen={n: psnr(after[n][cover[n]], rgb[n][cover[n]])
                                    for n in names},
                         seen_fraction={n: float(cover[n].mean()) for n in names},
                         views=rgb, before=before, after=after, loss=history,
                         shown={n: float(shown_np[s].mean()) for n, s in g.parts.items()},
                         links_fitted=fit_links)

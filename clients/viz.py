"""realissim-viz: the Rerun dashboard of a twin, live over Zenoh or replayed from a recording.

    realissim-viz --connect tcp/127.0.0.1:7457 --twin twin       # live, serve the viewer
    realissim-viz --from demo.mcap --save demo.rrd                # recording -> .rrd file

Without ``--save`` the data is served over gRPC on 127.0.0.1 (``--bind`` to change)
and the URL to open with ``rerun`` is printed. The scene comes as the protocol's
``SceneDescription`` (the twin's ``scene`` queryable, or a recording's
``scene/description``); robot link poses come from q through
:mod:`realissim.policy.kinematics`; the twin's package is never imported. Every
input is guarded: a malformed or hostile message is noted in ``events`` and dropped.
Time: ``sim_time`` (the twin's clock, as a duration) on every entity.

Camera panes: a real camera shows its frames (``camera/<name>/rgb``), the twin's view of
it (``view/<name>``, rendered by twind's render worker with ``--renders on``) and their
blend; a virtual camera its ``render/<cam>``. What a camera itself shows is also drawn in
its frustum in the 3-D view (an image under its Pinhole entity). The robot is posed from
q with its link meshes: Rerun 0.41's URDF loader logs the Panda without resolving its
``package://`` meshes and with joints that would have to be re-posed per frame anyway.
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from realissim.policy.kinematics import LINKS, PandaKinematics, link_meshes
from realissim.protocol import (
    CameraFrame,
    CameraInfo,
    Event,
    Keys,
    ProtocolError,
    RobotMeasured,
    SceneDescription,
    State,
    Sync,
    Trajectory,
    request,
)
from realissim.protocol.cli import add_common, entry
from realissim.protocol.codec import decode
from realissim.protocol.poses import matrix_to_quat, quat_to_matrix
from realissim.protocol.recording import (
    LEGACY_TOPIC_SCENE_SOURCE,
    LEGACY_TOPIC_SCENE_STATIC,
    TOPIC_SCENE,
    RecordingError,
    ScanInfo,
    iter_messages,
)
from realissim.protocol.scene import CameraDescription
from realissim.protocol.session import add_session_args, session_from_args

log = logging.getLogger("realissim.viz")
APP_ID = "realissim"
TIMELINE = "sim_time"
DEFAULT_PORT = 9876
# sim times beyond this (about 30 years) are hostile or broken stamps, not a clock
MAX_SIM_TIME_S = 1e9
# Keys of a sync.cameras[<cam>] map that hold the photometric error, first match wins.
PHOTOMETRIC_KEYS = ("photometric_error", "loss", "error")
FORCE_ARROW_M_PER_N = 0.02  # 3-D wrench arrows: metres per newton

# Every entity path the dashboard logs (templates take link/body/cam/phase/field).
ENTITIES = {
    "scene_yaml": "scene/yaml",
    "table": "world/table",
    "robot": "world/robot",
    "link": "world/robot/{link}",
    "link_mesh": "world/robot/{link}/mesh",
    "pusher": "world/robot/{link}/pusher",
    "ee": "world/ee",
    "plan": "world/plan",
    "body": "world/bodies/{body}",
    "body_spheres": "world/bodies/{body}/spheres",
    "goal": "world/goals/{body}",
    "goal_spheres": "world/goals/{body}/spheres",
    "wrench_arrow": "world/wrench/{body}",
    "camera_3d": "world/cameras/{cam}",
    # under the camera's Pinhole: the 3-D view draws it in the frustum (the real frame
    # of a real camera, the render of a virtual one)
    "camera_3d_image": "world/cameras/{cam}/image",
    "camera_real": "camera/{cam}/real",
    "camera_twin": "camera/{cam}/twin",
    "camera_overlay": "camera/{cam}/overlay",
    "photometric_error": "metrics/photometric_error/{cam}",
    "camera_metric": "metrics/camera/{cam}/{field}",
    "wrench_force": "metrics/wrench/{body}/force",
    "wrench_torque": "metrics/wrench/{body}/torque",
    "tick_ms": "metrics/tick_ms",
    "phase_ms": "metrics/phase_ms/{phase}",
    "overruns": "metrics/overruns",
    "tracking_error": "metrics/follower/tracking_error",
    "progress": "metrics/policy/progress",
    "joint_q": "metrics/joints/q",
    "events": "events",
}


def entity(name: str, **kw: str) -> str:
    """The entity path of ``ENTITIES[name]`` with its placeholders filled."""
    return ENTITIES[name].format(**kw)


def _rgb(c: Any, alpha: float = 1.0) -> list[int]:
    c = np.clip(np.asarray(c, np.float64), 0, 1)
    return [int(round(v * 255)) for v in c[:3]] + [int(round(alpha * 255))]


def _xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    q = np.asarray(q_wxyz, np.float64)
    return np.array([q[1], q[2], q[3], q[0]])


def _quat_to_R(q_wxyz: np.ndarray) -> np.ndarray:
    return quat_to_matrix(q_wxyz)


def _R_to_xyzw(R: np.ndarray) -> np.ndarray:
    q = matrix_to_quat(R)
    return np.array([q[1], q[2], q[3], q[0]])


class PandaModel:
    """Link poses of the Franka from q in its base frame, and its collision meshes."""

    def __init__(self) -> None:
        self.kin = PandaKinematics()  # base frame: the dashboard places the base itself
        self.meshes = link_meshes()

    def poses(self, q: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Pose (position, rotation matrix) of every link in the robot base frame."""
        return self.kin.link_poses(q)


class Dashboard:
    """Turns protocol messages into Rerun entities; one method per message kind.

    ``t`` arguments are sim time in seconds; when omitted, a message's wall stamp is
    mapped onto sim time through the last state (live), else the last state's time.
    """

    def __init__(self, rec: rr.RecordingStream, robot: PandaModel | None = None,
                 image_hz: float = 10.0, state_hz: float = 0.0, meshes: bool = True):
        self.rec, self.robot = rec, robot
        self.image_period = 1.0 / image_hz if image_hz > 0 else 0.0
        self.state_period = 1.0 / state_hz if state_hz > 0 else 0.0
        self._last_state_t = -np.inf
        self.meshes = meshes
        self.scene: SceneDescription | None = None
        self.scene_yaml = ""
        self.sim_time = 0.0
        self.wall_minus_sim: float | None = None
        self.base_pos, self.base_R = np.zeros(3), np.eye(3)
        self.tool_tip = 0.10
        self.tool_link = "panda_hand"
        self.cam_cfg: dict[str, CameraDescription] = {}
        self._last_image: dict[str, float] = {}
        self._real: dict[str, np.ndarray] = {}
        self._twin: dict[str, np.ndarray] = {}
        self._body_com: dict[str, np.ndarray] = {}
        self._bodies_world: dict[str, np.ndarray] = {}  # centre of mass, for wrench arrows
        self.counts: dict[str, int] = {}
        self.rejected = 0

    # ------------------------------------------------------------ helpers
    def _at(self, t: float | None, stamp: float | None = None) -> float:
        if t is None:
            if stamp is not None and stamp > 0 and self.wall_minus_sim is not None:
                t = max(0.0, stamp - self.wall_minus_sim)
            else:
                t = self.sim_time
        if not _sane_time(t):
            # a hostile stamp (1e300 overflows rerun's int64 ns) lands at the current time
            t = self.sim_time if _sane_time(self.sim_time) else 0.0
        self.rec.set_time(TIMELINE, duration=float(t))
        return float(t)

    def _log(self, path: str, *args: Any, static: bool = False) -> None:
        self.rec.log(path, *args, static=static)

    def _count(self, kind: str) -> None:
        self.counts[kind] = self.counts.get(kind, 0) + 1

    # ------------------------------------------------------------ static scene
    def on_scene(self, scene: SceneDescription) -> None:
        """Log the static scene: table, robot meshes and pusher, bodies, goals, cameras."""
        if not isinstance(scene, SceneDescription):
            raise ProtocolError(f"scene: expected a SceneDescription, got {type(scene).__name__}")
        self.scene, self.scene_yaml = scene, scene.scene_yaml or self.scene_yaml
        self._count("scene")
        if self.scene_yaml:
            self._log(entity("scene_yaml"),
                      rr.TextDocument(self.scene_yaml, media_type="text/yaml"), static=True)
        g = scene.ground
        self._log(entity("table"), rr.Boxes3D(centers=[[0, 0, g.z - 0.005]],
                                              half_sizes=[[g.size[0], g.size[1], 0.005]],
                                              colors=[_rgb(g.color)], fill_mode="solid"),
                  static=True)
        rb = scene.robot
        self.base_pos = np.asarray(rb.base.pos, np.float64)
        self.base_R = _quat_to_R(rb.base.quat)
        self._log(entity("robot"), rr.Transform3D(translation=self.base_pos,
                                                  quaternion=_R_to_xyzw(self.base_R)), static=True)
        tool = rb.tool
        self.tool_link = tool.link
        self.tool_tip = tool.tip_offset
        if self.tool_link in LINKS:
            self._log(entity("pusher", link=self.tool_link),
                      rr.Cylinders3D(lengths=[tool.length], radii=[tool.radius],
                                     centers=[[0, 0, tool.offset + tool.length / 2]],
                                     colors=[[60, 60, 60, 255]], fill_mode="solid"), static=True)
        if self.robot is not None and self.meshes:
            color = _rgb(rb.color)
            seen: dict[str, int] = {}
            for link, path, pos, quat in self.robot.meshes:
                k = seen[link] = seen.get(link, -1) + 1
                p = entity("link_mesh", link=link) + ("" if k == 0 else f"_{k}")
                self._log(p, rr.Transform3D(translation=pos, quaternion=quat), static=True)
                self._log(p, rr.Asset3D(path=path, albedo_factor=color), static=True)
        for b in scene.bodies:
            name = _chunk(b.name)
            radii = np.asarray(b.radii, np.float64)
            self._body_com[b.name] = np.asarray(b.com, np.float64)
            self._log(entity("body_spheres", body=name),
                      rr.Points3D(b.spheres, radii=radii, colors=[_rgb(b.color)]), static=True)
            self._log(entity("body", body=name), rr.Transform3D(
                translation=b.init.pos, quaternion=_xyzw(b.init.quat)))
            if b.goal is not None:
                self._log(entity("goal", body=name), rr.Transform3D(
                    translation=b.goal.pos, quaternion=_xyzw(b.goal.quat)), static=True)
                self._log(entity("goal_spheres", body=name),
                          rr.Points3D(b.spheres, radii=radii, colors=[[40, 200, 60, 90]]),
                          static=True)
        for c in scene.cameras:
            self.on_camera(c)

    def on_camera(self, cam: CameraDescription) -> None:
        """A camera's frustum: pinhole K and size; its pose (static, or per state if attached)."""
        self.cam_cfg[cam.name] = cam
        path = entity("camera_3d", cam=_chunk(cam.name))
        self._log(path, rr.Pinhole(image_from_camera=cam.K, resolution=[cam.width, cam.height],
                                   camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1),
                  static=True)
        if not cam.attach:
            T = cam.T
            self._log(path, rr.Transform3D(translation=T[:3, 3], quaternion=_R_to_xyzw(T[:3, :3])),
                      static=True)

    def on_camera_info(self, name: str, info: CameraInfo) -> None:
        """A grabber's intrinsics and pose replace the scene's for that camera."""
        old = self.cam_cfg.get(name)
        self.on_camera(CameraDescription(name, True if old is None else old.real, info.width,
                                         info.height, info.K, info.T_world_cam, "",
                                         10.0 if old is None else old.rate))

    # ------------------------------------------------------------ per tick
    def on_state(self, s: State, t: float | None = None) -> None:
        """Robot links from q (Pinocchio), bodies, tool tip, progress, joint series."""
        t = s.sim_time if t is None else float(t)
        if not _sane_time(t):
            raise ProtocolError(f"state: sim_time {t!r} is not a usable time")
        self._count("state")
        self.sim_time = t
        if s.wall_time > 0 and _sane_time(s.wall_time - s.sim_time):
            self.wall_minus_sim = s.wall_time - s.sim_time
        if self.state_period and self.sim_time - self._last_state_t < self.state_period - 1e-6:
            return  # decimated: a 60 Hz robot costs ~2 ms of logging per state
        self._last_state_t = self.sim_time
        self._at(self.sim_time)
        if self.robot is not None:
            poses = self.robot.poses(s.q)
            for link, (p, R) in poses.items():
                self._log(entity("link", link=link), rr.Transform3D(translation=p,
                                                                    quaternion=_R_to_xyzw(R)))
            self._attached_cameras(poses)
        for i, name in enumerate(s.bodies.names):
            self._log(entity("body", body=name), rr.Transform3D(
                translation=s.bodies.pos[i], quaternion=_xyzw(s.bodies.quat[i])))
            self._bodies_world[name] = s.bodies.pos[i] + _quat_to_R(s.bodies.quat[i]) @ \
                self._body_com.get(name, np.zeros(3))
        self._log(entity("ee"), rr.Points3D([s.ee_pos], radii=[0.006], colors=[[250, 200, 0, 255]]))
        self._log(entity("progress"), rr.Scalars([s.traj_progress]))
        self._log(entity("joint_q"), rr.Scalars(np.asarray(s.q, np.float64)))

    def _attached_cameras(self, poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        for name, cam in self.cam_cfg.items():
            link = cam.attach
            if not link or link not in poses:
                continue
            p, R = poses[link]
            T = cam.T
            Rw = self.base_R @ R @ T[:3, :3]
            pw = self.base_pos + self.base_R @ (p + R @ T[:3, 3])
            self._log(entity("camera_3d", cam=_chunk(name)), rr.Transform3D(translation=pw,
                                                                    quaternion=_R_to_xyzw(Rw)))

    def on_sync(self, s: Sync, t: float | None = None) -> None:
        """Tick timing, overruns, photometric error per camera, wrench per body."""
        self._count("sync")
        self._at(t, s.stamp)
        self._log(entity("tick_ms"), rr.Scalars([s.tick_ms]))
        self._log(entity("overruns"), rr.Scalars([float(s.overruns)]))
        for ph, ms in s.phases_ms.items():
            self._log(entity("phase_ms", phase=_chunk(ph)), rr.Scalars([ms]))
        for cam, d in s.cameras.items():
            if not isinstance(d, dict):
                continue
            cam = _chunk(cam)
            for k in PHOTOMETRIC_KEYS:
                if _is_num(d.get(k)):
                    self._log(entity("photometric_error", cam=cam), rr.Scalars([float(d[k])]))
                    break
            for k, v in d.items():
                if _is_num(v):
                    self._log(entity("camera_metric", cam=cam, field=_chunk(k)),
                              rr.Scalars([float(v)]))
        for body, w in s.wrenches.items():
            body = _chunk(body)
            self._log(entity("wrench_force", body=body), rr.Scalars(w[:3]))
            self._log(entity("wrench_torque", body=body), rr.Scalars(w[3:]))
            pos = self._bodies_world.get(body)
            if pos is not None:
                self._log(entity("wrench_arrow", body=body), rr.Arrows3D(
                    origins=[pos], vectors=[w[:3] * FORCE_ARROW_M_PER_N],
                    colors=[[230, 60, 230, 255]]))

    def on_frame(self, cam: str, f: CameraFrame, twin: bool, t: float | None = None) -> None:
        """A real camera frame or the twin's image of a camera (a virtual camera's render or
        the twin's view of a real one); a real frame and a twin image of one camera give
        the overlay blend, refreshed by whichever of the two arrives."""
        self._count("render" if twin else "camera")
        ts = self._at(t if t is not None else (f.sim_time if f.sim_time >= 0 else None), f.stamp)
        key = ("twin/" if twin else "real/") + cam
        if self.image_period and ts - self._last_image.get(key, -np.inf) < self.image_period:
            return
        self._last_image[key] = ts
        img = f.image()
        path = entity("camera_twin" if twin else "camera_real", cam=cam)
        logged = (rr.EncodedImage(contents=f.data, media_type="image/jpeg")
                  if f.encoding == "jpeg" else rr.Image(img))
        self._log(path, logged)
        cfg = self.cam_cfg.get(cam)
        real_cam = cfg.real if cfg is not None else not twin
        if cfg is not None and twin != real_cam and (cfg.width, cfg.height) == img.shape[1::-1]:
            # what the camera itself shows, drawn in its frustum in the 3-D view
            self._log(entity("camera_3d_image", cam=_chunk(cam)), logged)
        (self._twin if twin else self._real)[cam] = img
        other = self._real.get(cam) if twin else self._twin.get(cam)
        if other is not None and other.shape == img.shape:
            blend = ((img.astype(np.uint16) + other.astype(np.uint16)) // 2).astype(np.uint8)
            self._log(entity("camera_overlay", cam=cam), rr.Image(blend))

    def on_measured(self, m: RobotMeasured, t: float | None = None) -> None:
        """The follower's tracking error to the twin's q."""
        self._count("measured")
        self._at(t, m.stamp)
        self._log(entity("tracking_error"), rr.Scalars([m.tracking_error]))

    def on_event(self, e: Event, t: float | None = None) -> None:
        """Events as a text log (rejections, mode changes, warnings)."""
        self._count("event")
        self._at(t, e.stamp)
        level = {"debug": "DEBUG", "info": "INFO", "warning": "WARN", "error": "ERROR"}[e.level]
        src = f"[{e.source}] " if e.source else ""
        self._log(entity("events"), rr.TextLog(f"{src}{e.kind}: {e.reason}", level=level))

    def on_command(self, traj: Trajectory, t: float | None = None) -> None:
        """A trajectory: its waypoints' pusher-tip path in 3-D."""
        self._count("command")
        self._at(t)
        if self.robot is None:
            return
        tips = []
        for w in traj.waypoints:
            p, R = self.robot.poses(w[:7])[self.tool_link]
            tips.append(self.base_pos + self.base_R @ (p + R @ np.array([0, 0, self.tool_tip])))
        self._log(entity("plan"), rr.LineStrips3D([np.array(tips)], colors=[[0, 160, 255, 255]],
                                                   radii=[0.002]))

    def note(self, text: str, level: str = "INFO", t: float | None = None) -> None:
        """A line of the dashboard's own in the events log."""
        self._at(t)
        self._log(entity("events"), rr.TextLog(text, level=level))

    # ------------------------------------------------------------ dispatch
    def on_message(self, topic: str, payload: bytes, t: float | None = None) -> None:
        """Decode one message by its topic (key suffix or MCAP topic) and log it.

        Malformed messages are counted and noted in ``events``; nothing raises.
        """
        try:
            self._dispatch(topic, payload, t)
        except Exception as e:  # any input, however hostile, costs one message, not the viz
            self.rejected += 1
            if self.rejected <= 20 or self.rejected % 100 == 0:
                try:
                    self.note(f"viz: rejected {topic} ({self.rejected} so far): "
                              f"{type(e).__name__}: {e}", "WARN", t)
                except Exception:
                    log.warning("rejected %s: %s", topic, e)

    def _dispatch(self, topic: str, payload: bytes, t: float | None) -> None:
        parts = topic.split("/")
        if topic == "state":
            self.on_state(State.decode(payload), t)
        elif topic == "sync":
            self.on_sync(Sync.decode(payload), t)
        elif topic == "cmd/trajectory":
            self.on_command(Trajectory.decode(payload), t)
        elif topic == "robot/measured":
            self.on_measured(RobotMeasured.decode(payload), t)
        elif topic == "events":
            self.on_event(Event.decode(payload), t)
        elif parts[0] in ("render", "view") and len(parts) == 2:
            # render/<cam>: a virtual camera; view/<cam>: the twin's image of a real one
            self.on_frame(parts[1], CameraFrame.decode(payload), True, t)
        elif parts[0] == "camera" and len(parts) == 3 and parts[2] == "rgb":
            self.on_frame(parts[1], CameraFrame.decode(payload), False, t)
        elif parts[0] == "camera" and len(parts) == 3 and parts[2] == "info":
            self.on_camera_info(parts[1], CameraInfo.decode(payload))
        elif topic == TOPIC_SCENE:
            self.on_scene(SceneDescription.decode(payload))
        elif topic == LEGACY_TOPIC_SCENE_SOURCE:
            yaml_text = _map(payload).get("yaml", "")
            if not isinstance(yaml_text, str):
                raise ProtocolError("scene/source: field 'yaml' must be a string")
            self.scene_yaml = yaml_text
        elif topic == LEGACY_TOPIC_SCENE_STATIC:
            self.on_scene(SceneDescription.from_legacy_static(_map(payload), self.scene_yaml))
        elif topic in ("meta/start", "meta/end"):
            d = _map(payload)
            d.pop("v", None)
            self.note(f"recording {topic.split('/')[1]}: " + ", ".join(
                f"{k}={v}" for k, v in d.items() if not isinstance(v, dict | np.ndarray)), t=t)

    def blueprint(self) -> rrb.Blueprint:
        """3-D scene, camera views (real | twin | overlay per camera), time series."""
        cams = list(self.cam_cfg) or ["front"]
        real = [c for c in cams if c not in self.cam_cfg or self.cam_cfg[c].real]
        virtual = [c for c in cams if c not in real]
        rows = [rrb.Horizontal(*[rrb.Spatial2DView(origin=entity(k, cam=c), name=f"{c} {k[7:]}")
                                 for k in ("camera_real", "camera_twin", "camera_overlay")])
                for c in real]
        rows += [rrb.Horizontal(*[rrb.Spatial2DView(origin=entity("camera_twin", cam=c), name=c)
                                  for c in virtual])] if virtual else []
        return rrb.Blueprint(rrb.Horizontal(
            rrb.Vertical(rrb.Spatial3DView(origin="world", name="twin"),
                         rrb.TextLogView(origin=entity("events"), name="events")),
            rrb.Vertical(*rows, name="cameras"),
            rrb.Vertical(rrb.TimeSeriesView(origin="metrics/photometric_error", name="photometric"),
                         rrb.TimeSeriesView(origin="metrics/wrench", name="wrench"),
                         rrb.TimeSeriesView(origin="metrics", name="all metrics"))))


def _sane_time(t: Any) -> bool:
    return isinstance(t, int | float) and math.isfinite(t) and 0.0 <= t <= MAX_SIM_TIME_S


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v)


def _chunk(s: str) -> str:
    return rr.escape_entity_path_part(str(s))


def _map(payload: bytes) -> dict:
    d = decode(payload)
    if not isinstance(d, dict):
        raise ProtocolError("payload must be a map")
    return d


# ---------------------------------------------------------------- front ends
class Progress:
    """How far a replay is through its file: a bar on a terminal, else a line now and then."""

    def __init__(self, name: str, total_bytes: int, out: Any = None, every_s: float = 1.0):
        self.name, self.total = name, max(1, int(total_bytes))
        self.out = out if out is not None else sys.stderr
        self.every_s = every_s
        self.tty = bool(getattr(self.out, "isatty", lambda: False)())
        self._last = -math.inf
        self.lines = 0

    def update(self, done_bytes: int, messages: int, final: bool = False) -> None:
        """Report ``done_bytes`` of the file read and ``messages`` logged (rate-limited)."""
        now = time.monotonic()
        if not final and now - self._last < self.every_s:
            return
        self._last = now
        frac = 1.0 if final else min(1.0, max(0.0, done_bytes / self.total))
        width = 30
        bar = "#" * round(frac * width) + "." * (width - round(frac * width))
        text = f"realissim-viz: {self.name} [{bar}] {frac:4.0%} {messages} messages"
        if self.tty:
            self.out.write("\r" + text + ("\n" if final else ""))
        else:
            self.out.write(text + "\n")
        self.out.flush()
        self.lines += 1


def replay(path: str | Path, dash: Dashboard, progress: Progress | None = None) -> int:
    """Log a recording in file order at its recorded sim times; returns the message count."""
    info = ScanInfo()
    n = 0
    for m in iter_messages(path, info=info):
        dash.on_message(m.topic, m.data, m.t)
        n += 1
        if m.topic in (TOPIC_SCENE, LEGACY_TOPIC_SCENE_STATIC):
            dash.rec.send_blueprint(dash.blueprint())
        if progress is not None and m.chunk_offset >= 0:
            progress.update(m.chunk_offset, n)
    if progress is not None:
        progress.update(info.file_bytes, n, final=True)
    if not info.complete:
        dash.note(f"recording is truncated ({info.error or 'no footer'}); showed what was intact",
                  "WARN")
    return n


def query_scene(session: Any, keys: Keys, timeout: float = 2.0) -> SceneDescription | None:
    """Ask the twin's ``scene`` queryable once: its description, or None (logged why)."""
    try:
        ans = request(session, keys.scene, None, timeout)
        if not ans.get("ok", False):
            raise ProtocolError(f"the twin refused: {ans.get('reason', '?')}")
        return SceneDescription.from_wire(ans)
    except TimeoutError:
        return None
    except ProtocolError as e:
        log.warning("the twin's scene is unusable: %s", e)
        return None


def live(args: argparse.Namespace, dash: Dashboard, stop: threading.Event) -> int:
    """Subscribe to the twin and log until ``stop`` (or ``--duration``)."""
    keys = Keys(args.twin)
    session = session_from_args(args)
    inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=4096)
    prefix = keys.root + "/"
    dropped = [0]

    def on_sample(sample: Any) -> None:  # zenoh thread: only hand the bytes over
        try:
            inbox.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))
        except queue.Full:
            dropped[0] += 1

    subs = [session.declare_subscriber(k, on_sample) for k in (
        keys.state, keys.sync, keys.render_all, keys.view_all, keys.camera_rgb_all,
        keys.camera_info_all,
        keys.robot_measured, keys.events, keys.cmd_trajectory)]
    print(f"realissim-viz: subscribed to {prefix}*", flush=True)
    have_scene, next_query, n = False, 0.0, 0
    deadline = time.monotonic() + args.duration if args.duration else None
    try:
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            if not have_scene and time.monotonic() >= next_query:
                desc = query_scene(session, keys, timeout=1.0)
                next_query = time.monotonic() + 2.0
                if desc is not None:
                    dash.on_scene(desc)
                    dash.rec.send_blueprint(dash.blueprint())
                    print("realissim-viz: got the scene", flush=True)
                    have_scene = True
            try:
                key, payload = inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            if key.startswith(prefix):
                dash.on_message(key[len(prefix):], payload)
                n += 1
    finally:
        for s in subs:
            s.undeclare()
        session.close()
    if dropped[0]:
        log.warning("dropped %d messages (dashboard too slow)", dropped[0])
    return n


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options of realissim-viz."""
    p = argparse.ArgumentParser(prog="realissim-viz", description=__doc__.split("\n")[0])
    add_session_args(p)
    p.add_argument("--from", dest="source", metavar="FILE.mcap",
                   help="replay a recording instead of connecting to a twin")
    p.add_argument("--save", metavar="OUT.rrd", help="write an .rrd file instead of serving")
    p.add_argument("--bind", default="127.0.0.1",
                   help="address the gRPC server binds (default 127.0.0.1; 0.0.0.0 = all)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="gRPC server port")
    p.add_argument("--duration", type=float, default=0.0,
                   help="live: stop after this many seconds (0 = until Ctrl-C)")
    p.add_argument("--image-hz", type=float, default=10.0,
                   help="most images logged per camera per sim second (0 = all)")
    p.add_argument("--state-hz", type=float, default=0.0,
                   help="most robot/body poses logged per sim second (0 = every state)")
    p.add_argument("--no-meshes", action="store_true", help="draw link frames without meshes")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="--from: no progress on stderr")
    p.add_argument("-v", "--verbose", action="store_true")
    args = add_common(p).parse_args(argv)
    if args.state_hz < 0 or args.image_hz < 0:
        p.error("--state-hz and --image-hz must be >= 0")
    if not 0 < args.port < 65536:
        p.error("--port must be in 1..65535")
    if args.source and not Path(args.source).is_file():
        p.error(f"--from {args.source}: no such file")
    return args


@entry
def main(argv: list[str] | None = None) -> int:
    """Entry point of ``realissim-viz``."""
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    rec = rr.RecordingStream(APP_ID)
    if args.save:
        rec.set_sinks(rr.FileSink(args.save))
    else:
        rec.set_sinks(rr.GrpcServerSink(bind_ip=args.bind, port=args.port))
        # a viewer cannot connect to the wildcard address: print one it can use locally
        host = "127.0.0.1" if args.bind in ("0.0.0.0", "::") else args.bind
        print(f"realissim-viz: serving on {args.bind}:{args.port}; open it with\n"
              f"  rerun rerun+http://{host}:{args.port}/proxy", flush=True)
    dash = Dashboard(rec, PandaModel(), image_hz=args.image_hz, state_hz=args.state_hz,
                     meshes=not args.no_meshes)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        if args.source:
            prog = None if args.quiet else Progress(Path(args.source).name,
                                                    Path(args.source).stat().st_size)
            n = replay(args.source, dash, prog)
        else:
            n = live(args, dash, stop)
    except RecordingError as e:
        print(f"realissim-viz: {e}", file=sys.stderr)
        return 2
    print(f"realissim-viz: logged {n} messages ({dash.rejected} rejected)", flush=True)
    rec.flush()
    if not args.save and args.source:
        print("realissim-viz: serving the replay; Ctrl-C to stop", flush=True)
        while not stop.wait(0.5):
            pass
    if args.save:
        rec.flush()
        rec.disconnect()
        print(f"realissim-viz: wrote {args.save}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""realissim-camera: replay, opencv, realsense backends, drop-not-queue, reconnects, the CLI.

Real Zenoh sessions through a router on a free loopback port, the CLI as a real
subprocess, real MCAP recordings and real video files. The only doubles are of
hardware that is absent: a flaky camera device and a fake pyrealsense2 bus.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from realissim.clients.camera import main as camera_main
from realissim.clients.camera.base import CameraConfigError, CameraError, EndOfStream
from realissim.clients.camera.calib import Calibration, resolve_info, scale_K
from realissim.clients.camera.publisher import CameraWire, Grabber, GrabberConfig, encode_frame
from realissim.clients.camera.realsense import RealSenseSource
from realissim.clients.camera.replay import Pacer
from realissim.clients.camera.slot import LatestSlot
from realissim.protocol.keys import Keys
from realissim.protocol.messages import CameraFrame, CameraInfo, Event
from realissim.protocol.session import open_session
from realissim.twind.recording import Recorder
from realissim.twind.scene import load_scene

from . import camera_fake_realsense as fake_rs
from .conftest import Collector, free_port

CLI = [sys.executable, "-m", "realissim.clients.camera.main"]


# ---------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def router():
    """A Zenoh router on a free loopback port (what twind runs) and a client session on it."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    r = open_session("router", listen=[endpoint])
    s = open_session("client", connect=[endpoint])
    try:
        yield endpoint, s
    finally:
        s.close()
        r.close()


class Raw:
    """Subscribes a key expression and keeps (arrival, key, payload bytes)."""

    def __init__(self, session, key: str):
        self.items: list[tuple[float, str, bytes]] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._cb)

    def _cb(self, sample) -> None:
        with self.lock:
            self.items.append((time.monotonic(), str(sample.key_expr), sample.payload.to_bytes()))

    def snapshot(self) -> list[tuple[float, str, bytes]]:
        with self.lock:
            return list(self.items)

    def wait_count(self, n: int, timeout: float) -> list:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            items = self.snapshot()
            if len(items) >= n:
                return items
            time.sleep(0.01)
        raise AssertionError(f"{len(self.snapshot())} of {n} messages on {self.sub.key_expr} "
                             f"within {timeout} s")

    def close(self) -> None:
        self.sub.undeclare()


def wait_event(events: Collector, text: str, timeout: float = 10.0) -> Event:
    """The first event whose reason contains ``text``."""
    return events.wait_for(lambda e: text in e.reason, timeout)


class Proc:
    """realissim-camera as a subprocess; output goes to a file (a pipe could fill up)."""

    def __init__(self, tmp_path: Path, *args: str):
        self.log_path = tmp_path / f"camera-{time.monotonic_ns()}.log"
        self.log = open(self.log_path, "w")
        self.proc = subprocess.Popen([*CLI, *args], stdout=self.log, stderr=subprocess.STDOUT,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))

    def wait(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"realissim-camera still running after {timeout} s:\n"
                                 + self.output()) from None

    def output(self) -> str:
        self.log.flush()
        return self.log_path.read_text()[-4000:]

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.log.close()


def twin_name(tag: str) -> str:
    return f"cam{tag}{os.getpid() % 10000}"


# ---------------------------------------------------------------- replay
def write_recording(path: Path, rng: np.random.Generator) -> dict[str, list[bytes]]:
    """40 frames each of 'front' (rgb8) and 'left' (jpeg), irregular interleaved stamps."""
    scene = load_scene("pusht")
    frames: list[tuple[float, str, CameraFrame]] = []
    for cam, enc, seq0 in (("front", "rgb8", 100), ("left", "jpeg", 7)):
        t, seq = 1.9e9 + rng.uniform(0, 0.01), seq0
        for k in range(40):
            img = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
            f = CameraFrame.from_image(img, seq, t, sim_time=round(0.5 + k / 30, 6))
            if enc == "jpeg":
                ok, buf = cv2.imencode(".jpg", img[:, :, ::-1])
                f = CameraFrame(seq, t, 32, 24, buf.tobytes(), "jpeg", f.sim_time)
            frames.append((t, cam, f))
            t += rng.uniform(0.004, 0.045)  # irregular: 4..45 ms
            seq += int(rng.integers(1, 3))  # the grabber dropped some: seq has gaps
    frames.sort(key=lambda x: x[0])  # written in arrival order, cameras interleaved
    sent: dict[str, list[bytes]] = {"front": [], "left": []}
    with Recorder(path, scene, {"note": "camera replay test"}) as rec:
        for _, cam, f in frames:
            payload = f.encode()
            assert rec.write_frame(cam, payload, log_time=f.sim_time)
            sent[cam].append(payload)
    return sent


def test_replay_republishes_frame_for_frame(router, tmp_path):
    endpoint, s = router
    sent = write_recording(tmp_path / "demo.mcap", np.random.default_rng(3))
    stamps = {c: [CameraFrame.decode(p).stamp for p in ps] for c, ps in sent.items()}
    span = max(max(v) for v in stamps.values()) - min(min(v) for v in stamps.values())
    twin = twin_name("r")
    keys = Keys(twin)
    frames = Raw(s, keys.camera_rgb_all)
    infos = {c: Collector(s, keys.camera_info(c), CameraInfo.decode) for c in ("front", "left")}
    events = Collector(s, keys.events, Event.decode)
    p = Proc(tmp_path, "replay", "--recording", str(tmp_path / "demo.mcap"), "--twin", twin,
             "--connect", endpoint, "--wait-subscriber", "20")
    try:
        assert p.wait(60) == 0, p.output()
        got = frames.wait_count(80, 5)
        assert len(got) == 80, "replay published more frames than were recorded"
        for cam in ("front", "left"):
            mine = [(t, b) for t, k, b in got if k == keys.camera_rgb(cam)]
            # every frame, in order, byte for byte: seq, stamp and sim_time preserved
            assert [b for _, b in mine] == sent[cam]
            dec = [CameraFrame.decode(b) for _, b in mine]
            assert [f.stamp for f in dec] == stamps[cam]
            assert [f.seq for f in dec] == [CameraFrame.decode(x).seq for x in sent[cam]]
        # paced like the recording (speed 1): never faster, not much slower
        arrival = got[-1][0] - got[0][0]
        assert 0.9 * span <= arrival <= span + 1.5, (arrival, span)
        # intrinsics and extrinsics of the recorded scene's cameras
        scene = load_scene("pusht")
        for cam in ("front", "left"):
            info = infos[cam].wait_for(lambda i: True, 5)
            assert np.allclose(info.K, scene.camera(cam).K)
            assert np.allclose(info.T_world_cam, scene.camera(cam).T)
        done = wait_event(events, "replay of demo.mcap done")
        assert done.detail["published"] == 80 and not done.detail["stopped"]
    finally:
        p.close()
        for c in (frames, *infos.values(), events):
            c.close()

    # --speed 0: as fast as possible, still every frame in order
    frames = Raw(s, keys.camera_rgb_all)
    p = Proc(tmp_path, "replay", "--recording", str(tmp_path / "demo.mcap"), "--twin", twin,
             "--connect", endpoint, "--wait-subscriber", "20", "--speed", "0",
             "--camera", "left")
    try:
        assert p.wait(60) == 0, p.output()
        got = frames.wait_count(40, 5)
        time.sleep(0.2)
        got = frames.snapshot()
        assert [b for _, _, b in got] == sent["left"]  # only the chosen camera
        assert got[-1][0] - got[0][0] < 0.5 * span
    finally:
        p.close()
        frames.close()


def test_replay_sigterm_stops_cleanly(router, tmp_path):
    endpoint, s = router
    write_recording(tmp_path / "slow.mcap", np.random.default_rng(5))
    twin = twin_name("t")
    frames = Raw(s, Keys(twin).camera_rgb_all)
    events = Collector(s, Keys(twin).events, Event.decode)
    p = Proc(tmp_path, "replay", "--recording", str(tmp_path / "slow.mcap"), "--twin", twin,
             "--connect", endpoint, "--wait-subscriber", "20", "--speed", "0.05")
    try:
        frames.wait_count(2, 30)
        t0 = time.monotonic()
        p.proc.send_signal(signal.SIGTERM)
        assert p.wait(10) == 0, p.output()
        assert time.monotonic() - t0 < 5
        ev = wait_event(events, "replay of slow.mcap stopped")
        assert ev.detail["stopped"] and 2 <= ev.detail["published"] < 80
    finally:
        p.close()
        frames.close()
        events.close()


def test_pacer_follows_stamps():
    p = Pacer(speed=2.0, max_gap_s=0.5)
    t0 = p.due(100.0)
    assert p.due(100.2) == pytest.approx(t0 + 0.1)  # gaps halved at speed 2
    assert p.due(100.1) == pytest.approx(t0 + 0.1)  # an earlier stamp is due at once
    assert p.due(100.3) == pytest.approx(t0 + 0.15)  # measured from the newest stamp seen
    assert p.due(110.0) == pytest.approx(t0 + 0.4) and p.cut == 1  # a long pause is cut
    fast = Pacer(speed=0)
    a = fast.due(1.0)
    assert fast.due(50.0) == a
    with pytest.raises(ValueError, match="speed"):
        Pacer(speed=-1)


# ---------------------------------------------------------------- opencv
def write_video(path: Path, n: int, fps: float, w: int = 64, h: int = 48) -> list[np.ndarray]:
    """An MJPG .avi of ``n`` frames; frame k is a flat colour that encodes k."""
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert vw.isOpened()
    imgs = []
    for k in range(n):
        rgb = np.zeros((h, w, 3), np.uint8)
        rgb[..., 0] = 10 * k
        rgb[..., 1] = 200 - 5 * k
        rgb[: h // 2, :, 2] = 255  # top half blue: catches a BGR/RGB mix-up
        vw.write(rgb[:, :, ::-1].copy())
        imgs.append(rgb)
    vw.release()
    return imgs


def test_opencv_file_publishes_its_frames(router, tmp_path):
    endpoint, s = router
    imgs = write_video(tmp_path / "clip.avi", 20, 20.0)
    scene = load_scene("pusht")
    T = scene.camera("front").T
    (tmp_path / "calib.yaml").write_text(yaml.safe_dump(
        {"K": [100.0, 101.0, 31.5, 23.5], "T_world_cam": T.tolist(), "width": 64, "height": 48}))
    twin = twin_name("o")
    keys = Keys(twin)
    frames = Collector(s, keys.camera_rgb("front"), CameraFrame.decode)
    infos = Collector(s, keys.camera_info("front"), CameraInfo.decode)
    events = Collector(s, keys.events, Event.decode)
    p = Proc(tmp_path, "opencv", "--file", str(tmp_path / "clip.avi"), "--name", "front",
             "--twin", twin, "--connect", endpoint, "--calib", str(tmp_path / "calib.yaml"))
    try:
        assert p.wait(60) == 0, p.output()  # the end of the file ends the process
        # a frame the publisher had not taken when the next was read is replaced, not
        # queued (latest-only, as for a live camera), and counted: on a loaded machine
        # some are; every frame read is published or counted as dropped
        stats = wait_event(events, "stopped:").detail
        assert stats["captured"] == 20 and stats["published"] + stats["dropped"] == 20, stats
        frames.wait_for(lambda f: len(frames.snapshot()) >= stats["published"], 10)
        got = frames.snapshot()
        assert len(got) == stats["published"] >= 10, ([f.seq for f in got], stats)
        assert all((f.width, f.height, f.encoding) == (64, 48, "rgb8") for f in got)
        seqs = [f.seq for f in got]
        assert seqs == sorted(set(seqs)) and set(seqs) <= set(range(20))
        assert seqs[-1] == 19  # the last frame is never replaced
        for f in got:
            assert np.abs(f.image().astype(int) - imgs[f.seq]).mean() < 6  # MJPG is lossy
        span = (got[-1].seq - got[0].seq) / 20
        # paced at the file's 20 fps
        assert 0.8 * span <= got[-1].stamp - got[0].stamp <= span + 0.6
        info = infos.wait_for(lambda i: True, 5)
        assert (info.width, info.height) == (64, 48)
        assert np.allclose(info.K, [[100, 0, 31.5], [0, 101, 23.5], [0, 0, 1]])
        assert np.allclose(info.T_world_cam, T)
        wait_event(events, "end of file after 20 frames")
    finally:
        p.close()
        for c in (frames, infos, events):
            c.close()


def test_opencv_file_renamed_away_reconnects_and_sigint(router, tmp_path):
    endpoint, s = router
    video = tmp_path / "loop.avi"
    write_video(video, 8, 25.0)
    twin = twin_name("l")
    keys = Keys(twin)
    frames = Collector(s, keys.camera_rgb("cam1"), CameraFrame.decode)
    infos = Collector(s, keys.camera_info("cam1"), CameraInfo.decode)
    events = Collector(s, keys.events, Event.decode)
    p = Proc(tmp_path, "opencv", "--file", str(video), "--loop", "--name", "cam1", "--twin", twin,
             "--connect", endpoint, "--encoding", "jpeg", "--jpeg-quality", "80")
    try:
        frames.wait_for(lambda f: f.seq >= 10, 30)  # it looped once
        assert frames.latest().encoding == "jpeg" and frames.latest().image().shape == (48, 64, 3)
        alive = list(s.liveliness().get(keys.alive("camera", "cam1"), timeout=5))
        assert len(alive) == 1 and alive[0].ok is not None
        wait_event(events, "no extrinsics known")  # no --calib: it says so ...
        assert infos.snapshot() == []  # ... and publishes no info

        video.rename(tmp_path / "away.avi")  # "unplugged": the next loop cannot reopen it
        wait_event(events, "no such video file; closed it, reconnecting", 10)
        n_gone = len(frames.snapshot())
        time.sleep(1.0)
        assert len(frames.snapshot()) == n_gone  # nothing published while it is away
        (tmp_path / "away.avi").rename(video)
        back = wait_event(events, "is back after", 15)
        assert back.level == "info"
        frames.wait_for(lambda f: f.seq >= n_gone + 4, 10)
        seqs = [f.seq for f in frames.snapshot()]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # seq runs on across it

        p.proc.send_signal(signal.SIGINT)
        assert p.wait(10) == 0, p.output()
        wait_event(events, "cam1: stopped:", 5)
        time.sleep(0.3)
        assert list(s.liveliness().get(keys.alive("camera", "cam1"), timeout=2)) == []
    finally:
        p.close()
        for c in (frames, infos, events):
            c.close()


# ---------------------------------------------------------------- device doubles
class FlakyCamera:
    """A camera device that can be unplugged: what a real one does, enforced.

    While unplugged, ``read`` fails (like a V4L2 read on a vanished device) and
    ``open`` fails; opening an open device fails as "busy", reading a closed one fails.
    """

    name = "flaky:0"

    def __init__(self, fps: float = 100.0, w: int = 32, h: int = 24, limit: int | None = None,
                 noise: bool = False):
        self.fps, self.w, self.h, self.limit = fps, w, h, limit
        rng = np.random.default_rng(1)
        # noisy images (slow to JPEG-encode), made once so capture stays fast
        self._noise = [rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for _ in range(4)] \
            if noise else None
        self.plugged = True
        self.is_open = False
        self.opens = 0
        self.open_attempts: list[float] = []
        self.frames = 0
        self._next = 0.0

    def open(self) -> None:
        self.open_attempts.append(time.monotonic())
        if self.is_open:
            raise RuntimeError("device busy: opened twice without close")  # a grabber bug
        if not self.plugged:
            raise CameraError("no such device")
        self.is_open, self._next = True, time.monotonic()
        self.opens += 1

    def read(self):
        if not self.is_open:
            raise RuntimeError("read on a closed device")  # a grabber bug
        if not self.plugged:
            raise CameraError("read failed: device vanished")
        if self.limit is not None and self.frames >= self.limit:
            raise EndOfStream("burst over")
        if self.fps:
            now = time.monotonic()
            if self._next > now:
                time.sleep(self._next - now)
            self._next = max(self._next, now) + 1.0 / self.fps
        if self._noise is not None:
            img = self._noise[self.frames % len(self._noise)].copy()
        else:
            img = np.full((self.h, self.w, 3), self.frames % 256, np.uint8)
        self.frames += 1
        return img, time.time()

    def intrinsics(self):
        return np.array([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])

    def close(self) -> None:
        self.is_open = False


def client(endpoint: str, shm: bool = True):
    return open_session("client", connect=[endpoint], shm=shm)


def test_reconnect_after_a_failing_device(router, tmp_path):
    endpoint, s = router
    twin = twin_name("f")
    keys = Keys(twin)
    frames = Collector(s, keys.camera_rgb("flaky"), CameraFrame.decode)
    infos = Collector(s, keys.camera_info("flaky"), CameraInfo.decode)
    events = Collector(s, keys.events, Event.decode)
    pub = client(endpoint)
    cam = FlakyCamera(fps=100)
    T = np.eye(4)
    cfg = GrabberConfig("flaky", backoff_min_s=0.05, backoff_max_s=0.4, info_period_s=0.2,
                        calibration=Calibration(None, T))
    wire = CameraWire(pub, keys, ["flaky"], source="camera/flaky")
    g = Grabber(cam, wire, cfg).start()
    try:
        frames.wait_for(lambda f: f.seq >= 20, 10)
        info = infos.wait_for(lambda i: True, 5)  # the device's K, the calibration's T
        assert np.allclose(info.K, cam.intrinsics()) and (info.width, info.height) == (32, 24)

        cam.plugged = False
        wait_event(events, "read failed: device vanished; closed it, reconnecting")
        n_gone = len(frames.snapshot())
        time.sleep(1.0)
        assert len(frames.snapshot()) <= n_gone + 1  # at most the frame already in the slot
        tries = cam.open_attempts[1:]  # the failed reopen attempts so far
        assert len(tries) >= 3
        gaps = np.diff(tries)
        assert gaps[0] >= 0.04 and gaps[-1] > 1.5 * gaps[0]  # backing off
        assert max(gaps) <= 0.4 + 0.2  # but never longer than backoff_max_s
        cam.plugged = True
        wait_event(events, "flaky:0 is back after", 5)
        frames.wait_for(lambda f: f.seq >= n_gone + 20, 5)  # publishing again
        st = g.stop()
        assert st.read_failures == 1 and st.reconnects == 1 and cam.opens == 2
        assert st.open_failures == len(cam.open_attempts) - 2  # all but the two that worked
        assert not cam.is_open  # the grabber closed the device on its way out
        assert g.failure is None
        seqs = [f.seq for f in frames.snapshot()]
        assert seqs == sorted(seqs)
    finally:
        g.stop()
        wire.close()
        pub.close()
        for c in (frames, infos, events):
            c.close()


def test_config_error_in_the_device_stops_the_grabber(router):
    endpoint, s = router

    class Missing(FlakyCamera):
        def open(self) -> None:
            raise CameraConfigError("the backend library is missing")

    twin = twin_name("m")
    events = Collector(s, Keys(twin).events, Event.decode)
    pub = client(endpoint)
    wire = CameraWire(pub, Keys(twin), ["x"])
    g = Grabber(Missing(), wire, GrabberConfig("x")).start()
    try:
        assert g.done.wait(5)
        assert isinstance(g.failure, CameraConfigError)
        ev = wait_event(events, "the backend library is missing")
        assert ev.level == "error"
    finally:
        g.stop()
        wire.close()
        pub.close()
        events.close()


# ---------------------------------------------------------------- drop, not queue
def _burst(endpoint: str, congestion: str, tag: str) -> tuple:
    """A 200 Hz camera of 388 KB frames against a subscriber that takes 50 ms per frame.

    Without shared memory, as between two machines. Loopback buffers hold about 300
    such frames before a BLOCK publisher has to wait, so the burst is 600 frames.
    """
    twin = twin_name(tag)
    keys = Keys(twin)
    got: list[int] = []

    def slow(sample) -> None:
        got.append(len(sample.payload.to_bytes()))
        time.sleep(0.05)

    sub_session = client(endpoint, shm=False)
    sub = sub_session.declare_subscriber(keys.camera_rgb("burst"), slow)
    pub = client(endpoint, shm=False)
    wire = CameraWire(pub, keys, ["burst"], congestion=congestion)
    cam = FlakyCamera(fps=200, w=480, h=270, limit=600)
    g = Grabber(cam, wire, GrabberConfig("burst", log_period_s=0.5))
    pending_max = [0]
    t0 = time.monotonic()
    g.start()
    while not g.done.is_set() and time.monotonic() - t0 < 20:
        pending_max[0] = max(pending_max[0], g.slot.pending)
        time.sleep(0.002)
    capture_s = time.monotonic() - t0
    st = g.stop(timeout=10)
    slot = g.slot
    wire.close()
    pub.close()
    sub.undeclare()
    sub_session.close()
    return st, slot, capture_s, len(got), pending_max[0]


def test_publisher_drops_rather_than_queues(router):
    endpoint, _ = router
    st, slot, capture_s, received, pending = _burst(endpoint, "drop", "d")
    assert st.captured == 600
    assert capture_s < 600 / 200 + 2.0  # the camera was never held up by the network
    assert slot.puts == st.captured == slot.takes + slot.dropped + slot.pending
    assert pending <= 1 and slot.pending == 0  # one slot, never a queue
    assert st.published == slot.takes and st.dropped == slot.dropped
    assert st.put_s_max < 0.1  # put never waited for the slow subscriber
    assert st.published >= 0.8 * st.captured  # so the publisher kept up with the camera
    assert st.last_seq == 599  # the newest frame wins, not the oldest
    assert received < 0.5 * st.published  # the network dropped what the subscriber could not take

    # the same burst with CongestionControl.BLOCK: put blocks, so this setup does congest
    st_b, slot_b, capture_b, _, pending_b = _burst(endpoint, "block", "b")
    assert st_b.put_s_max > 0.1, "the slow subscriber did not congest the link"
    assert st_b.captured == 600 and capture_b < 600 / 200 + 2.0  # the slot shielded the camera
    assert slot_b.dropped > slot.dropped and pending_b <= 1


def test_drop_events_and_log_line(router):
    endpoint, s = router
    twin = twin_name("e")
    keys = Keys(twin)
    events = Collector(s, keys.events, Event.decode)
    pub = client(endpoint)
    wire = CameraWire(pub, keys, ["jp"])
    # JPEG at quality 100 of a noisy 640x480 frame takes longer than a 500 Hz camera's period
    cam = FlakyCamera(fps=500, w=640, h=480, limit=500, noise=True)
    g = Grabber(cam, wire, GrabberConfig("jp", encoding="jpeg", jpeg_quality=100,
                                         log_period_s=0.3))
    end = time.monotonic() + 10
    while not wire.events_matched() and time.monotonic() < end:
        time.sleep(0.01)  # the subscription must reach this session before the burst
    try:
        g.start()
        assert g.done.wait(20)
        g.stop()
        ev = wait_event(events, "(network or encoder slower than the camera)")
        assert ev.level == "warning" and ev.detail["dropped"] > 0
        final = wait_event(events, "jp: stopped:")
        assert final.detail["dropped"] == g.slot.dropped > 0
        assert final.detail["captured"] == 500
    finally:
        g.stop()
        wire.close()
        pub.close()
        events.close()


def test_latest_slot_semantics():
    slot: LatestSlot[int] = LatestSlot()
    assert slot.take(timeout=0.01) is None
    assert slot.put(1) is False and slot.put(2) is True  # 1 replaced: dropped
    assert slot.pending == 1 and slot.dropped == 1
    assert slot.take(0) == 2 and slot.take(0.01) is None
    t = threading.Thread(target=lambda: (time.sleep(0.05), slot.close()))
    t.start()
    t0 = time.monotonic()
    assert slot.take(timeout=5) is None and time.monotonic() - t0 < 2  # close wakes a taker
    t.join()


def test_encode_frame_and_calibration_helpers():
    img = np.random.default_rng(0).integers(0, 255, (30, 40, 3), dtype=np.uint8)
    f = CameraFrame.decode(encode_frame(img, 5, 12.5, "rgb8"))
    assert (f.seq, f.stamp, f.width, f.height) == (5, 12.5, 40, 30)
    assert np.array_equal(f.image(), img)
    smooth = np.zeros((30, 40, 3), np.uint8)
    smooth[..., 0] = 200
    j = CameraFrame.decode(encode_frame(smooth, 6, 13.0, "jpeg", 95))
    assert j.encoding == "jpeg" and np.abs(j.image().astype(int) - smooth).max() < 8

    info, why = resolve_info(Calibration(), np.eye(3), 40, 30)
    assert info is None and "no extrinsics" in why
    info, why = resolve_info(Calibration(T_world_cam=np.eye(4)), None, 40, 30)
    assert info is None and "no intrinsics" in why
    K = np.array([[100.0, 0, 19.5], [0, 100.0, 14.5], [0, 0, 1]])
    info, _ = resolve_info(Calibration(K, np.eye(4), 40, 30), None, 80, 60)
    assert np.allclose(info.K, scale_K(K, (40, 30), (80, 60)))
    assert np.allclose(info.K[:2, 2], [39.5, 29.5])  # the image centre stays the centre


# ---------------------------------------------------------------- realsense
def test_realsense_without_the_library_is_a_clear_error(tmp_path):
    r = subprocess.run([*CLI, "realsense", "--name", "front"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1
    assert "pyrealsense2" in r.stderr and "libusb-1.0-0" in r.stderr

    # installed but the system library is missing: what the real wheel's import says then
    pkg = tmp_path / "pyrealsense2"
    pkg.mkdir()
    (pkg / "__init__.py").write_text(
        "raise ImportError('libusb-1.0.so.0: cannot open shared object file: "
        "No such file or directory')\n")
    r = subprocess.run([*CLI, "realsense", "--name", "front"], capture_output=True, text=True,
                       timeout=60, env=dict(os.environ, PYTHONPATH=str(tmp_path)))
    assert r.returncode == 1
    assert "cannot load libusb-1.0" in r.stderr and "apt-get install libusb-1.0-0" in r.stderr


@pytest.fixture
def rs_bus(monkeypatch):
    fake_rs.reset()
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake_rs)
    yield fake_rs
    fake_rs.reset()


def test_realsense_backend_on_a_simulated_device(rs_bus):
    with pytest.raises(CameraError, match="no RealSense device connected"):
        RealSenseSource("111").open()
    dev = rs_bus.plug(rs_bus.FakeDevice("111"))
    rs_bus.plug(rs_bus.FakeDevice("222"))
    with pytest.raises(CameraConfigError, match="choose one with --serial"):
        RealSenseSource(None).open()
    with pytest.raises(CameraError, match="333: not connected"):
        RealSenseSource("333").open()
    with pytest.raises(CameraConfigError, match="no colour mode 1280x720 rgb8 at 30 fps"):
        RealSenseSource("111", 1280, 720, 30).open()

    src = RealSenseSource("111", 320, 240, 60, timeout_ms=200)
    src.open()
    other = RealSenseSource("111", 320, 240, 60)
    with pytest.raises(CameraError, match="busy"):
        other.open()  # one pipeline per device, as on the hardware
    K = src.intrinsics()
    assert K[0, 0] == 300.0 and K[0, 2] == pytest.approx(159.5)
    caps = [src.read() for _ in range(5)]
    # librealsense recycles the buffer: every image must still show its own frame
    assert [int(img[0, 0, 0]) for img, _ in caps] == [0, 1, 2, 3, 4]
    assert all(img.shape == (240, 320, 3) for img, _ in caps)
    stamps = [t for _, t in caps]
    assert abs(stamps[-1] - time.time()) < 1.0 and np.all(np.diff(stamps) > 0)

    rs_bus.unplug("111")
    t0 = time.monotonic()
    with pytest.raises(CameraError, match="no frame within 200 ms"):
        src.read()
    assert time.monotonic() - t0 >= 0.19
    src.close()
    with pytest.raises(CameraError, match="not connected"):
        src.open()
    rs_bus.plug(dev)
    src.open()
    img, _ = src.read()
    assert img.shape == (240, 320, 3)
    src.close()
    src.close()  # idempotent


def test_realsense_hardware_clock_stamps_use_host_time(rs_bus):
    rs_bus.plug(rs_bus.FakeDevice("9", domain="hardware_clock"))
    src = RealSenseSource("9", 320, 240, 60)
    src.open()
    try:
        before = time.time()
        _, t = src.read()
        assert before <= t <= time.time()  # not the device's 1234.5 ms counter
    finally:
        src.close()


# ---------------------------------------------------------------- bad options
@pytest.mark.parametrize("argv, message", [
    (["replay", "--recording", "/nonexistent.mcap"], "no such file"),
    (["replay", "--recording", __file__, "--speed", "-1"], "--speed must be >= 0"),
    (["opencv", "--device", "0"], "--name"),
    (["opencv", "--device", "0", "--name", "a/b"], "must match"),
    (["opencv", "--device", "0", "--name", "a", "--jpeg-quality", "0"], "--jpeg-quality"),
    (["opencv", "--device", "0", "--name", "a", "--encoding", "png"], "invalid choice"),
    (["opencv", "--device", "0", "--name", "a", "--intrinsics", "0", "1", "2", "3"],
     "focal lengths must be > 0"),
    (["opencv", "--device", "0", "--name", "a", "--loop"], "--loop applies to --file only"),
    (["opencv", "--file", "/nonexistent.avi", "--name", "a"], "no such file"),
    (["opencv", "--device", "0", "--file", "x.avi", "--name", "a"], "not allowed with"),
    (["opencv", "--device", "0", "--name", "a", "--calib", "/nonexistent.yaml"], "cannot read it"),
    (["opencv", "--device", "0", "--name", "a", "--twin", "x y"], "--twin"),
    (["realsense", "--name", "a", "--fps", "0"], "--fps must be >= 1"),
    (["webcam"], "invalid choice"),
    ([], "required"),
])
def test_bad_options_exit_2(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        camera_main.main(argv)
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_bad_calibration_and_recording_files_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"K": [100, 100, 10, 10], "T_world_cam": (2 * np.eye(4))
                                   .tolist()}))
    with pytest.raises(SystemExit) as e:
        camera_main.main(["opencv", "--device", "0", "--name", "a", "--calib", str(bad)])
    assert e.value.code == 2 and "not a proper rotation" in capsys.readouterr().err
    bad.write_text("K: [1, 2]\nfoo: 3\n")
    with pytest.raises(SystemExit):
        camera_main.main(["opencv", "--device", "0", "--name", "a", "--calib", str(bad)])
    assert "unknown keys ['foo']" in capsys.readouterr().err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    assert camera_main.main(["replay", "--recording", str(junk)]) == 2
    assert "replay:" in capsys.readouterr().err


def test_bad_option_exit_code_of_the_command(tmp_path):
    r = subprocess.run([*CLI, "opencv", "--file", str(tmp_path / "none.avi"), "--name", "x"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "none.avi: no such file" in r.stderr


# ---------------------------------------------------------------- calibration from the twin
def test_scene_calibration_is_asked_of_the_twin(daemon, tmp_path):
    """--calib twin / a scene name / a scene file: K, T and size come from the twin's scene
    queryable, so the grabber parses no scene and cannot disagree with the daemon."""
    from realissim.clients.camera.calib import (
        calibration_from_scene,
        calibration_from_twin,
        load_calibration,
    )
    from realissim.twind.describe import describe_scene

    scene = load_scene("pusht")
    scene_file = tmp_path / "my.yaml"
    scene_file.write_text(scene.source)
    for given in ("twin", "pusht", str(scene_file)):
        cal = load_calibration(given, "front")
        assert cal.from_twin and cal.K is None, given
    d, s = daemon
    got = calibration_from_twin(s, d.keys, "front", load_calibration("twin", "front"))
    front = scene.camera("front")
    assert np.array_equal(got.K, front.K) and np.array_equal(got.T_world_cam, front.T)
    assert (got.width, got.height) == (front.width, front.height) and not got.from_twin
    plain = Calibration(np.eye(3), None, 4, 4, "file")
    assert calibration_from_twin(s, d.keys, "front", plain) is plain  # files pass through
    with pytest.raises(CameraConfigError, match="has no camera 'nope'"):
        calibration_from_twin(s, d.keys, "nope", load_calibration("twin", "nope"))
    with pytest.raises(CameraConfigError, match="cannot get the twin's scene"):
        calibration_from_twin(s, Keys("nobody"), "front", load_calibration("twin", "front"),
                              timeout=0.5)
    desc = describe_scene(scene)
    desc.cameras[0].attach = "panda_hand"
    with pytest.raises(CameraConfigError, match="attached"):
        calibration_from_scene(desc, desc.cameras[0].name)

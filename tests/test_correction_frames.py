"""Frame ingest and freshness: decoded and validated off the tick, ages that keep counting."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from realissim.protocol.messages import CameraFrame, Event, ModeRequest, ProtocolError, State, Sync
from realissim.twind.correction import (
    Correction,
    Corrector,
    FrameStore,
    SimClock,
    VisualCorrector,
    WallClock,
    WorldView,
)
from realissim.twind.scene import load_scene, parse_scene, with_real_cameras
from realissim.twind.twin import Twin

from .conftest import Collector, Daemon

W, H = 96, 54
NOW = 1.7e9  # a wall-clock time for frames and arrivals


@pytest.fixture(scope="module")
def scene():
    return parse_scene(with_real_cameras(load_scene("pusht").source, W, H))


def picture(seed: int = 0) -> np.ndarray:
    """A smooth test image (JPEG keeps it close)."""
    y, x = np.mgrid[0:H, 0:W]
    img = np.stack([x * 255 // W, y * 255 // H, np.full_like(x, 40 * seed % 256)], -1)
    return img.astype(np.uint8)


def jpeg(img: np.ndarray, seq: int = 1, stamp: float = NOW, **kw) -> CameraFrame:
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[:, :, ::-1]))
    assert ok
    return CameraFrame(seq, stamp, img.shape[1], img.shape[0], buf.tobytes(), "jpeg", **kw)


def store() -> FrameStore:
    return FrameStore({"front": (W, H), "left": (W, H)}, virtual=["top"])


# ---------------------------------------------------------------- FrameStore
def test_jpeg_is_decoded_at_ingest():
    s = store()
    img = picture()
    f = s.accept("front", jpeg(img), NOW)
    assert f.encoding == "rgb8" and len(f.data) == W * H * 3
    ref = cv2.imdecode(np.frombuffer(jpeg(img).data, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    assert np.array_equal(f.image(), ref)
    assert s.latest()["front"] is f  # the tick gets the decoded frame


@pytest.mark.parametrize("data, why", [
    (b"\xff\xd8x", "not a decodable JPEG"),  # the frame from issue 12.1
    (b"", "not a decodable JPEG"),
    (b"garbage" * 100, "not a decodable JPEG"),
])
def test_bad_jpeg_is_rejected_with_a_reason_and_never_kept(data, why):
    s = store()
    good = s.accept("front", CameraFrame.from_image(picture(), 1, NOW), NOW)
    bad = CameraFrame(2, NOW + 0.01, W, H, data, "jpeg")
    with pytest.raises(ProtocolError, match=why):
        s.accept("front", bad, NOW + 0.01)
    assert s.latest() == {"front": good}


def test_jpeg_of_another_size_is_rejected():
    small = jpeg(np.zeros((10, 12, 3), np.uint8))
    lying = CameraFrame(1, NOW, W, H, small.data, "jpeg")  # claims 96x54
    with pytest.raises(ProtocolError, match="JPEG is 12x10, the frame says 96x54"):
        store().accept("front", lying, NOW)


def test_unknown_virtual_and_wrong_size_cameras_are_rejected():
    s = store()
    f = CameraFrame.from_image(picture(), 1, NOW)
    with pytest.raises(ProtocolError, match="unknown camera 'back'"):
        s.accept("back", f, NOW)
    with pytest.raises(ProtocolError, match="'top' is virtual"):
        s.accept("top", f, NOW)
    with pytest.raises(ProtocolError, match="frame is 12x10, camera 'front' is 96x54"):
        s.accept("front", CameraFrame.from_image(np.zeros((10, 12, 3), np.uint8), 1, NOW), NOW)
    assert s.latest() == {}


def test_future_stamp_is_rejected_and_later_real_frames_are_used():
    s = store()
    with pytest.raises(ProtocolError, match="ahead of its arrival"):
        s.accept("front", CameraFrame.from_image(picture(), 1, NOW + 3600.0), NOW)
    # within the bound it is accepted (clocks of two machines differ a little)
    s.accept("front", CameraFrame.from_image(picture(), 2, NOW + 0.4), NOW)
    # the real frames that follow are kept once they pass it: the camera is not locked out
    for k in range(1, 10):
        s.accept("front", CameraFrame.from_image(picture(), 2 + k, NOW + 0.1 * k), NOW + 0.1 * k)
    assert s.latest()["front"].seq == 11


def test_newest_stamp_wins_unless_the_source_clock_went_back():
    s = store()
    s.accept("front", CameraFrame.from_image(picture(), 5, NOW), NOW)
    s.accept("front", CameraFrame.from_image(picture(), 4, NOW - 0.03), NOW + 0.01)  # reordered
    assert s.latest()["front"].seq == 5
    # a restarted source stamps from an earlier clock: after the future bound it is taken
    s.accept("front", CameraFrame.from_image(picture(), 1, NOW - 100.0), NOW + 1.0)
    assert s.latest()["front"].seq == 1
    s.clear()
    assert s.latest() == {}


def test_store_is_safe_under_concurrent_ingest():
    s = store()
    n, threads = 200, 4

    def feed(t: int) -> None:
        for i in range(n):
            stamp = NOW + (i * threads + t) * 1e-3
            s.accept("front", CameraFrame.from_image(picture(), i * threads + t, stamp), stamp)
            s.latest()

    ts = [threading.Thread(target=feed, args=(t,)) for t in range(threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert s.latest()["front"].seq == n * threads - 1


def test_clocks():
    f = CameraFrame.from_image(picture(), 1, NOW, sim_time=2.0)
    assert WallClock().age(f, NOW + 0.25, 9.0) == pytest.approx(0.25)
    assert SimClock().age(f, NOW + 99.0, 2.5) == pytest.approx(0.5)
    # a frame of a world that does not stamp sim time is never fresh in lockstep
    assert SimClock().age(CameraFrame.from_image(picture(), 1, NOW), NOW, 2.5) == np.inf


# ---------------------------------------------------------------- through the corrector
def world(twin: Twin) -> WorldView:
    st = twin.physics.state()
    lp, lq = twin.physics.link_poses()
    return WorldView(twin.sim_time(), st.q[0], st.body_pos[0], st.body_quat[0],
                     st.body_linvel[0], st.body_angvel[0], lp[0], lq[0])


def test_visual_corrector_is_a_corrector(scene):
    twin = Twin(scene)
    c = VisualCorrector(scene, twin.physics.model, twin.physics.idx)
    assert isinstance(c, Corrector)


def test_age_keeps_growing_after_a_camera_stops(scene):
    now = [NOW]
    twin = Twin(scene, mode="online", clock=lambda: now[0])
    twin.corrector = VisualCorrector(scene, twin.physics.model, twin.physics.idx)
    real = [c.name for c in scene.cameras if c.real]
    ages = []
    for i in range(12):
        for name in real:
            if name != "front" or i < 3:  # front stops after three frames
                twin.apply_frame(name, CameraFrame.from_image(picture(i), i, now[0]))
        out = twin.tick({})
        ages.append(out.cameras["front"]["age_ms"])
        now[0] += 0.1
    assert ages[:3] == [0.0, 0.0, 0.0]
    assert all(b > a for a, b in zip(ages[2:], ages[3:])), ages  # never frozen
    assert ages[-1] == pytest.approx(900.0)
    assert out.cameras["front"]["used"] is False and out.cameras["left"]["used"] is True
    # offline and back keeps the frames (they pace lockstep): ages go on, a fresh frame acts
    twin.apply_mode(ModeRequest("offline"))
    twin.apply_mode(ModeRequest("online"))
    out = twin.tick({})
    assert out.cameras["front"]["age_ms"] == pytest.approx(1000.0)
    assert out.cameras["front"]["used"] is False and out.cameras["left"]["used"] is True
    # ... but only while fresh: once past stale_s nothing acts and no force is left
    now[0] += scene.correction.stale_s
    out = twin.tick({})
    assert not any(out.cameras[n]["used"] for n in real), out.cameras
    assert np.all(twin.wrench == 0)


def test_correct_never_raises_on_frame_content(scene):
    twin = Twin(scene, mode="online")
    c = VisualCorrector(scene, twin.physics.model, twin.physics.idx)
    now = time.time()
    frames = {  # what a FrameStore never lets through, handed to correct directly
        "front": jpeg(picture(), stamp=now),
        "left": CameraFrame(1, now, W, H, b"\x00" * 10, "rgb8"),
        "right": CameraFrame(1, now, W // 2, H, b"\x00" * (W // 2 * H * 3), "rgb8"),
    }
    out = c.correct(frames, world(twin), now)
    assert isinstance(out, Correction) and out.warning is None
    assert np.all(out.wrench == 0) and out.wrench.shape == (len(scene.bodies), 6)
    for name in frames:
        assert out.cameras[name]["used"] is False and "not decoded rgb8" in \
            out.cameras[name]["reason"]


def test_non_finite_estimate_is_a_warning_and_recovers(scene):
    twin = Twin(scene, mode="online")
    c = VisualCorrector(scene, twin.physics.model, twin.physics.idx)
    now = time.time()
    frames = {cam.name: CameraFrame.from_image(picture(), 1, now)
              for cam in scene.cameras if cam.real}
    bad = world(twin)
    bad.body_pos = bad.body_pos.copy()
    bad.body_pos[0] = np.nan
    out = c.correct(frames, bad, now)
    assert out.warning is not None and "non-finite" in out.warning
    assert np.all(out.wrench == 0) and c.estimate is None
    frames = {n: CameraFrame.from_image(picture(), 2, now) for n in frames}
    out = c.correct(frames, world(twin), now)
    assert out.warning is None and np.isfinite(out.wrench).all()
    assert c.estimate is not None and np.isfinite(c.estimate.com).all()


def test_lockstep_ages_frames_by_sim_time(scene):
    twin = Twin(scene, mode="online")
    c = VisualCorrector(scene, twin.physics.model, twin.physics.idx, clock=SimClock())
    for _ in range(60):
        twin.tick({})  # sim time 1 s
    w = world(twin)
    real = [cam.name for cam in scene.cameras if cam.real]
    # wall stamps an hour old do not matter in lockstep; the sim time the frame shows does
    frames = {n: CameraFrame.from_image(picture(), 1, NOW - 3600.0, sim_time=w.sim_time - 0.02)
              for n in real}
    frames["front"] = CameraFrame.from_image(picture(), 1, NOW, sim_time=w.sim_time - 0.7)
    out = c.correct(frames, w, NOW)
    assert out.cameras["front"]["age_ms"] == pytest.approx(700.0)
    assert out.cameras["front"]["used"] is False
    assert out.cameras["left"]["age_ms"] == pytest.approx(20.0) and out.cameras["left"]["used"]


# ---------------------------------------------------------------- through a real twind
def test_bad_jpeg_over_zenoh_is_rejected_and_state_keeps_its_rate(tmp_path):
    path = tmp_path / "small.yaml"
    path.write_text(with_real_cameras(load_scene("pusht").source, W, H))
    d = Daemon(scene=str(path))
    s = d.client()
    try:
        d.wait_ready(s)
        states = Collector(s, d.keys.state, State.decode)
        events = Collector(s, d.keys.events, Event.decode)
        syncs = Collector(s, d.keys.sync, Sync.decode)

        def rate(seconds: float = 2.0) -> float:
            a = states.wait_for(lambda m: True, 10).seq
            states.clear()
            time.sleep(seconds)
            b = states.latest()
            return 0.0 if b is None else (b.seq - a) / seconds

        before = rate()
        key = d.keys.camera_rgb("front")
        # the frame of issue 12.1: a JPEG that does not decode, stamped far in the future
        s.put(key, CameraFrame(1, 4e9, W, H, b"\xff\xd8x", "jpeg").encode())
        events.wait_for(lambda e: e.kind == "rejected" and "ahead of its arrival" in e.reason)
        s.put(key, CameraFrame(2, time.time(), W, H, b"\xff\xd8x", "jpeg").encode())
        events.wait_for(lambda e: e.kind == "rejected" and "not a decodable JPEG" in e.reason)
        after = rate()
        assert after >= 0.8 * before and before > 30, (before, after)
        # a real frame after them is used by the correction
        s.put(key, jpeg(picture(), 3, time.time()).encode())
        sync = syncs.wait_for(lambda x: x.cameras.get("front", {}).get("used"), 10)
        assert 0.0 <= sync.cameras["front"]["age_ms"] < 500.0
        assert not [e for e in events.snapshot() if e.kind == "error"]
    finally:
        s.close()
        assert d.stop() == 0
    assert "Traceback" not in d.output()

"""The follower's 1 kHz core: Ruckig toward the newest twin q, with safety stops.

A pure library: no clock, no session, no robot. Time comes in as ``now`` (seconds on
any monotonic clock), twin messages through :meth:`Follower.on_twin`, and each call
of :meth:`Follower.step` returns the joint command of the next 1 kHz cycle. The same
object runs on simulated time in tests and on wall time in the follower process.

Following is two stages: the 60 Hz twin samples become a smooth (C2) reference that
predicts the twin a few ticks ahead, and Ruckig tracks that reference under Franka's
(scaled) velocity, acceleration and jerk limits. Stops are Ruckig with a zero-velocity
target, each joint braking at its own limits; the slow move to a far twin q is Ruckig
point-to-point at low limits.

Statuses (``Follower.status``) are ``<state>`` or ``<state>:<reason>``:
``waiting``, ``slow_move``, ``following``, ``stopping:<reason>``, ``stopped:<reason>``
with reasons ``stale``, ``jump``, ``offline``, ``limit``, ``invalid``, ``far``,
``planner`` and ``shutdown``. Every change is queued as a :class:`StatusChange`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, fields

import numpy as np
import ruckig

from realissim.protocol.limits import DDDQ_MAX, DDQ_MAX, DOF, DQ_MAX, Q_MAX, Q_MIN
from realissim.protocol.messages import Q_TOLERANCE

log = logging.getLogger("realissim.follower")

WAITING, SLOW_MOVE, FOLLOWING, STOPPING, STOPPED = (
    "waiting", "slow_move", "following", "stopping", "stopped")
STALE, JUMP, OFFLINE, LIMIT, INVALID, FAR, PLANNER, SHUTDOWN = (
    "stale", "jump", "offline", "limit", "invalid", "far", "planner", "shutdown")
_MOVING = (SLOW_MOVE, FOLLOWING)
_REST_EPS = 1e-9  # rad/s, rad/s^2: Ruckig ends a stop at ~1e-17
# Largest velocity/acceleration/jerk scale: profiles sit exactly on the planner's limits
# (at scale 1.0 the fake reflexed within a second of an adversarial stream), and FCI
# extrapolates lost packets at constant acceleration, for which libfranka's own rate
# limiter keeps 3 packets' worth of velocity in reserve
MAX_SCALE = 0.9


class FollowerError(RuntimeError):
    """The core cannot produce a safe command (the stop planner itself failed)."""


@dataclass(frozen=True)
class FollowerConfig:
    """Limits and safety thresholds of the follower; scales are fractions of Franka's limits."""

    dt: float = 0.001  # s, libfranka's control period
    velocity_scale: float = 0.5
    acceleration_scale: float = 0.5
    jerk_scale: float = 0.5
    slow_scale: float = 0.1  # velocity and acceleration scale of the confirmed slow move
    stale_s: float = 0.1  # stop when the newest twin q is older than this
    jump_rad: float = 0.2  # stop when one twin tick moves a joint further than this
    resume_count: int = 5  # consecutive good twin messages needed to (re)engage
    near_rad: float = 0.05  # robot-to-twin distance (max over joints) allowed to engage
    limit_margin_rad: float = 0.01  # commanded q stays this far inside the joint limits
    extrapolate_s: float = 0.05  # follow the twin's velocity this long past its newest q
    horizon_s: float = 3.0 / 60.0  # s: smooth join from the reference to the twin's path
    tracking_gain: float = 40.0  # 1/s: position error fed back into the velocity target
    twin_period_s: float = 1.0 / 60.0  # assumed tick when a message has no sim_time

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"follower config '{f.name}' must be a finite number, got {v!r}")
        for name in ("velocity_scale", "acceleration_scale", "jerk_scale"):
            if not 0.0 < getattr(self, name) <= MAX_SCALE:
                raise ValueError(
                    f"follower config '{name}' must lie in (0, {MAX_SCALE}], got "
                    f"{getattr(self, name)}: Ruckig plans right up to the limits it is given and "
                    "Franka's reflexes trigger at its own, so the follower keeps at least "
                    f"{1 - MAX_SCALE:.0%} below them")
        if not 0.0 < self.slow_scale <= 1.0:
            raise ValueError(f"follower config 'slow_scale' must lie in (0, 1], "
                             f"got {self.slow_scale}")
        for name in ("dt", "stale_s", "jump_rad", "near_rad", "twin_period_s", "tracking_gain"):
            if getattr(self, name) <= 0:
                raise ValueError(f"follower config '{name}' must be > 0, got {getattr(self, name)}")
        for name in ("limit_margin_rad", "extrapolate_s", "horizon_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"follower config '{name}' must be >= 0, "
                                 f"got {getattr(self, name)}")
        if int(self.resume_count) != self.resume_count or self.resume_count < 1:
            raise ValueError(f"follower config 'resume_count' must be an integer >= 1, "
                             f"got {self.resume_count}")

    def limits(self, slow: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(velocity, acceleration, jerk) limits per joint used by the planner."""
        s = self.slow_scale if slow else 1.0
        return (DQ_MAX * self.velocity_scale * s, DDQ_MAX * self.acceleration_scale * s,
                DDDQ_MAX * self.jerk_scale)


def stop_time_bound(config: FollowerConfig) -> float:
    """Upper bound (s) on the time to brake to rest from any state within the limits.

    Worst case per joint: full velocity v and full acceleration a in the direction of
    motion. Ramping a to 0 takes a/j and adds a^2/2j of velocity; a jerk-limited
    trapezoid then removes v + a^2/2j in (v + a^2/2j)/a + a/j. Total v/a + 2.5 a/j.
    """
    v, a, j = config.limits()
    return float(np.max(v / a + 2.5 * a / j))


def _clip(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    # np.clip costs ~6 us a call through its dispatch layers; this is ~1 us (hot loop)
    return np.minimum(np.maximum(x, lo), hi)


def braking_distance(v: np.ndarray, a: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Conservative distance to stop from speed |v| at rest acceleration (jerk-limited)."""
    v = np.abs(v)
    return v * v / (2 * a) + v * a / j


def twin_derivatives(samples: list[tuple[np.ndarray, float]]) -> tuple[np.ndarray, np.ndarray]:
    """Twin joint velocity and acceleration at the newest of up to three (q, t) samples.

    The derivatives at the newest sample of the parabola through the last three (a
    line through two; zeros for one): second-order accurate, no look-ahead needed.
    """
    z = np.zeros(DOF)
    if len(samples) < 2:
        return z, z
    (q1, t1), (q0, t0) = samples[-2], samples[-1]
    d1 = (q0 - q1) / (t0 - t1)
    if len(samples) < 3:
        return d1, z
    q2, t2 = samples[-3]
    d2 = (q1 - q2) / (t1 - t2)
    f2 = (d1 - d2) / (t0 - t2)
    return d1 + f2 * (t0 - t1), 2.0 * f2


class _Segment:
    """C2 reference: a quintic from a start state to (p1, v1, a1) in T, then that parabola."""

    def __init__(self, q: np.ndarray):
        self.t0, self.T = 0.0, 0.0
        self.c = np.zeros((6, DOF))
        self.c[0] = q
        self.p1, self.v1, self.a1 = q.copy(), np.zeros(DOF), np.zeros(DOF)

    def join(self, t0: float, p0: np.ndarray, v0: np.ndarray, a0: np.ndarray,
             p1: np.ndarray, v1: np.ndarray, a1: np.ndarray, T: float) -> None:
        """Start a new segment at time t0 from state (p0, v0, a0)."""
        d = p1 - p0
        self.t0, self.T, self.p1, self.v1, self.a1 = t0, T, p1, v1, a1
        T2 = T * T
        self.c[0], self.c[1], self.c[2] = p0, v0, a0 / 2
        self.c[3] = (20 * d - (8 * v1 + 12 * v0) * T - (3 * a0 - a1) * T2) / (2 * T ** 3)
        self.c[4] = (-30 * d + (14 * v1 + 16 * v0) * T + (3 * a0 - 2 * a1) * T2) / (2 * T ** 4)
        self.c[5] = (12 * d - 6 * (v1 + v0) * T - (a0 - a1) * T2) / (2 * T ** 5)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference (position, velocity, acceleration) at time t >= t0."""
        s = max(0.0, t - self.t0)
        if s >= self.T:
            s -= self.T
            return (self.p1 + s * (self.v1 + 0.5 * s * self.a1), self.v1 + s * self.a1,
                    self.a1.copy())
        # one small matrix product instead of ~30 numpy calls on 7-vectors (hot loop)
        s2, s3 = s * s, s * s * s
        basis = np.array([[1.0, s, s2, s3, s3 * s, s3 * s2],
                          [0.0, 1.0, 2 * s, 3 * s2, 4 * s3, 5 * s3 * s],
                          [0.0, 0.0, 2.0, 6 * s, 12 * s2, 20 * s3]])
        pva = basis @ self.c
        return pva[0], pva[1], pva[2]


@dataclass(frozen=True)
class StatusChange:
    """One status transition with its reason, at follower time ``stamp``."""

    stamp: float
    previous: str
    status: str
    reason: str


class Follower:
    """Ruckig at 1 kHz toward the newest twin q, stopping safely when the stream misbehaves."""

    def __init__(self, q0: np.ndarray, config: FollowerConfig | None = None,
                 allow_slow_move: bool = False):
        self.cfg = config or FollowerConfig()
        q0 = np.asarray(q0, np.float64)
        if q0.shape != (DOF,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"robot q must be {DOF} finite numbers, got shape {q0.shape}")
        bad = np.flatnonzero((q0 < Q_MIN) | (q0 > Q_MAX))
        if bad.size:
            j = int(bad[0])
            raise ValueError(f"robot q joint {j + 1} = {q0[j]:.4f} rad is outside the Franka "
                             f"limit [{Q_MIN[j]:.4f}, {Q_MAX[j]:.4f}]")
        self.allow_slow_move = bool(allow_slow_move)
        m = self.cfg.limit_margin_rad
        # the band the planner aims into and the hard band its plans may not leave
        self._lo, self._hi = np.minimum(Q_MIN + m, q0), np.maximum(Q_MAX - m, q0)
        self._lo_hard = np.minimum(Q_MIN + 0.5 * m, q0)
        self._hi_hard = np.maximum(Q_MAX - 0.5 * m, q0)
        self._otg = ruckig.Ruckig(DOF, self.cfg.dt)
        self._inp = ruckig.InputParameter(DOF)
        self._out = ruckig.OutputParameter(DOF)
        self._inp.current_position = q0.tolist()
        self._inp.current_velocity = [0.0] * DOF
        self._inp.current_acceleration = [0.0] * DOF
        self._slow_limits = False
        self._apply_limits(slow=False)
        v, a, j = self.cfg.limits()
        v_eff = v + a * a / (2 * j)  # worst case: full speed, still accelerating
        d_max = v_eff * a / j + braking_distance(v_eff, a, j)
        self._safe_lo, self._safe_hi = self._lo_hard + d_max, self._hi_hard - d_max
        self.q = q0.copy()
        self.dq = np.zeros(DOF)
        self.ddq = np.zeros(DOF)
        self._state, self._reason = WAITING, ""
        self._events: list[StatusChange] = []
        self._started = False
        self._halted = False  # a shutdown stop never resumes
        self.cycles = 0
        # newest twin message (whatever it was) and newest usable target
        self._last_q: np.ndarray | None = None
        self._last_seq = -1
        self._last_arrival = -math.inf
        self.twin_q: np.ndarray | None = None
        self.twin_seq = -1
        self._target_v = np.zeros(DOF)
        self._target_a = np.zeros(DOF)
        self._target_arrival = -math.inf
        self._good: list[tuple[np.ndarray, float]] = []  # recent good (q, twin time)
        self._good_seq = -1
        self._new_sample = False
        self._rejoin = True  # the next reference segment starts from the command
        self._ref = _Segment(q0)
        self._p_last = q0.copy()  # the reference position at the previous cycle
        self._t_cmd = 0.0  # follower time of the newest command (self.q)
        self._streak = 0
        self.rejected = 0

    # ---------------------------------------------------------------- status
    @property
    def status(self) -> str:
        """``state`` or ``state:reason`` (see the module docstring)."""
        return f"{self._state}:{self._reason}" if self._reason else self._state

    @property
    def state(self) -> str:
        return self._state

    @property
    def at_rest(self) -> bool:
        """True when the commanded velocity and acceleration are zero."""
        return bool((np.abs(self.dq) < _REST_EPS).all() and (np.abs(self.ddq) < _REST_EPS).all())

    def pop_events(self) -> list[StatusChange]:
        """Status changes since the last call, oldest first."""
        ev, self._events = self._events, []
        return ev

    def _set(self, state: str, reason: str, text: str, now: float) -> None:
        prev = self.status
        self._state, self._reason = state, reason
        if self.status != prev:
            self._events.append(StatusChange(now, prev, self.status, text))

    def _begin_stop(self, reason: str, text: str, now: float) -> None:
        if self._state in _MOVING:
            self._set(STOPPING, reason, text, now)
        elif self._state == WAITING:
            self._set(STOPPED, reason, text, now)

    def request_stop(self, reason: str, text: str, now: float) -> None:
        """Stop for an outside reason (e.g. shutdown); a shutdown stop never resumes."""
        if reason == SHUTDOWN:
            self._halted = True
        if self._state in (STOPPING, STOPPED) and reason == SHUTDOWN:
            self._set(self._state, reason, text, now)
        else:
            self._begin_stop(reason, text, now)

    def tracking_error(self, q_measured: np.ndarray) -> float:
        """Largest joint distance (rad) from the measured q to the newest twin q (0 if none)."""
        if self.twin_q is None:
            return 0.0
        return float(np.max(np.abs(self.twin_q - np.asarray(q_measured, np.float64))))

    # ---------------------------------------------------------------- input
    def reject(self, text: str, now: float) -> None:
        """A twin message that could not be decoded: it breaks the stream like a bad target."""
        self.rejected += 1
        self._streak = 0
        self._begin_stop(INVALID, text, now)

    def on_twin(self, q: np.ndarray, seq: int, now: float, mode: str = "online",
                sim_time: float | None = None) -> None:
        """Take one twin ``robot/q`` message that arrived at follower time ``now``."""
        q = np.asarray(q, np.float64)
        if q.shape != (DOF,) or not np.all(np.isfinite(q)):
            self.reject(f"twin q must be {DOF} finite numbers, got shape {q.shape}", now)
            return
        gap = now - self._last_arrival
        continuous = seq == self._last_seq + 1 and gap <= self.cfg.stale_s
        prev_q = self._last_q
        bad = None
        # the wire's tolerance; such targets are clipped into the margin band anyway
        out = np.flatnonzero((q < Q_MIN - Q_TOLERANCE) | (q > Q_MAX + Q_TOLERANCE))
        if out.size:
            j = int(out[0])
            bad = (LIMIT, f"twin q joint {j + 1} = {q[j]:.4f} rad is outside the Franka limit "
                          f"[{Q_MIN[j]:.4f}, {Q_MAX[j]:.4f}]")
        else:
            # record every in-limit message so the next one is judged against it
            self._last_q, self._last_seq = q, int(seq)
            self._last_arrival = now
            if mode != "online":
                bad = (OFFLINE, f"twin reports mode {mode!r}: the real robot does not follow")
            elif prev_q is not None:
                step = np.abs(q - prev_q)
                j = int(np.argmax(step))
                if step[j] > self.cfg.jump_rad:
                    bad = (JUMP, f"twin q joint {j + 1} jumped {step[j]:.3f} rad in one message "
                                 f"(> {self.cfg.jump_rad} rad)")
        if bad is not None:
            self._streak = 0
            self._good = []
            self._begin_stop(bad[0], bad[1], now)
            return
        self._streak = self._streak + 1 if continuous else 1
        # derivatives need recent samples, not consecutive ones: a dropped tick is no reason
        # to forget the twin's velocity (the twin clock, or else seq, spaces the samples)
        if gap > self.cfg.stale_s:
            self._good = []
        if not self._good:
            t_twin = sim_time if sim_time is not None else 0.0
        else:
            t_prev = self._good[-1][1]
            ok = sim_time is not None and 1e-4 < sim_time - t_prev < 1.0
            ticks = max(1, int(seq) - self._good_seq)
            t_twin = sim_time if ok else t_prev + self.cfg.twin_period_s * ticks
        self._good_seq = int(seq)
        self._good = [*self._good[-2:], (q, t_twin)]
        self.twin_q, self.twin_seq = q, int(seq)
        self._target_v, self._target_a = twin_derivatives(self._good)
        self._target_arrival = now
        self._new_sample = True

    # ---------------------------------------------------------------- cycle
    def step(self, now: float, cycles: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Command (q, dq) for the cycle at ``now``, ``cycles`` periods after the previous one."""
        if not self._started:
            # libfranka: the first command equals the current position at rest
            self._started = True
            self._t_cmd = now
            return self.q.copy(), self.dq.copy()
        age = now - self._target_arrival
        if self._state in _MOVING and age > self.cfg.stale_s:
            self._begin_stop(STALE, f"no twin q for {age * 1e3:.0f} ms "
                                    f"(> {self.cfg.stale_s * 1e3:.0f} ms)", now)
        if self._state in (WAITING, STOPPED):
            self._try_engage(now, age)
        if self._state == SLOW_MOVE and self._distance() <= self.cfg.near_rad:
            self._set(FOLLOWING, "", "slow move reached the twin q", now)
            self._new_sample = self._rejoin = True  # join the twin's path from here
        n = max(1, int(cycles))
        for i in range(n):
            self._advance(now - (n - 1 - i) * self.cfg.dt)
            self.cycles += 1
        if self._state == STOPPING and self.at_rest:
            self._set(STOPPED, self._reason, "robot at rest", now)
        return self.q.copy(), self.dq.copy()

    def _distance(self) -> float:
        return float(np.max(np.abs(self.twin_q - self.q))) if self.twin_q is not None else math.inf

    def _try_engage(self, now: float, age: float) -> None:
        if self._halted or self.twin_q is None or age > self.cfg.stale_s:
            return
        if self._streak < self.cfg.resume_count:
            return
        d = self._distance()
        if d <= self.cfg.near_rad:
            self._set(FOLLOWING, "", f"twin stream fresh for {self._streak} messages, "
                                     f"robot {d:.3f} rad from the twin", now)
            self._new_sample = self._rejoin = True
        elif self._state == WAITING and self.allow_slow_move:
            self._set(SLOW_MOVE, "", f"robot {d:.3f} rad from the twin: moving there slowly", now)
        elif self._state == WAITING:
            self._set(STOPPED, FAR, f"robot is {d:.3f} rad from the twin's q (> "
                                    f"{self.cfg.near_rad} rad); a slow move was not allowed", now)

    def _apply_limits(self, slow: bool) -> None:
        v, a, j = self.cfg.limits(slow)
        self._vmax, self._amax, self._jmax = v, a, j
        self._v95, self._a90, self._a2 = 0.95 * v, 0.9 * a, 2.0 * a
        self._inp.max_velocity, self._inp.max_acceleration = v.tolist(), a.tolist()
        self._inp.max_jerk = j.tolist()
        self._slow_limits = slow

    def _target(self, t: float, t_cmd: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Reference (p, v, a) at time t, and p at t_cmd (the time of the command self.q).

        The reference is the twin's path made smooth: each new twin sample starts a
        quintic from the reference's own state to the twin's state predicted
        ``horizon_s`` ahead (a parabola through its last three samples), then follows
        that parabola. Joining from the reference (not from the robot) keeps it an
        open-loop filter that contracts errors every tick (spectral radius 0.34 at 3
        ticks); it restarts from the robot only on (re)engaging. Ruckig then trims the
        C2 reference to the limits; aimed straight at a 60 Hz staircase it would chatter
        at the acceleration limit.
        """
        T = max(self.cfg.horizon_s, self.cfg.dt)
        p_cmd = self._p_last  # the reference at t_cmd, from the previous cycle
        if self._new_sample:
            self._new_sample = False
            if self._rejoin:
                self._rejoin = False
                p0, v0, a0 = self.q, self.dq, self.ddq
                p_cmd = self.q
            else:
                # joining at t_cmd from the reference's own state leaves p_cmd unchanged
                p0, v0, a0 = self._ref.at(t_cmd)
            tau = t_cmd + T - self._target_arrival  # predict the twin this far past its sample
            a1 = _clip(self._target_a, -self._a90, self._a90)
            vs = _clip(self._target_v, -self._v95, self._v95)
            v1 = _clip(vs + a1 * tau, -self._v95, self._v95)
            p1 = self.twin_q + tau * (vs + 0.5 * tau * a1)
            self._ref.join(t_cmd, p0, v0, a0, p1, v1, a1, T)
        age = t - self._target_arrival
        if age > self.cfg.extrapolate_s:
            # the stream hesitates: come to rest where the twin was heading
            p = self._ref.at(self._target_arrival + self.cfg.extrapolate_s)[0]
            v, a, p_cmd = np.zeros(DOF), np.zeros(DOF), p
            self._rejoin = True
        else:
            p, v, a = self._ref.at(t)
        self._p_last = p
        p, p_cmd = _clip(p, self._lo, self._hi), _clip(p_cmd, self._lo, self._hi)
        # a target state Ruckig accepts: inside the limits, able to brake before the band edge
        room = np.where(v > 0, self._hi - p, p - self._lo)
        v_ok = np.minimum(self._v95, 0.9 * np.sqrt(self._a2 * np.maximum(room, 0)))
        v = _clip(v, -v_ok, v_ok)
        a = _clip(a, -self._a90, self._a90)
        return p, v, a, p_cmd

    def _advance(self, t: float) -> None:
        inp, out = self._inp, self._out
        t_cmd, self._t_cmd = self._t_cmd, t
        if self._state == STOPPED or (self._state == WAITING and self.at_rest):
            # hold exactly: identical commands have zero finite-difference velocity
            self.dq[:] = 0.0
            self.ddq[:] = 0.0
            inp.current_velocity = [0.0] * DOF
            inp.current_acceleration = [0.0] * DOF
            return
        want_slow = self._state == SLOW_MOVE
        if want_slow != self._slow_limits:
            self._apply_limits(want_slow)
        ok = False
        if self._state == SLOW_MOVE:
            # a point-to-point move toward the twin's q, time-optimal at the slow limits
            inp.control_interface = ruckig.ControlInterface.Position
            inp.synchronization = ruckig.Synchronization.Time
            inp.target_position = _clip(self.twin_q, self._lo, self._hi).tolist()
            inp.target_velocity = [0.0] * DOF
            inp.target_acceleration = [0.0] * DOF
            res = self._update()
            ok = self._planned(res, t) and (not out.new_calculation or self._plan_inside(t))
        elif self._state == FOLLOWING:
            # track the reference: its velocity and acceleration, plus a position feedback.
            # Ruckig's velocity interface reaches (v, a) under the jerk and acceleration
            # limits with short, well-behaved profiles; its position interface, asked to
            # match p, v and a at once, jumps to 0.2 s detours for tiny mismatches.
            p, v, a, p_cmd = self._target(t, t_cmd)
            v_t = v + self.cfg.tracking_gain * (p_cmd - self.q)
            room = np.where(v_t > 0, self._hi - self.q, self.q - self._lo)
            v_ok = np.minimum(self._v95, 0.9 * np.sqrt(self._a2 * np.maximum(room, 0.0)))
            v_t = _clip(v_t, -v_ok, v_ok)
            # an acceleration that still speeds the joint up must be able to ramp to zero
            # before the velocity bound (v + a^2/2j <= v_ok): at the bound with a outward,
            # each cycle's replan accelerates a little further past it
            along = a * np.sign(v_t) > 0
            a_cap = np.sqrt(2.0 * self._jmax * np.maximum(v_ok - np.abs(v_t), 0.0))
            a = np.where(along, _clip(a, -a_cap, a_cap), a)
            inp.control_interface = ruckig.ControlInterface.Velocity
            # every joint reaches the reference's (v, a) exactly at the next cycle, not
            # sooner: reaching it early and coasting on makes the next cycle correct an
            # overshoot, which chatters at the jerk limit
            inp.synchronization = ruckig.Synchronization.Time
            inp.minimum_duration = self.cfg.dt
            inp.target_velocity = v_t.tolist()
            inp.target_acceleration = a.tolist()
            res = self._update()
            over = self._over_speed()
            if over.any() and res in (ruckig.Result.Working, ruckig.Result.Finished):
                # the synchronized profile would let a joint coast past its velocity limit
                # (a target that moved away faster than the joint could follow): those
                # joints ramp their acceleration to zero below the bound, each at its own
                # best, which from a state that can stop in time never passes the bound
                inp.synchronization = ruckig.Synchronization.No
                inp.target_acceleration = np.where(over, 0.0, a).tolist()
                res = self._update()
            inp.minimum_duration = None
            ok = self._planned(res, t) and self._can_brake_inside(t)
        if ok:
            self._commit()
        else:
            self._brake(t)

    _TINY = 1e-12

    def _update(self) -> ruckig.Result:
        """One Ruckig cycle on sanitized input; a planner exception counts as a failure.

        Denormal leftovers (1e-300 accelerations from integrating near rest) made
        Ruckig's step 1 raise in a long CPU run; they are physically zero.
        """
        inp = self._inp
        for name in ("current_velocity", "current_acceleration", "target_velocity",
                     "target_acceleration"):
            v = np.asarray(getattr(inp, name), dtype=np.float64)
            v[np.abs(v) < self._TINY] = 0.0
            setattr(inp, name, v.tolist())
        try:
            return self._otg.update(inp, self._out)
        except ruckig.RuckigError as e:
            log.warning("ruckig: %s", str(e).splitlines()[0] if str(e) else type(e).__name__)
            return ruckig.Result.Error

    def _planned(self, res: ruckig.Result, now: float) -> bool:
        if res in (ruckig.Result.Working, ruckig.Result.Finished):
            return True
        self._begin_stop(PLANNER, f"Ruckig could not plan toward the twin q ({res})", now)
        return False

    def _plan_inside(self, now: float) -> bool:
        """Whether the planned point-to-point motion stays inside the limit band."""
        ext = self._out.trajectory.position_extrema
        lo = np.array([e.min for e in ext])
        hi = np.array([e.max for e in ext])
        return self._inside(lo, hi, "moving to the twin's q", now)

    def _over_speed(self) -> np.ndarray:
        """Joints whose new (v, a) cannot ramp a to zero before the velocity limit."""
        v, a = np.array(self._out.new_velocity), np.array(self._out.new_acceleration)
        along = np.maximum(a * np.sign(v), 0.0)
        return np.abs(v) + along * along / (2 * self._jmax) > self._vmax * (1 + 1e-9)

    def _can_brake_inside(self, now: float) -> bool:
        """Whether the robot could still brake inside the limit band from the new command."""
        out = self._out
        q = np.array(out.new_position)
        if (q > self._safe_lo).all() and (q < self._safe_hi).all():
            return True  # farther from the band than any stop within the limits can go
        v, a = np.array(out.new_velocity), np.array(out.new_acceleration)
        along = np.maximum(a * np.sign(v), 0.0)  # acceleration that still speeds it up
        v_eff = np.abs(v) + along * along / (2 * self._jmax)
        d = v_eff * along / self._jmax + braking_distance(v_eff, self._amax, self._jmax)
        reach = q + np.sign(v) * d
        return self._inside(np.minimum(q, reach), np.maximum(q, reach), "following the twin",
                            now)

    def _inside(self, lo: np.ndarray, hi: np.ndarray, what: str, now: float) -> bool:
        bad = np.flatnonzero((lo < self._lo_hard) | (hi > self._hi_hard))
        if not bad.size:
            return True
        j = int(bad[0])
        self._begin_stop(LIMIT, f"{what} would take joint {j + 1} to [{lo[j]:.4f}, "
                                f"{hi[j]:.4f}] rad, beyond the limit band "
                                f"[{self._lo_hard[j]:.4f}, {self._hi_hard[j]:.4f}]", now)
        return False

    def _brake(self, now: float) -> None:
        if self._slow_limits:
            self._apply_limits(False)  # the normal limits brake at least as hard
        inp = self._inp
        inp.control_interface = ruckig.ControlInterface.Velocity
        # each joint brakes at its own limits, the stop _can_brake_inside checks: a time-
        # synchronized stop stretches the faster joints' braking and overshoots their limits
        inp.synchronization = ruckig.Synchronization.No
        inp.target_velocity = [0.0] * DOF
        inp.target_acceleration = [0.0] * DOF
        res = self._update()
        if res not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise FollowerError(f"Ruckig failed to plan a stop ({res}) from q={self.q.tolist()} "
                                f"dq={self.dq.tolist()}")
        self._commit()

    def _commit(self) -> None:
        out = self._out
        out.pass_to_input(self._inp)
        self.q = np.array(out.new_position)
        self.dq = np.array(out.new_velocity)
        self.ddq = np.array(out.new_acceleration)

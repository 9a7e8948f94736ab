"""An in-process stand-in for a Franka Panda that checks what libfranka's robot checks.

The joint position interface judges the *commanded* signal q_c at 1 kHz
(frankarobotics.github.io/docs, "Control interface specification"): q_min < q_c < q_max
and the finite-difference velocity, acceleration and jerk of q_c inside Franka's
limits; the first command of a motion equals the measured q with zero velocity and
acceleration; a motion only finishes at rest. Breaking a rule raises
:class:`FrankaReflex` naming libfranka's error, and the robot stays in reflex until
:meth:`FakeFranka.recover` (libfranka's ``automatic_error_recovery``).

Two clocks: simulated (``clock=None``: every command is one 1 ms cycle, for tests
driven in-process) and wall time (``clock=time.monotonic``: ``read`` blocks until the
robot's next 1 ms cycle like ``readOnce``, cycles nobody answered count as lost
packets).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from realissim.protocol.limits import DDDQ_MAX, DDQ_MAX, DOF, DQ_MAX, Q_MAX, Q_MIN

START_POSE_TOLERANCE = 1e-6  # rad: the first command must be the measured q
FINAL_DQ_TOLERANCE = 1e-4  # rad/s: "motion finished" needs a resting command
FINAL_DDQ_TOLERANCE = 1e-2  # rad/s^2


class FrankaReflex(RuntimeError):
    """The (fake) robot aborted the motion; ``rule`` is libfranka's error name."""

    def __init__(self, rule: str, detail: str, joint: int | None = None,
                 value: float | None = None, limit: float | None = None):
        self.rule, self.joint, self.value, self.limit = rule, joint, value, limit
        super().__init__(f"libfranka reflex [{rule}]: {detail}")


class FakeFranka:
    """A Franka that follows its commands after ``delay_cycles`` and enforces libfranka's rules."""

    def __init__(self, q0: np.ndarray, dt: float = 0.001, clock: Callable[[], float] | None = None,
                 delay_cycles: int = 1, max_lost_in_a_row: int = 100, record: bool = False,
                 sleep: Callable[[float], None] = time.sleep):
        q0 = np.asarray(q0, np.float64)
        if q0.shape != (DOF,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"fake robot q0 must be {DOF} finite numbers, got shape {q0.shape}")
        bad = np.flatnonzero((q0 <= Q_MIN) | (q0 >= Q_MAX))
        if bad.size:
            j = int(bad[0])
            raise ValueError(f"fake robot q0 joint {j + 1} = {q0[j]:.4f} rad is outside the "
                             f"Franka limit ({Q_MIN[j]:.4f}, {Q_MAX[j]:.4f})")
        if delay_cycles < 0 or max_lost_in_a_row < 0:
            raise ValueError("delay_cycles and max_lost_in_a_row must be >= 0")
        self.dt = float(dt)
        self._clock, self._sleep = clock, sleep
        self.paced = clock is not None  # wall time: read() waits for the robot's next cycle
        self.delay_cycles = int(delay_cycles)
        self.max_lost_in_a_row = int(max_lost_in_a_row)
        self.q = q0.copy()  # measured
        self.dq = np.zeros(DOF)
        self.reflex: FrankaReflex | None = None
        self.commands = 0
        self.motions = 0
        self.lost_cycles = 0
        self.elapsed_cycles = 1
        self.peak = {"velocity": 0.0, "acceleration": 0.0, "jerk": 0.0}  # max |x| / limit
        self.record = record
        self.log: list[tuple[float, np.ndarray]] = []  # (robot time, q_c) when recording
        self._active = False
        self._cycle = 0  # robot clock, in cycles
        self._t0 = clock() if clock else 0.0
        self._read_cycle = 0
        self._pending: list[np.ndarray] = []  # commands on their way to the measured q
        self._reset_history()

    # ---------------------------------------------------------------- backend API
    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured (q, dq); on wall time, block until the robot's next cycle first."""
        if self._clock is not None:
            now = self._clock()
            c = math.floor((now - self._t0) / self.dt)
            if c <= self._read_cycle:  # wait for the next cycle boundary, like readOnce
                c = self._read_cycle + 1
                wait = self._t0 + c * self.dt - now
                if wait > 0:
                    self._sleep(wait)
            self.elapsed_cycles = c - self._read_cycle
            if self._active and self.elapsed_cycles > 1:
                lost = self.elapsed_cycles - 1
                self.lost_cycles += lost
                if lost > self.max_lost_in_a_row:
                    self._abort(FrankaReflex(
                        "communication_constraints_violation",
                        f"{lost} cycles in a row got no command (> {self.max_lost_in_a_row})"))
            self._read_cycle = c
            self._cycle = c
        return self.q.copy(), self.dq.copy()

    def command(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        """Joint position command for this cycle; raise FrankaReflex if it breaks a rule."""
        if self.reflex is not None:
            raise FrankaReflex(self.reflex.rule, "robot is in reflex mode after an earlier "
                               "error; call recover() first")
        qc = np.asarray(q, np.float64)
        if qc.shape != (DOF,) or not np.all(np.isfinite(qc)):
            self._abort(FrankaReflex("invalid_command",
                                     f"q_c must be {DOF} finite numbers, got {qc!r}"))
        if self._clock is None:
            self._cycle += 1
        t = self._cycle * self.dt
        if self._active and t <= self._tq[-1]:
            self._abort(FrankaReflex("invalid_command", "two commands in one cycle: "
                                     "read() the next robot state first"))
        if not self._active:
            self._start(qc, t)
        v, a = self._check(qc, t)
        self._push_history(qc, t, v, a)
        self.commands += 1
        if self.record:
            self.log.append((t, qc.copy()))
        # the measured joint reaches each command delay_cycles later
        self._pending.append(qc.copy())
        while len(self._pending) > self.delay_cycles:
            q_new = self._pending.pop(0)
            h = self.dt * (max(1, self.elapsed_cycles) if self._clock else 1)
            self.dq = (q_new - self.q) / h
            self.q = q_new

    def stop(self) -> None:
        """Finish the motion; libfranka refuses if the command is not at rest."""
        if self.reflex is not None or not self._active:
            self._active = False
            return
        v, a = self._v[-1], self._a[-1]
        jv, ja = int(np.argmax(np.abs(v))), int(np.argmax(np.abs(a)))
        self._active = False
        if abs(v[jv]) > FINAL_DQ_TOLERANCE or abs(a[ja]) > FINAL_DDQ_TOLERANCE:
            self._abort(FrankaReflex(
                "motion_finished_while_moving",
                f"motion finished commanded, but the robot is still moving: joint {jv + 1} "
                f"dq_c = {v[jv]:.4g} rad/s, joint {ja + 1} ddq_c = {a[ja]:.4g} rad/s^2", jv + 1,
                float(v[jv]), FINAL_DQ_TOLERANCE))
        # the arm settles on its last command
        if self._pending:
            self.q = self._pending[-1].copy()
            self._pending.clear()
        self.dq[:] = 0.0

    def recover(self) -> None:
        """Clear a reflex (libfranka's automatic_error_recovery); the arm is at rest."""
        self.reflex = None
        self._active = False
        self._pending.clear()
        self.dq[:] = 0.0

    # ---------------------------------------------------------------- rules
    def _abort(self, err: FrankaReflex) -> None:
        self.reflex = err
        self._active = False
        if self._pending:  # the brakes hold the arm where it was last commanded
            self.q = self._pending[-1].copy()
            self._pending.clear()
        self.dq[:] = 0.0
        raise err

    def _reset_history(self) -> None:
        # before a motion the command signal is the measured q at rest
        self._tq = [-3 * self.dt, -2 * self.dt, -self.dt]
        self._hq = [self.q.copy() for _ in range(3)]
        self._v = [np.zeros(DOF) for _ in range(2)]
        self._a = [np.zeros(DOF)]

    def _start(self, qc: np.ndarray, t: float) -> None:
        d = np.abs(qc - self.q)
        j = int(np.argmax(d))
        if d[j] > START_POSE_TOLERANCE:
            self._abort(FrankaReflex(
                "joint_position_motion_generator_start_pose_invalid",
                f"first command joint {j + 1} = {qc[j]:.6f} rad but the robot is at "
                f"{self.q[j]:.6f} rad", j + 1, float(qc[j]), float(self.q[j])))
        self._reset_history()
        self._tq = [t - 3 * self.dt, t - 2 * self.dt, t - self.dt]
        self._active = True
        self.motions += 1

    def _check(self, qc: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = qc <= Q_MIN, qc >= Q_MAX
        if lo.any() or hi.any():
            j = int(np.flatnonzero(lo | hi)[0])
            self._abort(FrankaReflex(
                "joint_motion_generator_position_limits_violation",
                f"q_c joint {j + 1} = {qc[j]:.5f} rad outside ({Q_MIN[j]:.4f}, {Q_MAX[j]:.4f})",
                j + 1, float(qc[j]), float(Q_MAX[j] if hi[j] else Q_MIN[j])))
        # Newton divided differences: exact backward differences at a steady 1 kHz and
        # still bounded by the true derivatives when cycles were lost
        t1, t2, t3 = self._tq[-1], self._tq[-2], self._tq[-3]
        v = (qc - self._hq[-1]) / (t - t1)
        f2 = (v - self._v[-1]) / (t - t2)
        a = 2.0 * f2
        f2_prev = self._a[-1] / 2.0
        jerk = 6.0 * (f2 - f2_prev) / (t - t3)
        for name, x, lim, rule in (
            ("velocity", v, DQ_MAX, "joint_motion_generator_velocity_limits_violation"),
            ("acceleration", a, DDQ_MAX, "joint_motion_generator_velocity_discontinuity"),
            ("jerk", jerk, DDDQ_MAX, "joint_motion_generator_acceleration_discontinuity"),
        ):
            r = np.abs(x) / lim
            j = int(np.argmax(r))
            self.peak[name] = max(self.peak[name], float(r[j]))
            if r[j] >= 1.0:
                self._abort(FrankaReflex(
                    rule, f"commanded {name} of joint {j + 1} is {x[j]:.4g} (limit "
                          f"{lim[j]:.4g}), finite differences at 1 kHz", j + 1, float(x[j]),
                    float(lim[j])))
        return v, a

    def _push_history(self, qc: np.ndarray, t: float, v: np.ndarray, a: np.ndarray) -> None:
        self._tq = [self._tq[-2], self._tq[-1], t]
        self._hq = [self._hq[-2], self._hq[-1], qc.copy()]
        self._v = [self._v[-1], v]
        self._a = [a]

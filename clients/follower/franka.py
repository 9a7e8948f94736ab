"""The real Franka backend, through pylibfranka's external control loop.

pylibfranka is imported only when this backend is chosen, and never next to franky
(the two register the same pybind types and cannot share a process). ``read`` is
libfranka's ``readOnce``: it blocks until the robot's next 1 kHz state, and its
duration says how many cycles passed (more than one: packets were lost).
"""

from __future__ import annotations

import logging
import sys

import numpy as np

from .backend import BackendError

log = logging.getLogger("realissim.follower.franka")


def _import_pylibfranka():
    if "franky" in sys.modules:
        raise BackendError("franky is imported in this process; pylibfranka cannot share a "
                           "process with it")
    try:
        import pylibfranka
    except ImportError as e:
        raise BackendError(f"the franka backend needs pylibfranka ({e}): pip install "
                           "pylibfranka (and not franky in the same environment)") from None
    return pylibfranka


def check_pylibfranka() -> None:
    """Raise BackendError now if the franka backend could not run (before connecting)."""
    _import_pylibfranka()


class FrankaBackend:
    """Joint position control of a Franka Panda at 1 kHz (JointImpedance controller)."""

    def __init__(self, ip: str, realtime: bool = True, dt: float = 0.001):
        fr = _import_pylibfranka()
        self._fr, self.dt = fr, dt
        try:
            rt = fr.RealtimeConfig.kEnforce if realtime else fr.RealtimeConfig.kIgnore
            self.robot = fr.Robot(ip, rt)
        except Exception as e:
            raise BackendError(f"cannot connect to the Franka at {ip}: {e}") from None
        self._control = None
        self.elapsed_cycles = 1

    @property
    def paced(self) -> bool:
        return self._control is not None

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured (q, dq); during control this is readOnce and blocks for the next cycle."""
        try:
            if self._control is None:
                st = self.robot.read_once()
            else:
                st, dur = self._control.readOnce()
                self.elapsed_cycles = max(1, round(dur.to_sec() / self.dt))
        except Exception as e:
            raise BackendError(f"Franka read failed: {e}") from None
        return np.asarray(st.q, np.float64).copy(), np.asarray(st.dq, np.float64).copy()

    def command(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Send one joint position command (starts position control on the first call)."""
        fr = self._fr
        try:
            if self._control is None:
                self._control = self.robot.start_joint_position_control(
                    fr.ControllerMode.JointImpedance)
                self._control.readOnce()  # a write answers a read
            self._control.writeOnce(fr.JointPositions(np.asarray(q, np.float64).tolist()))
        except Exception as e:
            self._control = None
            raise BackendError(f"Franka command failed: {e}") from None

    def stop(self) -> None:
        """Finish the motion at the last (resting) command, then stop the robot."""
        ctl, self._control = self._control, None
        try:
            if ctl is not None:
                st, _ = ctl.readOnce()
                last = self._fr.JointPositions(list(st.q_d))
                last.motion_finished = True
                ctl.writeOnce(last)
        except Exception as e:
            log.warning("finishing the Franka motion failed: %s", e)
        finally:
            try:
                self.robot.stop()
            except Exception as e:
                log.warning("robot.stop() failed: %s", e)

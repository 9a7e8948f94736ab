"""Operator input devices: a terminal keyboard (no X needed), a SpaceMouse, a gamepad.

Every device answers :meth:`poll` with a :class:`Command`: a planar velocity in
[-1, 1]^2 (x away from the robot, y to its left), a fast flag and the discrete
actions pressed since the last poll (``record``, ``stop``, ``discard``, ``quit``).
The keyboard's byte decoding is a pure function of the bytes, so it is tested
without a terminal; SpaceMouse (pyspacemouse) and gamepad (inputs) libraries are
imported only when those devices are chosen.
"""

from __future__ import annotations

import os
import select
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

ACTIONS = ("record", "stop", "discard", "quit")
DEVICES = ("keyboard", "spacemouse", "gamepad")


class InputError(RuntimeError):
    """An input device that cannot be used (library missing, no device, no terminal)."""


@dataclass
class Command:
    """What the operator asks for at one poll."""

    vx: float = 0.0
    vy: float = 0.0
    fast: bool = False
    actions: list[str] = field(default_factory=list)


# ---------------------------------------------------------------- keys
@dataclass(frozen=True)
class Key:
    """One decoded key press: a name (``up``, ``a``, ``enter``...) and the shift state."""

    name: str
    shift: bool = False


# CSI final bytes of the cursor keys: ESC [ A (up) ... ESC [ 1 ; 2 A (shift+up)
_CSI_ARROWS = {"A": "up", "B": "down", "C": "right", "D": "left"}
_SPECIAL = {b"\r": "enter", b"\n": "enter", b"\x7f": "backspace", b"\x08": "backspace",
            b"\x03": "ctrl-c", b"\x04": "ctrl-d", b"\t": "tab", b" ": "space"}


class KeyDecoder:
    """Turns raw terminal bytes into :class:`Key` presses, across read boundaries."""

    def __init__(self) -> None:
        self.buf = b""

    def feed(self, data: bytes) -> list[Key]:
        """Decode ``data`` (any chunking); an incomplete escape sequence waits for more."""
        self.buf += bytes(data)
        keys: list[Key] = []
        while self.buf:
            b = self.buf
            if b[:1] == b"\x1b":
                if len(b) == 1:
                    break  # a lone ESC may be the start of a sequence: wait (see flush)
                if b[1:2] in (b"[", b"O"):
                    # CSI / SS3: parameters (digits and ';') then one final byte
                    j = 2
                    while j < len(b) and (b[j:j + 1].isdigit() or b[j:j + 1] == b";"):
                        j += 1
                    if j >= len(b):
                        break  # incomplete
                    final = chr(b[j])
                    params = b[2:j].decode()
                    self.buf = b[j + 1:]
                    if final in _CSI_ARROWS:
                        mod = params.split(";")[1] if ";" in params else "1"
                        # xterm modifier codes: 2 shift, 4 shift+alt, 6 shift+ctrl, 8 all
                        shift = mod.isdigit() and (int(mod) - 1) & 1 == 1
                        keys.append(Key(_CSI_ARROWS[final], shift))
                    elif final == "Z":
                        keys.append(Key("tab", True))
                    # other sequences (F-keys, Home...) are consumed and ignored
                    continue
                keys.append(Key("escape"))
                self.buf = b[1:]
                continue
            ch = b[:1]
            self.buf = b[1:]
            if ch in _SPECIAL:
                keys.append(Key(_SPECIAL[ch]))
            elif ch.isalpha():
                c = ch.decode()
                keys.append(Key(c.lower(), c.isupper()))
            elif 0x20 <= ch[0] < 0x7F:
                keys.append(Key(ch.decode()))
            # other control bytes and non-ASCII bytes are ignored
        return keys

    def flush(self) -> list[Key]:
        """Keys still pending (a lone ESC) once no more bytes are coming."""
        if self.buf == b"\x1b":
            self.buf = b""
            return [Key("escape")]
        self.buf = b""
        return []


@dataclass(frozen=True)
class KeyMap:
    """Which key does what: directions as unit (vx, vy), actions by key name."""

    moves: dict[str, tuple[float, float]]
    actions: dict[str, str]


# Arrows move in the top view of the table (up = away from the robot, left = +y).
_ARROWS = {"up": (1.0, 0.0), "down": (-1.0, 0.0), "left": (0.0, 1.0), "right": (0.0, -1.0)}
KEYMAPS = {
    # default: arrows and i/j/k/l move; r/s/d/q as in the issue
    "arrows": KeyMap({**_ARROWS, "i": (1.0, 0.0), "k": (-1.0, 0.0), "j": (0.0, 1.0),
                      "l": (0.0, -1.0)},
                     {"r": "record", "s": "stop", "d": "discard", "q": "quit",
                      "ctrl-c": "quit", "ctrl-d": "quit"}),
    # WASD takes s and d, so stop is Enter and discard is Backspace here
    "wasd": KeyMap({**_ARROWS, "w": (1.0, 0.0), "s": (-1.0, 0.0), "a": (0.0, 1.0),
                    "d": (0.0, -1.0)},
                   {"r": "record", "enter": "stop", "backspace": "discard", "q": "quit",
                    "ctrl-c": "quit", "ctrl-d": "quit"}),
}


class KeyState:
    """Key presses -> a held velocity (terminals send presses and repeats, no releases).

    A press moves for ``first_hold`` s (longer than the terminal's auto-repeat
    delay, so holding a key moves smoothly); a repeat within that time extends it
    by ``repeat_hold`` s. Opposite directions cancel; the newest press wins per axis.
    """

    def __init__(self, keymap: KeyMap, first_hold: float = 0.55, repeat_hold: float = 0.12,
                 clock: Callable[[], float] = time.monotonic):
        self.keymap, self.first_hold, self.repeat_hold = keymap, first_hold, repeat_hold
        self.clock = clock
        self.until = {0: 0.0, 1: 0.0}
        self.sign = {0: 0.0, 1: 0.0}
        self.fast_until = 0.0
        self.actions: list[str] = []

    def press(self, key: Key) -> None:
        """Apply one decoded key press."""
        now = self.clock()
        if key.name in self.keymap.moves:
            v = self.keymap.moves[key.name]
            axis = 0 if v[0] != 0 else 1
            s = v[axis]
            repeat = self.sign[axis] == s and now < self.until[axis]
            self.sign[axis] = s
            if repeat:
                self.until[axis] = max(self.until[axis], now + self.repeat_hold)
            else:
                self.until[axis] = now + self.first_hold
            if key.shift:
                self.fast_until = self.until[axis]
        elif key.name in self.keymap.actions:
            self.actions.append(self.keymap.actions[key.name])

    def command(self) -> Command:
        """The command in force now; actions are returned once."""
        now = self.clock()
        v = [self.sign[a] if now < self.until[a] else 0.0 for a in (0, 1)]
        acts, self.actions = self.actions, []
        return Command(v[0], v[1], now < self.fast_until, acts)


class KeyboardInput:
    """Keys from a terminal in raw (non-canonical, no echo) mode; restores it on close."""

    def __init__(self, keymap: str = "arrows", fd: int | None = None):
        import termios

        if keymap not in KEYMAPS:
            raise InputError(f"unknown keymap {keymap!r} (known: {', '.join(KEYMAPS)})")
        self.fd = sys.stdin.fileno() if fd is None else fd
        if not os.isatty(self.fd):
            raise InputError("keyboard teleop needs a terminal on stdin (run it in a shell, "
                             "not with stdin redirected)")
        self._termios = termios
        self.saved = termios.tcgetattr(self.fd)
        mode = termios.tcgetattr(self.fd)
        # no line buffering, no echo; ISIG stays on so Ctrl-C still interrupts
        mode[3] &= ~(termios.ICANON | termios.ECHO)
        mode[6][termios.VMIN], mode[6][termios.VTIME] = 0, 0
        termios.tcsetattr(self.fd, termios.TCSANOW, mode)
        self.decoder = KeyDecoder()
        self.state = KeyState(KEYMAPS[keymap])
        self._closed = False

    def poll(self) -> Command:
        """Read what was typed (never blocks) and return the command in force."""
        data = b""
        while select.select([self.fd], [], [], 0)[0]:
            chunk = os.read(self.fd, 1024)
            if not chunk:
                break
            data += chunk
        keys = self.decoder.feed(data) if data else self.decoder.flush()
        for k in keys:
            self.state.press(k)
        return self.state.command()

    def close(self) -> None:
        """Give the terminal back in the mode it was in."""
        if not self._closed:
            self._termios.tcsetattr(self.fd, self._termios.TCSADRAIN, self.saved)
            self._closed = True


# ---------------------------------------------------------------- SpaceMouse
class SpaceMouseInput:
    """A 3Dconnexion SpaceMouse via ``pyspacemouse``: push the cap to move the tip.

    Left button: start/stop recording (stop = success); right button: discard.
    """

    def __init__(self, deadband: float = 0.08):
        try:
            import pyspacemouse
        except ImportError as e:
            raise InputError("the SpaceMouse needs the 'pyspacemouse' package (pip install "
                             "pyspacemouse; Linux also needs libhidapi): " + str(e)) from None
        self.lib = pyspacemouse
        if not pyspacemouse.open():
            raise InputError("no SpaceMouse found (is it plugged in and readable by this user? "
                             "see pyspacemouse's udev rule)")
        self.deadband = deadband
        self.prev: list[int] = []
        self.recording = False

    def poll(self) -> Command:
        """Current cap deflection and newly pressed buttons."""
        s = self.lib.read()

        def db(v: float) -> float:
            return 0.0 if abs(v) < self.deadband else max(-1.0, min(1.0, float(v)))

        buttons = list(getattr(s, "buttons", getattr(s, "button", [])) or [])
        pressed = [i for i, b in enumerate(buttons) if b and (i >= len(self.prev)
                                                              or not self.prev[i])]
        self.prev = buttons
        acts = []
        if 0 in pressed:
            acts.append("stop" if self.recording else "record")
            self.recording = not self.recording
        if 1 in pressed:
            acts.append("discard")
            self.recording = False
        return Command(db(s.y), -db(s.x), abs(s.z) > 0.5, acts)

    def close(self) -> None:
        """Release the device."""
        try:
            self.lib.close()
        except Exception:
            pass


# ---------------------------------------------------------------- gamepad
class GamepadInput:
    """A gamepad via ``inputs`` (evdev): left stick moves, right shoulder = fast.

    A (south): record, B (east): stop with success, X (west): discard, Start: quit.
    """

    BUTTONS = {"BTN_SOUTH": "record", "BTN_EAST": "stop", "BTN_WEST": "discard",
               "BTN_START": "quit"}

    def __init__(self, deadband: float = 0.1):
        try:
            import inputs
        except ImportError as e:
            raise InputError("the gamepad needs the 'inputs' package (pip install inputs): "
                             + str(e)) from None
        if not inputs.devices.gamepads:
            raise InputError("no gamepad found (check /dev/input permissions)")
        self.lib = inputs
        self.deadband = deadband
        self.axes = {"ABS_X": 0.0, "ABS_Y": 0.0}
        self.fast = False
        self.actions: list[str] = []
        self.lock = threading.Lock()
        self._stop = threading.Event()
        # get_gamepad() blocks until an event: read on a daemon thread
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                events = self.lib.get_gamepad()
            except Exception:
                time.sleep(0.1)
                continue
            with self.lock:
                for e in events:
                    if e.code in self.axes:
                        self.axes[e.code] = max(-1.0, min(1.0, e.state / 32768.0))
                    elif e.code == "BTN_TR":
                        self.fast = bool(e.state)
                    elif e.code in self.BUTTONS and e.state == 1:
                        self.actions.append(self.BUTTONS[e.code])

    def poll(self) -> Command:
        """Stick deflection and buttons pressed since the last poll."""
        with self.lock:
            x, y = -self.axes["ABS_Y"], -self.axes["ABS_X"]  # stick up = away from robot
            acts, self.actions = self.actions, []
            fast = self.fast

        def db(v: float) -> float:
            return 0.0 if abs(v) < self.deadband else v

        return Command(db(x), db(y), fast, acts)

    def close(self) -> None:
        """Stop reading (the thread ends at the next event)."""
        self._stop.set()


def open_device(name: str, keymap: str = "arrows"):
    """Open the input device ``name`` (keyboard, spacemouse or gamepad)."""
    if name == "keyboard":
        return KeyboardInput(keymap)
    if name == "spacemouse":
        return SpaceMouseInput()
    if name == "gamepad":
        return GamepadInput()
    raise InputError(f"unknown input device {name!r} (known: {', '.join(DEVICES)})")

"""The capture format, re-exported: it lives in ``realissim.protocol.capture`` because clients
(``realissim-capture``) write it and the daemon's scene builder reads it."""

from realissim.protocol.capture import Capture, CaptureError, View, load_capture, save_capture

__all__ = ["Capture", "CaptureError", "View", "load_capture", "save_capture"]

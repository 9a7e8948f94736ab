"""realissim-camera: camera grabbers (RealSense, OpenCV, MCAP replay) publishing to the twin.

Backends sit side by side behind :class:`base.CameraSource`; :mod:`publisher` is the
capture/publish loop as a library (drop-not-queue, reconnects), :mod:`main` the CLI.
"""

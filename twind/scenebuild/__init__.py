"""Scene building from calibrated views: ground plane, sphere bodies, scene-file entries.

``capture`` reads and writes a capture (N calibrated RGB(-D) views with object masks),
``ground`` fits the table plane, ``hull`` carves each object's visual hull and fills it
with spheres, ``bodies`` turns a hull into a scene-file body entry, ``cli`` is
``twind scene build``.
"""

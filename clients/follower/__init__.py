"""realissim follower: the real robot follows the twin's q at 1 kHz.

``core`` (Ruckig + safety, a pure library), ``loop`` (the absolute-time 1 kHz loop),
``backend`` (the robot interface) with ``fake``, ``lab`` and ``franka`` backends, and
``main`` (the ``realissim-follower`` process).
"""

"""Things that act on the twin, shared by clients and the daemon: Panda kinematics, planar IK,
tip-target drivers and the scripted PushT expert.

    from realissim.policy import PandaKinematics, PlanarIK, TipDriver, PushTExpert

They work from the protocol's ``SceneDescription`` and ``State``; this package
imports only ``realissim.protocol`` (tests/test_import_rule.py). Pinocchio and Pink
load on first use of a name below.
"""

from __future__ import annotations

from typing import Any

_LAZY = {"PandaKinematics": "kinematics", "KinematicsError": "kinematics", "LINKS": "kinematics",
         "polyline": "kinematics", "PlanarIK": "ik", "IKError": "ik",
         "TipDriver": "driver", "Workspace": "driver", "PushTExpert": "expert",
         "ExpertConfig": "expert", "body_pose": "expert", "TICK_DT": "expert",
         "Chunk": "base", "Policy": "base", "ExpertPolicy": "batched"}


def __getattr__(name: str) -> Any:
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'realissim.policy' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(f".{mod}", __name__), name)


__all__ = list(_LAZY)

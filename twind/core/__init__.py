"""The batched twin core: a model built once, N worlds of state, ``step(model, state, control)``.

The online daemon is the one-world case (``twind/twin.py``); offline evaluation
steps N worlds of the same model. States save to and load from files and fork
world by world.
"""

from .model import TwinModel, build
from .state import Observation, StateFileError, TwinState, fork, load_state, make_state
from .step import Control, step

__all__ = ["Control", "Observation", "StateFileError", "TwinModel", "TwinState", "build", "fork",
           "load_state", "make_state", "step"]

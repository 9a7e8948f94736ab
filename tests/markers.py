"""Pytest marks shared by test modules (not a conftest: the GPU machine runs some modules
with ``--noconftest``)."""

from __future__ import annotations

import pytest
import torch

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")

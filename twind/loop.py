"""Moved to ``realissim.protocol.rate``; re-exported only until server.py imports it there."""

from realissim.protocol.rate import RateLoop as RateLoop

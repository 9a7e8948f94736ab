"""Thin client processes that talk to the twin over Zenoh."""

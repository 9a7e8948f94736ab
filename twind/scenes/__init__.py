"""Shipped scenes, found by name with --scene."""

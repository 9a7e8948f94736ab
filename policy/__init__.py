"""Policies that act on the twin: the scripted expert and learned policies."""

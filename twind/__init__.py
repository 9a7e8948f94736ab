"""Real-is-Sim twin daemon: scene, physics, rendering, correction, the tick loop and its CLI."""

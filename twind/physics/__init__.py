"""Physics backends (MuJoCo on CPU, mujoco-warp on GPU) behind one interface."""

# Source on the GPU machine after the wheel folders are staged (see bench/README.md):
# makes `import realissim.*` work from this checkout without installing it.
export PYTHONPATH=$HOME/site
mkdir -p "$HOME/rs/realissim"
for d in twind protocol clients; do ln -sfn "$PWD/$d" "$HOME/rs/realissim/$d"; done
export PYTHONPATH=$HOME/rs:$HOME/site
export REALISSIM_PANDA_URDF=$PWD/.devassets/panda_description/urdf/panda_collision.urdf
export PYTHONUNBUFFERED=1

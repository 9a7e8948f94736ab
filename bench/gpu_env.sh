# Source on the GPU machine after the wheel folders are staged (see bench/README.md):
# makes `import realissim.*` work from a checkout without installing it.
# RS_ROOT (default: this checkout) picks the tree, e.g. a baseline exported beside it.
root=${RS_ROOT:-$PWD}
link=$HOME/rs-$(echo "$root" | md5sum | cut -c1-8)
mkdir -p "$link/realissim"
for d in twind protocol clients policy; do
  [ -d "$root/$d" ] && ln -sfn "$root/$d" "$link/realissim/$d"
done
export PYTHONPATH=$link:$HOME/site
export REALISSIM_PANDA_URDF=$PWD/.devassets/panda_description/urdf/panda_collision.urdf
export PYTHONUNBUFFERED=1

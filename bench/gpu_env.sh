# Source on the GPU machine after the wheel folders are staged (see bench/README.md):
# makes `import realissim.*` work from a checkout without installing it.
# RS_ROOT (default: this checkout) picks the tree, e.g. a baseline exported beside it.
root=${RS_ROOT:-$PWD}
link=$HOME/rs-$(echo "$root" | md5sum | cut -c1-8)
mkdir -p "$link/realissim"
for d in twind protocol clients policy; do
  [ -d "$root/$d" ] && ln -sfn "$root/$d" "$link/realissim/$d"
done
# pin's cmeel wheels put their modules under cmeel.prefix (a .pth file, which PYTHONPATH
# directories do not read, adds it where pip installs normally)
export PYTHONPATH=$link:$HOME/site:$HOME/site/cmeel.prefix/lib/python3.12/site-packages
export REALISSIM_PANDA_URDF=$PWD/.devassets/panda_description/urdf/panda_collision.urdf
export PYTHONUNBUFFERED=1

#!/usr/bin/env bash
# Prepare, on the development machine, what benchmarks/gpu_check.sh needs on a GPU machine that reaches no
# package registry: wheels for its Python 3.12 (.whl/: primitex itself and the packages its image lacks) and
# the GL loader libraries (.gl/: libEGL and glvnd, unpacked there). Both folders are kept out of git.
# Run from the repository root, with the project's venv:  bash benchmarks/gpu_prepare.sh
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
py=.venv/bin/python
for d in .whl .gl; do grep -qx "/$d/" .git/info/exclude 2>/dev/null || echo "/$d/" >> .git/info/exclude; done
rm -rf .whl .gl && mkdir -p .whl .gl
platforms=()
for p in manylinux_2_28 manylinux_2_27 manylinux_2_24 manylinux_2_17 manylinux2014 manylinux1; do
  platforms+=(--platform "${p}_x86_64")
done
version() { "$py" -m pip show "$1" | sed -n 's/^Version: //p'; }
# compiled packages: the wheels built for CPython 3.12 on x86-64 Linux
"$py" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  "${platforms[@]}" -d .whl "moderngl==$(version moderngl)" "glcontext==$(version glcontext)" \
  "OpenImageIO==$(version OpenImageIO)"
# pure-Python packages (pyrender renders the synthetic plates) and primitex, built here
"$py" -m pip wheel -q --no-deps -w .whl "pyrender==$(version pyrender)" "trimesh==$(version trimesh)" \
  "PyOpenGL==$(version PyOpenGL)" "freetype-py==$(version freetype-py)" "pyglet==$(version pyglet)" .
# the GL loaders (libEGL through glvnd), as Debian packages for amd64
lists=$(mktemp -d) && mkdir -p "$lists/partial"
apt=(-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 "-oDir::State::Lists=$lists")
apt-get "${apt[@]}" update -qq
(cd .gl && apt-get "${apt[@]}" download libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2)
du -sh .whl .gl

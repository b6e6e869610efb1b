#!/usr/bin/env bash
# Here (not on the device): the cp312 x86-64 wheels the device image lacks, into .whl/.
# The versions are those of this project's CPU environment (mujoco 4.2.0 at the time of writing).
set -euo pipefail
cd "$(dirname "$0")/../.."
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >> .git/info/exclude
grep -qx '/.gpujobs/' .git/info/exclude 2>/dev/null || echo '/.gpujobs/' >> .git/info/exclude
PY=${PY:-python3}   # PY=/path/to/venv/bin/python: the environment whose versions to fetch
for name in mujoco mujoco-core mujoco-mjx glfw pyopengl trimesh; do
  v=$($PY -m pip show "$name" 2>/dev/null | sed -n 's/^Version: //p')
  if [ -z "$v" ]; then echo "fetch_wheels: $name is not installed in $PY's environment; install the project first (pip install -e .)" >&2; exit 1; fi
  $PY -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .whl "$name==$v"
done
ls -la .whl
du -sh .whl

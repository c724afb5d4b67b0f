#!/usr/bin/env bash
# Reproducible, idempotent setup: .venv with pinned wheels + the interface packages
# (airloop_msgs, and tf2_msgs, which has no wheel) built against them with the
# system cmake/gcc, + this package installed editable.
#
# A stamp (.venv/.airloop-setup) records a hash of everything the setup depends
# on; it is written last, so a run killed mid-way leaves no stamp and the next
# run repairs the venv instead of trusting it.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
STAMP="$VENV/.airloop-setup"
# Interface packages built into the venv, in build order. tf2_msgs: /tf and
# /tf_static need tf2_msgs/msg/TFMessage and no wheel provides it.
MSG_PKGS=(tf2_msgs airloop_msgs)

die() { echo "setup: $*" >&2; exit 1; }

# --- 1. prerequisites: one clear line each, before anything else runs -------
PY="${AIRLOOP_PYTHON:-}"
if [ -z "$PY" ]; then
  for cand in python3.11 python3; do
    if command -v "$cand" >/dev/null 2>&1 && \
       "$cand" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' 2>/dev/null; then
      PY="$(command -v "$cand")"; break
    fi
  done
fi
[ -n "$PY" ] || die "Python 3.11 not found (the ROS 2 Jazzy wheels are cp311); install it: sudo apt-get install python3.11 python3.11-venv python3.11-dev"
"$PY" -c 'import venv, ensurepip' 2>/dev/null || die "Python venv support missing; install it: sudo apt-get install python3.11-venv"
command -v cmake >/dev/null 2>&1 || die "cmake not found (needed to build airloop_msgs); install it: sudo apt-get install cmake"
command -v make >/dev/null 2>&1 || die "make not found; install it: sudo apt-get install make"
command -v gcc >/dev/null 2>&1 || die "C compiler gcc not found; install it: sudo apt-get install build-essential"
command -v g++ >/dev/null 2>&1 || die "C++ compiler g++ not found; install it: sudo apt-get install build-essential"
"$PY" - <<'PYEOF' 2>/dev/null || die "Python headers missing (Python.h); install them: sudo apt-get install python3.11-dev"
import os, sysconfig, sys
sys.exit(0 if os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")) else 1)
PYEOF

# --- 2. one setup at a time per checkout ------------------------------------
mkdir -p "$ROOT/build"
exec 9>"$ROOT/build/.setup.lock"
flock 9

hash_inputs() {
  { cat "$ROOT/requirements.txt" "$ROOT/tools/setup_env.sh" "$ROOT/setup.py" "$ROOT/setup.cfg";
    for pkg in "${MSG_PKGS[@]}"; do
      find "$ROOT/msg_defs/$pkg" -type f \( -name '*.msg' -o -name '*.srv' -o -name 'CMakeLists.txt' -o -name 'package.xml' \) \
        | LC_ALL=C sort | xargs cat
    done; "$PY" -V; } | sha256sum | cut -d' ' -f1
}
WANT="$(hash_inputs)"

venv_ok() { [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c 'import sys' >/dev/null 2>&1; }
verify() {
  "$VENV/bin/python" -c 'from airloop_msgs.msg import LoopCandidate; from airloop_msgs.srv import SaveState, LoadState, BeginEnvironment, Consolidate; from tf2_msgs.msg import TFMessage; import rclpy, torch, airloop_core' >/dev/null 2>&1
}

if venv_ok && [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$WANT" ] && verify; then
  exit 0   # warm: nothing changed
fi
rm -f "$STAMP"
T0=$SECONDS

# --- 3. venv + pinned wheels -------------------------------------------------
if ! venv_ok; then
  echo "setup: creating $VENV" >&2
  rm -rf "$VENV"
  "$PY" -m venv "$VENV"
fi
echo "setup: installing pinned dependencies (requirements.txt)" >&2
# (this machine's pip config names local index folders that may not exist: pip
# warns once per package about them; those lines are noise, anything else shows)
"$VENV/bin/python" -m pip install -q --disable-pip-version-check -r "$ROOT/requirements.txt" 2>&1 \
  | { grep -v "is ignored: it is neither a file nor a directory" >&2 || true; }

# --- 4. make the wheels' exported CMake targets point at this interpreter ----
# The wheels were built in a manylinux container; their *Export.cmake files
# name /opt/python/cp311-cp311/... include dirs that do not exist here.
"$VENV/bin/python" - "$VENV" <<'PYEOF'
import glob, os, re, sys, sysconfig
import numpy
venv = sys.argv[1]
py_inc = sysconfig.get_paths()["include"]
np_inc = numpy.get_include()
pat = re.compile(r"/opt/python/cp311-cp311/(?:include/python3\.11|lib/python3\.11/site-packages/numpy/_core/include)")
def repl(m):
    return np_inc if "numpy" in m.group(0) else py_inc
changed = 0
for f in glob.glob(os.path.join(venv, "share", "*", "cmake", "*Export.cmake")):
    text = open(f).read()
    new = pat.sub(repl, text)
    if new != text:
        open(f, "w").write(new)
        changed += 1
left = [f for f in glob.glob(os.path.join(venv, "share", "*", "cmake", "*Export.cmake"))
        if "/opt/python/cp311-cp311" in open(f).read()]
if left:
    sys.exit(f"setup: could not fix wheel CMake exports: {left[:3]}")
PYEOF

# --- 5. build + install the interface packages into the venv ---------------
export AMENT_PREFIX_PATH="$VENV"
build_msgs() {
  local pkg="$1" src="$ROOT/msg_defs/$1" build="$ROOT/build/$1"
  echo "setup: building $pkg with $(cmake --version | head -1)" >&2
  mkdir -p "$build"
  if ! { cmake -S "$src" -B "$build" -DCMAKE_INSTALL_PREFIX="$VENV" -DCMAKE_PREFIX_PATH="$VENV" \
          -DPython3_EXECUTABLE="$VENV/bin/python" -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release \
          >"$ROOT/build/$pkg.configure.log" 2>&1 \
       && cmake --build "$build" -j"$(nproc)" >"$ROOT/build/$pkg.build.log" 2>&1 \
       && cmake --install "$build" >"$ROOT/build/$pkg.install.log" 2>&1; }; then
    tail -20 "$ROOT"/build/"$pkg".*.log >&2 || true
    die "building $pkg failed; full logs in build/$pkg.{configure,build,install}.log"
  fi
}
for pkg in "${MSG_PKGS[@]}"; do build_msgs "$pkg"; done

# --- 6. this package (entry points), editable, no dependency resolution -----
"$VENV/bin/python" -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e "$ROOT" \
  >"$ROOT/build/pip-editable.log" 2>&1 || { tail -20 "$ROOT/build/pip-editable.log" >&2; die "installing this package (pip install -e .) failed; log: build/pip-editable.log"; }

verify || die "verification failed: '$VENV/bin/python -c \"from airloop_msgs.msg import LoopCandidate; from tf2_msgs.msg import TFMessage\"' does not work"
echo "$WANT" > "$STAMP.tmp" && mv "$STAMP.tmp" "$STAMP"
echo "setup: done in $((SECONDS - T0)) s" >&2

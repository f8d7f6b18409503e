#!/usr/bin/env bash
# Build libzmq with the draft API (RADIO/DISH sockets, ZeroMQ's own udp:// transport) from the
# Debian/Ubuntu source package, then build pyzmq against it with draft support in a venv.
#
#   bash scripts/build-zmq-draft.sh [VENV]        # VENV defaults to .venv
#
# Environment:
#   ZMQ_DRAFT_PREFIX  where libzmq is installed (default /opt/zmq-draft). A finished build leaves a
#                     stamp file there and is reused: the libzmq step is skipped when it is present.
#   ZMQ_SRC_PACKAGE   source package name (default zeromq3, as in Debian 12 and Ubuntu).
#   PYZMQ_VERSION     pyzmq version to build (default: the version already in VENV, else latest).
#                     The built wheel is cached in $ZMQ_DRAFT_PREFIX/wheels and reused.
#   JOBS              parallel make jobs (default: nproc).
#
# Needs: apt-get with network access to the distribution's archive (deb-src lines are added if
# missing), a C/C++ compiler and cmake, and the package registry for pyzmq's build dependencies.
# Each step prints how long it took. Afterwards `VENV/bin/python -c "import zmq; print(zmq.has('draft'))"`
# prints True.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${1:-.venv}
PREFIX=${ZMQ_DRAFT_PREFIX:-/opt/zmq-draft}
SRC_PKG=${ZMQ_SRC_PACKAGE:-zeromq3}
JOBS=${JOBS:-$(nproc)}
STAMP="$PREFIX/.bevsplit-draft-built"
# The patch level of the build: a cached build without it is rebuilt.
#   udp-group-unsigned: libzmq 4.3.4's UDP engine reads a datagram's group length as a signed char,
#   so one datagram whose first byte is 0x80 or more makes it allocate (size_t)-1 bytes and abort
#   the whole process ("Cannot allocate memory", udp_engine.cpp). Fixed upstream after 4.3.4; the
#   same one-line fix is applied to the source here.
#   udp-socket-buffers: libzmq's UDP engine ignores ZMQ_SNDBUF/ZMQ_RCVBUF, so a DISH keeps the
#   kernel's default receive buffer (about 208 KiB) and drops most of a burst of fragments larger
#   than that (one feature frame); the engine applies the two options to its socket here.
PATCH_LEVEL="patches=udp-group-unsigned,udp-socket-buffers"

SUDO=""
if [ "$(id -u)" -ne 0 ]; then
  if command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else
    echo "build-zmq-draft: not root and no sudo; apt-get and writing $PREFIX need root" >&2
    exit 1
  fi
fi

step_start() { STEP_NAME=$1; STEP_T0=$(date +%s); echo "== $STEP_NAME"; }
step_end() { echo "== $STEP_NAME: $(($(date +%s) - STEP_T0)) s"; }

if [ ! -x "$VENV/bin/python" ]; then
  echo "build-zmq-draft: $VENV/bin/python not found; create the venv first (scripts/setup.sh)" >&2
  exit 1
fi

add_deb_src() {
  # apt-get source needs deb-src entries; add them for the suites already configured.
  if grep -rqsE '^(Types:.*deb-src|deb-src )' /etc/apt/sources.list /etc/apt/sources.list.d/; then
    return 0
  fi
  local out=/etc/apt/sources.list.d/bevsplit-deb-src.sources
  if [ -f /etc/apt/sources.list.d/debian.sources ]; then
    sed -E 's/^Types:.*/Types: deb-src/' /etc/apt/sources.list.d/debian.sources | $SUDO tee "$out" >/dev/null
  elif [ -f /etc/apt/sources.list.d/ubuntu.sources ]; then
    sed -E 's/^Types:.*/Types: deb-src/' /etc/apt/sources.list.d/ubuntu.sources | $SUDO tee "$out" >/dev/null
  elif [ -f /etc/apt/sources.list ]; then
    grep -E '^deb ' /etc/apt/sources.list | sed -E 's/^deb /deb-src /' \
      | $SUDO tee /etc/apt/sources.list.d/bevsplit-deb-src.list >/dev/null
  else
    echo "build-zmq-draft: no apt sources found to derive deb-src lines from" >&2
    exit 1
  fi
  echo "added deb-src entries ($out)"
}

if [ -f "$STAMP" ] && [ -e "$PREFIX/lib/libzmq.so" ] && grep -q "$PATCH_LEVEL" "$STAMP"; then
  echo "== libzmq with drafts already built in $PREFIX ($(cat "$STAMP")); skipping"
else
  step_start "apt-get update (with deb-src)"
  add_deb_src
  $SUDO apt-get update -qq
  step_end

  step_start "build tools"
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
    dpkg-dev build-essential cmake pkg-config >/dev/null
  step_end

  WORK=$(mktemp -d /tmp/zmq-draft-src.XXXXXX)
  trap 'rm -rf "$WORK"' EXIT
  step_start "apt-get source $SRC_PKG"
  (cd "$WORK" && apt-get source -qq "$SRC_PKG" >/dev/null)
  SRC_DIR=$(find "$WORK" -mindepth 1 -maxdepth 1 -type d | head -n 1)
  if [ -z "$SRC_DIR" ] || [ ! -f "$SRC_DIR/CMakeLists.txt" ]; then
    echo "build-zmq-draft: no unpacked libzmq source with CMakeLists.txt in $WORK" >&2
    exit 1
  fi
  echo "source: $SRC_DIR"
  UDP_ENGINE="$SRC_DIR/src/udp_engine.cpp"
  if grep -q 'const int group_size = _in_buffer\[0\];' "$UDP_ENGINE"; then
    sed -i 's/const int group_size = _in_buffer\[0\];/const int group_size = static_cast<unsigned char> (_in_buffer[0]);/' "$UDP_ENGINE"
    echo "patched $UDP_ENGINE (udp-group-unsigned)"
  elif ! grep -q 'static_cast<unsigned char> (_in_buffer\[0\])' "$UDP_ENGINE"; then
    echo "build-zmq-draft: cannot find the group-length read in $UDP_ENGINE to patch" >&2
    exit 1
  fi
  if ! grep -q 'set_tcp_receive_buffer (_fd, _options.rcvbuf)' "$UDP_ENGINE"; then
    [ "$(grep -c '^    unblock_socket (_fd);$' "$UDP_ENGINE")" = 1 ] || {
      echo "build-zmq-draft: cannot find udp_engine_t::init in $UDP_ENGINE to patch" >&2
      exit 1
    }
    sed -i 's/^#include "udp_engine.hpp"$/#include "udp_engine.hpp"\n#include "tcp.hpp"/' "$UDP_ENGINE"
    sed -i '/^    unblock_socket (_fd);$/a\    if (_options.sndbuf >= 0)\n        set_tcp_send_buffer (_fd, _options.sndbuf);\n    if (_options.rcvbuf >= 0)\n        set_tcp_receive_buffer (_fd, _options.rcvbuf);' "$UDP_ENGINE"
    echo "patched $UDP_ENGINE (udp-socket-buffers)"
  fi
  step_end

  step_start "configure + build libzmq (drafts on, $JOBS jobs)"
  LOG="$WORK/build.log"
  if ! { cmake -S "$SRC_DIR" -B "$WORK/build" -DCMAKE_BUILD_TYPE=Release \
      -DCMAKE_INSTALL_PREFIX="$PREFIX" -DCMAKE_INSTALL_LIBDIR=lib \
      -DENABLE_DRAFTS=ON -DBUILD_TESTS=OFF -DBUILD_STATIC=OFF -DBUILD_SHARED=ON \
      -DWITH_DOCS=OFF -DWITH_LIBSODIUM=OFF -DENABLE_CURVE=ON -DENABLE_CPACK=OFF \
      && cmake --build "$WORK/build" -j "$JOBS"; } >"$LOG" 2>&1; then
    tail -n 40 "$LOG" >&2
    echo "build-zmq-draft: libzmq build failed (log above)" >&2
    exit 1
  fi
  step_end

  step_start "install libzmq into $PREFIX"
  # Staged, then copied over with --remove-destination: a process that has the old library
  # mapped keeps its (unlinked) file instead of seeing it rewritten under it.
  DESTDIR="$WORK/stage" cmake --install "$WORK/build" >/dev/null
  $SUDO mkdir -p "$PREFIX"
  $SUDO cp -a --remove-destination "$WORK/stage$PREFIX/." "$PREFIX/"
  echo "$SRC_PKG $(basename "$SRC_DIR") drafts=on $PATCH_LEVEL $(date -u +%Y-%m-%dT%H:%M:%SZ)" | $SUDO tee "$STAMP" >/dev/null
  step_end
fi

if [ -z "${PYZMQ_VERSION:-}" ]; then
  PYZMQ_VERSION=$("$VENV/bin/python" -c 'import zmq; print(zmq.__version__)' 2>/dev/null || true)
fi
if [ -z "${PYZMQ_VERSION:-}" ]; then
  PYZMQ_VERSION=$("$VENV/bin/python" -m pip index versions pyzmq 2>/dev/null \
    | sed -nE 's/^pyzmq \(([^)]+)\).*/\1/p')
fi
if [ -z "${PYZMQ_VERSION:-}" ]; then
  echo "build-zmq-draft: cannot tell which pyzmq to build; set PYZMQ_VERSION" >&2
  exit 1
fi

if "$VENV/bin/python" -c "import sys, zmq; sys.exit(0 if zmq.has('draft') else 1)" 2>/dev/null; then
  echo "== $VENV already has pyzmq with draft support; skipping"
else
  # The wheel is cached beside the library it links to, so a fresh venv (CI) only installs it.
  WHEELS="$PREFIX/wheels"
  PYTAG=$("$VENV/bin/python" -c 'import sys; print(f"cp{sys.version_info[0]}{sys.version_info[1]}")')
  WHEEL=$(ls "$WHEELS"/pyzmq-"$PYZMQ_VERSION"-"$PYTAG"-*.whl 2>/dev/null | head -n 1 || true)
  if [ -z "$WHEEL" ]; then
    step_start "build pyzmq $PYZMQ_VERSION against $PREFIX (ZMQ_DRAFT_API=1)"
    TMPW=$(mktemp -d /tmp/pyzmq-draft-wheel.XXXXXX)
    # The rpath lets the extension find $PREFIX/lib/libzmq.so without LD_LIBRARY_PATH.
    ZMQ_PREFIX="$PREFIX" ZMQ_DRAFT_API=1 LDFLAGS="-Wl,-rpath,$PREFIX/lib ${LDFLAGS:-}" \
      "$VENV/bin/python" -m pip wheel -q --no-deps --no-binary pyzmq --no-cache-dir \
      -w "$TMPW" "pyzmq==$PYZMQ_VERSION"
    $SUDO mkdir -p "$WHEELS"
    $SUDO cp "$TMPW"/pyzmq-*.whl "$WHEELS"/
    rm -rf "$TMPW"
    WHEEL=$(ls "$WHEELS"/pyzmq-"$PYZMQ_VERSION"-"$PYTAG"-*.whl | head -n 1)
    step_end
  fi
  step_start "install $(basename "$WHEEL") into $VENV"
  "$VENV/bin/python" -m pip install -q --force-reinstall --no-deps "$WHEEL"
  step_end
fi

"$VENV/bin/python" -c "import zmq; print('pyzmq', zmq.__version__, 'libzmq', zmq.zmq_version(), 'draft', zmq.has('draft'))"
"$VENV/bin/python" -c "import sys, zmq; sys.exit(0 if zmq.has('draft') else 1)" || {
  echo "build-zmq-draft: pyzmq in $VENV still lacks draft support" >&2
  exit 1
}

# shellcheck shell=bash
# Sourced by scripts/demo and scripts/test: create or reuse <repo>/.venv, install the pinned
# requirements and the package (editable), and skip all of that when nothing changed.
#
# After sourcing: HPGM_REPO (repo root), HPGM_VENV (venv dir), HPGM_PY (the venv's python), and
# AMENT_PREFIX_PATH starts with HPGM_VENV (so get_package_share_directory('hpgm_ros') works).
# Environment knobs: PYTHON (interpreter used to create the venv, default python3),
# HPGM_VENV (venv location, default <repo>/.venv), HPGM_FORCE_INSTALL=1 (reinstall anyway),
# HPGM_SKIP_WARMUP=1 (do not compile the numba propagator kernel here).

hpgm_die() {
    printf 'hpgm_ros setup: %s\n' "$*" >&2
    exit 1
}

HPGM_REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
HPGM_VENV="${HPGM_VENV:-$HPGM_REPO/.venv}"
HPGM_PY="$HPGM_VENV/bin/python"

# ---- platform: the ROS 2 wheels on PyPI exist for x86_64 Linux only (manylinux_2_28) ----------
hpgm_arch="$(uname -m)"
case "$hpgm_arch" in
    x86_64 | amd64) ;;
    *) hpgm_die "this machine is $hpgm_arch; the ROS 2 (rclpy) wheels on PyPI exist only for x86_64 Linux.
  On $hpgm_arch use a ROS 2 distribution instead (see docs/INSTALL.md, 'With a ROS 2 distribution')." ;;
esac
[ "$(uname -s)" = Linux ] || hpgm_die "this is $(uname -s); the ROS 2 wheels on PyPI are for Linux only."

# Version of interpreter $1 as "3.11", and whether it is one the wheels exist for.
hpgm_py_version() { "$1" -c 'import sys; print("%d.%d" % sys.version_info[:2])' 2>/dev/null; }
hpgm_py_supported() {
    "$1" -c 'import sys; sys.exit(0 if (3, 10) <= sys.version_info[:2] <= (3, 13) else 1)' 2>/dev/null
}

# ---- reuse the venv if its interpreter still runs and is supported --------------------------
if [ -e "$HPGM_VENV" ] && ! { [ -x "$HPGM_PY" ] && hpgm_py_supported "$HPGM_PY" \
    && "$HPGM_PY" -c 'import pip' >/dev/null 2>&1; }; then
    if [ -e "$HPGM_VENV/pyvenv.cfg" ]; then
        echo "hpgm_ros setup: $HPGM_VENV is broken or on an unsupported Python; recreating it" >&2
        rm -rf "$HPGM_VENV"
    else
        hpgm_die "$HPGM_VENV exists but is not a Python venv; move it away (or set HPGM_VENV)."
    fi
fi
if [ -n "${PYTHON:-}" ]; then
    hpgm_want="$(hpgm_py_version "$PYTHON" || true)"
    [ -n "$hpgm_want" ] || hpgm_die "PYTHON=$PYTHON does not run. Install Python 3.10-3.13 or point PYTHON at one."
    hpgm_have="$( { [ -x "$HPGM_PY" ] && hpgm_py_version "$HPGM_PY"; } || true)"
    if [ -n "$hpgm_have" ] && [ "$hpgm_want" != "$hpgm_have" ]; then
        echo "hpgm_ros setup: PYTHON=$PYTHON is Python $hpgm_want, the venv has $hpgm_have; recreating $HPGM_VENV" >&2
        rm -rf "$HPGM_VENV"
    fi
fi

if [ ! -x "$HPGM_PY" ]; then
    hpgm_base="${PYTHON:-python3}"
    command -v "$hpgm_base" >/dev/null 2>&1 \
        || hpgm_die "no '$hpgm_base' found. Install Python 3.10-3.13 (Debian/Ubuntu: apt-get install python3 python3-venv)."
    hpgm_ver="$(hpgm_py_version "$hpgm_base" || true)"
    hpgm_py_supported "$hpgm_base" \
        || hpgm_die "'$hpgm_base' is Python ${hpgm_ver:-?}; the ROS 2 wheels on PyPI exist for CPython 3.10-3.13 only.
  Point PYTHON at a supported interpreter, e.g. PYTHON=python3.12 $0"
    hpgm_libc="$("$hpgm_base" -c 'import platform; n, v = platform.libc_ver(); print(n, v)' 2>/dev/null || true)"
    case "$hpgm_libc" in
        glibc\ 2.2[89]* | glibc\ 2.[3-9][0-9]* | glibc\ [3-9]*) ;;
        *) hpgm_die "C library is '${hpgm_libc:-unknown}'; the ROS 2 wheels need glibc >= 2.28 (manylinux_2_28), e.g. Debian 10+/Ubuntu 20.04+." ;;
    esac
    "$hpgm_base" -c 'import venv, ensurepip' >/dev/null 2>&1 \
        || hpgm_die "Python $hpgm_ver has no working venv module. On Debian/Ubuntu: apt-get install python3-venv (or python$hpgm_ver-venv)."
    echo "hpgm_ros setup: creating $HPGM_VENV with $hpgm_base (Python $hpgm_ver)" >&2
    if ! "$hpgm_base" -m venv "$HPGM_VENV"; then
        rm -rf "$HPGM_VENV"
        hpgm_die "'$hpgm_base -m venv $HPGM_VENV' failed (Debian/Ubuntu: apt-get install python3-venv or python$hpgm_ver-venv)."
    fi
fi

# ---- install when requirements or packaging changed ---------------------------------------------
hpgm_stamp="$HPGM_VENV/.hpgm_ros-install.stamp"
hpgm_hash="$(
    cd "$HPGM_REPO" \
        && { cat requirements.txt setup.py setup.cfg package.xml; "$HPGM_PY" -c 'import sys; print(sys.version)'; } \
        | sha256sum | cut -d' ' -f1
)"
# An editable install does not copy setup.py's data_files; mirror them into <venv>/share as
# symlinks to the checkout (what `pip install .` would copy), so `ros2 pkg prefix`-style lookups
# (ament_index_python.get_package_share_directory('hpgm_ros') with AMENT_PREFIX_PATH=<venv>) work
# and always see the current config/ and msg_defs/.
hpgm_link_share() {
    local share="$HPGM_VENV/share"
    mkdir -p "$share/ament_index/resource_index/packages" "$share/hpgm_ros"
    ln -sfn "$HPGM_REPO/resource/hpgm_ros" "$share/ament_index/resource_index/packages/hpgm_ros"
    ln -sfn "$HPGM_REPO/package.xml" "$share/hpgm_ros/package.xml"
    ln -sfn "$HPGM_REPO/config" "$share/hpgm_ros/config"
    ln -sfn "$HPGM_REPO/msg_defs" "$share/hpgm_ros/msg_defs"
}
hpgm_install() {
    echo "hpgm_ros setup: installing pinned requirements and hpgm_ros into $HPGM_VENV (about a minute the first time)" >&2
    "$HPGM_PY" -m pip install --quiet --disable-pip-version-check -r "$HPGM_REPO/requirements.txt" \
        || hpgm_die "installing requirements.txt failed (needs access to PyPI; see the pip output above)."
    # Editable, without build isolation (setuptools is pinned in requirements.txt) and without
    # dependency resolution (requirements.txt already pinned them). Console scripts land in .venv/bin.
    "$HPGM_PY" -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e "$HPGM_REPO" \
        || hpgm_die "'pip install -e $HPGM_REPO' failed (see the pip output above)."
    hpgm_link_share
    printf '%s\n' "$hpgm_hash" >"$hpgm_stamp"
}
if [ "${HPGM_FORCE_INSTALL:-0}" = 1 ] || [ "$(cat "$hpgm_stamp" 2>/dev/null)" != "$hpgm_hash" ]; then
    if command -v flock >/dev/null 2>&1; then
        # Two scripts started at once must not install into the same venv at the same time.
        exec 9>"$HPGM_VENV/.hpgm_ros-install.lock"
        flock 9
        if [ "${HPGM_FORCE_INSTALL:-0}" = 1 ] || [ "$(cat "$hpgm_stamp" 2>/dev/null)" != "$hpgm_hash" ]; then
            hpgm_install
        fi
        flock -u 9
        exec 9>&-
    else
        hpgm_install
    fi
fi
[ -e "$HPGM_VENV/share/hpgm_ros/config" ] || hpgm_link_share

# ---- the default propagator's compiled kernel ---------------------------------------------------
# Where numba imports, the filter's default propagator is the numba DOP853; its kernel is compiled
# here (`python -m hpgm_ros warmup`, ~30 s of CPU once) into numba's on-disk cache, so no test and
# no first update pays for it. Redone when the requirements, the kernel's source (numba keys its
# cache on the file's content hash, and on the CPU) or the CPU change, or the cache files are gone.
hpgm_jit_src="$HPGM_REPO/hpgm_ros/astro/dynamics_jit.py"
hpgm_jit_stamp="$HPGM_VENV/.hpgm_ros-warmup.stamp"
hpgm_jit_key="$hpgm_hash $(sha256sum "$hpgm_jit_src" 2>/dev/null | cut -d' ' -f1) $(grep -m1 '^model name' /proc/cpuinfo 2>/dev/null)"
hpgm_jit_ready() {
    [ "$(cat "$hpgm_jit_stamp" 2>/dev/null)" = "$hpgm_jit_key" ] || return 1
    # the cache sits beside the module when that directory is writable (an editable install)
    if [ -w "$HPGM_REPO/hpgm_ros/astro" ] && "$HPGM_PY" -c 'import numba' >/dev/null 2>&1; then
        compgen -G "$HPGM_REPO/hpgm_ros/astro/__pycache__/dynamics_jit.drive-*.nbi" >/dev/null || return 1
    fi
}
hpgm_warmup() {
    echo "hpgm_ros setup: preparing the default propagator (numba compiles its kernel once: ~30 s of CPU)" >&2
    "$HPGM_PY" -m hpgm_ros warmup >&2 \
        || hpgm_die "'python -m hpgm_ros warmup' failed: the numba propagator does not build (see above)."
    printf '%s\n' "$hpgm_jit_key" >"$hpgm_jit_stamp"
}
if [ "${HPGM_SKIP_WARMUP:-0}" != 1 ] && ! hpgm_jit_ready; then
    if command -v flock >/dev/null 2>&1; then
        exec 9>"$HPGM_VENV/.hpgm_ros-install.lock"
        flock 9
        hpgm_jit_ready || hpgm_warmup
        flock -u 9
        exec 9>&-
    else
        hpgm_warmup
    fi
fi

# The venv is an ament prefix (the ROS wheels install their share/ there too).
case ":${AMENT_PREFIX_PATH:-}:" in
    *":$HPGM_VENV:"*) ;;
    *) export AMENT_PREFIX_PATH="$HPGM_VENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" ;;
esac

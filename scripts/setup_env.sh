#!/usr/bin/env bash
# Sets up .venv on a fresh machine: the system library libusb-1.0 (open3d and pyrealsense2 load it),
# a CPU build of torch pinned so pip takes it from local disk, then the project with its test and cluster extras
# (Ray, so the distributed rendering tests run rather than skip).
set -euo pipefail
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
        echo "setup: installing the system library libusb-1.0 (Debian package libusb-1.0-0)"
        DEBIAN_FRONTEND=noninteractive apt-get install -y -q libusb-1.0-0 >/dev/null \
            || { apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -q libusb-1.0-0 >/dev/null; }
    else
        echo "setup: the system library libusb-1.0 is missing; open3d and pyrealsense2 need it." >&2
        echo "       Install it (Debian/Ubuntu: sudo apt-get install libusb-1.0-0) and run make again." >&2
        exit 2
    fi
fi

if [ ! -x "$VENV/bin/python" ]; then
    echo "setup: creating $VENV with $($PYTHON --version)"
    "$PYTHON" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip
# torch first, pinned: an unpinned torch pulls a multi-GB CUDA build.
"$VENV/bin/python" -m pip install -q "torch==2.13.0"
"$VENV/bin/python" -m pip install -q -e ".[test,cluster]"
echo "setup: $VENV ready"

#!/usr/bin/env bash
# open3d's Linux wheels link libusb-1.0; without it `import open3d` fails. Install it when we may,
# otherwise stop with the exact command to run.
set -eu
[ "$(uname -s)" = "Linux" ] || exit 0
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
  echo "forestslam setup: installing libusb-1.0-0 (needed by open3d)"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1 || {
    apt-get update -qq >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  }
  exit 0
fi
echo "forestslam setup: the system library libusb-1.0 is missing (open3d needs it)." >&2
echo "Run:  sudo apt-get install -y libusb-1.0-0   (Debian/Ubuntu), then run make again." >&2
exit 1

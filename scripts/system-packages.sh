#!/usr/bin/env bash
# The system packages the tests use beyond Python's: Debian's chromium (the apps' real-browser
# tests drive it through Playwright, which never downloads a browser here) and libusb (the
# RealSense SDK's wheel links it). Installed with apt when run as root on Debian/Ubuntu;
# elsewhere this says what is missing and the tests that need it skip, naming the package.
set -uo pipefail

missing=()
command -v chromium >/dev/null 2>&1 || missing+=(chromium)
{ ldconfig -p 2>/dev/null || /sbin/ldconfig -p 2>/dev/null; } | grep -q 'libusb-1\.0\.so\.0' || missing+=(libusb-1.0-0)

if [ ${#missing[@]} -eq 0 ]; then
    exit 0
fi
if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "installing system packages for the tests: ${missing[*]}" >&2
    if apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"; then
        exit 0
    fi
    echo "note: apt could not install ${missing[*]}; the tests that need them will skip and say so" >&2
else
    echo "note: missing system packages ${missing[*]} (Debian/Ubuntu: sudo apt-get install ${missing[*]});" \
         "the tests that need them will skip and say so" >&2
fi
exit 0
